"""``knowbody run``: the main job (paper section "Real-Robot Evaluation",
figure ``fig:task_results``), on ONE simulated robot instance that differs
from its datasheet.

The robot instance: ``--deviation none|typical|large`` (default typical) and
``--hardware-seed S`` pick ``sim.hardware.sample_hardware(level, S)`` (wrist
camera mount rotation / roll / offset, fingertip extensions, hand-mount yaw,
marker grasp depth, joint-offset calibration errors; the ranges are in that
module's docstring); every episode's ``MujocoRobot`` carries the sample, and
B0 is recorded on that robot (``body.init.initialize_body(store, config,
model=the sampled model, joint_offsets=its encoder offsets)``; C stays the
datasheet's). The sample's JSON and digest go into the run manifest and the
summary (``hardware``): simulator side, in no planner context. ``--resume``
re-samples the stored run's instance and refuses a digest that differs.

Default (fixed-budget protocol): the four simulated tasks x ``--trials``
(default 2) paired trials, ``--planners`` (default ``knowbody native``):
``knowbody`` holds the pinned B0 and asks the body queries, ``native`` the
datasheet body without body queries, ``oracle`` the true sampled body
(``body.init.oracle_body(B0, sim.hardware.true_body_facts(...))``, published
after the other planners' episodes and before its own, so that they pin B0
and it pins the oracle body; the layouts stay paired). All use the same
sensing, skills and budgets; the run prints what each planner knows and,
per episode, the object poses it sensed (perception from the RGB-D views);
the simulator's state is read only by the judge, for the reported success.
Prints the paper's table (successes / attempts per task, mean reasoning
rounds on successes), writes the evidence store, a JSON summary and one
image strip (the three views at the end) per trial.

``--quick``: one trial per task and planner (continual: two attempts) with
the declared-hardware body, on the datasheet robot (``--deviation none``)
unless ``--deviation`` is given: on that robot the declared body is the true
body, so the smoke test checks the loop (about a minute), not the body model.

``run_instance(out_dir, hardware, *, tasks, planners, trials, seed, ...)``:
the same run as a library call (one robot instance = one store; used by
``studies.ablation``), returning the summary.

``--protocol continual``: persistent updates on; each task is attempted
until five successes are recorded (at most ``--max-attempts``); after every
episode the boundary step (``harness.learning.after_episode``) discovers,
validates and publishes rules into K and refits, validates and publishes B
(dependent rules withheld and revalidated); later episodes pin the new
(B, K), see the applicable rules in their context, and reuse learned task
parameters; rounds per success and the B / K version of every episode are
reported.

Clocks and budgets (table ``tab:clocks``): each trial (continual: each
attempt) is a task contract (``tau``) with one ``Budget`` shared by its
episodes (``e``, one physical evidence group each; ``--episodes-per-task``
> 1 starts another episode of the same contract, on a freshly reset scene,
when one ends without success and without exhausting the budget; a resume
continues its episode); every record carries the clocks.

``--planner openai``: the KnowBody harness with an OpenAI-compatible VLM
(``--base-url``, ``--model``, key from ``KNOWBODY_API_KEY`` /
``OPENAI_API_KEY``) in place of the scripted planner; endpoint options
``--timeout``, ``--max-retries``, ``--max-tool-calls``, ``--max-tool-rounds``,
``--max-decision-attempts``, ``--temperature``, ``--response-format``,
``--max-consecutive-failures``; ``--transcript DIR`` writes every request and
response (``harness.transcript``; ``knowbody replay DIR`` re-drives the run
from it with ``--planner replay``, no endpoint). A planner that becomes
unavailable (401 / 403 / 404, or too many failed calls in a row) ends its
episode and the run: the cause is printed and the exit status is 1.
``--variant knowbody native`` (default both, paired layouts, one summary
row each: ``openai`` and ``openai-native``): knowbody offers the body
queries and the B-derived context; native is the same model, images,
history, task and declared hardware facts without them.
``--reviewer openai``: the VLM evidence reviewer (``harness.reviewer``)
instead of the scripted verifier; ``--assistant openai``: the evidence
assistant (``harness.assistant``) as the planner tool ``ask_assistant``;
both use the planner's endpoint and model (a replay answers the planner
only, so it takes neither).
``--planners`` (the scripted comparison) with ``--planner openai`` is an
error. The key goes only to the configured base URL (a warning for plain
http to a non-local host); URL credentials are redacted from every record.

``--resume``: continue a killed run from its store (finished trials are
kept, the open episode continues from its last checkpoint). The planner,
base URL and model are the command line's, never the store's: a mismatch
with the stored run manifest is refused, naming both, unless
``--override-stored-endpoint`` is given (recorded as an ``endpoint_override``
record).

At the end (after ``summary.json`` and the closed store) the run writes
its HTML report (``report.write_report``: ``OUT/report/index.html``, the
path printed; ``--no-report`` skips it, ``--report-videos off`` leaves out
the episode videos). ``--body b0`` takes B0 from the B0 cache
(``body.cache``, keyed by the sample's physical parameters, ``InitConfig``,
assets and code; ``--b0-cache-dir``, default ``$KNOWBODY_B0_CACHE``): a
hit is a verified copy of the recorded store, a miss records B0 on the
sampled robot as before and caches it; ``--no-b0-cache`` records afresh
(summary ``b0_cache``: hit, key, seconds). ``--warmup auto|on|off``
(``harness.warmup``; auto: on for the openai and replay planners, off for
the scripted one, whose rounds wait on no model): ``warm_start`` before
the first episode, ``warm_body`` after a body is published during the run
(summary ``startup``). Every episode's harness time (wall time minus the
time inside the robot: physics, rendering, simulator reads;
``harness.clocks.RobotClock``) per round and its compile events are
in the summary (``harness_overhead``) and the table's footer.
``--workers N`` / ``--ray ADDRESS`` (``parallel.run_sharded``; fixed
protocol): the trial plan in shards of paired trials (every planner of a
(task, trial) in one shard) on N local processes or Ray tasks, one store
each under ``OUT/shards/<i>/store`` (B0 from the B0 cache, the same for all
shards), the merged ``summary.json`` and ``OUT/index.json`` naming every
shard and its heads (verify each shard's store against its own summary).
``--max-concurrency N``: at most N planner requests in flight to the
endpoint across all workers (``parallel.EndpointSlots``); 429s back off
(Retry-After, exponential with jitter, ``--max-retries``).

``run`` deletes nothing it did not make: an existing store (a directory with
the ``STORE.json`` marker) is refused unless ``--overwrite`` is given, and
then only the store's own files go; a directory without the marker is never
deleted. Arguments are checked before any work (exit 2, one line). The
summary records the evidence chain head (``evidence_head``) and the registry
journal head (``registry_head``): ``knowbody evidence verify OUT/store
--summary OUT/summary.json`` fails on any rewritten, cut or extended history.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from knowbody_jax.wire import jsonable

__all__ = ["main", "build_parser", "SKILLS", "ATTACH_TOOLS", "make_skill", "summarize", "TrialPlan", "args_problem",
           "store_dir_problem", "MAX_TRIALS", "MAX_SEED", "endpoint_args_problem", "resume_endpoint_problem",
           "ENDPOINT_ARGS", "MAX_EPISODES_PER_TASK", "run_instance", "apply_quick", "instance_model",
           "hardware_record", "sensed_at_start", "DEFAULT_PLANNERS", "PLANNER_CHOICES", "DEVIATION_LEVELS",
           "DEFAULT_DEVIATION", "judge_verifier_agreement", "plot_summary", "run_report", "warmup_on",
           "overhead_summary", "b0_hardware_key", "add_wiring_args", "WARMUP_CHOICES"]

ATTACH_TOOLS = {"marker_write": {"marker": "marker_tip"}}
DEFAULT_OUT = Path("out/run")
DEFAULT_PLANNERS = ("knowbody", "native")  # --planners (scripted planner only)
PLANNER_CHOICES = ("knowbody", "native", "oracle")  # harness.scripted.MODES
#: ``sim.hardware.LEVELS`` (spelled here so that parsing the command line imports no simulator code).
DEVIATION_LEVELS = ("none", "typical", "large")
DEFAULT_DEVIATION = "typical"
DEFAULT_TRIALS = 2  # the default run: typical deviation, native vs knowbody, 2 paired trials per task
VARIANT_CHOICES = ("knowbody", "native")  # --variant (openai / replay planner)
#: Trial-plan label of each variant (the knowbody label keeps the earlier episode ids).
VARIANT_LABELS = {"knowbody": "openai", "native": "openai-native"}
MAX_TRIALS = 10_000  # per task and planner (and --max-attempts): beyond it a run would not finish
MAX_SEED = 2**31 - 2**16  # derived layout seeds (seed + 1000 * task + 500 + k + 250 * j) stay within int32
MAX_EPISODES_PER_TASK = 16  # episodes j of one task contract (layout seed + 250 * j)


def make_skill(task: str):
    """The task's scripted skill (``harness.skills``)."""
    if task == "duck_box":
        from knowbody_jax.harness.skills.duck import DuckSkill

        return DuckSkill()
    if task == "push_apple":
        from knowbody_jax.harness.skills.push import PushSkill

        return PushSkill()
    if task == "marker_write":
        from knowbody_jax.harness.skills.marker import MarkerSkill

        return MarkerSkill()
    if task == "pour":
        from knowbody_jax.harness.skills.pour import PourSkill

        return PourSkill()
    raise KeyError(f"no skill for task {task!r}")


SKILLS = ("duck_box", "push_apple", "marker_write", "pour")


def build_parser() -> argparse.ArgumentParser:
    from knowbody_jax.harness.task_contracts import EVAL_TASKS

    p = argparse.ArgumentParser(
        prog="knowbody run",
        description="Run the harness loop on the simulated tasks on one sampled robot instance: scripted "
                    "KnowBody vs native (datasheet) planner "
                    "(fixed-budget protocol), the continual protocol, or an OpenAI-compatible VLM.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=list(EVAL_TASKS), choices=list(EVAL_TASKS),
                   help="tasks to run")
    p.add_argument("--trials", type=int, default=DEFAULT_TRIALS, help="trials per task and planner (fixed protocol)")
    p.add_argument("--quick", action="store_true",
                   help="smoke test: one trial per task and planner (continual: two attempts per task) with the "
                        "declared-hardware body, on the datasheet robot (--deviation none) unless --deviation is "
                        "given")
    p.add_argument("--planners", nargs="+", choices=PLANNER_CHOICES, default=None,
                   help="scripted planners to compare (fixed protocol; continual runs the first only; default "
                        "knowbody native; oracle: the true sampled body, published before its episodes; an error "
                        "with --planner openai)")
    p.add_argument("--deviation", choices=DEVIATION_LEVELS, default=None,
                   help="how far the simulated robot instance differs from its datasheet (sim.hardware; ranges in "
                        f"its docstring); default {DEFAULT_DEVIATION} (--quick: none)")
    p.add_argument("--hardware-seed", type=int, default=0,
                   help="seed of the robot instance's hardware sample (sample_hardware(deviation, seed))")
    p.add_argument("--protocol", choices=("fixed", "continual"), default="fixed",
                   help="fixed: cross-episode updates off; continual: persistent updates, five successes per task")
    p.add_argument("--max-attempts", type=int, default=8, help="continual protocol: attempts per task at most")
    p.add_argument("--episodes-per-task", type=int, default=1,
                   help="episodes (evidence groups) per task contract, sharing its budget; a further one starts "
                        "only after an unsuccessful episode that left budget")
    p.add_argument("--planner", choices=("scripted", "openai", "replay"), default="scripted",
                   help="scripted: the scripted planners of --planners (offline); openai: a VLM endpoint; "
                        "replay: answers from --replay-from DIR (knowbody replay)")
    p.add_argument("--base-url", default=os.environ.get("KNOWBODY_BASE_URL"),
                   help="OpenAI-compatible endpoint (e.g. http://localhost:8000/v1); default the OpenAI API")
    p.add_argument("--model", default=os.environ.get("KNOWBODY_MODEL", "gpt-4o"), help="model name (openai planner)")
    ep = p.add_argument_group("endpoint (--planner openai)")
    ep.add_argument("--timeout", type=float, default=120.0, help="seconds per HTTP try")
    ep.add_argument("--max-retries", type=int, default=2,
                    help="retries per request after 429 / 5xx / timeout / connection errors (401/403/404: none)")
    ep.add_argument("--max-tool-calls", type=int, default=24, help="read-only tool calls per planner call")
    ep.add_argument("--max-tool-rounds", type=int, default=8, help="tool-call rounds before each decision")
    ep.add_argument("--max-decision-attempts", type=int, default=3,
                    help="decisions per planner call (1 + re-asks after rejections)")
    ep.add_argument("--temperature", type=float, default=None, help="sampling temperature (default: the server's)")
    ep.add_argument("--response-format", choices=("none", "json_object", "json_schema"), default="none",
                    help="none: the decision schema is stated in the instruction only (works with servers that "
                         "reject json_object beside tools); json_object / json_schema: constrained output")
    ep.add_argument("--max-consecutive-failures", type=int, default=3,
                    help="planner calls in a row without an answer that end the episode (planner unavailable)")
    ep.add_argument("--transcript", type=Path, default=None, metavar="DIR",
                    help="write every request and response as JSONL (images by hash beside it)")
    ep.add_argument("--override-stored-endpoint", action="store_true",
                    help="--resume with a planner / base URL / model other than the stored run's")
    ep.add_argument("--replay-from", type=Path, default=None, metavar="DIR",
                    help="--planner replay: the transcript to answer from")
    ep.add_argument("--variant", nargs="+", choices=VARIANT_CHOICES, default=None,
                    help="--planner openai / replay: knowbody (body queries and B-derived context) and / or native "
                         "(the same model, images, history, task and declared hardware facts, no body queries, no "
                         "B-derived context); default both, on paired layouts (one summary row each)")
    ep.add_argument("--reviewer", choices=("scripted", "openai"), default="scripted",
                    help="scripted: the scripted verifier; openai: the VLM evidence reviewer (same endpoint and "
                         "model, its own context: no planner narrative)")
    ep.add_argument("--assistant", choices=("off", "openai"), default="off",
                    help="openai: offer the planner the evidence assistant as the tool ask_assistant (same endpoint "
                         "and model; text records only)")
    p.add_argument("--seed", type=int, default=0, help="base seed of the object layouts")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory (strips, summary)")
    p.add_argument("--store", type=Path, default=None, help="evidence store directory (default OUT/store)")
    p.add_argument("--resume", action="store_true", help="continue the run recorded in the store")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing store (only a directory with the STORE.json marker, and only its "
                        "own files; anything else is refused)")
    p.add_argument("--json", type=Path, default=None, help="write the summary JSON here too")
    p.add_argument("--body", choices=("b0", "declared"), default="b0",
                   help="b0: initialize B0 from the recorded off-task trajectory (~1 min); declared: the "
                        "datasheet body from declared hardware only (faster; for smoke tests)")
    p.add_argument("--no-images", action="store_true", help="do not attach images to the planner context")
    p.add_argument("--no-strips", action="store_true", help="do not write the per-trial image strips")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    # episodes in parallel (knowbody_jax.parallel): shards of the trial plan, one store each
    p.add_argument("--workers", type=int, default=1,
                   help="shard the trials over N local processes (one store each under OUT/shards/<i>; paired "
                        "trials in one shard; B0 from the B0 cache; merged summary and OUT/index.json)")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run the shards as Ray tasks on the cluster at ADDRESS (auto, ray://host:port) or a local "
                        "Ray (local); needs pip install 'knowbody-jax[ray]'")
    ep.add_argument("--max-concurrency", type=int, default=None,
                    help="requests in flight to the endpoint at most, across all workers (default unlimited)")
    p.add_argument("--shard", default=None, help=argparse.SUPPRESS)  # I/N: a worker's part of the plan
    p.add_argument("--endpoint-slots", type=Path, default=None, help=argparse.SUPPRESS)  # the limit's lock dir
    add_wiring_args(p)
    from knowbody_jax.studies.common import add_cache_dir

    add_cache_dir(p)
    return p


class TrialPlan:
    """The run's trials in order, generated on demand (``len`` without
    materializing them): task x trial x planner (fixed) or task x attempt
    (continual). Re-iterable."""

    def __init__(self, args):
        from knowbody_jax.harness.task_contracts import EVAL_TASKS

        self.tasks = [(task, EVAL_TASKS.index(task)) for task in args.tasks]
        self.planners = (list(args.planners or DEFAULT_PLANNERS) if args.planner == "scripted" else
                         [VARIANT_LABELS[v] for v in (getattr(args, "variant", None) or VARIANT_CHOICES)])
        self.protocol, self.seed = args.protocol, args.seed
        self.trials, self.max_attempts = args.trials, args.max_attempts
        shard = getattr(args, "shard", None)  # "I/N": shard I of N (parallel.shard_units), paired trials together
        self.shard = None if shard is None else tuple(int(x) for x in str(shard).split("/"))

    def __len__(self) -> int:
        if self.shard is not None:
            return sum(1 for _ in self)
        per_task = self.trials * len(self.planners) if self.protocol == "fixed" else self.max_attempts
        return len(self.tasks) * per_task

    def __iter__(self):
        if self.shard is None:
            yield from self.all()
            return
        from knowbody_jax.parallel import shard_units

        i, n = self.shard
        units = set(shard_units(self.all(), n)[i])
        yield from (p for p in self.all() if (p["task"], p["trial"]) in units)

    def groups(self) -> list[list[str]]:
        """The planners in the order their episodes run: those that pin B0
        (or the declared body) first, then ``oracle`` (the run publishes the
        oracle body between the two groups)."""
        first = [pl for pl in self.planners if pl != "oracle"]
        return [g for g in (first, [pl for pl in self.planners if pl == "oracle"]) if g]

    def all(self):
        """Every trial of the run (a shard's plan is its part of these)."""
        if self.protocol == "fixed":  # paired: the same layout seed for every planner of a (task, trial)
            for group in self.groups():
                for task, ti in self.tasks:
                    for k in range(self.trials):
                        for pl in group:
                            yield {"task": task, "planner": pl, "trial": k, "seed": self.seed + 1000 * ti + k,
                                   "episode_id": f"{task}.{pl}.t{k:02d}"}
            return
        pl = self.planners[0]  # continual: one planner, attempts until five successes
        for task, ti in self.tasks:
            for k in range(self.max_attempts):
                yield {"task": task, "planner": pl, "trial": k, "seed": self.seed + 1000 * ti + 500 + k,
                       "episode_id": f"{task}.{pl}.c{k:02d}"}


def _trial_plan(args) -> TrialPlan:
    return TrialPlan(args)


WARMUP_CHOICES = ("auto", "on", "off")


def add_wiring_args(p: argparse.ArgumentParser) -> None:
    """The report, B0-cache and warm-up options of ``knowbody run``."""
    g = p.add_argument_group("report, B0 cache, warm-up")
    g.add_argument("--no-report", action="store_true",
                   help="do not write the HTML report (OUT/report/index.html, `knowbody report OUT`) at the end")
    g.add_argument("--report-videos", choices=("on", "off"), default="on",
                   help="the report's episode videos (off: the pages without videos)")
    g.add_argument("--no-b0-cache", action="store_true",
                   help="--body b0: record and fit B0 afresh instead of reusing a cached B0 of the same robot "
                        "instance, config and code (the cache is neither read nor written)")
    g.add_argument("--b0-cache-dir", default=None, metavar="DIR",
                   help="B0 cache directory (default $KNOWBODY_B0_CACHE, else ~/.cache/knowbody-jax/b0)")
    g.add_argument("--warmup", choices=WARMUP_CHOICES, default="auto",
                   help="compile every query and gate shape before the first episode (harness.warmup; startup "
                        "time printed and in the summary); auto: on for --planner openai / replay (a compile "
                        "inside a tool round would delay the model), off for the scripted planner (its rounds "
                        "wait on no model; compiles are paid inside the first episodes instead)")


def warmup_on(args) -> bool:
    """``--warmup``: on / off, or auto (on for the openai and replay planners)."""
    mode = getattr(args, "warmup", "auto")
    return mode == "on" or (mode == "auto" and args.planner in ("openai", "replay"))


def overhead_summary(rows: list[dict]) -> dict:
    """Per-round harness overhead (paper table ``tab:clocks``' wall clock,
    issue #18): per episode, its wall time minus the time spent inside the
    robot (physics, rendering, simulator reads; ``harness.clocks.
    RobotClock``), divided by its rounds; over the run, the total harness
    time over the total rounds and the median of the episodes' figures."""
    per = [r["harness_per_round_ms"] for r in rows if r.get("harness_per_round_ms") is not None]
    rounds = sum(int(r["rounds"]) for r in rows)
    harness = sum(float(r["harness_s"]) for r in rows)
    return {"episodes": rows, "rounds": rounds, "harness_s": harness,
            "robot_s": sum(float(r["robot_s"]) for r in rows),
            "harness_per_round_ms": 1e3 * harness / rounds if rounds else None,
            "median_episode_harness_per_round_ms": float(np.median(per)) if per else None,
            "note": "episode wall time minus time inside the robot (physics, rendering, simulator reads), per "
                    "round: planner, queries, gates, perception, verifier, context and evidence writes"}


def args_problem(args) -> str | None:
    """Ranges and paths, checked before any work; the first problem as one line."""
    from knowbody_jax.store.cli_support import writable_dir_problem, writable_file_problem

    for name, v in (("--trials", args.trials), ("--max-attempts", args.max_attempts)):
        if not 1 <= v <= MAX_TRIALS:
            return f"{name} must be in [1, {MAX_TRIALS}], got {v}"
    if not 1 <= args.episodes_per_task <= MAX_EPISODES_PER_TASK:
        return f"--episodes-per-task must be in [1, {MAX_EPISODES_PER_TASK}], got {args.episodes_per_task}"
    if not 0 <= args.seed <= MAX_SEED:
        return f"--seed must be in [0, {MAX_SEED}], got {args.seed}"
    if not 0 <= args.hardware_seed <= MAX_SEED:
        return f"--hardware-seed must be in [0, {MAX_SEED}], got {args.hardware_seed}"
    if args.resume and args.overwrite:
        return "--resume continues the store and --overwrite replaces it: pass one of them"
    why = endpoint_args_problem(args)
    if why:
        return why
    for why in (writable_dir_problem(args.out, "--out"),
                None if args.store is None else writable_dir_problem(args.store, "--store"),
                None if args.json is None else writable_file_problem(args.json, "--json")):
        if why:
            return why
    return None


def endpoint_args_problem(args) -> str | None:
    """The endpoint options (``--planner openai`` / ``replay``): ranges and
    combinations; fills the default ``--planners``."""
    import math

    if args.planner != "scripted" and args.planners is not None:
        return (f"--planners selects scripted planners; it cannot be combined with --planner {args.planner} "
                "(that run has one planner)")
    if args.planners is None:
        args.planners = list(DEFAULT_PLANNERS)
    if args.planner == "scripted" and (getattr(args, "variant", None) or args.reviewer != "scripted"
                                       or args.assistant != "off"):
        return "--variant, --reviewer openai and --assistant openai go with --planner openai (or replay)"
    if getattr(args, "variant", None) is not None:
        args.variant = list(dict.fromkeys(args.variant))  # each variant once, in the given order
    if args.planner == "replay" and (args.reviewer != "scripted" or args.assistant != "off"):
        return "a replay answers the planner only: --reviewer openai / --assistant openai need an endpoint"
    if not (math.isfinite(args.timeout) and 0 < args.timeout <= 3600):
        return f"--timeout must be in (0, 3600] seconds, got {args.timeout}"
    for name, v, lo, hi in (("--max-retries", args.max_retries, 0, 10),
                            ("--max-tool-calls", args.max_tool_calls, 0, 1000),
                            ("--max-tool-rounds", args.max_tool_rounds, 0, 100),
                            ("--max-decision-attempts", args.max_decision_attempts, 1, 100),
                            ("--max-consecutive-failures", args.max_consecutive_failures, 1, 1000)):
        if not lo <= v <= hi:
            return f"{name} must be in [{lo}, {hi}], got {v}"
    if args.temperature is not None and not (math.isfinite(args.temperature) and 0 <= args.temperature <= 2):
        return f"--temperature must be in [0, 2], got {args.temperature}"
    if args.planner == "replay":
        if args.replay_from is None:
            return "--planner replay needs --replay-from DIR (or use `knowbody replay DIR`)"
        if args.transcript is not None:
            return "--transcript records an endpoint; a replay has none"
    elif args.replay_from is not None:
        return "--replay-from goes with --planner replay"
    if args.transcript is not None:
        if args.planner != "openai":
            return "--transcript records the openai planner's requests: use it with --planner openai"
        from knowbody_jax.harness.transcript import transcript_problem

        return transcript_problem(args.transcript, resume=args.resume)
    return None


#: Manifest arguments a resumed run must share with the command line (not
#: taken from the store: a store is data, and may have been written by anyone).
ENDPOINT_ARGS = ("planner", "base_url", "model")


def resume_endpoint_problem(saved: dict, args) -> str | None:
    """Why ``--resume`` refuses the command line's endpoint (None: it
    matches the stored run's, or ``--override-stored-endpoint``)."""
    from knowbody_jax.harness.planners import redact_url

    mine = {"planner": args.planner, "base_url": redact_url(args.base_url), "model": args.model}
    if args.planner == "scripted" or saved.get("planner") == "scripted":
        mine.pop("base_url"), mine.pop("model")
    bad = [k for k in mine if k in ENDPOINT_ARGS and saved.get(k) != mine[k]]
    if not bad or args.override_stored_endpoint:
        return None
    return ("--resume: the command line's " + ", ".join(f"{k} {mine[k]!r}" for k in bad) + " differ from the stored "
            "run's " + ", ".join(f"{k} {saved.get(k)!r}" for k in bad) + "; the store does not choose where requests "
            "(and the key) go: pass the stored values, or --override-stored-endpoint to continue with yours")


def store_dir_problem(store_dir: Path, args) -> str | None:
    """Why the run cannot use ``store_dir`` (None: it can), checked before any
    work and without side effects. An existing path is used only when it
    carries the store marker and ``--resume`` or ``--overwrite`` is given;
    ``--overwrite`` later removes only the store's own files (``remove_store``).
    """
    from knowbody_jax.store import is_store

    if args.resume:
        return None if is_store(store_dir) else f"--resume: no store at {store_dir}"
    if not store_dir.exists():
        return None
    if not is_store(store_dir):
        return (f"{store_dir} exists and is not a knowbody store (no STORE.json marker): refusing to use or "
                "delete it; choose another --out or --store")
    if not args.overwrite:
        return (f"store {store_dir} holds a previous run: pass --overwrite to replace it, --resume to continue "
                "it, or choose another --out or --store")
    return None


def _planner(kind: str, task: str, args, *, transcript=None, replay=None):
    from knowbody_jax.harness.scripted import ScriptedPlanner

    if kind in PLANNER_CHOICES:
        return ScriptedPlanner(make_skill(task), mode=kind)
    from knowbody_jax.harness.planners import OpenAIPlanner, RetryPolicy

    variant = {label: v for v, label in VARIANT_LABELS.items()}[kind]
    assistant = None
    if getattr(args, "assistant", "off") == "openai":
        from knowbody_jax.harness.assistant import EvidenceAssistant

        assistant = EvidenceAssistant(args.model, base_url=args.base_url, timeout_s=args.timeout)
    opts = dict(timeout_s=args.timeout, retry=RetryPolicy(max_tries=1 + args.max_retries, jitter=0.25),
                max_attempts=args.max_decision_attempts, max_tool_rounds=args.max_tool_rounds,
                max_tool_calls=args.max_tool_calls, response_format=args.response_format,
                temperature=args.temperature, max_consecutive_failures=args.max_consecutive_failures,
                variant=variant, assistant=assistant)
    if args.planner == "replay":
        from knowbody_jax.harness.transcript import ReplayPlanner

        return ReplayPlanner(replay, args.model, **opts)
    planner = OpenAIPlanner.from_env(model=args.model, base_url=args.base_url, transcript=transcript, **opts)
    if getattr(args, "max_concurrency", None):  # at most N requests in flight to this endpoint, across workers
        from knowbody_jax.parallel import EndpointSlots, limited_client

        slots = EndpointSlots(args.endpoint_slots or args.out / "endpoint-slots", args.base_url, args.max_concurrency)
        planner.client = limited_client(planner.client, slots)
    return planner


def _verifier(robot, args, contract=None):
    """The run's verifier: the scripted one, or the VLM evidence reviewer
    (``--reviewer openai``; bound to each episode by the loop)."""
    if getattr(args, "reviewer", "scripted") == "openai":
        from knowbody_jax.harness.reviewer import OpenAIReviewer

        return OpenAIReviewer(args.model, base_url=args.base_url, timeout_s=args.timeout)
    from knowbody_jax.harness.verifier import ScriptedVerifier

    return ScriptedVerifier(robot, contract=contract)


def _manifest_args(args) -> dict:
    """The run's arguments as recorded (paths as text, base URL redacted)."""
    from knowbody_jax.harness.planners import redact_url

    out = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    out["base_url"] = redact_url(args.base_url)
    return out


def _strip(path: Path, views: dict | None) -> None:
    if not views:
        return
    import cv2

    imgs = [np.asarray(views[k]) for k in ("wrist", "left", "right") if k in views]
    if not imgs:
        return
    h = min(i.shape[0] for i in imgs)
    imgs = [cv2.resize(i, (int(i.shape[1] * h / i.shape[0]), h)) for i in imgs]
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(imgs, axis=1), cv2.COLOR_RGB2BGR))


def summarize(results: list[dict], protocol: str) -> dict:
    """Per planner and task: successes, attempts, mean rounds on successes
    (and, continual, the rounds of each recorded success in order)."""
    out: dict = {}
    for r in results:
        d = out.setdefault(r["planner"], {}).setdefault(r["task"], {"successes": 0, "attempts": 0, "rounds": []})
        d["attempts"] += 1
        if r["success"]:
            d["successes"] += 1
            d["rounds"].append(r["rounds"])
    for per_task in out.values():
        for d in per_task.values():
            d["mean_rounds_on_successes"] = float(np.mean(d["rounds"])) if d["rounds"] else None
            if protocol == "continual":
                d["rounds_per_success"] = list(d["rounds"])
            d.pop("rounds")
    return out


def judge_verifier_agreement(results: list[dict]) -> dict:
    """How often the reviewer's completion verdict (sensed evidence,
    ``verifier_success``) differs from the judge's (privileged ground truth,
    the reported ``success``): the count and the episode ids, split into
    reviewer-passed-but-failed (false PASS) and reviewer-missed-a-success."""
    judged = [r for r in results if r.get("verifier_success") is not None]
    false_pass = [r["episode_id"] for r in judged if r["verifier_success"] and not r["success"]]
    missed = [r["episode_id"] for r in judged if r["success"] and not r["verifier_success"]]
    return {"episodes_judged": len(judged), "disagreements": len(false_pass) + len(missed),
            "disagreement_episode_ids": sorted(false_pass + missed), "verifier_pass_judge_fail": false_pass,
            "judge_pass_verifier_not": missed}


def _print_table(summary: dict, console, protocol: str) -> None:
    from rich.table import Table

    tasks = sorted({t for per in summary.values() for t in per})
    tb = Table(title=f"knowbody run ({protocol} protocol): successes/attempts, mean rounds on successes")
    tb.add_column("task")
    for pl in summary:
        tb.add_column(f"{pl} success")
        tb.add_column(f"{pl} rounds")
        if protocol == "continual":
            tb.add_column(f"{pl} rounds per success")
    for t in tasks:
        row = [t]
        for pl, per in summary.items():
            d = per.get(t)
            if d is None:
                row += ["-", "-"] + (["-"] if protocol == "continual" else [])
                continue
            row.append(f"{d['successes']}/{d['attempts']}")
            m = d["mean_rounds_on_successes"]
            row.append("-" if m is None else f"{m:.1f}")
            if protocol == "continual":
                row.append(" ".join(str(x) for x in d.get("rounds_per_success", [])) or "-")
        tb.add_row(*row)
    tot = ["all"]
    for pl, per in summary.items():
        s = sum(d["successes"] for d in per.values())
        a = sum(d["attempts"] for d in per.values())
        tot += [f"{s}/{a} ({100.0 * s / max(a, 1):.0f} %)", ""] + ([""] if protocol == "continual" else [])
    tb.add_row(*tot)
    console.print(tb)


def plot_summary(summary: dict, protocol: str, path: Path) -> Path | None:
    """PNG of the run: fixed protocol, success rate per task and planner with
    the mean rounds on successes written above each bar; continual protocol,
    reasoning rounds against the successful-trial index per task (the
    paper's figure ``fig:task_results``, upper right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({t for per in summary.values() for t in per})
    if not tasks:
        return None
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    if protocol == "continual":
        for pl, per in summary.items():
            for t in tasks:
                r = (per.get(t) or {}).get("rounds_per_success") or []
                if r:
                    ax.plot(range(1, len(r) + 1), r, marker="o", label=f"{t} ({pl})")
        from matplotlib.ticker import MaxNLocator

        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("successful-trial index")
        ax.set_ylabel("reasoning rounds")
        ax.set_title("continual protocol: rounds per recorded success")
        if ax.get_legend_handles_labels()[0]:  # no success recorded: nothing to name
            ax.legend(fontsize=8)
    else:
        width = 0.8 / max(len(summary), 1)
        for j, (pl, per) in enumerate(summary.items()):
            xs = [i + (j - (len(summary) - 1) / 2) * width for i in range(len(tasks))]
            rates = [(per.get(t) or {}).get("successes", 0) / max((per.get(t) or {}).get("attempts", 0), 1)
                     for t in tasks]
            bars = ax.bar(xs, rates, width, label=pl)
            for b, t in zip(bars, tasks):
                d = per.get(t) or {}
                m = d.get("mean_rounds_on_successes")
                ax.annotate(f"{d.get('successes', 0)}/{d.get('attempts', 0)}" + ("" if m is None else f"\n{m:.1f} r"),
                            (b.get_x() + b.get_width() / 2, b.get_height()), ha="center", va="bottom", fontsize=7)
        ax.set_xticks(range(len(tasks)), tasks)
        ax.set_ylim(0, 1.3)
        ax.set_ylabel("success rate")
        ax.set_title("fixed-budget protocol: successes/attempts, mean rounds on successes")
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def apply_quick(args) -> None:
    """``--quick``: one trial per task and planner (continual: two attempts)
    with the declared-hardware body; the robot is the datasheet one
    (``--deviation none``) unless ``--deviation`` is given, so that the
    declared body the planners hold is the robot's true body and the smoke
    test checks the loop, not the body model. Fills the default deviation
    (``typical``) otherwise."""
    if args.quick:
        args.trials, args.max_attempts, args.body = 1, 2, "declared"
        if args.deviation is None:
            args.deviation = "none"
    if args.deviation is None:
        args.deviation = DEFAULT_DEVIATION


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    apply_quick(args)
    store_dir = args.store or (args.out / "store")
    from knowbody_jax import parallel

    why = (args_problem(args) or parallel.sharding_problem(args)
           or (None if args.shard else store_dir_problem(store_dir, args)))  # a shard's store: its parent's checks
    if why:
        print(f"knowbody run: error: {why}", file=sys.stderr)
        return 2
    if args.shard is None and (args.workers > 1 or args.ray is not None):
        return parallel.run_sharded(args, list(sys.argv[1:] if argv is None else argv))
    rc, out = _execute(args, store_dir)
    if out is not None and not args.no_report:
        idx = run_report(args)
        if idx is None:
            return max(rc, 1)
    return rc


def run_report(args, *, show: bool = True) -> Path | None:
    """The HTML report of the run at ``args.out`` (``report.write_report``),
    written after the summary and the closed store; prints its path and
    time. None (said on stderr) when it cannot be written."""
    from knowbody_jax.report import ReportError, write_report

    t0 = time.perf_counter()
    try:
        idx = write_report(args.out, videos=getattr(args, "report_videos", "on") == "on")
    except ReportError as e:
        print(f"knowbody run: report: {e}", file=sys.stderr)
        return None
    if show:
        print(f"report: {idx} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return idx


def run_instance(out_dir: str | Path, hardware, *, tasks=None, planners=DEFAULT_PLANNERS, trials: int = 2,
                 seed: int = 0, protocol: str = "fixed", quiet: bool = True, body: str = "b0",
                 max_attempts: int = 8, episodes_per_task: int = 1, images: bool = True, strips: bool = False,
                 overwrite: bool = False, resume: bool = False, cache_dir: str | None = None,
                 report: bool = False, b0_cache: bool = True, b0_cache_dir: str | None = None,
                 warmup: str = "off") -> dict:
    """One robot instance = one evidence store under ``out_dir`` (``store/``,
    ``summary.json``, optional ``strips/``): the scripted comparison of
    ``planners`` on ``tasks`` x ``trials`` paired trials (layout seeds
    ``seed + 1000 * task_index + trial``, the same for every planner) on the
    robot ``hardware`` (a ``sim.hardware.HardwareSample``), B0 recorded on
    that robot (``body="b0"``) or the declared-hardware body
    (``body="declared"``). The library form of ``knowbody run`` (same
    checks, same store, same summary); returns the summary dict (``episodes``
    holds the per-episode results). ``quiet``: no progress, no table.
    ``report``: write ``out_dir/report`` (its index path in the returned
    ``report``); ``b0_cache`` / ``b0_cache_dir``: the B0 cache
    (``body.cache``); ``warmup``: ``--warmup``.
    Raises ``ValueError`` for arguments ``knowbody run`` would refuse
    (exit 2) and ``RuntimeError`` when the run stops early."""
    from knowbody_jax.harness.task_contracts import EVAL_TASKS

    out_dir = Path(out_dir)
    argv = ["--out", str(out_dir), "--tasks", *(tasks or EVAL_TASKS), "--planners", *planners,
            "--trials", str(trials), "--seed", str(seed), "--protocol", protocol, "--max-attempts", str(max_attempts),
            "--episodes-per-task", str(episodes_per_task), "--body", body, "--deviation", str(hardware.level),
            "--hardware-seed", str(hardware.seed)]
    argv += [flag for flag, on in (("--quiet", quiet), ("--no-strips", not strips), ("--no-images", not images),
                                   ("--overwrite", overwrite), ("--resume", resume)) if on]
    if cache_dir is not None:
        argv += ["--cache-dir", str(cache_dir)]
    argv += ["--warmup", warmup] + (["--no-b0-cache"] if not b0_cache else [])
    argv += ["--b0-cache-dir", str(b0_cache_dir)] if b0_cache_dir is not None else []
    try:
        args = build_parser().parse_args(argv)
    except SystemExit:  # argparse already said why on stderr
        raise ValueError(f"run_instance: invalid arguments {argv}") from None
    apply_quick(args)
    store_dir = out_dir / "store"
    why = args_problem(args) or store_dir_problem(store_dir, args)
    if why:
        raise ValueError(why)
    rc, out = _execute(args, store_dir, hardware=hardware, show=not quiet)
    if rc != 0 or out is None:
        raise RuntimeError(f"run_instance {out_dir}: the run stopped with status {rc}"
                           + ("" if out is None else f" ({out.get('stopped')})"))
    if report:
        idx = run_report(args, show=not quiet)
        out["report"] = None if idx is None else str(idx)
    return out


def instance_model(hardware):
    """The B0 scene's simulator model with ``hardware`` applied (the robot
    instance that records tau_0 and the survey; ``sim.hardware``)."""
    from knowbody_jax.sim.hardware import apply_hardware
    from knowbody_jax.sim.survey import SCENE_TASK
    from knowbody_jax.sim.tasks import TASKS

    model = TASKS[SCENE_TASK].load_model()
    apply_hardware(model, hardware)
    return model


def hardware_record(hardware) -> dict:
    """The run manifest's / summary's record of the robot instance (the
    sample's JSON and digest). Simulator side: no planner context shows it."""
    return {"level": hardware.level, "seed": int(hardware.seed), "digest": hardware.digest(),
            "sample": hardware.to_json()}


def hardware_line(hardware) -> str:
    """One line describing a hardware sample (for the console)."""
    rot = np.rad2deg(np.linalg.norm(np.asarray(hardware.wrist_cam_rotvec_rad, float)))
    off = 1000 * np.linalg.norm(np.asarray(hardware.wrist_cam_offset_m, float))
    tips = " / ".join(f"{1000 * x:.1f}" for x in hardware.fingertip_extension_m)
    joints = np.rad2deg(np.max(np.abs(np.asarray(hardware.joint_offsets_rad, float)), initial=0.0))
    return (f"robot instance: deviation {hardware.level}, hardware seed {hardware.seed} "
            f"(digest {hardware.digest()[:12]}): wrist camera +{rot:.1f} deg, "
            f"roll {hardware.wrist_cam_roll_deg:g} deg, "
            f"offset {off:.1f} mm; fingertip extensions {tips} mm; hand yaw "
            f"{np.rad2deg(hardware.hand_yaw_offset_rad):+.1f} deg; marker depth "
            f"{1000 * hardware.marker_grasp_depth_m:+.1f} mm; joint offsets <= {joints:.2f} deg")


PLANNERS_KNOW = {
    "knowbody": "B0: estimated from the off-task trajectory on this robot (G: fingertip vs opening, closing axis, "
                "wrist mount; R; D), every body relation through the body queries",
    "native": "the datasheet body (declared TCP and fingertip, datasheet closing axis, nominal wrist mount), no body "
              "queries",
    "oracle": "the true sampled body (fingertips, closing axis, wrist mount from the simulator's sample; upper "
              "bound), queries on it",
    "openai": "B0 and the body queries, through the model",
    "openai-native": "the datasheet facts, through the model, no body queries",
}


def planners_know(planners, body: str) -> dict:
    """What each planner of the run holds (printed and in the summary);
    ``body``: the run's ``--body`` (b0 or declared)."""
    out = {pl: PLANNERS_KNOW.get(pl, "-") for pl in planners}
    if body == "declared":  # the pinned body is the datasheet one, not B0
        for pl in ("knowbody", "openai"):
            if pl in out:
                out[pl] = "the declared-hardware body (--body declared), every body relation through the body queries"
    return out


KNOW_OBJECTS = ("object poses: sensed from the RGB-D views (perception, with error estimates); the simulator's "
                "state is read only by the judge, for the reported success")


def sensed_at_start(evidence, episode_id: str) -> list[dict]:
    """What the planner was shown of the scene at the episode's start: the
    first ``perception`` record's object estimates (pose, error, camera)."""
    recs = evidence.find(kind="perception", episode=episode_id)
    if not recs:
        return []
    return [{k: it.get(k) for k in ("object", "p_base", "error_m", "status", "camera")}
            for it in recs[0].content.get("items") or ()]


def _sensed_line(items: list[dict]) -> str:
    parts = []
    for it in items:
        p = it.get("p_base")
        if p is None:
            parts.append(f"{it.get('object')} unknown")
            continue
        err = it.get("error_m")
        parts.append(f"{it.get('object')} ({p[0]:+.3f}, {p[1]:+.3f}, {p[2]:+.3f})"
                     + ("" if err is None else f" +-{1000 * err:.0f} mm") + f" [{it.get('camera')}]")
    return "; ".join(parts) or "nothing sensed"


def _oracle_body(store, hardware, model_cache: dict):
    """``body.init.oracle_body(B0, true_body_facts)``: B0 (the run's first
    publication) with G's fingertip table, closing axis and wrist mount
    replaced by the sampled robot's truth."""
    from knowbody_jax.body.init import oracle_body
    from knowbody_jax.sim.hardware import true_body_facts

    if "model" not in model_cache:
        model_cache["model"] = instance_model(hardware)
    b0 = store.registry.get_body(store.registry.publications()[0]["body_id"])
    return oracle_body(b0, true_body_facts(model_cache["model"], hardware))


def _b0_from_cache(store_dir: Path, hardware, args, console, model_cache: dict) -> dict:
    """B0 into the new store ``store_dir`` through the B0 cache
    (``body.cache.lookup``): a verified copy of the cached store of this
    robot instance, ``InitConfig()`` and code (hit), else recorded and fitted
    on the sampled robot exactly as without the cache (``initialize_body``
    with the instance's model and encoder offsets) and cached (miss).
    Returns the summary's ``b0_cache`` record."""
    from knowbody_jax.body import cache as body_cache
    from knowbody_jax.body import init as body_init

    def init_fn(store, config):
        console.print("[bold]B0[/]: not cached for this robot instance: recording the off-task trajectory (bread "
                      "into basket) on this robot and fitting ...")
        model_cache["model"] = instance_model(hardware)
        return body_init.initialize_body(store, config, model=model_cache["model"],
                                         joint_offsets=hardware.joint_offsets_rad)  # the driver reports encoder q

    def refused(why: str) -> None:
        console.print(f"B0 cache: entry refused, rebuilding: {why}")

    r = body_cache.lookup(store_dir, b0_hardware_key(hardware), body_init.InitConfig(), init_fn,
                          cache_dir=args.b0_cache_dir, on_refuse=refused)
    console.print(f"B0 cache {'hit' if r.hit else 'miss'} (key {r.key[:12]}, {r.seconds:.1f} s): "
                  f"{'copied' if r.hit else 'published and cached'} B0 {r.result.body_id}")
    return {"used": True, "hit": r.hit, "key": r.key, "seconds": r.seconds, "entry": str(r.entry),
            "refused": r.refused, "body_id": r.result.body_id}


def b0_hardware_key(hardware) -> dict:
    """The robot instance as the B0 cache keys it: the sample's physical
    parameters (``HardwareSample.to_json`` without its ``level`` and
    ``seed`` labels), so that two samples that build the same robot (every
    level-``none`` sample is the datasheet robot) share one B0."""
    return {k: v for k, v in hardware.to_json().items() if k not in ("level", "seed")}


def _warm_new_body(store, args, startup: dict) -> None:
    """``warm_body`` for a body published during the run (oracle, a
    boundary's refit), when the warm-up is on."""
    if warmup_on(args):
        from knowbody_jax.harness.warmup import warm_body

        startup["warm_bodies"].append(warm_body(store))


def _overhead_row(episode_id: str, rounds: int, wall_s: float, clock, compiles) -> dict:
    """One episode's harness time (wall minus robot) and its compile events."""
    harness = max(wall_s - clock.seconds, 0.0)
    return {"episode_id": episode_id, "rounds": int(rounds), "wall_s": wall_s, "robot_s": clock.seconds,
            "robot_calls": clock.calls, "harness_s": harness,
            "harness_per_round_ms": 1e3 * harness / rounds if rounds else None,
            "compile_events": compiles.to_json()}


def _overhead_line(overhead: dict) -> str:
    ms = overhead["harness_per_round_ms"]
    med = overhead["median_episode_harness_per_round_ms"]
    if ms is None:
        return "harness overhead per round: - (no rounds)"
    return (f"harness overhead per round (excluding physics and rendering): {ms:.0f} ms over {overhead['rounds']} "
            f"rounds (episode median {med:.0f} ms); robot {overhead['robot_s']:.1f} s, harness "
            f"{overhead['harness_s']:.1f} s")


def _execute(args, store_dir: Path, *, hardware=None, show: bool = True) -> tuple[int, dict | None]:
    """The run itself (``main`` after the argument checks; ``run_instance``).
    Returns (exit status, summary or None)."""
    import knowbody_jax  # noqa: F401  (XLA flags, GL backend)
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from knowbody_jax.harness.clocks import Budget, Clocks
    from knowbody_jax.harness.episode import experience_for, run_episode
    from knowbody_jax.harness.learning import after_episode
    from knowbody_jax.harness.robot import MujocoRobot
    from knowbody_jax.harness.task_contracts import contract_for
    from knowbody_jax.harness.warmup import CompileCounter
    from knowbody_jax.body.init import InitConfig, initialize_body
    from knowbody_jax.sim.hardware import sample_hardware
    from knowbody_jax.store import Store

    from knowbody_jax.harness.clocks import RobotClock
    from knowbody_jax.studies.common import setup_cache

    setup_cache(args.cache_dir)  # the query cores compile once per machine, not once per process
    console = Console(stderr=True, quiet=args.quiet or not show)
    table_console = Console(quiet=not show)
    if args.planner == "openai":  # the reviewer and the assistant use the same endpoint
        from knowbody_jax.harness.planners import endpoint_warnings, resolve_api_key

        try:
            key = resolve_api_key(None, args.base_url)
        except Exception as e:  # missing key for a hosted endpoint
            print(f"knowbody run: {e}", file=sys.stderr)
            return 2, None
        for w in endpoint_warnings(args.base_url, key):
            print(f"knowbody run: warning: {w}", file=sys.stderr)
    replay = None
    if args.planner == "replay":
        from knowbody_jax.harness.transcript import TranscriptReader

        try:
            replay = TranscriptReader(args.replay_from)
        except ValueError as e:
            print(f"knowbody run: --replay-from: {e}", file=sys.stderr)
            return 2, None
    t_start = time.perf_counter()
    from knowbody_jax.store import is_store, remove_store
    from knowbody_jax.store.cli_support import STORE_ERRORS

    b0_cache = None
    model_cache: dict = {}
    try:
        if args.overwrite and is_store(store_dir):
            remove_store(store_dir)  # only the store's own files; checked above that it carries the marker
        if not args.resume and args.body == "b0" and not args.no_b0_cache and not is_store(store_dir):
            # B0 from the cache, or recorded (a shard's store already holds the B0 its parent prepared)
            hardware = hardware if hardware is not None else sample_hardware(args.deviation, args.hardware_seed)
            b0_cache = _b0_from_cache(store_dir, hardware, args, console, model_cache)
        store = Store.open(store_dir, create=True)
    except STORE_ERRORS as e:  # a foreign, damaged or other-version store: one line, no trace
        print(f"knowbody run: {e}", file=sys.stderr)
        return 2, None
    try:
        E = store.evidence
        if args.resume:
            manifests = E.find(kind="run_manifest")
            if not manifests:
                print(f"knowbody run: --resume: {store_dir} holds no run manifest", file=sys.stderr)
                return 2, None
            saved = manifests[-1].content["args"]
            why = resume_endpoint_problem(saved, args)
            if why:
                print(f"knowbody run: {why}", file=sys.stderr)
                return 2, None
            if any(saved.get(k) != v for k, v in _manifest_args(args).items() if k in ENDPOINT_ARGS):
                E.append("endpoint_override", {"stored": {k: saved.get(k) for k in ENDPOINT_ARGS},
                                               "used": {k: _manifest_args(args)[k] for k in ENDPOINT_ARGS},
                                               "note": "--resume --override-stored-endpoint"})
            for k in ("tasks", "trials", "protocol", "max_attempts", "planners", "seed", "body", "episodes_per_task"):
                if k in saved:
                    setattr(args, k, saved[k])
            # the stored run's robot instance (a run before the hardware samples ran on the datasheet robot)
            args.deviation, args.hardware_seed = saved.get("deviation", "none"), saved.get("hardware_seed", 0)
            args.variant = saved.get("variant", args.variant)  # the stored run's variants (its trial plan)
            hardware = sample_hardware(args.deviation, args.hardware_seed)
            stored_hw = manifests[-1].content.get("hardware") or {}
            if stored_hw.get("digest") not in (None, hardware.digest()):
                print(f"knowbody run: --resume: the stored run's robot instance (digest {stored_hw['digest'][:12]}) "
                      f"is not sample_hardware({args.deviation!r}, {args.hardware_seed}) of this code "
                      f"({hardware.digest()[:12]}): resume it with the code that made it", file=sys.stderr)
                return 2, None
        else:
            hardware = hardware if hardware is not None else sample_hardware(args.deviation, args.hardware_seed)
            E.append("run_manifest", {"args": _manifest_args(args), "hardware": hardware_record(hardware),
                                      "note": "knowbody run configuration; 'hardware' is the simulated robot "
                                              "instance (simulator side, in no planner context)"})
        console.print(hardware_line(hardware))
        if store.registry.head() is None:
            if args.body == "declared":
                from knowbody_jax.body.init import declared_body
                from knowbody_jax.store import Knowledge

                bid = store.registry.publish(declared_body(), Knowledge(), note="declared hardware body")
                console.print(f"published the declared-hardware body {bid}")
            else:
                console.print("[bold]B0[/]: recording the off-task trajectory (bread into basket) on this robot "
                              "and fitting ...")
                t_b0 = time.perf_counter()
                model_cache["model"] = instance_model(hardware)
                r0 = initialize_body(store, InitConfig(), model=model_cache["model"],
                                     joint_offsets=hardware.joint_offsets_rad)  # the driver reports encoder q
                console.print(f"published B0 {r0.body_id} ({time.perf_counter() - t_b0:.1f} s)")
                if args.no_b0_cache:
                    b0_cache = {"used": False, "hit": False, "key": None, "seconds": time.perf_counter() - t_b0,
                                "note": "--no-b0-cache: recorded and fitted afresh, not cached"}
        plan = _trial_plan(args)
        know = planners_know(plan.planners, args.body)
        for pl, what in know.items():
            console.print(f"[bold]{pl}[/] knows: {what}")
        console.print(KNOW_OBJECTS)
        startup = {"warmup": "on" if warmup_on(args) else "off", "mode": getattr(args, "warmup", "auto")}
        if warmup_on(args):
            from knowbody_jax.harness.warmup import warm_start

            startup |= warm_start(store, args.tasks)
            console.print(f"startup: warm-up {startup['startup_s']:.1f} s ({len(startup['compiled'])} programs "
                          f"compiled, {len(startup['already_compiled'])} already compiled)")
        startup["to_first_episode_s"] = time.perf_counter() - t_start
        console.print(f"startup: {startup['to_first_episode_s']:.1f} s to the first episode (warm-up "
                      f"{startup['warmup']})")
        startup["warm_bodies"] = []
        overhead_rows: list[dict] = []
        transcript = None
        if args.transcript is not None:
            from knowbody_jax.harness.transcript import TranscriptWriter

            transcript = TranscriptWriter(args.transcript)
            transcript.write_run(_manifest_args(args))
        unavailable = None
        done = {rec.content["episode_id"]: rec.content for rec in E.find(kind="episode_summary")}
        learned_after = {rec.episode_id for rec in E.find(kind="learning")}
        open_pin = store.registry.open_episode()
        results: list[dict] = []
        learning_log: list[dict] = []
        successes: dict[str, int] = {}
        run_clocks = Clocks()  # the run's clocks: tau per task contract, e per evidence group
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=console, disable=args.quiet or not show) as prog:
            bar = prog.add_task("trials", total=len(plan), completed=0)
            from knowbody_jax.harness.checkpoint import ResumeError, last_checkpoint

            for p in plan:
                task = p["task"]
                if p["episode_id"] not in done and args.protocol == "continual" and successes.get(task, 0) >= 5:
                    prog.advance(bar)
                    continue
                if p["planner"] == "oracle" and open_pin is None and p["episode_id"] not in done:
                    ob = _oracle_body(store, hardware, model_cache)  # published before the oracle's episodes
                    if store.registry.head()[0] != ob.body_id:
                        store.registry.publish(ob, note=f"oracle body: the true sampled body (hardware digest "
                                                        f"{hardware.digest()}), for the oracle planner")
                        console.print(f"published the oracle body {ob.body_id}")
                        _warm_new_body(store, args, startup)
                budget = None
                rows: list[dict] = []
                for j in range(args.episodes_per_task):
                    eid = p["episode_id"] if j == 0 else f"{p['episode_id']}.e{j}"
                    seed = p["seed"] + 250 * j  # a further episode: the scene reset (same task contract)
                    if eid in done:  # finished before a restart: its accounting continues from its record
                        last = E.find(kind="progress", episode=eid)
                        if last:
                            budget = Budget.from_json(last[-1].content["budget"])
                        rows.append(dict(done[eid]) | {"sensed_at_start": sensed_at_start(E, eid)})
                    else:
                        clock = RobotClock()  # time inside the robot: physics, rendering, simulator reads
                        robot = clock.wrap(MujocoRobot(task, seed, hardware=hardware))
                        resume = None
                        if open_pin is not None and open_pin.episode_id == eid:
                            resume = last_checkpoint(E, eid)  # None: killed in its first round
                        task_params, kids = ({}, [])
                        if args.protocol == "continual":
                            task_params, kids = experience_for(E, task)
                        digit = robot.task_request().get("digit")  # the operator's request, not world state
                        contract = contract_for(task, digit=digit)
                        if budget is None:
                            budget = Budget.for_task(contract, task, clocks=run_clocks.new_task())
                        elif resume is None:
                            budget.new_episode()  # a new evidence group of the same task contract
                        prog.update(bar, description=eid)
                        planner = _planner(p["planner"], task, args, transcript=transcript, replay=replay)
                        t_ep = time.perf_counter()
                        try:
                            with CompileCounter() as compiles:
                                res = run_episode(store, robot, planner, _verifier(robot, args, contract), contract,
                                                  episode_id=eid, budget=budget, task_params=task_params,
                                                  task_param_ids=tuple(kids), attach_tools=ATTACH_TOOLS.get(task),
                                                  rng=np.random.default_rng(seed), resume=resume,
                                                  with_images=not args.no_images, record_experience=True)
                            overhead_rows.append(_overhead_row(eid, res.rounds, time.perf_counter() - t_ep, clock,
                                                               compiles))
                        except ResumeError as e:  # the checkpoint cannot be continued exactly: say so, change nothing
                            print(f"knowbody run: --resume: episode {eid}: {e}", file=sys.stderr)
                            return 2, None
                        finally:
                            robot.close()
                        budget = Budget.from_json(res.budget)
                        open_pin = None
                        if not args.no_strips:
                            _strip(args.out / "strips" / f"{eid}.png", res.final_views)
                        sensed = sensed_at_start(E, eid)
                        prog.console.print(f"{eid}: planner sensed {_sensed_line(sensed)} | judge: "
                                           f"{'success' if res.success else 'failure'} ({res.rounds} rounds; "
                                           f"{res.reason[:70]})")
                        rows.append(res.to_json() | {"sensed_at_start": sensed})
                        if res.reason.startswith("planner unavailable"):  # the endpoint cannot serve the run
                            unavailable = f"{eid}: {res.reason}"
                            break
                    if args.protocol == "continual" and eid not in learned_after:
                        body_before = store.registry.head()[0]
                        rep = after_episode(store, eid)
                        learned_after.add(eid)
                        if store.registry.head()[0] != body_before:  # a refit body published: its caches now
                            _warm_new_body(store, args, startup)
                        learning_log.append({"episode_id": eid, "learning": {k: rep[k] for k in (
                            "registered", "validated", "revalidated", "published", "head")} | {
                            "body": (rep.get("body") or {}).get("candidate_body_id")}})
                    r = rows[-1]
                    if r.get("success") or str(r.get("reason", "")).startswith("budget"):
                        break
                run_clocks = budget.clocks if budget is not None else run_clocks
                r = dict(rows[-1]) | {
                    "planner": p["planner"], "trial": p["trial"], "seed": p["seed"],
                    "success": any(x.get("success") for x in rows), "rounds": int(sum(x.get("rounds", 0) for x in rows)),
                    "episode_ids": [x["episode_id"] for x in rows],
                    "body_ids": [x.get("body_id") for x in rows], "knowledge_ids": [x.get("knowledge_id") for x in rows]}
                results.append(r)
                if r["success"]:
                    successes[task] = successes.get(task, 0) + 1
                prog.advance(bar)
                if unavailable is not None:  # stop the run
                    break
        summary = summarize(results, args.protocol)
        overhead = overhead_summary(overhead_rows)
        _print_table(summary, table_console, args.protocol)
        table_console.print(_overhead_line(overhead))
        agreement = judge_verifier_agreement(results)
        table_console.print(f"judge / reviewer disagreements: {agreement['disagreements']} of "
                            f"{agreement['episodes_judged']} episodes"
                            + (f" ({', '.join(agreement['disagreement_episode_ids'])})"
                               if agreement["disagreements"] else ""))
        from knowbody_jax.studies.common import device_line

        out = {"device": device_line(), "protocol": args.protocol, "planner": args.planner, "trials": args.trials,
               "tasks": args.tasks, "seed": args.seed, "deviation": args.deviation,
               "hardware_seed": args.hardware_seed, "hardware": hardware_record(hardware), "body": args.body,
               "planners_know": know | {"objects": KNOW_OBJECTS},
               "summary": summary, "judge_verifier": agreement, "episodes": results,
               "store": str(store_dir),
               "evidence_head": E.head()[1], "evidence_seq": E.head()[0],
               "registry_head": store.registry.journal_head()[1],
               "versions": [{"episode_id": eid, "body_id": b, "knowledge_id": k}
                            for r in results for eid, b, k in zip(r["episode_ids"], r["body_ids"], r["knowledge_ids"])],
               "learning": learning_log,
               "published": store.registry.publications(),
               "wall_s": time.perf_counter() - t_start,
               "b0_cache": b0_cache, "startup": startup, "harness_overhead": overhead,
               "stopped": unavailable,
               "note": ("simulated FR3 tasks on one robot instance (the hardware sample); scripted planners and the "
                        "reviewer read only sensed object estimates (perception from the RGB-D views); success is "
                        "the judge's verdict from the simulator's ground truth; knowbody: B0 and the body queries, "
                        "native: the datasheet body, oracle: the true sampled body")}
        args.out.mkdir(parents=True, exist_ok=True)
        text = json.dumps(jsonable(out, nan="null", unknown="str"), indent=1, allow_nan=False)
        (args.out / "summary.json").write_text(text)
        png = plot_summary(summary, args.protocol, args.out / "summary.png") if show else None
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(text)
        console.print(f"store: {store_dir}   summary: {args.out / 'summary.json'}" + (f"   plot: {png}" if png else ""))
        console.print(f"evidence head: {out['evidence_head']} (seq {out['evidence_seq']}); check with "
                      f"`knowbody evidence verify {store_dir} --summary {args.out / 'summary.json'}`")
        if transcript is not None:
            transcript.close()
            console.print(f"transcript: {args.transcript} ({transcript.seq} HTTP tries)")
        if unavailable is not None:
            print(f"knowbody run: planner unavailable, run stopped: {unavailable}", file=sys.stderr)
            return 1, out
        if replay is not None and replay.remaining:
            print(f"knowbody run: replay: {replay.remaining} recorded tries were never asked for (the replay "
                  "diverged from the recorded run)", file=sys.stderr)
            return 1, out
    finally:
        store.close()
    return 0, out


if __name__ == "__main__":
    sys.exit(main())
