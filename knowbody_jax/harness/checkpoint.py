"""Episode checkpoints: what a ``progress`` record saves so that a killed
process continues the same episode where it stopped (paper algorithm
``alg:online_loop``, step 6; ``harness.episode``).

A ``progress`` record (one per round) holds the budget and clocks, M, the
simulator snapshot and, under ``"checkpoint"``, everything else the next
round depends on (``checkpoint_state``):

- ``planner``: the planner's ``state_dict()`` (the scripted planner: its
  mode and the skill's whole state machine - phase, counters, probed
  parameter values, targets, the snapshot it replans from after a
  rejection; ``skills.base.StatefulSkill``), None for a planner without
  one (a VLM planner reads E);
- ``verifier``: the verifier's references (ink and progress at the last
  checks);
- ``loop``: the previous round's execution outcome and verdict (the
  skill's next feedback), the held tool, the causal memory, the result
  tallies, the attachment-measurement RNG's state and the episode memory
  (``harness.memory.EpisodeMemory``: recent decisions, outcomes, tool
  digests, reviews, direction answers, notices);
- ``held``: what the robot holds (the simulator's held object, M's
  attached tools, the loop's held tool).

``restore_checkpoint`` puts the planner, verifier and loop state back;
``check_held`` then verifies, after the simulator snapshot is restored, that
the robot holds what the checkpoint recorded and that M's attachment record
agrees with the loop's held tool. A checkpoint of another format version,
planner, skill, skill version or config is refused with ``ResumeError``
(saying which), never silently restarted.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "ResumeError", "LoopState", "checkpoint_state",
           "restore_checkpoint", "check_held", "held_record", "last_checkpoint", "attached_tools"]

CHECKPOINT_FORMAT = "knowbody.episode_checkpoint"
CHECKPOINT_VERSION = 1


class ResumeError(ValueError):
    """A checkpoint this code cannot continue from (the message says why);
    nothing was changed in the store."""


@dataclasses.dataclass(frozen=True)
class LoopState:
    """The runner's own state between rounds (see the module docstring)."""

    execution: str | None = None
    verdict: str | None = None
    held_tool: str | None = None
    causal: tuple = ()
    verdicts: tuple = ()
    executions: Mapping[str, int] = dataclasses.field(default_factory=dict)
    rejections: int = 0
    memory: Mapping[str, Any] | None = None  # harness.memory.EpisodeMemory.to_json()


def attached_tools(M) -> list[str]:
    """Tools with an ``attached`` attachment in working state ``M``."""
    return sorted(a.tool for a in M.attachments if a.status.value == "attached")


def held_record(robot, M, held_tool: str | None) -> dict:
    """What the robot holds now: ``sim_held_object`` (the robot's sensed
    ``held_object``, None if nothing or not sensed), ``attached_tools`` (M)
    and ``held_tool`` (the runner's)."""
    sensed = robot.sensed() if callable(getattr(robot, "sensed", None)) else {}
    held = sensed.get("held_object")
    return {"sim_held_object": held if isinstance(held, str) else None, "attached_tools": attached_tools(M),
            "held_tool": held_tool}


def checkpoint_state(*, planner, verifier, rng, loop: LoopState, robot, M) -> dict:
    """The ``checkpoint`` entry of a ``progress`` record (JSON-able). A
    planner whose state cannot be saved (``SkillStateError``, e.g. a skill
    without ``state_dict``) does not stop the episode: its state is None,
    ``unsaved`` says why, and a resume from this checkpoint is refused."""
    from knowbody_jax.harness.skills.base import SkillStateError, encode_state

    unsaved = {}

    def saved(obj, what: str):
        sd = getattr(obj, "state_dict", None)
        if not callable(sd):
            return None
        try:
            return sd()
        except SkillStateError as e:
            unsaved[what] = str(e)
            return None

    skill = getattr(planner, "skill", None)
    phase = getattr(skill, "current_phase", None)
    return {
        "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
        "planner_class": type(planner).__name__, "planner": saved(planner, "planner"),
        "skill_phase": encode_state(phase()) if callable(phase) else None,
        "verifier_class": type(verifier).__name__, "verifier": saved(verifier, "verifier"), "unsaved": unsaved,
        "loop": {"execution": loop.execution, "verdict": loop.verdict, "held_tool": loop.held_tool,
                 "causal": list(loop.causal), "verdicts": [list(v) for v in loop.verdicts],
                 "executions": dict(loop.executions), "rejections": int(loop.rejections),
                 "rng": None if rng is None else encode_state(rng.bit_generator.state, "$.rng"),
                 "memory": None if loop.memory is None else dict(loop.memory)},
        "held": held_record(robot, M, loop.held_tool),
    }


def last_checkpoint(evidence, episode_id: str) -> dict | None:
    """The last ``progress`` record's content of ``episode_id`` (None if the
    episode has none: it was killed in its first round)."""
    recs = evidence.find(kind="progress", episode=episode_id)
    return dict(recs[-1].content) if recs else None


def _load(obj, what: str, cls_saved: str | None, state, why_unsaved: str | None = None) -> None:
    load = getattr(obj, "load_state_dict", None)
    mine = type(obj).__name__
    if state is None and callable(load):
        why = f": {why_unsaved}" if why_unsaved else ""
        raise ResumeError(f"the checkpoint has no {what} state (saved with a {cls_saved}{why}); this {mine} needs "
                          "one to continue; refusing to resume")
    if state is not None and not callable(load):
        raise ResumeError(f"the checkpoint holds a {cls_saved} {what} state, but this {what} ({mine}) cannot load "
                          "one; refusing to resume")
    if state is not None:
        try:
            load(state)
        except (ValueError, KeyError, TypeError) as e:  # SkillStateError, the verifier's refusals, missing fields
            raise ResumeError(f"cannot resume the {what}: {type(e).__name__}: {e}") from e


def restore_checkpoint(resume: Mapping[str, Any], *, planner, verifier, rng) -> LoopState:
    """Check ``resume`` (a ``progress`` record's content) and put the
    planner's, the verifier's and the RNG's state back; returns the runner's
    loop state. Raises ``ResumeError`` for a checkpoint of another format
    version or without the saved state (written by an older harness, which
    did not save the skill's phase) and for any state the planner or
    verifier refuses."""
    from knowbody_jax.harness.skills.base import decode_state

    ep = resume.get("episode_id", "?")
    ck = resume.get("checkpoint")
    if not isinstance(ck, Mapping):
        raise ResumeError(f"progress record of episode {ep!r} (round {resume.get('rounds')}) has no checkpoint "
                          "state: it was written by an older harness that did not save the skill's phase or the "
                          "held tool; refusing to resume (continuing would restart the skill mid-episode)")
    if ck.get("format") != CHECKPOINT_FORMAT or ck.get("version") != CHECKPOINT_VERSION:
        raise ResumeError(f"checkpoint of episode {ep!r} is format {ck.get('format')!r} version {ck.get('version')!r}; "
                          f"this code reads {CHECKPOINT_FORMAT!r} version {CHECKPOINT_VERSION}; refusing to resume")
    loop = ck.get("loop") or {}
    rng_state = decode_state(loop["rng"]) if loop.get("rng") is not None else None
    unsaved = ck.get("unsaved") or {}
    _load(planner, "planner", ck.get("planner_class"), ck.get("planner"), unsaved.get("planner"))
    _load(verifier, "verifier", ck.get("verifier_class"), ck.get("verifier"), unsaved.get("verifier"))
    if rng is not None and rng_state is not None:
        rng.bit_generator.state = rng_state
    return LoopState(execution=loop.get("execution"), verdict=loop.get("verdict"), held_tool=loop.get("held_tool"),
                     causal=tuple(loop.get("causal") or ()),
                     verdicts=tuple(tuple(v) for v in loop.get("verdicts") or ()),
                     executions=dict(loop.get("executions") or {}), rejections=int(loop.get("rejections") or 0),
                     memory=loop.get("memory"))


def check_held(resume: Mapping[str, Any], robot, M, held_tool: str | None) -> dict:
    """After the simulator snapshot is restored: the robot must hold what the
    checkpoint recorded, and M's attachment record must agree with the
    runner's held tool. Returns the held record now; raises ``ResumeError``
    on a disagreement."""
    saved = (resume.get("checkpoint") or {}).get("held") or {}
    now = held_record(robot, M, held_tool)
    want_tools = [] if held_tool is None else [held_tool]
    if now["attached_tools"] != want_tools:
        raise ResumeError(f"M's attachment record says {now['attached_tools']} attached, the checkpoint's held tool "
                          f"is {held_tool!r}; refusing to resume an inconsistent checkpoint")
    if saved.get("attached_tools") is not None and saved["attached_tools"] != now["attached_tools"]:
        raise ResumeError(f"the checkpoint recorded {saved['attached_tools']} attached, M restored says "
                          f"{now['attached_tools']}; refusing to resume")
    if now["sim_held_object"] != saved.get("sim_held_object"):
        raise ResumeError(f"after restoring the simulator snapshot the robot holds {now['sim_held_object']!r}, the "
                          f"checkpoint recorded {saved.get('sim_held_object')!r}; refusing to resume (the skill's "
                          "state assumes what was held)")
    return now
