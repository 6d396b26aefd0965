"""Read-only access to a store for the reports (never writes, never raises
for a damaged store: what could not be read is said).

``open_view(store_dir, expected_head=..., expected_registry_head=...)``
verifies the store (``store.verify_store``, full mode: every blob hashed)
and reads every evidence record. A store that fails verification is still
read: records whose own hashes fail are read without the check and listed
in ``bad_record_ids``, so the report can show them under its warning
banner.
"""

from __future__ import annotations

import dataclasses
import json
import sqlite3
from pathlib import Path

from knowbody_jax.store import (BlobRef, EvidenceError, EvidenceStore, Record, Registry, RegistryError,
                                StoreReport, TamperedEvidence, read_marker, verify_store)
from knowbody_jax.store.facade import BLOB_DIR, EVIDENCE_FILE, REGISTRY_FILE

__all__ = ["StoreView", "open_view", "ReportError"]


class ReportError(Exception):
    """The report cannot be made; the message says what to do."""


@dataclasses.dataclass
class StoreView:
    root: Path
    evidence: EvidenceStore
    registry: Registry | None
    records: list[Record]
    verify: StoreReport
    bad_record_ids: frozenset[str]
    registry_problem: str = ""

    def close(self) -> None:
        self.evidence.close()
        if self.registry is not None:
            self.registry.close()

    def __enter__(self) -> StoreView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def by_id(self) -> dict[str, Record]:
        return {r.record_id: r for r in self.records}


def _raw_records(path: Path) -> list[Record]:
    """Every row as a ``Record`` without the per-row hash check (the store
    failed verification; the report says which rows are bad)."""
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        rows = conn.execute("SELECT seq, record_id, kind, episode_id, observation_id, created_at, content_json, "
                            "content_sha256, blobs_json, source_ids_json, record_sha256, prev_chain_hash, "
                            "chain_hash FROM records ORDER BY seq").fetchall()
    finally:
        conn.close()
    out = []
    for (seq, rid, kind, ep, obs, created, cj, csha, bj, sj, rsha, prev, chain) in rows:
        try:
            content = json.loads(cj)
        except ValueError:
            content = {"unparsable_content": cj[:2000]}
        try:
            blobs = {k: BlobRef.from_json(v) for k, v in json.loads(bj).items()}
        except (ValueError, KeyError, TypeError, AttributeError):
            blobs = {}
        try:
            srcs = tuple(json.loads(sj))
        except ValueError:
            srcs = ()
        out.append(Record(rid, seq, kind, ep, obs, created, content, csha, blobs, srcs, rsha, prev, chain))
    return out


def open_view(store_dir: str | Path, *, expected_head: str | None = None,
              expected_registry_head: str | None = None) -> StoreView:
    """Verify and read the store at ``store_dir`` (module docstring).
    ``ReportError`` when it is no knowbody store (with what to do)."""
    root = Path(store_dir)
    try:
        read_marker(root)
    except Exception as e:  # noqa: BLE001  (NotAStore, StoreFormatError: their messages say why)
        raise ReportError(f"{e}; pass a run directory made by `knowbody run --out DIR` (it holds store/) or a "
                          "store directory (it holds STORE.json)") from e
    rep = verify_store(root, "full", expected_head=expected_head, expected_registry_head=expected_registry_head)
    try:
        ev = EvidenceStore.open(root / EVIDENCE_FILE, verify=False, blob_dir=root / BLOB_DIR, readonly=True)
    except (EvidenceError, sqlite3.Error, OSError) as e:
        raise ReportError(f"the evidence database of {root} cannot be read ({e}); nothing to report") from e
    try:
        records = ev.find()
    except TamperedEvidence:
        records = _raw_records(root / EVIDENCE_FILE)
    bad = frozenset(p.record_id for p in (rep.evidence.problems if rep.evidence else ()) if p.record_id)
    reg, why = None, ""
    try:
        reg = Registry.open(root / REGISTRY_FILE, verify=False, blob_dir=root / BLOB_DIR, readonly=True)
    except (RegistryError, sqlite3.Error, OSError) as e:
        why = f"the body registry cannot be read: {e}"
    return StoreView(root, ev, reg, records, rep, bad, why)
