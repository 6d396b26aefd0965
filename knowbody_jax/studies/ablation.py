"""``knowbody study ablation``: the paper's comparison on robots that differ
from their datasheet (issue #15, "An honest offline ablation").

Design: tasks x deviation levels x planners x N paired trials. One robot
instance per (level, trial k): the hardware sample ``sim.hardware.
sample_hardware(level, hardware_seed + k)``, its own evidence store (B0
recorded on that robot, ``run.run_instance``) under
``OUT/robots/<level>-<k>/``, shared by every task and planner of trial k.
Paired: within an instance every planner meets the same layout (seed
``seed + k + 1000 * task_index``) on the same robot; trial k has the same
layouts at every level. The planners (``harness.scripted``): ``knowbody``
(the pinned B0, every body relation through the queries), ``native`` (the
datasheet body, no body queries), ``oracle`` (the true sampled body; upper
bound); success is the judge's verdict (privileged, ``harness.judge``).

Figures per (task, level, planner): ``successes``, ``attempts``,
``success_rate`` and ``success_ci`` (the Wilson score 95 % interval of the
counts), ``mean_rounds`` on successes and ``rounds_ci`` (seeded percentile
bootstrap of that mean over the successful trials; None without
successes); per (task, level) and planner pair the paired success
difference with a bootstrap interval over trials. The continual part
(``--continual-attempts``, one typical instance, knowbody, ``--protocol
continual``): rounds against the successful-trial index per task, with the
B and K versions each episode pinned and the rules / bodies published at
each boundary.

``--workers N``: the robot instances run in N local processes
(``parallel.map_jobs``: spawned processes; each writes its own
store; the job is the plain picklable ``InstanceJob`` -> ``run_job``). The
study merges their summaries into ``OUT/index.json``: every shard, its
hardware digest and its evidence / registry heads (``knowbody evidence
verify OUT/robots/<shard>/store --summary OUT/robots/<shard>/summary.json``
checks one). A scripted run gives the same per-episode results with 1 and N
workers (the workers run with the parent's JAX numerics settings).
Each shard writes its HTML report (``report.write_report``,
``OUT/robots/<shard>/report/index.html``, its path in the shard's entry of
``index.json``; ``--no-report`` skips them). B0 comes from the B0 cache
(``body.cache``, keyed by the hardware sample, ``InitConfig``, assets and
code): a rerun of the study, and the level-``none`` instances (one
datasheet sample), reuse a recorded B0 instead of recording it again.
``--ray ADDRESS``: the same jobs as Ray tasks (``parallel.map_jobs``) on
the cluster at ADDRESS, or a local Ray (``local``); Ray is the optional
extra ``pip install 'knowbody-jax[ray]'``.
``--resume``: shards with a ``summary.json`` of the same job are reused,
a shard with a store but no summary is resumed (``knowbody run
--resume``).

``--quick``: one task (duck_box), levels none and typical, the three
planners, one trial, the declared-hardware body (no B0 recording), a
two-attempt continual part: the machinery in about a minute, not figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

from knowbody_jax.parallel import jax_settings
from knowbody_jax.stats import wilson_interval  # noqa: F401  (re-exported: the study's interval)
from knowbody_jax.studies import common as C

NAME = "ablation"
LEVELS = ("none", "typical", "large")  # sim.hardware.LEVELS
PLANNERS = ("knowbody", "native", "oracle")
QUICK_TASKS = ("duck_box",)
QUICK_LEVELS = ("none", "typical")
#: JAX settings a worker process takes from its parent (same numerics in every process).
#: Per-episode fields kept in the study's results (the store has the rest).
EPISODE_FIELDS = ("episode_id", "task", "planner", "trial", "seed", "success", "rounds", "reason",
                  "verifier_success", "body_id", "knowledge_id", "episode_ids", "body_ids", "knowledge_ids")

__all__ = ["Config", "InstanceJob", "run_job", "jobs_for", "run", "summarize", "print_report", "plot", "main",
           "config_from_args", "build_parser", "wilson_interval", "bootstrap_mean_interval", "aggregate",
           "LEVELS", "PLANNERS"]


# --------------------------------------------------------------------------
# statistics


def bootstrap_mean_interval(values, *, seed: int, n_resamples: int = 2000,
                            conf: float = 0.95) -> tuple[float, float] | None:
    """Percentile bootstrap interval of the mean of ``values`` (resampling
    the values with replacement, ``numpy.random.default_rng(seed)``); None
    for no values; a single value gives the degenerate (v, v)."""
    v = np.asarray(values, float)
    if v.size == 0:
        return None
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, v.size, size=(n_resamples, v.size))].mean(axis=1)
    a = (1 - conf) / 2
    return (float(np.quantile(means, a)), float(np.quantile(means, 1 - a)))


def _paired_difference(a, b, *, seed: int, n_resamples: int) -> dict:
    """Success difference a - b over paired trials (same k), with a
    bootstrap interval resampling the trials."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size == 0:
        return {"difference": None, "ci": None, "pairs": 0}
    d = a - b
    return {"difference": float(d.mean()), "ci": bootstrap_mean_interval(d, seed=seed, n_resamples=n_resamples),
            "pairs": int(d.size)}


def aggregate(episodes: list[dict], *, tasks, levels, planners, seed: int = 0, n_resamples: int = 2000) -> dict:
    """Per task, level and planner: counts, Wilson interval, rounds on
    successes with a bootstrap interval; per (task, level) the paired
    differences between planners. ``episodes``: rows with ``task``,
    ``level``, ``planner``, ``k``, ``success``, ``rounds``."""
    out: dict = {}
    paired: dict = {}
    for ti, task in enumerate(tasks):
        for li, level in enumerate(levels):
            by_pl = {}
            for pi, pl in enumerate(planners):
                rows = sorted((r for r in episodes if (r["task"], r["level"], r["planner"]) == (task, level, pl)),
                              key=lambda r: r["k"])
                by_pl[pl] = rows
                n, k = len(rows), sum(bool(r["success"]) for r in rows)
                rounds = [int(r["rounds"]) for r in rows if r["success"]]
                out.setdefault(task, {}).setdefault(level, {})[pl] = {
                    "successes": k, "attempts": n, "success_rate": None if n == 0 else k / n,
                    "success_ci": wilson_interval(k, n),
                    "mean_rounds": float(np.mean(rounds)) if rounds else None,
                    "rounds_ci": bootstrap_mean_interval(rounds, seed=seed + 7919 * (ti * 97 + li * 13 + pi),
                                                         n_resamples=n_resamples),
                    "rounds_on_successes": rounds, "trials": [r["k"] for r in rows]}
            for i, a in enumerate(planners):
                for b in planners[i + 1:]:
                    ka = {r["k"]: r["success"] for r in by_pl[a]}
                    kb = {r["k"]: r["success"] for r in by_pl[b]}
                    ks = sorted(set(ka) & set(kb))
                    paired.setdefault(task, {}).setdefault(level, {})[f"{a}-{b}"] = _paired_difference(
                        [ka[k] for k in ks], [kb[k] for k in ks], seed=seed + 31 * (ti * 7 + li),
                        n_resamples=n_resamples)
    return {"results": out, "paired": paired}


# --------------------------------------------------------------------------
# one robot instance (a worker's job)


@dataclasses.dataclass(frozen=True)
class InstanceJob:
    """One robot instance of the study: plain data, picklable (a local
    process or, later, a Ray task runs ``run_job`` on it)."""

    shard: str  # e.g. "typical-3": the folder under OUT/robots/
    out_dir: str
    level: str
    k: int
    hardware_seed: int
    tasks: tuple[str, ...]
    planners: tuple[str, ...]
    seed: int  # layout base seed of the instance (trial 0 of its store)
    body: str = "b0"
    protocol: str = "fixed"
    max_attempts: int = 8
    images: bool = True
    cache_dir: str | None = None
    overwrite: bool = False
    resume: bool = False
    jax_settings: tuple[tuple[str, object], ...] = ()
    report: bool = True  # the shard's HTML report (OUT/robots/<shard>/report/index.html)

    def key(self) -> dict:
        """What a reused shard must match (``--resume``)."""
        return {"level": self.level, "hardware_seed": self.hardware_seed, "tasks": list(self.tasks),
                "planners": list(self.planners), "seed": self.seed, "body": self.body, "protocol": self.protocol,
                "max_attempts": self.max_attempts, "images": self.images}


def run_job(job: InstanceJob) -> dict:
    """Run one robot instance (``run.run_instance``) and return its shard
    record: hardware digest, store heads and the per-episode results."""
    import jax

    for name, value in job.jax_settings:
        jax.config.update(name, value)
    from knowbody_jax.run import run_instance
    from knowbody_jax.sim.hardware import sample_hardware

    out_dir = Path(job.out_dir)
    summary_path = out_dir / "summary.json"
    hw = sample_hardware(job.level, job.hardware_seed)
    out, reused = None, False
    if job.resume and summary_path.is_file():
        old = json.loads(summary_path.read_text())
        if old.get("study_job") == job.key() and (old.get("hardware") or {}).get("digest") == hw.digest():
            out, reused = old, True  # this shard finished before: reuse it
    if out is None:
        resume = job.resume and (out_dir / "store").exists()
        out = run_instance(out_dir, hw, tasks=job.tasks, planners=job.planners, trials=1, seed=job.seed,
                           protocol=job.protocol, quiet=True, body=job.body, max_attempts=job.max_attempts,
                           images=job.images, overwrite=job.overwrite and not resume, resume=resume,
                           cache_dir=job.cache_dir, report=job.report)
        out["study_job"] = job.key()
        from knowbody_jax.wire import jsonable

        summary_path.write_text(json.dumps(jsonable(out, nan="null", unknown="str"), indent=1, allow_nan=False))
    episodes = [{f: r.get(f) for f in EPISODE_FIELDS} | {"level": job.level, "k": job.k, "shard": job.shard}
                for r in out["episodes"]]
    return {"shard": job.shard, "level": job.level, "k": job.k, "hardware_seed": job.hardware_seed,
            "hardware_digest": hw.digest(), "hardware": hw.to_json(), "protocol": job.protocol,
            "dir": str(out_dir), "store": str(out_dir / "store"), "summary": str(summary_path),
            "evidence_head": out["evidence_head"], "evidence_seq": out["evidence_seq"],
            "registry_head": out["registry_head"], "wall_s": out["wall_s"], "reused": reused, "episodes": episodes,
            "learning": out.get("learning") or [], "published": out.get("published") or [],
            "run_summary": out.get("summary") or {},
            "report": out.get("report") or (str(out_dir / "report" / "index.html")
                                            if reused and (out_dir / "report" / "index.html").is_file() else None),
            "b0_cache": out.get("b0_cache")}


# --------------------------------------------------------------------------
# library: config, run, summarize, report, plot


@dataclasses.dataclass(frozen=True)
class Config:
    """The study's settings (the command-line flags); None = the default
    (quick or full)."""

    quick: bool = False
    tasks: tuple[str, ...] | None = None  # default the four tasks (quick: duck_box)
    levels: tuple[str, ...] | None = None  # default none typical large (quick: none typical)
    planners: tuple[str, ...] = PLANNERS
    trials: int | None = None  # N paired trials per (task, level, planner): default 20 (quick 1)
    seed: int = 0  # layout seeds: seed + k + 1000 * task index
    hardware_seed: int = 0  # instance (level, k): sample_hardware(level, hardware_seed + k)
    body: str | None = None  # b0 (default) or declared (quick)
    workers: int = 1
    ray: str | None = None  # a Ray cluster address (or "local"): the instances as Ray tasks
    out: str = "out/ablation"
    continual_attempts: int | None = None  # continual part on one typical instance (default 8, quick 2; 0 = off)
    resamples: int = 2000
    images: bool = True
    cache_dir: str | None = dataclasses.field(  # the JAX persistent cache of every worker (None: off)
        default_factory=lambda: os.environ.get(C.CACHE_ENV, C.DEFAULT_CACHE) or None)
    overwrite: bool = False
    resume: bool = False
    report: bool = True  # an HTML report per shard (``knowbody report``), linked from index.json

    def resolved(self) -> "Config":
        from knowbody_jax.harness.task_contracts import EVAL_TASKS

        q = self.quick
        return dataclasses.replace(
            self, tasks=tuple(self.tasks or (QUICK_TASKS if q else EVAL_TASKS)),
            levels=tuple(self.levels or (QUICK_LEVELS if q else LEVELS)), planners=tuple(self.planners),
            trials=self.trials or (1 if q else 20), body=self.body or ("declared" if q else "b0"),
            continual_attempts=(2 if q else 8) if self.continual_attempts is None else self.continual_attempts)


def config_problem(cfg: Config) -> str | None:
    """The first problem of a resolved config, as one line (None: fine)."""
    from knowbody_jax.harness.task_contracts import EVAL_TASKS
    from knowbody_jax.run import MAX_SEED, MAX_TRIALS

    if not cfg.tasks or any(t not in EVAL_TASKS for t in cfg.tasks):
        return f"--tasks must be among {list(EVAL_TASKS)}, got {list(cfg.tasks)}"
    if not cfg.levels or any(lv not in LEVELS for lv in cfg.levels):
        return f"--levels must be among {list(LEVELS)}, got {list(cfg.levels)}"
    if not cfg.planners or any(p not in PLANNERS for p in cfg.planners):
        return f"--planners must be among {list(PLANNERS)}, got {list(cfg.planners)}"
    if not 1 <= cfg.trials <= 1000:
        return f"--trials must be in [1, 1000] (layout seeds seed + k stay below the next task's), got {cfg.trials}"
    if not 1 <= cfg.workers <= 256:
        return f"--workers must be in [1, 256], got {cfg.workers}"
    if cfg.ray is not None:
        from knowbody_jax.parallel import ray_module

        try:
            ray_module()
        except RuntimeError as e:
            return str(e)
    if not 0 <= cfg.continual_attempts <= MAX_TRIALS:
        return f"--continual-attempts must be in [0, {MAX_TRIALS}], got {cfg.continual_attempts}"
    if not (0 <= cfg.seed <= MAX_SEED - 1000 and 0 <= cfg.hardware_seed <= MAX_SEED - cfg.trials):
        return f"--seed and --hardware-seed must be in [0, {MAX_SEED - 1000}]"
    if cfg.body not in ("b0", "declared"):
        return f"--body must be b0 or declared, got {cfg.body!r}"
    if not 10 <= cfg.resamples <= 1_000_000:
        return f"--resamples must be in [10, 1000000], got {cfg.resamples}"
    if cfg.overwrite and cfg.resume:
        return "--resume continues the shards and --overwrite replaces them: pass one of them"
    return None


def jobs_for(cfg: Config) -> list[InstanceJob]:
    """The study's robot instances: one per (level, k), then the continual
    instance (typical, k = 0) when ``continual_attempts`` > 0."""
    cfg = cfg.resolved()
    root = Path(cfg.out) / "robots"
    common = dict(body=cfg.body, images=cfg.images, cache_dir=cfg.cache_dir, overwrite=cfg.overwrite,
                  resume=cfg.resume, jax_settings=jax_settings(), report=cfg.report)
    jobs = [InstanceJob(shard=f"{lv}-{k}", out_dir=str(root / f"{lv}-{k}"), level=lv, k=k,
                        hardware_seed=cfg.hardware_seed + k, tasks=cfg.tasks, planners=cfg.planners,
                        seed=cfg.seed + k, **common)
            for k in range(cfg.trials) for lv in cfg.levels]
    if cfg.continual_attempts:
        jobs.append(InstanceJob(shard="continual-typical-0", out_dir=str(root / "continual-typical-0"),
                                level="typical", k=0, hardware_seed=cfg.hardware_seed, tasks=cfg.tasks,
                                planners=("knowbody",), seed=cfg.seed, protocol="continual",
                                max_attempts=cfg.continual_attempts, **common))
    return jobs


def shards_problem(jobs: list[InstanceJob]) -> str | None:
    """Why the shards' stores cannot be written (an earlier study's store
    without ``--overwrite`` / ``--resume``, or a folder that is no store),
    checked before any work (``run.store_dir_problem``)."""
    from knowbody_jax.run import store_dir_problem

    for job in jobs:
        why = store_dir_problem(Path(job.out_dir) / "store",
                                argparse.Namespace(resume=False, overwrite=job.overwrite or job.resume))
        if why:
            return f"shard {job.shard}: {why}"
    return None


def _run_jobs(jobs: list[InstanceJob], workers: int, progress, ray: str | None = None) -> list[dict]:
    """The robot instances in this process, ``workers`` spawned processes or
    as Ray tasks (``parallel.map_jobs``), in job order."""
    from knowbody_jax.parallel import map_jobs

    prog = progress or C.NullProgress()
    bar = prog.add_task(f"robot instances ({workers} worker{'s' if workers > 1 else ''})", total=len(jobs))
    return map_jobs(run_job, jobs, workers=workers, ray=ray, on_done=lambda i, s: prog.advance(bar))


def _continual(shard: dict | None) -> dict | None:
    """The continual part: per task, rounds vs successful-trial index, the
    (B, K) each attempt pinned, and what each boundary published."""
    if shard is None:
        return None
    learned = {x["episode_id"]: x["learning"] for x in shard["learning"]}
    per_task: dict = {}
    for r in shard["episodes"]:
        d = per_task.setdefault(r["task"], {"attempts": [], "rounds_per_success": [], "versions_per_success": []})
        lrn = learned.get(r["episode_id"]) or {}
        d["attempts"].append({"episode_id": r["episode_id"], "success": bool(r["success"]), "rounds": r["rounds"],
                              "body_id": r["body_id"], "knowledge_id": r["knowledge_id"],
                              "published_after": {"rules": lrn.get("published") or [], "body": lrn.get("body"),
                                                  "head": lrn.get("head")}})
        if r["success"]:
            d["rounds_per_success"].append(int(r["rounds"]))
            d["versions_per_success"].append({"body_id": r["body_id"], "knowledge_id": r["knowledge_id"]})
    return {"shard": shard["shard"], "hardware_digest": shard["hardware_digest"], "tasks": per_task,
            "published": shard["published"], "evidence_head": shard["evidence_head"],
            "registry_head": shard["registry_head"]}


def run(config: Config = Config(), progress=None) -> C.StudyResult:
    """The study at ``config`` (module docstring). Figures: ``results``
    {task: {level: {planner: ...}}}, ``paired``, ``continual``,
    ``instances`` (every shard with its hardware digest and heads),
    ``index``, ``config``, ``device``, ``wall_s``; ``arrays``: the
    per-episode rows."""
    cfg = config.resolved()
    why = config_problem(cfg)
    if why:
        raise ValueError(why)
    t0 = time.perf_counter()
    jobs = jobs_for(cfg)
    why = shards_problem(jobs)
    if why:
        raise ValueError(why)
    shards = _run_jobs(jobs, cfg.workers, progress, ray=cfg.ray)
    fixed = [s for s in shards if s["protocol"] == "fixed"]
    episodes = [r for s in fixed for r in s["episodes"]]
    agg = aggregate(episodes, tasks=cfg.tasks, levels=cfg.levels, planners=cfg.planners, seed=cfg.seed,
                    n_resamples=cfg.resamples)
    instances = [{k: s[k] for k in ("shard", "level", "k", "hardware_seed", "hardware_digest", "protocol", "dir",
                                    "store", "summary", "evidence_head", "evidence_seq", "registry_head", "wall_s",
                                    "reused", "report", "b0_cache")}
                 for s in shards]
    index = Path(cfg.out) / "index.json"
    C.write_json(str(index), {"study": NAME, "config": _config_json(cfg), "shards": instances,
                              "note": "one evidence store per robot instance; check a shard with `knowbody evidence "
                                      "verify <store> --summary <summary>`"})
    wall = time.perf_counter() - t0
    ran = [s for s in shards if not s["reused"]]
    n_eps = sum(len(s["episodes"]) for s in ran)  # run by this invocation (a resume reuses finished shards)
    figures = {"device": C.device_line(), "wall_s": wall, "config": _config_json(cfg),
               "throughput": {"workers": cfg.workers, "ray": cfg.ray, "episodes": n_eps, "robot_instances": len(ran),
                              "reused_instances": len(shards) - len(ran),
                              "episodes_per_hour": 3600.0 * n_eps / wall if wall > 0 else None,
                              "instance_wall_s": C.stats([s["wall_s"] for s in ran]),
                              "note": "wall time includes each instance's B0 (body b0) and, with workers > 1, "
                                      "each process's start and compiles (persistent cache)"},
               "machine": C.machine(), **agg,
               "continual": _continual(next((s for s in shards if s["protocol"] == "continual"), None)),
               "instances": instances, "index": str(index),
               "episodes": episodes,
               "note": "simulated FR3 tasks; one sampled robot instance per (level, trial), shared by all tasks and "
                       "planners (paired: same layouts and hardware); success is the judge's verdict; Wilson 95 % "
                       "intervals on the counts, percentile bootstrap (seeded) on the mean rounds of successes"}
    return C.StudyResult(figures, {"episodes": episodes, "shards": shards})


def _config_json(cfg: Config) -> dict:
    d = dataclasses.asdict(cfg)
    d.pop("cache_dir")
    return d


def summarize(result: C.StudyResult) -> dict:
    """The figures, JSON-ready (non-finite floats as None)."""
    return C.finite_json(result.figures)


def _ci(ci, spec=".2f") -> str:
    return "-" if ci is None else f"[{ci[0]:{spec}}, {ci[1]:{spec}}]"


def print_report(summary: dict, con=None) -> None:
    """The success table with intervals and the continual part."""
    from rich.table import Table

    con = con or C.console(wide=True)
    cfg = summary["config"]
    tb = Table(title=f"ablation: success (Wilson 95 %) and rounds on successes (bootstrap 95 %), "
                     f"N = {cfg['trials']} paired trials")
    for col in ("task", "level", *cfg["planners"]):
        tb.add_column(col)
    for task, per_level in summary["results"].items():
        for level, per_pl in per_level.items():
            row = [task, level]
            for pl in cfg["planners"]:
                d = per_pl[pl]
                rate = "-" if d["success_rate"] is None else f"{d['successes']}/{d['attempts']} {_ci(d['success_ci'])}"
                rounds = "" if d["mean_rounds"] is None else f"\n{d['mean_rounds']:.1f} r {_ci(d['rounds_ci'], '.1f')}"
                row.append(rate + rounds)
            tb.add_row(*row)
    con.print(tb)
    for task, per_level in summary.get("paired", {}).items():
        for level, pairs in per_level.items():
            con.print(f"  {task} / {level}: " + "; ".join(
                f"{name} {C.fmt(d['difference'], '+.2f')} {_ci(d['ci'], '+.2f')}" for name, d in pairs.items()))
    cont = summary.get("continual")
    if cont:
        for task, d in cont["tasks"].items():
            pubs = [f"after {a['episode_id']}: {len(a['published_after']['rules'])} rule(s)"
                    + (" + body" if (a["published_after"]["body"] or {}).get("published") else "")
                    for a in d["attempts"]
                    if a["published_after"]["rules"] or (a["published_after"]["body"] or {}).get("published")]
            con.print(f"continual ({cont['shard']}) {task}: rounds per success {d['rounds_per_success'] or '-'} "
                      f"over {len(d['attempts'])} attempts; published: {', '.join(pubs) or 'nothing'}")
    tp = summary["throughput"]
    con.print(f"{len(summary['instances'])} robot instances, {tp['episodes']} episodes, index {summary['index']}; "
              f"wall {summary['wall_s']:.0f} s with {tp['workers']} worker(s) "
              f"({C.fmt(tp['episodes_per_hour'], '.0f')} episodes/h) on {summary['device']}")


def plot(result: C.StudyResult, out: str) -> str | None:
    """``OUT/ablation.png``: success rate vs deviation level per planner,
    one panel per task, Wilson 95 % bars; and (continual part) rounds vs
    successful-trial index per task with the B / K version changes marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_d = result.figures
    cfg = fig_d["config"]
    tasks, levels, planners = cfg["tasks"], cfg["levels"], cfg["planners"]
    cont = fig_d.get("continual")
    ncol = len(tasks) + (1 if cont else 0)
    fig, axes = plt.subplots(1, ncol, figsize=(3.2 * ncol, 3.2), squeeze=False)
    x = np.arange(len(levels))
    for ax, task in zip(axes[0], tasks):
        for j, pl in enumerate(planners):
            off = (j - (len(planners) - 1) / 2) * 0.08
            ds = [fig_d["results"][task][lv][pl] for lv in levels]
            rate = np.array([np.nan if d["success_rate"] is None else d["success_rate"] for d in ds])
            lo = np.array([np.nan if d["success_ci"] is None else d["success_ci"][0] for d in ds])
            hi = np.array([np.nan if d["success_ci"] is None else d["success_ci"][1] for d in ds])
            ax.errorbar(x + off, rate, yerr=[rate - lo, hi - rate], marker="o", capsize=3, label=pl)
        ax.set_xticks(x, levels)
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("deviation level")
    axes[0][0].set_ylabel(f"success rate (Wilson 95 %, N={cfg['trials']})")
    axes[0][0].legend(fontsize=7)
    if cont:
        ax = axes[0][-1]
        for task, d in cont["tasks"].items():
            r = d["rounds_per_success"]
            if not r:
                continue
            idx = np.arange(1, len(r) + 1)
            ax.plot(idx, r, marker="o", label=task)
            vers = d["versions_per_success"]
            for i in range(1, len(vers)):
                changed = [n for n, key in (("B", "body_id"), ("K", "knowledge_id"))
                           if vers[i][key] != vers[i - 1][key]]
                if changed:
                    ax.annotate("+".join(changed), (idx[i], r[i]), textcoords="offset points", xytext=(0, 6),
                                fontsize=7, ha="center")
        from matplotlib.ticker import MaxNLocator

        ax.xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))
        n_max = max([len(d["rounds_per_success"]) for d in cont["tasks"].values()] + [1])
        ax.set_xlim(0.5, n_max + 0.5)
        ax.set_xlabel("successful-trial index")
        ax.set_ylabel("reasoning rounds")
        ax.set_title("continual, knowbody (B / K: new version)", fontsize=9)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(out) / "ablation.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


# --------------------------------------------------------------------------
# command line


def build_parser() -> argparse.ArgumentParser:
    from knowbody_jax.harness.task_contracts import EVAL_TASKS

    p = argparse.ArgumentParser(
        prog="knowbody study ablation",
        description="Tasks x deviation levels x planners (knowbody / native / oracle) x N paired trials on sampled "
                    "robot instances (one per level and trial), Wilson intervals, bootstrap rounds, the continual "
                    "protocol on one typical instance.", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    C.add_quick(p, "one task, levels none and typical, one trial, the declared body, two continual attempts "
                   "(about a minute; the machinery, not figures)")
    C.add_output(p, NAME)
    p.add_argument("--tasks", nargs="+", choices=list(EVAL_TASKS), default=None, help="default all four")
    p.add_argument("--levels", nargs="+", choices=list(LEVELS), default=None, help="default none typical large")
    p.add_argument("--planners", nargs="+", choices=list(PLANNERS), default=list(PLANNERS))
    p.add_argument("--trials", type=int, default=None, help="N paired trials per (task, level, planner); default 20")
    C.add_seed(p)
    p.add_argument("--hardware-seed", type=int, default=0,
                   help="instance (level, k) samples sample_hardware(level, hardware_seed + k)")
    p.add_argument("--body", choices=("b0", "declared"), default=None,
                   help="b0: B0 recorded on each robot instance (~1 min each); declared: the datasheet body "
                        "(default b0; quick declared)")
    p.add_argument("--workers", type=int, default=1, help="local processes over robot instances")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run the robot instances as Ray tasks on the cluster at ADDRESS (auto, ray://host:port) or a "
                        "local Ray (local); needs pip install 'knowbody-jax[ray]'")
    p.add_argument("--continual-attempts", type=int, default=None,
                   help="continual protocol attempts per task on one typical instance (default 8; quick 2; 0 off)")
    p.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples")
    p.add_argument("--no-images", action="store_true", help="do not attach images to the planner context")
    p.add_argument("--overwrite", action="store_true", help="replace the shards' stores from an earlier study")
    p.add_argument("--resume", action="store_true",
                   help="reuse finished shards (same job), resume a shard's store that has no summary yet")
    p.add_argument("--no-report", action="store_true",
                   help="do not write each shard's HTML report (OUT/robots/<shard>/report/index.html)")
    C.add_cache_dir(p)
    return p


def config_from_args(args: argparse.Namespace) -> Config:
    """The ``Config`` of parsed command-line flags."""
    return Config(quick=args.quick, tasks=tuple(args.tasks) if args.tasks else None,
                  levels=tuple(args.levels) if args.levels else None, planners=tuple(dict.fromkeys(args.planners)),
                  trials=args.trials, seed=args.seed, hardware_seed=args.hardware_seed, body=args.body,
                  workers=args.workers, ray=args.ray, out=args.out, continual_attempts=args.continual_attempts,
                  resamples=args.resamples, images=not args.no_images, cache_dir=args.cache_dir or None,
                  overwrite=args.overwrite, resume=args.resume, report=not args.no_report)


def main(argv: list[str] | None = None) -> int:
    import sys

    args = build_parser().parse_args(argv)
    cfg = config_from_args(args).resolved()
    why = config_problem(cfg)
    if why:
        print(f"knowbody study ablation: error: {why}", file=sys.stderr)
        return 2
    C.setup_cache(args.cache_dir)
    con = C.console(wide=True)
    n_inst = len(jobs_for(cfg))
    con.print(f"[bold]{NAME}[/] on {C.device_line()}: {len(cfg.tasks)} tasks x {len(cfg.levels)} levels x "
              f"{len(cfg.planners)} planners x {cfg.trials} trials; {n_inst} robot instances, {cfg.workers} workers, "
              f"body {cfg.body}")
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    try:
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=con) as prog:
            result = run(cfg, progress=prog)
    except ValueError as e:  # a shard's store refused (e.g. an earlier study's, without --overwrite / --resume)
        print(f"knowbody study ablation: error: {e}", file=sys.stderr)
        return 2
    summary = summarize(result)
    print_report(summary, con)
    reports = [s["report"] for s in result.figures["instances"] if s.get("report")]
    if reports:
        con.print(f"reports (one per robot instance, listed in {result.figures['index']}): "
                  f"{Path(cfg.out) / 'robots' / '*' / 'report' / 'index.html'}")
    if not args.no_plot:
        con.print(f"plot -> {plot(result, args.out)}")
    if args.json:
        C.write_json(args.json, summary)
        con.print(f"figures -> {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
