"""Evidence E: canonical hashing, append-only log, tamper detection, crash safety."""

import json
import math
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from knowbody_jax.store import (
    CanonicalJSONError,
    EvidenceStore,
    MissingSource,
    RecordNotFound,
    Store,
    TamperedEvidence,
    canonical_json,
    content_hash,
    decode_array,
    encode_array,
    verify_store,
)
from knowbody_jax.store.cli_support import evidence_show, evidence_verify

REPO = Path(__file__).resolve().parents[1]

# ----------------------------------------------------------------- canonical JSON

finite_floats = st.floats(allow_nan=False, allow_infinity=False)
json_scalars = st.none() | st.booleans() | st.integers(-(2**70), 2**70) | finite_floats | st.text(max_size=8)
json_values = st.recursive(
    json_scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=20,
)


def _permute_keys(obj, rng):
    """Same content, different dict insertion order (recursively)."""
    if isinstance(obj, dict):
        keys = list(obj.keys())
        rng.shuffle(keys)
        return {k: _permute_keys(obj[k], rng) for k in keys}
    if isinstance(obj, list):
        return [_permute_keys(v, rng) for v in obj]
    return obj


@settings(max_examples=150, deadline=None)
@given(json_values, st.randoms(use_true_random=False))
def test_canonical_hash_ignores_key_order(obj, rng):
    assert content_hash(_permute_keys(obj, rng)) == content_hash(obj)


@settings(max_examples=150, deadline=None)
@given(json_values)
def test_canonical_text_round_trips_exactly(obj):
    text = canonical_json(obj)
    back = json.loads(text)
    assert canonical_json(back) == text  # stable under a parse/serialise cycle
    assert back == obj


@settings(max_examples=100, deadline=None)
@given(finite_floats)
def test_floats_round_trip_bit_exactly(x):
    back = json.loads(canonical_json({"x": x}))["x"]
    assert isinstance(back, float)
    assert math.copysign(1.0, back) == math.copysign(1.0, x)
    assert back == x


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(width=32, allow_nan=False, allow_infinity=False), min_size=1, max_size=12),
       st.sampled_from(["float32", "float64"]))
def test_encoded_arrays_round_trip_dtype_and_values(vals, dtype):
    a = np.asarray(vals, dtype=dtype).reshape(len(vals), 1)
    b = decode_array(json.loads(canonical_json(encode_array(a))))
    assert b.dtype == a.dtype and b.shape == a.shape
    assert np.array_equal(a.view(np.uint8), b.view(np.uint8))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), {1: "x"}, {"s": {1, 2}}, object(),
                                 np.array([1.0, np.nan])])
def test_canonical_rejects_non_canonical_values(bad):
    with pytest.raises(CanonicalJSONError):
        canonical_json({"v": bad})


def test_tuples_numpy_scalars_and_lists_hash_alike():
    assert content_hash({"a": (1, 2.5)}) == content_hash({"a": [np.int64(1), np.float64(2.5)]})
    assert content_hash({"a": 1}) != content_hash({"a": 1.0})  # int and float are distinct values


# ----------------------------------------------------------------- append / read


@pytest.fixture
def ev(tmp_path):
    s = EvidenceStore.open(tmp_path / "evidence.sqlite", create=True)
    yield s
    s.close()


def _img(seed, h=12, w=16):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_records_read_back_with_blobs_and_content_addressed_layout(ev, tmp_path):
    img, depth = _img(0), np.random.default_rng(1).random((6, 8)).astype(np.float32)
    r = ev.append("observation", {"t": 3, "pose": [0.1, -0.2, 0.3]}, episode_id="ep1", observation_id="obs1",
                  images={"wrist": img}, arrays={"depth": depth})
    back = ev.get(r.record_id)
    assert back == r
    assert r.record_id.startswith("ev_") and r.seq == 1
    assert np.array_equal(ev.load_image(back, "wrist"), img)
    d = ev.load_array(back.record_id, "depth")
    assert d.dtype == np.float32 and np.array_equal(d, depth)
    for ref in r.blobs.values():
        p = tmp_path / "blobs" / ref.sha256[:2] / ref.sha256
        assert p.is_file()
        import hashlib
        assert hashlib.sha256(p.read_bytes()).hexdigest() == ref.sha256
    # identical bytes are stored once
    r2 = ev.append("observation", {"t": 4}, episode_id="ep1", images={"wrist": img})
    assert r2.blobs["wrist"].sha256 == r.blobs["wrist"].sha256
    assert r2.record_id != r.record_id


def test_gray_and_uint16_images_round_trip(ev):
    g = np.random.default_rng(2).integers(0, 65535, (5, 7), dtype=np.uint16)
    r = ev.append("observation", {}, images={"depth16": g}, image_color="gray")
    assert np.array_equal(ev.load_image(r, "depth16"), g)
    with pytest.raises(ValueError):
        ev.append("observation", {}, images={"bad": np.zeros((4, 4, 3), np.float32)})


def test_indexed_queries_by_episode_kind_observation(ev):
    ids = {}
    for e in ("ep1", "ep2"):
        for t in range(3):
            o = ev.append("observation", {"t": t}, episode_id=e, observation_id=f"{e}_o{t}")
            q = ev.append("request", {"t": t}, episode_id=e, observation_id=f"{e}_o{t}", source_ids=[o.record_id])
            ids[(e, t)] = (o.record_id, q.record_id)
    assert [r.content["t"] for r in ev.find(kind="observation", episode="ep2")] == [0, 1, 2]
    assert {r.kind for r in ev.by_observation("ep1_o1")} == {"observation", "request"}
    assert len(ev.by_episode("ep1")) == 6 and len(ev.by_kind("request")) == 6
    assert [r.record_id for r in ev.cited_by(ids[("ep2", 1)][0])] == [ids[("ep2", 1)][1]]
    seqs = [r.seq for r in ev]
    assert seqs == sorted(seqs) == list(range(1, 13))


def test_missing_source_is_refused_and_nothing_is_written(ev):
    a = ev.append("observation", {"t": 0})
    with pytest.raises(MissingSource, match="ev_doesnotexist"):
        ev.append("claim", {"x": 1}, source_ids=[a.record_id, "ev_doesnotexist"])
    assert len(ev) == 1 and ev.verify().ok
    with pytest.raises(ValueError, match="interpretation must cite"):
        ev.append("interpretation", {"x": 1})
    with pytest.raises(RecordNotFound):
        ev.get("ev_doesnotexist")


def test_interpretation_appends_and_leaves_the_original_untouched(ev):
    o = ev.append("outcome", {"moved": None, "why": "occluded"}, episode_id="ep1", observation_id="obs7")
    before = ev.get(o.record_id)
    i = ev.interpret(o.record_id, {"moved": False, "method": "re-tracked with depth"})
    assert i.kind == "interpretation" and i.source_ids == (o.record_id,)
    assert i.episode_id == "ep1" and i.observation_id == "obs7"
    assert ev.get(o.record_id) == before
    assert [r.record_id for r in ev.cited_by(o.record_id)] == [i.record_id]


def test_store_has_no_update_or_delete_and_the_database_refuses_them(ev):
    r = ev.append("observation", {"t": 0})
    assert not any(hasattr(ev, n) for n in ("update", "delete", "remove", "edit"))
    conn = sqlite3.connect(str(ev.path))
    for sql in ("UPDATE records SET kind='x'", "DELETE FROM records"):
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            conn.execute(sql)
    conn.close()
    assert ev.get(r.record_id).kind == "observation"


# ----------------------------------------------------------------- tampering


def _fill(path, n=6):
    ids = []
    with EvidenceStore.open(path, create=True) as s:
        prev = None
        for t in range(n):
            r = s.append("observation", {"t": t, "v": 0.5 * t}, episode_id="ep1", observation_id=f"o{t}",
                         images={"wrist": _img(t)}, source_ids=[prev] if prev else [])
            prev = r.record_id
            ids.append(r)
    return ids


def _raw_exec(path, *sqls):
    conn = sqlite3.connect(str(path))
    for t in ("records_no_update", "records_no_delete"):
        conn.execute(f"DROP TRIGGER IF EXISTS {t}")
    for sql in sqls:
        conn.execute(sql)
    conn.commit()
    conn.close()


@pytest.mark.parametrize("sql", [
    "UPDATE records SET content_json='{\"t\":3,\"v\":9.0}' WHERE seq=4",
    "UPDATE records SET kind='outcome' WHERE seq=4",
    "UPDATE records SET episode_id='ep9' WHERE seq=4",
    "UPDATE records SET source_ids_json='[]' WHERE seq=4",
    "UPDATE records SET created_at='2000-01-01T00:00:00Z' WHERE seq=4",
])
def test_row_edited_on_disk_is_detected_on_open_naming_the_record(tmp_path, sql):
    path = tmp_path / "evidence.sqlite"
    recs = _fill(path)
    _raw_exec(path, sql)
    with pytest.raises(TamperedEvidence) as exc:
        EvidenceStore.open(path)
    assert exc.value.record_id == recs[3].record_id
    assert recs[3].record_id in str(exc.value)
    # the earlier records are intact and remain readable without verification
    with EvidenceStore.open(path, verify=False) as s:
        assert s.get(recs[2].record_id) == recs[2]
        with pytest.raises(TamperedEvidence):
            s.get(recs[3].record_id)  # reads recheck the hashes too


def test_consistently_rehashed_edit_still_breaks_the_chain(tmp_path):
    """An editor who also recomputes content and record hashes is caught by the id/chain."""
    from knowbody_jax.store.canonical import sha256_hex
    from knowbody_jax.store.evidence import _header

    path = tmp_path / "evidence.sqlite"
    recs = _fill(path)
    r = recs[2]
    content = canonical_json({"t": 2, "v": 123.0})
    csha = sha256_hex(content)
    blobs = {k: v.to_json() for k, v in r.blobs.items()}
    rsha = sha256_hex(canonical_json(_header(r.seq, r.kind, r.episode_id, r.observation_id, r.created_at, csha,
                                             blobs, r.source_ids)))
    _raw_exec(path, f"UPDATE records SET content_json='{content}', content_sha256='{csha}', "
                    f"record_sha256='{rsha}' WHERE seq=3")
    with pytest.raises(TamperedEvidence) as exc:
        EvidenceStore.open(path)
    assert exc.value.record_id == r.record_id


def test_blob_file_modified_or_deleted_is_detected_naming_the_record(tmp_path):
    path = tmp_path / "evidence.sqlite"
    recs = _fill(path)
    ref = recs[1].blobs["wrist"]
    blob = tmp_path / "blobs" / ref.sha256[:2] / ref.sha256
    data = bytearray(blob.read_bytes())
    data[-20] ^= 0xFF
    blob.write_bytes(bytes(data))
    with pytest.raises(TamperedEvidence) as exc:
        EvidenceStore.open(path)
    assert exc.value.record_id == recs[1].record_id and "blob" in str(exc.value)
    blob.unlink()
    with pytest.raises(TamperedEvidence) as exc:
        EvidenceStore.open(path, verify="chain")
    assert exc.value.record_id == recs[1].record_id and "missing" in str(exc.value)


def test_deleted_rows_are_detected(tmp_path):
    path = tmp_path / "evidence.sqlite"
    recs = _fill(path)
    _raw_exec(path, "DELETE FROM records WHERE seq=6")  # the tail
    with pytest.raises(TamperedEvidence, match="removed"):
        EvidenceStore.open(path)
    _raw_exec(path, "DELETE FROM records WHERE seq=3")  # the middle
    with pytest.raises(TamperedEvidence) as exc:
        EvidenceStore.open(path)
    assert exc.value.record_id == recs[3].record_id  # the record after the gap


def test_expected_head_detects_a_replaced_log(tmp_path):
    path = tmp_path / "evidence.sqlite"
    _fill(path, n=3)
    with EvidenceStore.open(path) as s:
        head = s.head()[1]
        assert s.verify(expected_head=head).ok
    other = tmp_path / "other" / "evidence.sqlite"
    _fill(other, n=3)  # same kinds/content, different times -> different chain
    with EvidenceStore.open(other) as s:
        rep = s.verify(expected_head=head)
    assert not rep.ok and rep.problems[0].code == "head_mismatch"


# ----------------------------------------------------------------- crash safety

WRITER = textwrap.dedent(r"""
    import os, signal, sys
    import numpy as np
    import knowbody_jax.store.evidence as E
    import knowbody_jax.store.blobs as B

    path, start, n, phase = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    s = E.EvidenceStore.open(path, create=True)
    if phase == "blob":      # die half-way through writing a blob file
        def _write(self, final, data):
            final.parent.mkdir(parents=True, exist_ok=True)
            with open(final.parent / ".tmp-partial", "wb") as f:
                f.write(data[: len(data) // 2]); f.flush(); os.fsync(f.fileno())
            os.kill(os.getpid(), signal.SIGKILL)
        armed = {"on": False}
        orig_write = B.BlobStore._write_blob_file
        B.BlobStore._write_blob_file = lambda self, final, data: (_write if armed["on"] else orig_write)(self, final, data)
    if phase == "commit":    # die with the row inserted but not committed
        armed = {"on": False}
        orig_commit = E.EvidenceStore._commit
        def _commit(self):
            if armed["on"]:
                os.kill(os.getpid(), signal.SIGKILL)
            orig_commit(self)
        E.EvidenceStore._commit = _commit
    for i in range(start, start + n):
        if phase in ("blob", "commit") and i == start + n - 1:
            armed["on"] = True
        rng = np.random.default_rng(i)
        img = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
        r = s.append("observation", {"i": i, "x": float(rng.random())}, episode_id="crash",
                     observation_id=f"o{i}", images={"wrist": img}, arrays={"q": rng.random(7)})
        print(r.seq, r.record_id, i, flush=True)
""")


def _expect_record(s, rid, i):
    rng = np.random.default_rng(i)
    img = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    x = float(rng.random())
    r = s.get(rid)
    assert r.content == {"i": i, "x": x}
    assert np.array_equal(s.load_image(r, "wrist"), img)
    assert np.array_equal(s.load_array(r, "q"), rng.random(7))


def _writer(tmp_path, path, start, n, phase):
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, str(script), str(path), str(start), str(n), phase],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=str(REPO))


@pytest.mark.parametrize("phase", ["blob", "commit"])
def test_writer_killed_at_a_chosen_phase_loses_only_the_record_in_flight(tmp_path, phase):
    path = tmp_path / "evidence.sqlite"
    proc = _writer(tmp_path, path, 0, 6, phase)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL, err
    done = [line.split() for line in out.splitlines()]
    assert len(done) == 5  # the sixth append was in flight
    with EvidenceStore.open(path) as s:  # verifies (full) on open
        assert len(s) == 5
        for seq, rid, i in done:
            _expect_record(s, rid, int(i))
        # the store stays appendable after the crash
        r = s.append("note", {"after": "crash"}, source_ids=[done[-1][1]])
        assert r.seq == 6 and s.verify().ok


def test_writer_killed_asynchronously_mid_stream_keeps_every_committed_record(tmp_path):
    path = tmp_path / "evidence.sqlite"
    committed: list[list[str]] = []
    for round_, wait_for in enumerate((7, 4, 9)):
        proc = _writer(tmp_path, path, 1000 * round_, 10_000, "none")
        got = []
        deadline = time.monotonic() + 60
        while len(got) < wait_for and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            got.append(line.split())
        time.sleep(0.003 * round_)  # land the kill at different points of an append
        proc.send_signal(signal.SIGKILL)
        rest, _ = proc.communicate(timeout=30)
        got += [line.split() for line in rest.splitlines()]
        assert proc.returncode == -signal.SIGKILL
        assert len(got) >= wait_for
        committed += got
        with EvidenceStore.open(path) as s:
            n = len(s)
            # at most the record in flight is lost; it may also have committed unreported
            assert len(committed) <= n <= len(committed) + 1
            if n == len(committed) + 1:  # committed but killed before it printed
                last = s.find(after_seq=n - 1)[0]
                committed.append([str(last.seq), last.record_id, str(last.content["i"])])
            for seq, rid, i in committed:
                _expect_record(s, rid, int(i))
                assert s.get(rid).seq == int(seq)


# ----------------------------------------------------------------- store facade / CLI helpers


def test_store_layout_verify_and_cli_exit_codes(tmp_path, capsys):
    from rich.console import Console

    root = tmp_path / "store"
    with Store.create(root) as st_:
        a = st_.evidence.append("observation", {"t": 0}, episode_id="ep1", images={"wrist": _img(0)})
        st_.evidence.append("outcome", {"moved": True}, episode_id="ep1", source_ids=[a.record_id])
    assert (root / "evidence.sqlite").is_file() and (root / "registry.sqlite").is_file()
    assert (root / "blobs").is_dir() and (root / "STORE.json").is_file()
    rep = verify_store(root)
    assert rep.ok and rep.first_bad_record_id is None
    con = Console(file=open(os.devnull, "w"), width=200)
    assert evidence_verify(root, console=con) == 0
    assert evidence_show(root, console=con) == 0
    assert evidence_show(root, a.record_id, console=con) == 0
    assert evidence_show(root, "ev_nope", console=con) == 1
    assert evidence_verify(tmp_path / "nowhere", console=con) == 2
    _raw_exec(root / "evidence.sqlite", "UPDATE records SET content_json='{\"t\":1}' WHERE seq=1")
    rep = verify_store(root)
    assert not rep.ok and rep.first_bad_record_id == a.record_id and a.record_id in rep.message
    assert evidence_verify(root, console=con) == 1
    with pytest.raises(TamperedEvidence):
        Store.open(root)


def test_concurrent_writers_interleave_into_one_intact_chain(tmp_path):
    path = tmp_path / "evidence.sqlite"
    EvidenceStore.open(path, create=True).close()
    procs = [_writer(tmp_path, path, 100 * k, 15, "none") for k in range(2)]
    with EvidenceStore.open(path) as reader:
        while any(p.poll() is None for p in procs):
            assert reader.verify(mode="chain").ok  # a consistent snapshot while others append
            time.sleep(0.01)
    outs = [p.communicate(timeout=60)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs)
    with EvidenceStore.open(path) as s:
        assert len(s) == 30
        assert sorted(int(r.seq) for r in s) == list(range(1, 31))
        for out in outs:
            for seq, rid, i in (line.split() for line in out.splitlines()):
                _expect_record(s, rid, int(i))
