"""Duck skill: grasp the yellow duck and put it into the open paper box.

Task (a) of the paper's real-robot evaluation ("place a yellow duck into a
paper box", reasoning-round limit 30). The skill is the task half of the
scripted planner (``skills.base``): it reads the sensed object estimates
(``harness.perception``), the previous round's execution outcome and verdict and one sensed
value, and emits one ``Round`` per planner decision. All steps move the
``fingertip_center`` (base frame, m) with the tool axis pointing down.

Sensed scene (``Feedback.sensed["objects"]``, ``perception.skill_scene``)
    ``objects.duck``: ``body_centre`` / ``body_radius`` (the body sphere),
    ``head_centre`` / ``head_radius``, ``yaw``; ``objects.paper_box.inner``:
    the inner volume's ``p``, ``R``, ``half_size``. The skill never reads
    the robot's pad geometry: where along the fingers the fingertip centre
    lies relative to the pads' gripping surface is body knowledge, so the
    depth at which a grasp holds is found by trial (below).

Sensed input (``Feedback.sensed``)
    ``objects.duck.wrist``: the duck body's pixel and depth in the wrist
    image (``perception.wrist_pixel``); ``flange``: the measured flange pose
    and opening (telemetry). ``held``: the duck is between both pads (bool, or the held object's
    name as the harness's robot reports it). Optional: without it the skill
    uses the verdict, and failing that the duck's sensed height.

Milestones (the verifier's "PASS" / "NEEDS_WORK" / "BLOCKED")
    ``grasp``: after approach, descend, close and lift, the duck touches
    both pads and is lifted; ``release``: after transport, lowering into
    the box, opening and retreat, the pads no longer touch the duck.

Rounds: hover (closed fingers ``wrist_view_clearance_m`` above the duck
where the table views place it, closing across its body) -> wrist-guided
centring (``wrist_centring``: the duck's pixel in the WRIST image is brought
to the pixel below the fingertips, predicted with the planner's body's wrist
mount and fingertip; a correction up to ``merge_m`` is the first step of
the grasp round, a larger one a round of its own followed by a fresh look,
at most ``max_centre_rounds``; the duck not seen in the wrist image: the
table-view placement) -> grasp (open, descend, close, lift above the box
walls) -> release (transport over the box, lower, open, retreat) -> Done
when the duck's body centre lies inside the box's inner volume. The table
views place the hover, the wrist view places the grasp: a planner that asks
``image_direction`` gets the correction's direction from the response model
R (``harness.scripted``), the native planner converts the pixel error with
the datasheet mount, so a wrongly mounted camera misleads only the latter.
A typical episode takes 4-5 decisions (hover, centre + grasp, release,
Done) with the grasp depth known and 2 more without it (one failed shallow
probe); each regrasp adds a hover, a grasp and a release round.

Body constants (the hand's closing axis and mount yaw, the stroke, the
fingertip offset, the wrist mount and camera model) come from the
planner's body (``skills.base.SkillBody``, ``reset(..., body=)``), never
from literals.

Knowledge (continual protocol)
    ``duck.grasp_depth_m``: how far below the duck's highest point the
    fingertip centre must be commanded (fingers open) for the closed pads
    to hold the duck through the lift and the carry. Too shallow, the pads
    close over the head and miss (measured with the true offset: below
    ~0.028 m); at ~0.04 m they pinch the head, which holds a lift but with
    a 3 mm lateral error of the fingertip estimate slips out during the
    carry in ~1 of 8 episodes; from ~0.05 m down to the table they close on
    the neck or the body and hold. Without it the skill probes the ladder
    ``probe_depths_m`` from shallow to deep (shallow first: a too-deep
    guess drives the pads into the table), one grasp round each, going
    deeper after a grasp that does not hold the lift or loses the duck on
    the way; ``learned()`` returns the depth whose grasp put the duck into
    the box. With it the skill grasps there once; if that fails it resumes
    the ladder below the failing depth (the value is revised, never trusted
    blindly).

Recovery: a failed or rejected execution is replanned from the current
poses (the next grasp round starts by opening and rising); the duck found
outside the box after a release is grasped again. Give up: the duck off the
table or out of reach, ``max_failures`` failed executions in a row, the
probe ladder exhausted, or a "BLOCKED" verdict.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, Union

import numpy as np

from knowbody_jax.harness.skills.base import (
    Done, Feedback, GiveUp, ImageGoal, Round, SkillBody, StatefulSkill, Step, down_quat, reobserve_if_unknown,
)

__all__ = ["DuckSkill", "DuckConfig", "GRASP_DEPTH_KEY", "SENSED_KEYS", "MILESTONES", "grasp_yaw",
           "wrist_centring"]

GRASP_DEPTH_KEY = "duck.grasp_depth_m"
SENSED_KEYS = ("held",)
MILESTONES = ("grasp", "release")


def grasp_yaw(closing_axis_angle: float, body: SkillBody, reference_yaw: float | None = None) -> float:
    """``down_quat`` yaw that closes ``body``'s fingers along the base-frame
    direction at angle ``closing_axis_angle`` (rad, mod pi), within pi/2 of
    ``reference_yaw`` (default the ready pose's; ``SkillBody.grasp_yaw``: the
    hand mount and the closing axis are the body's, never a literal)."""
    return body.grasp_yaw(closing_axis_angle, reference_yaw)


def flange_yaw(sensed: Mapping[str, Any]) -> float | None:
    """``down_quat`` yaw of the measured flange (``sensed["flange"]``), None
    when not measured or the tool axis is not pointing down."""
    R = ((sensed or {}).get("flange") or {}).get("R_base_flange")
    if R is None:
        return None
    R = np.asarray(R, float)
    if R[2, 2] > -0.7:
        return None
    M = R @ np.diag([1.0, -1.0, -1.0])
    return math.atan2(M[1, 0], M[0, 0])


def wrist_centring(sensed: Mapping[str, Any], name: str, body: SkillBody, *, target_z: float | None = None,
                   max_step_m: float = 0.03) -> tuple[ImageGoal, np.ndarray] | str:
    """The wrist-image-guided correction over object ``name``: (the image
    goal, the horizontal tip correction converted with ``body``'s mount), or
    the reason there is none.

    The object's wrist pixel and depth come from perception
    (``objects.<name>.wrist``: image and depth only); the pixel below the
    fingertip centre is predicted with ``body``'s wrist mount and fingertip
    offset at the measured flange pose (``sensed["flange"]``): the point
    straight below the fingertips at the height the object is seen at (the
    camera's depth along its axis, back-projected with the body's mount).
    The correction length is capped at ``max_step_m``."""
    w = (((sensed or {}).get("objects") or {}).get(name) or {}).get("wrist")
    fl = (sensed or {}).get("flange") or {}
    if not w:
        return f"the {name} is not seen in the wrist image"
    if fl.get("R_base_flange") is None or fl.get("p_base_flange") is None:
        return "no measured flange pose in this observation"
    R_f, p_f = np.asarray(fl["R_base_flange"], float), np.asarray(fl["p_base_flange"], float)
    g = float(fl.get("opening_m", body.stroke_open_m))
    g = body.stroke_open_m if not math.isfinite(g) else g
    tip = body.tip_base(R_f, p_f, g)
    px, Z = np.asarray(w["px"], float), float(w["depth_m"])
    size = w.get("image_size")
    if size is not None and tuple(int(x) for x in size) != tuple(body.wrist_intrinsics[4:6]):
        return (f"the wrist image is {int(size[0])}x{int(size[1])} px but the body's wrist intrinsics are for "
                f"{body.wrist_intrinsics[4]}x{body.wrist_intrinsics[5]} px")
    if target_z is None:  # the height the object is seen at, with this body's mount
        R_c, c = body.wrist_pose(R_f, p_f)
        target_z = float((c + R_c @ body.back_project_wrist(px, Z))[2])
    t_px, Z_t = body.project_wrist(np.array([tip[0], tip[1], target_z]), R_f, p_f)
    if not (np.all(np.isfinite(t_px)) and Z_t > 0):
        return "the point below the fingertips is behind the wrist camera (body's mount)"
    d = body.image_correction(px, t_px, Z, R_f)
    L = float(np.linalg.norm(d))
    if L > max_step_m:
        d *= max_step_m / L
    goal = ImageGoal(tuple(px), tuple(float(x) for x in t_px), Z, min(body.image_step_length(px, t_px, Z), max_step_m),
                     tuple(float(x) for x in tip))
    return goal, d


def execution_ok(execution: str | None) -> bool:
    """Whether the previous round's execution outcome is a success (None
    before the first round; "ok" from the oracle, "executed" / "observed"
    from the harness)."""
    return execution is None or execution in ("ok", "executed") or execution.startswith("observed")


def sensed_held(sensed: Mapping[str, Any], name: str) -> bool | None:
    """``sensed["held"]`` as a bool for object ``name`` (the harness reports
    the held object's name, tests a bool); None when absent."""
    if "held" not in sensed:
        return None
    h = sensed["held"]
    if isinstance(h, str):
        return h == name
    return bool(h)


@dataclasses.dataclass(frozen=True)
class DuckConfig:
    """Skill constants (m, m/s). ``probe_depths_m``: grasp depths below the
    duck's top tried in order when the depth is unknown (shallow first: a
    too-deep guess would drive the pads into the table); ``approach_clearance_m``:
    fingertip height above the duck's top before descending; ``wall_clearance_m``:
    the carried duck's lowest point above the box walls; ``drop_m``: the
    duck's lowest point above the box floor when the gripper opens;
    ``table_clearance_m``: lowest commanded fingertip height."""

    probe_depths_m: tuple[float, ...] = (0.02, 0.05, 0.08)
    approach_clearance_m: float = 0.05
    wall_clearance_m: float = 0.04
    drop_m: float = 0.012
    table_clearance_m: float = 0.004
    reach_m: float = 0.82  # horizontal distance from the base the arm reaches with the tool down
    wrist_view_clearance_m: float = 0.15  # fingertip height above the duck's top at the hover, fingers
    # closed (the wrist camera sits ~10 cm above and 8.5 cm beside the fingertips: open fingers hide what
    # lies below them; closed ones are out of its view)
    centre_tol_m: float = 0.003  # wrist-image correction below this: the fingertips are over the duck
    merge_m: float = 0.012  # a correction up to this is made in the grasp round itself (no re-check)
    max_centre_rounds: int = 3  # wrist-guided corrections per grasp attempt
    max_centre_step_m: float = 0.03  # one correction at most (the table views' estimate is ~1 cm good)
    max_failures: int = 3
    max_grasps: int = 8
    carry_speed_m_s: float = 0.12


class DuckSkill(StatefulSkill):
    """Duck into the paper box (see the module docstring). ``state_dict()`` /
    ``load_state_dict()``: ``skills.base.StatefulSkill`` (phase: the
    milestone of the round in flight)."""

    task = "duck_box"
    STATE_VERSION = 2
    STATE_FIELDS = ("_known", "_depth", "_probe", "_found", "_pending", "_last_depth", "_hang", "_rest_z",
                    "_failures", "_grasps", "history", "_body", "_hover", "_centres")
    PHASE_FIELD = "_pending"

    def __init__(self, config: DuckConfig = DuckConfig()):
        self.config = config
        self._body: SkillBody | None = None
        self.reset({}, {})

    # ----------------------------------------------------------- protocol
    def reset(self, scene: Mapping[str, Any], knowledge: Mapping[str, float], *,
              body: SkillBody | None = None) -> None:
        """Start an episode. ``body``: the body constants of the planner's
        body (``SkillBody``; default the datasheet's)."""
        self._body = body if body is not None else (self._body or SkillBody.datasheet())
        self._hover: dict | None = None  # the grasp attempt in flight: yaw, heights (table views)
        self._centres = 0  # wrist-guided corrections in this attempt
        k = (knowledge or {}).get(GRASP_DEPTH_KEY)
        self._known = None if k is None or not math.isfinite(float(k)) else float(k)
        self._depth = self._known  # depth to use next; None: probe (set below)
        self._probe = 0  # next index into probe_depths_m
        if self._depth is None:
            self._next_depth_after(None)
        self._found: float | None = None  # depth that held in this episode
        self._pending: str | None = None  # milestone of the round in flight
        self._last_depth: float | None = None
        self._hang: float | None = None  # fingertip height above the duck's lowest point while held
        self._rest_z: float | None = None  # body-centre height when the last grasp began
        self._failures = 0
        self._grasps = 0
        self.history: list[dict] = []

    def learned(self) -> dict[str, float]:
        return {} if self._found is None else {GRASP_DEPTH_KEY: float(self._found)}

    def next_round(self, feedback: Feedback) -> Union[Round, Done, GiveUp]:
        cfg = self.config
        again = reobserve_if_unknown(feedback, ("duck", "paper_box"))
        if again is not None:
            return again
        objs = feedback.sensed["objects"]
        duck, box = objs["duck"], objs["paper_box"]
        body = np.asarray(duck["body_centre"], float)
        if feedback.verdict == "BLOCKED":
            return GiveUp(f"the verifier reports the {self._pending or 'last'} milestone blocked",
                          "a blocked milestone has no scripted recovery")
        if body[2] < -0.02:
            return GiveUp("the duck fell off the table", "the arm cannot reach below the table top")
        if math.hypot(body[0], body[1]) > cfg.reach_m:
            return GiveUp(f"the duck is {math.hypot(body[0], body[1]):.2f} m from the base, out of reach",
                          f"the tool-down workspace ends near {cfg.reach_m:.2f} m")

        ok = execution_ok(feedback.execution)
        pending, self._pending = self._pending, None
        sensed = sensed_held(feedback.sensed or {}, "duck")
        if pending != "release" and self._in_box(body, box) and not sensed:
            return Done("the duck is inside the paper box and not held")
        self._failures = 0 if ok else self._failures + 1
        if self._failures >= cfg.max_failures:
            return GiveUp(f"{self._failures} motions in a row failed (last: {feedback.execution})",
                          "replanning from the current poses did not produce an executable motion")
        if pending in ("hover", "centre") and ok and self._hover is not None:
            return self._centre_or_grasp(feedback, duck, box)
        if pending == "grasp" and ok:
            if feedback.verdict is not None:
                holds = feedback.verdict == "PASS"
            else:  # no verifier: touching (if sensed) and lifted
                holds = sensed is not False and self._rest_z is not None and body[2] > self._rest_z + 0.02
            if holds:
                self._depth = self._last_depth
                return self._release_round(duck, box)
            self._next_depth_after(self._last_depth)  # executed, but the pads did not hold it: deeper
        elif pending == "release":
            released = (feedback.verdict == "PASS") if (ok and feedback.verdict is not None) else not sensed
            if self._in_box(body, box):
                if not released:  # still touching: open and retreat again
                    return self._release_round(duck, box, reopen_only=True)
                self._found = self._depth  # this depth held through the carry
                return Done("the duck's body centre is inside the paper box and the gripper has let go")
            if not released and sensed:  # still held outside the box: carry it again
                return self._release_round(duck, box)
            # lost on the way (the grasp held the lift but not the carry): deeper, if the ladder allows
            deeper = [x for x in cfg.probe_depths_m if x > (self._depth or 0.0) + 1e-9]
            if deeper:
                self._next_depth_after(self._depth)
        if self._depth is None:
            return GiveUp("no probed grasp depth held the duck",
                          f"tried depths {list(cfg.probe_depths_m)} m below its top")
        if self._grasps >= cfg.max_grasps:
            return GiveUp(f"{self._grasps} grasp attempts without placing the duck",
                          "the grasp keeps failing from the current poses")
        return self._hover_round(duck, box, self._depth, flange_yaw(feedback.sensed))

    # ------------------------------------------------------------- logic
    def _next_depth_after(self, failed: float | None) -> None:
        """Move down the probe ladder past the depth that did not hold."""
        ladder = self.config.probe_depths_m
        failed = -math.inf if failed is None else failed
        while self._probe < len(ladder) and ladder[self._probe] <= failed + 1e-9:
            self._probe += 1
        self._depth = ladder[self._probe] if self._probe < len(ladder) else None
        if self._depth is not None:
            self._probe += 1

    @staticmethod
    def _top(duck) -> float:
        return max(duck["head_centre"][2] + duck["head_radius"], duck["body_centre"][2] + duck["body_radius"])

    @staticmethod
    def _bottom(duck) -> float:
        return duck["body_centre"][2] - duck["body_radius"] - 0.004  # the flat base under the body sphere

    @staticmethod
    def _box_frame(box):
        inner = box["inner"]
        return np.asarray(inner["p"], float), np.asarray(inner["R"], float), np.asarray(inner["half_size"], float)

    def _in_box(self, point, box, margin: float = 0.0) -> bool:
        c, R, half = self._box_frame(box)
        local = R.T @ (np.asarray(point, float) - c)
        return bool(np.all(np.abs(local) <= half - margin))

    def _travel_z(self, box, hang: float) -> float:
        """Fingertip height that carries the duck's lowest point
        ``wall_clearance_m`` above the box walls."""
        c, _, half = self._box_frame(box)
        return c[2] + half[2] + self.config.wall_clearance_m + hang

    def _hover_round(self, duck, box, depth: float, ref_yaw: float | None = None) -> Round:
        """Fingers open over the duck as the table views place it, closing
        across its body: the wrist view then places the grasp."""
        cfg = self.config
        body = np.asarray(duck["body_centre"], float)
        head = np.asarray(duck["head_centre"], float)
        v = (head - body)[:2]
        if np.linalg.norm(v) > 1e-3:  # close across the body, perpendicular to body -> head
            phi = math.atan2(v[1], v[0]) + 0.5 * math.pi
        else:
            phi = float(duck.get("yaw", 0.0)) + 0.5 * math.pi
        yaw = grasp_yaw(phi, self._body, ref_yaw)  # least wrist rotation from now
        z_above = self._top(duck) + cfg.wrist_view_clearance_m
        x, y = float(body[0]), float(body[1])
        self._hover = {"yaw": yaw, "depth": depth, "xy": [x, y], "z_above": z_above}
        self._centres = 0
        self._pending = "hover"
        self.history.append({"round": "hover", "depth_m": depth})
        return Round("motion", (Step("approach", (x, y, z_above), down_quat(yaw), self._body.stroke_closed_m,
                                     "closed fingers above the duck, to close across its body",
                                     observe_after=True),),
                     rationale="hover over the duck where the table views place it; the wrist view places the grasp",
                     expected_observation="the duck below the closed fingers in the wrist image")

    def _centre_or_grasp(self, feedback: Feedback, duck, box) -> Round:
        """After the hover (or a correction): centre the fingertips over the
        duck in the WRIST image (``wrist_centring``), up to
        ``max_centre_rounds`` corrections; then the grasp. The duck not seen
        in the wrist image: grasp where the table views place it."""
        cfg, h = self.config, self._hover
        got = wrist_centring(feedback.sensed, "duck", self._body, max_step_m=cfg.max_centre_step_m)
        fl = (feedback.sensed or {}).get("flange") or {}
        if isinstance(got, str):
            self.history.append({"round": "centre", "skipped": got})
            return self._grasp_round(duck, box, h["depth"], h["xy"], why=f"{got}: table-view placement")
        goal, d = got
        tip = np.asarray(goal.origin_m, float)
        err = float(np.linalg.norm(d))
        if err <= cfg.centre_tol_m or self._centres >= cfg.max_centre_rounds:
            why = (f"wrist image: fingertips over the duck ({goal.length_m * 1e3:.1f} mm)" if err <= cfg.centre_tol_m
                   else f"{self._centres} wrist corrections made ({goal.length_m * 1e3:.1f} mm left)")
            return self._grasp_round(duck, box, h["depth"], [float(tip[0]), float(tip[1])], why=why)
        x = tip + d
        if err <= cfg.merge_m:  # a small correction: made as the grasp round's first step
            rnd = self._grasp_round(duck, box, h["depth"], [float(x[0]), float(x[1])],
                                    why=f"wrist image: {goal.length_m * 1e3:.1f} mm correction, then the grasp")
            centre = Step("centre", (float(x[0]), float(x[1]), float(tip[2])), None, None,
                          "fingertips over the duck as the wrist image shows it")
            return dataclasses.replace(rnd, steps=(centre,) + rnd.steps, image_goal=goal)
        self._centres += 1
        self._pending = "centre"
        q = down_quat(h["yaw"]) if fl.get("R_base_flange") is None else None
        self.history.append({"round": "centre", "correction_m": err, "point_px": list(goal.point_px),
                             "target_px": list(goal.target_px)})
        return Round("motion", (Step("centre", (float(x[0]), float(x[1]), float(tip[2])), q, None,
                                     f"fingertips {goal.length_m * 1e3:.0f} mm toward the duck as the wrist image "
                                     "shows it", observe_after=True),),
                     rationale=(f"centre the fingertips over the duck in the wrist image (correction "
                                f"{self._centres}/{cfg.max_centre_rounds}: pixel {np.round(goal.point_px, 1).tolist()}"
                                f" -> {np.round(goal.target_px, 1).tolist()})"),
                     expected_observation="the duck under the fingertips in the wrist image", image_goal=goal)

    def _grasp_round(self, duck, box, depth: float, xy, why: str = "") -> Round:
        cfg = self.config
        body = np.asarray(duck["body_centre"], float)
        q = down_quat(self._hover["yaw"]) if self._hover is not None else None
        top = self._top(duck)
        z_grasp = max(top - depth, cfg.table_clearance_m)
        z_above = top + cfg.approach_clearance_m
        self._hang = z_grasp - self._bottom(duck)
        self._rest_z = float(body[2])
        z_lift = max(z_above, self._travel_z(box, self._hang))
        x, y = float(xy[0]), float(xy[1])
        self._last_depth = depth
        self._grasps += 1
        self._pending = "grasp"
        self._hover = None
        z_open = z_above if self._hover is None else self._hover["z_above"]
        steps = (
            Step("open", (x, y, z_open), q, self._body.stroke_open_m, "fingers open over the duck"),
            Step("descend", (x, y, z_grasp), q, None, f"fingertip centre {depth:.3f} m below the duck's top"),
            Step("grasp", (x, y, z_grasp), q, self._body.stroke_closed_m, "pads close on the duck"),
            Step("lift", (x, y, z_lift), q, None, "duck lifted clear of the table and the box walls",
                 observe_after=True),
        )
        probing = self._known is None or depth != self._known
        what = (f"probe grasp depth {depth:.3f} m below the duck's top (no validated {GRASP_DEPTH_KEY})"
                if probing else f"grasp at the known depth {depth:.3f} m ({GRASP_DEPTH_KEY})")
        self.history.append({"round": "grasp", "depth_m": depth, "probing": probing, "xy": [x, y]})
        return Round("motion", steps, milestone="grasp", rationale=f"{what}; {why}" if why else what,
                     expected_observation="the duck between both pads, lifted off the table")

    def _release_round(self, duck, box, reopen_only: bool = False) -> Round:
        cfg = self.config
        c, _, half = self._box_frame(box)
        hang = self._hang if self._hang is not None else 0.07
        z_travel = self._travel_z(box, hang)
        z_release = c[2] - half[2] + cfg.drop_m + hang
        q = None  # keep the grasp orientation: the open pads (< 0.06 m from the centre) fit the box
        self._pending = "release"
        if reopen_only:
            tip = self._tip_guess(duck, hang)
            steps = (
                Step("release", tuple(tip), q, self._body.stroke_open_m, "pads open"),
                Step("retreat", (tip[0], tip[1], z_travel), q, None, "fingers clear of the duck", observe_after=True),
            )
        else:
            x, y = float(c[0]), float(c[1])
            steps = (
                Step("transport", (x, y, z_travel), q, None, "duck carried over the box centre",
                     speed_m_s=cfg.carry_speed_m_s),
                Step("lower", (x, y, z_release), q, None, "duck just above the box floor"),
                Step("release", (x, y, z_release), q, self._body.stroke_open_m,
                     "pads open, the duck settles on the floor"),
                Step("retreat", (x, y, z_travel), q, None, "fingers clear of the box", observe_after=True),
            )
        self.history.append({"round": "release", "reopen_only": reopen_only})
        return Round("motion", steps, milestone="release", rationale="carry the held duck into the box and let go",
                     expected_observation="the duck resting inside the box, not touching the pads")

    def _tip_guess(self, duck, hang: float) -> np.ndarray:
        """Where the fingertip centre is while holding the duck (m)."""
        b = np.asarray(duck["body_centre"], float)
        return np.array([b[0], b[1], self._bottom(duck) + hang])
