"""Issue #16 (hardening), the stores: each test first builds the input that
failed on main (a 0-byte or foreign database, a marker of another version,
a forgery with recomputed hashes, a forged or deleted registry, a dropped
trigger, a gap, racing creators) and then asserts the store refuses it."""

import hashlib
import json
import os
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from knowbody_jax.body.init import declared_body
from knowbody_jax.store import (
    EvidenceStore,
    Knowledge,
    NotAnEvidenceStore,
    NotARegistry,
    NotAStore,
    Registry,
    RegistryError,
    Store,
    StoreError,
    StoreFormatError,
    StoreTampered,
    canonical_json,
    remove_store,
    sha256_hex,
    verify_store,
)
from knowbody_jax.store.cli_support import evidence_show

REPO = Path(__file__).resolve().parents[1]


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _store(root: Path, n: int = 6, publish: bool = True) -> Store:
    st = Store.create(root)
    if publish:
        st.registry.publish(declared_body(), Knowledge(), note="declared body (test)")
    prev = None
    for t in range(n):
        r = st.evidence.append("observation", {"t": t}, episode_id="ep1", source_ids=[prev] if prev else [])
        prev = r.record_id
    return st


def _raw(path: Path, *sqls, params=()):
    conn = sqlite3.connect(str(path))
    for t in ("records_no_update", "records_no_delete", "citations_no_update", "citations_no_delete"):
        conn.execute(f"DROP TRIGGER IF EXISTS {t}")
    for sql in sqls:
        conn.execute(sql, params)
    conn.commit()
    conn.close()


def _restore_triggers(path: Path) -> None:
    """Put the append-only triggers back (a careful forger does)."""
    conn = sqlite3.connect(str(path))
    for table in ("records", "citations"):
        for op in ("update", "delete"):
            conn.execute(f"CREATE TRIGGER IF NOT EXISTS {table}_no_{op} BEFORE {op.upper()} ON {table} "
                         f"BEGIN SELECT RAISE(ABORT, 'evidence is append-only'); END")
    conn.commit()
    conn.close()


def _rechain(path: Path, from_seq: int, edit=None, backdate: str | None = None) -> None:
    """A forger with the documented format: rewrite records from ``from_seq``
    on (``edit(content) -> content``, or a new ``created_at``), recomputing
    content, record and chain hashes, the citation index and ``meta``."""
    conn = sqlite3.connect(str(path))
    for t in ("records_no_update", "records_no_delete", "citations_no_update", "citations_no_delete"):
        conn.execute(f"DROP TRIGGER IF EXISTS {t}")
    rows = list(conn.execute("SELECT seq, record_id, kind, episode_id, observation_id, created_at, content_json, "
                             "blobs_json, source_ids_json, prev_chain_hash FROM records ORDER BY seq"))
    id_map: dict[str, str] = {}
    prev = None
    for seq, rid, kind, ep, obs, created, content_json, blobs_json, srcs_json, prev_hash in rows:
        if seq < from_seq:
            prev = conn.execute("SELECT chain_hash FROM records WHERE seq=?", (seq,)).fetchone()[0]
            continue
        prev = prev if prev is not None else prev_hash
        content = json.loads(content_json)
        if edit is not None and seq == from_seq:
            content = edit(content)
        if backdate is not None and seq == from_seq:
            created = backdate
        cj = canonical_json(content)
        srcs = [id_map.get(s, s) for s in json.loads(srcs_json)]
        header = {"v": 1, "seq": seq, "kind": kind, "episode_id": ep, "observation_id": obs, "created_at": created,
                  "content_sha256": sha256_hex(cj), "blobs": json.loads(blobs_json), "source_ids": srcs}
        rsha = sha256_hex(canonical_json(header))
        new_id = "ev_" + rsha[:24]
        chain = sha256_hex(bytes.fromhex(prev) + bytes.fromhex(rsha))
        conn.execute("UPDATE records SET record_id=?, created_at=?, content_json=?, content_sha256=?, "
                     "source_ids_json=?, record_sha256=?, prev_chain_hash=?, chain_hash=? WHERE seq=?",
                     (new_id, created, cj, sha256_hex(cj), canonical_json(srcs), rsha, prev, chain, seq))
        conn.execute("UPDATE citations SET record_id=? WHERE record_id=?", (new_id, rid))
        conn.execute("UPDATE citations SET source_id=? WHERE source_id=?", (new_id, rid))
        id_map[rid] = new_id
        prev = chain
    last = conn.execute("SELECT seq, chain_hash FROM records ORDER BY seq DESC LIMIT 1").fetchone()
    conn.execute("UPDATE meta SET value=? WHERE key='count'", (str(last[0]),))
    conn.execute("UPDATE meta SET value=? WHERE key='head'", (last[1],))
    conn.commit()
    conn.close()
    _restore_triggers(path)


# ----------------------------------------------------------------- empty / foreign / other version


def test_a_zero_byte_evidence_file_is_refused_and_left_untouched(tmp_path):
    root = tmp_path / "store"
    _store(root, n=2).close()
    ev = root / "evidence.sqlite"
    for suffix in ("-wal", "-shm"):
        Path(str(ev) + suffix).unlink(missing_ok=True)
    ev.write_bytes(b"")  # on main: "OK intact: 0 records", and a fresh schema written into it
    rep = verify_store(root)
    assert not rep.ok and "empty file" in rep.message
    assert ev.stat().st_size == 0
    with pytest.raises(NotAnEvidenceStore, match="empty file"):
        EvidenceStore.open(ev, create=True)
    with pytest.raises(NotAnEvidenceStore):
        Store.open(root, create=True)
    assert ev.stat().st_size == 0


def test_a_foreign_database_or_junk_file_is_refused_and_left_untouched(tmp_path):
    foreign = tmp_path / "evidence.sqlite"
    conn = sqlite3.connect(str(foreign))
    conn.execute("CREATE TABLE users (name TEXT)")
    conn.commit()
    conn.close()
    before = _sha(foreign)
    with pytest.raises(NotAnEvidenceStore, match="users"):
        EvidenceStore.open(foreign, create=True)
    with pytest.raises(NotARegistry, match="users"):
        Registry.open(foreign, create=True)
    assert _sha(foreign) == before
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"not a database at all\n" * 10)
    with pytest.raises(NotAnEvidenceStore, match="not an SQLite database"):
        EvidenceStore.open(junk)


@pytest.mark.parametrize("marker,what", [
    ({"format": "knowbody-store", "version": 1}, "version 1"),
    ({"format": "someone-elses-store", "version": 2}, "someone-elses-store"),
    ("[1, 2", "does not parse"),
])
def test_a_marker_of_another_format_or_version_is_refused_saying_which(tmp_path, marker, what):
    root = tmp_path / "store"
    _store(root, n=1).close()
    (root / "STORE.json").write_text(marker if isinstance(marker, str) else json.dumps(marker))
    rep = verify_store(root)
    assert not rep.ok and what in rep.message and not rep.missing
    with pytest.raises(StoreFormatError, match=what.split()[0]):
        Store.open(root)


def test_verify_never_writes(tmp_path):
    root = tmp_path / "store"
    _store(root).close()
    files = [root / "evidence.sqlite", root / "registry.sqlite"]
    before = [_sha(f) for f in files]
    assert verify_store(root).ok
    assert [_sha(f) for f in files] == before
    # an empty database beside a valid marker: verify must not give it a schema
    (root / "evidence.sqlite").write_bytes(b"")
    assert not verify_store(root).ok and (root / "evidence.sqlite").stat().st_size == 0


# ----------------------------------------------------------------- forgery with recomputed hashes


def test_a_history_rewritten_from_some_seq_passes_alone_and_fails_against_the_exported_head(tmp_path):
    root = tmp_path / "store"
    with _store(root) as st:
        head = st.evidence.head()[1]
    _rechain(root / "evidence.sqlite", 3, edit=lambda c: dict(c, t=99))
    rep = verify_store(root)
    assert rep.ok  # the limitation: with no key, a consistent rewrite verifies on its own
    rep = verify_store(root, expected_head=head)
    assert not rep.ok and rep.evidence.problems[0].code == "head_mismatch"
    assert "rewritten, cut or replaced" in rep.message


def test_a_backdated_record_fails_against_the_exported_head(tmp_path):
    root = tmp_path / "store"
    with _store(root) as st:
        head = st.evidence.head()[1]
    _rechain(root / "evidence.sqlite", 4, backdate="2001-01-01T00:00:00.000000Z")
    assert verify_store(root).ok
    assert not verify_store(root, expected_head=head).ok


def test_a_cut_tail_with_meta_fixed_and_an_extended_log_fail_against_the_head(tmp_path):
    root = tmp_path / "store"
    with _store(root) as st:
        mid_head = st.evidence.find()[-3].chain_hash
        head = st.evidence.head()[1]
    ev = root / "evidence.sqlite"
    # extended: two honest appends after the exported head
    with Store.open(root) as st:
        st.evidence.append("note", {"later": 1})
    rep = verify_store(root, expected_head=head)
    assert not rep.ok and "appended after it" in rep.message
    # cut: remove the tail and fix meta, so the log verifies on its own
    conn = sqlite3.connect(str(ev))
    n, = conn.execute("SELECT MAX(seq) FROM records").fetchone()
    conn.close()
    _raw(ev, f"DELETE FROM records WHERE seq > {n - 3}")
    _raw(ev, "DELETE FROM citations WHERE record_id NOT IN (SELECT record_id FROM records)")
    conn = sqlite3.connect(str(ev))
    seq, ch = conn.execute("SELECT seq, chain_hash FROM records ORDER BY seq DESC LIMIT 1").fetchone()
    conn.execute("UPDATE meta SET value=? WHERE key='count'", (str(seq),))
    conn.execute("UPDATE meta SET value=? WHERE key='head'", (ch,))
    conn.commit()
    conn.close()
    _restore_triggers(ev)
    assert ch == mid_head
    assert verify_store(root).ok  # the cut verifies on its own ...
    rep = verify_store(root, expected_head=head)
    assert not rep.ok and rep.evidence.problems[0].code == "head_mismatch"  # ... not against the head


def test_dropped_triggers_fail_verification(tmp_path):
    root = tmp_path / "store"
    _store(root).close()
    conn = sqlite3.connect(str(root / "evidence.sqlite"))
    conn.execute("DROP TRIGGER records_no_update")
    conn.commit()
    conn.close()
    rep = verify_store(root)  # on main: a warning only, rc 0
    assert not rep.ok and "records_no_update" in rep.message
    assert rep.evidence.problems[0].code == "trigger_missing"


def _forge_body(reg_path: Path, journal_too: bool) -> None:
    """Insert a validly hashed other body and publish it (optionally also
    appending a correctly chained journal row for the forged writes)."""
    body = declared_body()
    forged = body.replace(type(body.G)("G", dict(body.G.data, forged=True), body.G.provenance, body.G.bound_config))
    conn = sqlite3.connect(str(reg_path))
    kid = conn.execute("SELECT knowledge_id FROM publications ORDER BY seq DESC LIMIT 1").fetchone()[0]
    ops = [["INSERT OR IGNORE INTO bodies(body_id, config_id, snapshot_json, created_at) VALUES (?,?,?,?)",
            [forged.body_id, forged.config_id, canonical_json(forged.to_json()), "2026-01-01T00:00:00Z"]],
           ["INSERT INTO publications(body_id, knowledge_id, parent_body_id, published_at, boundary, "
            "candidate_ids_json, note) VALUES (?,?,?,?,?,?,?)",
            [forged.body_id, kid, body.body_id, "2026-01-01T00:00:01Z", "between_episodes", "[]", "forged"]]]
    for sql, params in ops:
        conn.execute(sql, params)
    if journal_too:
        seq, prev = conn.execute("SELECT seq, chain_hash FROM journal ORDER BY seq DESC LIMIT 1").fetchone()
        oj = canonical_json(ops)
        chain = sha256_hex(bytes.fromhex(prev) + bytes.fromhex(sha256_hex(oj)))
        conn.execute("INSERT INTO journal VALUES (?,?,?,?)", (seq + 1, oj, prev, chain))
    conn.commit()
    conn.close()


@pytest.mark.parametrize("journal_too", [False, True])
def test_a_forged_body_in_the_registry_fails_verification(tmp_path, journal_too):
    root = tmp_path / "store"
    with _store(root) as st:
        honest = st.registry.head()[0]
    _forge_body(root / "registry.sqlite", journal_too)
    with Registry.open(root / "registry.sqlite", verify=False) as reg:
        assert reg.head()[0] != honest  # the forgery took: a new published head, validly content-hashed
    rep = verify_store(root)  # on main: rc 0
    assert not rep.ok
    assert ("differ from the write journal" if not journal_too else "after its last evidence anchor") in rep.message
    with pytest.raises(StoreTampered if journal_too else RegistryError, match="anchor" if journal_too else "journal"):
        Store.open(root)


def test_a_deleted_or_rolled_back_registry_fails_verification(tmp_path):
    root = tmp_path / "store"
    _store(root).close()
    reg = root / "registry.sqlite"
    saved = reg.read_bytes()
    reg.unlink()  # on main: verify passed, and Store.open made a fresh, empty registry
    rep = verify_store(root)
    assert not rep.ok and "registry.sqlite is missing" in rep.message
    with pytest.raises(StoreError, match="registry.sqlite"):
        Store.open(root, create=True)
    assert not reg.exists()
    # replaced by a fresh, empty (valid) registry: behind its anchors
    Registry.open(reg, create=True).close()
    rep = verify_store(root)
    assert not rep.ok and "anchor" in rep.message
    reg.write_bytes(saved)
    assert verify_store(root).ok


def test_a_crash_between_anchor_and_registry_commit_is_recovered_openly(tmp_path):
    root = tmp_path / "store"
    _store(root).close()
    with Store.open(root) as st:
        # the anchor commits, then the process dies before the registry COMMIT
        st.registry.anchor({"journal_seq": st.registry.journal_head()[0] + 1, "journal_head": "ab" * 32})
    assert not verify_store(root).ok  # read-only verify reports the disagreement
    with Store.open(root) as st:  # a writer records the orphan as void and re-anchors
        last = st.evidence.latest("registry_anchor")
        assert "voids" in last.content and "never committed" in last.content["note"]
    assert verify_store(root).ok
    # an orphan followed by a further write of the same journal seq (a writer that never reopened)
    with Store.open(root) as st:
        st.registry.anchor({"journal_seq": st.registry.journal_head()[0] + 1, "journal_head": "cd" * 32})
        st.registry.begin_episode("ep_after_crash")
    assert verify_store(root).ok


def test_show_warns_on_a_missing_middle_record(tmp_path, capsys):
    from rich.console import Console

    root = tmp_path / "store"
    _store(root, publish=False).close()
    _raw(root / "evidence.sqlite", "DELETE FROM records WHERE seq=3")
    out = Console(file=open(os.devnull, "w"), width=200)
    err_file = tmp_path / "err.txt"
    with open(err_file, "w") as f:
        rc = evidence_show(root, console=out, err_console=Console(file=f, width=300))
    assert rc == 1  # on main: listed without a word, rc 0
    err = err_file.read_text()
    assert "WARNING" in err and "expected seq 3" in err


# ----------------------------------------------------------------- deleting only what we made


def test_remove_store_refuses_an_unmarked_folder_and_keeps_foreign_files(tmp_path):
    user = tmp_path / "photos"
    user.mkdir()
    (user / "holiday.jpg").write_bytes(b"\xff\xd8 precious")
    with pytest.raises(NotAStore):
        remove_store(user)
    assert (user / "holiday.jpg").read_bytes() == b"\xff\xd8 precious"
    root = tmp_path / "store"
    _store(root, n=1).close()
    (root / "notes.txt").write_text("mine")
    remove_store(root)
    assert sorted(p.name for p in root.iterdir()) == ["notes.txt"]


# ----------------------------------------------------------------- concurrency

CREATOR = textwrap.dedent(r"""
    import os, sys, time
    from knowbody_jax.store import Store
    root, gate, k = sys.argv[1], sys.argv[2], int(sys.argv[3])
    open(f"{gate}.ready{k}", "w").close()  # imported and waiting
    while not os.path.exists(gate):
        time.sleep(0.0005)
    with Store.open(root, create=True) as st:
        st.evidence.append("note", {"creator": k})
    print("ok", k)
""")


def test_fifty_concurrent_creators_of_one_store_all_succeed(tmp_path):
    script = tmp_path / "creator.py"
    script.write_text(CREATOR)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    n_rounds, n = 1, 50  # 50 creators racing to create one store (on main: 2-5 of 40 crash)
    failures = []
    for r in range(n_rounds):
        root, gate = tmp_path / f"store{r}", tmp_path / f"gate{r}"
        procs = [subprocess.Popen([sys.executable, str(script), str(root), str(gate), str(k)], env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for k in range(n)]
        deadline = time.monotonic() + 240
        while len(list(tmp_path.glob(f"gate{r}.ready*"))) < n:  # every creator is past its imports
            assert time.monotonic() < deadline and all(p.poll() is None for p in procs)
            time.sleep(0.01)
        gate.touch()  # go: all of them race to create the same store
        for p in procs:
            out, err = p.communicate(timeout=240)
            if p.returncode != 0:
                failures.append(err.strip().splitlines()[-1] if err.strip() else f"rc {p.returncode}")
        rep = verify_store(root)
        assert rep.ok, rep.message
        with Store.open(root) as st:
            assert sorted(rec.content["creator"] for rec in st.evidence.find(kind="note")) == list(range(n))
        assert not list(root.glob(".*.tmp")), "temporary files left behind"
    assert failures == []
