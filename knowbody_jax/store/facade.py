"""The on-disk store: one directory holding E, the blobs and the body registry.

Layout::

    DIR/STORE.json        marker: {"format": "knowbody-store", "version": 1}
    DIR/evidence.sqlite   evidence E (WAL; -wal / -shm files beside it)
    DIR/registry.sqlite   body registry: bodies, knowledge snapshots, episode
                          pins, candidates, publications, withholds
    DIR/blobs/ab/abcd...  content-addressed PNG / .npy blobs (shared by E and B)

Working state M is per episode and lives in memory (serialise it with
``WorkingState.to_json`` into an evidence record when it must persist).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

from knowbody_jax.store.evidence import EvidenceStore, Record, VerifyReport
from knowbody_jax.store.registry import Registry

__all__ = ["Store", "StoreReport", "verify_store", "list_records", "show_record", "STORE_MARKER"]

STORE_MARKER = "STORE.json"
EVIDENCE_FILE = "evidence.sqlite"
REGISTRY_FILE = "registry.sqlite"
BLOB_DIR = "blobs"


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
        """Open the store at ``root`` (``create=True`` makes the layout).

        Verification (default) raises ``TamperedEvidence`` / ``RegistryError``.
        """
        root = Path(root)
        marker = root / STORE_MARKER
        if not marker.exists():
            if not create:
                raise FileNotFoundError(f"no knowbody store at {root} (missing {STORE_MARKER})")
            root.mkdir(parents=True, exist_ok=True)
            (root / BLOB_DIR).mkdir(exist_ok=True)
            tmp = root / (STORE_MARKER + ".tmp")
            tmp.write_text(json.dumps({"format": "knowbody-store", "version": 1,
                                       "evidence": EVIDENCE_FILE, "registry": REGISTRY_FILE,
                                       "blobs": BLOB_DIR}, indent=1) + "\n")
            os.replace(tmp, marker)
        else:
            meta = json.loads(marker.read_text())
            if meta.get("format") != "knowbody-store":
                raise ValueError(f"{marker} is not a knowbody store marker")
        ev = EvidenceStore.open(root / EVIDENCE_FILE, create=True, verify=verify, blob_dir=root / BLOB_DIR)
        try:
            reg = Registry.open(root / REGISTRY_FILE, create=True, verify=bool(verify), blob_dir=root / BLOB_DIR)
        except BaseException:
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
    """``verify_store`` result: ``ok`` or the first bad record and why."""

    root: str
    ok: bool
    message: str
    first_bad_record_id: str | None = None
    evidence: VerifyReport | None = None
    registry_problems: tuple[str, ...] = ()
    missing: bool = False

    def to_json(self) -> dict:
        return {"root": self.root, "ok": self.ok, "message": self.message,
                "first_bad_record_id": self.first_bad_record_id,
                "evidence": None if self.evidence is None else self.evidence.to_json(),
                "registry_problems": list(self.registry_problems), "missing": self.missing}


def verify_store(root: str | os.PathLike, mode: str = "full") -> StoreReport:
    """Check every evidence record's hashes, the chain, the blobs and the
    registry's snapshots. Never raises for a damaged store: the report says."""
    root = Path(root)
    if not (root / STORE_MARKER).exists() or not (root / EVIDENCE_FILE).exists():
        return StoreReport(str(root), False, f"no knowbody store at {root}", missing=True)
    try:
        ev = EvidenceStore.open(root / EVIDENCE_FILE, verify=False, blob_dir=root / BLOB_DIR)
    except Exception as e:  # unreadable database
        return StoreReport(str(root), False, f"evidence database unreadable: {e}")
    try:
        rep = ev.verify(mode=mode)
    finally:
        ev.close()
    reg_problems: tuple[str, ...] = ()
    if (root / REGISTRY_FILE).exists():
        try:
            reg = Registry.open(root / REGISTRY_FILE, verify=False, blob_dir=root / BLOB_DIR)
            try:
                reg_problems = tuple(reg.verify())
            finally:
                reg.close()
        except Exception as e:
            reg_problems = (f"registry unreadable: {e}",)
    ok = rep.ok and not reg_problems
    if ok:
        msg = f"intact: {rep.message}; registry intact"
    elif not rep.ok:
        msg = rep.message
    else:
        msg = f"evidence intact; registry: {reg_problems[0]}"
    return StoreReport(str(root), ok, msg, rep.first_bad_record_id, rep, reg_problems)


def _open_evidence(root: str | os.PathLike) -> EvidenceStore:
    root = Path(root)
    if not (root / EVIDENCE_FILE).exists():
        raise FileNotFoundError(f"no knowbody store at {root}")
    return EvidenceStore.open(root / EVIDENCE_FILE, verify=False, blob_dir=root / BLOB_DIR)


def list_records(root: str | os.PathLike, kind: str | None = None, episode: str | None = None,
                 observation: str | None = None, limit: int | None = None) -> list[Record]:
    """Records in append order, filtered (each record's hashes are rechecked)."""
    with _open_evidence(root) as ev:
        return ev.find(kind=kind, episode=episode, observation=observation, limit=limit)


def show_record(root: str | os.PathLike, record_id: str) -> Record:
    """One record by id (``RecordNotFound`` if absent)."""
    with _open_evidence(root) as ev:
        return ev.get(record_id)
