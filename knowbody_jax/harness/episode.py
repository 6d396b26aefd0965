"""The KnowBody online interaction loop for one episode (paper algorithm
``alg:online_loop``, "KnowBody online interaction loop").

Per round (one planner decision):

1. observe: telemetry + the three views, appended to E as an
   ``observation`` record (the interaction clock t advances);
2. compile the context (18 blocks, bounded, images with ids and hashes),
   assembled by ``harness.memory.build_planner_inputs`` from the pinned
   body, the observation record, M and the episode memory (recent
   decisions, outcomes, tool digests, reviews; saved in the checkpoint);
   the planner's ``state_updates`` enter M only through its source checks
   (``WorkingState.propose``), and an executed motion stales the claims
   about what it touched;
3. the planner decides (tools bound to this observation and the episode
   pin; the decision is validated before anything acts on it); the
   ``decision`` record (every tool call, every rejection) goes to E;
4. a motion goes to the executor (gates S on fresh telemetry; a rejected
   request moves nothing), its ``execution`` record to E; an observe
   decision moves nothing; ``done`` asks the verifier for completion;
   ``give_up`` ends the episode;
5. the verifier (separate context) is called on grasp / release /
   milestone phases, stagnation and completion; ``verification`` to E;
   a verified grasp of a tool records its attachment in M (a measured
   grip-to-tip offset, ``attachment_measurement`` in E); a release
   releases it;
6. a ``progress`` record checkpoints the round (budget, clocks, M, the
   simulator state and, under ``checkpoint``, the planner's skill state
   machine, the verifier's references, the previous outcome and verdict,
   the held tool and the RNG; ``harness.checkpoint``), so a killed process
   continues the same episode from E (``resume``) in the same skill phase,
   holding the same tool; a checkpoint this code cannot continue from is
   refused (``ResumeError``), never silently restarted.

The planner's body (issue 15): ``planner_body`` builds the
``skills.base.SkillBody`` of the body the planner holds (native: the
datasheet; knowbody / oracle: the pinned body, with M's attachments); the
skill gets it at ``reset(..., body=)`` and perception back-projects the
wrist view with its wrist mount (``perception.perceive(...,
wrist_mount=)``), never with the simulator's camera pose.

Experience (continual protocol): at the end the skill's learned task
parameters go to E as an ``experience`` record citing the episode; the next
episode of that task retrieves them (``retrieved_evidence`` block) and hands
them to its skill. With cross-episode updates off (fixed-budget protocol)
nothing is retrieved.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import time
from collections.abc import Callable, Mapping

import numpy as np

from knowbody_jax.wire import jsonable as _jsonable  # non-finite -> null (stored records)
from knowbody_jax.harness import learning
from knowbody_jax.harness.clocks import Budget, Resource, StampedEvidence
from knowbody_jax.harness.context import BodyPin, ImageInput, compile_context
from knowbody_jax.harness.memory import EpisodeMemory, build_planner_inputs, touched_objects
from knowbody_jax.harness.contracts import (
    DoneDecision, GiveUpDecision, MotionDecision, ObserveDecision, TaskContract,
)
from knowbody_jax.harness.skills.base import Feedback
from knowbody_jax.harness.visibility import observation_visibility, task_points
from knowbody_jax.harness import perception as _perception  # sensed scene (perc)
from knowbody_jax.harness.judge import judge as _judge, record_judgement  # the reported success metric (perc)

__all__ = ["EpisodeResult", "run_episode", "experience_for", "planner_body", "SIM_STATE_FIELDS"]

SIM_STATE_FIELDS = ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "time")
ATTACHMENT_NOISE_M = 0.0015  # 1-sigma of the simulated grip-to-tip measurement


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


@dataclasses.dataclass
class EpisodeResult:
    episode_id: str
    task: str
    planner: str
    success: bool
    rounds: int
    reason: str
    verdicts: list = dataclasses.field(default_factory=list)
    executions: dict = dataclasses.field(default_factory=dict)
    rejections: int = 0
    learned: dict = dataclasses.field(default_factory=dict)
    task_params_used: dict = dataclasses.field(default_factory=dict)
    body_id: str = ""
    knowledge_id: str = ""
    clocks: dict = dataclasses.field(default_factory=dict)
    budget: dict = dataclasses.field(default_factory=dict)
    wall_s: float = 0.0
    sim_s: float = 0.0
    final_views: dict | None = None
    resumed: bool = False
    verifier_success: bool | None = None  # the reviewer's completion verdict (``success`` is the judge's)
    judge_disagrees: bool = False

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("final_views")
        return _jsonable(d)


def experience_for(evidence, task: str) -> tuple[dict, list[str]]:
    """Task parameters learnt in earlier episodes of ``task``: for each
    parameter the median of the values recorded by *successful* episodes
    (``experience`` records in E), so one episode's outlier is not reused
    blindly, and the ids of the records used.

    A value one episode learnt is reused only as an estimate: the skill
    still checks it (and revises it) when the evidence disagrees."""
    values: dict[str, list[float]] = {}
    ids: list[str] = []
    for rec in evidence.find(kind="experience"):
        c = rec.content
        if c.get("task") != task or not c.get("success") or not c.get("parameters"):
            continue
        ids.append(rec.record_id)
        for k, v in c["parameters"].items():
            if isinstance(v, (int, float)) and np.isfinite(v):
                values.setdefault(k, []).append(float(v))
    return {k: float(np.median(v)) for k, v in values.items()}, ids


def _milestone(decision: MotionDecision) -> str | None:
    for s in reversed(decision.plan.segments):
        if s.phase in ("grasp", "release") or s.phase.startswith("milestone:"):
            return s.phase
    return None


def _record_observation(E, episode_id: str, obs: dict, oid: str, *, label: str):
    """One ``observation`` record: telemetry as content (what the queries
    read), the wrist RGB + depth and every other view's RGB as blobs."""
    from knowbody_jax.body.codec import observation_content

    views = obs.get("views") or {}
    tel = {k: v for k, v in obs.items() if k not in ("views", "depths")}
    images = {f"{c}_rgb": v for c, v in views.items() if c != "wrist"}
    # every camera's depth (measure_depth / visibility read them; the wrist's below)
    arrays = {f"{c}_depth": np.asarray(v, np.float32) for c, v in (obs.get("depths") or {}).items()
              if c != "wrist" and v is not None}
    if obs.get("rgb") is not None:
        images["wrist_rgb"] = obs["rgb"]
        arrays["wrist_depth"] = np.asarray(obs["depth"], np.float32)
    return E.append("observation", observation_content(tel, label=label) | {"views": sorted(views)},
                    episode_id=episode_id, observation_id=oid, images=images or None, arrays=arrays or None)


def _held(percept) -> str | None:
    """What the fingers hold, as the latest perception says (its sensed
    ``held_object``: the object's estimate moved with the closed fingers),
    None if unknown."""
    held = dict(percept.state).get("held_object") if percept is not None else None
    return held if isinstance(held, str) else None


def _sim_snapshot(robot) -> dict | None:
    snap = getattr(robot, "snapshot", None)
    return snap() if callable(snap) else None


def run_episode(store, robot, planner, verifier, contract: TaskContract, *, episode_id: str,
                budget: Budget | None = None, task_params: Mapping[str, float] | None = None,
                task_param_ids: tuple[str, ...] = (), cameras=("wrist", "left", "right"),
                attach_tools: Mapping[str, str] | None = None, rng=None, resume: Mapping | None = None,
                on_round: Callable[[int, str], None] | None = None, with_images: bool = True,
                record_experience: bool = True, on_checkpoint: Callable[[int], None] | None = None) -> EpisodeResult:
    """Run one episode to success, give-up or budget exhaustion (module docstring).

    ``store``: open ``knowbody_jax.store.Store`` with B published;
    ``robot``: a ``harness.robot.Robot`` (``MujocoRobot``);
    ``planner``: a ``Planner`` (``ScriptedPlanner`` gets its feedback via
    ``set_feedback``); ``verifier``: ``harness.verifier.ScriptedVerifier``;
    ``budget``: the task's ledger (one per task contract, shared by its
    episodes; the caller advances its episode clock ``e`` for a new
    evidence group, a resume continues the recorded one); ``task_params``:
    task parameters retrieved from earlier episodes (the caller decides the
    protocol), ids in ``task_param_ids``; K is the episode's pinned
    knowledge, selected into every context (``learning.knowledge_for_context``);
    ``attach_tools``: grasped object name ->
    functional part recorded as an attachment after a verified grasp (e.g.
    ``{"marker": "marker_tip"}``); ``resume``: the last ``progress`` record's
    content when continuing a killed process (``checkpoint.last_checkpoint``;
    raises ``checkpoint.ResumeError`` when it cannot be continued exactly);
    ``on_checkpoint(rounds)``: called after each round's ``progress`` record.
    """
    from knowbody_jax.harness import checkpoint as ckpt
    from knowbody_jax.harness.executor import Executor
    from knowbody_jax.queries import QueryContext
    from knowbody_jax.store.state import WorkingState

    t0 = time.perf_counter()
    rng = np.random.default_rng(0) if rng is None else rng
    loop = ckpt.LoopState()
    if resume is not None:  # refuse a checkpoint that cannot be continued before anything changes
        loop = ckpt.restore_checkpoint(resume, planner=planner, verifier=verifier, rng=rng)
    pin = store.registry.begin_episode(episode_id)  # the same pin when continuing
    budget = budget or Budget.for_task(contract, contract.task_id)
    E = StampedEvidence(store.evidence, lambda: budget.clocks)  # every record carries (i, t, e, tau)
    M = WorkingState.fresh(episode_id)
    t = 0
    res = EpisodeResult(episode_id, contract.task_id, getattr(planner, "model", type(planner).__name__), False, 0,
                        "", task_params_used=dict(task_params or {}))
    if resume is not None:
        budget = Budget.from_json(resume["budget"])
        M = WorkingState.from_json(resume["working_state"]) if resume.get("working_state") else M
        t = int(resume["t"])
        res.rounds = int(resume["rounds"])
        res.resumed = True
        res.verdicts, res.executions, res.rejections = list(loop.verdicts), dict(loop.executions), loop.rejections
        restore = getattr(robot, "restore", None)
        if resume.get("sim_state") is not None and callable(restore):
            restore(resume["sim_state"])
        held_now = ckpt.check_held(resume, robot, M, loop.held_tool)
        E.append("resume", {"episode_id": episode_id, "from_round": res.rounds, "t": t,
                            "skill_phase": (resume["checkpoint"] or {}).get("skill_phase"), "held": held_now,
                            "last_execution": loop.execution, "last_verdict": loop.verdict,
                            "note": "process restarted; continuing the same episode from its last checkpoint "
                                    "(simulator state, M, the skill's state machine, the held tool)"},
                 episode_id=episode_id)
    else:
        E.append("task_contract", contract.to_json(), episode_id=episode_id,
                 source_ids=[i for i in task_param_ids if i in E])
    skill = getattr(planner, "skill", None)
    percept = None  # perception of the latest observation (harness.perception; no privileged state)
    if resume is not None:  # continue comparing with the last perceived observation
        last = E.find(kind="perception", episode=episode_id)
        if last:
            percept = _perception.Percept.from_record(last[-1].content, last[-1].content.get("observation_id", ""))
    knowledge = learning.knowledge_for_context(store, pin, M)  # K pinned at the start; applicability per round
    ctx = QueryContext(store, episode_id, state=M)
    # the body constants the planner holds (native: the datasheet; knowbody / oracle: the pinned body):
    # the skill's constants and perception's wrist mount come from it, never from the simulator
    sbody = planner_body(planner, ctx.view, M)
    mount = None if sbody is None else sbody.wrist_mount()
    if resume is None and skill is not None and hasattr(skill, "reset"):  # resumed: its state was loaded
        percept = _perception.perceive(robot.observe(cameras=cameras), contract.task_id, f"{episode_id}.init",
                                       wrist_mount=mount)
        params = dict(task_params or {}) | learning.task_params_from_knowledge(knowledge)
        if sbody is not None and _takes_body(skill.reset):
            skill.reset(_sensed_for_skill(contract, percept), params, body=sbody)
        else:
            skill.reset(_sensed_for_skill(contract, percept), params)
    bind = getattr(verifier, "bind", None)  # roles: a model reviewer reads this episode's evidence (harness.reviewer)
    if callable(bind):
        bind(E, episode_id, criteria=contract.success_criteria, budget=budget)
    executor = Executor(robot, ctx, contract.motion_limits)
    body_pin = BodyPin.from_episode_pin(pin)
    fb = Feedback(round_index=res.rounds, execution=loop.execution, verdict=loop.verdict)
    causal: list[dict] = list(loop.causal)
    memory = EpisodeMemory.from_json(loop.memory) if loop.memory else EpisodeMemory(episode_id)
    if resume is not None:
        memory.continuation = {"resumed_from_round": res.rounds, "t": t, "note": "process restarted; the same "
                               "episode continues from its last checkpoint"}
    retrieved = [{"evidence_id": i, "kind": "experience", "value": {"parameters": dict(task_params or {})}}
                 for i in task_param_ids][:1]
    held_tool: str | None = loop.held_tool
    stagnation: str | None = None  # the last stagnation review's verdict: the next context is in recovery

    while True:
        spent, why = budget.exhausted
        if spent:
            res.reason = f"budget: {why}"
            break
        # 1. observe
        obs = robot.observe(cameras=cameras)
        oid = f"{episode_id}.o{t:03d}"
        budget.charge(Resource.INTERACTION)  # a new observation: t advances (its record carries the new t)
        rec = _record_observation(E, episode_id, obs, oid, label=f"round {res.rounds}")
        t += 1
        percept = _perception.perceive(obs, contract.task_id, oid, prev=percept, wrist_mount=mount)
        E.append("perception", {"items": percept.items(), "telemetry": _jsonable(percept.telemetry),
                                "state": _jsonable({k: v for k, v in percept.state.items() if k != "ink_points_base"})},
            episode_id=episode_id, observation_id=oid, source_ids=[rec.record_id])
        # 2. compile
        captured = _now()
        views = obs.get("views") or {}
        images = tuple(ImageInput.from_rgb(views[c], oid, c, captured) for c in cameras
                       if with_images and c in views)
        knowledge = learning.knowledge_for_context(store, pin, M)
        M = M.advance(max(t, M.t))
        # which task points (the functional tip, sensed objects) each camera sees now (harness.visibility)
        points, point_sources = task_points(ctx)
        inputs = build_planner_inputs(
            contract=contract, observation_id=oid, captured_at=captured, pin=body_pin, view=ctx.view,
            obs_record=rec, M=M, memory=memory, budget=budget, planner=planner, images=images,
            retrieved=retrieved, knowledge=knowledge, clocks=budget.clocks.to_json() | budget.summary(),
            visibility=observation_visibility(ctx, points, source_ids=point_sources),
            perception=percept.items() if percept is not None else (),
            variant=getattr(planner, "variant", "knowbody"))  # native: declared facts, no B-derived block
        inputs = dataclasses.replace(inputs, withheld_rules=tuple(knowledge["withheld"]))
        if stagnation is not None:  # a stagnation review acts: the next call is in recovery
            inputs = dataclasses.replace(inputs, mode="recovery", mode_reason=f"stagnation review: {stagnation}")
        context = compile_context(inputs)
        # 3. decide
        if hasattr(planner, "set_body"):  # this round's body: M's attachments (a held tool's measured tip)
            planner.set_body(planner_body(planner, ctx.view, M))
        if hasattr(planner, "set_feedback"):
            planner.set_feedback(dataclasses.replace(fb, sensed=_sensed_for_skill(contract, percept),
                                                     round_index=res.rounds))
        out = planner.decide(context, ctx, budget=budget)
        drec = E.append("decision", _jsonable(out.to_json()) | {"context": context.summary()},
                        episode_id=episode_id, observation_id=oid, source_ids=[rec.record_id])
        if out.status == "exhausted":
            res.reason = f"budget: {out.reason}"
            break
        if out.status == "unavailable":  # the endpoint cannot serve this episode (harness.planners)
            res.reason = f"planner unavailable: {out.reason}"
            break
        res.rounds += int(out.attempts)
        res.rejections += len(out.rejections)
        memory.note_decision(out, round_index=res.rounds, observation_id=oid, decision_id=drec.record_id)
        if out.ok and out.decision.state_updates:  # proposals enter M only through its source checks
            M, accepted, refused = M.propose(out.decision.state_updates, observation_id=oid,
                                             decision_id=drec.record_id,
                                             lookup=lambda i: E.get(i) if isinstance(i, str) and i in E else None)
            memory.note_updates(accepted, refused)
            ctx.set_state(M)
        if on_round is not None:
            on_round(res.rounds, out.status)
        verdict = None
        execution = None
        d = out.decision if out.ok else None
        if (isinstance(d, ObserveDecision) or getattr(d, "is_diagnostic", False)) and \
                not (diag := budget.charge(Resource.DIAGNOSTIC_ACTION)).ok:  # diagnostic actions are charged
            execution = f"rejected: {diag.reason}"
        elif not out.ok:
            execution = f"rejected: decision {out.status}: {out.reason}"
            memory.note_outcome({"status": "no decision", "reason": out.reason})
        else:
            d = out.decision
            if isinstance(d, MotionDecision):
                held_before = _held(percept)
                poses_before = _sensed_for_skill(contract, percept)  # learning: the perceived scene before
                er = executor.execute(d)
                if er.status != "rejected":  # dispatched: its achieved prefix is observed (t advances)
                    budget.charge(Resource.INTERACTION)
                erec = E.append("execution", _jsonable(er.to_json()), episode_id=episode_id, observation_id=oid,
                                source_ids=[drec.record_id])
                # skills read "ok" | "stopped: <why>" (observe_after ended it early) | "rejected: <why>" |
                # "failed: <why>" (skills.base.Feedback)
                execution = ((er.summary() if er.stopped_after is not None else "ok") if er.status == "executed"
                             else f"{er.status}: {er.reason}")
                res.executions[er.status] = res.executions.get(er.status, 0) + 1
                causal.insert(0, {"round": res.rounds, "execution": erec.record_id, "status": er.status,
                                  "reason": er.reason})
                memory.note_outcome({"execution_id": erec.record_id, "status": er.status, "reason": er.reason})
                if er.status == "executed":  # claims about what the motion touched go stale
                    for obj in touched_objects(d, held_before=held_before, held_after=_held(percept),
                                               known={r for c in M.claims for r in c.subject_refs}):
                        M = M.touch(obj, by=erec.record_id, seq=erec.seq)
                    ctx.set_state(M)
                ms = _milestone(d) if er.status == "executed" and er.stopped_after is None else None
                if ms is not None and not (vc := budget.charge(Resource.MODEL_CALL, role="verifier")).ok:
                    res.reason = f"budget: {vc.reason}"
                    break
                if ms is not None:
                    v = verifier.verify(ms)
                    verdict = learning.verdict_of(v)
                    vrec = E.append("verification", _jsonable(v.to_json()), episode_id=episode_id,
                                    observation_id=oid, source_ids=[erec.record_id])
                    memory.note_review(v, event=ms, observation_id=oid, evidence_id=vrec.record_id,
                                       source_ids=[erec.record_id], round_index=res.rounds)
                    learning.record_rule_event(E, robot, task=contract.task_id, episode_id=episode_id, milestone=ms,
                                               review=v, group=budget.clocks.e, observation_id=oid,
                                               source_ids=[erec.record_id, vrec.record_id],
                                               component_versions=pin.component_versions,
                                               sensed=_sensed_for_skill(contract, percept),
                                               execution=erec.content, before=poses_before)
                    if ms == "grasp" and verdict == "PASS":
                        learning.record_fingertip_measurement(E, robot, episode_id=episode_id,
                                                              g_version=pin.component_versions["G"],
                                                              rng=np.random.default_rng([budget.clocks.e, res.rounds]),
                                                              observation_id=oid, source_ids=[vrec.record_id])
                    res.verdicts.append((res.rounds, ms, verdict))
                    M, held_tool = _update_attachments(M, E, robot, ms, verdict, attach_tools or {}, held_tool,
                                                       episode_id, oid, erec.record_id, rng,
                                                       sensed=percept.state if percept is not None else {})
                    ctx.set_state(M)
                    if verdict == "PASS":
                        budget.note_progress()
            elif isinstance(d, ObserveDecision):
                # an observation moves nothing; wait_s lets simulated time pass with the pose held
                er = executor.observe(d)
                if er.achieved or er.status != "executed":
                    E.append("execution", _jsonable(er.to_json()), episode_id=episode_id, observation_id=oid,
                             source_ids=[drec.record_id])
                execution = "ok" if er.status == "executed" else f"{er.status}: {er.reason}"
                memory.note_outcome({"status": "observed" if er.status == "executed" else er.status,
                                     "reason": er.reason or "an observation moves nothing"})
            elif isinstance(d, DoneDecision):
                if not (vc := budget.charge(Resource.MODEL_CALL, role="verifier")).ok:
                    res.reason = f"budget: {vc.reason}"
                    break
                v = verifier.verify("completion")
                verdict = learning.verdict_of(v)
                vrec = E.append("verification", _jsonable(v.to_json()), episode_id=episode_id, observation_id=oid,
                                source_ids=[drec.record_id])
                memory.note_outcome({"status": "completion reviewed", "verdict": verdict})
                r = memory.note_review(v, event="completion", observation_id=oid, evidence_id=vrec.record_id,
                                       source_ids=[drec.record_id], round_index=res.rounds)
                if verdict != "PASS":
                    memory.note_notice("contradiction", f"the planner judged the task done; the reviewer said "
                                       f"{verdict}: {r['r']}", source_ids=[vrec.record_id], round_index=res.rounds)
                res.verdicts.append((res.rounds, "completion", verdict))
                if verdict == "PASS":
                    res.success, res.reason = True, "verified complete"
            elif isinstance(d, GiveUpDecision):
                res.reason = f"gave up: {d.blocker}"
        stagnation = None
        if not res.success and budget.stagnant and budget.charge(Resource.MODEL_CALL, role="verifier").ok:
            v = verifier.verify("stagnation")
            vrec = E.append("verification", _jsonable(v.to_json()), episode_id=episode_id, observation_id=oid)
            r = memory.note_review(v, event="stagnation", observation_id=oid, evidence_id=vrec.record_id,
                                   round_index=res.rounds)
            memory.note_notice("stagnation", f"no verified progress for {budget.since_progress} interactions; "
                               f"the reviewer said {r['s']}: {r['r']}", source_ids=[vrec.record_id],
                               round_index=res.rounds)
            stagnation = f"{learning.verdict_of(v)}: {getattr(v, 'reason', None) or getattr(v, 'r', '')}"[:300]
            budget.note_progress()
        fb = Feedback(execution=execution, verdict=verdict, round_index=res.rounds)
        state = ckpt.checkpoint_state(
            planner=planner, verifier=verifier, rng=rng, robot=robot, M=M,
            loop=ckpt.LoopState(execution, verdict, held_tool, tuple(causal), tuple(res.verdicts), res.executions,
                                res.rejections, memory=memory.to_json()))
        E.append("progress", {"episode_id": episode_id, "rounds": res.rounds, "t": t,
                              "budget": budget.to_json(), "working_state": M.to_json(),
                              "sim_state": _jsonable(_sim_snapshot(robot)), "privileged_sim_state": True,
                              "checkpoint": state},
                 episode_id=episode_id, source_ids=[drec.record_id])
        if on_checkpoint is not None:
            on_checkpoint(res.rounds)
        if res.success or res.reason.startswith("gave up"):
            break

    # the judge (privileged, apart from the reviewer) decides the reported success
    judgement = _judge(robot)
    ok, details = judgement.success, dict(judgement.details)
    res.verifier_success, res.success = res.success, bool(ok)
    res.judge_disagrees = res.verifier_success != res.success
    record_judgement(E, judgement, episode_id=episode_id, verifier_success=bool(res.verifier_success))
    if res.judge_disagrees:
        details = details | {"note": "the judge's verdict differs from the reviewer's completion verdict"}
    res.sim_s = float(robot.telemetry().get("time_s", 0.0))
    res.wall_s = time.perf_counter() - t0
    res.learned = dict(skill.learned()) if skill is not None and hasattr(skill, "learned") else {}
    res.body_id, res.knowledge_id = pin.body_id, pin.knowledge_id
    res.clocks, res.budget = budget.clocks.to_json(), budget.to_json()
    try:
        res.final_views = robot.observe(cameras=cameras).get("views")
    except Exception:  # views are for the strip only
        res.final_views = None
    summary = E.append("episode_summary", res.to_json() | {"simulator_success": bool(ok),
                                                            "simulator_details": _jsonable(details)},
                       episode_id=episode_id)
    if record_experience and res.learned:
        E.append("experience", {"task": contract.task_id, "parameters": _jsonable(res.learned),
                                "success": res.success, "episode_id": episode_id,
                                "applicability": "same robot configuration and task family"},
                 episode_id=episode_id, source_ids=[summary.record_id])
    store.registry.end_episode(episode_id)
    return res


def _takes_body(reset) -> bool:
    """Whether a skill's ``reset`` takes the planner's body (``body=``)."""
    import inspect

    try:
        return "body" in inspect.signature(reset).parameters
    except (TypeError, ValueError):
        return False


def planner_body(planner, view, M=None):
    """The ``skills.base.SkillBody`` of the body ``planner`` holds: its own
    ``skill_body(view, attachments)`` (``ScriptedPlanner``: native the
    datasheet, knowbody / oracle the pinned body with M's attachments); a
    model planner: the datasheet for the native variant, else the pinned
    body. None when the pinned body cannot give one (``ValueError``: it has
    no fingertip table; perception then uses the observation's
    driver-reported wrist pose). Any other error is a defect and propagates:
    a knowbody planner must never silently act on the datasheet."""
    from knowbody_jax.harness.skills.base import SkillBody

    atts = tuple(getattr(M, "attachments", ()) or ())
    own = getattr(planner, "skill_body", None)
    try:
        if callable(own):
            return own(view, atts)
        if getattr(planner, "variant", "knowbody") == "native":
            return SkillBody.datasheet()
        return SkillBody.from_snapshot(view, attachments=atts)
    except ValueError:
        return None


def _sensed_for_skill(contract: TaskContract, percept) -> dict:
    """What the skills read (``Feedback.sensed``): the perceived scene
    (``perception.skill_scene``), the sensed task state and the task text."""
    if percept is None:
        return {}
    return (_perception.skill_scene(contract.task_id, percept) | dict(percept.state)
            | {"description": contract.task})


def _update_attachments(M, E, robot, milestone: str, verdict: str, attach_tools: Mapping[str, str],
                        held_tool: str | None, episode_id: str, oid: str, source: str, rng, *, sensed=None):
    """A verified grasp of a tool records an attachment in M from a measured
    grip-to-tip offset; a verified release releases it."""
    if milestone == "grasp" and verdict == "PASS" and attach_tools:
        sensed = dict(sensed or {})
        held = sensed.get("held_object") or sensed.get("held")
        tool = held if isinstance(held, str) else next(iter(attach_tools))
        part = attach_tools.get(tool)
        if part is not None:
            r_meas = robot.measure_part_offset(part, ATTACHMENT_NOISE_M, rng)  # the robot's tip measurement
            env = (3 * ATTACHMENT_NOISE_M,) * 3
            mrec = E.append("attachment_measurement", {
                "tool": tool, "functional_part": part, "r_flange_tip_m": r_meas.tolist(), "frame": "flange",
                "envelope_m": list(env),
                "method": (f"simulated measurement of the held tool's tip: simulator truth + N(0, "
                           f"{ATTACHMENT_NOISE_M * 1e3:.1f} mm) per axis (stands in for triangulating the tip "
                           "in the two fixed views)")}, episode_id=episode_id, observation_id=oid,
                source_ids=[source])
            M = M.set_attachment(f"att-{tool}", tool=tool, functional_part=part,
                                 r_tip_ee=tuple(float(x) for x in r_meas), envelope=env,
                                 source_ids=(mrec.record_id,))
            return M, tool
    if milestone == "release" and verdict == "PASS" and held_tool is not None:
        M = M.release_attachment(f"att-{held_tool}", source_observation_id=oid)
        return M, None
    return M, held_tool
