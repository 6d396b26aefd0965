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
motion ends. The KnowBody (and oracle) planner sends steps in the ``tip``
frame (the harness maps the part to the flange with the pinned body,
eq:functional_inverse); the native planner maps them to flange targets
itself with the datasheet body and sends those in the ``base`` frame.

``SkillBody``: the body constants a skill uses (fingertip vs opening,
closing axis / hand yaw, wrist mount and camera model, stroke, attached
tool tips), built from the body the skill's planner holds
(``SkillBody.datasheet()``, ``SkillBody.from_snapshot(view)``) and handed
over by ``reset(scene, knowledge, body=...)``: no skill keeps a literal
mount, offset or stroke. ``ImageGoal``: a step guided in the wrist image
(``Round.image_goal``).

``Round``: one planner decision (paper: "a round is a model decision in the
interaction loop, rather than a robot motion segment"): ``kind`` "motion"
(1..16 steps) or "observe" (no steps), with an optional ``milestone``
("grasp", "release", "contact", ...) at which the verifier is called.

``Feedback``: what the planner saw before deciding the next round: the
current sensed scene (object estimates), the previous round's execution
outcome and verifier verdict, and task-specific sensed state.

A skill is a small state machine: ``reset(scene, knowledge, body=)`` at the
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
import functools
import math
from collections.abc import Mapping, Sequence
from typing import Any, Protocol, Union

import numpy as np

from knowbody_jax._host import mat_to_quat, quat_to_mat

__all__ = [
    "Step", "Round", "Done", "GiveUp", "Feedback", "Skill",
    "DOWN_QUAT", "down_quat", "quat_to_mat", "mat_to_quat",
    "StatefulSkill", "SkillStateError", "encode_state", "decode_state", "check_state_header", "STATE_TAG",
    "reobserve_if_unknown", "SkillBody", "ImageGoal", "R_DOWN", "rz",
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
class ImageGoal:
    """A wrist-image-guided step (the FIRST step of its round; the steps
    after it are planned from where it ends, at the same horizontal
    offset): move the flange
    so that the content at ``point_px`` (the object's wrist pixel) comes to
    ``target_px`` (the pixel below the acting part, predicted with the
    planner's body's wrist mount), by a horizontal translation of
    ``length_m`` (from the depth ``depth_m`` and the body's camera model)
    starting from the acting part at ``origin_m`` (base frame). The step's
    ``position_m`` is the skill's own conversion with its body's mount
    (``SkillBody.image_correction``); a planner that asks the body queries
    replaces its direction by ``image_direction``'s answer (and moves the
    later steps by the same horizontal change)."""

    point_px: tuple[float, float]
    target_px: tuple[float, float]
    depth_m: float
    length_m: float
    origin_m: tuple[float, float, float]
    camera: str = "wrist"

    def __post_init__(self):
        for f in ("point_px", "target_px", "origin_m"):
            v = tuple(float(x) for x in getattr(self, f))
            if not all(math.isfinite(x) for x in v):
                raise ValueError(f"ImageGoal.{f} must be finite, got {v!r}")
            object.__setattr__(self, f, v)
        for f in ("depth_m", "length_m"):
            v = float(getattr(self, f))
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"ImageGoal.{f} must be finite and >= 0, got {v!r}")
            object.__setattr__(self, f, v)


@dataclasses.dataclass(frozen=True)
class Round:
    """One planner decision: a motion (steps) or an observation.
    ``image_goal``: the last step is guided in the wrist image (``ImageGoal``)."""

    kind: str  # "motion" | "observe"
    steps: tuple[Step, ...] = ()
    milestone: str | None = None  # verifier is called after this round when set
    rationale: str = ""
    expected_observation: str = ""
    question: str = ""  # for observe rounds (the evidence request's question)
    image_goal: ImageGoal | None = None  # the first step is wrist-image guided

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

    def reset(self, scene: Mapping[str, Any], knowledge: Mapping[str, float], *,
              body: "SkillBody | None" = None) -> None: ...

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
    return {c.__name__: c for c in (Feedback, Step, Round, Done, GiveUp, ImageGoal, SkillBody)}


def encode_state(x: Any, path: str = "$") -> Any:
    """JSON-able, exactly invertible form of a skill-state value
    (``decode_state(encode_state(x))`` equals ``x``).

    Plain JSON values pass through; tuples, arrays (dtype, shape), non-finite
    floats, ints beyond 2**53 and the skill dataclasses (``Feedback``,
    ``Step``, ``Round``, ``Done``, ``GiveUp``, ``ImageGoal``) become ``{"__t__": kind, ...}``.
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

R_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # tool axis (flange z) down, yaw 0


def rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def down_quat(yaw: float = 0.0) -> tuple[float, float, float, float]:
    """Flange orientation with the tool axis (flange z) pointing straight down
    (base -z), rotated by ``yaw`` about base z (``Rz(yaw) R_DOWN``). Which way
    the fingers then close is body knowledge: ``SkillBody.grasp_yaw``."""
    return tuple(float(x) for x in mat_to_quat(rz(yaw) @ R_DOWN))


DOWN_QUAT = down_quat(0.0)

_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


def _dh_flange(dh, flange_d: float, q) -> tuple[np.ndarray, np.ndarray]:
    """Flange pose (R, p) at joints ``q`` from the Craig DH table (numpy)."""
    T = np.eye(4)
    for (a, d, alpha), th in zip(tuple(dh) + ((0.0, flange_d, 0.0),), tuple(q) + (0.0,)):
        ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(th), math.sin(th)
        T = T @ np.array([[ct, -st, 0.0, a], [st * ca, ct * ca, -sa, -d * sa], [st * sa, ct * sa, ca, d * ca],
                          [0.0, 0.0, 0.0, 1.0]])
    return T[:3, :3], T[:3, 3]


def _ready_flange(dh, flange_d: float, q) -> tuple[float, tuple[float, float, float]]:
    """(``down_quat`` yaw, position) of the flange at the ready joints ``q``."""
    R, p = _dh_flange(dh, flange_d, q)
    M = R @ R_DOWN.T  # = Rz(yaw) when the tool axis points down
    return math.atan2(M[1, 0], M[0, 0]), _t3(p)


def _t3(v) -> tuple[float, float, float]:
    a = np.asarray(v, float).reshape(3)
    return (float(a[0]), float(a[1]), float(a[2]))


def _t33(m) -> tuple[tuple[float, ...], ...]:
    a = np.asarray(m, float).reshape(3, 3)
    return tuple(tuple(float(x) for x in row) for row in a)


@dataclasses.dataclass(frozen=True)
class SkillBody:
    """The body constants a skill uses, taken from the body its planner holds
    (paper: B's C and G; the declared, estimated or true body).

    ``fingertip_openings_m`` / ``fingertip_r_flange_m``: the fingertip centre
    in the flange frame vs the gripper opening (G's ``fingertip_center``
    table, linear in between, clipped at the ends; eq:functional_point's
    r_j(g)); ``closing_axis_flange``: the fingers' closing axis in the flange
    frame (unit); ``R_flange_cam`` / ``p_flange_cam``: the wrist camera mount
    (OpenCV axes: x right, y down, z forward); ``wrist_intrinsics``: (fx, fy,
    cx, cy, width, height) px; ``stroke_m``: (closed, fully open) opening;
    ``ready_flange_yaw`` / ``ready_flange_p``: the flange's ``down_quat`` yaw
    and position at the chain's ready pose (least wrist rotation is measured
    from it); ``tools``: attached
    tool tips (functional part -> flange-frame offset, e.g. M's measured
    marker tip), empty when none is known; ``provenance``: where the numbers
    come from ("datasheet", "B <body_id>", ...).

    Builders: ``SkillBody.datasheet()`` (declared hardware: datasheet
    fingertip, declared tcp / hand mount, nominal wrist mount) and
    ``SkillBody.from_snapshot(view)`` (a pinned ``BodySnapshot``: G's table,
    C's tcp and wrist mount as the snapshot carries them - B's estimates when
    B has them, the oracle's truth for an oracle body). No skill keeps a
    literal mount, offset or stroke: every such number is read from here."""

    fingertip_openings_m: tuple[float, ...]
    fingertip_r_flange_m: tuple[tuple[float, float, float], ...]
    closing_axis_flange: tuple[float, float, float]
    R_flange_cam: tuple[tuple[float, ...], ...]
    p_flange_cam: tuple[float, float, float]
    wrist_intrinsics: tuple[float, float, float, float, int, int]
    stroke_m: tuple[float, float]
    ready_flange_yaw: float
    ready_flange_p: tuple[float, float, float]
    tools: tuple[tuple[str, tuple[float, float, float]], ...] = ()
    provenance: str = ""

    def __post_init__(self):
        o = tuple(float(x) for x in self.fingertip_openings_m)
        r = tuple(_t3(x) for x in self.fingertip_r_flange_m)
        if not o or len(o) != len(r):
            raise ValueError(f"SkillBody: {len(o)} openings vs {len(r)} fingertip offsets")
        order = np.argsort(o)
        object.__setattr__(self, "fingertip_openings_m", tuple(o[i] for i in order))
        object.__setattr__(self, "fingertip_r_flange_m", tuple(r[i] for i in order))
        c = np.asarray(self.closing_axis_flange, float).reshape(3)
        if not (np.all(np.isfinite(c)) and np.linalg.norm(c[:2]) > 0.5 * np.linalg.norm(c) > 0):
            raise ValueError(f"SkillBody: closing axis {c.tolist()} must be finite and mostly in the flange xy plane")
        object.__setattr__(self, "closing_axis_flange", _t3(c / np.linalg.norm(c)))
        object.__setattr__(self, "R_flange_cam", _t33(self.R_flange_cam))
        object.__setattr__(self, "p_flange_cam", _t3(self.p_flange_cam))
        fx, fy, cx, cy, w, h = self.wrist_intrinsics
        object.__setattr__(self, "wrist_intrinsics", (float(fx), float(fy), float(cx), float(cy), int(w), int(h)))
        object.__setattr__(self, "stroke_m", (float(self.stroke_m[0]), float(self.stroke_m[1])))
        object.__setattr__(self, "ready_flange_p", _t3(self.ready_flange_p))
        object.__setattr__(self, "tools", tuple((str(k), _t3(v)) for k, v in dict(self.tools).items()))
        vals = [x for row in self.fingertip_r_flange_m for x in row] + list(self.p_flange_cam) + \
            [x for row in self.R_flange_cam for x in row] + [float(self.ready_flange_yaw)]
        if not all(math.isfinite(x) for x in vals):
            raise ValueError("SkillBody: non-finite body constants")

    # ------------------------------------------------------------ builders
    @classmethod
    def from_snapshot(cls, view, *, attachments=(), provenance: str | None = None) -> "SkillBody":
        """From a pinned ``BodySnapshot``: G's fingertip table (valid
        entries), the closing axis (G's ``closing_axis`` estimate when B has
        one, else C's tcp y axis), C's wrist mount and intrinsics as the
        snapshot carries them, C's stroke; the ready flange pose by the
        datasheet chain's forward kinematics (C is the datasheet chain for
        every robot instance: encoder offsets are calibration errors no body
        models); ``attachments``: M's (``WorkingState.attachments``) attached
        tools with a measured tip."""
        from knowbody_jax.body import declared
        from knowbody_jax.body.codec import decode_value

        t = view.part(declared.FINGERTIP_PART)
        if t is None:
            raise ValueError("SkillBody.from_snapshot: the body has no fingertip_center table (G)")
        valid = np.asarray(t.valid, bool)
        o = np.asarray(t.openings, float)[valid]
        r = np.asarray(t.r_ee, float)[valid]
        body = getattr(view, "body", None)
        G = dict(getattr(getattr(body, "G", None), "data", None) or {})
        C = dict(getattr(getattr(body, "C", None), "data", None) or {})
        ca = (G.get("closing_axis") or {}).get("closing_axis_flange")
        if ca is not None:
            axis = np.asarray(decode_value(ca), float)
        else:
            axis = np.asarray(view.R_ee_tcp, float) @ np.asarray(declared.FINGER_CLOSING_AXIS_TCP, float)
        W, H = (int(x) for x in getattr(view, "image_size", declared.WRIST_MODE))
        intr = ((getattr(view, "cameras", None) or {}).get("wrist") or {}).get("intrinsics")
        intr = dict(intr) if intr else declared.pinhole_intrinsics("wrist", W, H)
        sx, sy = W / float(intr["width"]), H / float(intr["height"])
        stroke = (C.get("gripper") or {}).get("stroke_m") or (declared.GRIPPER_CLOSED_M, declared.GRIPPER_STROKE_M)
        tools = {}
        for a in attachments or ():
            status = getattr(getattr(a, "status", None), "value", getattr(a, "status", None))
            if status == "attached" and getattr(a, "r_tip_ee", None) is not None:
                tools[a.functional_part] = tuple(a.r_tip_ee)
        bid = getattr(view, "body_id", "") or ""
        ready_yaw, ready_p = _ready_flange(declared.DH_CRAIG, declared.FLANGE_D_M, declared.READY_POSE)
        return cls(tuple(o), tuple(map(tuple, r)), _t3(axis), np.asarray(view.R_ee_cam, float),
                   np.asarray(view.p_ee_cam, float),
                   (float(intr["fx"]) * sx, float(intr["fy"]) * sy, float(intr["cx"]) * sx, float(intr["cy"]) * sy,
                    W, H), tuple(float(x) for x in decode_value(stroke)),
                   ready_yaw, ready_p, tuple(tools.items()), provenance if provenance is not None else f"body {bid}")

    @classmethod
    def datasheet(cls) -> "SkillBody":
        """The declared hardware's body (``body.init.declared_body()``: the
        datasheet fingertip vs opening, the declared tcp and hand mount, the
        nominal wrist mount of the declared configuration), provenance
        ``"datasheet"``. Cached: built once per process."""
        return _datasheet_body()

    def ready_tip(self) -> np.ndarray:
        """Roughly where the fingertip centre is at the ready pose (open
        fingers, tool axis down): the ready flange plus the body's fingertip."""
        return self.tip_base(rz(self.ready_flange_yaw) @ R_DOWN, self.ready_flange_p, self.stroke_open_m)

    def with_tools(self, tools: Mapping[str, Sequence[float]]) -> "SkillBody":
        """The same body with ``tools`` (part -> flange-frame tip) added."""
        return dataclasses.replace(self, tools=tuple((dict(self.tools) | {k: _t3(v) for k, v in tools.items()})
                                                     .items()))

    # ------------------------------------------------------------- queries
    def fingertip(self, opening: float) -> np.ndarray:
        """Fingertip centre in the flange frame at ``opening`` (m)."""
        o = np.asarray(self.fingertip_openings_m, float)
        r = np.asarray(self.fingertip_r_flange_m, float)
        g = float(np.clip(opening, o[0], o[-1]))
        return np.array([np.interp(g, o, r[:, k]) for k in range(3)])

    def part_offset(self, part: str, opening: float) -> np.ndarray | None:
        """Flange-frame offset of functional ``part`` (the fingertip centre,
        or an attached tool's tip); None when this body does not know it."""
        from knowbody_jax.body import declared

        if part == declared.FINGERTIP_PART:
            return self.fingertip(opening)
        t = dict(self.tools).get(part)
        return None if t is None else np.asarray(t, float)

    @property
    def stroke_open_m(self) -> float:
        return self.stroke_m[1]

    @property
    def stroke_closed_m(self) -> float:
        return self.stroke_m[0]

    @property
    def hand_yaw(self) -> float:
        """The hand mount's yaw about the flange z: the closing axis is
        ``Rz(hand_yaw)`` of the flange y axis (the datasheet: -45 deg)."""
        c = self.closing_axis_flange
        return math.atan2(-c[0], c[1])

    def closing_angle_at(self, yaw: float) -> float:
        """Base-frame angle of the closing axis with the flange at
        ``down_quat(yaw)`` (mod pi)."""
        a = rz(yaw) @ R_DOWN @ np.asarray(self.closing_axis_flange, float)
        return math.atan2(a[1], a[0])

    def grasp_yaw(self, closing_axis_angle: float, reference_yaw: float | None = None) -> float:
        """``down_quat`` yaw that closes the fingers along the base-frame
        direction at angle ``closing_axis_angle`` (rad, mod pi), chosen within
        pi/2 of ``reference_yaw`` (default the ready pose's yaw: least wrist
        rotation)."""
        y = closing_axis_angle - self.closing_angle_at(0.0)
        r = self.ready_flange_yaw if reference_yaw is None else float(reference_yaw)
        return r + ((y - r + 0.5 * math.pi) % math.pi) - 0.5 * math.pi

    def grip_R(self, yaw: float) -> np.ndarray:
        """Flange orientation with the tool axis down and the fingers closing
        along ``Rz(yaw)`` of the base y axis."""
        return rz(yaw + self.hand_yaw) @ R_DOWN

    def tip_base(self, R_base_flange, p_base_flange, opening: float, part: str = "fingertip_center"):
        """Base-frame position of ``part`` at the flange pose (None if unknown)."""
        r = self.part_offset(part, opening)
        if r is None:
            return None
        return np.asarray(p_base_flange, float) + np.asarray(R_base_flange, float) @ r

    def flange_for(self, x_part, R_base_flange, opening: float, part: str = "fingertip_center"):
        """Flange position that puts ``part`` at ``x_part`` with the flange at
        ``R_base_flange`` (eq:functional_inverse on this body; None if the
        part is unknown)."""
        r = self.part_offset(part, opening)
        if r is None:
            return None
        return np.asarray(x_part, float) - np.asarray(R_base_flange, float) @ r

    # ------------------------------------------------------------- camera
    def wrist_pose(self, R_base_flange, p_base_flange) -> tuple[np.ndarray, np.ndarray]:
        """Wrist camera pose in the base frame (OpenCV axes) at a flange pose."""
        Rf = np.asarray(R_base_flange, float)
        return Rf @ np.asarray(self.R_flange_cam, float), \
            np.asarray(p_base_flange, float) + Rf @ np.asarray(self.p_flange_cam, float)

    def wrist_mount(self) -> tuple[np.ndarray, np.ndarray]:
        """(R_flange_cam (OpenCV axes), p_flange_cam) for perception."""
        return np.asarray(self.R_flange_cam, float), np.asarray(self.p_flange_cam, float)

    def project_wrist(self, p_base, R_base_flange, p_base_flange) -> tuple[np.ndarray, float]:
        """Pixel [u, v] and depth Z of a base point in the wrist image."""
        R, c = self.wrist_pose(R_base_flange, p_base_flange)
        x = R.T @ (np.asarray(p_base, float) - c)
        fx, fy, cx, cy, _, _ = self.wrist_intrinsics
        Z = float(x[2])
        if Z <= 1e-6:
            return np.full(2, np.nan), Z
        return np.array([fx * x[0] / Z + cx, fy * x[1] / Z + cy]), Z

    def back_project_wrist(self, uv, Z: float) -> np.ndarray:
        """Camera-frame point (OpenCV) of pixel ``uv`` at depth ``Z``."""
        fx, fy, cx, cy, _, _ = self.wrist_intrinsics
        return np.array([(float(uv[0]) - cx) / fx * Z, (float(uv[1]) - cy) / fy * Z, float(Z)])

    def image_correction(self, point_px, target_px, depth_m: float, R_base_flange) -> np.ndarray:
        """Horizontal base-frame flange translation that brings the content
        at ``point_px`` (depth ``depth_m``) to ``target_px`` in the wrist
        image, converted with THIS body's mount and intrinsics: the camera
        moves by R_base_cam (X(point) - X(target)) with both pixels
        back-projected at the same depth (the vertical part dropped)."""
        R, _ = self.wrist_pose(R_base_flange, np.zeros(3))
        d = R @ (self.back_project_wrist(point_px, depth_m) - self.back_project_wrist(target_px, depth_m))
        d[2] = 0.0
        return d

    def image_step_length(self, point_px, target_px, depth_m: float) -> float:
        """Metric length of that correction from the depth and the camera
        model alone (mount-free: the intrinsics and the depth)."""
        return float(np.linalg.norm(self.back_project_wrist(point_px, depth_m)[:2]
                                    - self.back_project_wrist(target_px, depth_m)[:2]))


@functools.lru_cache(maxsize=1)
def _datasheet_body() -> SkillBody:
    from knowbody_jax.body.codec import decode_body
    from knowbody_jax.body.init import declared_body

    return SkillBody.from_snapshot(decode_body(declared_body()), provenance="datasheet")
