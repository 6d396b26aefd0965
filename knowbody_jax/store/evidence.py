"""Evidence E: an append-only, immutable, content-addressed, hash-chained log.

Paper, appendix "Representations and Model-Facing Contracts" (table "Stores
and Lifetimes"): E holds immutable observations, requested / planned /
achieved motion, receipts, outcomes, reviews and source hashes; it is never
rewritten, and a later interpretation appends a new record citing the
original (section "Evidence Interpretation and Episode State").

Storage
-------
One SQLite database in WAL mode (``synchronous=FULL``; a file path, nothing to
start) plus a ``BlobStore`` for images (PNG) and arrays (``.npy``). Table
``records`` has one row per record:

``seq`` (1, 2, ... without gaps), ``record_id``, ``kind``, ``episode_id``,
``observation_id``, ``created_at`` (ISO 8601 UTC), ``content_json``
(canonical JSON), ``content_sha256``, ``blobs_json`` (name -> BlobRef, each
with the blob's sha256), ``source_ids_json``, ``record_sha256``,
``prev_chain_hash`` and ``chain_hash``.

Hashes
------
- ``content_sha256 = sha256(content_json)``.
- ``record_sha256 = sha256(canonical_json(header))`` where ``header`` holds
  the format version, seq, kind, episode and observation ids, created time,
  content hash, blob refs (with their sha256) and source ids. The record id is
  ``"ev_" + record_sha256[:24]``: stable (it is a function of the record) and
  unique (seq is part of the header).
- ``chain_hash = sha256(bytes(prev_chain_hash) || bytes(record_sha256))``
  with ``prev_chain_hash`` of the first record = 64 zeros. A ``meta`` row
  holds the record count and head chain hash, updated in the same
  transaction, so deleting the tail without also editing meta is detected;
  a fully rewritten suffix is only detectable against a head recorded
  elsewhere (``verify(expected_head=...)``; ``knowbody run`` writes the head
  into ``summary.json`` as ``evidence_head``, and ``knowbody evidence verify
  --expected-head H`` checks it). The chain has no key: it detects edits, not
  a forger who rewrites the whole history and every copy of its head.

Appends
-------
One record is one ``BEGIN IMMEDIATE`` transaction; blob files are written and
fsynced before the row commits, so a crash loses at most the record in
flight (its blobs become harmless orphans). There is no update or delete API,
and triggers make the database itself refuse UPDATE/DELETE on records. Every
cited source id must name an earlier record. ``EvidenceStore.open`` verifies
the whole log by default and raises ``TamperedEvidence`` naming the first bad
record; a dropped trigger fails verification.

Opening
-------
A new log is built in a private temporary file and linked into place
(``atomic.create_sqlite_exclusive``), so concurrent creators never see a
half-made file. An existing file is never given a schema: an empty, foreign or
other-format file raises ``NotAnEvidenceStore`` and is left untouched.
``readonly=True`` opens with SQLite's ``mode=ro`` (verification and listing).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
import re
import sqlite3
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from knowbody_jax.store.atomic import check_database_file, connect, create_sqlite_exclusive, schema_facts
from knowbody_jax.store.blobs import BlobRef, BlobStore
from knowbody_jax.store.canonical import canonical_json, sha256_hex

__all__ = [
    "EvidenceStore",
    "Record",
    "VerifyReport",
    "Problem",
    "TamperedEvidence",
    "EvidenceError",
    "MissingSource",
    "RecordNotFound",
    "NotAnEvidenceStore",
    "KNOWN_KINDS",
    "GENESIS_HASH",
    "FORMAT_VERSION",
]

FORMAT_VERSION = 1
GENESIS_HASH = "0" * 64
ID_PREFIX = "ev_"
ID_HEX_LEN = 24

#: Kinds the harness uses (the vocabulary is open: any ``[a-z][a-z0-9_]*``).
KNOWN_KINDS = frozenset({
    "task", "observation", "request", "plan", "rejection", "achieved_motion",
    "execution_status", "outcome", "review", "claim", "interpretation",
    "measurement", "query", "state_update", "body_candidate", "validation",
    "publication", "note", "registry_anchor",
})
_KIND_RE = re.compile(r"^[a-z][a-z0-9_]{0,63}$")
_NAME_RE = re.compile(r"^[A-Za-z0-9_.:-]{1,128}$")


class EvidenceError(Exception):
    """Base class of evidence-store errors."""


class NotAnEvidenceStore(EvidenceError):
    """The file is empty, not SQLite, another database, or another format version."""


class MissingSource(EvidenceError, ValueError):
    """A cited source id does not name an existing (earlier) record."""


class RecordNotFound(EvidenceError, KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else "record not found"


@dataclasses.dataclass(frozen=True)
class Problem:
    """One verification finding; ``record_id`` is None for log-level findings."""

    seq: int | None
    record_id: str | None
    code: str
    message: str

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class VerifyReport:
    path: str
    ok: bool
    n_records: int
    head_seq: int
    head_chain_hash: str
    mode: str
    blobs_checked: int
    problems: tuple[Problem, ...]
    warnings: tuple[str, ...] = ()

    @property
    def first_bad(self) -> Problem | None:
        return self.problems[0] if self.problems else None

    @property
    def first_bad_record_id(self) -> str | None:
        p = self.first_bad
        return None if p is None else p.record_id

    @property
    def message(self) -> str:
        if self.ok:
            return (f"{self.n_records} records intact; chain head {self.head_chain_hash[:16]}...; "
                    f"{self.blobs_checked} blobs checked ({self.mode})")
        p = self.problems[0]
        where = f"record {p.record_id} (seq {p.seq})" if p.record_id else "the log"
        return f"first bad: {where}: {p.message}"

    def to_json(self) -> dict:
        return {
            "path": self.path, "ok": self.ok, "n_records": self.n_records,
            "head_seq": self.head_seq, "head_chain_hash": self.head_chain_hash,
            "mode": self.mode, "blobs_checked": self.blobs_checked,
            "first_bad_record_id": self.first_bad_record_id, "message": self.message,
            "problems": [p.to_json() for p in self.problems], "warnings": list(self.warnings),
        }


class TamperedEvidence(EvidenceError):
    """The log fails verification; ``record_id`` names the first bad record."""

    def __init__(self, report: VerifyReport):
        self.report = report
        self.record_id = report.first_bad_record_id
        self.seq = report.first_bad.seq if report.first_bad else None
        super().__init__(f"evidence store {report.path} failed verification: {report.message}")


@dataclasses.dataclass(frozen=True)
class Record:
    """One immutable evidence record (``content`` is a fresh parse per read)."""

    record_id: str
    seq: int
    kind: str
    episode_id: str | None
    observation_id: str | None
    created_at: str
    content: Any
    content_sha256: str
    blobs: Mapping[str, BlobRef]
    source_ids: tuple[str, ...]
    record_sha256: str
    prev_chain_hash: str
    chain_hash: str

    @property
    def evidence_id(self) -> str:  # the paper's field name
        return self.record_id

    def to_json(self, with_hashes: bool = True) -> dict:
        """The model-facing record (paper listing "task and evidence records")."""
        d = {
            "evidence_id": self.record_id,
            "seq": self.seq,
            "kind": self.kind,
            "episode_id": self.episode_id,
            "observation_id": self.observation_id,
            "created_at": self.created_at,
            "value": self.content,
            "source_ids": list(self.source_ids),
            "blobs": {k: v.to_json() for k, v in sorted(self.blobs.items())},
        }
        if with_hashes:
            d.update(content_sha256=self.content_sha256, record_sha256=self.record_sha256,
                     prev_chain_hash=self.prev_chain_hash, chain_hash=self.chain_hash)
        return d


def _header(seq, kind, episode_id, observation_id, created_at, content_sha256, blobs_json, source_ids):
    return {
        "v": FORMAT_VERSION,
        "seq": seq,
        "kind": kind,
        "episode_id": episode_id,
        "observation_id": observation_id,
        "created_at": created_at,
        "content_sha256": content_sha256,
        "blobs": blobs_json,
        "source_ids": list(source_ids),
    }


def _chain(prev_hex: str, record_hex: str) -> str:
    return sha256_hex(bytes.fromhex(prev_hex) + bytes.fromhex(record_hex))


def _now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="microseconds").replace("+00:00", "Z")


_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (
    key TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS records (
    seq INTEGER PRIMARY KEY,
    record_id TEXT NOT NULL UNIQUE,
    kind TEXT NOT NULL,
    episode_id TEXT,
    observation_id TEXT,
    created_at TEXT NOT NULL,
    content_json TEXT NOT NULL,
    content_sha256 TEXT NOT NULL,
    blobs_json TEXT NOT NULL,
    source_ids_json TEXT NOT NULL,
    record_sha256 TEXT NOT NULL,
    prev_chain_hash TEXT NOT NULL,
    chain_hash TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS records_episode ON records(episode_id, seq);
CREATE INDEX IF NOT EXISTS records_kind ON records(kind, seq);
CREATE INDEX IF NOT EXISTS records_observation ON records(observation_id, seq);
CREATE TABLE IF NOT EXISTS citations (
    record_id TEXT NOT NULL,
    source_id TEXT NOT NULL,
    PRIMARY KEY (source_id, record_id)
);
CREATE TRIGGER IF NOT EXISTS records_no_update BEFORE UPDATE ON records
BEGIN SELECT RAISE(ABORT, 'evidence is append-only: records cannot be updated'); END;
CREATE TRIGGER IF NOT EXISTS records_no_delete BEFORE DELETE ON records
BEGIN SELECT RAISE(ABORT, 'evidence is append-only: records cannot be deleted'); END;
CREATE TRIGGER IF NOT EXISTS citations_no_update BEFORE UPDATE ON citations
BEGIN SELECT RAISE(ABORT, 'evidence is append-only: citations cannot be updated'); END;
CREATE TRIGGER IF NOT EXISTS citations_no_delete BEFORE DELETE ON citations
BEGIN SELECT RAISE(ABORT, 'evidence is append-only: citations cannot be deleted'); END;
"""
_TABLES = ("meta", "records", "citations")
_TRIGGERS = ("records_no_update", "records_no_delete", "citations_no_update", "citations_no_delete")
_COLS = ("seq, record_id, kind, episode_id, observation_id, created_at, content_json, content_sha256, "
         "blobs_json, source_ids_json, record_sha256, prev_chain_hash, chain_hash")


class EvidenceStore:
    """Append-only evidence log at ``path`` with blobs under ``blob_dir``.

    Use ``EvidenceStore.open(path, create=True)``; the default blob directory
    is ``<path's folder>/blobs``. One instance per thread; several processes
    may append to the same file (appends serialize on SQLite's write lock).
    """

    def __init__(self, path: Path, blob_dir: Path, conn: sqlite3.Connection):
        self.path = path
        self.blobs = BlobStore(blob_dir)
        self._conn = conn

    # -- opening ---------------------------------------------------------
    @classmethod
    def open(cls, path: str | os.PathLike, *, create: bool = False, verify: bool | str = True,
             blob_dir: str | os.PathLike | None = None, timeout_s: float = 30.0,
             readonly: bool = False) -> EvidenceStore:
        """Open (or with ``create=True`` create) the log at ``path``.

        ``verify``: ``True`` / ``"full"`` checks every record, the chain and
        every blob's hash; ``"chain"`` checks records and the chain and that
        blob files exist with the recorded size; ``False`` skips it. Raises
        ``TamperedEvidence`` (naming the first bad record) when a check fails,
        ``FileNotFoundError`` when the log is absent and ``create`` is false,
        ``NotAnEvidenceStore`` when the file is empty, not SQLite, another
        database, or another format version (the file is left untouched:
        a schema is only ever written into a file this call created).
        ``readonly``: open with SQLite's ``mode=ro`` (``verify`` / ``show``
        never write); appends then fail.
        """
        path = Path(path)
        if not path.exists():
            if not create or readonly:
                raise FileNotFoundError(f"no evidence store at {path} (pass create=True to make one)")
            create_sqlite_exclusive(path, _init_schema)
        check_database_file(path, "evidence store", NotAnEvidenceStore)
        try:
            conn = connect(path, readonly=readonly, timeout_s=timeout_s)
            if not readonly:
                conn.execute("PRAGMA synchronous=FULL")
            _check_schema(conn, path)
        except sqlite3.OperationalError as e:  # locked, unreadable, a read-only folder without -shm ...
            raise EvidenceError(f"cannot open the evidence store {path}: {e}") from e
        except sqlite3.DatabaseError as e:  # "file is not a database", malformed
            raise NotAnEvidenceStore(f"{path} is not a knowbody evidence store ({e}); it was left as it is") from e
        store = cls(path, Path(blob_dir) if blob_dir is not None else path.parent / "blobs", conn)
        if verify:
            report = store.verify(mode="full" if verify is True else str(verify))
            if not report.ok:
                conn.close()
                raise TamperedEvidence(report)
        return store

    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> EvidenceStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _meta(self, key: str) -> str | None:
        row = self._conn.execute("SELECT value FROM meta WHERE key=?", (key,)).fetchone()
        return None if row is None else row[0]

    # -- appending -------------------------------------------------------
    def append(self, kind: str, content: Any, *, episode_id: str | None = None,
               observation_id: str | None = None, source_ids: Iterable[str] = (),
               images: Mapping[str, Any] | None = None, image_color: str = "rgb",
               arrays: Mapping[str, Any] | None = None,
               created_at: str | None = None) -> Record:
        """Append one record; returns it as stored.

        ``content``: any canonical-JSON-able value (small; put pixels and big
        arrays in ``images`` / ``arrays``, name -> array). ``images`` are
        uint8/uint16 (H, W[, C]) with channel order ``image_color``.
        ``source_ids`` must name existing records (``MissingSource``
        otherwise); an ``interpretation`` must cite at least one.
        """
        if not isinstance(kind, str) or not _KIND_RE.match(kind):
            raise ValueError(f"kind must match [a-z][a-z0-9_]*, got {kind!r}")
        for label, v in (("episode_id", episode_id), ("observation_id", observation_id)):
            if v is not None and (not isinstance(v, str) or not v):
                raise ValueError(f"{label} must be a non-empty string or None, got {v!r}")
        srcs = tuple(source_ids)
        for s in srcs:
            if not isinstance(s, str):
                raise TypeError(f"source ids must be strings, got {s!r}")
        if len(set(srcs)) != len(srcs):
            raise ValueError(f"duplicate source ids: {list(srcs)}")
        if kind == "interpretation" and not srcs:
            raise ValueError("an interpretation must cite the record(s) it interprets (source_ids)")
        content_json = canonical_json(content)
        names = list((images or {}).keys()) + list((arrays or {}).keys())
        if len(set(names)) != len(names):
            raise ValueError(f"blob names must be unique across images and arrays: {names}")
        for n in names:
            if not isinstance(n, str) or not _NAME_RE.match(n):
                raise ValueError(f"blob name must match [A-Za-z0-9_.:-]+, got {n!r}")
        if srcs:  # cheap early check; re-checked inside the transaction
            self._check_sources(srcs)

        # Blobs first, durably, outside the transaction: orphans are harmless.
        refs: dict[str, BlobRef] = {}
        for name, img in (images or {}).items():
            refs[name] = self.blobs.put_image(img, color=image_color)
        for name, arr in (arrays or {}).items():
            refs[name] = self.blobs.put_array(np.asarray(arr))
        blobs_json = {k: refs[k].to_json() for k in sorted(refs)}
        content_sha = sha256_hex(content_json)
        created = created_at if created_at is not None else _now_iso()
        if not isinstance(created, str) or not created:
            raise ValueError(f"created_at must be an ISO 8601 string, got {created!r}")

        conn = self._conn
        conn.execute("BEGIN IMMEDIATE")
        try:
            if srcs:
                self._check_sources(srcs)
            row = conn.execute("SELECT seq, chain_hash FROM records ORDER BY seq DESC LIMIT 1").fetchone()
            seq, prev = (1, GENESIS_HASH) if row is None else (row[0] + 1, row[1])
            header = _header(seq, kind, episode_id, observation_id, created, content_sha, blobs_json, srcs)
            record_sha = sha256_hex(canonical_json(header))
            record_id = ID_PREFIX + record_sha[:ID_HEX_LEN]
            chain = _chain(prev, record_sha)
            conn.execute(
                f"INSERT INTO records ({_COLS}) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (seq, record_id, kind, episode_id, observation_id, created, content_json, content_sha,
                 canonical_json(blobs_json), canonical_json(list(srcs)), record_sha, prev, chain))
            conn.executemany("INSERT INTO citations(record_id, source_id) VALUES (?, ?)",
                             [(record_id, s) for s in srcs])
            conn.execute("UPDATE meta SET value=? WHERE key='count'", (str(seq),))
            conn.execute("UPDATE meta SET value=? WHERE key='head'", (chain,))
            self._commit()
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise
        return Record(record_id, seq, kind, episode_id, observation_id, created, json.loads(content_json),
                      content_sha, dict(refs), srcs, record_sha, prev, chain)

    def _commit(self) -> None:
        self._conn.execute("COMMIT")

    def _check_sources(self, srcs: tuple[str, ...]) -> None:
        q = ",".join("?" * len(srcs))
        found = {r[0] for r in self._conn.execute(f"SELECT record_id FROM records WHERE record_id IN ({q})", srcs)}
        missing = [s for s in srcs if s not in found]
        if missing:
            raise MissingSource(f"source id(s) not in the evidence store {self.path}: {missing}; "
                                "a record can only cite records appended before it")

    def interpret(self, original_id: str | Iterable[str], content: Any, **kwargs) -> Record:
        """Append an ``interpretation`` citing the original record(s)."""
        ids = (original_id,) if isinstance(original_id, str) else tuple(original_id)
        extra = tuple(kwargs.pop("source_ids", ()))
        if "episode_id" not in kwargs or "observation_id" not in kwargs:
            first = self.get(ids[0])
            kwargs.setdefault("episode_id", first.episode_id)
            kwargs.setdefault("observation_id", first.observation_id)
        return self.append("interpretation", content, source_ids=ids + extra, **kwargs)

    # -- reading ---------------------------------------------------------
    def _row_to_record(self, row, check: bool = True) -> Record:
        (seq, record_id, kind, episode_id, observation_id, created, content_json, content_sha,
         blobs_json, source_ids_json, record_sha, prev, chain) = row
        if check:
            bad = _row_problem(row)
            if bad is not None:
                report = VerifyReport(str(self.path), False, -1, -1, "", "read", 0,
                                      (Problem(seq, record_id, bad[0], bad[1]),))
                raise TamperedEvidence(report)
        blobs = {k: BlobRef.from_json(v) for k, v in json.loads(blobs_json).items()}
        return Record(record_id, seq, kind, episode_id, observation_id, created, json.loads(content_json),
                      content_sha, blobs, tuple(json.loads(source_ids_json)), record_sha, prev, chain)

    def get(self, record_id: str) -> Record:
        """The record with this id (its hashes rechecked); ``RecordNotFound`` if absent."""
        row = self._conn.execute(f"SELECT {_COLS} FROM records WHERE record_id=?", (record_id,)).fetchone()
        if row is None:
            raise RecordNotFound(f"no evidence record {record_id!r} in {self.path}")
        return self._row_to_record(row)

    def __contains__(self, record_id: object) -> bool:
        return self._conn.execute("SELECT 1 FROM records WHERE record_id=?", (record_id,)).fetchone() is not None

    def __len__(self) -> int:
        return self._conn.execute("SELECT COUNT(*) FROM records").fetchone()[0]

    def __iter__(self) -> Iterator[Record]:
        return iter(self.find())

    def find(self, *, kind: str | None = None, episode: str | None = None, observation: str | None = None,
             after_seq: int = 0, limit: int | None = None) -> list[Record]:
        """Records matching every given filter, in append order (indexed)."""
        where, args = ["seq > ?"], [int(after_seq)]
        for col, v in (("kind", kind), ("episode_id", episode), ("observation_id", observation)):
            if v is not None:
                where.append(f"{col} = ?")
                args.append(v)
        sql = f"SELECT {_COLS} FROM records WHERE {' AND '.join(where)} ORDER BY seq"
        if limit is not None:
            sql += " LIMIT ?"
            args.append(int(limit))
        return [self._row_to_record(r) for r in self._conn.execute(sql, args)]

    def by_episode(self, episode_id: str) -> list[Record]:
        return self.find(episode=episode_id)

    def by_kind(self, kind: str) -> list[Record]:
        return self.find(kind=kind)

    def by_observation(self, observation_id: str) -> list[Record]:
        return self.find(observation=observation_id)

    def cited_by(self, record_id: str) -> list[Record]:
        """Records that cite ``record_id`` (e.g. its later interpretations)."""
        rows = self._conn.execute(
            f"SELECT {', '.join('r.' + c.strip() for c in _COLS.split(','))} FROM citations c "
            "JOIN records r ON r.record_id = c.record_id WHERE c.source_id = ? ORDER BY r.seq", (record_id,))
        return [self._row_to_record(r) for r in rows]

    def latest(self, kind: str | None = None) -> Record | None:
        """The last record (of ``kind`` if given), or None."""
        sql = f"SELECT {_COLS} FROM records" + (" WHERE kind = ?" if kind is not None else "")
        row = self._conn.execute(sql + " ORDER BY seq DESC LIMIT 1", () if kind is None else (kind,)).fetchone()
        return None if row is None else self._row_to_record(row)

    def head(self) -> tuple[int, str]:
        """(seq, chain hash) of the last record; (0, GENESIS_HASH) when empty."""
        row = self._conn.execute("SELECT seq, chain_hash FROM records ORDER BY seq DESC LIMIT 1").fetchone()
        return (0, GENESIS_HASH) if row is None else (row[0], row[1])

    def load_blob(self, record: Record | str, name: str) -> np.ndarray:
        """Decode blob ``name`` of a record (image or array), hash-checked."""
        rec = self.get(record) if isinstance(record, str) else record
        if name not in rec.blobs:
            raise KeyError(f"record {rec.record_id} has no blob {name!r} (has {sorted(rec.blobs)})")
        return self.blobs.load(rec.blobs[name])

    load_image = load_blob
    load_array = load_blob

    # -- verification ----------------------------------------------------
    def verify(self, mode: str = "full", expected_head: str | None = None,
               max_problems: int = 100) -> VerifyReport:
        """Check every record, the chain, citations and blobs; never raises.

        ``mode``: ``"full"`` (hash every blob) or ``"chain"`` (blob presence
        and size only). ``expected_head``: a chain hash recorded elsewhere;
        the log must end exactly there (detects a rewritten, cut or extended
        history; without it a forger who recomputes every hash from some
        record on is not detectable: the chain has no key).
        """
        if mode not in ("full", "chain"):
            raise ValueError(f"mode must be 'full' or 'chain', got {mode!r}")
        # One read transaction: a consistent snapshot even while others append (WAL).
        own_tx = not self._conn.in_transaction
        if own_tx:
            self._conn.execute("BEGIN")
        try:
            return self._verify(mode, expected_head, max_problems)
        finally:
            if own_tx:
                self._conn.execute("COMMIT")

    def _verify(self, mode: str, expected_head: str | None, max_problems: int) -> VerifyReport:
        problems: list[Problem] = []
        warnings: list[str] = []

        def add(seq, rid, code, msg):
            if len(problems) < max_problems:
                problems.append(Problem(seq, rid, code, msg))

        prev = GENESIS_HASH
        expected_seq = 1
        seen: set[str] = set()
        cites: set[tuple[str, str]] = set()
        n = 0
        blobs_checked = 0
        last_seq = 0
        head_at: int | None = 0 if expected_head == GENESIS_HASH else None
        for row in self._conn.execute(f"SELECT {_COLS} FROM records ORDER BY seq"):
            n += 1
            seq, rid = row[0], row[1]
            last_seq = seq
            if seq != expected_seq:
                add(seq, rid, "sequence_gap",
                    f"expected seq {expected_seq}, found {seq}: records {expected_seq}..{seq - 1} are missing")
            expected_seq = seq + 1
            bad = _row_problem(row)
            if bad is not None:
                add(seq, rid, *bad)
            if row[11] != prev:
                add(seq, rid, "chain_broken",
                    f"prev_chain_hash {row[11][:16]}... does not continue the chain ({prev[:16]}...)")
            prev = row[12]
            if prev == expected_head:
                head_at = seq
            try:
                srcs = json.loads(row[9])
                blobs = json.loads(row[8])
            except (ValueError, TypeError):
                srcs, blobs = [], {}
            for s in srcs:
                if s not in seen:
                    add(seq, rid, "unknown_source", f"cites {s!r}, which is not an earlier record")
                cites.add((rid, s))
            for name, ref in (blobs.items() if isinstance(blobs, dict) else []):
                try:
                    msg = self.blobs.check(ref["sha256"], size=int(ref["size"]), full=(mode == "full"))
                except (KeyError, TypeError, ValueError) as e:
                    msg = f"malformed blob reference ({e})"
                blobs_checked += 1
                if msg is not None:
                    add(seq, rid, "blob_mismatch", f"blob {name!r}: {msg}")
            seen.add(rid)
        count, head = self._meta("count"), self._meta("head")
        if count != str(last_seq) or head != prev:
            add(None, None, "log_truncated",
                f"meta records {count} records ending at {str(head)[:16]}..., the log has {last_seq} "
                f"ending at {prev[:16]}... (records removed or meta edited)")
        if expected_head is not None and expected_head != prev:
            if head_at is not None:
                why = (f"the expected head is record seq {head_at}: {last_seq - head_at} record(s) were "
                       "appended after it")
            else:
                why = "the expected head is in no record: history was rewritten, cut or replaced"
            add(None, None, "head_mismatch",
                f"log ends at seq {last_seq} {prev[:16]}..., expected head {expected_head[:16]}...; {why}")
        stored_cites = set(self._conn.execute("SELECT record_id, source_id FROM citations"))
        if stored_cites != cites:
            extra = sorted(stored_cites - cites)[:3]
            lost = sorted(cites - stored_cites)[:3]
            add(None, None, "citation_index",
                f"citation index disagrees with records (extra {extra}, missing {lost})")
        have = {r[0] for r in self._conn.execute("SELECT name FROM sqlite_master WHERE type='trigger'")}
        for t in _TRIGGERS:
            if t not in have:
                add(None, None, "trigger_missing",
                    f"append-only trigger {t} was dropped (the database no longer refuses edits)")
        problems.sort(key=lambda p: (p.seq is None, p.seq or 0))
        return VerifyReport(str(self.path), not problems, n, last_seq, prev, mode, blobs_checked,
                            tuple(problems), tuple(warnings))


def _init_schema(conn: sqlite3.Connection) -> None:
    """The schema and meta rows of a new log (on a private file, see ``atomic``)."""
    conn.execute("BEGIN IMMEDIATE")
    for stmt in _split_sql(_SCHEMA):
        conn.execute(stmt)
    conn.execute("INSERT INTO meta(key, value) VALUES ('format', ?)", (str(FORMAT_VERSION),))
    conn.execute("INSERT INTO meta(key, value) VALUES ('count', '0')")
    conn.execute("INSERT INTO meta(key, value) VALUES ('head', ?)", (GENESIS_HASH,))
    conn.execute("COMMIT")


def _check_schema(conn: sqlite3.Connection, path: Path) -> None:
    """Refuse a database that is not a knowbody evidence log of this format."""
    try:
        _, missing, what, fmt = schema_facts(conn, _TABLES)
        if missing:
            raise NotAnEvidenceStore(f"{path} is {what}, not a knowbody evidence store (no table "
                                     f"{missing[0]!r}); it was left as it is")
        if fmt != str(FORMAT_VERSION):
            raise NotAnEvidenceStore(f"{path}: evidence format {fmt!r}, this code reads format {FORMAT_VERSION}; "
                                     "open it with the knowbody version that wrote it, or start a new store")
    except BaseException:
        conn.close()
        raise


def _row_problem(row) -> tuple[str, str] | None:
    """First self-consistency failure of one row: (code, message) or None."""
    (seq, record_id, kind, episode_id, observation_id, created, content_json, content_sha,
     blobs_json, source_ids_json, record_sha, prev, chain) = row
    if sha256_hex(content_json) != content_sha:
        return "content_hash", "content does not match its sha256"
    try:
        if canonical_json(json.loads(content_json)) != content_json:
            return "content_not_canonical", "content is not canonical JSON"
        blobs = json.loads(blobs_json)
        srcs = json.loads(source_ids_json)
    except (ValueError, TypeError) as e:
        return "malformed", f"stored JSON does not parse ({e})"
    header = _header(seq, kind, episode_id, observation_id, created, content_sha, blobs, srcs)
    if sha256_hex(canonical_json(header)) != record_sha:
        return "record_hash", "record fields do not match record_sha256"
    if record_id != ID_PREFIX + record_sha[:ID_HEX_LEN]:
        return "record_id", f"id does not match record_sha256 (expected {ID_PREFIX + record_sha[:ID_HEX_LEN]})"
    try:
        if _chain(prev, record_sha) != chain:
            return "chain_hash", "chain_hash is not sha256(prev_chain_hash || record_sha256)"
    except ValueError:
        return "chain_hash", "chain hashes are not hex"
    return None


def _split_sql(script: str) -> list[str]:
    """Split the schema into statements (triggers contain inner semicolons)."""
    out, buf = [], []
    for line in script.strip().splitlines():
        buf.append(line)
        text = "\n".join(buf).strip()
        if text.endswith(";") and (not text.upper().startswith("CREATE TRIGGER") or text.upper().endswith("END;")):
            out.append(text)
            buf = []
    if buf and "\n".join(buf).strip():
        out.append("\n".join(buf).strip())
    return out
