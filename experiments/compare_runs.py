"""Same seeded robot instances on two code versions: are the results bit-identical?

``run OUT [K ...]`` (``--quick``: instance 1, pour, knowbody only): the ablation's robot instances (``run.run_instance``:
level typical, hardware seed K, layout seed K, tasks marker_write + pour,
the three planners, B0 recorded (no B0 cache), images on), one after the
other in one process, into ``OUT/typical-K``; prints each instance's wall
time, process CPU time and the number of ``mujoco.Renderer.render`` calls.
Run it once with ``PYTHONPATH`` at each checkout.

``compare A B``: every evidence record of each instance (seq order: kind,
episode / observation ids, content, blob sha256s, citations) and the
summary's per-episode results (success, rounds, reason, verdicts, clocks,
budget, ...). Record ids hash ``created_at``, and body / knowledge /
component ids hash publication times, so record ids are mapped to their
seq, lists of record references compared as sets, other opaque hash
tokens renamed in order of first appearance (two runs match iff their
tokens correspond one to one), embedded JSON text parsed; the fields in
``TIMING`` and the run manifest's output directory are not compared.
Exit status 0 iff everything else is identical. ``--json PATH``: the
figures (per-instance wall / CPU / renders, or the comparison's verdict and
differences). ``OUT`` must not exist yet (nothing is deleted).
"""

from __future__ import annotations

import json
import re
import sqlite3
import time
from collections import Counter
from pathlib import Path

TIMING = {"created_at", "captured_at", "wall_s", "started_at", "finished_at", "timings", "elapsed_s",
          "harness_overhead", "startup", "duration_ms", "latency_ms", "wall_ms"}
EXPECTED = {"run_manifest.content.args.out"}  # the output directory
EPISODE_KEYS = ("episode_id", "success", "rounds", "reason", "verifier_success", "verdicts", "executions",
                "rejections", "learned", "task_params_used", "body_id", "knowledge_id", "clocks", "budget", "sim_s",
                "judge_disagrees")
RECORD_ID = re.compile(r"\bev_[0-9a-f]{8,64}\b")
TOKEN = re.compile(r"\b(?:[a-z]+_)?[0-9a-f]{16,64}\b")
REF = re.compile(r"#\d+")


def run(out: Path, ks: list[int], tasks=("marker_write", "pour"), planners=("knowbody", "native", "oracle")) -> dict:
    from knowbody_jax.run import run_instance  # first: the package picks the GL backend before mujoco loads
    from knowbody_jax.sim.hardware import sample_hardware
    from mujoco.rendering.classic import renderer as mjr

    count = {"render": 0}
    render = mjr.Renderer.render

    def counted(self, *a, **k):
        count["render"] += 1
        return render(self, *a, **k)

    mjr.Renderer.render = counted
    if out.exists() and any(out.iterdir()):
        raise SystemExit(f"compare_runs: {out} exists and is not empty: choose a new OUT (nothing is deleted)")
    res = {}
    for k in ks:
        count["render"] = 0
        t, c = time.perf_counter(), time.process_time()
        run_instance(out / f"typical-{k}", sample_hardware("typical", k), seed=k, tasks=tasks,
                     planners=planners, trials=1, quiet=True, body="b0", images=True, b0_cache=False)
        res[k] = {"wall_s": time.perf_counter() - t, "cpu_s": time.process_time() - c, "renders": count["render"]}
        print(f"instance typical-{k}: wall {res[k]['wall_s']:.1f} s, process CPU {res[k]['cpu_s']:.1f} s, "
              f"mujoco renders {res[k]['renders']}", flush=True)
    (out / "walls.json").write_text(json.dumps(res))
    return {"instances": {f"typical-{k}": v for k, v in res.items()}}


def _norm(x, ids: dict, toks: dict):
    if isinstance(x, dict):
        return {k: (None if k in TIMING else _norm(v, ids, toks)) for k, v in x.items()}
    if isinstance(x, list):
        v = [_norm(e, ids, toks) for e in x]
        if v and all(isinstance(e, int) or (isinstance(e, str) and REF.fullmatch(e)) for e in v):
            v = sorted(v, key=lambda e: int(str(e).lstrip("#")))  # record references: ordered by (random) id
        return v
    if isinstance(x, str):
        if x[:1] in "{[":
            try:
                return {"json": _norm(json.loads(x), ids, toks)}
            except ValueError:
                pass
        x = RECORD_ID.sub(lambda m: f"#{ids[m.group(0)]}" if m.group(0) in ids else m.group(0), x)
        return TOKEN.sub(lambda m: f"${toks.setdefault(m.group(0), len(toks))}", x)
    return x


def _diff(a, b, path: str, out: list) -> None:
    if type(a) is not type(b):
        out.append(path)
    elif isinstance(a, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(f"{path}.{k}(missing)")
            else:
                _diff(a[k], b[k], f"{path}.{k}", out)
    elif isinstance(a, list):
        if len(a) != len(b):
            out.append(f"{path}(len)")
        else:
            for x, y in zip(a, b):
                _diff(x, y, f"{path}[]", out)
    elif a != b:
        out.append(path)


def _load(shard: Path):
    con = sqlite3.connect(f"file:{shard / 'store' / 'evidence.sqlite'}?mode=ro", uri=True)
    rows = con.execute("SELECT seq, record_id, kind, episode_id, observation_id, content_json, blobs_json, "
                       "source_ids_json FROM records ORDER BY seq").fetchall()
    con.close()
    ids = {r[1]: r[0] for r in rows}
    toks: dict = {}
    recs = [{"seq": seq, "kind": kind, "episode_id": ep, "observation_id": ob,
             "content": _norm(json.loads(content), ids, toks),
             "blobs": {k: v["sha256"] for k, v in json.loads(blobs).items()},
             "sources": sorted(ids.get(s, s) for s in json.loads(srcs))}
            for seq, _, kind, ep, ob, content, blobs, srcs in rows]
    summary = json.loads((shard / "summary.json").read_text())
    episodes = [_norm(e, ids, toks) for e in summary["episodes"]]
    return recs, episodes, summary


def compare(a_dir: Path, b_dir: Path, report: dict | None = None) -> bool:
    ok = True
    report = {} if report is None else report
    for shard in sorted(p.name for p in a_dir.iterdir() if p.is_dir()):
        ra, ea, sa = _load(a_dir / shard)
        rb, eb, sb = _load(b_dir / shard)
        paths: Counter = Counter()
        for x, y in zip(ra, rb):
            out: list = []
            _diff(x, y, x["kind"], out)
            paths.update(out)
        if len(ra) != len(rb):
            paths["(record count)"] += 1
        bad = {p: n for p, n in paths.items() if p not in EXPECTED}
        report[shard] = {"records": [len(ra), len(rb)], "differences": bad, "episodes_identical": []}
        nblob = sum(len(r["blobs"]) for r in ra)
        print(f"== {shard}: {len(ra)} vs {len(rb)} records, {nblob} blobs; differences: {bad or 'none'}"
              + (f" (expected: {sorted(set(paths) & EXPECTED)})" if set(paths) & EXPECTED else ""))
        ok &= not bad
        for x, y in zip(ea, eb):
            same = all(x.get(k) == y.get(k) for k in EPISODE_KEYS)
            ok &= same
            report[shard]["episodes_identical"].append([x["episode_id"], same])
            print(f"   {x['episode_id']:26s} success {x['success']!s:5} rounds {x['rounds']:3d} "
                  f"sim {x['sim_s']:7.3f} s  identical: {same}"
                  + ("" if same else f" DIFF {[k for k in EPISODE_KEYS if x.get(k) != y.get(k)]}"))
        ok &= len(ea) == len(eb) and sa.get("evidence_seq") == sb.get("evidence_seq")
    print("IDENTICAL (timing fields and the output directory aside)" if ok else "DIFFERENCES FOUND")
    return ok


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="compare_runs.py", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run the seeded instances on this checkout into OUT")
    r.add_argument("out", type=Path)
    r.add_argument("ks", type=int, nargs="*", help="hardware / layout seeds (default 0 1: a warm-up and a steady one)")
    r.add_argument("--quick", action="store_true", help="instance 1, task pour, planner knowbody only")
    r.add_argument("--json", type=Path, default=None, help="write the figures here")
    c = sub.add_parser("compare", help="compare two runs' records and per-episode results")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    c.add_argument("--quick", action="store_true", help="(no effect: a comparison is quick)")
    c.add_argument("--json", type=Path, default=None, help="write the verdict and differences here")
    args = p.parse_args(argv)
    if args.cmd == "run":
        quick = {"tasks": ("pour",), "planners": ("knowbody",)} if args.quick else {}
        figures, rc = run(args.out, args.ks or ([1] if args.quick else [0, 1]), **quick), 0
    else:
        figures = {"shards": {}}
        ok = compare(args.a, args.b, figures["shards"])
        figures["identical"], rc = ok, 0 if ok else 1
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=1, default=str))
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
