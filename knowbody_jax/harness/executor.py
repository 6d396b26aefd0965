"""The executor: preflight gates S against fresh telemetry, retiming, and
segment-by-segment execution with a record of requested, planned and
achieved motion.

Paper: section "Body-Conditioned Interaction" ("Expose full-arm
feasibility": the planner's motion is checked by fixed gates S - IK, joint
limits, workspace, modeled self-collision, retiming - against fresh
telemetry before anything moves; a rejected request moves nothing) and the
achieved-motion records of the evidence store (requested vs achieved).

``Executor(robot, ctx, limits).execute(decision)`` runs, in order:

a. **binding and fresh telemetry**: the decision must be a
   ``MotionDecision`` bound to the episode's latest observation
   (``ctx.latest_observation()``; ``observation_id`` and the plan's
   ``source_observation_id``) and to the episode's body pin; the robot's
   joints now (``robot.telemetry()``) must match the observation's measured
   ``q`` within ``telemetry_tol_rad`` (and the opening within
   ``opening_tol_m``) - else ``rejected`` "stale observation" / "stale
   telemetry".
b. **declared limits** (``MotionLimits`` of the task contract), each
   violation naming the limit: ``max_segments``; ``gripper_opening_m``;
   ``max_translation_m`` on each segment's commanded-point displacement
   (a displacement's ``translation_m``; an ee-frame pose's offset; for a
   base-frame pose the flange move, for a tip-frame pose the tip move - the
   tip offset is recovered from the planned waypoint); ``max_rotation_rad``
   on each segment's rotation angle; ``workspace_base_m`` on base-frame pose
   targets and on every planned flange waypoint (the box is a base-frame,
   i.e. flange, box). Checks that need the planned waypoints run right after
   the feasibility query, before its verdict is read.
c. **gates S**: ``queries.certify_motion`` on the decision's segments (the
   pinned chain, the observation's joints, the declared scene): IK, joint
   limits, declared-scene contact, workspace, modeled self-collision, path
   discontinuity - ``rejected`` with the first failed stage and its segment;
   a query answered ``unknown`` (e.g. the tip offset is unknown) is
   ``rejected`` as unknown, ``invalid`` as invalid. A feasible answer comes
   with the certified joint path (``queries.CertifiedPath``): the joint
   solution of every checked sample. Nothing downstream solves IK again.
d. **retiming** of the certified path: per segment, the knots are the
   segment's certified samples (after the previous segment's last one); the
   duration is the smallest that keeps the smoothstep profile's peak joint
   speed (1.5x the mean) within ``velocity_safety`` of the pinned chain's
   velocity limits (``Chain.v_max``, the MJCF's ``fr3_velocity_limits``),
   the Cartesian speed within ``speed_m_s`` and the angular speed within
   ``angular_speed_rad_s``, at least ``min_duration_s``; the knots are timed
   on that smoothstep. A segment that needs more than ``max_duration_s`` is
   ``rejected``.
e. **execution**: ``robot.follow_joint_path`` along each segment's timed
   certified knots, then the segment's gripper command; stop at the first
   tracking failure (the robot's own failure, the joints more than
   ``joint_tol_rad`` from the certified end of the segment, or the achieved
   flange more than ``pos_tol_m`` / ``rot_tol_rad`` from the planned
   waypoint) - ``failed``.
   A segment with ``observe_after`` that is not the last one ends the
   execution after it (and its gripper command): the rest are recorded as
   not executed (``ExecutionRecord.segments``: per segment ``executed`` or
   ``not_executed`` with reason ``observe_after``), the status is
   "executed" with ``stopped_after`` = that segment, and the next round
   observes.
f. ``ExecutionRecord``: requested (the segments' JSON), planned (flange
   waypoints, q_end, the certified joint path, durations, every gate's
   result), achieved (per segment: the robot's move result, flange pose,
   errors, gripper result), status "executed" | "rejected" | "failed",
   reason, ``moved``.

``Executor.observe(decision)`` serves an ``ObserveDecision``: with
``wait_s`` > 0 the robot holds its pose while simulated time passes
(``Robot.wait``), bounded by ``max_wait_s`` (a longer wait is ``rejected``
as invalid and steps nothing); the record's ``achieved`` carries the wait.

``execute`` never raises: an unexpected error becomes ``rejected`` (if
nothing was commanded yet) or ``failed``. A rejected request issues no robot
command at all. ``ExecutionRecord.to_json()`` serialises with
``allow_nan=False`` (non-finite numbers become null).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from knowbody_jax._host import plain as _plain
from knowbody_jax.harness.contracts import Displacement, MotionDecision, MotionLimits, ObserveDecision, PoseTarget
from knowbody_jax.harness.robot import MAX_WAIT_S, Robot, quat_wxyz_to_mat
from knowbody_jax.queries import CertifiedPath, certify_motion
from knowbody_jax.wire import check_binding

__all__ = ["Executor", "ExecutionRecord", "RetimingConfig", "STATUSES", "STAGES", "SEGMENT_STATES",
           "smoothstep_knot_times"]

STATUSES = ("executed", "rejected", "failed")
#: Where a request stopped (``ExecutionRecord.stage``).
STAGES = ("binding", "telemetry", "limits", "feasibility", "retiming", "execution", "wait")
#: Per-segment execution states (``ExecutionRecord.segments``).
SEGMENT_STATES = ("executed", "not_executed")


@dataclasses.dataclass(frozen=True)
class RetimingConfig:
    """Retiming settings (step d). Speeds: m/s, rad/s; durations: s."""

    velocity_safety: float = 0.5  # fraction of the pinned chain's joint velocity limits
    peak_factor: float = 1.5  # peak / mean speed of the smoothstep profile
    speed_m_s: float = 0.12
    angular_speed_rad_s: float = 0.6
    min_duration_s: float = 0.15
    max_duration_s: float = 20.0


# ------------------------------------------------------------------ record


@dataclasses.dataclass
class ExecutionRecord:
    """Outcome of ``Executor.execute``.

    ``status``: "executed" | "rejected" | "failed"; ``reason``: words (the
    limit, gate stage and segment, tracking error...); ``stage``: where it
    stopped (``STAGES``) or None when executed; ``failed_segment``: index or
    None; ``moved``: whether any robot command was issued that moved it.
    ``requested``: decision ids and the segments' JSON; ``planned``: flange
    waypoints (base frame), q_end, per-segment durations, ``gates`` (name ->
    result); ``achieved``: per executed segment the robot's move result and
    gripper result, with errors to the planned waypoint; ``telemetry_before``
    / ``telemetry_after``: robot telemetry (q, opening, R_t, p_t, time_s).
    ``segments``: per requested segment ``{"segment", "phase", "status":
    "executed" | "not_executed", "reason"}`` (filled once execution starts;
    ``reason`` "observe_after" for the segments after a stop);
    ``stopped_after``: the segment whose ``observe_after`` ended the
    execution early, or None.
    """

    status: str
    reason: str
    moved: bool = False
    stage: str | None = None
    failed_segment: int | None = None
    requested: dict = dataclasses.field(default_factory=dict)
    planned: dict = dataclasses.field(default_factory=dict)
    achieved: list = dataclasses.field(default_factory=list)
    telemetry_before: dict | None = None
    telemetry_after: dict | None = None
    segments: list = dataclasses.field(default_factory=list)
    stopped_after: int | None = None
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status == "executed"

    def to_json(self) -> dict:
        out = _plain(dataclasses.asdict(self))
        json.dumps(out, allow_nan=False)  # the guarantee, checked
        return out

    def summary(self) -> str:
        """The outcome in the skills' feedback vocabulary (``skills.base.Feedback.execution``):
        "ok" (executed), "rejected: <reason>", "tracking_error" (a segment did not reach its
        planned waypoint) or "failed: <reason>"."""
        if self.ok and self.stopped_after is not None:
            return (f"stopped: observe_after at segment {self.stopped_after}; segments "
                    f"{self.stopped_after + 1}-{len(self.segments) - 1} not executed")
        if self.ok:
            return "ok"
        if self.status == "failed" and self.stage == "execution" and self.reason.startswith("tracking failure"):
            return "tracking_error"
        return f"{self.status}: {self.reason}"


# ------------------------------------------------------------------ helpers
def _angle(Ra, Rb) -> float:
    """Geodesic angle (rad) between rotations, by atan2(|sin|, cos)."""
    M = np.asarray(Ra).T @ np.asarray(Rb)
    c = 0.5 * (np.trace(M) - 1.0)
    s = 0.5 * np.linalg.norm([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    return float(math.atan2(s, c))


def _fmt(x: float) -> str:
    return f"{x:.4g}"


def _tel_json(tel: Mapping | None) -> dict | None:
    if tel is None:
        return None
    return {k: _plain(np.asarray(v)) if isinstance(v, np.ndarray) else _plain(v) for k, v in tel.items()}


def _obs_telemetry(rec) -> tuple[dict | None, str | None]:
    c = rec.content if isinstance(getattr(rec, "content", None), Mapping) else {}
    from knowbody_jax.body.codec import OBSERVATION_KEYS  # the record names poses by frame pair

    shapes = {"q": (7,), "opening": (), "R_t": (3, 3), "p_t": (3,)}
    out = {}
    for k, shp in shapes.items():
        rk = OBSERVATION_KEYS.get(k, k)
        if c.get(rk) is None:
            return None, f"observation {rec.observation_id} carries no measured {rk}"
        try:
            v = np.asarray(c[rk], float)
        except (TypeError, ValueError):
            return None, f"observation {rec.observation_id} telemetry {k} is malformed"
        if v.shape != shp or not np.all(np.isfinite(v)):
            return None, f"observation {rec.observation_id} telemetry {k} is malformed or non-finite"
        out[k] = v
    return out, None


def _robot_telemetry(robot) -> tuple[dict | None, str | None]:
    try:
        tel = robot.telemetry()
        out = {"q": np.asarray(tel["q"], float).reshape(7), "opening": float(tel["opening"]),
               "R_t": np.asarray(tel["R_t"], float).reshape(3, 3), "p_t": np.asarray(tel["p_t"], float).reshape(3),
               "time_s": float(tel.get("time_s", math.nan))}
    except Exception as exc:  # a backend that cannot report is not fresh telemetry
        return None, f"robot telemetry unavailable ({type(exc).__name__}: {exc})"
    if not all(np.all(np.isfinite(out[k])) for k in ("q", "opening", "R_t", "p_t")):
        return None, "robot telemetry is non-finite"
    return out, None


def smoothstep_knot_times(n: int, T: float) -> np.ndarray:
    """Times (n + 1,) of n equal path pieces on the smoothstep profile
    s(tau) = 3 tau^2 - 2 tau^3 over [0, T]: t_i = T tau(i / n) with the
    closed-form inverse tau(u) = 1/2 - sin(asin(1 - 2u) / 3)."""
    u = np.arange(n + 1, dtype=float) / max(n, 1)
    tau = 0.5 - np.sin(np.arcsin(np.clip(1.0 - 2.0 * u, -1.0, 1.0)) / 3.0)
    tau[0], tau[-1] = 0.0, 1.0
    return T * tau


def _in_box(p, box) -> str | None:
    for axis, v, (lo, hi) in zip("xyz", p, box):
        if not lo <= float(v) <= hi:
            return f"{axis} = {_fmt(float(v))} m outside [{_fmt(lo)}, {_fmt(hi)}] m"
    return None


# ------------------------------------------------------------------ executor
class Executor:
    """Gates S, retiming and execution of motion decisions (module docstring).

    ``robot``: a ``Robot``; ``ctx``: the episode's ``queries.QueryContext``
    (its latest observation is the one decisions must be bound to);
    ``limits``: the task contract's declared ``MotionLimits`` (None = none).
    ``telemetry_tol_rad``: largest joint change since the observation that
    still counts as fresh; ``opening_tol_m`` the same for the opening;
    ``pos_tol_m`` / ``rot_tol_rad``: tracking tolerance of each achieved
    flange pose to its planned waypoint; ``joint_tol_rad``: of the achieved
    joints to the certified end of each segment; ``v_max`` (7,) rad/s
    overrides the pinned chain's velocity limits (``ctx.view.chain.v_max``).
    """

    def __init__(self, robot: Robot, ctx, limits: MotionLimits | None = None, *, telemetry_tol_rad: float = 1e-3,
                 opening_tol_m: float = 2e-3, pos_tol_m: float = 0.005, rot_tol_rad: float = 0.05,
                 joint_tol_rad: float = 0.01, retiming: RetimingConfig = RetimingConfig(),
                 v_max: Sequence[float] | None = None, max_wait_s: float = MAX_WAIT_S):
        self.robot = robot
        self.max_wait_s = float(max_wait_s)
        self.ctx = ctx
        self.limits = limits
        self.telemetry_tol_rad = float(telemetry_tol_rad)
        self.opening_tol_m = float(opening_tol_m)
        self.pos_tol_m = float(pos_tol_m)
        self.rot_tol_rad = float(rot_tol_rad)
        self.joint_tol_rad = float(joint_tol_rad)
        self.retiming = retiming
        vm = np.asarray(ctx.view.chain.v_max if v_max is None else v_max, float)
        self.v_max = vm.reshape(-1)

    # ---------------------------------------------------------------- API
    def execute(self, decision: MotionDecision) -> ExecutionRecord:
        """Check, retime and execute one motion decision; never raises."""
        t0 = time.perf_counter()
        rec = ExecutionRecord(status="rejected", reason="")
        state = {"commanded": False}
        try:
            self._execute(decision, rec, state)
        except Exception as exc:  # never raise at the boundary
            rec.status = "failed" if state["commanded"] else "rejected"
            rec.reason = f"internal error: {type(exc).__name__}: {exc}"[:500]
            rec.stage = rec.stage or ("execution" if state["commanded"] else "binding")
        if state["commanded"]:
            tel, _ = _robot_telemetry(self.robot)
            rec.telemetry_after = _tel_json(tel)
        rec.wall_s = time.perf_counter() - t0
        return rec

    def observe(self, decision: ObserveDecision) -> ExecutionRecord:
        """An observe decision: hold still for ``wait_s`` (module docstring);
        never raises. ``wait_s`` None or 0 steps nothing (executed)."""
        t0 = time.perf_counter()
        w = getattr(decision, "wait_s", None)
        rec = ExecutionRecord(status="executed", reason="ok", stage=None,
                              requested={"kind": "observe", "observation_id": getattr(decision, "observation_id", None),
                                         "wait_s": w})
        try:
            if not isinstance(decision, ObserveDecision):
                self._reject(rec, "binding", f"not an observe decision (kind {getattr(decision, 'kind', None)!r})")
            elif w is not None and not (isinstance(w, (int, float)) and math.isfinite(w)
                                        and 0.0 <= w <= self.max_wait_s):
                self._reject(rec, "wait", f"invalid wait_s: {w!r} s is not within [0, {_fmt(self.max_wait_s)}] s "
                                          "(the bound of one stationary observation)")
            elif w:
                before, _ = _robot_telemetry(self.robot)
                rec.telemetry_before = _tel_json(before)
                res = self.robot.wait(float(w))
                rec.achieved.append({"wait": res.to_json()})
                rec.moved = bool(getattr(res, "moved", False))
                after, _ = _robot_telemetry(self.robot)
                rec.telemetry_after = _tel_json(after)
                if not res.ok:
                    rec.status, rec.stage, rec.reason = "failed", "wait", f"wait failed: {res.reason}"
                else:
                    rec.reason = f"held the pose for {_fmt(res.duration_s)} s of simulated time"
        except Exception as exc:  # never raise at the boundary
            rec.status, rec.stage = "failed", "wait"
            rec.reason = f"internal error: {type(exc).__name__}: {exc}"[:500]
        rec.wall_s = time.perf_counter() - t0
        return rec

    # ------------------------------------------------------------ internals
    @staticmethod
    def _reject(rec: ExecutionRecord, stage: str, reason: str, segment: int | None = None) -> None:
        rec.status, rec.stage, rec.reason, rec.failed_segment = "rejected", stage, reason, segment

    def _execute(self, d: Any, rec: ExecutionRecord, state: dict) -> None:
        gates: dict[str, Any] = {}
        rec.planned["gates"] = gates
        # -- a. binding and fresh telemetry
        if not isinstance(d, MotionDecision):
            rec.requested = {"kind": getattr(d, "kind", type(d).__name__)}
            return self._reject(rec, "binding", f"not a motion decision (kind {rec.requested['kind']!r})")
        segs = tuple(d.plan.segments)
        rec.requested = {"observation_id": d.observation_id, "body_id": d.body_id, "plan_id": d.plan.plan_id,
                         "source_observation_id": d.plan.source_observation_id,
                         "segments": [s.to_json() for s in segs]}
        latest = self.ctx.latest_observation()
        latest_id = None if latest is None else latest.observation_id
        for name, oid in (("observation_id", d.observation_id),
                          ("plan.source_observation_id", d.plan.source_observation_id)):
            unbound = check_binding(oid, d.body_id, latest_id, self.ctx.body_id)
            if unbound is not None:
                where = name if unbound.field == "observation_id" else "body_id"
                gates["binding"] = {"passed": False, "code": unbound.code, "field": where,
                                    "latest_observation_id": latest_id, "body_id": self.ctx.body_id}
                return self._reject(rec, "binding", f"{unbound} ({where})")
        gates["binding"] = {"passed": True, "observation_id": latest.observation_id}
        obs_tel, why = _obs_telemetry(latest)
        if why:
            return self._reject(rec, "telemetry", f"stale telemetry: {why}")
        now, why = _robot_telemetry(self.robot)
        if why:
            return self._reject(rec, "telemetry", f"stale telemetry: {why}")
        rec.telemetry_before = _tel_json(now)
        dq = float(np.max(np.abs(now["q"] - obs_tel["q"])))
        dg = abs(now["opening"] - float(obs_tel["opening"]))
        gates["telemetry"] = {"passed": dq <= self.telemetry_tol_rad and dg <= self.opening_tol_m,
                              "max_joint_change_rad": dq, "opening_change_m": dg,
                              "tol_rad": self.telemetry_tol_rad, "tol_opening_m": self.opening_tol_m}
        if dq > self.telemetry_tol_rad:
            return self._reject(rec, "telemetry", f"stale telemetry: the joints moved {_fmt(dq)} rad since "
                                f"observation {latest.observation_id} (tolerance {_fmt(self.telemetry_tol_rad)} "
                                "rad): re-observe")
        if dg > self.opening_tol_m:
            return self._reject(rec, "telemetry", f"stale telemetry: the opening changed {_fmt(dg)} m since "
                                f"observation {latest.observation_id}: re-observe")
        # -- b. declared limits on the request
        viol = self._request_limits(segs)
        if viol:
            gates["limits"] = {"passed": False, "violations": viol}
            return self._reject(rec, "limits", viol[0][1], viol[0][0])
        # -- c. gates S (the feasibility query)
        req = {"observation_id": latest.observation_id, "body_id": self.ctx.body_id,
               "segments": rec.requested["segments"]}
        resp, cert = certify_motion(self.ctx, req)
        result = resp.get("result") or {}
        gates["feasibility"] = {"status": resp.get("status"), "result": result, "error": resp.get("error"),
                                "limitations": resp.get("limitations"),
                                "component_versions": resp.get("component_versions")}
        if result.get("waypoints_flange_base"):
            P = np.array([w["position_m"] for w in result["waypoints_flange_base"]], float)
            Qw = np.array([w["quaternion_wxyz"] for w in result["waypoints_flange_base"]], float)
            rec.planned["waypoints_flange_base"] = result["waypoints_flange_base"]
            rec.planned["q_end"] = result.get("q_end")
            viol = self._planned_limits(segs, P, Qw, obs_tel)
            if viol:
                gates["limits"] = {"passed": False, "violations": viol}
                return self._reject(rec, "limits", viol[0][1], viol[0][0])
            gates["limits"] = {"passed": True, "declared": None if self.limits is None else self.limits.to_json()}
        if resp.get("status") != "supported":
            lim = resp.get("limitations") or ["no reason given"]
            return self._reject(rec, "feasibility", f"gates S {resp.get('status')}: {lim[0]}")
        if not (result.get("endpoint_reachable") and result.get("path_feasible")):
            k = int(result.get("fail_segment", -1))
            what = "endpoint unreachable" if not result.get("endpoint_reachable") else "path infeasible"
            return self._reject(rec, "feasibility", f"gates S: {what}: first failed stage "
                                f"{result.get('first_failed_stage')!r} at segment {k}", k if k >= 0 else None)
        if cert is None or len(np.unique(cert.segment)) != len(segs):
            return self._reject(rec, "feasibility", "gates S returned no certified joint path for every segment")
        rec.planned["certified_path"] = {"n_samples": int(cert.q.shape[0]), "n_pieces": cert.n_pieces,
                                         "segment": cert.segment.tolist(), "q": cert.q.tolist(),
                                         "q_start": cert.q_start.tolist()}
        # -- d. retiming of the certified joint path
        ok, timing = self._retime(obs_tel, P, Qw, cert)
        gates["retiming"] = timing
        rec.planned["durations_s"] = timing.get("durations_s")
        if not ok:
            return self._reject(rec, "retiming", timing["reason"], timing.get("segment"))
        # -- e. execution of exactly the certified path
        rec.segments = [{"segment": k, "phase": s.phase, "status": "not_executed", "reason": "not reached"}
                        for k, s in enumerate(segs)]
        for k, seg in enumerate(segs):
            state["commanded"] = True
            rec.segments[k].update(status="executed", reason="commanded")
            qk = cert.segment_samples(k)
            # the first knot is the joints now (within the telemetry tolerance of
            # the certified start, or the settled end of the previous segment)
            knots = np.concatenate([np.asarray(self.robot.telemetry()["q"], float)[None], qk])
            times = smoothstep_knot_times(qk.shape[0], float(timing["durations_s"][k]))
            res = self.robot.follow_joint_path(knots, times)
            entry: dict[str, Any] = {"segment": k, "phase": seg.phase, "move": res.to_json()}
            rec.moved = rec.moved or bool(res.moved)
            pa, qa = np.asarray(res.p_flange, float), np.asarray(res.quat_wxyz, float)
            e_p = float(np.linalg.norm(pa - P[k]))
            e_r = _angle(quat_wxyz_to_mat(qa), quat_wxyz_to_mat(Qw[k])) if np.all(np.isfinite(qa)) else math.nan
            e_q = float(np.max(np.abs(np.asarray(res.q, float) - qk[-1])))
            entry.update(p_flange_base=pa, quat_wxyz=qa, pos_error_to_plan_m=e_p, rot_error_to_plan_rad=e_r,
                         joint_error_to_certified_rad=e_q)
            rec.achieved.append(entry)
            if not res.ok or not (e_p <= self.pos_tol_m and e_r <= self.rot_tol_rad and e_q <= self.joint_tol_rad):
                rec.segments[k]["reason"] = "tracking failure"
                rec.status, rec.stage, rec.failed_segment = "failed", "execution", k
                rec.reason = (f"tracking failure at segment {k} ({seg.phase}): robot {res.reason!r}, "
                              f"flange {_fmt(e_p)} m / {_fmt(e_r)} rad from the planned waypoint, joints "
                              f"{_fmt(e_q)} rad from the certified path (tolerance {_fmt(self.pos_tol_m)} m / "
                              f"{_fmt(self.rot_tol_rad)} rad / {_fmt(self.joint_tol_rad)} rad)")
                return None
            if seg.gripper is not None:
                g = self.robot.set_gripper(float(seg.gripper.opening_m))
                entry["gripper"] = g.to_json()
                rec.moved = rec.moved or bool(g.moved)
                if not g.ok:
                    rec.status, rec.stage, rec.failed_segment = "failed", "execution", k
                    rec.reason = f"gripper command failed at segment {k}: {g.reason}"
                    return None
            rec.segments[k]["reason"] = "ok"
            if seg.observe_after and k < len(segs) - 1:
                for later in rec.segments[k + 1:]:
                    later["reason"] = "observe_after"
                rec.status, rec.stage, rec.stopped_after = "executed", None, k
                rec.reason = (f"stopped after segment {k} ({seg.phase}): observe_after; segments {k + 1}-"
                              f"{len(segs) - 1} not executed")
                return None
        rec.status, rec.stage, rec.reason = "executed", None, "ok"
        return None

    # ------------------------------------------------------------- limits
    def _request_limits(self, segs) -> list[tuple[int | None, str]]:
        """Declared-limit violations visible in the request alone."""
        lim = self.limits
        out: list[tuple[int | None, str]] = []
        if lim is None:
            return out
        if lim.max_segments is not None and len(segs) > lim.max_segments:
            out.append((None, f"limit max_segments: {len(segs)} segments exceed the declared "
                              f"{lim.max_segments}"))
        for k, s in enumerate(segs):
            t = s.target
            if s.gripper is not None and lim.gripper_opening_m is not None:
                lo, hi = lim.gripper_opening_m
                if not lo <= s.gripper.opening_m <= hi:
                    out.append((k, f"limit gripper_opening_m: segment {k} commands {_fmt(s.gripper.opening_m)} m "
                                   f"outside the declared [{_fmt(lo)}, {_fmt(hi)}] m"))
            rel = isinstance(t, Displacement) or s.frame == "flange"
            if rel and lim.max_translation_m is not None:
                v = t.translation_m if isinstance(t, Displacement) else t.position_m
                dist = float(np.linalg.norm(v))
                if dist > lim.max_translation_m:
                    out.append((k, f"limit max_translation_m: segment {k} moves {_fmt(dist)} m > the declared "
                                   f"{_fmt(lim.max_translation_m)} m"))
            ori = t.rotation if isinstance(t, Displacement) else (t.orientation if s.frame == "flange" else None)
            if ori is not None and lim.max_rotation_rad is not None and ori.angle_rad() > lim.max_rotation_rad:
                out.append((k, f"limit max_rotation_rad: segment {k} rotates {_fmt(ori.angle_rad())} rad > the "
                               f"declared {_fmt(lim.max_rotation_rad)} rad"))
            if isinstance(t, PoseTarget) and s.frame == "base" and lim.workspace_base_m is not None:
                why = _in_box(t.position_m, lim.workspace_base_m)
                if why:
                    out.append((k, f"limit workspace_base_m: segment {k} base-frame target {why}"))
        return out

    def _planned_limits(self, segs, P, Qw, tel) -> list[tuple[int | None, str]]:
        """Violations that need the planned flange waypoints P (W, 3), Qw (W, 4)."""
        lim = self.limits
        out: list[tuple[int | None, str]] = []
        if lim is None:
            return out
        p_prev, R_prev = np.asarray(tel["p_t"], float), np.asarray(tel["R_t"], float)
        for k, s in enumerate(segs):
            Rk = quat_wxyz_to_mat(Qw[k])
            if isinstance(s.target, PoseTarget) and s.frame in ("base", "tip"):
                if s.frame == "base":
                    dist = float(np.linalg.norm(P[k] - p_prev))
                else:  # the tip offset in the flange frame, recovered from the waypoint
                    x = np.asarray(s.target.position_m, float)
                    off = Rk.T @ (x - P[k])
                    dist = float(np.linalg.norm(x - (p_prev + R_prev @ off)))
                if lim.max_translation_m is not None and dist > lim.max_translation_m:
                    out.append((k, f"limit max_translation_m: segment {k} ({s.frame}-frame pose) moves "
                                   f"{_fmt(dist)} m > the declared {_fmt(lim.max_translation_m)} m"))
                ang = _angle(R_prev, Rk)
                if lim.max_rotation_rad is not None and ang > lim.max_rotation_rad:
                    out.append((k, f"limit max_rotation_rad: segment {k} ({s.frame}-frame pose) rotates "
                                   f"{_fmt(ang)} rad > the declared {_fmt(lim.max_rotation_rad)} rad"))
            if lim.workspace_base_m is not None:
                why = _in_box(P[k], lim.workspace_base_m)
                if why:
                    out.append((k, f"limit workspace_base_m: segment {k} planned flange waypoint {why}"))
            p_prev, R_prev = P[k], Rk
        return out

    # ------------------------------------------------------------ retiming
    def _retime(self, tel, P, Qw, cert: CertifiedPath) -> tuple[bool, dict]:
        """Per-segment durations of the certified joint path (step d)."""
        cfg = self.retiming
        if self.v_max.shape != cert.q_start.shape or not np.all(np.isfinite(self.v_max) & (self.v_max > 0)):
            return False, {"passed": False, "segment": None, "durations_s": None,
                           "reason": f"retiming: the pinned chain declares no usable velocity limits "
                                     f"({self.v_max.tolist()} rad/s)"}
        v_allowed = cfg.velocity_safety * self.v_max
        q = cert.q_start
        p0, R0 = np.asarray(tel["p_t"], float), np.asarray(tel["R_t"], float)
        durations, peaks, terms = [], [], []
        for k in range(P.shape[0]):
            R1 = quat_wxyz_to_mat(Qw[k])
            dist, ang = float(np.linalg.norm(P[k] - p0)), _angle(R0, R1)
            qk = np.concatenate([q[None], cert.segment_samples(k)])
            n = qk.shape[0] - 1
            max_piece = np.max(np.abs(np.diff(qk, axis=0)), axis=0)
            t_joint = float(np.max(cfg.peak_factor * n * max_piece / v_allowed))
            parts = {"joint_s": t_joint, "cartesian_s": dist / cfg.speed_m_s,
                     "angular_s": ang / cfg.angular_speed_rad_s, "min_s": cfg.min_duration_s}
            T = max(parts.values())
            terms.append(parts)
            durations.append(T)
            peaks.append((cfg.peak_factor * n * max_piece / T).tolist())
            if T > cfg.max_duration_s:
                return False, {"passed": False, "segment": k, "durations_s": durations, "terms": terms,
                               "reason": f"retiming: segment {k} needs {_fmt(T)} s > the max "
                                         f"{_fmt(cfg.max_duration_s)} s"}
            q, p0, R0 = qk[-1], P[k], R1
        return True, {"passed": True, "durations_s": durations, "terms": terms, "peak_joint_speed_rad_s": peaks,
                      "v_max_rad_s": self.v_max.tolist(), "velocity_safety": cfg.velocity_safety}
