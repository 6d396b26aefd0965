"""Episodes in parallel (issue #18): local worker processes or a Ray
cluster, one evidence store per worker, and a per-endpoint request limit.

Executors (``map_jobs``): ``workers == 1`` runs the jobs in this process,
in order; ``workers > 1`` in a ``concurrent.futures.ProcessPoolExecutor``
with the ``spawn`` context (no forked JAX / MuJoCo state); ``ray=ADDRESS``
as ``ray.remote`` tasks (one CPU each) on an existing cluster
(``ray.init(address=ADDRESS)``, e.g. ``auto`` or ``ray://host:10001``) or,
with ``ray="local"``, on a local Ray started here (``ray.init(num_cpus=
workers)``); a Ray already initialized by the caller is used as it is.
On a multi-node cluster the output directory must be on a filesystem that
every node shares (each task writes its shard's store there).
Ray is an optional extra (``pip install 'knowbody-jax[ray]'``). The jobs
are plain picklable data and a top-level function; no scheduler of our own.

Sharding ``knowbody run`` (``run_sharded``): the fixed protocol's trial plan
(``run.TrialPlan``) is split into units (task, trial); every planner of a
unit runs in the same shard (paired trials stay paired: same layout seed,
same robot instance, same B0), units go to shards round-robin
(``shard_units``). Shard ``i`` is a ``knowbody run`` of the same robot
instance restricted to its units (``--shard i/N``), writing its own store
under ``OUT/shards/<i>/store``. With ``--body b0`` the parent first puts B0
into every shard store from the B0 cache (``body.cache.get_or_init``: one
recording, verified copies), so all shards pin the same B0 (same body id).
Each per-episode result is a function of (task, planner, layout seed,
robot instance, pinned body) only, so a scripted run gives the same
per-episode results with 1 and N workers. The parent merges the shard
summaries (``merge_summaries``: episodes in trial-plan order, the table
recomputed) into ``OUT/summary.json`` and writes ``OUT/index.json``
naming every shard, its store, summary and evidence / registry heads
(check one with ``knowbody evidence verify <store> --summary <summary>``;
the merged summary has no single chain head of its own).

Endpoint limit (``EndpointSlots``): at most ``limit`` requests in flight
to one base URL across all processes of a run: ``limit`` lock files under
``DIR/<sha256(base_url)[:16]>/``, a request holds one (``fcntl.flock``,
released by the kernel if its process dies). ``limited_client`` wraps an
``openai.OpenAI`` client so that every chat completion holds a slot. 429
backoff is the planner's ``RetryPolicy`` (Retry-After honoured, exponential
with jitter, bounded tries).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import hashlib
import json
import multiprocessing
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["RAY_MISSING", "ray_module", "map_jobs", "EndpointSlots", "limited_client", "shard_units", "ShardJob",
           "run_shard", "jax_settings", "merge_summaries", "prepare_b0", "run_sharded", "sharding_problem", "MAX_WORKERS"]

MAX_WORKERS = 256
RAY_MISSING = "--ray needs Ray, an optional extra: pip install 'knowbody-jax[ray]'"


# --------------------------------------------------------------------------
# executors


def ray_module():
    """``import ray``, or ``RuntimeError(RAY_MISSING)``."""
    try:
        import ray
    except ImportError:
        raise RuntimeError(RAY_MISSING) from None
    return ray


@contextlib.contextmanager
def _ray_session(address: str, workers: int):
    ray = ray_module()
    started = False
    if not ray.is_initialized():
        # workers import this package: hand them the driver's import path (a checkout, not only an install)
        env = {"env_vars": {"PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}}
        if address == "local":
            ray.init(num_cpus=max(1, workers), include_dashboard=False, runtime_env=env, log_to_driver=False)
        else:
            ray.init(address=address, runtime_env=env, log_to_driver=False)
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def map_jobs(fn: Callable[[Any], Any], jobs: Sequence[Any], *, workers: int = 1, ray: str | None = None,
             on_done: Callable[[int, Any], None] | None = None) -> list:
    """``[fn(job) for job in jobs]``, run in this process (``workers == 1``,
    no ``ray``), in ``workers`` spawned local processes, or as Ray tasks
    (``ray``: a cluster address, or ``local``). ``fn`` is a top-level
    function and the jobs picklable. Results come back in job order;
    ``on_done(i, result)`` as each finishes. A job's exception is raised
    here (the other jobs' results are lost with it)."""
    if not 1 <= workers <= MAX_WORKERS:
        raise ValueError(f"workers must be in [1, {MAX_WORKERS}], got {workers}")
    jobs = list(jobs)
    out: list = [None] * len(jobs)
    if ray is not None:
        with _ray_session(ray, workers) as r:
            task = r.remote(num_cpus=1, max_retries=0)(fn)
            refs = {task.remote(job): i for i, job in enumerate(jobs)}
            pending = list(refs)
            while pending:
                ready, pending = r.wait(pending, num_returns=1)
                for ref in ready:
                    out[refs[ref]] = r.get(ref)
                    if on_done is not None:
                        on_done(refs[ref], out[refs[ref]])
        return out
    if workers == 1 or len(jobs) <= 1:
        for i, job in enumerate(jobs):
            out[i] = fn(job)
            if on_done is not None:
                on_done(i, out[i])
        return out
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
        futs = {pool.submit(fn, job): i for i, job in enumerate(jobs)}
        for fut in concurrent.futures.as_completed(futs):
            out[futs[fut]] = fut.result()
            if on_done is not None:
                on_done(futs[fut], out[futs[fut]])
    return out


# --------------------------------------------------------------------------
# per-endpoint request limit across processes


class EndpointSlots:
    """At most ``limit`` holders at a time across processes, keyed by
    ``base_url``: ``limit`` lock files under ``root/<sha256(base_url)[:16]>/``
    (``fcntl.flock``; a dead holder's lock is released by the kernel).
    ``with slots.hold(): ...`` waits (polling every ``poll_s``) for a free
    slot. Picklable (the files are opened per hold)."""

    def __init__(self, root: str | os.PathLike, base_url: str | None, limit: int, *, poll_s: float = 0.02):
        if not 1 <= int(limit) <= 10_000:
            raise ValueError(f"--max-concurrency must be in [1, 10000], got {limit}")
        self.root, self.base_url, self.limit, self.poll_s = Path(root), str(base_url or "default"), int(limit), poll_s
        self.dir = self.root / hashlib.sha256(self.base_url.encode()).hexdigest()[:16]

    @contextlib.contextmanager
    def hold(self):
        import fcntl

        self.dir.mkdir(parents=True, exist_ok=True)
        while True:
            for k in range(self.limit):
                f = open(self.dir / f"slot-{k}.lock", "a+")
                try:
                    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    f.close()
                    continue
                try:
                    yield k
                finally:
                    fcntl.flock(f, fcntl.LOCK_UN)
                    f.close()
                return
            time.sleep(self.poll_s)


class _Limited:
    """``client.chat.completions.with_raw_response.create`` holding a slot."""

    def __init__(self, client, slots: EndpointSlots):
        self._client, self._slots = client, slots

    @property
    def chat(self):
        return self

    @property
    def completions(self):
        return self

    @property
    def with_raw_response(self):
        return self

    def create(self, **kwargs):
        with self._slots.hold():
            return self._client.chat.completions.with_raw_response.create(**kwargs)

    def __getattr__(self, name):  # anything else: the wrapped client's
        if name == "send":  # not a transport of our own (OpenAIPlanner asks that directly)
            raise AttributeError(name)
        return getattr(self._client, name)


def limited_client(client, slots: EndpointSlots | None):
    """``client`` (an ``openai.OpenAI``) whose chat completions each hold
    one of ``slots`` while in flight (``slots`` None: the client itself)."""
    return client if slots is None else _Limited(client, slots)


# --------------------------------------------------------------------------
# sharding ``knowbody run``


def shard_units(plan: Iterable[dict], n: int) -> list[list[tuple[str, int]]]:
    """The plan's units (task, trial) in plan order, dealt round-robin to
    ``n`` shards (every planner of a unit in one shard); empty shards
    dropped."""
    units = list(dict.fromkeys((p["task"], int(p["trial"])) for p in plan))
    shards = [units[i::n] for i in range(n)]
    return [s for s in shards if s]


def sharding_problem(args) -> str | None:
    """Why ``knowbody run`` cannot shard these arguments (None: it can)."""
    if not 1 <= args.workers <= MAX_WORKERS:
        return f"--workers must be in [1, {MAX_WORKERS}], got {args.workers}"
    if args.shard is not None:
        try:
            i, n = (int(x) for x in str(args.shard).split("/"))
        except ValueError:
            i, n = -1, 0
        if not 0 <= i < n <= MAX_WORKERS:
            return f"--shard must be I/N with 0 <= I < N <= {MAX_WORKERS}, got {args.shard!r}"
    mc = getattr(args, "max_concurrency", None)
    if mc is not None and (args.planner != "openai" or not 1 <= mc <= 10_000):
        return f"--max-concurrency goes with --planner openai and must be in [1, 10000], got {mc}"
    if args.workers == 1 and args.ray is None:
        return None
    if args.protocol == "continual":
        return ("--protocol continual learns across episodes in order (each boundary publishes into the next "
                "episode's K and B): run it with --workers 1 and without --ray")
    if args.planner == "replay" or args.transcript is not None:
        return "--transcript / --planner replay record or replay one request order: run them with --workers 1"
    if args.store is not None:
        return "--workers / --ray write one store per shard under OUT/shards/<i>/store: --store is for one store"
    if args.ray is not None:
        try:
            ray_module()
        except RuntimeError as e:
            return str(e)
    return None


@dataclasses.dataclass(frozen=True)
class ShardJob:
    """One shard of a sharded ``knowbody run``: the command line of the run
    plus ``--shard i/N`` and the shard's output directory."""

    index: int
    argv: tuple[str, ...]
    out_dir: str
    jax_settings: tuple[tuple[str, object], ...] = ()  # the parent's numerics (a spawned process starts fresh)


#: The JAX numerics settings a worker process takes from its parent (so a
#: scripted run gives the same results with 1 and N workers).
JAX_SETTINGS = ("jax_enable_x64", "jax_numpy_dtype_promotion", "jax_numpy_rank_promotion",
                "jax_default_matmul_precision")


def jax_settings() -> tuple[tuple[str, object], ...]:
    """This process's JAX numerics settings (``JAX_SETTINGS``), for the
    workers to run with."""
    import jax

    return tuple((name, getattr(jax.config, name)) for name in JAX_SETTINGS)


def run_shard(job: ShardJob) -> dict:
    """Run one shard (``run.main`` on its command line; its output in
    ``OUT/shards/<i>/run.log``) and return its summary with its
    ``exit_status`` (``RuntimeError`` when it wrote none)."""
    import jax

    for name, value in job.jax_settings:
        jax.config.update(name, value)
    from knowbody_jax.run import main

    path = Path(job.out_dir) / "summary.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)  # never read an earlier run's summary as this one's
    with open(path.parent / "run.log", "a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        rc = main(list(job.argv))  # the shard's table and messages go to OUT/shards/<i>/run.log
    if not path.is_file():
        raise RuntimeError(f"shard {job.index}: knowbody run exited with status {rc} and wrote no summary")
    out = json.loads(path.read_text())
    out["exit_status"] = rc
    return out


def merge_summaries(shards: Sequence[dict], plan: Iterable[dict], protocol: str) -> dict:
    """The episodes of all shards in trial-plan order, and the run's table
    (``run.summarize``) recomputed over them."""
    from knowbody_jax.run import judge_verifier_agreement, summarize

    order = {p["episode_id"]: i for i, p in enumerate(plan)}
    episodes = sorted((r | {"shard": s["shard_index"]} for s in shards for r in s["episodes"]),
                      key=lambda r: order.get(r["episode_id"], len(order)))
    return {"episodes": episodes, "summary": summarize(episodes, protocol),
            "judge_verifier": judge_verifier_agreement(episodes)}


def prepare_b0(hardware, shard_dirs: Sequence[Path], *, cache_dir=None, log: Callable[[str], None] = print,
               init_fn: Callable | None = None) -> list[tuple[str, bool]]:
    """B0 into every new shard store (``shard_dirs[i] / "store"``) from the
    B0 cache (``body.cache.get_or_init`` keyed by ``run.b0_hardware_key``,
    the key ``knowbody run`` uses without shards): the first
    records it on the robot instance when the cache has none, the others
    get verified copies, so every shard pins the same B0. A shard that
    already has a store (a resume) is left alone. ``init_fn(store,
    config)``: default ``body.init.initialize_body`` on the instance's
    model with its encoder offsets. Returns (body id, cache hit) per
    prepared shard."""
    from knowbody_jax.body.cache import get_or_init
    from knowbody_jax.body.init import InitConfig, initialize_body
    from knowbody_jax.run import b0_hardware_key, instance_model
    from knowbody_jax.store import is_store

    model = {}

    def init(store, config):
        if "m" not in model:
            model["m"] = instance_model(hardware)
        return initialize_body(store, config, model=model["m"], joint_offsets=hardware.joint_offsets_rad)

    out = []
    for d in shard_dirs:
        if is_store(Path(d) / "store"):
            continue  # resumed
        res, hit = get_or_init(Path(d) / "store", b0_hardware_key(hardware), InitConfig(), init_fn or init,
                               cache_dir=cache_dir,
                               on_refuse=lambda why: log(f"B0 cache entry refused: {why}"))
        log(f"shard {Path(d).name}: B0 {res.body_id} ({'cache hit' if hit else 'recorded and cached'})")
        out.append((res.body_id, hit))
    return out


def _store_has_manifest(store_dir: Path) -> bool:
    from knowbody_jax.store import Store

    with Store.open(store_dir) as s:
        return bool(s.evidence.find(kind="run_manifest"))


def _shard_argv(argv: Sequence[str], out_dir: Path, i: int, n: int, *, resume: bool, slots_dir: Path) -> tuple:
    """The shard's command line: the run's, less ``--overwrite`` / ``--resume``
    (the parent decided those per shard), plus its own out dir and shard."""
    own = [a for a in argv if a not in ("--overwrite", "--resume")]
    return tuple(own + ["--out", str(out_dir), "--json", str(out_dir / "summary.json"), "--shard", f"{i}/{n}",
                        "--workers", "1", "--quiet", "--endpoint-slots", str(slots_dir)]
                 + (["--resume"] if resume else []))


def _print_merged(summary: dict, console) -> None:
    from rich.table import Table

    tasks = sorted({t for per in summary.values() for t in per})
    tb = Table(title="knowbody run (merged shards): successes/attempts, mean rounds on successes")
    tb.add_column("task")
    for pl in summary:
        tb.add_column(f"{pl} success")
        tb.add_column(f"{pl} rounds")
    for t in tasks:
        row = [t]
        for per in summary.values():
            d = per.get(t)
            m = None if d is None else d["mean_rounds_on_successes"]
            row += ["-", "-"] if d is None else [f"{d['successes']}/{d['attempts']}", "-" if m is None else f"{m:.1f}"]
        tb.add_row(*row)
    console.print(tb)


def run_sharded(args, argv: Sequence[str]) -> int:
    """``knowbody run --workers N`` / ``--ray ADDRESS`` (module docstring):
    the shards' runs, then ``OUT/summary.json`` (merged) and
    ``OUT/index.json``. ``args``: the checked arguments (``run.main``),
    ``argv``: the command line they came from. Returns the exit status
    (2: a shard store refused; else the worst shard's)."""
    from rich.console import Console

    from knowbody_jax.run import TrialPlan, hardware_record
    from knowbody_jax.sim.hardware import sample_hardware
    from knowbody_jax.store import is_store, remove_store
    from knowbody_jax.studies.common import device_line, machine
    from knowbody_jax.wire import jsonable

    t0 = time.perf_counter()
    console = Console(stderr=True, quiet=args.quiet)
    plan = list(TrialPlan(args))
    n = args.workers if args.workers > 1 or args.ray is None else len(plan)
    units = shard_units(plan, n)
    n = len(units)
    out = Path(args.out)
    dirs = [out / "shards" / str(i) for i in range(n)]
    resume = []
    for d in dirs:
        st = d / "store"
        if st.exists() and not is_store(st):
            print(f"knowbody run: error: {st} exists and is not a knowbody store: refusing to use or delete it",
                  file=sys.stderr)
            return 2
        if is_store(st) and args.overwrite:
            remove_store(st)
        elif is_store(st) and not args.resume:
            print(f"knowbody run: error: shard store {st} holds a previous run: pass --overwrite to replace the "
                  "shards, --resume to continue them, or choose another --out", file=sys.stderr)
            return 2
        resume.append(is_store(st) and _store_has_manifest(st))
    hardware = sample_hardware(args.deviation, args.hardware_seed)
    where = f"Ray at {args.ray}" if args.ray is not None else f"{min(args.workers, n)} local process(es)"
    console.print(f"knowbody run: {len(plan)} trials in {n} shard(s) on {where}; paired trials stay in one shard")
    if args.body == "b0":
        if args.no_b0_cache:  # recorded once for every shard, nothing read from or left in the cache
            with tempfile.TemporaryDirectory(prefix="knowbody-b0-") as tmp:
                prepare_b0(hardware, dirs, cache_dir=tmp, log=console.print)
        else:
            prepare_b0(hardware, dirs, cache_dir=args.b0_cache_dir, log=console.print)
    slots_dir = out / "endpoint-slots"
    settings = jax_settings()
    jobs = [ShardJob(i, _shard_argv(argv, d, i, n, resume=r, slots_dir=slots_dir), str(d), settings)
            for i, (d, r) in enumerate(zip(dirs, resume))]
    done = map_jobs(run_shard, jobs, workers=min(max(args.workers, 1), n), ray=args.ray,
                    on_done=lambda i, s: console.print(f"shard {i}: {len(s['episodes'])} episode(s), "
                                                       f"{s['wall_s']:.0f} s, status {s['exit_status']}"))
    for i, s in enumerate(done):
        s["shard_index"] = i
    merged = merge_summaries(done, plan, args.protocol)
    wall = time.perf_counter() - t0
    shards = [{"index": i, "units": [list(u) for u in units[i]], "dir": str(dirs[i]), "store": s["store"],
               "summary": str(dirs[i] / "summary.json"), "evidence_head": s["evidence_head"],
               "evidence_seq": s["evidence_seq"], "registry_head": s["registry_head"],
               "body_id": (s.get("published") or [{}])[0].get("body_id"),
               "episode_ids": [r["episode_id"] for r in s["episodes"]], "wall_s": s["wall_s"],
               "exit_status": s["exit_status"], "stopped": s.get("stopped")} for i, s in enumerate(done)]
    index = {"run": "knowbody run", "workers": args.workers, "ray": args.ray, "shards": shards,
             "hardware": hardware_record(hardware),
             "note": "one evidence store per shard of one robot instance (paired trials in one shard); check a shard "
                     "with `knowbody evidence verify <store> --summary <summary>`"}
    n_eps = len(merged["episodes"])
    summary = {"device": device_line(), "machine": machine(), "protocol": args.protocol, "planner": args.planner,
               "trials": args.trials, "tasks": args.tasks, "seed": args.seed, "deviation": args.deviation,
               "hardware_seed": args.hardware_seed, "hardware": hardware_record(hardware), "body": args.body,
               "planners_know": done[0].get("planners_know") if done else None, **merged,
               "shards": shards, "index": str(out / "index.json"),
               "throughput": {"workers": args.workers, "ray": args.ray, "shards": n, "episodes": n_eps,
                              "episodes_per_hour": 3600.0 * n_eps / wall if wall > 0 else None},
               "wall_s": wall, "stopped": next((s["stopped"] for s in done if s.get("stopped")), None),
               "note": "merged from the shards' summaries (each shard: its own store and heads, in index.json)"}
    out.mkdir(parents=True, exist_ok=True)
    text = lambda d: json.dumps(jsonable(d, nan="null", unknown="str"), indent=1, allow_nan=False)  # noqa: E731
    (out / "index.json").write_text(text(index))
    (out / "summary.json").write_text(text(summary))
    if args.json is not None:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text(summary))
    if not args.quiet:
        _print_merged(merged["summary"], Console())
    console.print(f"summary: {out / 'summary.json'}   index: {out / 'index.json'} ({n} shards, "
                  f"{n_eps} episodes, {wall:.0f} s)")
    for s in done:
        if s.get("stopped"):
            print(f"knowbody run: shard {s['shard_index']}: planner unavailable, shard stopped: {s['stopped']}",
                  file=sys.stderr)
        elif s["exit_status"] != 0:
            print(f"knowbody run: shard {s['shard_index']} exited with status {s['exit_status']} (its output: "
                  f"{dirs[s['shard_index']] / 'run.log'})", file=sys.stderr)
    return max([s["exit_status"] for s in done] or [0])
