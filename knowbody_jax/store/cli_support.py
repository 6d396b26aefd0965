"""Printing for ``knowbody evidence verify DIR`` and ``knowbody evidence show DIR [ID]``.

Exit codes: 0 = intact / found; 1 = verification failed (the first bad record
is named) or the record is absent or fails its hash check; 2 = no store at DIR.
"""

from __future__ import annotations

import json

from rich.console import Console
from rich.table import Table

from knowbody_jax.store.evidence import RecordNotFound, TamperedEvidence
from knowbody_jax.store.facade import list_records, show_record, verify_store

__all__ = ["evidence_verify", "evidence_show"]


def evidence_verify(root, console: Console | None = None, mode: str = "full", as_json: bool = False) -> int:
    console = console or Console()
    rep = verify_store(root, mode=mode)
    if as_json:
        console.print_json(json.dumps(rep.to_json()))
    elif rep.ok:
        console.print(f"[green]OK[/green] {rep.root}: {rep.message}")
        for w in rep.evidence.warnings if rep.evidence else ():
            console.print(f"[yellow]warning[/yellow] {w}")
    else:
        console.print(f"[red]FAILED[/red] {rep.root}: {rep.message}")
        if rep.evidence is not None:
            for p in rep.evidence.problems[1:10]:
                where = f"{p.record_id} (seq {p.seq})" if p.record_id else "log"
                console.print(f"  also: {where}: {p.message}")
        for p in rep.registry_problems[:10]:
            console.print(f"  registry: {p}")
    if rep.missing:
        return 2
    return 0 if rep.ok else 1


def evidence_show(root, record_id: str | None = None, console: Console | None = None,
                  kind: str | None = None, episode: str | None = None, limit: int | None = None) -> int:
    console = console or Console()
    try:
        if record_id is not None:
            rec = show_record(root, record_id)
            console.print_json(json.dumps(rec.to_json()))
            return 0
        recs = list_records(root, kind=kind, episode=episode, limit=limit)
    except FileNotFoundError as e:
        console.print(f"[red]{e}[/red]")
        return 2
    except RecordNotFound as e:
        console.print(f"[red]{e}[/red]")
        return 1
    except TamperedEvidence as e:
        console.print(f"[red]{e}[/red]")
        return 1
    table = Table(title=f"evidence in {root} ({len(recs)} records)")
    for col in ("seq", "id", "kind", "episode", "observation", "created", "sources", "blobs"):
        table.add_column(col)
    for r in recs:
        table.add_row(str(r.seq), r.record_id, r.kind, r.episode_id or "-", r.observation_id or "-",
                      r.created_at, str(len(r.source_ids)), ",".join(sorted(r.blobs)) or "-")
    console.print(table)
    return 0
