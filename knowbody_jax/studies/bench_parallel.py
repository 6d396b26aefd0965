"""Episodes in parallel: throughput with 1 and N workers (issue #18, Show).

(a) Scripted ablation (``studies.ablation``, declared body): the same
tiny study with ``--workers 1`` and ``--workers 2``; episodes per hour of
each and their ratio (the baseline is ``--workers 1`` in the same run, on
the same machine). Each run pays its own process start-ups and compiles
(persistent cache on), so on a shared 2-core machine the ratio is bounded
by the free cores.

(b) The VLM path: a local fake OpenAI-compatible server
(``harness.testing_server.ScriptedServer``) answers every chat completion
after ``latency_s`` (default 2 s). Each "episode" is ``rounds`` planner
calls through the real ``openai`` client wrapped by the run's endpoint limit
(``parallel.limited_client``, ``--max-concurrency`` = the worker count) plus
``cpu_ms`` of CPU work per round (the harness's own per-round compute:
small); ``episodes`` of them run on 1, 2, 4, 8 worker processes
(``parallel.map_jobs``, spawn). Reported: wall time, episodes per hour,
speed-up vs 1 worker and the ideal (``ceil(episodes / W)`` waves); the wall
time includes the workers' process start-up (and ``span_s``, from the first
worker ready to the last episode done, leaves it out). Physics and rendering are not
in (b): it isolates the latency-bound part that parallel workers overlap.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import tempfile
import time
from pathlib import Path

# the workers unpickle ``endpoint_episode`` from this module: keep its import light (no jax here; the
# study helpers ``studies.common`` are imported where used)

NAME = "bench_parallel"
__all__ = ["Config", "EndpointEpisode", "endpoint_episode", "run", "summarize", "print_report", "main"]


@dataclasses.dataclass(frozen=True)
class Config:
    quick: bool = False
    latency_s: float = 2.0
    episodes: int | None = None  # (b): default 32 (quick 16)
    rounds: int | None = None  # (b): planner calls per episode, default 2 (quick 1)
    cpu_ms: float = 5.0  # (b): CPU per round
    workers: tuple[int, ...] = (1, 2, 4, 8)
    ablation: bool = True  # (a)
    tasks: tuple[str, ...] | None = None  # (a): default push_apple (quick) / duck_box push_apple
    cache_dir: str | None = None

    def resolved(self) -> Config:
        return dataclasses.replace(
            self, episodes=self.episodes or (16 if self.quick else 32), rounds=self.rounds or (1 if self.quick else 2),
            tasks=self.tasks or (("push_apple",) if self.quick else ("duck_box", "push_apple")))


@dataclasses.dataclass(frozen=True)
class EndpointEpisode:
    """A worker's share of (b): ``episodes`` episodes in a row (one worker
    process per shard, as ``knowbody run --workers``), each ``rounds`` chat
    completions to ``base_url`` holding a slot of the endpoint limit, each
    followed by ``cpu_ms`` of CPU work."""

    base_url: str
    rounds: int
    cpu_ms: float
    slots_dir: str
    limit: int
    episodes: int = 1


def endpoint_episode(job: EndpointEpisode) -> dict:
    """Run a worker's (b) episodes; its start and end times (after its
    imports: ``start``; process start-up is in the caller's wall time)."""
    import openai

    from knowbody_jax.parallel import EndpointSlots, limited_client

    t0 = time.time()
    client = limited_client(openai.OpenAI(base_url=job.base_url, api_key="EMPTY", timeout=60, max_retries=0),
                            EndpointSlots(job.slots_dir, job.base_url, job.limit))
    for _ in range(job.episodes * job.rounds):
        raw = client.chat.completions.with_raw_response.create(
            model="scripted-model", messages=[{"role": "user", "content": "next decision"}])
        raw.parse()
        t = time.process_time()
        while (time.process_time() - t) * 1000.0 < job.cpu_ms:
            pass
    return {"start": t0, "end": time.time()}


def _vlm(cfg: Config, prog) -> dict:
    """(b): the fake VLM at 1..8 workers."""
    from knowbody_jax.harness.testing_server import ScriptedServer, reply_content
    from knowbody_jax.parallel import map_jobs

    rows = []
    bar = prog.add_task("(b) fake VLM", total=len(cfg.workers))
    with tempfile.TemporaryDirectory() as tmp, ScriptedServer(
            default=reply_content("ok").delayed(cfg.latency_s), lifetime_s=3600) as srv:
        for w in cfg.workers:
            share = [cfg.episodes // w + (i < cfg.episodes % w) for i in range(w)]  # episodes per worker
            jobs = [EndpointEpisode(srv.base_url, cfg.rounds, cfg.cpu_ms, str(Path(tmp) / f"w{w}"), w, k)
                    for k in share if k]
            srv.max_in_flight = 0
            t0 = time.perf_counter()
            spans = map_jobs(endpoint_episode, jobs, workers=w)
            wall = time.perf_counter() - t0
            ideal = math.ceil(cfg.episodes / w) * cfg.rounds * cfg.latency_s
            span = max(x["end"] for x in spans) - min(x["start"] for x in spans)  # workers up (imports done)
            rows.append({"workers": w, "wall_s": wall, "episodes_per_hour": 3600.0 * cfg.episodes / wall,
                         "span_s": span, "startup_s": wall - span, "max_in_flight": srv.max_in_flight,
                         "ideal_wall_s": ideal})
            prog.advance(bar)
    base = rows[0]["wall_s"]
    for r in rows:
        r["speedup"] = base / r["wall_s"]
        r["speedup_after_startup"] = rows[0]["span_s"] / r["span_s"]
        r["ideal_speedup"] = rows[0]["ideal_wall_s"] / r["ideal_wall_s"]
    return {"latency_s": cfg.latency_s, "episodes": cfg.episodes, "rounds": cfg.rounds, "cpu_ms": cfg.cpu_ms,
            "rows": rows, "note": "wall time includes spawning the worker processes and their imports (startup_s); "
                                  "span_s: first worker ready to last episode done; max_in_flight is what the "
                                  "server saw (the endpoint limit is the worker count)"}


def _ablation(cfg: Config, prog) -> dict:
    from knowbody_jax.studies import ablation as A

    rows = []
    bar = prog.add_task("(a) scripted ablation", total=2)
    with tempfile.TemporaryDirectory() as tmp:
        for w in (1, 2):
            acfg = A.Config(quick=True, tasks=cfg.tasks, planners=("knowbody", "native"), workers=w,
                            continual_attempts=0, out=str(Path(tmp) / f"w{w}"), cache_dir=cfg.cache_dir,
                            resamples=200)
            res = A.run(acfg)
            tp = res.figures["throughput"]
            rows.append({"workers": w, "episodes": tp["episodes"], "robot_instances": tp["robot_instances"],
                         "wall_s": res.figures["wall_s"], "episodes_per_hour": tp["episodes_per_hour"],
                         "episodes_key": sorted((e["episode_id"], e["shard"], bool(e["success"]), int(e["rounds"]))
                                                for e in res.arrays["episodes"])})
            prog.advance(bar)
    same = rows[0].pop("episodes_key") == rows[1].pop("episodes_key")
    return {"tasks": list(cfg.tasks), "rows": rows, "ratio_2_vs_1": rows[1]["episodes_per_hour"] /
            rows[0]["episodes_per_hour"], "same_episodes": same,
            "note": "study --quick (levels none typical, declared body) with planners knowbody native; each run "
                    "includes its process start-ups and compiles (persistent cache)"}


def run(config: Config = Config(), progress=None):
    """The benchmark at ``config`` (module docstring): a ``StudyResult``."""
    from knowbody_jax.studies import common as C

    cfg = config.resolved()
    prog = progress or C.NullProgress()
    t0 = time.perf_counter()
    figures = {"device": C.device_line(), "machine": C.machine(), "config": dataclasses.asdict(cfg)}
    figures["vlm"] = _vlm(cfg, prog)
    if cfg.ablation:
        figures["ablation"] = _ablation(cfg, prog)
    figures["wall_s"] = time.perf_counter() - t0
    return C.StudyResult(figures)


def summarize(result) -> dict:
    from knowbody_jax.studies import common as C

    return C.finite_json(result.figures)


def print_report(summary: dict, con) -> None:
    from rich.table import Table

    v = summary["vlm"]
    tb = Table(title=f"(b) fake VLM, {v['latency_s']:g} s per call, one process per worker: {v['episodes']} "
                     f"episodes x {v['rounds']} rounds ({summary['device']})")
    for c in ("workers", "wall s", "episodes / h", "speed-up", "span s", "speed-up after start-up", "ideal",
              "max in flight"):
        tb.add_column(c)
    for r in v["rows"]:
        tb.add_row(str(r["workers"]), f"{r['wall_s']:.1f}", f"{r['episodes_per_hour']:.0f}", f"{r['speedup']:.2f}",
                   f"{r['span_s']:.1f}", f"{r['speedup_after_startup']:.2f}", f"{r['ideal_speedup']:.2f}",
                   str(r["max_in_flight"]))
    con.print(tb)
    a = summary.get("ablation")
    if a:
        tb = Table(title=f"(a) scripted ablation --quick, tasks {' '.join(a['tasks'])}")
        for c in ("workers", "episodes", "instances", "wall s", "episodes / h"):
            tb.add_column(c)
        for r in a["rows"]:
            tb.add_row(str(r["workers"]), str(r["episodes"]), str(r["robot_instances"]), f"{r['wall_s']:.1f}",
                       f"{r['episodes_per_hour']:.0f}")
        con.print(tb)
        con.print(f"ratio 2 vs 1 workers: {a['ratio_2_vs_1']:.2f}; same episodes: {a['same_episodes']}")


def build_parser() -> argparse.ArgumentParser:
    from knowbody_jax.studies import common as C

    p = argparse.ArgumentParser(prog="bench_parallel", description=__doc__.split("\n\n")[0])
    C.add_quick(p, "(b) 16 episodes x 1 round, (a) push_apple only")
    p.add_argument("--latency", type=float, default=2.0, help="(b) seconds per fake VLM call")
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--rounds", type=int, default=None)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--no-ablation", action="store_true", help="skip (a)")
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    C.add_cache_dir(p)
    return p


def main(argv: list[str] | None = None) -> int:
    from knowbody_jax.studies import common as C

    args = build_parser().parse_args(argv)
    if args.workers[0] != 1 or any(not 1 <= w <= 64 for w in args.workers):
        print("bench_parallel: error: --workers must start with 1 (the baseline) and stay in [1, 64]")
        return 2
    cfg = Config(quick=args.quick, latency_s=args.latency, episodes=args.episodes, rounds=args.rounds,
                 workers=tuple(args.workers), ablation=not args.no_ablation, cache_dir=args.cache_dir or None)
    C.setup_cache(args.cache_dir)
    con = C.console(wide=True)
    with C.progress(con) as prog:
        result = run(cfg, progress=prog)
    summary = summarize(result)
    print_report(summary, con)
    if args.json:
        C.write_json(args.json, summary)
        con.print(f"figures -> {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
