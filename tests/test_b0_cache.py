"""The B0 cache (``body.cache``, issue #18): a B0 for the same key is reused
as a verified copy of the initialized store (chain intact, appendable);
another key, a corrupted entry or a foreign entry is refused with a reason
and rebuilt. The initialization here is a stand-in (the declared-hardware
body published plus one record), so the test is fast; the cache only sees a
store and an InitResult."""

import dataclasses
import json

import pytest

from knowbody_jax.body import cache as BC
from knowbody_jax.body.init import InitConfig, InitResult, declared_body
from knowbody_jax.store import Knowledge, Store, verify_store


class _Init:
    """An init_fn that counts its calls (publishes the declared body)."""

    def __init__(self):
        self.calls = 0
        self.body = declared_body()

    def __call__(self, store, config):
        self.calls += 1
        bid = store.registry.publish(self.body, Knowledge(), note="stand-in B0")
        store.evidence.append("measurement", {"what": "stand-in B0 record", "seed": config.seed})
        return InitResult(bid, store.registry.head()[1], self.body, self.body.provenance,
                          {"holdout_residual_px": float("nan"), "n": 3}, {"0.0000": {"n_sources": 2}}, {"x": 1},
                          ("tau0:o0",), ("r1", "r2"))


@pytest.fixture
def init():
    return _Init()


def _heads(path):
    rep = verify_store(path)
    assert rep.ok, rep.message
    return rep.evidence_head, rep.registry_head


def test_same_key_is_reused_as_a_verified_copy(tmp_path, init):
    cache = tmp_path / "cache"
    r0, hit0 = BC.get_or_init(tmp_path / "a", "robot-1", InitConfig(seed=3), init, cache_dir=cache)
    r1, hit1 = BC.get_or_init(tmp_path / "b", "robot-1", InitConfig(seed=3), init, cache_dir=cache)
    assert (hit0, hit1) == (False, True) and init.calls == 1
    assert r1.body_id == r0.body_id and r1.knowledge_id == r0.knowledge_id
    assert r1.body.component_versions == r0.body.component_versions
    assert r1.observation_ids == ("tau0:o0",) and r1.transition_record_ids == ("r1", "r2")
    assert r1.response_stats["holdout_residual_px"] is None  # non-finite -> null through the entry's JSON
    assert _heads(tmp_path / "b") == _heads(tmp_path / "a")  # the same chain, record for record
    with Store.open(tmp_path / "b") as s:  # the copy takes the run's records after B0
        s.evidence.append("note", {"run": "after B0"})
        assert s.registry.published_body().body_id == r0.body_id
    assert verify_store(tmp_path / "b").ok
    assert _heads(tmp_path / "a") != _heads(tmp_path / "b")  # the cached original is untouched
    lk = BC.lookup(tmp_path / "c", "robot-1", InitConfig(seed=3), init, cache_dir=cache)
    assert lk.hit and lk.refused is None and lk.entry.parent == cache and init.calls == 1


def test_another_key_rebuilds(tmp_path, init):
    cache = tmp_path / "cache"
    BC.get_or_init(tmp_path / "a", "robot-1", InitConfig(seed=3), init, cache_dir=cache)
    _, hit_seed = BC.get_or_init(tmp_path / "b", "robot-1", InitConfig(seed=4), init, cache_dir=cache)
    _, hit_hw = BC.get_or_init(tmp_path / "c", {"serial": "fr3-2"}, InitConfig(seed=3), init, cache_dir=cache)
    assert (hit_seed, hit_hw) == (False, False) and init.calls == 3
    assert len([p for p in cache.iterdir() if not p.name.startswith(".")]) == 3


def test_key_parts():
    cfg = InitConfig()

    class Sample:
        def digest(self):
            return "abc123"

    k = BC.b0_key("robot-1", cfg)
    assert k == BC.b0_key("robot-1", cfg) and len(k) == 64
    assert k != BC.b0_key("robot-2", cfg) != BC.b0_key("robot-1", dataclasses.replace(cfg, seed=1))
    assert BC.b0_key({"a": 1, "b": 2}, cfg) == BC.b0_key({"b": 2, "a": 1}, cfg)  # canonical JSON
    assert BC.hardware_digest(Sample()) == "abc123" and BC.hardware_digest(None) == "declared"
    parts = BC.key_parts("robot-1", cfg)
    assert set(parts) == {"hardware", "config", "assets", "code"} and parts["config"]["seed"] == 0
    assert parts["code"]["code_version"] == BC.CODE_VERSION and len(parts["assets"]) == 64
    with pytest.raises(TypeError):
        BC.hardware_digest(3.5)
    with pytest.raises(ValueError):
        BC.hardware_digest("")


def test_corrupted_entry_is_refused_and_rebuilt(tmp_path, init):
    cache = tmp_path / "cache"
    lk0 = BC.lookup(tmp_path / "a", "robot-1", InitConfig(), init, cache_dir=cache)
    (lk0.entry / "store" / "registry.sqlite").unlink()  # a copy that lost its registry
    assert "registry.sqlite" in BC.check_entry(lk0.entry, lk0.key)
    (lk0.entry / "store" / "evidence.sqlite").write_bytes(b"not a database")  # and a damaged evidence file
    reasons = []
    lk1 = BC.lookup(tmp_path / "b", "robot-1", InitConfig(), init, cache_dir=cache, on_refuse=reasons.append)
    assert not lk1.hit and init.calls == 2 and reasons == [lk1.refused]
    assert "fails verification" in lk1.refused and "not an SQLite database" in lk1.refused
    assert verify_store(tmp_path / "b").ok
    lk2 = BC.lookup(tmp_path / "c", "robot-1", InitConfig(), init, cache_dir=cache)  # the rebuilt entry serves
    assert lk2.hit and init.calls == 2


def test_foreign_and_malformed_entries_are_refused(tmp_path, init):
    cache = tmp_path / "cache"
    lk = BC.lookup(tmp_path / "a", "robot-1", InitConfig(), init, cache_dir=cache)
    meta = json.loads((lk.entry / "ENTRY.json").read_text())
    (lk.entry / "ENTRY.json").write_text(json.dumps(meta | {"key": "0" * 64}))
    assert "foreign" in BC.check_entry(lk.entry, lk.key)
    (lk.entry / "ENTRY.json").write_text("{not json")
    assert "does not parse" in BC.check_entry(lk.entry, lk.key)
    (lk.entry / "ENTRY.json").write_text(json.dumps(meta | {"evidence_head": "f" * 64}))
    assert "fails verification" in BC.check_entry(lk.entry, lk.key)
    lk2 = BC.lookup(tmp_path / "b", "robot-1", InitConfig(), init, cache_dir=cache)
    assert not lk2.hit and lk2.refused and init.calls == 2


def test_store_dir_must_be_new(tmp_path, init):
    cache = tmp_path / "cache"
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "file.txt").write_text("someone's file")
    r, hit = BC.get_or_init(tmp_path / "used", "robot-1", InitConfig(), init, cache_dir=cache)
    assert not hit and (tmp_path / "used" / "file.txt").read_text() == "someone's file"  # left alone
    with pytest.raises(ValueError, match="already holds store files"):  # an existing store is never overwritten
        BC.get_or_init(tmp_path / "used", "robot-1", InitConfig(), init, cache_dir=cache)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ValueError, match="is a file"):
        BC.get_or_init(tmp_path / "afile", "robot-1", InitConfig(), init, cache_dir=cache)
    assert init.calls == 1 and verify_store(tmp_path / "used").ok


def test_concurrent_misses_of_one_key_record_b0_once(tmp_path, init):
    """Four workers ask for the same robot's B0 at once (the ablation's
    level-none instances): one records it while the others wait on the key's
    lock, then copy the entry it cached."""
    import threading
    import time as _time

    def slow(store, config):
        _time.sleep(0.5)  # the recording takes a while: without the lock every caller would miss
        return init(store, config)

    out, errors = {}, []

    def worker(i):
        try:
            out[i] = BC.lookup(tmp_path / f"s{i}" / "store", {"robot": "same"}, InitConfig(), slow,
                               cache_dir=tmp_path / "cache")
        except Exception as e:  # reported below
            errors.append(e)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and init.calls == 1
    assert sorted(r.hit for r in out.values()) == [False, True, True, True]
    assert len({r.result.body_id for r in out.values()}) == 1
    assert len({_heads(tmp_path / f"s{i}" / "store") for i in range(4)}) == 1
