"""A shard of a ``knowbody run --workers N --body b0`` (the default body):
its parent puts B0 into the shard's store (``parallel.prepare_b0``) under the
key a plain run uses (``run.b0_hardware_key``), and the shard runs on that
store instead of asking the B0 cache for a new one (it used to stop with
"already holds store files"). A stand-in for the ~1 min B0 recording keeps
this in the default set; the spawned-worker run is in tests/test_parallel.py
(slow)."""

import json

from knowbody_jax import parallel as P
from knowbody_jax import run as run_mod
from knowbody_jax.body import cache as body_cache
from knowbody_jax.body.init import InitConfig, InitResult, declared_body
from knowbody_jax.sim.hardware import sample_hardware
from knowbody_jax.store import Knowledge, Store


def _fake_init(calls):
    def init(store, config):  # one evidence record and a publication, in place of recording tau_0
        calls.append(1)
        store.evidence.append("observation", {"note": "stand-in for tau_0"})
        body = declared_body()
        bid = store.registry.publish(body, Knowledge(), note="B0 stand-in")
        return InitResult(bid, store.registry.head()[1], body, {}, {}, {}, {}, (), ())
    return init


def test_prepared_b0_uses_the_plain_runs_cache_key(tmp_path):
    calls = []
    hw = sample_hardware("none", 5)  # a level-none sample: the datasheet robot, shared by every seed
    got = P.prepare_b0(hw, [tmp_path / "s0"], cache_dir=tmp_path / "cache", log=lambda s: None,
                       init_fn=_fake_init(calls))
    # a plain run of another level-none seed looks B0 up under run.b0_hardware_key: the prepared entry
    r = body_cache.lookup(tmp_path / "plain" / "store", run_mod.b0_hardware_key(sample_hardware("none", 9)),
                          InitConfig(), _fake_init(calls), cache_dir=tmp_path / "cache")
    assert r.hit and len(calls) == 1 and r.result.body_id == got[0][0]


def test_a_shard_runs_on_the_b0_its_parent_prepared(tmp_path):
    calls = []
    hw = sample_hardware("none", 0)
    shard = tmp_path / "shards" / "0"
    (bid, hit), = P.prepare_b0(hw, [shard], cache_dir=tmp_path / "cache", log=lambda s: None,
                               init_fn=_fake_init(calls))
    argv = ["--tasks", "push_apple", "--trials", "1", "--planners", "native", "--body", "b0", "--deviation", "none",
            "--hardware-seed", "0", "--no-strips", "--quiet", "--no-report", "--out", str(shard),
            "--json", str(shard / "summary.json"), "--shard", "0/1", "--workers", "1",
            "--b0-cache-dir", str(tmp_path / "cache")]
    assert run_mod.main(argv) == 0
    summary = json.loads((shard / "summary.json").read_text())
    assert {e["body_id"] for e in summary["episodes"]} == {bid} and len(calls) == 1  # no second recording
    with Store.open(shard / "store") as st:
        assert st.registry.head()[0] == bid
