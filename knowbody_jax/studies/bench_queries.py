"""Warm latency of the three body queries, per query type, vs an eager baseline.

For ``image_direction``, ``active_part_relation`` and ``motion_feasibility``
(``knowbody_jax.queries``) this measures, after one warm-up call:

* ``full``: the whole query as a planner tool call sees it - request checks,
  binding to the latest observation in E and the episode pin, the jitted
  core, the response assembly and its schema check (the default fast
  structural check; ``--jsonschema`` uses jsonschema on every response);
* ``core``: the jitted numerical core through the query's padding and
  unpacking, host arrays in, host arrays out (``queries.image_direction_core``
  / ``active_part_core`` / ``queries.check_one_path``);
* ``compute``: the jitted core alone on prepared inputs, timed to
  ``jax.block_until_ready`` (no padding, no unpacking; for
  ``motion_feasibility`` the program a passing query runs,
  ``queries.feasibility_flat`` with the first gate config); ``full -
  compute`` is the Python side (request checks, waypoints, response,
  validation) plus what a cold cache costs the core inside the full query;
* ``eager``: the baseline - the same core computation un-jitted
  (``jax.disable_jit()``), measured in the same run on the same inputs;
* for ``motion_feasibility`` also ``scan_compute``: the previous single-path
  design (``feasibility.check_paths_core`` on a batch of one: a scan over
  every padded sample slot and vmapped cold solves), same inputs, same run;
  and the warm full query of an unreachable target (``unreachable``), where
  the cold endpoint / flip solves run; and ``breakdown``
  (``_feasibility_breakdown``): the core timed inside the full query, the
  full query without the core, and the strict ``json.dumps`` of the response.

Each timing block is repeated ``--repeats`` times (the machine is shared):
figures are the median and p90 over all timed calls, plus the spread of the
per-repeat medians. The body is the published one of ``--store DIR`` when
given (e.g. B0 from ``knowbody body init``; the store is only read), else
``body.init.declared_body`` (declared hardware only); either is published
into a scratch store for the run. The feasibility eager baseline takes about a
minute per call on 2 CPU cores; ``--quick`` skips it (reported as null).

Library use: ``summarize(run(Config(quick=True)))``, ``print_report``,
``plot``; ``main(argv)`` is ``knowbody bench queries``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time

import knowbody_jax  # noqa: F401  (XLA flags before jax)
import jax
import numpy as np

from knowbody_jax.studies import common as C

NAME = "bench_queries"


def _time(fn, n: int, warm: int = 1) -> np.ndarray:
    for _ in range(warm):
        fn()
    ts = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        ts[i] = time.perf_counter() - t0
    return ts * 1e6


def _stats(us, repeats: list | None = None) -> dict | None:
    if us is None:
        return None
    us = np.asarray(us)
    out = {"median_us": float(np.median(us)), "p90_us": float(np.percentile(us, 90)),
           "p95_us": float(np.percentile(us, 95)), "n": int(us.size)}
    if repeats:
        out["repeat_medians_us"] = [float(np.median(r)) for r in repeats]
    return out


def _repeat(fn, n: int, k: int) -> tuple[np.ndarray, list]:
    """k blocks of n timed calls (one warm-up each): all samples and the blocks."""
    blocks = [_time(fn, n) for _ in range(k)]
    return np.concatenate(blocks), blocks


def _feasibility_breakdown(Q, full, n: int, k: int) -> dict:
    """Where a passing ``motion_feasibility`` query's time goes (medians, us):
    ``compute_in_query`` - the jitted core (``queries.feasibility_flat``, to
    ``block_until_ready``) timed inside the full query, where the caches are
    colder than in the ``compute`` loop; ``python_only`` - the full query
    with the core answering from its first result (everything but the core:
    request checks, binding, waypoints, packing, response, validation);
    ``strict_json`` - ``json.dumps(allow_nan=False)`` of the response (part
    of the validation). The core is restored afterwards."""
    import json

    core = Q.feasibility_flat
    inside: list = []

    def timed(*a, **kw):
        t0 = time.perf_counter()
        out = jax.block_until_ready(core(*a, **kw))
        inside.append(time.perf_counter() - t0)
        return out

    memo: dict = {}

    def answered(*a, **kw):
        key = kw["config"]
        if key not in memo:
            memo[key] = jax.block_until_ready(core(*a, **kw))
        return memo[key]

    try:
        Q.feasibility_flat = timed
        _repeat(full, n, k)
        Q.feasibility_flat = answered
        py, py_b = _repeat(full, n, k)
    finally:
        Q.feasibility_flat = core
    resp = full()
    js, js_b = _repeat(lambda: json.dumps(resp, allow_nan=False), n, k)
    return {"compute_in_query": _stats(np.asarray(inside) * 1e6), "python_only": _stats(py, py_b),
            "strict_json": _stats(js, js_b)}


def build_parser():
    p = argparse.ArgumentParser(prog=NAME, description=(
        "Warm latency (median, p90 in us) of image_direction, active_part_relation and motion_feasibility: the "
        "full query, the jitted core, and the same core eager (jax.disable_jit) as the baseline."))
    p.add_argument("--quick", action="store_true",
                   help="fewer repetitions, no eager feasibility baseline (< 1 min on 2 CPU cores)")
    p.add_argument("--reps", type=int, help="timed calls per query and repeat (default 500; quick 100); feasibility / 2")
    p.add_argument("--baseline-reps", type=int, help="timed eager calls (default 20; quick 5); feasibility 1")
    p.add_argument("--repeats", type=int, default=3, help="timing blocks per measurement (default %(default)s)")
    p.add_argument("--store", metavar="DIR", help="benchmark the published body of this store (default: a "
                                                  "declared-hardware body in a temporary store)")
    p.add_argument("--jsonschema", action="store_true", help="validate every response with jsonschema")
    p.add_argument("--float64", action="store_true", help="enable jax x64 (default float32)")
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    p.add_argument("--out", metavar="DIR", default=f"out/{NAME}", help="plot directory (default %(default)s)")
    p.add_argument("--no-plot", action="store_true")
    return p


@dataclasses.dataclass(frozen=True)
class Config:
    """The benchmark's settings (the command-line flags); None = the default for ``quick``."""

    quick: bool = False
    reps: int | None = None  # timed calls per query and repeat (500; quick 100); feasibility / 2
    baseline_reps: int | None = None  # timed eager calls (20; quick 5); feasibility 1
    repeats: int = 3  # timing blocks per measurement
    store: str | None = None  # benchmark the published body of this store (only read)
    jsonschema: bool = False  # validate every response with jsonschema
    float64: bool = False


def run(config: Config = Config(), progress=None) -> C.StudyResult:
    """Warm latency of the three queries (module docstring)."""
    args = config
    prog = progress if progress is not None else C.NullProgress()
    if args.float64:
        jax.config.update("jax_enable_x64", True)
    import mujoco

    from knowbody_jax._host import mat_to_quat
    from knowbody_jax import feasibility as F
    from knowbody_jax.body.codec import record_observation
    from knowbody_jax.body.init import declared_body
    from knowbody_jax import queries as Q
    from knowbody_jax.sim import control
    from knowbody_jax.sim.tasks import TASKS
    from knowbody_jax.store import Knowledge, Store

    reps = args.reps or (100 if args.quick else 500)
    breps = args.baseline_reps or (5 if args.quick else 20)
    device = C.device_line()

    model = TASKS["bread_basket"].load_model()
    data = mujoco.MjData(model)
    TASKS["bread_basket"].reset(model, data, 0)
    if args.store:  # the store is only read: its body is published into a scratch store
        with Store.open(args.store) as src:
            body = src.registry.published_body()
        body_src = "published body of " + args.store
    else:
        body = declared_body(model)
        body_src = "declared-hardware body"
    tmp = tempfile.TemporaryDirectory()
    store = Store.open(tmp.name, create=True)
    store.registry.publish(body, Knowledge())
    ep = f"bench-{os.getpid()}-{int(time.time())}"
    store.registry.begin_episode(ep)
    obs = control.observe(model, data, None)
    oid = f"{ep}:o0"
    record_observation(store.evidence, ep, obs, oid)
    ctx = Q.QueryContext(store, ep, validate_output="jsonschema" if args.jsonschema else True)
    v = ctx.view
    bid = ctx.body_id
    R_t, p_t, q = obs["R_t"], obs["p_t"], obs["q"]
    W, H = v.image_size
    x_o = p_t + R_t @ np.array([0.01, -0.02, 0.2])
    seg = {"frame": "base", "target": {"kind": "displacement", "translation_m": [0.0, 0.0, 0.03], "rotation": None}}
    reqs = {
        "image_direction": {"observation_id": oid, "body_id": bid, "direction_image": [1.0, 0.3],
                            "point_image": [0.5 * W, 0.45 * H]},
        "active_part_relation": {"observation_id": oid, "body_id": bid, "functional_part": "fingertip_center",
                                 "target": {"frame": "base", "point_m": x_o.tolist(), "error_m": [0.002] * 3}},
        "motion_feasibility": {"observation_id": oid, "body_id": bid, "segments": [seg]},
    }
    tab = v.parts["fingertip_center"]
    z3 = np.zeros(3)
    n_app = R_t @ v.R_ee_tcp[:, 2]
    P = (p_t + np.array([0.0, 0.0, 0.03]))[None]
    Qt = mat_to_quat(R_t)[None]
    fcfg = ctx.feasibility_config
    dt = np.dtype(v.dtype)
    scene = jax.tree_util.tree_map(lambda x: np.asarray(x, dt) if x.dtype != bool else x, ctx.scene)
    cores = {
        "image_direction": lambda: Q.unpack_direction(Q.image_direction_core(
            v.response, np.array([0.5 * W, 0.45 * H]), np.array([1.0, 0.3]), R_t, v.response_config)),
        "active_part_relation": lambda: Q.unpack_active_part(Q.active_part_core(
            tab, float(obs["opening"]), float(obs["opening"]), p_t, R_t, x_o, np.full(3, 0.002), n_app, z3, 0.0,
            ctx.functional_config)),
        "motion_feasibility": lambda: Q.check_one_path(v, q, P, Qt, True, fcfg, scene),
    }
    # compute only: the jitted cores on prepared inputs, to block_until_ready
    dir_in = (v.response, np.array([0.5 * W, 0.45 * H]), np.array([1.0, 0.3]), R_t)
    part_in = (tab, float(obs["opening"]), float(obs["opening"]), p_t, R_t, x_o, np.full(3, 0.002), n_app, z3, 0.0)
    arm = Q.query_arm(v, fcfg)
    # the program a passing query runs: the plain (first) gate config on the packed input
    feas_in = (*arm, Q.pack_flat(q, P, Qt, True, 1, dt), scene)
    plain = Q.gate_configs(fcfg)[0]
    computes = {
        "image_direction": lambda: jax.block_until_ready(Q.image_direction_core(*dir_in, v.response_config)),
        "active_part_relation": lambda: jax.block_until_ready(Q.active_part_core(*part_in, ctx.functional_config)),
        "motion_feasibility": lambda: jax.block_until_ready(Q.feasibility_flat(*feas_in, config=plain)),
    }
    # the previous single-path design: the batched scan core on a batch of one
    scan_in = (v.chain, np.asarray(q, dt)[None], np.eye(3, dtype=dt), np.zeros(3, dt), True, np.asarray(P, dt)[None],
               np.asarray(Qt, dt)[None], np.ones((1, 1), bool))
    scan_compute = lambda: jax.block_until_ready(F.check_paths_core(*scan_in, config=fcfg))  # noqa: E731
    far = {"observation_id": oid, "body_id": bid, "segments": [
        {"frame": "base", "target": {"kind": "displacement", "translation_m": [0.6, 0.0, 0.0], "rotation": None}}]}
    K = max(1, args.repeats)
    fig: dict = {"device": device, "backend": jax.default_backend(), "float64": bool(args.float64),
                 "body": body_src, "body_id": bid, "validation": "jsonschema" if args.jsonschema else "fast",
                 "repeats": K, "queries": {}}
    task = prog.add_task("queries", total=3)
    for name, req in reqs.items():
        n = reps if name != "motion_feasibility" else max(20, reps // 2)
        t0 = time.perf_counter()
        first = Q.query(ctx, name, req)
        compile_s = time.perf_counter() - t0
        limitation = None if first["status"] == "supported" else (first.get("limitations") or [None])[0]
        full, full_b = _repeat(lambda: Q.query(ctx, name, req), n, K)
        core, core_b = _repeat(cores[name], n, K)
        comp, comp_b = _repeat(computes[name], n, K)
        eager = None
        if name != "motion_feasibility" or not args.quick:
            with jax.disable_jit():
                eager = _time(cores[name], breps if name != "motion_feasibility" else 1,
                              warm=1 if name != "motion_feasibility" else 0)
        fs, cs, ms, es = _stats(full, full_b), _stats(core, core_b), _stats(comp, comp_b), _stats(eager)
        row = {"status": first["status"], "first_limitation": limitation, "first_call_s": compile_s, "full": fs,
               "core": cs, "compute": ms, "python_us": fs["median_us"] - ms["median_us"], "eager_baseline": es,
               "eager_over_core": None if es is None else es["median_us"] / cs["median_us"],
               "eager_over_full": None if es is None else es["median_us"] / fs["median_us"]}
        if name == "motion_feasibility":
            t0 = time.perf_counter()
            scan_compute()
            row["scan_first_call_s"] = time.perf_counter() - t0
            sc, sc_b = _repeat(scan_compute, n, K)
            row["scan_compute"] = _stats(sc, sc_b)
            row["scan_over_compute"] = row["scan_compute"]["median_us"] / ms["median_us"]
            un = Q.query(ctx, name, far)
            uf, uf_b = _repeat(lambda: Q.query(ctx, name, far), max(5, n // 10), K)
            row["unreachable"] = {"status": un["status"], "endpoint_reachable": (un["result"] or {}).get(
                "endpoint_reachable"), "first_failed_stage": (un["result"] or {}).get("first_failed_stage"),
                "full": _stats(uf, uf_b)}
            row["breakdown"] = _feasibility_breakdown(Q, lambda: Q.query(ctx, name, req), n, K)
        fig["queries"][name] = row
        prog.advance(task)
    store.close()
    tmp.cleanup()
    return C.StudyResult(fig)


def summarize(result: C.StudyResult) -> dict:
    """The figures, JSON-ready (non-finite floats as None)."""
    return C.finite_json(result.figures)


def print_report(summary: dict, con=None) -> None:
    """The latency table and the feasibility lines (from ``summarize``)."""
    from rich.table import Table

    fig = summary
    device, K, body_src = fig["device"], fig["repeats"], fig["body"]
    con = con or C.console()
    con.print(f"[bold]{NAME}[/] on {device}; {'float64' if fig['float64'] else 'float32'}")
    for name, r in fig["queries"].items():
        if r["status"] != "supported":
            con.print(f"[red]{name} is {r['status']}: {[r['first_limitation']]}[/red]")
    t = Table(title=f"warm latency (us), median / p90 over {K} repeats - {device}")
    for col in ("query", "full median", "full p90", "compute median", "compute p90", "python", "core median",
                "eager median", "eager/core", "first call s"):
        t.add_column(col, justify="right" if col != "query" else "left")
    for name, r in fig["queries"].items():
        e = r["eager_baseline"]
        t.add_row(name, f"{r['full']['median_us']:.0f}", f"{r['full']['p90_us']:.0f}",
                  f"{r['compute']['median_us']:.0f}", f"{r['compute']['p90_us']:.0f}", f"{r['python_us']:.0f}",
                  f"{r['core']['median_us']:.0f}", "-" if e is None else f"{e['median_us']:.0f}",
                  "-" if e is None else f"{r['eager_over_core']:.0f}x", f"{r['first_call_s']:.1f}")
    con.print(t)
    mf = fig["queries"]["motion_feasibility"]
    con.print(f"motion_feasibility full-query medians per repeat: "
              f"{', '.join(f'{x:.0f}' for x in mf['full']['repeat_medians_us'])} us")
    con.print(f"motion_feasibility compute {mf['compute']['median_us']:.0f} us vs the previous scan design "
              f"(check_paths_core, batch of one) {mf['scan_compute']['median_us']:.0f} us: "
              f"{mf['scan_over_compute']:.1f}x; unreachable target ({mf['unreachable']['first_failed_stage']}): "
              f"full {mf['unreachable']['full']['median_us']:.0f} us median")
    bd = mf.get("breakdown")
    if bd:
        con.print(f"motion_feasibility breakdown (medians): core inside the query {bd['compute_in_query']['median_us']:.0f}"
                  f" us, everything else {bd['python_only']['median_us']:.0f} us (of which strict json.dumps "
                  f"{bd['strict_json']['median_us']:.0f} us)")
    con.print(f"baseline: the same core, eager (jax.disable_jit), same inputs, same run; body: {body_src}")


def plot(result: C.StudyResult, out: str) -> str:
    """latency.png in ``out``: median full / jitted / eager latency per query; returns the path."""
    fig = result.figures
    device = fig["device"]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out, exist_ok=True)
    names = list(fig["queries"])
    f, ax = plt.subplots(figsize=(6, 3.4))
    xs = np.arange(len(names))
    for k, (lab, key, col) in enumerate((("full query", "full", "tab:blue"), ("jitted core", "core", "tab:green"),
                                         ("eager core", "eager_baseline", "tab:gray"))):
        vals = [(fig["queries"][nm][key] or {}).get("median_us", np.nan) for nm in names]
        ax.bar(xs + (k - 1) * 0.27, vals, 0.27, label=lab, color=col)
    ax.set_xticks(xs, [nm.replace("_", "\n") for nm in names], fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("median latency (us)")
    ax.legend(fontsize=7)
    ax.set_title(device, fontsize=7)
    f.tight_layout()
    f.savefig(os.path.join(out, "latency.png"), dpi=120)
    plt.close(f)
    return os.path.join(out, "latency.png")


def config_from_args(args: argparse.Namespace) -> Config:
    """The ``Config`` of parsed command-line flags."""
    return Config(quick=args.quick, reps=args.reps, baseline_reps=args.baseline_reps, repeats=args.repeats,
                  store=args.store, jsonschema=args.jsonschema, float64=args.float64)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import sys

    from rich.console import Console

    con = Console(width=None if sys.stdout.isatty() else 120)
    with C.progress(con) as prog:
        result = run(config_from_args(args), progress=prog)
    summary = summarize(result)
    print_report(summary, con)
    if not args.no_plot:
        con.print(f"plot -> {plot(result, args.out)}")
    if args.json:
        C.write_json(args.json, summary)
        con.print(f"figures -> {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
