"""The robot the harness acts on: a small protocol and its MuJoCo backend.

Paper: section "Body-Conditioned Interaction" (the executor acts on fresh
telemetry; a rejected request moves nothing) and section "Real-Robot
Evaluation" (the four tasks). The harness only sees a ``Robot``:

``telemetry() -> dict``
    ``q`` (7,) rad, ``opening`` m, ``R_t`` (3, 3) and ``p_t`` (3,) (flange
    pose in the base frame, m), ``time_s``. Reading it never moves anything.
``observe(cameras=("wrist", "left", "right")) -> dict``
    What ``sim.control.observe`` returns for the wrist camera (telemetry,
    ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 metric Z, ``K`` (3, 3),
    camera pose) plus ``time_s``, ``views`` {camera: rgb} and ``depths``
    {camera: (H, W) float32 metric Z} for every requested camera. No
    physics step.
``wait(seconds) -> WaitResult``
    Let simulated time pass with the arm holding its pose (the position
    actuators keep the joints now, the gripper its command); objects keep
    moving (water settles, a dropped object falls). Bounded by
    ``MAX_WAIT_S``; anything else is ``invalid_input`` and steps nothing.
``follow_joint_path(q_path (M, 7), t (M,)) -> MoveResult``
    Track a joint path: knots ``q_path`` at times ``t`` (s, from 0, strictly
    increasing; ``q_path[0]`` the joints now), linearly interpolated between
    knots and streamed to the position actuators every physics step, then
    held while the arm settles. The backend solves no IK: the executor hands
    it exactly the joint path gates S certified. Returns a ``MoveResult``.
``set_gripper(opening_m) -> GripperResult``
    Command the opening; ``opening_cmd``, measured ``opening``, ``blocked``
    (fingers stopped short: something between them), ``moved``.
``name``
    A short label of the backend.

``MujocoRobot(task_name, seed, hardware=None)`` runs one task scene in C
MuJoCo: the model is loaded, the hardware sample applied
(``sim.hardware.apply_hardware``; None = the datasheet robot) and reset with
the seed (``Task.reset``; same seed, same scene),
renderers are made on the first ``observe``, and for ``marker_write`` the
task's ``InkTracker`` is updated after every physics step (and drawn into
rendered images). ``privileged()``, ``sensed()``, ``part_offset_ee()`` and
``snapshot()`` / ``restore()`` are simulator ground truth for the scripted
planner, the verifier and the runner's checkpoints, labelled
``"privileged": True`` (a real robot has none of them). Plain numpy + mujoco
(no jax traced here).

A robot that differs from its datasheet (``hardware``, issue #15) reports
what its driver believes: telemetry ``q`` is the encoder reading (true q +
``hardware.joint_offsets_rad``), joint paths are commanded in those measured
coordinates (the actuators drive true q = commanded - offset), the flange
pose ``R_t``/``p_t`` is the declared chain's forward kinematics of the
measured q (the nominal MJCF, ``body.declared``), and ``observe``'s tcp pose
(``R_ee``/``p_ee``) and wrist camera pose (``R_cam``/``p_cam``, MuJoCo axes)
are that flange pose times the DATASHEET mounts, never the sampled ones. The
images come from the true (sampled) camera. ``privileged()``, ``sensed()``,
``success()``, ``part_offset_ee()`` and ``measure_part_offset()`` (a sensor)
stay on simulator truth. With ``hardware`` None or nominal every reading is
what the datasheet robot gives (bit-identical).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from knowbody_jax._host import mat_to_quat as mat_to_quat_wxyz, quat_to_mat as quat_wxyz_to_mat
from knowbody_jax.sim import control
from knowbody_jax.sim import tasks as T

__all__ = ["Robot", "MujocoRobot", "interp_knots", "MoveResult", "GripperResult", "WaitResult", "MAX_WAIT_S", "MANIPULATED_OBJECT", "fr3_velocity_limits",
           "quat_wxyz_to_mat", "mat_to_quat_wxyz"]

DEFAULT_CAMERAS = ("wrist", "left", "right")
#: The object each task manipulates (what "held" and the grasp verdicts are about).
MANIPULATED_OBJECT = {"bread_basket": "bread", "duck_box": "duck", "push_apple": "apple",
                      "marker_write": "marker", "pour": "bottle_src"}
#: The longest stationary wait one observe decision may ask for (s).
MAX_WAIT_S = 10.0
PRIVILEGED_SOURCE = "simulator ground truth (knowbody_jax.harness.robot); not available to a real robot"


@dataclasses.dataclass(frozen=True)
class MoveResult:
    """Outcome of ``Robot.follow_joint_path``.

    ok: the arm ended within the backend's joint tolerance of the last knot;
    reason: "ok", "invalid_input" (nothing moved: malformed path, times,
    a start away from the joints now, or knots outside the joint limits) or
    "tracking_error"; moved: any actuator command was issued. q (7,) rad,
    p_flange (3,) m, quat_wxyz (4,): measured after settling (base frame).
    duration_s: simulated time of the move (tracking and settling);
    max_joint_speed_ratio: largest |qdot_j| / v_max_j seen;
    max_tracking_error_rad: largest |q_measured - q_setpoint| over joints and
    physics steps while tracking; end_error_rad: max |q - q_path[-1]| after
    settling. t_trace (T,), q_trace (T, 7): the measured joints at every
    physics step (None unless recorded).
    """

    ok: bool
    reason: str
    moved: bool
    q: np.ndarray
    p_flange: np.ndarray
    quat_wxyz: np.ndarray
    duration_s: float = 0.0
    max_joint_speed_ratio: float = 0.0
    max_tracking_error_rad: float = 0.0
    end_error_rad: float = math.nan
    t_trace: np.ndarray | None = None
    q_trace: np.ndarray | None = None

    def to_json(self) -> dict:
        """The result without the traces (JSON-able)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if not f.name.endswith("_trace")}
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}


@dataclasses.dataclass(frozen=True)
class GripperResult:
    """Outcome of ``Robot.set_gripper``: ``opening_cmd`` (m, clipped to the
    actuator range; None for invalid input), measured ``opening`` (m),
    ``blocked`` (the fingers stopped short: something between them),
    ``steps`` (physics steps), ``moved``, ``ok``, ``reason``."""

    ok: bool
    reason: str
    moved: bool
    opening_cmd: float | None
    opening: float
    blocked: bool
    steps: int = 0

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class WaitResult:
    """Outcome of ``Robot.wait``: ``ok``, ``reason`` ("ok" or
    "invalid_input: ..."), ``requested_s``, ``duration_s`` (simulated time
    that passed), ``steps`` (physics steps), ``time_s`` (the clock after),
    ``q_hold`` (7,) the held joints, ``max_joint_drift_rad`` (largest
    |q - q_hold| seen while waiting), ``moved`` (an actuator command was
    issued: the hold setpoint)."""

    ok: bool
    reason: str
    requested_s: float | None
    duration_s: float = 0.0
    steps: int = 0
    time_s: float = math.nan
    q_hold: np.ndarray | None = None
    max_joint_drift_rad: float = 0.0
    moved: bool = False

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}


@runtime_checkable
class Robot(Protocol):
    """What the harness needs of a robot (see the module docstring)."""

    name: str

    def telemetry(self) -> dict: ...

    def observe(self, cameras: Sequence[str] = DEFAULT_CAMERAS) -> dict: ...

    def follow_joint_path(self, q_path, t) -> MoveResult: ...

    def set_gripper(self, opening_m: float) -> GripperResult: ...

    def wait(self, seconds: float) -> WaitResult: ...


# ------------------------------------------------------------------ helpers

def fr3_velocity_limits(model) -> np.ndarray:
    """FR3 joint velocity limits (7,) rad/s from the model's custom numeric
    ``fr3_velocity_limits`` (sim_assets/fr3.xml; Franka's published
    [2.62 2.62 2.62 2.62 5.26 4.18 5.26])."""
    import mujoco

    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, "fr3_velocity_limits")
    if i < 0:
        raise KeyError("model lacks the custom numeric 'fr3_velocity_limits'")
    a, n = int(model.numeric_adr[i]), int(model.numeric_size[i])
    return np.asarray(model.numeric_data[a:a + n], float).copy()


def interp_knots(x: float, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """The knots' linear interpolation at ``x``: ``fp`` (M, n) at the
    strictly increasing ``xp`` (M,) (float64). The same numbers as
    ``np.array([np.interp(x, xp, fp[:, j]) for j in range(n)])`` (numpy's
    arithmetic: the knot k with xp[k] <= x < xp[k+1], slope
    (fp[k+1] - fp[k]) / (xp[k+1] - xp[k]) times (x - xp[k]) plus fp[k]; a
    knot hit exactly, or x at or past an end, gives that knot's values; a
    NaN is retried from the right knot), in one vector operation instead of
    n calls."""
    k = int(np.searchsorted(xp, x, side="right")) - 1
    if k < 0:
        return fp[0].copy()
    if k >= xp.shape[0] - 1:
        return fp[-1].copy()
    if xp[k] == x:
        return fp[k].copy()
    slope = (fp[k + 1] - fp[k]) / (xp[k + 1] - xp[k])
    out = slope * (x - xp[k]) + fp[k]
    bad = np.isnan(out)
    if bad.any():  # np.interp's fallback
        alt = slope * (x - xp[k + 1]) + fp[k + 1]
        alt = np.where(np.isnan(alt) & (fp[k] == fp[k + 1]), fp[k], alt)
        out = np.where(bad, alt, out)
    return out


def _finite(x, shape) -> np.ndarray | None:
    try:
        a = np.asarray(x, float)
    except (TypeError, ValueError):
        return None
    if a.shape != shape or not np.all(np.isfinite(a)):
        return None
    return a


class _DeclaredDriver:
    """What a robot driver knows: the datasheet model (the nominal MJCF of
    the task, ``body.declared``): forward kinematics of the flange for
    measured joints, and the datasheet tcp / wrist-camera mounts on it."""

    def __init__(self, model):
        import mujoco

        self.model = model
        self.data = mujoco.MjData(model)
        key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, T.KEYFRAME)
        if key >= 0:
            mujoco.mj_resetDataKeyframe(model, self.data, key)
        from knowbody_jax import kinematics as kin

        self._qadr = np.array([model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)]
                               for n in kin.FR3_JOINTS])
        mujoco.mj_kinematics(model, self.data)
        mujoco.mj_camlight(model, self.data)
        from knowbody_jax.sim.render import camera_pose

        Rf, pf = control.site_pose(model, self.data, "flange")
        Rt, pt = control.site_pose(model, self.data, "tcp")
        Rc, pc = camera_pose(model, self.data, "wrist")
        self.mounts = {"tcp": (Rf.T @ Rt, Rf.T @ (pt - pf)), "wrist": (Rf.T @ Rc, Rf.T @ (pc - pf))}

    def flange(self, q) -> tuple[np.ndarray, np.ndarray]:
        import mujoco

        self.data.qpos[self._qadr] = np.asarray(q, float)
        mujoco.mj_kinematics(self.model, self.data)
        return control.site_pose(self.model, self.data, "flange")

    def mounted(self, Rf, pf, what: str) -> tuple[np.ndarray, np.ndarray]:
        """The datasheet pose of ``what`` ("tcp" or "wrist", MuJoCo camera
        axes) on a flange at (Rf, pf)."""
        R, p = self.mounts[what]
        return Rf @ R, pf + Rf @ p


# --------------------------------------------------------------- MuJoCo robot
class MujocoRobot:
    """One simulated task episode in C MuJoCo behind the ``Robot`` protocol.

    ``task_name``: a ``sim.tasks.TASKS`` name; ``seed``: the reset seed
    (object layout); ``width`` x ``height``: rendered image size.
    Attributes: ``task``, ``model``, ``data``, ``chain`` (the simulator's
    chain: joint order and actuator indices; the backend solves no IK),
    ``info`` (what ``Task.reset``
    returned; ``info["ink"]`` is the marker task's ``InkTracker``), ``io``
    (arm indices), ``v_max`` (7,) rad/s, ``hardware`` (the
    ``sim.hardware.HardwareSample`` applied, or None). ``hardware``: a
    sample applied to the model before the reset (module docstring); the
    chain and the driver's mounts then come from the datasheet model.
    """

    def __init__(self, task_name: str, seed: int, *, width: int = 320, height: int = 180, hardware=None):
        import mujoco

        from knowbody_jax.sim import hardware as hw_mod

        self.task = T.get_task(task_name)
        self.name = f"mujoco:{task_name}"
        self.seed = int(seed)
        self.width, self.height = int(width), int(height)
        if hardware is not None and not isinstance(hardware, hw_mod.HardwareSample):
            raise TypeError(f"hardware must be a sim.hardware.HardwareSample or None, got {type(hardware).__name__}")
        #: the hardware sample this robot instance runs with (None: the datasheet robot)
        self.hardware = hardware
        self.model = self.task.load_model()
        self._declared = None if hardware is None or hardware.is_nominal else _DeclaredDriver(self.task.load_model())
        if hardware is not None:
            hw_mod.apply_hardware(self.model, hardware)
        self._q_offset = (np.zeros(7) if hardware is None else np.asarray(hardware.joint_offsets_rad, float))
        self.data = mujoco.MjData(self.model)
        self.info = self.task.reset(self.model, self.data, np.random.default_rng(self.seed))
        # the declared chain (joint order, limits, v_max) comes from the datasheet model
        self.chain = control.chain_for(self.model if self._declared is None else self._declared.model)
        self.io = control.ArmIO.from_model(self.model, self.chain)
        self.v_max = np.asarray(self.chain.v_max, float)  # the MJCF's fr3_velocity_limits, through C
        self._jnt_ids = np.array([mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, n)
                                  for n in self.chain.joint_names])
        self.ink: T.InkTracker | None = self.info.get("ink")
        self.object = MANIPULATED_OBJECT.get(self.task.name)
        self._renderer = None
        self._speed_ratio = 0.0
        self._robot_geoms = self._subtree_geoms("link0")
        self._pad_geoms = {self._geom_id(g) for g in T.PAD_GEOMS}

    # -- model helpers -----------------------------------------------------
    def _geom_id(self, name: str) -> int:
        import mujoco

        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)

    def _body_id(self, name: str) -> int:
        import mujoco

        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)

    def _subtree_geoms(self, root: str) -> set[int]:
        r = self._body_id(root)
        m = self.model
        return {g for g in range(m.ngeom) if m.body_rootid[m.geom_bodyid[g]] == m.body_rootid[r]}

    def _on_step(self, model, data) -> None:
        if self.ink is not None:
            self.ink.update(model, data)
        v = np.abs(data.qvel[self.io.dof_adr]) / self.v_max
        self._speed_ratio = max(self._speed_ratio, float(np.max(v)))

    # -- Robot protocol ----------------------------------------------------
    def _q_measured(self) -> np.ndarray:
        """The encoder reading: true joints + the sample's offsets."""
        q = self.data.qpos[self.io.qpos_adr].copy()
        return q if self._declared is None else q + self._q_offset

    def telemetry(self) -> dict:
        if self._declared is None:
            Rf, pf = control.site_pose(self.model, self.data, "flange")
            q = self.data.qpos[self.io.qpos_adr].copy()
        else:  # what the driver reports: declared FK of the encoder reading
            q = self._q_measured()
            Rf, pf = self._declared.flange(q)
        return {"q": q, "opening": control.opening(self.model, self.data),
                "R_t": Rf, "p_t": pf, "time_s": float(self.data.time)}

    @property
    def renderer(self):
        if self._renderer is None:
            from knowbody_jax.sim.render import Renderer

            self._renderer = Renderer(self.model, self.width, self.height)
        return self._renderer

    def _rgb(self, camera: str) -> np.ndarray:
        if self.ink is None:
            return self.renderer.rgb(self.data, camera)
        # the ink is drawn into the scene before rendering
        return self.renderer.rgb(self.data, camera, decorate=lambda scene: self.ink.draw(self.model, self.data, scene))

    def observe(self, cameras: Sequence[str] = DEFAULT_CAMERAS) -> dict:
        if self.ink is None:
            obs = control.observe(self.model, self.data, self.renderer, "wrist")
        else:  # control.observe's wrist RGB-D, the RGB with the ink drawn (one render, not a plain one replaced)
            obs = control.observe(self.model, self.data, None, "wrist")
            obs["rgb"] = self._rgb("wrist")
            obs["depth"] = self.renderer.depth(self.data, "wrist")
            obs["K"] = self.renderer.intrinsics("wrist").as_matrix()
        if self._declared is not None:  # the driver's belief: measured flange x datasheet mounts
            q = self._q_measured()
            Rf, pf = self._declared.flange(q)
            obs.update(q=q, R_t=Rf, p_t=pf)
            obs["R_ee"], obs["p_ee"] = self._declared.mounted(Rf, pf, "tcp")
            obs["R_cam"], obs["p_cam"] = self._declared.mounted(Rf, pf, "wrist")
        obs["time_s"] = float(self.data.time)
        obs["views"] = {c: (obs["rgb"] if c == "wrist" else self._rgb(c)) for c in cameras}
        # metric depth Z of every view (perception back-projects the table cameras too)
        obs["depths"] = {c: (obs["depth"] if c == "wrist" else self.renderer.depth(self.data, c)) for c in cameras}
        return obs

    def wait(self, seconds: float) -> WaitResult:
        """Hold the arm at the joints now for ``seconds`` of simulated time
        (0 < seconds <= ``MAX_WAIT_S``) while physics steps (module
        docstring). Invalid input steps nothing."""
        import mujoco

        try:
            s = float(seconds)
        except (TypeError, ValueError):
            s = math.nan
        if not (math.isfinite(s) and 0.0 <= s <= MAX_WAIT_S):
            return WaitResult(False, f"invalid_input: wait of {seconds!r} s is not within [0, {MAX_WAIT_S:g}] s",
                              None if not math.isfinite(s) else s, time_s=float(self.data.time))
        m, d, io = self.model, self.data, self.io
        q_hold = d.qpos[io.qpos_adr].copy()  # true joints (the actuators' coordinates)
        n = int(math.ceil(s / float(m.opt.timestep) - 1e-9))
        t0 = float(d.time)
        drift = 0.0
        d.ctrl[io.act] = q_hold
        for _ in range(n):
            mujoco.mj_step(m, d)
            self._on_step(m, d)
            drift = max(drift, float(np.max(np.abs(d.qpos[io.qpos_adr] - q_hold))))
        return WaitResult(True, "ok", s, duration_s=float(d.time) - t0, steps=n, time_s=float(d.time),
                          q_hold=q_hold if self._declared is None else q_hold + self._q_offset,
                          max_joint_drift_rad=drift, moved=n > 0)

    def follow_joint_path(self, q_path, t, *, settle_steps: int = 80, max_settle_steps: int = 500,
                          start_tol_rad: float = 1e-3,
                          end_tol_rad: float = 0.01, record: bool = False) -> MoveResult:
        """Track the joint path (knots ``q_path`` (M, 7) at times ``t`` (M,) s)
        with the arm's position actuators: every physics step the setpoint is
        the knots' linear interpolation at the step's time; after the last
        knot it is held for ``settle_steps`` and then until the joints are
        within ``end_tol_rad / 2`` of it (``max_settle_steps`` at most). No IK
        here. Invalid input (shape,
        non-finite, ``t`` not strictly increasing from 0, ``q_path[0]`` more
        than ``start_tol_rad`` from the joints now, a knot outside the joint
        limits) moves nothing. ``record``: keep the measured joints of every
        step (``MoveResult.q_trace``)."""
        import mujoco

        m, d, io = self.model, self.data, self.io
        qp = _finite(q_path, (np.shape(q_path)[0] if np.ndim(q_path) == 2 else -1, 7))
        tt = _finite(t, (np.shape(t)[0] if np.ndim(t) == 1 else -1,))
        q_now = self._q_measured()  # the path is in measured (encoder) coordinates
        bad = qp is None or tt is None or qp.shape[0] != tt.shape[0] or qp.shape[0] < 2
        if not bad:
            lo, hi = m.jnt_range[self._jnt_ids, 0], m.jnt_range[self._jnt_ids, 1]
            bad = (tt[0] != 0.0 or not np.all(np.diff(tt) > 0) or float(np.max(np.abs(qp[0] - q_now))) > start_tol_rad
                   or not np.all((qp >= lo[None]) & (qp <= hi[None])))
        if bad:
            tel = self.telemetry()
            return MoveResult(False, "invalid_input", False, tel["q"], tel["p_t"], mat_to_quat_wxyz(tel["R_t"]))
        dt = float(m.opt.timestep)
        n = max(1, int(math.ceil(tt[-1] / dt)))
        self._speed_ratio = 0.0
        t0 = float(d.time)
        worst = 0.0
        ts, qs = ([], []) if record else (None, None)
        if self._declared is not None:  # the actuators drive true joints: commanded - encoder offset
            qp = qp - self._q_offset[None, :]
        for i in range(1, n + 1):
            tau = min(i * dt, float(tt[-1]))
            sp = interp_knots(tau, tt, qp)
            d.ctrl[io.act] = sp
            mujoco.mj_step(m, d)
            self._on_step(m, d)
            q = d.qpos[io.qpos_adr]
            worst = max(worst, float(np.max(np.abs(q - sp))))
            if record:
                ts.append(float(d.time) - t0)
                qs.append(self._q_measured())
        d.ctrl[io.act] = qp[-1]
        # hold the last knot: at least settle_steps, then until the joints are
        # within half the end tolerance (at most max_settle_steps in all)
        for i in range(max_settle_steps):
            if i >= settle_steps and float(np.max(np.abs(d.qpos[io.qpos_adr] - qp[-1]))) <= 0.5 * end_tol_rad:
                break
            mujoco.mj_step(m, d)
            self._on_step(m, d)
            if record:
                ts.append(float(d.time) - t0)
                qs.append(self._q_measured())
        tel = self.telemetry()
        end_err = float(np.max(np.abs(d.qpos[io.qpos_adr] - qp[-1])))  # = measured - commanded
        ok = end_err <= end_tol_rad
        return MoveResult(ok, "ok" if ok else "tracking_error", True, tel["q"], tel["p_t"],
                          mat_to_quat_wxyz(tel["R_t"]), duration_s=float(d.time) - t0,
                          max_joint_speed_ratio=float(self._speed_ratio), max_tracking_error_rad=worst,
                          end_error_rad=end_err, t_trace=None if ts is None else np.asarray(ts),
                          q_trace=None if qs is None else np.stack(qs))

    def set_gripper(self, opening_m: float) -> GripperResult:
        try:
            g = float(opening_m)
        except (TypeError, ValueError):
            g = math.nan
        if not math.isfinite(g):
            return GripperResult(False, "invalid_input", False, None, control.opening(self.model, self.data), False)
        out = control.set_gripper(self.model, self.data, g, on_step=self._on_step)
        return GripperResult(True, "ok", True, float(out["opening_cmd"]), float(out["opening"]),
                             bool(out["blocked"]), int(out["steps"]))

    def declared_scene(self):
        """The scene's static colliding geometry (world-attached planes and
        axis-aligned boxes: the table) as ``feasibility.DeclaredScene``."""
        from knowbody_jax import feasibility as feas

        return feas.scene_from_mjmodel(self.model)

    def task_request(self) -> dict:
        """What the operator asks for in this trial (not sensed, not
        privileged world state): the task text and, for marker_write, the
        digit to write. The task contract is built from it."""
        out = {"description": self.info.get("description", self.task.description)}
        if "digit" in self.info:
            out["digit"] = self.info["digit"]
        return out

    # -- privileged task state ----------------------------------------------
    def privileged(self) -> dict:
        """``Task.privileged_poses`` (ground-truth object poses, privileged)
        plus the task text ``description`` and, for marker_write, the target
        ``digit`` (copied from ``reset``'s info)."""
        out = self.task.privileged_poses(self.model, self.data)
        out["description"] = self.info.get("description", self.task.description)
        if "digit" in self.info:
            out["digit"] = self.info["digit"]
        return out

    def touching_pads(self, body: str) -> tuple[bool, bool]:
        """(left pad touches ``body``, right pad touches ``body``)."""
        return (T.touching(self.model, self.data, body, ("pad_left",)),
                T.touching(self.model, self.data, body, ("pad_right",)))

    def held_object(self) -> str | None:
        """The task object touched by both pads (the manipulated one first), or None."""
        cands = [self.object] if self.object else []
        cands += [b for b in self.task.objects if b not in cands and not b.startswith("water")]
        for b in cands:
            if all(self.touching_pads(b)):
                return b
        return None

    def object_contacts(self, body: str) -> dict:
        """Geoms in contact with ``body`` (names): "pads" (the finger pads),
        "robot" (other robot geoms), "contents" (the pour task's water
        spheres, carried by the bottle) and "other" (supports: the table,
        containers, other objects)."""
        import mujoco

        b = self._body_id(body)
        m, d = self.model, self.data
        out = {"pads": set(), "robot": set(), "contents": set(), "other": set()}
        for c in d.contact[: d.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            for ga, gb in ((g1, g2), (g2, g1)):
                if m.geom_bodyid[ga] == b and m.geom_bodyid[gb] != b:
                    name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, gb) or f"geom{gb}"
                    owner = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[gb])) or ""
                    key = ("pads" if gb in self._pad_geoms else "robot" if gb in self._robot_geoms
                           else "contents" if owner.startswith("water") else "other")
                    out[key].add(name)
        return {k: sorted(v) for k, v in out.items()}

    def sensed(self) -> dict:
        """Task state the scripted planner may read (privileged).

        ``held``: the task's manipulated object is touched by both pads
        (bool); ``held_object``: the task object touched by both pads (name)
        or None; ``opening_m``. marker_write: ``ink_points`` (int, ink points
        so far), ``ink_trace_paper_m`` (the points (N, 2), paper frame, m),
        ``ink_strokes``, ``digit``, ``ink_digit_score`` (digit heights, None
        when not scored), ``ink_digit_passed``. pour: ``water_in_source``,
        ``water_in_target``, ``water_spilled`` (in neither), ``water_on_table``
        (in neither and resting low), ``water_n``.
        """
        held = self.held_object()
        out: dict[str, Any] = {"privileged": True, "source": PRIVILEGED_SOURCE, "task": self.task.name,
                               "held": bool(held is not None and held == self.object), "held_object": held,
                               "opening_m": control.opening(self.model, self.data)}
        if self.task.name == "marker_write" and self.ink is not None:
            pts = self.ink.points
            sc = T.digit_score(self.ink, self.info.get("digit", ""))
            out.update(ink_points=int(len(pts)), ink_trace_paper_m=pts.tolist(), ink_strokes=len(self.ink.strokes),
                       digit=self.info.get("digit"),
                       ink_digit_score=None if not math.isfinite(sc.score) else sc.score,
                       ink_digit_passed=bool(sc.passed), ink_digit_reason=sc.reason)
        if self.task.name == "pour":
            w = self.task.water_positions(self.model, self.data)
            n = len(w)
            src = T.inside_site_box(self.model, self.data, "src_inner", w)
            dst = T.inside_site_box(self.model, self.data, "dst_inner", w)
            r = float(self.model.geom_size[self._geom_id("water00")][0])
            neither = (~src) & (~dst)
            out.update(water_n=n, water_in_source=int(src.sum()), water_in_target=int(dst.sum()),
                       water_spilled=int(neither.sum()), water_on_table=int((neither & (w[:, 2] < 3.0 * r)).sum()))
        return out

    def part_offset_ee(self, functional_part: str = "fingertip_center") -> np.ndarray:
        """Simulator truth (privileged): the functional part's offset from the
        flange in the flange frame (m), at the current opening
        (``sim.oracle.true_part_offset_ee``)."""
        from knowbody_jax.sim.oracle import true_part_offset_ee

        return true_part_offset_ee(self.model, self.data, functional_part)

    def measure_part_offset(self, functional_part: str, sigma_m: float, rng) -> np.ndarray:
        """A sensor reading (not privileged state): the functional part's
        offset from the flange (flange frame, m) as a tip-triangulation
        routine in the two fixed views would measure it, simulated as the
        truth plus N(0, sigma_m) per axis. The one way the harness measures a
        grip-to-tip offset; planners, skills and reviewers never call it."""
        return np.asarray(self.part_offset_ee(functional_part), float) + rng.normal(0.0, float(sigma_m), 3)

    def snapshot(self) -> dict:
        """The simulator state as JSON-able lists (privileged): time, qpos,
        qvel, act, ctrl, mocap poses, warm-start accelerations and the ink
        strokes; ``restore`` puts it back."""
        d = self.data
        snap = {"privileged": True, "task": self.task.name, "seed": self.seed, "time": float(d.time),
                "qpos": d.qpos.tolist(), "qvel": d.qvel.tolist(), "act": d.act.tolist(), "ctrl": d.ctrl.tolist(),
                "qacc_warmstart": d.qacc_warmstart.tolist(),
                "mocap_pos": d.mocap_pos.tolist(), "mocap_quat": d.mocap_quat.tolist()}
        if self.ink is not None:
            snap["ink_strokes"] = [np.asarray(s).reshape(-1, 2).tolist() for s in self.ink.strokes]
        return snap

    def restore(self, snap) -> None:
        """Put back a ``snapshot`` (same task scene); then ``mj_forward``."""
        import mujoco

        if snap.get("task", self.task.name) != self.task.name:
            raise ValueError(f"snapshot of task {snap.get('task')!r}, robot runs {self.task.name!r}")
        d = self.data
        d.time = float(snap["time"])
        for k in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "mocap_pos", "mocap_quat"):
            if k in snap:
                getattr(d, k)[...] = np.asarray(snap[k], float).reshape(getattr(d, k).shape)
        if self.ink is not None and "ink_strokes" in snap:
            self.ink.reset()
            self.ink.strokes = [[np.asarray(p, float) for p in s] for s in snap["ink_strokes"]]
        mujoco.mj_forward(self.model, d)

    def success(self) -> tuple[bool, dict]:
        """``Task.success`` from the simulator state (with reset's info)."""
        ok, details = self.task.success(self.model, self.data, self.info)
        return bool(ok), details

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
