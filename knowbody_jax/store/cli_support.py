"""Printing for ``knowbody evidence verify DIR`` and ``knowbody evidence show DIR [ID]``.

Exit codes: 0 = intact / found; 1 = verification failed (the first bad record
is named), the record is absent or fails its hash check, or a database in
the store is not what the marker promises; 2 = no store at DIR (no marker,
or a marker of another format or version).

``verify`` prints the evidence chain head and the registry journal head in
full: keep them (``knowbody run`` writes them into ``summary.json``) and
pass them back with ``--expected-head`` / ``--expected-registry-head``.
``show`` re-verifies the chain and prints a banner on stderr (exit 1) when
it fails, e.g. a missing middle record.
"""

from __future__ import annotations

import json
import os
import sqlite3
import tempfile
from pathlib import Path

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from knowbody_jax.store.evidence import EvidenceError, RecordNotFound, TamperedEvidence
from knowbody_jax.store.facade import (
    NotAStore,
    StoreError,
    StoreFormatError,
    inspect_record,
    inspect_records,
    verify_store,
)
from knowbody_jax.store.registry import RegistryError

__all__ = ["evidence_verify", "evidence_show", "STORE_ERRORS", "writable_dir_problem", "writable_file_problem"]

#: What a damaged or foreign store raises (the CLI prints these as one line).
STORE_ERRORS = (StoreError, EvidenceError, RegistryError, sqlite3.Error, OSError)


def _probe_dir(d: Path) -> str | None:
    """Why files cannot be created in the existing directory ``d`` (None: they can)."""
    try:
        with tempfile.TemporaryFile(dir=d):
            pass
    except OSError as e:
        return f"{d} is not writable ({e.strerror or e})"
    return None


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def writable_dir_problem(path: str | os.PathLike, what: str = "--out") -> str | None:
    """Why ``path`` cannot serve as an output directory (None: it can). Checked
    up front and without side effects: it must be a directory or creatable
    under a writable directory, never a file."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        return f"{what} {path} is a file, not a directory"
    base = _nearest_existing(path)
    if not base.is_dir():
        return f"{what} {path}: {base} is a file, so {path} cannot be created"
    why = _probe_dir(base)
    return None if why is None else f"{what} {path}: {why}"


def writable_file_problem(path: str | os.PathLike, what: str = "--json") -> str | None:
    """Why a file cannot be written at ``path`` (None: it can)."""
    path = Path(path)
    if path.is_dir():
        return f"{what} {path} is a directory, not a file"
    if path.exists() and not os.access(path, os.W_OK):
        return f"{what} {path} is not writable"
    return writable_dir_problem(path.parent, what=f"{what} {path}: its folder")


def evidence_verify(root, console: Console | None = None, mode: str = "full", as_json: bool = False,
                    expected_head: str | None = None, expected_registry_head: str | None = None) -> int:
    console = console or Console()
    rep = verify_store(root, mode=mode, expected_head=expected_head, expected_registry_head=expected_registry_head)
    if as_json:
        console.print_json(json.dumps(rep.to_json()))
    elif rep.ok:
        console.print(f"[green]OK[/green] {escape(rep.root)}: {escape(rep.message)}")
        for w in rep.evidence.warnings if rep.evidence else ():
            console.print(f"[yellow]warning[/yellow] {escape(w)}")
    else:
        console.print(f"[red]FAILED[/red] {escape(rep.root)}: {escape(rep.message)}")
        if rep.evidence is not None:
            for p in rep.evidence.problems[1:10]:
                where = f"{p.record_id} (seq {p.seq})" if p.record_id else "log"
                console.print(f"  also: {where}: {escape(p.message)}")
        for p in rep.registry_problems[:10]:
            console.print(f"  registry: {escape(p)}")
    if not as_json and rep.evidence_head is not None:
        seq = rep.evidence.head_seq if rep.evidence is not None else "?"
        console.print(f"evidence head: {rep.evidence_head} (seq {seq})", soft_wrap=True)
        if rep.registry_head is not None:
            console.print(f"registry head: {rep.registry_head}", soft_wrap=True)
        if expected_head is None and rep.ok:
            console.print("(compare with the evidence_head in the run's summary.json: "
                          "--expected-head H; without it a rewritten history is not detectable)")
    if rep.missing:
        return 2
    return 0 if rep.ok else 1


def evidence_show(root, record_id: str | None = None, console: Console | None = None,
                  kind: str | None = None, episode: str | None = None, limit: int | None = None,
                  err_console: Console | None = None) -> int:
    console = console or Console()
    err = err_console or Console(stderr=True)
    try:
        if record_id is not None:
            rec, rep = inspect_record(root, record_id)
            console.print_json(json.dumps(rec.to_json()))
            return _warn_unverified(err, root, rep)
        recs, rep = inspect_records(root, kind=kind, episode=episode, limit=limit)
    except (NotAStore, StoreFormatError) as e:
        err.print(f"[red]{escape(str(e))}[/red]", soft_wrap=True)
        return 2
    except (RecordNotFound, TamperedEvidence) as e:
        err.print(f"[red]{escape(str(e))}[/red]", soft_wrap=True)
        return 1
    except STORE_ERRORS as e:
        err.print(f"[red]{escape(str(e))}[/red]", soft_wrap=True)
        return 1
    table = Table(title=f"evidence in {escape(str(root))} ({len(recs)} records)")
    for col in ("seq", "id", "kind", "episode", "observation", "created", "sources", "blobs"):
        table.add_column(col)
    for r in recs:
        table.add_row(str(r.seq), r.record_id, r.kind, escape(r.episode_id or "-"), escape(r.observation_id or "-"),
                      r.created_at, str(len(r.source_ids)), ",".join(sorted(r.blobs)) or "-")
    console.print(table)
    return _warn_unverified(err, root, rep)


def _warn_unverified(err: Console, root, rep) -> int:
    """A banner on stderr and exit 1 when the log fails its chain check."""
    if rep.ok:
        return 0
    err.print(f"[bold red]WARNING: this store fails verification[/bold red]: {escape(rep.message)} "
              f"({len(rep.problems)} problem(s); run `knowbody evidence verify {escape(str(root))}`)",
              soft_wrap=True)
    return 1
