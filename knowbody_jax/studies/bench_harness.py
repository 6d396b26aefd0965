"""Harness start-up and latency benchmark (issue #18, "No compile after start").

Two fresh processes on the same body, the same requests and the same
persistent compilation cache (``--cache-dir``, as ``knowbody run`` uses it):

* ``cold`` (the baseline): no warm-up; the first call of every tool
  (``harness.warmup.TOOLS``: the planner's tools through
  ``QueryContext.call`` and the executor's gate ``certify_motion``, plus
  ``motion_feasibility`` at every waypoint bucket) - what a run without
  warm-up pays inside its first episodes (traces, lowerings, cache loads or
  compiles) - then the warm latency (median of ``--reps`` calls);
* ``warm``: ``harness.warmup.warm_start`` (the start-up time: every bucket
  lowered and compiled, ``--workers`` compile threads), then the same first
  calls, which must trace and compile nothing (counted with
  ``warmup.CompileCounter``) and take at most ``LIMIT_MS`` each; then
  scripted KnowBody episodes (``harness.episode.run_episode``, one per
  ``--tasks`` task) with the per-round harness overhead: episode wall time
  minus the time inside the robot (physics, rendering, simulator reads)
  per reasoning round, and the compile events inside the episodes.

The figures: start-up time, per-tool first-call latency cold vs after
warm-up (and their ratio), warm medians, the largest first call after
warm-up against ``LIMIT_MS``, per-round overhead, compile events. The body
is ``body.init.declared_body`` (declared hardware), or the published body
of ``--store DIR`` (only read). ``--quick`` warms the buckets 1, 2, 4, 8 only
(the full benchmark all of ``warmup.FEASIBILITY_BUCKETS``), fewer reps and
two tasks.

Library use: ``summarize(run(Config(quick=True)))``, ``print_report``;
``main(argv)`` is ``experiments/bench_harness.py``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time

import numpy as np

from knowbody_jax.harness.clocks import RobotClock
from knowbody_jax.studies import common as C

NAME = "bench_harness"
LIMIT_MS = 50.0  # no first call above this after start-up (#18)
QUICK_BUCKETS = (1, 2, 4, 8)  # the scripted tasks reach 1-5 pieces per request


@dataclasses.dataclass(frozen=True)
class Config:
    """The benchmark's settings (the command-line flags); None = the default for ``quick``."""

    quick: bool = False
    store: str | None = None  # the published body of this store (only read); default the declared body
    tasks: tuple[str, ...] | None = None  # episodes for the per-round overhead (default: quick 2, else 4 tasks)
    buckets: tuple[int, ...] | None = None  # feasibility buckets warmed (default: quick 1, 2, 4, 8; else all)
    reps: int | None = None  # warm calls per tool (default: quick 20, else 100)
    workers: int | None = None  # compile threads of the warm-up (default min(4, CPUs))
    # the persistent compilation cache, as ``knowbody run`` uses it ('' = off)
    cache_dir: str = dataclasses.field(default_factory=lambda: os.environ.get(C.CACHE_ENV, C.DEFAULT_CACHE))
    float64: bool = False
    seed: int = 0


def _resolved(cfg: Config) -> Config:
    from knowbody_jax.harness import warmup as WU

    tasks = cfg.tasks or (("duck_box", "push_apple") if cfg.quick else ("duck_box", "push_apple", "marker_write",
                                                                         "pour"))
    return dataclasses.replace(cfg, tasks=tuple(tasks),
                               buckets=tuple(cfg.buckets or (QUICK_BUCKETS if cfg.quick else WU.FEASIBILITY_BUCKETS)),
                               reps=cfg.reps or (20 if cfg.quick else 100))


# ------------------------------------------------------------ child process
def _body(cfg: Config):
    from knowbody_jax.body.init import declared_body
    from knowbody_jax.store import Store

    if cfg.store:
        with Store.open(cfg.store) as s:
            return s.registry.published_body(), f"published body of {cfg.store}"
    return declared_body(), "declared-hardware body"


def _tool_calls(ctx, oid, buckets):
    """(label, tool, arguments) of every first call measured."""
    from knowbody_jax.harness import warmup as WU

    out = []
    for name, reqs in WU.tool_requests(oid, ctx.body_id, ctx.view).items():
        for k, r in enumerate(reqs):
            out.append((name if k == 0 else f"{name}#{k}", name, r))
    for W in buckets:
        if W > 1:
            args = WU.feasibility_request(oid, ctx.body_id, W)
            out.append((f"motion_feasibility[bucket {W}]", "motion_feasibility", args))
            out.append((f"certify_motion[bucket {W}]", "certify_motion", args))
    return out


def _first_and_warm(ctx, oid, calls, reps: int) -> dict:
    from knowbody_jax.harness import warmup as WU

    rows = {}
    for label, tool, args in calls:
        with WU.CompileCounter() as c:
            t0 = time.perf_counter()
            out = WU.call_tool(ctx, oid, tool, args)
            first = (time.perf_counter() - t0) * 1e3
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            WU.call_tool(ctx, oid, tool, args)
            ts.append((time.perf_counter() - t0) * 1e3)
        if out.get("status") == "invalid":  # a benchmark request must reach the code it measures
            raise RuntimeError(f"benchmark request {label} is invalid: {out.get('limitations')}")
        rows[label] = {"tool": tool, "status": out.get("status"), "n_pieces": (out.get("result") or {}).get("n_pieces"),
                       "first_call_ms": first,
                       "warm_median_ms": float(np.median(ts)), "warm_p90_ms": float(np.percentile(ts, 90)),
                       "compile_events": c.to_json()}
    return rows


def _episodes(store, tasks, seed: int) -> dict:
    """Scripted KnowBody episodes: per-round harness overhead (wall minus robot time) and compile events."""
    from knowbody_jax.harness import warmup as WU
    from knowbody_jax.harness.clocks import Budget, Clocks
    from knowbody_jax.harness.episode import run_episode
    from knowbody_jax.harness.robot import MujocoRobot
    from knowbody_jax.harness.scripted import ScriptedPlanner
    from knowbody_jax.harness.task_contracts import contract_for
    from knowbody_jax.harness.verifier import ScriptedVerifier
    from knowbody_jax.run import ATTACH_TOOLS, make_skill

    rows = []
    for k, task in enumerate(tasks):
        clock = RobotClock()
        robot = clock.wrap(MujocoRobot(task, seed + k))
        contract = contract_for(task, digit=robot.task_request().get("digit"))
        budget = Budget.for_task(contract, task, clocks=Clocks().new_task())
        with WU.CompileCounter() as c:
            t0 = time.perf_counter()
            try:
                res = run_episode(store, robot, ScriptedPlanner(make_skill(task), mode="knowbody"),
                                  ScriptedVerifier(robot, contract=contract), contract, episode_id=f"bench.{task}",
                                  budget=budget, attach_tools=ATTACH_TOOLS.get(task),
                                  rng=np.random.default_rng(seed + k), record_experience=False)
            finally:
                wall = time.perf_counter() - t0
                robot.close()
        rounds = max(int(res.rounds), 1)
        rows.append({"task": task, "success": bool(res.success), "rounds": int(res.rounds), "wall_s": wall,
                     "robot_s": clock.seconds, "robot_calls": clock.calls,
                     "overhead_per_round_ms": (wall - clock.seconds) / rounds * 1e3,
                     "compile_events": c.to_json()})
    return {"episodes": rows,
            "overhead_per_round_ms": float(np.median([r["overhead_per_round_ms"] for r in rows])) if rows else None,
            "compile_events_in_episodes": sum(r["compile_events"]["lowerings"] for r in rows)}


def child(mode: str, cfg: Config) -> dict:
    """One measurement process: ``cold`` (no warm-up) or ``warm``."""
    t_proc = time.perf_counter()
    import knowbody_jax  # noqa: F401
    import jax

    if cfg.float64:
        jax.config.update("jax_enable_x64", True)
    cache = C.setup_cache(cfg.cache_dir)
    import tempfile

    from knowbody_jax.harness import warmup as WU
    from knowbody_jax.store import Knowledge, Store

    body, body_src = _body(cfg)
    out: dict = {"mode": mode, "body": body_src, "body_id": body.body_id, "cache_dir": cache,
                 "device": C.device_line()}
    with tempfile.TemporaryDirectory(prefix="bench-harness-") as tmp:
        store = Store.open(tmp, create=True)
        try:
            store.registry.publish(body, Knowledge(), note="bench_harness")
            if mode == "warm":
                out["warmup"] = WU.warm_start(store, cfg.tasks, workers=cfg.workers, buckets=cfg.buckets)
                out["startup_s"] = out["warmup"]["startup_s"]
                out["ready_after_s"] = time.perf_counter() - t_proc  # imports + body + warm-up
            with WU.scratch_context(body, episode_id=f"bench-{mode}") as (ctx, oid):
                out["tools"] = _first_and_warm(ctx, oid, _tool_calls(ctx, oid, cfg.buckets), cfg.reps)
            if mode == "warm":
                out["harness"] = _episodes(store, cfg.tasks, cfg.seed)
        finally:
            store.close()
    return out


def _spawn(mode: str, cfg: Config) -> dict:
    cmd = [sys.executable, "-m", "knowbody_jax.studies.bench_harness", "--child", mode, "--config",
           json.dumps(dataclasses.asdict(cfg))]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"bench_harness {mode} process failed (rc {p.returncode}): {p.stderr[-2000:]}")
    out = json.loads(p.stdout.strip().splitlines()[-1])
    out["process_s"] = time.perf_counter() - t0
    return out


# ------------------------------------------------------------ study API
def run(config: Config = Config(), progress=None) -> C.StudyResult:
    """Cold and warm processes (module docstring); the figures compare them."""
    cfg = _resolved(config)
    prog = progress if progress is not None else C.NullProgress()
    task = prog.add_task("bench_harness (cold, warm)", total=2)
    cold = _spawn("cold", cfg)
    prog.advance(task)
    warm = _spawn("warm", cfg)
    prog.advance(task)
    tools = {}
    for label, w in warm["tools"].items():
        c = cold["tools"].get(label, {})
        tools[label] = {"tool": w["tool"], "status": w["status"], "n_pieces": w.get("n_pieces"),
                        "cold_first_call_ms": c.get("first_call_ms"),
                        "cold_first_call_lowerings": (c.get("compile_events") or {}).get("lowerings"),
                        "first_call_after_warmup_ms": w["first_call_ms"],
                        "first_call_after_warmup_lowerings": w["compile_events"]["lowerings"],
                        "warm_median_ms": w["warm_median_ms"], "warm_p90_ms": w["warm_p90_ms"],
                        "cold_over_warmed_first_call": (None if not c.get("first_call_ms") else
                                                        c["first_call_ms"] / max(w["first_call_ms"], 1e-9))}
    worst = max(tools.items(), key=lambda kv: kv[1]["first_call_after_warmup_ms"])
    fig = {"device": warm["device"], "machine": C.machine(), "config": dataclasses.asdict(cfg),
           "body": warm["body"], "body_id": warm["body_id"], "cache_dir": warm["cache_dir"],
           "startup_s": warm["startup_s"], "ready_after_s": warm["ready_after_s"],
           "warmup": {k: warm["warmup"][k] for k in ("aot_s", "compiled", "seconds", "buckets", "workers",
                                                     "compile_events", "tools_first_call_ms")},
           "tools": tools, "limit_ms": LIMIT_MS,
           "max_first_call_after_warmup_ms": worst[1]["first_call_after_warmup_ms"],
           "max_first_call_after_warmup_tool": worst[0],
           "first_calls_within_limit": all(t["first_call_after_warmup_ms"] <= LIMIT_MS for t in tools.values()),
           "first_call_compiles_after_warmup": sum(t["first_call_after_warmup_lowerings"] for t in tools.values()),
           "cold_first_calls_total_s": sum((t["cold_first_call_ms"] or 0.0) for t in tools.values()) / 1e3,
           "harness": warm["harness"],
           "baseline": "the same first calls in a fresh process without warm-up (cold), same body, requests and "
                       "persistent cache, measured in this run"}
    return C.StudyResult(fig)


def summarize(result: C.StudyResult) -> dict:
    """The figures, JSON-ready (non-finite floats as None)."""
    return C.finite_json(result.figures)


def print_report(summary: dict, con=None) -> None:
    """Start-up, the per-tool first-call table, the per-round overhead."""
    from rich.markup import escape
    from rich.table import Table

    fig = summary
    con = con or C.console()
    w = fig["warmup"]
    con.print(f"[bold]{NAME}[/] on {fig['device']}; body: {fig['body']}; persistent cache: {fig['cache_dir']}")
    con.print(f"start-up (warm_start): {fig['startup_s']:.1f} s ({len(w['compiled'])} programs, buckets "
              f"{w['buckets']}, {w['workers']} compile threads; {w['compile_events']['persistent_cache_hits']} "
              f"persistent-cache hits); ready {fig['ready_after_s']:.1f} s after process start")
    t = Table(title=f"first call: cold (no warm-up) vs after warm-up (ms) - {fig['device']}")
    for col in ("tool", "cold first", "cold lowerings", "after warm-up", "lowerings", "warm median", "cold/after"):
        t.add_column(col, justify="left" if col == "tool" else "right", no_wrap=col == "tool")
    for name, r in fig["tools"].items():
        t.add_row(escape(name), C.fmt(r["cold_first_call_ms"], ".1f"), str(r["cold_first_call_lowerings"]),
                  C.fmt(r["first_call_after_warmup_ms"], ".2f"), str(r["first_call_after_warmup_lowerings"]),
                  C.fmt(r["warm_median_ms"], ".2f"), C.fmt(r["cold_over_warmed_first_call"], ".1f"))
    con.print(t)
    ok = "[green]yes[/]" if fig["first_calls_within_limit"] else "[red]no[/]"
    con.print(f"largest first call after warm-up: {fig['max_first_call_after_warmup_ms']:.2f} ms "
              f"({escape(fig['max_first_call_after_warmup_tool'])}); all <= {fig['limit_ms']:.0f} ms: {ok}; compile events "
              f"on first calls after warm-up: {fig['first_call_compiles_after_warmup']}; cold first calls total "
              f"{fig['cold_first_calls_total_s']:.1f} s")
    h = fig["harness"]
    for e in h["episodes"]:
        con.print(f"  episode {e['task']}: {e['rounds']} rounds, wall {e['wall_s']:.2f} s, robot (physics, "
                  f"rendering) {e['robot_s']:.2f} s -> harness overhead {e['overhead_per_round_ms']:.0f} ms/round; "
                  f"compile events {e['compile_events']['lowerings']} {e['compile_events']['lowered']}")
    con.print(f"per-round harness overhead (median over episodes, excluding physics and rendering): "
              f"{C.fmt(h['overhead_per_round_ms'], '.0f')} ms")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=NAME, description=(
        "Harness start-up time (AOT warm-up of every query and gate shape), first-call latency of every tool "
        "cold vs after warm-up, warm latency, and per-round harness overhead excluding physics and rendering."))
    C.add_quick(p, "buckets 1, 2, 4, 8 only, 20 reps, two episodes (a few minutes on 2 CPU cores)")
    p.add_argument("--store", metavar="DIR", help="the published body of this store (only read); default the "
                                                  "declared-hardware body")
    p.add_argument("--tasks", nargs="+", default=None, help="episode tasks for the per-round overhead")
    p.add_argument("--buckets", nargs="+", type=int, default=None, help="feasibility buckets to warm")
    p.add_argument("--reps", type=int, default=None, help="warm calls per tool")
    p.add_argument("--workers", type=int, default=None, help="compile threads of the warm-up")
    p.add_argument("--float64", action="store_true", help="enable jax x64 (default float32)")
    C.add_seed(p)
    C.add_cache_dir(p)
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    p.add_argument("--child", choices=("cold", "warm"), help=argparse.SUPPRESS)
    p.add_argument("--config", help=argparse.SUPPRESS)
    return p


def config_from_args(args: argparse.Namespace) -> Config:
    return Config(quick=args.quick, store=args.store, tasks=tuple(args.tasks) if args.tasks else None,
                  buckets=tuple(args.buckets) if args.buckets else None, reps=args.reps, workers=args.workers,
                  cache_dir=args.cache_dir, float64=args.float64, seed=args.seed)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.child:
        d = json.loads(args.config)
        cfg = Config(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
        out = child(args.child, cfg)
        sys.stdout.write("\n" + json.dumps(C.finite_json(out), allow_nan=False) + "\n")
        return 0
    con = C.console(wide=True)
    with C.progress(con) as prog:
        result = run(config_from_args(args), progress=prog)
    summary = summarize(result)
    print_report(summary, con)
    if args.json:
        C.write_json(args.json, summary)
        con.print(f"figures -> {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
