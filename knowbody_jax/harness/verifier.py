"""The verifier: a separate context that judges milestones, scoped.

Paper: section "Body-Conditioned Interaction" and the online loop
(alg:online): after a milestone the harness asks a verifier, in a context
separate from the planner's, for a scoped verdict PASS / NEEDS_WORK /
BLOCKED; completion is checked by the verifier after a ``done`` decision.

``verify(event, *, scope=None) -> Verification`` is the whole interface:
the verifier is given the event and the scope only - never the planner's
text, rationale or expected observation - so its verdict cannot be talked
into agreeing. ``ScriptedVerifier`` decides from the simulator state of a
``MujocoRobot`` (privileged ground truth, labelled so in every verdict's
details). A VLM verifier sits behind the same ``verify`` signature: it would
take fresh views from the robot (``robot.observe``), the event and the scope
(and the task contract's success criteria), ask its own model in its own
context, and return the same ``Verification``.

Events
------
``"grasp"``      the scoped object (default: the task's manipulated object,
                 ``robot.MANIPULATED_OBJECT``) is between the pads and
                 touched by both -> PASS; otherwise NEEDS_WORK with what is
                 missing (e.g. the gripper closed on nothing). Whether it is
                 lifted off its support (no contact with anything but the
                 robot, at least ``lift_min_m`` above its initial height) is
                 in the details; with ``grasp_requires_lift=True`` it is
                 required too. (The task skills close the gripper and lift
                 in separate rounds for the marker and the bottle - milestones
                 ``grasp`` then ``lift`` - and in one round for the duck.)
``"release"``    nothing holds the object (neither pad touches it) and it is
                 at rest (speed < ``tasks.REST_SPEED``) -> PASS.
``"milestone:<name>"``  ``grasp``; ``lift`` (held and lifted off its
                 support); ``release`` / ``place``; ``contact`` (marker_write:
                 new ink since the previous ink check; other tasks: the robot
                 touches the object; a dot - one new point - is contact);
                 ``stroke`` / ``ink`` (``min_new_ink`` new points since the
                 previous ink check); ``write`` (the trace reads as the target
                 digit, ``tasks.digit_score``); ``poured`` / ``pour`` (at
                 least the task's success fraction of the water in the
                 target); ``completion`` / ``success``; any other name is
                 NEEDS_WORK with ``details["checked"] = False``.
``"stagnation"`` PASS when the task's progress measure (distance of the
                 object to its goal, ink points, water in the target)
                 improved by at least its threshold since the previous
                 stagnation check (or the start), else NEEDS_WORK.
``"completion"`` ``Task.success`` -> PASS, else NEEDS_WORK (or BLOCKED).

Every event but a successful completion returns BLOCKED when the object is
off the table (below its top by ``off_table_m`` or outside its extent) or
out of the arm's reach (horizontal distance from the base above
``reach_m``): no admissible motion can recover it.

``scope``: None (the event's default), or a string; a scope that names a
body of the scene selects the object judged (e.g. ``"duck"``). The scope
is echoed in the verdict.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from typing import Any

import numpy as np

from knowbody_jax.wire import jsonable
from knowbody_jax.sim import tasks as T

__all__ = ["Verdict", "Verification", "ScriptedVerifier", "EVENTS"]

EVENTS = ("grasp", "release", "milestone:<name>", "stagnation", "completion")
# the scene table (sim_assets/scene.xml: box 0.65 x 0.7 x 0.02 half sizes at x = 0.45, top z = 0)
TABLE_X = (-0.20, 1.10)
TABLE_Y = (-0.70, 0.70)
#: FR3 reach (m): the flange reaches ~0.855 m from joint 2; with the gripper
#: pointing down an object farther than this (horizontally) is out of reach.
REACH_M = 0.80


class Verdict(str, enum.Enum):
    PASS = "PASS"
    NEEDS_WORK = "NEEDS_WORK"
    BLOCKED = "BLOCKED"

    def __str__(self) -> str:
        return self.value


@dataclasses.dataclass(frozen=True)
class Verification:
    """A scoped verdict: ``verdict``, ``scope`` (what was judged), ``reason``
    (words), ``details`` (the checked quantities; ``privileged`` says
    whether they came from simulator ground truth)."""

    verdict: Verdict
    scope: str
    reason: str
    details: dict = dataclasses.field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return self.verdict == Verdict.PASS

    def to_json(self) -> dict:
        return {"verdict": self.verdict.value, "scope": self.scope, "reason": self.reason,
                "details": jsonable(self.details)}


class ScriptedVerifier:
    """Milestone checks from the simulator state of ``robot`` (a
    ``harness.robot.MujocoRobot``); see the module docstring.

    ``lift_min_m``: height gain of the object's body origin over its pose
    after the task's reset (``robot.info["initial_poses"]``) that counts as
    lifted;
    ``grasp_requires_lift``: the ``grasp`` event also requires the lift;
    ``min_new_ink``: ink points a ``stroke`` must add (marker; a ``contact``
    needs one);
    ``reach_m`` / ``off_table_m``: the BLOCKED thresholds; ``between_margin``:
    how far (fraction of the pad gap) the object's centre of mass may project
    outside the pad-to-pad segment and still be "between the pads".
    """

    name = "scripted"

    def __init__(self, robot, *, lift_min_m: float = 0.005, reach_m: float = REACH_M, off_table_m: float = 0.05,
                 between_margin: float = 0.25, grasp_requires_lift: bool = False, min_new_ink: int = 3):
        self.robot = robot
        self.grasp_requires_lift = bool(grasp_requires_lift)
        self.min_new_ink = int(min_new_ink)
        self._ink_ref = self._ink_count()
        self.lift_min_m = float(lift_min_m)
        self.reach_m = float(reach_m)
        self.off_table_m = float(off_table_m)
        self.between_margin = float(between_margin)
        # object heights after the task's reset (body origins), else at construction
        init = ((getattr(robot, "info", None) or {}).get("initial_poses") or {}).get("objects") or {}
        self._initial_z: dict[str, float] = {}
        self._contact_ref: dict[str, np.ndarray] = {}
        self.contact_move_m = 0.01
        for b in robot.task.objects:
            if not b.startswith("water"):
                p = (init.get(b) or {}).get("p")
                self._initial_z[b] = float(p[2]) if p is not None else float(self._origin(b)[2])
        self._progress_ref = self._progress()

    # -------------------------------------------------------------- resume
    STATE_VERSION = 1

    def state_dict(self) -> dict:
        """The references later checks compare against (ink at the last ink
        check, object positions at the last contact check, progress at the
        last stagnation check), JSON-able, for the episode checkpoint."""
        return {"verifier": type(self).__name__, "version": self.STATE_VERSION, "task": self.robot.task.name,
                "ink_ref": int(self._ink_ref),
                "contact_ref": {k: [float(x) for x in v] for k, v in self._contact_ref.items()},
                "progress_ref": [float(self._progress_ref[0]), float(self._progress_ref[1]),
                                 str(self._progress_ref[2])]}

    def load_state_dict(self, d) -> None:
        """Restore ``state_dict()``; a state of another verifier, version or
        task raises ``ValueError`` (nothing is changed then)."""
        want = {"verifier": type(self).__name__, "version": self.STATE_VERSION, "task": self.robot.task.name}
        bad = [f"{k} {d.get(k)!r} (expected {v!r})" for k, v in want.items() if d.get(k) != v]
        if bad:
            raise ValueError("verifier state does not fit: " + "; ".join(bad))
        ref = d["progress_ref"]
        self._ink_ref = int(d["ink_ref"])
        self._contact_ref = {str(k): np.asarray(v, float) for k, v in d["contact_ref"].items()}
        self._progress_ref = (float(ref[0]), float(ref[1]), str(ref[2]))

    # -------------------------------------------------------------- public
    def verify(self, event: str, *, scope: str | None = None) -> Verification:
        """Judge ``event`` (see ``EVENTS``) within ``scope``; never raises."""
        try:
            return self._verify(event, scope)
        except Exception as exc:  # a broken check is not a pass
            return Verification(Verdict.NEEDS_WORK, str(scope or event),
                                 f"verifier error: {type(exc).__name__}: {exc}"[:500],
                                 {"checked": False, "privileged": True})

    # ------------------------------------------------------------ helpers
    def _model(self):
        return self.robot.model, self.robot.data

    def _body_exists(self, name: str) -> bool:
        import mujoco

        m, _ = self._model()
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name) >= 0

    def _com(self, body: str) -> np.ndarray:
        import mujoco

        m, d = self._model()
        return d.xipos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)].copy()

    def _origin(self, body: str) -> np.ndarray:
        import mujoco

        m, d = self._model()
        return d.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)].copy()

    def _speed(self, body: str) -> float:
        m, d = self._model()
        try:
            return T.free_speed(m, d, body)
        except (ValueError, KeyError):
            return 0.0

    def _pads(self) -> tuple[np.ndarray, np.ndarray]:
        import mujoco

        m, d = self._model()
        return tuple(d.geom_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g)].copy() for g in T.PAD_GEOMS)

    def _object(self, scope: str | None) -> str | None:
        if isinstance(scope, str) and not scope.startswith("milestone") and self._body_exists(scope):
            return scope
        return self.robot.object

    def _blocked(self, obj: str | None) -> str | None:
        if obj is None:
            return None
        p = self._com(obj)
        if p[2] < -self.off_table_m or not (TABLE_X[0] <= p[0] <= TABLE_X[1] and TABLE_Y[0] <= p[1] <= TABLE_Y[1]):
            return f"the {obj} is off the table (at {np.round(p, 3).tolist()} m)"
        r = float(np.hypot(p[0], p[1]))
        if r > self.reach_m:
            return f"the {obj} is out of reach ({r:.3f} m from the base > {self.reach_m:.2f} m)"
        return None

    def _state(self, obj: str) -> dict:
        left, right = self.robot.touching_pads(obj)
        contacts = self.robot.object_contacts(obj)
        pl, pr = self._pads()
        com = self._com(obj)
        a = pr - pl
        t = float((com - pl) @ a / max(float(a @ a), 1e-12))
        z = float(self._origin(obj)[2])
        lift = z - self._initial_z.get(obj, z)
        return {"object": obj, "left_pad_touches": left, "right_pad_touches": right,
                "between_pads": bool(-self.between_margin <= t <= 1.0 + self.between_margin),
                "pad_axis_fraction": t, "contacts": contacts, "support_contacts": contacts["other"],
                "height_gain_m": lift, "com_base_m": com, "speed_m_s": self._speed(obj),
                "opening_m": self.robot.sensed()["opening_m"], "privileged": True}

    def _progress(self) -> tuple[float, float, str]:
        """(remaining (lower is better), threshold of a real improvement, unit)."""
        task = self.robot.task.name
        m, d = self._model()
        if task == "marker_write":
            ink = self.robot.ink
            return (-float(len(ink.points)) if ink is not None else 0.0), 5.0, "-ink points"
        if task == "pour":
            return -float(self.robot.sensed()["water_in_target"]), 1.0, "-water in target"
        goal_site = {"duck_box": "box_inner", "bread_basket": "basket_inner"}.get(task)
        obj = self.robot.object
        if goal_site is not None:
            local, _ = T.site_box_local(m, d, goal_site, self._com(obj)[None, :])
            return float(np.linalg.norm(local[0])), 0.01, "m to the container"
        if task == "push_apple":
            local, _ = T.geom_local(m, d, "paper_region", self._com(obj)[None, :])
            return float(np.linalg.norm(local[0, :2])), 0.01, "m to the paper"
        return 0.0, 1.0, "none"

    # --------------------------------------------------------------- events
    def _verify(self, event: str, scope: str | None) -> Verification:
        if not isinstance(event, str) or not event:
            return Verification(Verdict.NEEDS_WORK, str(scope), f"unknown event {event!r}", {"checked": False})
        obj = self._object(scope)
        label = scope if isinstance(scope, str) and scope else (f"{event}:{obj}" if obj else event)
        if event == "completion":
            return self._completion(label, obj)
        blocked = self._blocked(obj)
        if blocked:
            return Verification(Verdict.BLOCKED, label, blocked, {"object": obj, "privileged": True})
        if event.startswith("milestone:"):
            name = event.split(":", 1)[1].strip().lower()
            return self._milestone(name, label, obj)
        if event == "grasp":
            return self._grasp(label, obj)
        if event == "release":
            return self._release(label, obj)
        if event == "stagnation":
            return self._stagnation(label)
        return Verification(Verdict.NEEDS_WORK, label, f"unknown event {event!r}; events: {', '.join(EVENTS)}",
                            {"checked": False})

    def _ink_count(self) -> int:
        ink = getattr(self.robot, "ink", None)
        return 0 if ink is None else int(len(ink.points))

    def _grasp(self, label: str, obj: str | None, *, require_lift: bool | None = None) -> Verification:
        need_lift = self.grasp_requires_lift if require_lift is None else require_lift
        if obj is None:
            return Verification(Verdict.NEEDS_WORK, label, "no object to grasp in this task", {"checked": False})
        s = self._state(obj)
        lifted = not s["support_contacts"] and s["height_gain_m"] >= self.lift_min_m
        s["lifted"] = lifted
        if not (s["left_pad_touches"] or s["right_pad_touches"]):
            other = self.robot.held_object()
            why = (f"the pads hold the {other}, not the {obj}" if other else
                   f"the gripper closed on nothing: neither pad touches the {obj}")
            return Verification(Verdict.NEEDS_WORK, label, why, s)
        if not (s["left_pad_touches"] and s["right_pad_touches"]):
            side = "left" if s["left_pad_touches"] else "right"
            return Verification(Verdict.NEEDS_WORK, label, f"only the {side} pad touches the {obj}", s)
        if not s["between_pads"]:
            return Verification(Verdict.NEEDS_WORK, label, f"the {obj} is not between the pads", s)
        if lifted:
            return Verification(Verdict.PASS, label, f"the {obj} is held between both pads and lifted "
                                f"{s['height_gain_m'] * 1000:.0f} mm off its support", s)
        why = (f"the {obj} still rests on {', '.join(s['support_contacts'])}" if s["support_contacts"]
               else f"the {obj} is only {s['height_gain_m'] * 1000:.1f} mm above its start")
        if need_lift:
            return Verification(Verdict.NEEDS_WORK, label, f"held but not lifted: {why}", s)
        return Verification(Verdict.PASS, label, f"the {obj} is held between both pads (not lifted yet: {why})", s)

    def _new_ink(self, label: str, need: int) -> Verification:
        n = self._ink_count()
        new, self._ink_ref = n - self._ink_ref, n
        d = {"n_ink_points": n, "new_ink_points": new, "min_new_ink": need, "privileged": True}
        ok = new >= need
        return Verification(Verdict.PASS if ok else Verdict.NEEDS_WORK, label,
                            f"{new} new ink points since the last ink check ({n} in all)", d)

    def _release(self, label: str, obj: str | None) -> Verification:
        if obj is None:
            return Verification(Verdict.NEEDS_WORK, label, "no object in this task", {"checked": False})
        s = self._state(obj)
        if s["left_pad_touches"] or s["right_pad_touches"]:
            return Verification(Verdict.NEEDS_WORK, label, f"the {obj} still touches a pad", s)
        if s["speed_m_s"] >= T.REST_SPEED:
            return Verification(Verdict.NEEDS_WORK, label, f"the {obj} is still moving "
                                f"({s['speed_m_s']:.3f} m/s)", s)
        return Verification(Verdict.PASS, label, f"the {obj} is released and at rest", s)

    def _milestone(self, name: str, label: str, obj: str | None) -> Verification:
        task = self.robot.task.name
        if name in ("grasp", "grasped"):
            return self._grasp(label, obj)
        if name in ("lift", "lifted"):
            return self._grasp(label, obj, require_lift=True)
        if name in ("release", "released", "place", "placed"):
            return self._release(label, obj)
        if name in ("completion", "success", "done"):
            return self._completion(label, obj)
        if task == "marker_write" and name in ("contact", "stroke", "ink", "inked"):
            return self._new_ink(label, 1 if name == "contact" else self.min_new_ink)
        if task == "marker_write" and name in ("write", "written", "digit"):
            sensed = self.robot.sensed()
            self._ink_ref = int(sensed["ink_points"])
            d = {k: sensed[k] for k in ("ink_points", "ink_strokes", "ink_digit_score", "ink_digit_passed",
                                        "ink_digit_reason", "digit")} | {"privileged": True}
            ok = bool(sensed["ink_digit_passed"])
            return Verification(Verdict.PASS if ok else Verdict.NEEDS_WORK, label,
                                f"the trace {'reads' if ok else 'does not read'} as {sensed['digit']!r} "
                                f"(score {sensed['ink_digit_score']}, reason {sensed['ink_digit_reason']})", d)
        if task == "pour" and name in ("pour", "poured", "pouring"):
            sensed = self.robot.sensed()
            n, tot = sensed["water_in_target"], sensed["water_n"]
            need = getattr(self.robot.task, "success_fraction", 0.5)
            d = {k: v for k, v in sensed.items() if k.startswith("water")} | {"required_fraction": need,
                                                                             "privileged": True}
            ok = tot > 0 and n / tot >= need
            return Verification(Verdict.PASS if ok else Verdict.NEEDS_WORK, label,
                                f"{n} of {tot} water spheres in the target (need {need:.0%})", d)
        if name == "contact" and obj is not None:
            # contact happened: the robot touches the object now, or the object moved >= contact_move_m
            # since the previous contact check (a push leaves the apple behind the pusher)
            s = self._state(obj)
            touch = bool(s["contacts"]["pads"] or s["contacts"]["robot"])
            p_now = np.asarray(self._origin(obj), float)
            ref = self._contact_ref.get(obj)
            if ref is None:
                init = ((getattr(self.robot, "info", None) or {}).get("initial_poses") or {}).get("objects") or {}
                ref = np.asarray((init.get(obj) or {}).get("p", p_now), float)
            moved = float(np.linalg.norm(p_now[:2] - ref[:2]))
            self._contact_ref[obj] = p_now
            ok = touch or moved >= self.contact_move_m
            s = s | {"moved_since_last_check_m": moved, "contact_move_m": self.contact_move_m}
            why = (f"the robot touches the {obj}" if touch else f"the {obj} moved {moved * 1e3:.1f} mm since the "
                   f"last check" + ("" if ok else f" (< {self.contact_move_m * 1e3:.0f} mm) and is not touched"))
            return Verification(Verdict.PASS if ok else Verdict.NEEDS_WORK, label, why, s)
        return Verification(Verdict.NEEDS_WORK, label, f"no scripted check for milestone {name!r} in task {task!r}",
                            {"checked": False, "privileged": True})

    def _stagnation(self, label: str) -> Verification:
        ref = self._progress_ref
        now = self._progress()
        gain = ref[0] - now[0]
        d = {"progress_before": ref[0], "progress_now": now[0], "improvement": gain, "threshold": now[1],
             "unit": now[2], "privileged": True}
        self._progress_ref = now
        if gain >= now[1]:
            return Verification(Verdict.PASS, label, f"progress: improved by {gain:.4g} ({now[2]})", d)
        return Verification(Verdict.NEEDS_WORK, label, f"stagnating: improved by {gain:.4g} ({now[2]}) since the "
                            f"last check, below {now[1]:.4g}", d)

    def _completion(self, label: str, obj: str | None) -> Verification:
        ok, details = self.robot.success()
        d = {"success": bool(ok), "task_details": details, "privileged": True}
        if ok:
            return Verification(Verdict.PASS, label, "Task.success holds", d)
        blocked = self._blocked(obj)
        if blocked:
            return Verification(Verdict.BLOCKED, label, blocked, d)
        return Verification(Verdict.NEEDS_WORK, label, "Task.success does not hold", d)
