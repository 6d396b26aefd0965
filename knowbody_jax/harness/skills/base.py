"""Task skills: what the scripted planners know about solving each simulated task.

A skill is the task-specific half of the scripted planner (the other half,
``harness.scripted``, turns a skill's rounds into contract decisions, gets
body relations from the body queries and never from the simulator). A skill
may read the simulator's privileged object poses (``Task.privileged_poses``)
and task-specific sensed state; the planner says so in every record.

Vocabulary
----------
``Step``: one motion segment of the *acting part*: ``position_m`` is where
the functional part (``functional_part``: ``fingertip_center`` for the
gripper, or an attached tool's part such as ``marker_tip``) must be, in the
base frame (m); ``quaternion_wxyz`` the flange orientation in the base frame
(None keeps the current one); ``gripper_opening_m`` is commanded when the
motion ends. The KnowBody planner sends steps in the ``tip`` frame (the
harness maps the part to the flange with the pinned body, eq:functional_inverse);
the naive planner sends the same numbers in the ``base`` frame, i.e. it
commands the flange as if the flange were the acting part.

``Round``: one planner decision (paper: "a round is a model decision in the
interaction loop, rather than a robot motion segment"): ``kind`` "motion"
(1..16 steps) or "observe" (no steps), with an optional ``milestone``
("grasp", "release", "contact", ...) at which the verifier is called.

``Feedback``: what the planner saw before deciding the next round: the
current privileged poses, the previous round's execution outcome and
verifier verdict, and task-specific sensed state.

A skill is a small state machine: ``reset(privileged, knowledge)`` at the
start of an episode, then ``next_round(feedback)`` until it returns ``Done``
or ``GiveUp``. ``knowledge`` maps named task parameters (e.g. a learnt
press depth) to values validated in earlier episodes; a skill with a
parameter missing spends rounds finding it (probing) and reports what it
found through ``learned()``, so that later episodes (continual protocol)
need fewer rounds.

``execute_round_oracle`` runs a round directly in C MuJoCo with the
simulator's true acting-part geometry: the reference the skills are tested
against, independent of the harness. Plain numpy + mujoco, no jax traced.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any, Protocol, Union

import numpy as np

from knowbody_jax._host import mat_to_quat, quat_to_mat

__all__ = [
    "Step", "Round", "Done", "GiveUp", "Feedback", "Skill",
    "DOWN_QUAT", "down_quat", "quat_to_mat", "mat_to_quat",
    "true_part_offset_ee", "execute_round_oracle", "OracleOutcome",
]


@dataclasses.dataclass(frozen=True)
class Step:
    """One segment: put ``functional_part`` at ``position_m`` (base frame, m)
    with the flange at ``quaternion_wxyz`` (base frame; None keeps)."""

    phase: str
    position_m: tuple[float, float, float]
    quaternion_wxyz: tuple[float, float, float, float] | None = None
    gripper_opening_m: float | None = None
    expected_effect: str = ""
    observe_after: bool = False
    functional_part: str = "fingertip_center"
    speed_m_s: float | None = None  # None: the executor's default

    def __post_init__(self):
        p = tuple(float(x) for x in self.position_m)
        if len(p) != 3 or not all(math.isfinite(x) for x in p):
            raise ValueError(f"Step.position_m must be 3 finite numbers, got {self.position_m!r}")
        object.__setattr__(self, "position_m", p)
        if self.quaternion_wxyz is not None:
            q = np.asarray(self.quaternion_wxyz, float).reshape(4)
            q = q / np.linalg.norm(q)
            object.__setattr__(self, "quaternion_wxyz", tuple(float(x) for x in q))


@dataclasses.dataclass(frozen=True)
class Round:
    """One planner decision: a motion (steps) or an observation."""

    kind: str  # "motion" | "observe"
    steps: tuple[Step, ...] = ()
    milestone: str | None = None  # verifier is called after this round when set
    rationale: str = ""
    expected_observation: str = ""
    question: str = ""  # for observe rounds (the evidence request's question)

    def __post_init__(self):
        if self.kind not in ("motion", "observe"):
            raise ValueError(f"Round.kind must be 'motion' or 'observe', got {self.kind!r}")
        if self.kind == "motion" and not 1 <= len(self.steps) <= 16:
            raise ValueError(f"a motion round needs 1..16 steps, got {len(self.steps)}")
        if self.kind == "observe" and self.steps:
            raise ValueError("an observe round has no steps")
        object.__setattr__(self, "steps", tuple(self.steps))


@dataclasses.dataclass(frozen=True)
class Done:
    rationale: str = "task believed complete"


@dataclasses.dataclass(frozen=True)
class GiveUp:
    blocker: str
    why_unresolvable: str = ""


@dataclasses.dataclass(frozen=True)
class Feedback:
    """What the planner knows before the next round.

    ``privileged``: ``Task.privileged_poses`` now; ``execution``: the
    previous round's outcome ("ok", "rejected: <reason>", "tracking_error",
    None before the first round); ``verdict``: the verifier's "PASS" /
    "NEEDS_WORK" / "BLOCKED" for the previous round's milestone (None if
    not called); ``sensed``: task-specific sensed state (e.g. ``ink_points``,
    ``water_in_target``, ``held``); ``tip_p_base``: the acting part's
    position as the harness believes it (base frame, m; None if unknown);
    ``round_index``: rounds used so far in the episode.
    """

    privileged: Mapping[str, Any]
    execution: str | None = None
    verdict: str | None = None
    sensed: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    tip_p_base: tuple[float, float, float] | None = None
    round_index: int = 0


class Skill(Protocol):
    task: str

    def reset(self, privileged: Mapping[str, Any], knowledge: Mapping[str, float]) -> None: ...

    def next_round(self, feedback: Feedback) -> Union[Round, Done, GiveUp]: ...

    def learned(self) -> dict[str, float]: ...


# ---------------------------------------------------------------- geometry




def down_quat(yaw: float = 0.0) -> tuple[float, float, float, float]:
    """Flange orientation with the tool axis (flange z) pointing straight down
    (base -z) and the fingers' closing axis rotated by ``yaw`` about base z."""
    R_down = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return tuple(float(x) for x in mat_to_quat(Rz @ R_down))


DOWN_QUAT = down_quat(0.0)


def true_part_offset_ee(model, data, functional_part: str = "fingertip_center") -> np.ndarray:
    """Simulator truth: the functional part's offset from the flange in the
    flange frame (m). ``fingertip_center``: midpoint of the ``left_tip`` /
    ``right_tip`` sites at the current opening; any other name is read as a
    site of that name (e.g. ``marker_tip``)."""
    from knowbody_jax.sim import control

    Rf, pf = control.site_pose(model, data, "flange")
    if functional_part == "fingertip_center":
        _, pl = control.site_pose(model, data, "left_tip")
        _, pr = control.site_pose(model, data, "right_tip")
        x = 0.5 * (pl + pr)
    else:
        _, x = control.site_pose(model, data, functional_part)
    return Rf.T @ (x - pf)


@dataclasses.dataclass(frozen=True)
class OracleOutcome:
    ok: bool
    reason: str
    steps_done: int
    final_part_p_base: np.ndarray | None
    gripper: list = dataclasses.field(default_factory=list)


def execute_round_oracle(model, data, chain, rnd: Round, *, on_step=None, offset_fn=None,
                         speed: float = 0.12) -> OracleOutcome:
    """Execute ``rnd`` in C MuJoCo using the simulator's true acting-part
    geometry (the reference for skill tests; the harness executes through
    the executor and the pinned body instead).

    ``offset_fn(model, data, functional_part) -> r_ee`` overrides the truth
    (e.g. a biased offset, or zeros = the naive flange-as-part planner).
    Each step: flange target = position_m - R_target r_ee(current opening);
    straight-line move of the flange (``control.move_tip_to`` with
    ``tip_site="flange"``), then the gripper command. Stops at the first
    step that fails IK ("ik_unreachable") or tracks badly ("tracking_error").
    """
    from knowbody_jax.sim import control

    offset_fn = offset_fn or true_part_offset_ee
    if rnd.kind == "observe":
        return OracleOutcome(True, "ok", 0, None)
    grip = []
    part_p = None
    for k, st in enumerate(rnd.steps):
        Rf, _ = control.site_pose(model, data, "flange")
        R_t = Rf if st.quaternion_wxyz is None else quat_to_mat(st.quaternion_wxyz)
        r = np.asarray(offset_fn(model, data, st.functional_part), float)
        p_flange = np.asarray(st.position_m) - R_t @ r
        res = control.move_tip_to(model, data, chain, p_flange, R_t, tip_site="flange",
                                  speed=st.speed_m_s or speed, on_step=on_step, tol=0.01)
        if not res.ok:
            return OracleOutcome(False, res.reason, k, None, grip)
        if st.gripper_opening_m is not None:
            grip.append(control.set_gripper(model, data, st.gripper_opening_m, on_step=on_step))
        Rf, pf = control.site_pose(model, data, "flange")
        part_p = pf + Rf @ true_part_offset_ee(model, data, st.functional_part)
    return OracleOutcome(True, "ok", len(rnd.steps), part_p, grip)
