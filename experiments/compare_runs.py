"""Same seeded robot instances on two code versions: are the results bit-identical?

``run OUT [K ...]``: the ablation's robot instances (``run.run_instance``:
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
Exit status 0 iff everything else is identical.
"""

from __future__ import annotations

import json
import re
import shutil
import sqlite3
import sys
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


def run(out: Path, ks: list[int]) -> None:
    from knowbody_jax.run import run_instance  # first: the package picks the GL backend before mujoco loads
    from knowbody_jax.sim.hardware import sample_hardware
    from mujoco.rendering.classic import renderer as mjr

    count = {"render": 0}
    render = mjr.Renderer.render

    def counted(self, *a, **k):
        count["render"] += 1
        return render(self, *a, **k)

    mjr.Renderer.render = counted
    shutil.rmtree(out, ignore_errors=True)
    res = {}
    for k in ks:
        count["render"] = 0
        t, c = time.perf_counter(), time.process_time()
        run_instance(out / f"typical-{k}", sample_hardware("typical", k), seed=k, tasks=("marker_write", "pour"),
                     planners=("knowbody", "native", "oracle"), trials=1, quiet=True, body="b0", images=True,
                     b0_cache=False)
        res[k] = {"wall_s": time.perf_counter() - t, "cpu_s": time.process_time() - c, "renders": count["render"]}
        print(f"instance typical-{k}: wall {res[k]['wall_s']:.1f} s, process CPU {res[k]['cpu_s']:.1f} s, "
              f"mujoco renders {res[k]['renders']}", flush=True)
    (out / "walls.json").write_text(json.dumps(res))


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


def compare(a_dir: Path, b_dir: Path) -> bool:
    ok = True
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
        nblob = sum(len(r["blobs"]) for r in ra)
        print(f"== {shard}: {len(ra)} vs {len(rb)} records, {nblob} blobs; differences: {bad or 'none'}"
              + (f" (expected: {sorted(set(paths) & EXPECTED)})" if set(paths) & EXPECTED else ""))
        ok &= not bad
        for x, y in zip(ea, eb):
            same = all(x.get(k) == y.get(k) for k in EPISODE_KEYS)
            ok &= same
            print(f"   {x['episode_id']:26s} success {x['success']!s:5} rounds {x['rounds']:3d} "
                  f"sim {x['sim_s']:7.3f} s  identical: {same}"
                  + ("" if same else f" DIFF {[k for k in EPISODE_KEYS if x.get(k) != y.get(k)]}"))
        ok &= len(ea) == len(eb) and sa.get("evidence_seq") == sb.get("evidence_seq")
    print("IDENTICAL (timing fields and the output directory aside)" if ok else "DIFFERENCES FOUND")
    return ok


def main(argv: list[str]) -> int:
    if len(argv) >= 2 and argv[0] == "run":
        run(Path(argv[1]), [int(k) for k in argv[2:]] or [0, 1])
        return 0
    if len(argv) == 3 and argv[0] == "compare":
        return 0 if compare(Path(argv[1]), Path(argv[2])) else 1
    print(__doc__)
    return 2


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
