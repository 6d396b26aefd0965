"""Body registry: versioned body snapshots B_k = (C, G, R, D, V), episode pins,
and publication of body and rule candidates at episode boundaries.

Paper: eq. ``eq:body_representation`` (B_k = (C_k, G_k, R_k, D_k, V_k));
appendix "Harness Execution and Timescales" ("An episode pins (B_e, K_e) at
its start ... a replacement version is published only at an episode
boundary"); section "Dependency-Aware Revision" ("An installation or
camera-mode change instead establishes a new configuration, whose geometry is
not applied retrospectively to old observations").

Snapshots
---------
Each component is a ``BodyComponent``: a JSON mapping ``data`` (arrays as
``canonical.encode_array`` dicts or as blob references ``{"__blob__":
BlobRef}`` into the store's blob directory), a ``Provenance`` (seed
trajectory / declared hardware / independent measurement / later
interaction, with evidence source ids) and ``bound_config``: the
configuration id it was measured under (None = configuration-independent,
e.g. permanent finger geometry in the end-effector frame). Its version is
``"<name>-" + sha256(component)[:16]``. The configuration id is
``"cfg_" + sha256(C.data)[:16]``: any new installation or camera mode is a
new C and so a new configuration; a component bound to another configuration
cannot enter the body (``ConfigurationMismatch``) - old measurements are
never transformed into a new configuration. The body id is
``"body_" + sha256(canonical snapshot of C, G, R, D, V)[:24]`` (content only;
lineage lives in the registry tables).

Persistence (``DIR/registry.sqlite``, WAL)
-----------------------------------------
``bodies`` and ``knowledge`` (content-addressed snapshots, re-hashed on open),
``publications`` (the published head over time), ``episodes`` (each
episode's pin), ``candidates`` (body and rule candidates with their
validation verdict and fate), ``withholds`` (rules withheld, immediately
visible to the open episode, folded into the next published K), and
``journal``: one row per write transaction with the statements it ran and a
hash chain over them. ``verify`` replays the journal and requires it to
rebuild every table exactly; ``Store`` anchors each journal head in the
evidence chain (a ``registry_anchor`` record), so a forged, rolled-back or
deleted registry fails ``verify_store``. A new registry is built in a private
file and linked into place; an empty, foreign or other-format file raises
``NotARegistry`` and is left untouched.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
import re
import sqlite3
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from knowbody_jax.store.atomic import check_database_file, connect, create_sqlite_exclusive, schema_facts
from knowbody_jax.store.blobs import BlobRef, BlobStore
from knowbody_jax.store.canonical import (
    canonical_json,
    content_hash,
    decode_array,
    is_encoded_array,
    normalize,
    sha256_hex,
)
from knowbody_jax.store.knowledge import Knowledge, Rule, RuleStatus

__all__ = [
    "COMPONENTS",
    "PROVENANCE_KINDS",
    "Provenance",
    "BodyComponent",
    "Body",
    "EpisodePin",
    "BoundaryReport",
    "Registry",
    "RegistryError",
    "NotARegistry",
    "ConfigurationMismatch",
    "EpisodeOpen",
    "NoPublishedBody",
    "config_id_of",
    "blob_field",
    "decode_field",
]

COMPONENTS = ("C", "G", "R", "D", "V")
PROVENANCE_KINDS = ("seed_trajectory", "declared_hardware", "independent_measurement", "later_interaction",
                    "oracle_ground_truth")
BLOB_TAG = "__blob__"
_ID_RE = re.compile(r"^[A-Za-z0-9_.:-]{1,128}$")


class RegistryError(Exception):
    pass


class NotARegistry(RegistryError):
    """The file is empty, not SQLite, another database, or another format version."""


class ConfigurationMismatch(RegistryError, ValueError):
    """A component measured under one configuration offered to another."""


class EpisodeOpen(RegistryError):
    """Publication was attempted inside an episode (only boundaries publish)."""


class NoPublishedBody(RegistryError):
    pass


def _now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="microseconds").replace("+00:00", "Z")


@dataclasses.dataclass(frozen=True)
class Provenance:
    """Where a component came from (``kind`` in PROVENANCE_KINDS)."""

    kind: str
    source_ids: tuple[str, ...] = ()
    note: str = ""
    details: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.kind not in PROVENANCE_KINDS:
            raise ValueError(f"provenance kind must be one of {PROVENANCE_KINDS}, got {self.kind!r}")
        object.__setattr__(self, "source_ids", tuple(self.source_ids))
        object.__setattr__(self, "details", normalize(dict(self.details)))

    def to_json(self) -> dict:
        return {"kind": self.kind, "source_ids": list(self.source_ids), "note": self.note,
                "details": self.details}

    @classmethod
    def from_json(cls, d: Mapping) -> Provenance:
        return cls(d["kind"], tuple(d.get("source_ids", ())), d.get("note", ""), d.get("details", {}))


def blob_field(ref: BlobRef) -> dict:
    """A component-data value that refers to a blob (big arrays)."""
    return {BLOB_TAG: ref.to_json()}


def _is_blob_field(v: Any) -> bool:
    return isinstance(v, Mapping) and set(v.keys()) == {BLOB_TAG}


def decode_field(value: Any, blobs: BlobStore | None = None) -> Any:
    """Turn an encoded array or blob reference back into an ndarray (other
    values are returned unchanged)."""
    if is_encoded_array(value):
        return decode_array(value)
    if _is_blob_field(value):
        if blobs is None:
            raise RegistryError("a blob reference needs the store's BlobStore to decode")
        return blobs.load(BlobRef.from_json(value[BLOB_TAG]))
    return value


def _walk_blob_refs(obj: Any) -> Iterable[dict]:
    if _is_blob_field(obj):
        yield obj[BLOB_TAG]
    elif isinstance(obj, Mapping):
        for v in obj.values():
            yield from _walk_blob_refs(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _walk_blob_refs(v)


@dataclasses.dataclass(frozen=True)
class BodyComponent:
    """One of C, G, R, D, V with its own version and provenance."""

    name: str
    data: Mapping[str, Any]
    provenance: Provenance
    bound_config: str | None = None

    def __post_init__(self):
        if self.name not in COMPONENTS:
            raise ValueError(f"component name must be one of {COMPONENTS}, got {self.name!r}")
        if not isinstance(self.data, Mapping):
            raise TypeError(f"component {self.name} data must be a mapping, got {type(self.data).__name__}")
        object.__setattr__(self, "data", normalize(dict(self.data)))
        if self.name == "C" and self.bound_config is not None:
            raise ValueError("C defines the configuration; it is not bound to one")

    def to_json(self) -> dict:
        return {"name": self.name, "data": self.data, "provenance": self.provenance.to_json(),
                "bound_config": self.bound_config}

    @classmethod
    def from_json(cls, d: Mapping) -> BodyComponent:
        return cls(d["name"], d["data"], Provenance.from_json(d["provenance"]), d.get("bound_config"))

    @property
    def version(self) -> str:
        return f"{self.name}-{content_hash(self.to_json())[:16]}"

    def get(self, key: str, blobs: BlobStore | None = None) -> Any:
        """``data[key]`` with arrays decoded."""
        return decode_field(self.data[key], blobs)


def config_id_of(C: BodyComponent | Mapping) -> str:
    """Configuration id: a content hash of C's data (installation, declared
    chain, camera acquisition modes)."""
    data = C.data if isinstance(C, BodyComponent) else normalize(dict(C))
    return "cfg_" + content_hash(data)[:16]


@dataclasses.dataclass(frozen=True)
class Body:
    """A body snapshot B = (C, G, R, D, V)."""

    C: BodyComponent
    G: BodyComponent
    R: BodyComponent
    D: BodyComponent
    V: BodyComponent

    def __post_init__(self):
        for name in COMPONENTS:
            comp = getattr(self, name)
            if not isinstance(comp, BodyComponent) or comp.name != name:
                raise ValueError(f"field {name} must hold the {name} component, got "
                                 f"{getattr(comp, 'name', type(comp).__name__)}")
        cfg = self.config_id
        for name in COMPONENTS[1:]:
            comp = getattr(self, name)
            if comp.bound_config is not None and comp.bound_config != cfg:
                raise ConfigurationMismatch(
                    f"component {name} was measured under configuration {comp.bound_config}, but this "
                    f"body's configuration is {cfg}; a new installation or camera mode needs its own "
                    f"{name} (old observations are not transformed into a new configuration)")

    @property
    def config_id(self) -> str:
        return config_id_of(self.C)

    @property
    def component_versions(self) -> dict[str, str]:
        return {n: getattr(self, n).version for n in COMPONENTS}

    @property
    def provenance(self) -> dict[str, Provenance]:
        return {n: getattr(self, n).provenance for n in COMPONENTS}

    def to_json(self) -> dict:
        return {n: getattr(self, n).to_json() for n in COMPONENTS}

    @classmethod
    def from_json(cls, d: Mapping) -> Body:
        return cls(**{n: BodyComponent.from_json(d[n]) for n in COMPONENTS})

    @property
    def body_id(self) -> str:
        return "body_" + content_hash(self.to_json())[:24]

    def replace(self, *components: BodyComponent) -> Body:
        """A new body with some components replaced (same configuration
        unless C is among them)."""
        kw = {c.name: c for c in components}
        return dataclasses.replace(self, **kw)

    def changed_components(self, other: Body) -> tuple[str, ...]:
        """Names of components whose versions differ from ``other``."""
        a, b = self.component_versions, other.component_versions
        return tuple(n for n in COMPONENTS if a[n] != b[n])

    def blob_refs(self) -> list[dict]:
        out = []
        for n in COMPONENTS:
            out.extend(_walk_blob_refs(getattr(self, n).data))
        return out


@dataclasses.dataclass(frozen=True)
class EpisodePin:
    """The body and knowledge an episode uses, fixed at its start."""

    episode_id: str
    body_id: str
    knowledge_id: str
    config_id: str
    component_versions: Mapping[str, str]
    begun_at: str
    ended_at: str | None = None

    @property
    def is_open(self) -> bool:
        return self.ended_at is None

    def to_json(self) -> dict:
        return dataclasses.asdict(self) | {"component_versions": dict(self.component_versions)}


@dataclasses.dataclass(frozen=True)
class BoundaryReport:
    """What an episode boundary published."""

    boundary: str
    published_body_id: str | None
    published_knowledge_id: str | None
    published: tuple[str, ...]
    rejected: tuple[str, ...]
    superseded: tuple[str, ...]
    changed_components: tuple[str, ...]
    rules_needing_revalidation: tuple[str, ...]
    notes: tuple[str, ...] = ()


_SCHEMA = [
    """CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)""",
    """CREATE TABLE IF NOT EXISTS journal (
        seq INTEGER PRIMARY KEY, ops_json TEXT NOT NULL, prev_hash TEXT NOT NULL, chain_hash TEXT NOT NULL)""",
    """CREATE TABLE IF NOT EXISTS bodies (
        body_id TEXT PRIMARY KEY, config_id TEXT NOT NULL, snapshot_json TEXT NOT NULL,
        created_at TEXT NOT NULL)""",
    """CREATE TABLE IF NOT EXISTS knowledge (
        knowledge_id TEXT PRIMARY KEY, snapshot_json TEXT NOT NULL, created_at TEXT NOT NULL)""",
    """CREATE TABLE IF NOT EXISTS publications (
        seq INTEGER PRIMARY KEY, body_id TEXT NOT NULL REFERENCES bodies(body_id),
        knowledge_id TEXT NOT NULL REFERENCES knowledge(knowledge_id), parent_body_id TEXT,
        published_at TEXT NOT NULL, boundary TEXT NOT NULL, candidate_ids_json TEXT NOT NULL,
        note TEXT NOT NULL)""",
    """CREATE TABLE IF NOT EXISTS episodes (
        episode_id TEXT PRIMARY KEY, body_id TEXT NOT NULL REFERENCES bodies(body_id),
        knowledge_id TEXT NOT NULL REFERENCES knowledge(knowledge_id), config_id TEXT NOT NULL,
        begun_at TEXT NOT NULL, ended_at TEXT)""",
    """CREATE TABLE IF NOT EXISTS candidates (
        seq INTEGER PRIMARY KEY, candidate_id TEXT NOT NULL UNIQUE, kind TEXT NOT NULL,
        object_json TEXT NOT NULL, parent_id TEXT, submitted_episode TEXT, submitted_at TEXT NOT NULL,
        validation_json TEXT NOT NULL, passed INTEGER NOT NULL, status TEXT NOT NULL,
        resolved_at TEXT, resolution TEXT)""",
    """CREATE TABLE IF NOT EXISTS withholds (
        seq INTEGER PRIMARY KEY, rule_id TEXT NOT NULL, reason TEXT NOT NULL, episode_id TEXT,
        at TEXT NOT NULL, folded INTEGER NOT NULL DEFAULT 0)""",
]


FORMAT_VERSION = "2"  # 2: the write journal
GENESIS_HASH = "0" * 64
_TABLES = ("meta", "journal", "bodies", "knowledge", "publications", "episodes", "candidates", "withholds")
#: Tables rebuilt by replaying the journal, with their ordering key.
_JOURNALED = (("bodies", "body_id"), ("knowledge", "knowledge_id"), ("publications", "seq"),
              ("episodes", "episode_id"), ("candidates", "seq"), ("withholds", "seq"))


class Registry:
    """The body registry of one store (``Registry.open(DIR/registry.sqlite)``).

    Every write transaction appends one row to the ``journal`` table: the
    statements it executed (with their parameters) and a hash chain over
    them, ``chain = sha256(prev_chain || sha256(canonical ops))``.
    ``verify`` replays the journal into an empty database and requires the
    tables to come out identical, so a row edited, inserted or deleted
    directly (a forged body, a rewritten pin) is detected unless the journal
    is rewritten too; a rewritten journal has another head. ``anchor``, if
    set (``Store`` sets it), is called with ``{"journal_seq", "journal_head"}``
    inside each write transaction, before it commits, so that the evidence
    chain records every registry head in commit order.
    """

    def __init__(self, path: Path, blob_dir: Path, conn: sqlite3.Connection,
                 anchor: Callable[[dict], Any] | None = None):
        self.path = path
        self.blobs = BlobStore(blob_dir)
        self._conn = conn
        self.anchor = anchor
        self._ops: list[list] = []

    @classmethod
    def open(cls, path: str | os.PathLike, *, create: bool = False, verify: bool = True,
             blob_dir: str | os.PathLike | None = None, timeout_s: float = 30.0,
             readonly: bool = False, anchor: Callable[[dict], Any] | None = None) -> Registry:
        """Open (``create=True``: create) the registry at ``path``.

        Raises ``FileNotFoundError`` when absent and not ``create``;
        ``NotARegistry`` for an empty, foreign or other-format file (left
        untouched); ``RegistryError`` when ``verify`` finds a problem.
        ``readonly`` opens with SQLite's ``mode=ro``.
        """
        path = Path(path)
        if not path.exists():
            if not create or readonly:
                raise FileNotFoundError(f"no body registry at {path} (pass create=True to make one)")
            create_sqlite_exclusive(path, _init_schema)
        check_database_file(path, "body registry", NotARegistry)
        try:
            conn = connect(path, readonly=readonly, timeout_s=timeout_s)
            if not readonly:
                conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA foreign_keys=ON")
            _check_schema(conn, path)
        except sqlite3.OperationalError as e:  # locked, unreadable, a read-only folder without -shm ...
            raise RegistryError(f"cannot open the body registry {path}: {e}") from e
        except sqlite3.DatabaseError as e:  # "file is not a database", malformed
            raise NotARegistry(f"{path} is not a knowbody body registry ({e}); it was left as it is") from e
        reg = cls(path, Path(blob_dir) if blob_dir is not None else path.parent / "blobs", conn, anchor)
        if verify:
            problems = reg.verify()
            if problems:
                conn.close()
                raise RegistryError(f"body registry {path} failed verification: {problems[0]}")
        return reg

    # -- the write journal -----------------------------------------------
    def _tx(self) -> _Transaction:
        return _Transaction(self._conn, self._seal, self._ops.clear)

    def _w(self, sql: str, params: tuple = ()) -> sqlite3.Cursor:
        """Execute one write inside a transaction and journal it if it changed a row."""
        if not self._conn.in_transaction:
            raise RuntimeError("registry writes run inside a transaction")
        cur = self._conn.execute(sql, params)
        if cur.rowcount != 0:
            self._ops.append([sql, list(params)])
        return cur

    def _seal(self) -> None:
        """Before COMMIT: append this transaction's journal row and anchor it."""
        if not self._ops:
            return
        seq, prev = self.journal_head()
        ops_json = canonical_json(self._ops)
        chain = _journal_chain(prev, ops_json)
        self._conn.execute("INSERT INTO journal(seq, ops_json, prev_hash, chain_hash) VALUES (?,?,?,?)",
                           (seq + 1, ops_json, prev, chain))
        self._ops.clear()
        if self.anchor is not None:
            self.anchor({"journal_seq": seq + 1, "journal_head": chain})

    def journal_head(self) -> tuple[int, str]:
        """(seq, chain hash) of the last journal row; (0, 64 zeros) when empty."""
        row = self._conn.execute("SELECT seq, chain_hash FROM journal ORDER BY seq DESC LIMIT 1").fetchone()
        return (0, GENESIS_HASH) if row is None else (int(row[0]), row[1])

    def journal_hash_at(self, seq: int) -> str | None:
        if seq == 0:
            return GENESIS_HASH
        row = self._conn.execute("SELECT chain_hash FROM journal WHERE seq=?", (int(seq),)).fetchone()
        return None if row is None else row[0]

    def _journal_problems(self) -> list[str]:
        """Replay the journal into an empty database; the tables must match."""
        problems: list[str] = []
        mem = sqlite3.connect(":memory:", isolation_level=None)
        try:
            mem.execute("PRAGMA foreign_keys=ON")
            for stmt in _SCHEMA:
                mem.execute(stmt)
            prev, expect = GENESIS_HASH, 1
            for seq, ops_json, prev_hash, chain in self._conn.execute(
                    "SELECT seq, ops_json, prev_hash, chain_hash FROM journal ORDER BY seq"):
                if seq != expect or prev_hash != prev or _journal_chain(prev, ops_json) != chain:
                    problems.append(f"journal row {seq}: the journal hash chain is broken (edited or cut)")
                    return problems
                prev, expect = chain, seq + 1
                try:
                    ops = json.loads(ops_json)
                    mem.execute("BEGIN")
                    for sql, params in ops:
                        if not isinstance(sql, str) or not sql.lstrip().upper().startswith(("INSERT", "UPDATE")):
                            raise ValueError(f"not a registry write: {str(sql)[:40]!r}")
                        mem.execute(sql, params)
                    mem.execute("COMMIT")
                except (ValueError, TypeError, sqlite3.Error) as e:
                    problems.append(f"journal row {seq} does not replay ({e})")
                    return problems
            for table, key in _JOURNALED:
                have = list(self._conn.execute(f"SELECT * FROM {table} ORDER BY {key}"))
                want = list(mem.execute(f"SELECT * FROM {table} ORDER BY {key}"))
                if have != want:
                    hs, ws = set(have), set(want)
                    extra = sorted(str(r[0]) for r in hs - ws)[:3]
                    lost = sorted(str(r[0]) for r in ws - hs)[:3]
                    problems.append(f"{table}: rows differ from the write journal (edited on disk: "
                                    f"unjournaled {extra}, missing or changed {lost})")
        finally:
            mem.close()
        return problems

    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> Registry:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- snapshots -------------------------------------------------------
    def put_array(self, array: Any) -> dict:
        """Write a big array to the blob store; returns a component-data value."""
        return blob_field(self.blobs.put_array(np.asarray(array)))

    def put_body(self, body: Body) -> str:
        """Store a snapshot (idempotent); returns its body id. Does not publish."""
        for ref in body.blob_refs():
            if not self.blobs.exists(ref["sha256"]):
                raise RegistryError(f"body refers to blob {ref['sha256']} which is not in {self.blobs.root}")
        bid = body.body_id
        with self._tx():
            self._w("INSERT OR IGNORE INTO bodies(body_id, config_id, snapshot_json, created_at) "
                               "VALUES (?,?,?,?)", (bid, body.config_id, canonical_json(body.to_json()), _now_iso()))
        return bid

    def get_body(self, body_id: str) -> Body:
        row = self._conn.execute("SELECT snapshot_json FROM bodies WHERE body_id=?", (body_id,)).fetchone()
        if row is None:
            raise KeyError(f"no body {body_id!r} in {self.path}")
        body = Body.from_json(json.loads(row[0]))
        if body.body_id != body_id:
            raise RegistryError(f"body {body_id} does not match its content hash ({body.body_id})")
        return body

    def _put_knowledge(self, k: Knowledge) -> str:
        kid = k.knowledge_id
        self._w("INSERT OR IGNORE INTO knowledge(knowledge_id, snapshot_json, created_at) VALUES (?,?,?)",
                           (kid, canonical_json(k.to_json()), _now_iso()))
        return kid

    def get_knowledge(self, knowledge_id: str) -> Knowledge:
        row = self._conn.execute("SELECT snapshot_json FROM knowledge WHERE knowledge_id=?",
                                 (knowledge_id,)).fetchone()
        if row is None:
            raise KeyError(f"no knowledge snapshot {knowledge_id!r} in {self.path}")
        k = Knowledge.from_json(json.loads(row[0]))
        if k.knowledge_id != knowledge_id:
            raise RegistryError(f"knowledge {knowledge_id} does not match its content hash")
        return k

    # -- the published head ----------------------------------------------
    def head(self) -> tuple[str, str] | None:
        """(body_id, knowledge_id) currently published, or None."""
        row = self._conn.execute("SELECT body_id, knowledge_id FROM publications ORDER BY seq DESC LIMIT 1").fetchone()
        return None if row is None else (row[0], row[1])

    def published_body(self) -> Body:
        h = self.head()
        if h is None:
            raise NoPublishedBody(f"no body has been published in {self.path}")
        return self.get_body(h[0])

    def published_knowledge(self) -> Knowledge:
        h = self.head()
        return Knowledge() if h is None else self.get_knowledge(h[1])

    def publications(self) -> list[dict]:
        rows = self._conn.execute("SELECT seq, body_id, knowledge_id, parent_body_id, published_at, boundary, "
                                  "candidate_ids_json, note FROM publications ORDER BY seq")
        return [dict(seq=r[0], body_id=r[1], knowledge_id=r[2], parent_body_id=r[3], published_at=r[4],
                     boundary=r[5], candidate_ids=json.loads(r[6]), note=r[7]) for r in rows]

    def configurations(self) -> list[str]:
        """Configuration ids in order of first publication."""
        out: list[str] = []
        for p in self.publications():
            cfg = self._conn.execute("SELECT config_id FROM bodies WHERE body_id=?", (p["body_id"],)).fetchone()[0]
            if cfg not in out:
                out.append(cfg)
        return out

    def open_episode(self) -> EpisodePin | None:
        row = self._conn.execute("SELECT episode_id FROM episodes WHERE ended_at IS NULL").fetchone()
        return None if row is None else self.pin(row[0])

    def _require_boundary(self, what: str) -> None:
        ep = self.open_episode()
        if ep is not None:
            raise EpisodeOpen(f"cannot {what} while episode {ep.episode_id!r} is open: a new body or "
                              "knowledge version is published only at an episode boundary (submit a "
                              "candidate; end_episode publishes it)")

    def publish(self, body: Body, knowledge: Knowledge | None = None, *, note: str = "") -> str:
        """Publish directly, e.g. B0 at initialization. Only between episodes."""
        self._require_boundary("publish")
        bid = self.put_body(body)
        with self._tx():
            k = knowledge if knowledge is not None else self.published_knowledge()
            k = self._fold_withholds(k)
            kid = self._put_knowledge(k)
            h = self.head()
            self._w(
                "INSERT INTO publications(body_id, knowledge_id, parent_body_id, published_at, boundary, "
                "candidate_ids_json, note) VALUES (?,?,?,?,?,?,?)",
                (bid, kid, None if h is None else h[0], _now_iso(),
                 "initial" if h is None else "between_episodes", "[]", note))
        return bid

    # -- episodes --------------------------------------------------------
    def begin_episode(self, episode_id: str) -> EpisodePin:
        """Pin the currently published (B, K) for ``episode_id``.

        Calling it again for the open episode (a process restart or
        continuation) returns the same pin; a closed episode cannot reopen.
        """
        if not isinstance(episode_id, str) or not _ID_RE.match(episode_id):
            raise ValueError(f"episode id must match [A-Za-z0-9_.:-]+, got {episode_id!r}")
        with self._tx():
            row = self._conn.execute("SELECT ended_at FROM episodes WHERE episode_id=?", (episode_id,)).fetchone()
            if row is not None:
                if row[0] is None:
                    return self.pin(episode_id)
                raise RegistryError(f"episode {episode_id!r} ended at {row[0]}; it cannot be reopened")
            other = self._conn.execute("SELECT episode_id FROM episodes WHERE ended_at IS NULL").fetchone()
            if other is not None:
                raise EpisodeOpen(f"episode {other[0]!r} is still open; end it before beginning {episode_id!r}")
            h = self.head()
            if h is None:
                raise NoPublishedBody("no body is published yet (publish B0 first)")
            cfg = self._conn.execute("SELECT config_id FROM bodies WHERE body_id=?", (h[0],)).fetchone()[0]
            self._w("INSERT INTO episodes(episode_id, body_id, knowledge_id, config_id, begun_at) "
                               "VALUES (?,?,?,?,?)", (episode_id, h[0], h[1], cfg, _now_iso()))
        return self.pin(episode_id)

    def pin(self, episode_id: str) -> EpisodePin:
        row = self._conn.execute("SELECT body_id, knowledge_id, config_id, begun_at, ended_at FROM episodes "
                                 "WHERE episode_id=?", (episode_id,)).fetchone()
        if row is None:
            raise KeyError(f"no episode {episode_id!r}")
        body = self.get_body(row[0])
        return EpisodePin(episode_id, row[0], row[1], row[2], body.component_versions, row[3], row[4])

    def episode_body(self, episode_id: str) -> Body:
        return self.get_body(self.pin(episode_id).body_id)

    def episode_knowledge(self, episode_id: str) -> Knowledge:
        """The episode's pinned K with rules withheld during it applied."""
        p = self.pin(episode_id)
        k = self.get_knowledge(p.knowledge_id)
        for rule_id, reason in self._conn.execute(
                "SELECT rule_id, reason FROM withholds WHERE episode_id=? ORDER BY seq", (episode_id,)):
            if rule_id in k:
                k = k.withhold(rule_id, reason)
        return k

    def episodes(self) -> list[EpisodePin]:
        return [self.pin(r[0]) for r in self._conn.execute("SELECT episode_id FROM episodes ORDER BY begun_at")]

    # -- candidates ------------------------------------------------------
    def _submit(self, kind: str, obj_json: dict, parent_id: str | None, validation: Mapping) -> str:
        v = normalize(dict(validation))
        if not isinstance(v.get("passed"), bool):
            raise ValueError("validation must contain 'passed': True/False (the frozen candidate's verdict)")
        ep = self.open_episode()
        cid = f"cand_{kind}_" + content_hash({"object": obj_json, "parent": parent_id, "validation": v,
                                               "episode": ep.episode_id if ep else None})[:20]
        with self._tx():
            self._w(
                "INSERT OR IGNORE INTO candidates(candidate_id, kind, object_json, parent_id, submitted_episode, "
                "submitted_at, validation_json, passed, status) VALUES (?,?,?,?,?,?,?,?, 'pending')",
                (cid, kind, canonical_json(obj_json), parent_id, ep.episode_id if ep else None, _now_iso(),
                 canonical_json(v), int(v["passed"])))
        return cid

    def submit_body_candidate(self, body: Body, validation: Mapping, parent_id: str | None = None) -> str:
        """Queue a body candidate (frozen) with its validation verdict.

        ``parent_id`` defaults to the published body; at the boundary a
        candidate whose parent is no longer the published body is superseded.
        """
        self.put_body(body)
        if parent_id is None:
            h = self.head()
            parent_id = None if h is None else h[0]
        return self._submit("body", {"body_id": body.body_id}, parent_id, validation)

    def submit_rule_candidate(self, rule: Rule, validation: Mapping) -> str:
        """Queue a rule (new or a refitted version) with its validation verdict."""
        if rule.status is not RuleStatus.ELIGIBLE:
            raise ValueError("a rule candidate is submitted as eligible; withheld rules use withhold_rule")
        return self._submit("rule", rule.to_json(), None, validation)

    def candidates(self, status: str | None = None) -> list[dict]:
        sql = ("SELECT candidate_id, kind, object_json, parent_id, submitted_episode, submitted_at, "
               "validation_json, passed, status, resolved_at, resolution FROM candidates")
        args: tuple = ()
        if status is not None:
            sql += " WHERE status=?"
            args = (status,)
        rows = self._conn.execute(sql + " ORDER BY seq", args)
        return [dict(candidate_id=r[0], kind=r[1], object=json.loads(r[2]), parent_id=r[3],
                     submitted_episode=r[4], submitted_at=r[5], validation=json.loads(r[6]),
                     passed=bool(r[7]), status=r[8], resolved_at=r[9], resolution=r[10]) for r in rows]

    def withhold_rule(self, rule_id: str, reason: str) -> None:
        """Withhold a rule now: the open episode's K view shows it withheld
        at once, and the next published K carries the withholding."""
        if not reason:
            raise ValueError("a reason is required")
        ep = self.open_episode()
        with self._tx():
            self._w("INSERT INTO withholds(rule_id, reason, episode_id, at) VALUES (?,?,?,?)",
                               (rule_id, reason, ep.episode_id if ep else None, _now_iso()))
        if ep is None and self.head() is not None:  # between episodes: publish the withholding now
            with self._tx():
                body_id, kid = self.head()
                k = self._fold_withholds(self.get_knowledge(kid))
                if k.knowledge_id != kid:
                    self._w(
                        "INSERT INTO publications(body_id, knowledge_id, parent_body_id, published_at, boundary, "
                        "candidate_ids_json, note) VALUES (?,?,?,?,?,?,?)",
                        (body_id, self._put_knowledge(k), body_id, _now_iso(), "between_episodes", "[]",
                         f"withheld {rule_id}: {reason}"))

    def _fold_withholds(self, k: Knowledge) -> Knowledge:
        rows = list(self._conn.execute("SELECT seq, rule_id, reason FROM withholds WHERE folded=0 ORDER BY seq"))
        for _, rule_id, reason in rows:
            if rule_id in k:
                k = k.withhold(rule_id, reason)
        if rows:
            self._w("UPDATE withholds SET folded=1 WHERE folded=0")
        return k

    def end_episode(self, episode_id: str) -> BoundaryReport:
        """Close the episode and publish pending candidates that passed."""
        with self._tx():  # closing and publishing commit together
            row = self._conn.execute("SELECT ended_at FROM episodes WHERE episode_id=?", (episode_id,)).fetchone()
            if row is None:
                raise KeyError(f"no episode {episode_id!r}")
            if row[0] is not None:
                raise RegistryError(f"episode {episode_id!r} already ended at {row[0]}")
            self._w("UPDATE episodes SET ended_at=? WHERE episode_id=?", (_now_iso(), episode_id))
            return self._publish_boundary(f"after:{episode_id}")

    def publish_pending(self) -> BoundaryReport:
        """Publish passed pending candidates now (only between episodes)."""
        self._require_boundary("publish candidates")
        return self._publish_boundary("between_episodes")

    def _publish_boundary(self, boundary: str) -> BoundaryReport:
        published, rejected, superseded, notes = [], [], [], []
        with self._tx():
            h = self.head()
            if h is None:
                body_id, k = None, Knowledge()
            else:
                body_id, k = h[0], self.get_knowledge(h[1])
            start_body_id, start_k = body_id, k
            now = _now_iso()
            for c in self.candidates(status="pending"):
                cid = c["candidate_id"]
                if not c["passed"]:
                    rejected.append(cid)
                    self._resolve(cid, "rejected", "validation did not pass", now)
                    continue
                if c["kind"] == "body":
                    if c["parent_id"] != body_id:
                        superseded.append(cid)
                        self._resolve(cid, "superseded", f"parent {c['parent_id']} is not the published "
                                      f"body {body_id}", now)
                        continue
                    body_id = c["object"]["body_id"]
                else:
                    rule = Rule.from_json(c["object"])
                    k = k.with_rule(rule)
                published.append(cid)
                self._resolve(cid, "published", boundary, now)
            k = self._fold_withholds(k)
            changed: tuple[str, ...] = ()
            needing: tuple[str, ...] = ()
            if body_id is not None and body_id != start_body_id and start_body_id is not None:
                new_b, old_b = self.get_body(body_id), self.get_body(start_body_id)
                changed = new_b.changed_components(old_b)
                needing = tuple(r.rule_id for r in k.dependent_on(new_b.component_versions)
                                if r.status is RuleStatus.ELIGIBLE)
                if new_b.config_id != old_b.config_id:
                    notes.append(f"new configuration {new_b.config_id} (was {old_b.config_id})")
            if body_id is None:
                if published:
                    notes.append("rule candidates published with no body published yet")
                if k.knowledge_id == start_k.knowledge_id:
                    return BoundaryReport(boundary, None, None, tuple(published), tuple(rejected),
                                          tuple(superseded), (), (), tuple(notes))
                raise NoPublishedBody("cannot publish knowledge before a body is published")
            if body_id != start_body_id or k.knowledge_id != start_k.knowledge_id:
                kid = self._put_knowledge(k)
                self._w(
                    "INSERT INTO publications(body_id, knowledge_id, parent_body_id, published_at, boundary, "
                    "candidate_ids_json, note) VALUES (?,?,?,?,?,?,?)",
                    (body_id, kid, start_body_id, now, boundary, canonical_json(published), "; ".join(notes)))
                return BoundaryReport(boundary, body_id, kid, tuple(published), tuple(rejected),
                                      tuple(superseded), changed, needing, tuple(notes))
        return BoundaryReport(boundary, None, None, tuple(published), tuple(rejected), tuple(superseded),
                              (), (), tuple(notes))

    def _resolve(self, cid: str, status: str, resolution: str, now: str) -> None:
        self._w("UPDATE candidates SET status=?, resolution=?, resolved_at=? WHERE candidate_id=?",
                           (status, resolution, now, cid))

    # -- verification ----------------------------------------------------
    def verify(self) -> list[str]:
        """Content hashes of every snapshot, references between tables, blob
        references and the write journal (replayed, it must rebuild every
        table exactly); returns problems (empty when intact)."""
        problems: list[str] = []
        for bid, cfg, snap in self._conn.execute("SELECT body_id, config_id, snapshot_json FROM bodies"):
            try:
                body = Body.from_json(json.loads(snap))
            except (ValueError, KeyError, TypeError) as e:
                problems.append(f"body {bid}: snapshot does not parse ({e})")
                continue
            if body.body_id != bid:
                problems.append(f"body {bid}: snapshot hashes to {body.body_id} (edited on disk)")
            if body.config_id != cfg:
                problems.append(f"body {bid}: config id column {cfg} != {body.config_id}")
            for ref in body.blob_refs():
                msg = self.blobs.check(ref["sha256"], size=int(ref["size"]))
                if msg:
                    problems.append(f"body {bid}: {msg}")
        for kid, snap in self._conn.execute("SELECT knowledge_id, snapshot_json FROM knowledge"):
            try:
                k = Knowledge.from_json(json.loads(snap))
            except (ValueError, KeyError, TypeError) as e:
                problems.append(f"knowledge {kid}: snapshot does not parse ({e})")
                continue
            if k.knowledge_id != kid:
                problems.append(f"knowledge {kid}: snapshot hashes to {k.knowledge_id} (edited on disk)")
        for table in ("publications", "episodes"):
            for bid, kid in self._conn.execute(f"SELECT body_id, knowledge_id FROM {table}"):
                if self._conn.execute("SELECT 1 FROM bodies WHERE body_id=?", (bid,)).fetchone() is None:
                    problems.append(f"{table}: body {bid} is not stored")
                if self._conn.execute("SELECT 1 FROM knowledge WHERE knowledge_id=?", (kid,)).fetchone() is None:
                    problems.append(f"{table}: knowledge {kid} is not stored")
        n_open = self._conn.execute("SELECT COUNT(*) FROM episodes WHERE ended_at IS NULL").fetchone()[0]
        if n_open > 1:
            problems.append(f"{n_open} episodes are open at once")
        problems.extend(self._journal_problems())
        return problems


class _Transaction:
    """``BEGIN IMMEDIATE`` ... ``COMMIT`` (re-entrant: inner uses are no-ops);
    ``seal`` runs just before the outer COMMIT, ``reset`` after a ROLLBACK."""

    def __init__(self, conn: sqlite3.Connection, seal: Callable[[], None] | None = None,
                 reset: Callable[[], None] | None = None):
        self.conn = conn
        self.seal = seal
        self.reset = reset
        self.outer = False

    def __enter__(self):
        if not self.conn.in_transaction:
            self.conn.execute("BEGIN IMMEDIATE")
            self.outer = True
        return self.conn

    def __exit__(self, exc_type, exc, tb):
        if self.outer:
            if exc_type is None:
                try:
                    if self.seal is not None:
                        self.seal()
                except BaseException:
                    self.conn.execute("ROLLBACK")
                    if self.reset is not None:
                        self.reset()
                    raise
                self.conn.execute("COMMIT")
            else:
                self.conn.execute("ROLLBACK")
                if self.reset is not None:
                    self.reset()
        return False


def _journal_chain(prev_hex: str, ops_json: str) -> str:
    return sha256_hex(bytes.fromhex(prev_hex) + bytes.fromhex(sha256_hex(ops_json)))


def _init_schema(conn: sqlite3.Connection) -> None:
    conn.execute("BEGIN IMMEDIATE")
    for stmt in _SCHEMA:
        conn.execute(stmt)
    conn.execute("INSERT INTO meta(key, value) VALUES ('format', ?)", (FORMAT_VERSION,))
    conn.execute("COMMIT")


def _check_schema(conn: sqlite3.Connection, path: Path) -> None:
    """Refuse a database that is not a knowbody registry of this format."""
    try:
        tables, missing, what, fmt = schema_facts(conn, _TABLES)
        if missing:
            if tables >= set(_TABLES) - {"journal"}:
                what = "a registry of an older format (no write journal)"
            raise NotARegistry(f"{path} is {what}, not a knowbody body registry of format {FORMAT_VERSION} "
                               f"(no table {missing[0]!r}); it was left as it is (start a new store)")
        if fmt != FORMAT_VERSION:
            raise NotARegistry(f"{path}: registry format {fmt!r}, this code reads format {FORMAT_VERSION}; "
                               "open it with the knowbody version that wrote it, or start a new store")
    except BaseException:
        conn.close()
        raise
