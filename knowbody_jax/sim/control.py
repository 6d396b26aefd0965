"""Cartesian motion for C MuJoCo episodes, and the off-task trajectory.

``move_tip_to`` turns a Cartesian target of a tip (a chain site, optionally
with a fixed offset in that site's frame, e.g. a held marker's tip) into
joint targets by damped least squares on the declared chain C
(``knowbody_jax.kinematics``: ``fk_site``, ``site_jacobian``), one IK solve
per Cartesian waypoint (straight line, slerp), then streams interpolated
joint setpoints (smoothstep timing) to the position actuators act1..act7 and
steps the simulator. A target the IK cannot reach moves nothing.
``set_gripper`` commands the opening (m) and steps until the fingers stop.

``record_offtask_trajectory`` records the paper's tau_0 = {(o_m, a_m^req,
a_m^ach, o_{m+1})} (eq. in section "Initialize from one off-task
trajectory"): grasp the bread and place it in the basket through 20-40
small, mostly translational tip moves, with wrist RGB-D before and after
each and the measured flange poses (R_m, p_m), so that
d_m^ee = R_m^T (p_{m+1} - p_m).

Frames: world = robot base; poses are (R (3, 3), p (3,)) in metres.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from knowbody_jax import geometry as geo
from knowbody_jax import kinematics as kin

HIGHEST = jax.lax.Precision.HIGHEST
ARM_ACTUATORS = tuple(f"act{i}" for i in range(1, 8))
GRIPPER_ACTUATOR = "gripper"
OPENING_TENDON = "opening"
GRIPPER_OPEN = 0.085
StepCallback = Callable[[object, object], object]


# ------------------------------------------------------------------- indices
@dataclasses.dataclass(frozen=True)
class ArmIO:
    """Model indices of the chain joints (qpos/dof addresses), their
    position actuators, the gripper actuator and the opening tendon."""

    qpos_adr: np.ndarray
    dof_adr: np.ndarray
    act: np.ndarray
    gripper_act: int
    opening_tendon: int

    @classmethod
    def from_model(cls, model, chain: kin.Chain) -> "ArmIO":
        import mujoco

        jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in chain.joint_names]
        if min(jids) < 0:
            raise KeyError(f"model lacks a chain joint of {chain.joint_names}")
        act = []
        for j in jids:  # the position actuator driving each chain joint
            a = [i for i in range(model.nu) if model.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT
                 and model.actuator_trnid[i, 0] == j]
            if not a:
                raise KeyError(f"no actuator drives joint {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)!r}")
            act.append(a[0])
        return cls(
            qpos_adr=np.array([model.jnt_qposadr[j] for j in jids]),
            dof_adr=np.array([model.jnt_dofadr[j] for j in jids]),
            act=np.array(act),
            gripper_act=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, GRIPPER_ACTUATOR),
            opening_tendon=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, OPENING_TENDON),
        )


def chain_for(model) -> kin.Chain:
    """The FR3 chain of ``model`` in float64 when x64 is on, else float32."""
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    return kin.Chain.from_mjmodel(model, dtype=dtype)


# ------------------------------------------------------------------------ IK
@functools.partial(jax.jit, static_argnames=("site", "iters"))
def dls_ik(chain: kin.Chain, q0, R_target, p_target, p_site_tip, damping, site: str = "tcp", iters: int = 60):
    """Damped least squares IK of a tip point rigidly attached to ``site``.

    Tip pose: R = R_site(q), p = p_site(q) + R_site(q) p_site_tip. Update
    dq = J^T (J J^T + damping^2 I)^-1 e with e = (p_target - p,
    log(R_target R^T)) and the tip Jacobian J = [J_v - [R p_site_tip]x J_w;
    J_w] (6, nq); each step is scaled to at most 0.2 rad and q is clipped 0.01
    rad inside the limits. Shapes: q0 (nq,), R_target (3, 3), p_target (3,),
    p_site_tip (3,), damping scalar, all in ``chain.dtype``.
    Returns (q (nq,), position error (m), rotation error (rad)).
    """
    lo, hi = chain.q_min + 0.01, chain.q_max - 0.01

    def pose(q):
        R, p = kin.fk_site(chain, q, site)
        return R, p + jnp.matmul(R, p_site_tip, precision=HIGHEST)

    def step(_, q):
        R, p = pose(q)
        J = kin.site_jacobian(chain, q, site)
        r = jnp.matmul(R, p_site_tip, precision=HIGHEST)
        Jv = J[:3] - jnp.matmul(geo.skew(r), J[3:], precision=HIGHEST)
        Jt = jnp.concatenate([Jv, J[3:]], axis=0)
        e = jnp.concatenate([p_target - p, geo.so3_log(jnp.matmul(R_target, R.T, precision=HIGHEST))])
        A = jnp.matmul(Jt, Jt.T, precision=HIGHEST) + damping * damping * jnp.eye(6, dtype=q.dtype)
        dq = jnp.matmul(Jt.T, jnp.linalg.solve(A, e), precision=HIGHEST)
        scale = jnp.minimum(1.0, 0.2 / jnp.maximum(jnp.max(jnp.abs(dq)), 1e-12))
        return jnp.clip(q + scale * dq, lo, hi)

    q = jax.lax.fori_loop(0, iters, step, q0)
    R, p = pose(q)
    return q, geo.safe_norm(p_target - p), geo.rotation_angle(R, R_target)


def solve_tip_ik(chain: kin.Chain, q_seed, R_target, p_target, tip_site: str = "tcp", tip_offset=None,
                 damping: float = 0.01, iters: int = 60) -> tuple[np.ndarray, float, float]:
    """numpy wrapper of ``dls_ik``: (q (nq,), position error m, rotation error rad)."""
    dt = chain.dtype
    off = np.zeros(3) if tip_offset is None else np.asarray(tip_offset, float)
    q, ep, er = dls_ik(chain, jnp.asarray(q_seed, dt), jnp.asarray(R_target, dt), jnp.asarray(p_target, dt),
                       jnp.asarray(off, dt), jnp.asarray(damping, dt), site=tip_site, iters=iters)
    return np.asarray(q, float), float(ep), float(er)


# --------------------------------------------------------------- telemetry
def site_pose(model, data, site: str) -> tuple[np.ndarray, np.ndarray]:
    import mujoco

    s = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
    if s < 0:
        raise KeyError(f"site {site!r} not in model")
    return data.site_xmat[s].reshape(3, 3).copy(), data.site_xpos[s].copy()


def tip_pose(model, data, tip_site: str = "tcp", tip_offset=None) -> tuple[np.ndarray, np.ndarray]:
    """Measured tip pose: site pose with the offset (site frame) applied."""
    R, p = site_pose(model, data, tip_site)
    if tip_offset is not None:
        p = p + R @ np.asarray(tip_offset, float)
    return R, p


def opening(model, data) -> float:
    """Measured gripper opening (m): length of the ``opening`` tendon."""
    import mujoco

    t = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, OPENING_TENDON)
    return float(data.ten_length[t])


def _rot_angle(R_a, R_b) -> float:
    """Geodesic angle (rad) between two rotations, by atan2(|sin|, cos)."""
    M = np.asarray(R_a).T @ np.asarray(R_b)
    c = 0.5 * (np.trace(M) - 1.0)
    s = 0.5 * np.linalg.norm([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    return float(math.atan2(s, c))


def _slerp_R(R0, R1, t: float) -> np.ndarray:
    import mujoco

    q0, q1, q = np.zeros(4), np.zeros(4), np.zeros(4)
    mujoco.mju_mat2Quat(q0, R0.reshape(-1))
    mujoco.mju_mat2Quat(q1, R1.reshape(-1))
    if q0 @ q1 < 0:
        q1 = -q1
    th = math.acos(min(1.0, abs(float(q0 @ q1))))
    if th < 1e-9:
        q = q0
    else:
        q = (math.sin((1 - t) * th) * q0 + math.sin(t * th) * q1) / math.sin(th)
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, q / np.linalg.norm(q))
    return out.reshape(3, 3)


# ---------------------------------------------------------------- motions
@dataclasses.dataclass(frozen=True)
class MoveResult:
    """Outcome of ``move_tip_to``. ``ok``: IK reached every waypoint and the
    measured tip ended within ``tol`` of the target; ``reason``: "ok",
    "ik_unreachable" (nothing moved) or "tracking_error". Poses are measured
    after settling; errors in m and rad."""

    ok: bool
    reason: str
    target_R: np.ndarray
    target_p: np.ndarray
    R: np.ndarray
    p: np.ndarray
    R_flange: np.ndarray
    p_flange: np.ndarray
    q: np.ndarray
    q_target: np.ndarray
    pos_error: float
    rot_error: float
    ik_pos_error: float
    ik_rot_error: float
    steps: int


def step_sim(model, data, n: int, on_step: StepCallback | None = None) -> None:
    """Step ``n`` times with the current controls, calling ``on_step(model, data)``."""
    import mujoco

    for _ in range(n):
        mujoco.mj_step(model, data)
        if on_step is not None:
            on_step(model, data)


def move_tip_to(model, data, chain: kin.Chain, target_p, target_R=None, tip_site: str = "tcp",
                steps: int | None = None, *, tip_offset=None, settle_steps: int = 80,
                max_waypoint_step: float = 0.02, max_waypoint_angle: float = 0.15, speed: float = 0.12,
                joint_speed: float = 0.5, tol: float = 0.005, ik_tol: tuple[float, float] = (1e-3, 1e-2),
                on_step: StepCallback | None = None) -> MoveResult:
    """Move the tip (``tip_site`` plus ``tip_offset`` in its frame) to
    (``target_R``, ``target_p``) along a straight line.

    ``target_R`` None keeps the current orientation. Waypoints every
    ``max_waypoint_step`` m / ``max_waypoint_angle`` rad are solved by
    ``dls_ik`` (each seeded by the previous); joint setpoints are
    interpolated through them with smoothstep timing over ``steps`` physics
    steps (default: from ``speed`` m/s, ``joint_speed`` rad/s, at least
    0.15 s), then held for ``settle_steps``. If a waypoint's IK error
    exceeds ``ik_tol`` (m, rad) nothing moves. Telemetry: the measured joint
    positions are the start; poses returned are measured after settling.
    """
    io = ArmIO.from_model(model, chain)
    target_p = np.asarray(target_p, float).reshape(3)
    R0, p0 = tip_pose(model, data, tip_site, tip_offset)
    target_R = R0 if target_R is None else np.asarray(target_R, float).reshape(3, 3)
    q_start = data.qpos[io.qpos_adr].copy()
    dist, ang = float(np.linalg.norm(target_p - p0)), _rot_angle(R0, target_R)
    n_wp = max(1, int(math.ceil(dist / max_waypoint_step)), int(math.ceil(ang / max_waypoint_angle)))
    qs, q = [q_start], q_start
    ik_ep = ik_er = 0.0
    for k in range(1, n_wp + 1):
        t = k / n_wp
        q, ep, er = solve_tip_ik(chain, q, _slerp_R(R0, target_R, t), p0 + t * (target_p - p0), tip_site, tip_offset)
        ik_ep, ik_er = max(ik_ep, ep), max(ik_er, er)
        qs.append(q)
    q_goal = qs[-1]

    def result(ok, reason, n_steps):
        R, p = tip_pose(model, data, tip_site, tip_offset)
        Rf, pf = site_pose(model, data, "flange")
        return MoveResult(ok, reason, target_R, target_p, R, p, Rf, pf, data.qpos[io.qpos_adr].copy(), q_goal,
                          float(np.linalg.norm(p - target_p)), _rot_angle(R, target_R), ik_ep, ik_er, n_steps)

    if ik_ep > ik_tol[0] or ik_er > ik_tol[1]:
        return result(False, "ik_unreachable", 0)
    path = np.stack(qs)
    if steps is None:
        dq_len = float(np.max(np.sum(np.abs(np.diff(path, axis=0)), axis=0)))
        duration = max(0.15, dist / speed, dq_len / joint_speed, ang / 0.6)
        steps = int(math.ceil(duration / model.opt.timestep))
    for i in range(1, steps + 1):
        s = i / steps
        s = s * s * (3.0 - 2.0 * s)  # smoothstep: zero velocity at both ends
        u = s * n_wp
        k = min(int(u), n_wp - 1)
        data.ctrl[io.act] = path[k] + (u - k) * (path[k + 1] - path[k])
        step_sim(model, data, 1, on_step)
    data.ctrl[io.act] = q_goal
    step_sim(model, data, settle_steps, on_step)
    res = result(True, "ok", steps + settle_steps)
    if res.pos_error > tol:
        return dataclasses.replace(res, ok=False, reason="tracking_error")
    return res


def set_gripper(model, data, opening_m: float, steps: int = 400, *, min_steps: int = 60,
                on_step: StepCallback | None = None) -> dict:
    """Command the opening (m, 0 closed .. 0.085 open) and step until the
    fingers stop (speed < 1 mm/s after ``min_steps``) or ``steps`` pass; the
    arm keeps its setpoint. Returns the command, the measured opening, and
    whether the fingers stopped short of the command (an object between
    them)."""
    import mujoco

    g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, GRIPPER_ACTUATOR)
    t = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, OPENING_TENDON)
    lo, hi = model.actuator_ctrlrange[g]
    cmd = float(np.clip(opening_m, lo, hi))
    data.ctrl[g] = cmd
    n = 0
    for n in range(1, steps + 1):
        step_sim(model, data, 1, on_step)
        if n >= min_steps and abs(float(data.ten_velocity[t])) < 1e-3:
            break
    achieved = float(data.ten_length[t])
    return {"opening_cmd": cmd, "opening": achieved, "blocked": bool(abs(achieved - cmd) > 0.004), "steps": n}


# ---------------------------------------------------- off-task trajectory
class Transition(NamedTuple):
    """One element (o_m, a_m^req, a_m^ach, o_{m+1}) of tau_0."""

    obs_before: dict
    req: dict
    ach: dict
    obs_after: dict


def observe(model, data, renderer=None, camera: str = "wrist") -> dict:
    """Telemetry and (if ``renderer``) wrist RGB-D: t (s), q (7,), opening
    (m), measured flange pose R_t (3, 3), p_t (3,) (the paper's (R_m, p_m)),
    tcp pose R_ee, p_ee, camera pose R_cam, p_cam (columns x right, y up,
    z back), intrinsics K (3, 3) or None, rgb (H, W, 3) uint8, depth (H, W)
    float32 metric Z, or None without a renderer."""
    import mujoco

    from knowbody_jax.sim.render import camera_pose

    chain_joints = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in kin.FR3_JOINTS]
    Rf, pf = site_pose(model, data, "flange")
    Re, pe = site_pose(model, data, "tcp")
    Rc, pc = camera_pose(model, data, camera)
    obs = {
        "t": float(data.time),
        "camera": camera,
        "q": np.array([data.qpos[model.jnt_qposadr[j]] for j in chain_joints]),
        "opening": opening(model, data),
        "R_t": Rf, "p_t": pf, "R_ee": Re, "p_ee": pe, "R_cam": Rc, "p_cam": pc,
        "K": None, "rgb": None, "depth": None,
    }
    if renderer is not None:
        obs["rgb"] = renderer.rgb(data, camera)
        obs["depth"] = renderer.depth(data, camera)
        obs["K"] = renderer.intrinsics(camera).as_matrix()
    return obs


def _achieved(before: dict, after: dict, res: MoveResult | None) -> dict:
    R_t, p_t, R_t1, p_t1 = before["R_t"], before["p_t"], after["R_t"], after["p_t"]
    d_base = p_t1 - p_t
    out = {
        "R_t": R_t, "p_t": p_t, "R_t1": R_t1, "p_t1": p_t1,
        "d_base": d_base,
        "d_ee": R_t.T @ d_base,  # paper: d_m^eef = R_m^T (p_{m+1} - p_m)
        "R_rel": R_t.T @ R_t1,
        "rot_angle": _rot_angle(R_t, R_t1),
        "opening_before": before["opening"], "opening_after": after["opening"],
    }
    if res is not None:
        out.update(ok=res.ok, reason=res.reason, tip_error=res.pos_error, tip_rot_error=res.rot_error,
                   ik_pos_error=res.ik_pos_error, steps=res.steps)
    return out


def _legs(rng, p_start, goals, step, jitter):
    """Split straight legs into moves of at most ``step`` m; intermediate
    targets get isotropic jitter (m). Returns [(phase, target)]."""
    out, p = [], np.asarray(p_start, float)
    for phase, goal in goals:
        goal = np.asarray(goal, float)
        if phase == "excite":  # goal is a displacement
            out.append((phase, p + goal))
            p = p + goal
            continue
        n = max(1, int(math.ceil(np.linalg.norm(goal - p) / step)))
        for k in range(1, n + 1):
            tgt = p + (goal - p) * (k / n)
            if k < n:
                tgt = tgt + rng.normal(0.0, jitter, 3)
            out.append((phase, tgt))
        p = goal
    return out


def record_offtask_trajectory(model, data, renderer, rng, *, chain: kin.Chain | None = None, camera: str = "wrist",
                              max_moves: int = 40, min_moves: int = 20, z_travel: float = 0.14,
                              excite_amplitude: tuple[float, float] = (0.02, 0.04),
                              jitter: float = 0.003, reset: bool = True) -> list[Transition]:
    """The off-task trajectory tau_0: grasp the bread, place it in the basket.

    ``model``/``data``: the ``task_bread_basket.xml`` scene; ``renderer``: a
    ``knowbody_jax.sim.render.Renderer`` for wrist RGB-D (None: telemetry
    only); ``rng``: numpy Generator or seed (object placement when
    ``reset``, move jitter and the excitation pattern). Deterministic per
    seed.

    Moves (all with the tcp, kind "move"): one orientation move to the grasp
    yaw (phase "orient"), straight-line steps to above the bread
    ("approach"), six excitation moves of 2-4 cm along +-x, +-y, +-z in a
    random order and sign ("excite"), "descend", [close the gripper], "lift",
    "transport", "lower", [open], "retreat". The step length is chosen so
    that there are ``min_moves``..``max_moves`` moves; intermediate targets
    get ``jitter`` m of isotropic noise, so moves are mostly but not purely
    axis-aligned. Gripper actions are transitions of kind "gripper".

    Each ``req``: kind, phase, index, site "tcp", frame "base", target_p,
    target_R, d_base (requested tcp translation, base frame) and d_ee
    (R_t^T d_base); gripper: opening. Each ``ach``: measured flange poses
    before/after, d_base, d_ee = R_t^T (p_{t+1} - p_t), R_rel, rot_angle,
    the tcp error to the target, ok/reason. ``obs_after`` of one transition
    is ``obs_before`` of the next.
    """
    from knowbody_jax.sim.tasks import TASKS, rot_z, touching

    rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    task = TASKS["bread_basket"]
    if reset:
        task.reset(model, data, rng)
    chain = chain_for(model) if chain is None else chain
    poses = task.privileged_poses(model, data)["objects"]
    bread_p = np.array(poses["bread"]["p"])
    bread_yaw = poses["bread"]["yaw"]
    basket_p = np.array(poses["basket"]["p"])
    grasp_yaw = (bread_yaw + 0.5 * math.pi) % math.pi - 0.5 * math.pi  # fingers close across the short side
    R_grasp = rot_z(grasp_yaw) @ np.diag([1.0, -1.0, -1.0])  # tcp z down, fingers along +-y at yaw 0
    half = np.array(poses["bread"]["half_size"])
    z_grasp = bread_p[2] - half[2] + 0.012  # pads span ~1-3.5 cm above the bread's base
    floor_top = poses["basket"]["inner"]["p"][2] - poses["basket"]["inner"]["half_size"][2]
    z_release = floor_top + (bread_p[2] - half[2] - (z_grasp - 0.012)) + 0.012 + 0.02
    above_bread = np.array([bread_p[0], bread_p[1], z_travel])
    above_basket = np.array([basket_p[0], basket_p[1], z_travel])

    axes = [np.eye(3)[i] * s for i in range(3) for s in (1.0, -1.0)]
    order = rng.permutation(3)
    signs = rng.choice([-1.0, 1.0], 3)
    amps = rng.uniform(*excite_amplitude, 3)
    excite = [axes[2 * i] * signs[i] * amps[i] for i in order] + [-axes[2 * i] * signs[i] * amps[i] for i in order]

    _, p_tcp = site_pose(model, data, "tcp")
    pre = [("approach", above_bread)] + [("excite", e) for e in excite]
    grasp = [("descend", np.array([bread_p[0], bread_p[1], z_grasp]))]
    carry = [("lift", np.array([bread_p[0], bread_p[1], z_travel])), ("transport", above_basket),
             ("lower", np.array([basket_p[0], basket_p[1], z_release]))]
    post = [("retreat", above_basket)]

    def plan(step, jit_rng):
        a = _legs(jit_rng, p_tcp, pre + grasp, step, jitter)
        b = _legs(jit_rng, a[-1][1], carry, step, jitter)
        c = _legs(jit_rng, b[-1][1], post, step, jitter)
        return a, b, c

    step = 0.04
    state = rng.bit_generator.state
    for _ in range(40):  # pick the step so that the move count fits
        rng.bit_generator.state = state
        a, b, c = plan(step, rng)
        n = len(a) + len(b) + len(c) + 1
        if n > max_moves:
            step *= 1.1
        elif n < min_moves and step > 0.015:
            step *= 0.9
        else:
            break

    traj: list[Transition] = []
    obs = observe(model, data, renderer, camera)

    def holding(model, data) -> bool:
        return touching(model, data, "bread", ("pad_left",)) and touching(model, data, "bread", ("pad_right",))

    def do_move(phase, target_p, target_R):
        nonlocal obs
        req = {"kind": "move", "phase": phase, "index": len(traj), "site": "tcp", "frame": "base",
               "target_p": np.asarray(target_p, float), "target_R": np.asarray(target_R, float),
               "d_base": np.asarray(target_p, float) - obs["p_ee"],
               "d_ee": obs["R_t"].T @ (np.asarray(target_p, float) - obs["p_ee"])}
        res = move_tip_to(model, data, chain, target_p, target_R, "tcp")
        after = observe(model, data, renderer, camera)
        traj.append(Transition(obs, req, _achieved(obs, after, res), after))
        obs = after

    def do_gripper(phase, opening_m):
        nonlocal obs
        req = {"kind": "gripper", "phase": phase, "index": len(traj), "opening": float(opening_m)}
        g = set_gripper(model, data, opening_m)
        step_sim(model, data, 50)
        after = observe(model, data, renderer, camera)
        ach = _achieved(obs, after, None)
        ach.update(g, holding=holding(model, data))
        traj.append(Transition(obs, req, ach, after))
        obs = after

    do_move("orient", p_tcp, R_grasp)
    for phase, tgt in a:
        do_move(phase, tgt, R_grasp)
    do_gripper("grasp", 0.0)
    for phase, tgt in b:
        do_move(phase, tgt, R_grasp)
    do_gripper("release", GRIPPER_OPEN)
    for phase, tgt in c:
        do_move(phase, tgt, R_grasp)
    return traj
