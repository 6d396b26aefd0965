"""Pouring skill: pour the water spheres from the source bottle into the target.

The scripted planner's task half for ``sim.tasks.Pour`` (task (d) of the
paper's real-robot evaluation, round limit 100). A state machine, one
``Round`` per planner decision:

1. ``approach`` (1 round): above the source bottle, fingers closing across
   two opposite walls (hand yaw = the bottle's wall yaw nearest the ready
   pose's), then down until the pads straddle the walls just below the rim.
2. ``grasp`` (milestone "grasp"): close the gripper.
3. ``lift`` (milestone "lift"): straight up. From the bottle pose seen while
   it is held, the skill keeps the bottle's pose in the *command frame*
   (commanded flange orientation, commanded acting-part position) and
   refreshes it every round; every later target is computed through it, so
   a constant error of the acting-part offset (or a slip in the grasp) is
   absorbed.
4. ``transport`` (1 round): carry the bottle over the target while tilting
   it to the start tilt (no flow there), then lower it until the spout - the
   rim edge of the wall facing the pour direction - is at the pour point:
   ``spout_above_mouth_m`` above the target's rim, ``pour.spout_offset_m``
   (knowledge, else the config's) behind the mouth's centre.
5. ``tilt``: the bottle turns about the horizontal axis in the pads' plane,
   its mouth toward one finger (``_pour_direction``), with the spout held at
   the pour point: a tilt about the grasp point would be a Step with the same
   position and a new orientation; here every Step's position is recomputed
   from its orientation so that the spout stays put. Each stage ends with a
   still Step while the water runs. Without knowledge, probing: stages of
   ``probe_step_rad`` from ``probe_start_rad``, one round each, the water
   counts read from the next round's sensed state; the first tilt after
   which the source has lost water is ``pour.tilt_rad`` (flow onset), the
   one after which it is empty ``pour.empty_tilt_rad`` (both returned by
   ``learned()``). With both known: one round from just below the onset
   through the known range plus ``tilt_margin_rad``; if the source is not
   empty then, probing resumes and revises ``pour.empty_tilt_rad``.
   A tilt the arm cannot execute ends the tilting at the largest executed.
6. ``check``: a still motion round (milestone "poured"; the harness verifies
   milestones after executed motions only).
7. ``untilt`` (spout up, bottle upright over a free spot beside the target),
   ``place`` (lower), ``release`` (milestone "release"), ``retreat``, then
   ``Done`` if at least half of the water is in the target, else ``GiveUp``.

A grasp not confirmed (execution failure, verifier not PASS, or ``held``
false after the grasp or the lift) is retried - open, back off, approach
again - up to ``max_grasp_tries`` times, then ``GiveUp``.

Reads only ``feedback.sensed["objects"]`` (perception: bottle poses
and sizes), ``feedback.execution``, ``feedback.verdict``, ``feedback.sensed``
(keys ``SENSED_KEYS``) and, for the very first move, ``feedback.tip_p_base``.
Milestones: ``MILESTONES``. Knowledge: ``KNOWLEDGE_KEYS`` (plus
``pour.spout_offset_m``, accepted, never probed).

Frames: base frame (= world), metres, radians, quaternions wxyz.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Mapping
from typing import Any, Union

import numpy as np

from knowbody_jax._host import quat_to_mat, slerp
from knowbody_jax.harness.skills.base import Done, Feedback, GiveUp, Round, SkillBody, StatefulSkill, Step, mat_to_quat

__all__ = ["PourSkill", "PourConfig", "SENSED_KEYS", "MILESTONES", "KNOWLEDGE_KEYS"]

#: sensed keys the skill reads: ``held`` (bool, both pads on the source
#: bottle), ``water_in_source`` / ``water_in_target`` (int, sphere centres in
#: the inner volumes), ``water_spilled`` (int, in neither).
SENSED_KEYS = ("held", "water_in_source", "water_in_target", "water_spilled")
#: milestones at which the skill asks for the verifier's verdict.
MILESTONES = ("grasp", "lift", "poured", "release")
#: named task parameters the skill learns (``learned()``) and accepts (``knowledge``).
KNOWLEDGE_KEYS = ("pour.tilt_rad", "pour.empty_tilt_rad")

# The hand's mount yaw about the flange z (the datasheet's -45 deg, like
# Franka's own hand) and the stroke are the planner's body's
# (``SkillBody.hand_yaw``, ``SkillBody.grip_R``, ``SkillBody.stroke_m``).


@dataclasses.dataclass(frozen=True)
class PourConfig:
    """Geometry and schedule of the pouring skill (m, rad, m/s)."""

    grasp_below_rim_m: float = 0.027  # fingertip centre below the rim at the grasp (pads span ~22 mm above it)
    approach_clearance_m: float = 0.06  # fingertip above the rim before descending
    lift_m: float = 0.12  # bottle base height after the lift
    travel_height_m: float = 0.08  # extra height of the pour point while carrying / tilting up high
    spout_above_mouth_m: float = 0.04  # pour point height above the target's rim
    spout_offset_m: float = 0.017  # pour point behind the target's centre (toward the source), default
    probe_start_rad: float = math.radians(50.0)  # first tilt: no flow expected below it
    probe_step_rad: float = math.radians(10.0)
    max_tilt_rad: float = math.radians(125.0)
    tilt_margin_rad: float = math.radians(5.0)  # past the known empty tilt
    substep_rad: float = math.radians(12.0)  # at most this much rotation per Step (chord error < 1 mm)
    hold_steps: int = 1  # still Steps after each tilt stage (each ~0.3 s of simulated time)
    place_clearance_m: float = 0.004  # bottle base above the table at release
    max_segment_m: float = 0.3  # split longer straight moves (contract limit 0.35 m)
    max_grasp_tries: int = 3
    fast_speed_m_s: float = 0.25  # free-space moves
    slow_speed_m_s: float = 0.08  # moves with the water in the bottle near the target
    lift_speed_m_s: float = 0.15
    place_distance_m: float = 0.13  # put the bottle down this far from the target's centre, behind the spout
    look_height_m: float = 0.22  # wrist camera above the target's rim when counting the water in it


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about a unit ``axis`` (3,) by ``angle`` (Rodrigues)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def _rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _slerp(R0: np.ndarray, R1: np.ndarray, u: float) -> np.ndarray:
    """Rotation a fraction ``u`` of the way from R0 to R1 (geodesic; ``_host.slerp``)."""
    return quat_to_mat(slerp(mat_to_quat(R0), mat_to_quat(R1), u))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _q(R: np.ndarray) -> tuple[float, float, float, float]:
    return tuple(float(x) for x in mat_to_quat(R))


class PourSkill(StatefulSkill):
    """Scripted pouring (see the module docstring). ``task = "pour"``.
    ``state_dict()`` / ``load_state_dict()``: ``skills.base.StatefulSkill``
    (``phase`` is the phase)."""

    task = "pour"
    STATE_VERSION = 4  # 2: blind_rounds; 3: the planner's body (_body); 4: the look into the target
    #: consecutive observations without both bottles before the skill gives up
    MAX_BLIND_ROUNDS = 3
    STATE_FIELDS = ("knowledge", "_learned", "phase", "grasp_tries", "rounds", "tilt", "flow_seen", "n_water",
                    "src_start", "last_R", "last_p", "T_cb", "spout_b", "pour_plan", "known_mode", "history",
                    "reach_rad", "_plan", "_last_kind", "_start_p", "_start_R", "_known_done", "_fallback",
                    "prev_ok", "variant", "_snap", "_rejected_goal", "_goal", "grasp_yaw", "grasp_p", "grasp_R",
                    "pour_result", "blind_rounds", "_body", "_looked", "_claimed_done")
    PHASE_FIELD = "phase"

    def __init__(self, config: PourConfig | None = None):
        self.config = config or PourConfig()
        self._body: SkillBody | None = None
        self.reset({"objects": {}}, {})

    # ------------------------------------------------------------ protocol
    def reset(self, scene: Mapping[str, Any], knowledge: Mapping[str, float], *,
              body: SkillBody | None = None) -> None:
        """Start an episode. ``body``: the planner's body constants
        (``SkillBody``; default the datasheet's): the hand mount yaw and the
        stroke."""
        self._body = body if body is not None else (self._body or SkillBody.datasheet())
        self.knowledge = {k: float(v) for k, v in dict(knowledge or {}).items() if k in KNOWLEDGE_KEYS
                          or k == "pour.spout_offset_m"}
        self._learned: dict[str, float] = {}
        self.phase = "approach"
        self.grasp_tries = 0
        self.rounds = 0
        self.tilt = 0.0  # executed tilt of the bottle (rad)
        self.flow_seen = False
        self.n_water = None
        self.src_start = None
        self.last_R = None  # last commanded flange orientation
        self.last_p = None  # last commanded acting-part position
        self.T_cb = None  # bottle pose in the command frame: (R (3, 3), p (3,))
        self.spout_b = None  # spout in the bottle frame (3,)
        self.pour_plan = None
        self.known_mode = all(k in self.knowledge for k in KNOWLEDGE_KEYS)
        self.history: list[str] = []
        self.reach_rad = math.inf  # largest tilt the arm executed before an unreachable one
        self._plan: list = []
        self._last_kind = None
        self._start_p = self._start_R = None
        self._known_done = False
        self._fallback = False
        self.prev_ok = True
        self.blind_rounds = 0
        self.variant = 0  # replan variant after a rejection (see next_round)
        self._snap = None
        self._rejected_goal = self._goal = None  # tilt plans: the rejected one's and the current one's final tilt
        self.grasp_yaw = None  # hand yaw of the grasp (set by the approach)
        self.grasp_p = self.grasp_R = None  # commanded grasp pose
        self.pour_result = None  # water counts when the tilting ended
        self._looked = False  # the wrist camera looked into the target (phase "look")
        self._claimed_done = False  # Done was returned once (a NEEDS_WORK completion review then ends it)

    def _tip_now(self, fb: Feedback) -> np.ndarray:
        """Where the fingertip centre is now: the measured flange pose
        (``sensed["flange"]``) with the body's fingertip, else the body's
        ready-pose guess (only used to split the first move into segments
        within the contract's 0.35 m; a few centimetres off changes nothing)."""
        fl = (fb.sensed or {}).get("flange") or {}
        if fl.get("R_base_flange") is not None and fl.get("p_base_flange") is not None:
            g = fl.get("opening_m")
            g = self._body.stroke_open_m if g is None or not math.isfinite(float(g)) else float(g)
            return self._body.tip_base(fl["R_base_flange"], fl["p_base_flange"], g)
        return self._body.ready_tip()

    def learned(self) -> dict[str, float]:
        """Parameters found by probing in this episode (flow-onset tilt
        ``pour.tilt_rad`` and emptying tilt ``pour.empty_tilt_rad``, rad)."""
        return dict(self._learned)

    def next_round(self, feedback: Feedback) -> Union[Round, Done, GiveUp]:
        """The next decision. ``feedback.execution`` "rejected: ..." (the
        planner's preflight turned the last plan down; nothing moved) replans
        the same decision from the state before it with the next variant:
        the other wall pair for the grasp, the opposite pour direction for
        the carry, one stage less of tilt for a tilt round (none left: the
        tilt reached is the arm's limit)."""
        ex = feedback.execution or ""
        if ex.startswith("rejected") and self._snap is not None:
            state, fb0, variant, goal = self._snap
            self.__dict__.update(copy.deepcopy(state))
            self.variant, self._rejected_goal = variant + 1, goal
            feedback = fb0
        else:
            self.variant, self._rejected_goal, self._snap = 0, None, None
            state = {k: v for k, v in copy.deepcopy(self.__dict__).items() if k not in ("config", "_snap")}
        fb0 = feedback
        self._goal = None
        out = self._next(feedback)
        self._snap = (state, fb0, self.variant, self._goal)
        self.rounds += 1
        self.history.append(self.phase)
        self._last_kind = out.kind if isinstance(out, Round) else None
        return out

    # ------------------------------------------------------------ helpers
    def _objs(self, fb: Feedback) -> dict:
        return dict(fb.sensed or {}).get("objects", {})

    def _step(self, phase, p, R, grip=None, speed=None, effect="", observe=False) -> Step:
        self.last_p, self.last_R = np.asarray(p, float).copy(), np.asarray(R, float).copy()
        return Step(phase=phase, position_m=tuple(float(x) for x in p), quaternion_wxyz=_q(R),
                    gripper_opening_m=grip, expected_effect=effect, observe_after=observe, speed_m_s=speed)

    def _segments(self, phase, p0, p1, R, speed=None, effect="", R_from=None) -> list[Step]:
        """Straight move p0 -> p1 in pieces <= max_segment_m, turning from
        ``R_from`` (default: R) to R along the way."""
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        n = max(1, int(math.ceil(np.linalg.norm(p1 - p0) / self.config.max_segment_m)))
        R_from = R if R_from is None else R_from
        return [self._step(phase, p0 + (p1 - p0) * (k / n), _slerp(R_from, R, k / n), speed=speed, effect=effect)
                for k in range(1, n + 1)]

    def _sensed(self, fb: Feedback, key: str, default=None):
        return dict(fb.sensed or {}).get(key, default)

    def _bottle(self, objs) -> tuple[np.ndarray, np.ndarray]:
        b = objs["bottle_src"]
        return np.array(b["R"], float), np.array(b["p"], float)

    def _rim_height(self, objs) -> float:
        return 2.0 * float(objs["bottle_src"]["outer_half_size"][2])

    def _update_hold(self, objs) -> None:
        """Bottle pose in the command frame, from the sensed bottle pose
        and the last command (absorbs offset bias and slip in the grasp)."""
        if self.T_cb is not None and not objs["bottle_src"].get("orientation_sensed", True):
            return  # no orientation estimate of the held bottle: keep the grasp transform (rigid grasp)
        Rb, pb = self._bottle(objs)
        self.T_cb = (self.last_R.T @ Rb, self.last_R.T @ (pb - self.last_p))

    def _cmd_for_spout(self, R_cmd: np.ndarray, spout_world: np.ndarray) -> np.ndarray:
        """Acting-part position that puts the spout at ``spout_world`` with the
        flange at ``R_cmd``."""
        R_cb, p_cb = self.T_cb
        return spout_world - R_cmd @ (p_cb + R_cb @ self.spout_b)

    def _cmd_for_bottle(self, R_cmd: np.ndarray, p_bottle: np.ndarray) -> np.ndarray:
        _, p_cb = self.T_cb
        return p_bottle - R_cmd @ p_cb

    def _R_tilt(self, tilt: float) -> np.ndarray:
        """Flange orientation at ``tilt``: a rotation about the closing axis
        that turns the bottle's up axis toward the pour direction."""
        pl = self.pour_plan
        return _rot(pl["axis"], tilt) @ pl["R0"]

    def _tilt_steps(self, t0: float, t1: float, phase: str, holds: int, observe_last: bool = True) -> list[Step]:
        """Tilt from t0 to t1 with the spout at the pour point, then ``holds``
        still steps. Records the planned tilt of every step (``_plan``)."""
        c = self.config
        P = self.pour_plan["P"]
        n = max(1, int(math.ceil(abs(t1 - t0) / c.substep_rad)))
        steps = []
        for k in range(1, n + 1):
            t = t0 + (t1 - t0) * k / n
            R = self._R_tilt(t)
            steps.append(self._step(phase, self._cmd_for_spout(R, P), R, speed=c.slow_speed_m_s,
                                    effect=f"bottle tilted to {math.degrees(t):.0f} deg, spout over the target"))
            self._plan.append((t, self.last_p.copy(), self.last_R.copy()))
        for h in range(holds):
            steps.append(self._step("pour_hold", self.last_p, self.last_R,
                                    effect="hold still while the water runs", observe=observe_last and h == holds - 1))
        return steps

    def _commit(self, fb: Feedback, objs) -> bool:
        """After a motion round: True if it executed. On a failure the
        commanded pose is re-derived from the bottle's pose (the executor
        stops at the first failing step; the earlier ones ran): the planned
        step whose flange orientation is nearest, or the round's start."""
        plan, self._plan = self._plan, []
        ok = fb.execution is None or fb.execution == "ok"
        if ok:
            if plan:
                self.tilt = plan[-1][0]
            return True
        if plan and self.T_cb is not None:
            Rb, _ = self._bottle(objs)
            R_est = Rb @ self.T_cb[0].T
            cands = [(self.tilt, self._start_p, self._start_R)] + plan

            def ang(R):
                M = R.T @ R_est
                return math.atan2(0.5 * np.linalg.norm([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]]),
                                  0.5 * (np.trace(M) - 1.0))

            t, p, R = min(cands, key=lambda x: ang(x[2]))
            self.tilt, self.last_p, self.last_R = t, p.copy(), R.copy()
        elif self._start_p is not None:
            self.last_p, self.last_R = self._start_p, self._start_R
        return False

    # ------------------------------------------------------------ machine
    def _next(self, fb: Feedback) -> Union[Round, Done, GiveUp]:
        objs = self._objs(fb)
        if "bottle_src" not in objs or "bottle_dst" not in objs:
            self.blind_rounds += 1
            if self.blind_rounds > self.MAX_BLIND_ROUNDS:  # unseen after re-observing: say so, don't spin
                return GiveUp(f"both bottles not sensed in {self.MAX_BLIND_ROUNDS} observations in a row",
                              "the pour needs a sensed estimate of both bottles (knocked over or out of view?)")
            return Round("observe", rationale="re-observe: no sensed estimate of both bottles",
                         question="where are the bottles?", expected_observation="both bottles in view")
        self.blind_rounds = 0
        if self.n_water is None and "water" in objs:
            self.n_water = int(objs["water"]["n"])
        self.prev_ok = self._commit(fb, objs) if self._last_kind == "motion" else True
        if self.last_p is not None:
            self._start_p, self._start_R = self.last_p.copy(), self.last_R.copy()
        return getattr(self, f"_phase_{self.phase}")(fb, objs)

    # 1. approach
    def _phase_approach(self, fb, objs):
        c = self.config
        Rb, pb = self._bottle(objs)
        yaw_b = math.atan2(Rb[1, 0], Rb[0, 0])
        # the closing axis Rz(yaw) y must be a wall normal: yaw = yaw_b + k pi/2, the one nearest 0 (mod pi),
        # i.e. nearest the ready pose's hand yaw
        yaws = sorted((_wrap(yaw_b + k * 0.5 * math.pi) for k in range(4)), key=abs)
        self.grasp_yaw = yaws[self.variant % 4]
        R = self._body.grip_R(self.grasp_yaw)
        rim = pb[2] + self._rim_height(objs)
        above = np.array([pb[0], pb[1], rim + c.approach_clearance_m])
        grasp = np.array([pb[0], pb[1], rim - c.grasp_below_rim_m])
        start = self.last_p if self.last_p is not None else (
            np.asarray(fb.tip_p_base, float) if fb.tip_p_base is not None else self._tip_now(fb))
        steps = self._segments("approach", start, above, R, speed=c.fast_speed_m_s,
                               effect="gripper open above the source bottle")
        steps[0] = dataclasses.replace(steps[0], gripper_opening_m=self._body.stroke_open_m)
        steps.append(self._step("descend", grasp, R, speed=c.lift_speed_m_s,
                                effect="pads straddle two opposite walls below the rim"))
        self.grasp_p, self.grasp_R = grasp, R
        self.phase = "grasp"
        return Round("motion", tuple(steps), rationale="approach the source bottle from above, fingers across "
                     "two opposite walls", expected_observation="open fingers on both sides of the bottle's walls")

    # 2. grasp
    def _phase_grasp(self, fb, objs):
        if not self.prev_ok:
            return self._regrasp(f"approach did not execute ({fb.execution})")
        self.phase = "lift"
        st = self._step("grasp", self.grasp_p, self.grasp_R, grip=0.0, effect="fingers close on the bottle walls")
        return Round("motion", (st,), milestone="grasp", rationale="close the gripper on the bottle",
                     expected_observation="both pads in contact with the bottle")

    def _regrasp(self, why: str):
        c = self.config
        self.grasp_tries += 1
        if self.grasp_tries >= c.max_grasp_tries:
            return GiveUp(f"grasp failed {self.grasp_tries} times; last: {why}",
                          "the bottle is not held after repeated approaches")
        up = self.last_p + np.array([0.0, 0.0, c.approach_clearance_m + c.grasp_below_rim_m])
        self.phase = "approach"
        st = self._step("retreat", up, self.last_R, grip=self._body.stroke_open_m, speed=c.fast_speed_m_s,
                        effect="open and back off")
        return Round("motion", (st,), rationale=f"grasp not confirmed ({why}): open, back off and approach again",
                     expected_observation="gripper open above the bottle")

    # 3. lift
    def _phase_lift(self, fb, objs):
        c = self.config
        if not self.prev_ok or fb.verdict in ("NEEDS_WORK", "BLOCKED") or self._sensed(fb, "held") is False:
            return self._regrasp(f"execution {fb.execution}, verifier {fb.verdict}")
        self.src_start = self._sensed(fb, "water_in_source", self.n_water)
        self.phase = "transport"
        st = self._step("lift", self.last_p + np.array([0.0, 0.0, c.lift_m]), self.last_R, speed=c.lift_speed_m_s,
                        effect="bottle lifted off the table")
        return Round("motion", (st,), milestone="lift", rationale="lift the held bottle straight up",
                     expected_observation="bottle in the gripper, clear of the table")

    # 4. transport
    def _pour_direction(self, c_t: np.ndarray) -> np.ndarray:
        """Horizontal pour direction (3,): along the fingers' closing axis
        (the mouth tilts toward a finger; the grasp torque then lies in the
        pads' plane, where the pads hold it by their normal forces), the
        sign that points toward the arm's centre line (base -y for a target
        at y >= 0). An IK scan of this arm over the task region (hand yaw
        within +-0.35 rad of the ready pose's): these directions reach >= 125
        deg of tilt everywhere; the opposite sign stops at 60-90 deg in the
        far corners."""
        a = _rz(self.grasp_yaw) @ np.array([0.0, 1.0, 0.0])
        return a if c_t[1] < 0.0 else -a

    def _phase_transport(self, fb, objs):
        c = self.config
        if fb.verdict in ("NEEDS_WORK", "BLOCKED") or self._sensed(fb, "held") is False:
            return self._regrasp(f"bottle not held after the lift (verifier {fb.verdict})")
        if not self.prev_ok:
            return GiveUp(f"lift failed: {fb.execution}", "the held bottle could not be lifted")
        self._update_hold(objs)
        R_cb, _ = self.T_cb
        dst = objs["bottle_dst"]
        c_t = np.array(dst["inner"]["p"], float)
        rim_t = c_t[2] + float(dst["inner"]["half_size"][2])
        d = self._pour_direction(c_t) * (-1.0 if self.variant % 2 else 1.0)
        # tilt about the horizontal axis z x d (in the pads' plane): Rot(z x d, theta) turns z toward d
        yaw = self.grasp_yaw
        R0 = self._body.grip_R(yaw)
        a = np.cross(np.array([0.0, 0.0, 1.0]), d)
        # spout: the rim edge of the wall that faces d, in the bottle frame (snapped to a wall normal)
        e_b = (R0 @ R_cb).T @ d
        k = int(np.argmax(np.abs(e_b[:2])))
        e = np.zeros(3)
        e[k] = math.copysign(1.0, e_b[k])
        half = float(objs["bottle_src"]["outer_half_size"][k])
        self.spout_b = half * e + np.array([0.0, 0.0, self._rim_height(objs)])
        off = self.knowledge.get("pour.spout_offset_m", c.spout_offset_m)
        P = np.array([c_t[0], c_t[1], rim_t + c.spout_above_mouth_m]) - off * d
        self.pour_plan = {"P": P, "R0": R0, "axis": a, "d": d, "yaw": yaw}
        t_start = c.probe_start_rad
        if "pour.tilt_rad" in self.knowledge:
            t_start = max(c.probe_start_rad, self.knowledge["pour.tilt_rad"] - c.probe_step_rad)
        high = P + np.array([0.0, 0.0, c.travel_height_m])
        # carry and tilt below the onset on the way (water does not run at this tilt), then lower
        R_s = self._R_tilt(t_start)
        steps = self._segments("transport", self.last_p, self._cmd_for_spout(R_s, high), R_s, speed=c.fast_speed_m_s,
                               effect=f"bottle above the target, tilted to {math.degrees(t_start):.0f} deg toward it",
                               R_from=self.last_R)
        steps.append(self._step("transport", self._cmd_for_spout(R_s, P), R_s, speed=c.slow_speed_m_s,
                                effect="spout lowered to the pour point above the target's mouth"))
        self._plan.append((t_start, self.last_p.copy(), self.last_R.copy()))
        self.phase = "tilt"
        return Round("motion", tuple(steps), rationale="carry the bottle to the target with its spout over the "
                     "target's mouth; tilt below the flow onset", expected_observation="no water has left the source")

    # 5. tilt
    def _phase_tilt(self, fb, objs):
        c = self.config
        if not self.prev_ok:
            if self.tilt < c.probe_start_rad - 1e-9:
                return GiveUp(f"transport to the target failed: {fb.execution}",
                              "the bottle could not be brought over the target")
            self.reach_rad = min(self.reach_rad, self.tilt)  # out of reach: pour with the tilt reached
        if self._sensed(fb, "held", True) is False:
            return self._phase_check(fb, objs)
        self._update_hold(objs)
        src = self._sensed(fb, "water_in_source", None)
        src0 = self.src_start if self.src_start is not None else (self.n_water or 0)
        if src is not None and src < src0 and not self.flow_seen:
            self.flow_seen = True
            if not self.known_mode:
                self._learned["pour.tilt_rad"] = self.tilt
        if src is not None and src <= 0:
            if not self.known_mode or self._fallback:
                self._learned["pour.empty_tilt_rad"] = self.tilt
            return self._phase_check(fb, objs)
        limit = min(c.max_tilt_rad, self.reach_rad)
        if self._rejected_goal is not None:  # the preflight turned the last tilt plan down: one stage less
            limit = min(limit, self._rejected_goal - c.probe_step_rad)
            if limit <= self.tilt + 1e-9:
                self.reach_rad = min(self.reach_rad, self.tilt)
                limit = self.tilt
        if self.tilt >= limit - 1e-9:
            if src is not None and (not self.known_mode or self._fallback):
                self._learned["pour.empty_tilt_rad"] = self.tilt
            return self._phase_check(fb, objs)
        if self.known_mode and not self._known_done:
            # one round through the known range: to the onset, then stages with a hold each, to the
            # known emptying tilt plus a margin
            self._known_done = True
            k_on, k_empty = self.knowledge["pour.tilt_rad"], self.knowledge["pour.empty_tilt_rad"]
            goal = min(limit, max(k_on, k_empty) + c.tilt_margin_rad)
            steps, t = [], self.tilt
            if t < k_on - 1e-9:
                steps += self._tilt_steps(t, min(k_on, goal), "tilt", c.hold_steps, observe_last=False)
                t = min(k_on, goal)
            while t < goal - 1e-9 and len(steps) + 1 + c.hold_steps <= 16:
                t1 = min(goal, t + c.probe_step_rad)
                steps += self._tilt_steps(t, t1, "tilt", c.hold_steps, observe_last=False)  # one round: observe at its end
                t = t1
            if steps:
                self._goal = t
                return Round("motion", tuple(steps), rationale=f"pour through the known range: flow from "
                             f"{math.degrees(k_on):.0f} deg (knowledge pour.tilt_rad), empty by "
                             f"{math.degrees(k_empty):.0f} deg (pour.empty_tilt_rad); hold at each stage",
                             expected_observation="the source empties into the target")
        if self.known_mode:
            self._fallback = True  # the known range did not empty the source: probe on
        t1 = min(limit, self.tilt + c.probe_step_rad)
        steps = self._tilt_steps(self.tilt, t1, "tilt", c.hold_steps)
        self._goal = t1
        why = "probe the flow onset" if not self.flow_seen else "the water runs: tilt further to empty the source"
        return Round("motion", tuple(steps), rationale=f"{why}: tilt to {math.degrees(t1):.0f} deg and hold",
                     expected_observation="the water count in the source drops" if self.flow_seen
                     else "no water yet, or the first water leaves the source")

    # 6. check
    def _phase_check(self, fb, objs):
        """A still motion round with the "poured" milestone: the last water
        lands, and the harness calls its verifier (milestones are verified
        after executed motions, not after observations)."""
        self.phase = "untilt"
        st = self._step("pour_hold", self.last_p, self.last_R, effect="hold over the target while the last water lands")
        return Round("motion", (st,), milestone="poured", rationale="the source is empty or the bottle is at its "
                     "largest tilt: hold, then count the water in the target",
                     expected_observation="at least half of the water in the target")

    # 7. untilt, place, release, retreat
    def _phase_untilt(self, fb, objs):
        c = self.config
        src = self._sensed(fb, "water_in_source", None)
        held = self._sensed(fb, "held", True)
        limit = min(c.max_tilt_rad, self.reach_rad)
        tgt, n = self._sensed(fb, "water_in_target", None), self.n_water or 0
        short = fb.verdict == "NEEDS_WORK" or (fb.verdict is None and tgt is not None and tgt < 0.5 * n)
        if short and src and held and self.tilt < limit - 1e-9:
            self.phase = "tilt"
            return self._phase_tilt(dataclasses.replace(fb, verdict=None), objs)
        self.pour_result = {"in_target": self._sensed(fb, "water_in_target"), "in_source": src,
                            "verdict": fb.verdict}
        if held is False:
            return GiveUp("the bottle was dropped while pouring", "the bottle is no longer in the gripper")
        self._update_hold(objs)
        P = self.pour_plan["P"]
        R_t = self._R_tilt(self.tilt)
        high = P + np.array([0.0, 0.0, c.travel_height_m])
        steps = [self._step("untilt", self._cmd_for_spout(R_t, high), R_t, speed=c.lift_speed_m_s,
                            effect="spout raised above the target's rim")]
        R0 = self.pour_plan["R0"]
        steps.append(self._step("untilt", self._cmd_for_bottle(R0, self._place_spot(objs) + np.array(
            [0.0, 0.0, c.lift_m])), R0, speed=c.fast_speed_m_s, effect="bottle upright above a free spot"))
        self._plan.append((0.0, self.last_p.copy(), self.last_R.copy()))
        self.phase = "place"
        return Round("motion", tuple(steps), rationale="turn the bottle upright away from the target",
                     expected_observation="upright bottle above the target")

    def _place_spot(self, objs) -> np.ndarray:
        """A free table spot (3,): beside the target, behind the spout, where
        the bottle already is after pouring."""
        c_t = np.array(objs["bottle_dst"]["inner"]["p"], float)
        return np.array([c_t[0], c_t[1], 0.0]) - self.config.place_distance_m * self.pour_plan["d"]

    def _phase_place(self, fb, objs):
        c = self.config
        if not self.prev_ok:
            return GiveUp(f"untilt failed: {fb.execution}", "the bottle could not be turned upright")
        self._update_hold(objs)
        R = self.last_R
        down = self._cmd_for_bottle(R, self._place_spot(objs) + np.array([0.0, 0.0, c.place_clearance_m]))
        steps = [self._step("place", down, R, speed=c.lift_speed_m_s, effect="bottle base just above the table")]
        self.phase = "release"
        return Round("motion", tuple(steps), rationale="lower the bottle onto the free spot",
                     expected_observation="bottle upright on the table")

    def _phase_release(self, fb, objs):
        if not self.prev_ok and "track" not in (fb.execution or ""):  # touching the table early is fine
            return GiveUp(f"place failed: {fb.execution}", "the bottle could not be lowered to the table")
        self.phase = "retreat"
        st = self._step("release", self.last_p, self.last_R, grip=self._body.stroke_open_m,
                        effect="fingers open, bottle stands")
        return Round("motion", (st,), milestone="release", rationale="open the gripper",
                     expected_observation="the bottle stands on the table, not held")

    def _phase_retreat(self, fb, objs):
        c = self.config
        self.phase = "look"
        up = self.last_p + np.array([0.0, 0.0, c.approach_clearance_m + c.grasp_below_rim_m])
        st = self._step("retreat", up, self.last_R, speed=c.fast_speed_m_s, effect="gripper clear of the bottle")
        return Round("motion", (st,), rationale="move the open gripper up and away",
                     expected_observation="gripper clear above the bottle")

    def _phase_look(self, fb, objs):
        """Put the wrist camera above the target's mouth, looking down, and
        observe: while pouring the source bottle hides the mouth, and from
        beside the put-down bottle the target is out of the wrist view, so
        the water in the target is counted from here (``water_in_target``
        of the next observation; the completion review reads the same one)."""
        c = self.config
        self.phase = "done"
        self._looked = True
        R = self._body.grip_R(self.grasp_yaw or 0.0)  # tool axis (and the camera's view) down
        mouth = np.array(objs["bottle_dst"]["inner"]["p"], float)
        mouth[2] += float(objs["bottle_dst"]["inner"]["half_size"][2])  # the target's rim
        cam = mouth + np.array([0.0, 0.0, c.look_height_m])
        flange = cam - R @ np.asarray(self._body.p_flange_cam, float)
        tip = self._body.tip_base(R, flange, self._body.stroke_open_m)
        st = self._step("look", tip, R, speed=c.fast_speed_m_s, observe=True,
                        effect="wrist camera above the target's mouth, looking in")
        return Round("motion", (st,), rationale="look into the target bottle from above and count the water",
                     expected_observation="the water in the target seen from above")

    def _phase_done(self, fb, objs):
        n = self.n_water or 0
        if self._claimed_done and fb.verdict in ("NEEDS_WORK", "BLOCKED"):  # the completion review disagrees
            tgt = self._sensed(fb, "water_in_target", None)
            return GiveUp(f"the completion review does not see the water in the target (seen {tgt}/{n})",
                          "the pour is over (the bottle is put back); pouring again is not possible")
        tgt = self._sensed(fb, "water_in_target", (getattr(self, "pour_result", None) or {}).get("in_target"))
        spilled = self._sensed(fb, "water_spilled", None)
        if tgt is not None and n and tgt < 0.5 * n:
            return GiveUp(f"only {tgt}/{n} of the water reached the target ({spilled} spilled)",
                          "the spilled water cannot be recovered")
        self._claimed_done = True
        return Done(f"poured: {tgt}/{n} of the water in the target, {spilled} spilled; bottle put back")
