"""The on-disk store: one directory holding E, the blobs and the body registry.

Layout::

    DIR/STORE.json        marker: {"format": "knowbody-store", "version": 2, ...}
    DIR/evidence.sqlite   evidence E (WAL; -wal / -shm files beside it)
    DIR/registry.sqlite   body registry: bodies, knowledge snapshots, episode
                          pins, candidates, publications, withholds, and the
                          write journal
    DIR/blobs/ab/abcd...  content-addressed PNG / .npy blobs (shared by E and B)

The marker is written last, when both databases exist, so a directory with
a marker always holds both; a store is never adopted without it, and a marker
of another format or version is refused (``StoreFormatError``). The registry
is anchored in the evidence chain: each registry write transaction appends a
``registry_anchor`` record holding the registry's journal head, so the
evidence head vouches for the registry too, and a deleted, rolled-back or
forged ``registry.sqlite`` fails ``verify_store``.

Working state M is per episode and lives in memory (serialise it with
``WorkingState.to_json`` into an evidence record when it must persist).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sqlite3
from pathlib import Path

from knowbody_jax.store.atomic import write_text_atomic
from knowbody_jax.store.evidence import EvidenceError, EvidenceStore, Record, VerifyReport
from knowbody_jax.store.registry import Registry, RegistryError

__all__ = ["Store", "StoreReport", "StoreError", "NotAStore", "StoreFormatError", "StoreTampered",
           "verify_store", "list_records", "show_record", "inspect_records", "inspect_record", "read_marker",
           "registry_anchor_problems", "is_store", "remove_store", "STORE_MARKER", "STORE_FORMAT", "STORE_VERSION",
           "ANCHOR_KIND", "STORE_FILES"]

STORE_MARKER = "STORE.json"
STORE_FORMAT = "knowbody-store"
STORE_VERSION = 2  # 2: the registry has a write journal anchored in the evidence chain
ANCHOR_KIND = "registry_anchor"
EVIDENCE_FILE = "evidence.sqlite"
REGISTRY_FILE = "registry.sqlite"
BLOB_DIR = "blobs"
#: Everything a store directory holds that the store made (what ``--overwrite`` may remove).
STORE_FILES = (STORE_MARKER, EVIDENCE_FILE, EVIDENCE_FILE + "-wal", EVIDENCE_FILE + "-shm", REGISTRY_FILE,
               REGISTRY_FILE + "-wal", REGISTRY_FILE + "-shm", BLOB_DIR)


class StoreError(Exception):
    """Base class of store-directory errors."""


class NotAStore(StoreError, FileNotFoundError):
    """No knowbody store at the path (no marker, or the path is not a directory)."""


class StoreFormatError(StoreError, ValueError):
    """A marker of another format or version, or one that does not parse."""


class StoreTampered(StoreError):
    """Evidence and registry disagree (a registry file deleted, rolled back or forged)."""


def _marker_text() -> str:
    return json.dumps({"format": STORE_FORMAT, "version": STORE_VERSION, "evidence": EVIDENCE_FILE,
                       "registry": REGISTRY_FILE, "blobs": BLOB_DIR}, indent=1) + "\n"


def read_marker(root: str | os.PathLike) -> dict:
    """The parsed marker of the store at ``root``; ``NotAStore`` when absent,
    ``StoreFormatError`` (saying which format / version, and what to do)."""
    root = Path(root)
    marker = root / STORE_MARKER
    if not root.is_dir():
        raise NotAStore(f"no knowbody store at {root} ({'a file' if root.exists() else 'no such directory'})")
    if not marker.is_file():
        raise NotAStore(f"no knowbody store at {root} (missing {STORE_MARKER})")
    try:
        meta = json.loads(marker.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise StoreFormatError(f"{marker} does not parse as JSON ({e}); not a knowbody store marker") from e
    if not isinstance(meta, dict) or meta.get("format") != STORE_FORMAT:
        fmt = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise StoreFormatError(f"{marker} has format {fmt!r}, not {STORE_FORMAT!r}: not a knowbody store "
                               "(choose another directory)")
    if meta.get("version") != STORE_VERSION:
        raise StoreFormatError(f"{marker}: knowbody store version {meta.get('version')!r}, this code reads "
                               f"version {STORE_VERSION}; open it with the knowbody version that wrote it, "
                               "or start a new store")
    return meta


def is_store(root: str | os.PathLike) -> bool:
    """True when ``root`` carries a knowbody store marker (of any version)."""
    root = Path(root)
    try:
        meta = json.loads((root / STORE_MARKER).read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(meta, dict) and meta.get("format") == STORE_FORMAT


def remove_store(root: str | os.PathLike) -> list[Path]:
    """Delete the store at ``root``: only what a store is made of
    (``STORE_FILES``), and the directory itself if that leaves it empty.
    Refuses (``NotAStore``) a directory without the marker, so a folder of
    someone's files is never deleted. Returns what was removed."""
    import shutil

    root = Path(root)
    if not is_store(root):
        raise NotAStore(f"{root} carries no knowbody store marker ({STORE_MARKER}); refusing to delete anything")
    removed = []
    for name in STORE_FILES[1:] + STORE_FILES[:1]:  # the marker last: an interrupted removal stays refusable
        p = root / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()
        else:
            continue
        removed.append(p)
    try:
        root.rmdir()
        removed.append(root)
    except OSError:  # other files remain: they are not ours
        pass
    return removed


def _recover_anchor(ev: EvidenceStore, reg: Registry) -> None:
    """A crash between a registry write's anchor (appended inside the write
    transaction) and its COMMIT leaves the registry one write behind its last
    anchor. Record that openly: a new anchor voids the orphan (both stay in
    the evidence history) and re-anchors the registry's actual head."""
    last = ev.latest(ANCHOR_KIND)
    if last is None or not isinstance(last.content, dict) or "voids" in last.content:
        return
    jseq, jhead = reg.journal_head()
    try:
        aseq = int(last.content["journal_seq"])
    except (KeyError, TypeError, ValueError):
        return
    prev = ev.find(kind=ANCHOR_KIND, after_seq=0)[-2:-1]
    prev_ok = (jseq == 0 and not prev) or (bool(prev) and prev[0].content.get("journal_head") == jhead)
    if aseq == jseq + 1 and prev_ok:
        ev.append(ANCHOR_KIND, {"journal_seq": jseq, "journal_head": jhead, "voids": last.record_id,
                                "note": f"registry write {aseq} was anchored but never committed (a crash "
                                        "between the anchor and the registry commit)"},
                  source_ids=[last.record_id])


def registry_anchor_problems(evidence: EvidenceStore, registry: Registry, *, every: bool = False) -> list[str]:
    """Cross-check the registry's journal against its anchors in the evidence
    chain: the last anchored (seq, head) must be the journal's head (``every``:
    each anchored head must be in the journal)."""
    jseq, _ = registry.journal_head()
    anchors = evidence.find(kind=ANCHOR_KIND) if every else [r for r in [evidence.latest(ANCHOR_KIND)] if r]
    voided = {r.content.get("voids") for r in anchors if isinstance(r.content, dict)}
    anchors = [r for r in anchors if r.record_id not in voided]
    # An orphan anchor (its write crashed before COMMIT) is superseded by a
    # later anchor of the same journal seq: only the last anchor per seq counts.
    last_per_seq: dict = {}
    for r in anchors:
        last_per_seq[r.content.get("journal_seq") if isinstance(r.content, dict) else r.record_id] = r
    anchors = sorted(last_per_seq.values(), key=lambda r: r.seq)
    if not anchors:
        if jseq:
            return [f"the registry journal has {jseq} write(s) but the evidence anchors none (registry "
                    "replaced or written outside this store)"]
        return []
    problems = []
    for rec in anchors:
        try:
            aseq, ahead = int(rec.content["journal_seq"]), str(rec.content["journal_head"])
        except (KeyError, TypeError, ValueError):
            problems.append(f"anchor {rec.record_id} is malformed")
            continue
        if aseq > jseq:
            problems.append(f"the registry is behind its evidence anchor {rec.record_id}: its journal ends at "
                            f"write {jseq}, the evidence anchored write {aseq} (registry deleted, rolled back "
                            "or replaced)")
            break
        if registry.journal_hash_at(aseq) != ahead:
            problems.append(f"registry write {aseq} does not match its evidence anchor {rec.record_id} "
                            "(registry rewritten)")
            break
    last = anchors[-1].content
    if not problems and isinstance(last, dict) and int(last.get("journal_seq", 0)) < jseq:
        problems.append(f"the registry has {jseq - int(last['journal_seq'])} write(s) after its last evidence "
                        f"anchor (write {last['journal_seq']}) that the evidence does not record (forged, or "
                        "written outside this store)")
    return problems


class Store:
    """E + blobs + body registry under one directory."""

    def __init__(self, root: Path, evidence: EvidenceStore, registry: Registry):
        self.root = root
        self.evidence = evidence
        self.registry = registry

    @property
    def blobs(self):
        return self.evidence.blobs

    @classmethod
    def open(cls, root: str | os.PathLike, *, create: bool = False, verify: bool | str = True) -> Store:
        """Open the store at ``root`` (``create=True`` makes the layout when
        there is no marker; safe to race with other creators).

        Raises ``NotAStore`` (no marker and not ``create``),
        ``StoreFormatError`` (another format or version),
        ``NotAnEvidenceStore`` / ``NotARegistry`` (a file that is not ours,
        left untouched), ``StoreError`` (a database file missing beside the
        marker) and, when verifying (default), ``TamperedEvidence`` /
        ``RegistryError`` / ``StoreTampered``.
        """
        root = Path(root)
        if root.exists() and not root.is_dir():
            raise NotAStore(f"{root} is a file, not a knowbody store directory")
        fresh = not (root / STORE_MARKER).exists()
        if fresh and not create:
            raise NotAStore(f"no knowbody store at {root} (missing {STORE_MARKER})")
        if not fresh:
            read_marker(root)
            for f in (EVIDENCE_FILE, REGISTRY_FILE):
                if not (root / f).is_file():
                    raise StoreError(f"store {root} has its marker but no {f} (deleted?); the store cannot "
                                     "be vouched for")
        else:
            (root / BLOB_DIR).mkdir(parents=True, exist_ok=True)
        ev = EvidenceStore.open(root / EVIDENCE_FILE, create=fresh, verify=verify, blob_dir=root / BLOB_DIR)
        reg = None
        try:
            reg = Registry.open(root / REGISTRY_FILE, create=fresh, verify=bool(verify), blob_dir=root / BLOB_DIR,
                                anchor=lambda c: ev.append(ANCHOR_KIND, c))
            if verify:
                _recover_anchor(ev, reg)
                problems = registry_anchor_problems(ev, reg)
                if problems:
                    raise StoreTampered(f"store {root} failed verification: {problems[0]}")
            if fresh:
                if (root / STORE_MARKER).exists():
                    read_marker(root)  # another creator finished first: accept its (identical) marker
                else:
                    write_text_atomic(root / STORE_MARKER, _marker_text())
        except BaseException:
            if reg is not None:
                reg.close()
            ev.close()
            raise
        return cls(root, ev, reg)

    @classmethod
    def create(cls, root: str | os.PathLike) -> Store:
        return cls.open(root, create=True)

    def close(self) -> None:
        self.evidence.close()
        self.registry.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclasses.dataclass(frozen=True)
class StoreReport:
    """``verify_store`` result: ``ok`` or the first bad record and why.

    ``evidence_head`` / ``registry_head``: the evidence chain head and the
    registry journal head found (compare them with the ones ``knowbody run``
    wrote into ``summary.json``).
    """

    root: str
    ok: bool
    message: str
    first_bad_record_id: str | None = None
    evidence: VerifyReport | None = None
    registry_problems: tuple[str, ...] = ()
    missing: bool = False
    evidence_head: str | None = None
    registry_head: str | None = None

    def to_json(self) -> dict:
        return {"root": self.root, "ok": self.ok, "message": self.message,
                "first_bad_record_id": self.first_bad_record_id,
                "evidence_head": self.evidence_head, "registry_head": self.registry_head,
                "evidence": None if self.evidence is None else self.evidence.to_json(),
                "registry_problems": list(self.registry_problems), "missing": self.missing}


def verify_store(root: str | os.PathLike, mode: str = "full", *, expected_head: str | None = None,
                 expected_registry_head: str | None = None) -> StoreReport:
    """Check every evidence record's hashes, the chain, the blobs, the
    registry's snapshots and journal, and the registry's anchors in the
    evidence. Opens both databases read-only (never writes). Never raises
    for a damaged or foreign store: the report says.

    ``expected_head``: the evidence chain must end exactly there (a
    rewritten, cut or extended history fails); ``expected_registry_head``
    likewise for the registry journal.
    """
    root = Path(root)
    try:
        read_marker(root)
    except NotAStore as e:
        return StoreReport(str(root), False, str(e), missing=True)
    except StoreFormatError as e:
        return StoreReport(str(root), False, str(e))
    if not (root / EVIDENCE_FILE).is_file():
        return StoreReport(str(root), False, f"store {root} has its marker but no {EVIDENCE_FILE} (deleted?)")
    try:
        ev = EvidenceStore.open(root / EVIDENCE_FILE, verify=False, blob_dir=root / BLOB_DIR, readonly=True)
    except (EvidenceError, sqlite3.Error, OSError) as e:
        return StoreReport(str(root), False, f"evidence database refused: {e}")
    reg_problems: list[str] = []
    reg_head = None
    try:
        rep = ev.verify(mode=mode, expected_head=expected_head)
        if not (root / REGISTRY_FILE).is_file():
            reg_problems.append(f"{REGISTRY_FILE} is missing (deleted?)")
        else:
            try:
                reg = Registry.open(root / REGISTRY_FILE, verify=False, blob_dir=root / BLOB_DIR, readonly=True)
            except (RegistryError, sqlite3.Error, OSError) as e:
                reg_problems.append(f"registry refused: {e}")
            else:
                try:
                    reg_problems += reg.verify()
                    reg_problems += registry_anchor_problems(ev, reg, every=True)
                    reg_head = reg.journal_head()[1]
                    if expected_registry_head is not None and reg_head != expected_registry_head:
                        reg_problems.append(f"registry journal ends at {reg_head[:16]}..., expected head "
                                            f"{expected_registry_head[:16]}...")
                finally:
                    reg.close()
    finally:
        ev.close()
    ok = rep.ok and not reg_problems
    if ok:
        msg = f"intact: {rep.message}; registry intact"
    elif not rep.ok:
        msg = rep.message
    else:
        msg = f"evidence intact; registry: {reg_problems[0]}"
    return StoreReport(str(root), ok, msg, rep.first_bad_record_id, rep, tuple(reg_problems),
                       evidence_head=rep.head_chain_hash, registry_head=reg_head)


def _open_evidence(root: str | os.PathLike) -> EvidenceStore:
    root = Path(root)
    read_marker(root)
    if not (root / EVIDENCE_FILE).is_file():
        raise StoreError(f"store {root} has its marker but no {EVIDENCE_FILE} (deleted?)")
    return EvidenceStore.open(root / EVIDENCE_FILE, verify=False, blob_dir=root / BLOB_DIR, readonly=True)


def list_records(root: str | os.PathLike, kind: str | None = None, episode: str | None = None,
                 observation: str | None = None, limit: int | None = None) -> list[Record]:
    """Records in append order, filtered (each record's hashes are rechecked)."""
    with _open_evidence(root) as ev:
        return ev.find(kind=kind, episode=episode, observation=observation, limit=limit)


def inspect_records(root: str | os.PathLike, kind: str | None = None, episode: str | None = None,
                    observation: str | None = None, limit: int | None = None) -> tuple[list[Record], VerifyReport]:
    """``list_records`` plus a chain-mode verification of the whole log (seq
    gaps, broken chain, dropped triggers), for listings that must warn."""
    with _open_evidence(root) as ev:
        return ev.find(kind=kind, episode=episode, observation=observation, limit=limit), ev.verify(mode="chain")


def inspect_record(root: str | os.PathLike, record_id: str) -> tuple[Record, VerifyReport]:
    """``show_record`` plus a chain-mode verification of the whole log."""
    with _open_evidence(root) as ev:
        return ev.get(record_id), ev.verify(mode="chain")


def show_record(root: str | os.PathLike, record_id: str) -> Record:
    """One record by id (``RecordNotFound`` if absent)."""
    with _open_evidence(root) as ev:
        return ev.get(record_id)
