"""Task skills: what the scripted planners know about solving each simulated task.

A skill is the task-specific half of the scripted planner (the other half,
``harness.scripted``, turns a skill's rounds into contract decisions, gets
body relations from the body queries and never from the simulator). A skill
reads only sensed state: the object estimates of ``harness.perception``
(``Feedback.sensed["objects"]``, the fields of ``perception.skill_scene``:
estimated positions plus declared sizes) and sensed task state (grasp
evidence, ink, water); never the simulator's privileged state.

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
current sensed scene (object estimates), the previous round's execution
outcome and verifier verdict, and task-specific sensed state.

A skill is a small state machine: ``reset(scene, knowledge)`` at the
start of an episode, then ``next_round(feedback)`` until it returns ``Done``
or ``GiveUp``. ``knowledge`` maps named task parameters (e.g. a learnt
press depth) to values validated in earlier episodes; a skill with a
parameter missing spends rounds finding it (probing) and reports what it
found through ``learned()``, so that later episodes (continual protocol)
need fewer rounds.

Saved state (resume): every skill is a ``StatefulSkill``: ``state_dict()``
returns its whole state machine (phase, counters, probed parameter values,
targets, the snapshot it replans from after a rejection) as JSON-able data,
tagged with the skill's class, task, ``STATE_VERSION`` and config;
``load_state_dict(d)`` puts it back or raises ``SkillStateError`` (another
skill, task, version or config: refused, never a silent restart). The
episode checkpoint (``harness.checkpoint``) stores it with the simulator
snapshot, so a resumed episode continues in the same phase. ``encode_state``
/ ``decode_state`` are the exact codec (arrays keep dtype and shape, tuples
stay tuples, non-finite floats and ``Feedback`` / ``Round`` values survive).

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
    "StatefulSkill", "SkillStateError", "encode_state", "decode_state", "check_state_header", "STATE_TAG",
    "reobserve_if_unknown",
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

    ``execution``: the
    previous round's outcome ("ok", "rejected: <reason>", "tracking_error",
    None before the first round); ``verdict``: the verifier's "PASS" /
    "NEEDS_WORK" / "BLOCKED" for the previous round's milestone (None if
    not called); ``sensed``: the sensed scene and task state from
    perception (``objects``: ``perception.skill_scene``'s object fields,
    ``unknown``: objects not seen; ``held``, ``ink_px``, ``water_in_target``
    ...; images + telemetry only); ``tip_p_base``: the acting part's
    position as the harness believes it (base frame, m; None if unknown);
    ``round_index``: rounds used so far in the episode.
    """

    execution: str | None = None
    verdict: str | None = None
    sensed: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    tip_p_base: tuple[float, float, float] | None = None
    round_index: int = 0


class Skill(Protocol):
    task: str

    def reset(self, scene: Mapping[str, Any], knowledge: Mapping[str, float]) -> None: ...

    def next_round(self, feedback: Feedback) -> Union[Round, Done, GiveUp]: ...

    def learned(self) -> dict[str, float]: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, d: Mapping[str, Any]) -> None: ...


# ------------------------------------------------------------ saved state

STATE_TAG = "__t__"
_JSON_INT_MAX = 2 ** 53  # larger ints are saved as text (JSON readers may round them)


class SkillStateError(ValueError):
    """A saved planner / skill state that cannot be used: another skill,
    task, version or config, missing fields, or a value the codec does not
    know. The message says which."""


def _state_classes() -> dict[str, type]:
    return {c.__name__: c for c in (Feedback, Step, Round, Done, GiveUp)}


def encode_state(x: Any, path: str = "$") -> Any:
    """JSON-able, exactly invertible form of a skill-state value
    (``decode_state(encode_state(x))`` equals ``x``).

    Plain JSON values pass through; tuples, arrays (dtype, shape), non-finite
    floats, ints beyond 2**53 and the skill dataclasses (``Feedback``,
    ``Step``, ``Round``, ``Done``, ``GiveUp``) become ``{"__t__": kind, ...}``.
    NumPy scalars become Python scalars. Anything else raises
    ``SkillStateError`` naming the path."""
    if x is None or isinstance(x, (bool, str)):
        return x
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        v = int(x)
        return v if abs(v) <= _JSON_INT_MAX else {STATE_TAG: "int", "v": str(v)}
    if isinstance(x, (float, np.floating)):
        v = float(x)
        return v if math.isfinite(v) else {STATE_TAG: "float", "v": repr(v)}
    if isinstance(x, np.ndarray):
        if x.dtype.kind not in "biuf":
            raise SkillStateError(f"{path}: array of dtype {x.dtype} cannot be saved")
        return {STATE_TAG: "ndarray", "dtype": x.dtype.name, "shape": list(x.shape),
                "v": encode_state(x.ravel().tolist(), path)}
    if isinstance(x, tuple):
        return {STATE_TAG: "tuple", "v": [encode_state(v, f"{path}[{i}]") for i, v in enumerate(x)]}
    if isinstance(x, list):
        return [encode_state(v, f"{path}[{i}]") for i, v in enumerate(x)]
    if isinstance(x, Mapping):
        out = {}
        for k, v in x.items():
            if not isinstance(k, str) or k == STATE_TAG:
                raise SkillStateError(f"{path}: mapping key {k!r} cannot be saved")
            out[k] = encode_state(v, f"{path}.{k}")
        return out
    cls = _state_classes().get(type(x).__name__)
    if cls is not None and type(x) is cls:
        return {STATE_TAG: cls.__name__, "v": {f.name: encode_state(getattr(x, f.name), f"{path}.{f.name}")
                                              for f in dataclasses.fields(cls)}}
    raise SkillStateError(f"{path}: a {type(x).__name__} cannot be saved in a skill state")


def decode_state(x: Any, path: str = "$") -> Any:
    """Inverse of ``encode_state``."""
    if isinstance(x, list):
        return [decode_state(v, f"{path}[{i}]") for i, v in enumerate(x)]
    if not isinstance(x, Mapping):
        return x
    if STATE_TAG not in x:
        return {k: decode_state(v, f"{path}.{k}") for k, v in x.items()}
    kind, v = x[STATE_TAG], x.get("v")
    if kind == "int":
        return int(v)
    if kind == "float":
        return float(v)
    if kind == "tuple":
        return tuple(decode_state(e, f"{path}[{i}]") for i, e in enumerate(v))
    if kind == "ndarray":
        return np.asarray(decode_state(v, path), dtype=np.dtype(x["dtype"])).reshape(tuple(x["shape"]))
    cls = _state_classes().get(kind)
    if cls is None:
        raise SkillStateError(f"{path}: unknown saved kind {kind!r}")
    return cls(**{k: decode_state(e, f"{path}.{k}") for k, e in v.items()})


def check_state_header(d: Any, *, what: str, expect: Mapping[str, Any]) -> None:
    """Refuse a saved state whose header differs from ``expect`` (e.g.
    ``{"skill": "MarkerSkill", "task": "marker_write", "version": 1}``)."""
    if not isinstance(d, Mapping):
        raise SkillStateError(f"{what}: the saved state is a {type(d).__name__}, not a mapping")
    diff = [f"{k} {d.get(k)!r} (this code: {v!r})" for k, v in expect.items() if d.get(k) != v]
    if diff:
        raise SkillStateError(f"{what}: the saved state does not fit this code: " + "; ".join(diff)
                              + "; refusing to resume (start the episode over, or resume with the code that "
                                "saved it)")


class StatefulSkill:
    """``state_dict`` / ``load_state_dict`` for a skill whose whole state is
    the instance attributes named in ``STATE_FIELDS`` (plus ``config``, a
    frozen dataclass, saved for comparison only).

    ``state_dict`` refuses an undeclared attribute (a state field nobody
    saves would be lost on resume) and a declared one that is missing (the
    skill was not ``reset``). Bump ``STATE_VERSION`` whenever the fields or
    their meaning change: an older state is then refused on load.
    ``PHASE_FIELD`` names the attribute that says where the state machine
    is (reported as ``phase``, ``current_phase()``)."""

    task: str = ""
    STATE_VERSION: int = 1
    STATE_FIELDS: tuple[str, ...] = ()
    PHASE_FIELD: str | None = None

    def _header(self) -> dict:
        return {"skill": type(self).__name__, "task": self.task, "version": self.STATE_VERSION}

    def current_phase(self) -> Any:
        """Where the state machine is (the ``PHASE_FIELD`` attribute; None if undeclared)."""
        return None if self.PHASE_FIELD is None else getattr(self, self.PHASE_FIELD, None)

    def state_dict(self) -> dict:
        name = type(self).__name__
        have = set(vars(self)) - {"config"}
        extra = sorted(have - set(self.STATE_FIELDS))
        if extra:
            raise SkillStateError(f"{name}: attributes {extra} are not in STATE_FIELDS (declare them and bump "
                                  "STATE_VERSION, or they are lost on resume)")
        missing = sorted(set(self.STATE_FIELDS) - have)
        if missing:
            raise SkillStateError(f"{name}: no {missing} yet; reset() the skill before saving its state")
        return self._header() | {
            "phase": encode_state(self.current_phase()),
            "config": encode_state(dataclasses.asdict(self.config), "$.config"),
            "state": {k: encode_state(getattr(self, k), f"$.{k}") for k in self.STATE_FIELDS}}

    def load_state_dict(self, d: Mapping[str, Any]) -> None:
        name = type(self).__name__
        check_state_header(d, what=name, expect=self._header())
        cfg = decode_state(d.get("config"))
        mine = dataclasses.asdict(self.config)
        if cfg != mine:
            keys = sorted(k for k in set(mine) | set(cfg or {}) if (cfg or {}).get(k) != mine.get(k))
            raise SkillStateError(f"{name}: the saved state was made with another config (differs in {keys}); "
                                  "refusing to resume")
        state = d.get("state")
        if not isinstance(state, Mapping) or set(state) != set(self.STATE_FIELDS):
            got = sorted(state) if isinstance(state, Mapping) else state
            raise SkillStateError(f"{name}: saved fields {got} are not STATE_FIELDS {sorted(self.STATE_FIELDS)}")
        values = {k: decode_state(state[k], f"$.{k}") for k in self.STATE_FIELDS}  # all decoded before any is set
        for k, v in values.items():
            setattr(self, k, v)


def reobserve_if_unknown(feedback: Feedback, names: Sequence[str]) -> Round | None:
    """An observe round when any of ``names`` has no sensed estimate now
    (not seen, occluded); None when all are known."""
    objs = (feedback.sensed or {}).get("objects") or {}
    missing = [n for n in names if n not in objs]
    if not missing:
        return None
    return Round("observe", rationale=f"re-observe: no sensed estimate of {', '.join(missing)} (not seen or occluded)",
                 question=f"where is the {missing[0]}?", expected_observation=f"the {missing[0]} in view")


# ---------------------------------------------------------------- geometry




def down_quat(yaw: float = 0.0) -> tuple[float, float, float, float]:
    """Flange orientation with the tool axis (flange z) pointing straight down
    (base -z) and the fingers' closing axis rotated by ``yaw`` about base z."""
    R_down = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return tuple(float(x) for x in mat_to_quat(Rz @ R_down))


DOWN_QUAT = down_quat(0.0)
