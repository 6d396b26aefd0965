"""MJX push episodes for the revision study (``studies.revision_study``).

Paper: section "Dependency-Aware Revision" (the gap feature's event
records, eq:gap_revision), appendix "Conditional Rule Estimation".

Episodes (``push_mjx.xml``: FR3 + 2F-85-like gripper with closed fingers, a
free 5 cm box on a table): the closed-finger tip (site ``tcp``, true offset
``r_true`` = (0, 0, 0.150) m in the flange/ee frame) approaches the centre
``x_o`` of the box's -x face along a direction ``n`` in a small cone about
+x (yaw +-0.15 rad, pitch 0-0.15 rad down), tool axis along ``n``. Per
episode the box position, ``n`` and a commanded stop gap ``h_cmd`` (uniform
in +-25 mm; negative = the tip is commanded past the face, so it pushes) are
drawn; two damped-least-squares IK solves in JAX (``control.dls_ik`` on the
declared chain, vmapped) give joint setpoints for a start 40 mm before the
face and for the stop; the position actuators follow a smoothstep ramp
between them (150 steps) and hold (100 steps), 0.5 s at 2 ms. The rollout is
MJX, vmapped over a fixed chunk of episodes (one compiled shape), or C
MuJoCo (``backend="mujoco"``: same setpoints and schedule, used by the test
and for a cross-check).

Outcome ``y`` = TRUE when there is **no discernible translation of the
target**: box displacement < 2 mm at the end of the episode (paper: "no
discernible translation of a selected target region after approach").
The true final gap ``h_true = n^T (x_o - x_tip)`` is read from the final
state with the true tip; the box translates only when ``h_true`` < ~0.

Event records (one event per episode; groups = episodes): the final flange
pose by forward kinematics of the final joint angles (+ uniform position
noise), the target point measured with uniform noise, ``n``; the gap error
half-width ``h_meas_err`` is the exact bound of those noises along ``n``.

``Simulator.simulate(key, n)`` runs a block of episodes in fixed-size
chunks (IK, physics and measurement compile once); ``build_simulator``
makes one for the push scene with the MJX or C MuJoCo backend.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import NamedTuple

import knowbody_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from knowbody_jax import kinematics as kin
from knowbody_jax.estimators import rules as R
from knowbody_jax.sim import control

SCENE = "push_mjx.xml"
EE_SITE = "flange"
TIP_SITE = "tcp"
# Seed of the first IK solve: an elbow-out, wrist-rolled configuration that
# reaches a horizontal tool at table height (the ready pose ends at joint 5's
# limit there).
Q_SEED = (0.0, 0.5, 0.0, -2.0, 0.0, 2.5, 0.785)


@dataclasses.dataclass(frozen=True)
class PushConfig:
    """Episode randomization, control schedule and measurement (m, rad)."""

    obj_x: tuple = (0.50, 0.62)
    obj_y: tuple = (-0.08, 0.08)
    half_size: float = 0.025  # box half size (push_mjx.xml)
    yaw_max: float = 0.15
    pitch: tuple = (0.0, 0.15)  # downward pitch of n
    standoff: float = 0.040  # start gap along n
    h_cmd: tuple = (-0.025, 0.025)  # commanded stop gap
    ramp_steps: int = 150
    hold_steps: int = 100
    disp_threshold: float = 0.002  # "discernible translation"
    x_o_noise: float = 0.0005  # uniform half-width per axis, target measurement
    p_noise: float = 0.0001  # uniform half-width per axis, flange position
    ik_iters: int = 150
    ik_tol: float = 1e-3  # m; a worse IK solve rejects the episode's motion

    @property
    def n_steps(self) -> int:
        return self.ramp_steps + self.hold_steps



# --------------------------------------------------------------------------
# Episodes (pure JAX)
# --------------------------------------------------------------------------


class Episodes(NamedTuple):
    """Per-episode draws, shapes (n, 3) or (n,)."""

    c: jax.Array  # box centre
    n: jax.Array  # unit approach direction
    x_o: jax.Array  # target point: centre of the box's -x face
    h_cmd: jax.Array  # commanded stop gap
    xo_noise: jax.Array  # target measurement error
    p_noise: jax.Array  # flange position measurement error


class Block(NamedTuple):
    """Simulated block: event records, outcomes and ground truth, (n,)."""

    records: R.ApproachRecords
    y: jax.Array  # bool, TRUE = no discernible translation
    valid: jax.Array  # bool: IK accepted and the physics stayed finite
    h_true: jax.Array
    disp: jax.Array
    h_cmd: jax.Array


@functools.partial(jax.jit, static_argnames=("cfg", "dtype"))
def sample_episodes(key, idx, cfg: PushConfig, dtype=jnp.float32) -> Episodes:
    """Draws of episodes ``idx`` (n,) int of a block with key ``key``; each
    episode's draws depend only on ``fold_in(key, idx)`` (not on batching)."""

    def one(i):
        k = jax.random.split(jax.random.fold_in(key, i), 7)

        def u(kk, lo, hi, shape=()):
            return jax.random.uniform(kk, shape, dtype, lo, hi)

        c = jnp.stack([u(k[0], *cfg.obj_x), u(k[1], *cfg.obj_y), jnp.asarray(cfg.half_size, dtype)])
        yaw = u(k[2], -cfg.yaw_max, cfg.yaw_max)
        pitch = u(k[3], *cfg.pitch)
        n_dir = jnp.stack([jnp.cos(pitch) * jnp.cos(yaw), jnp.cos(pitch) * jnp.sin(yaw), -jnp.sin(pitch)])
        return Episodes(
            c=c,
            n=n_dir,
            x_o=c - jnp.asarray([cfg.half_size, 0.0, 0.0], dtype),
            h_cmd=u(k[4], *cfg.h_cmd),
            xo_noise=u(k[5], -cfg.x_o_noise, cfg.x_o_noise, (3,)),
            p_noise=u(k[6], -cfg.p_noise, cfg.p_noise, (3,)),
        )

    return jax.vmap(one)(jnp.asarray(idx, jnp.int32))


def tip_frames(n_dir):
    """Tip (tcp) orientations with the tool axis z along n and the finger
    opening axis y horizontal: (n, 3) -> (n, 3, 3) columns [x y z]."""
    z = n_dir
    y = jnp.stack([-z[:, 1], z[:, 0], jnp.zeros_like(z[:, 0])], axis=-1)
    y = y / jnp.linalg.norm(y, axis=-1, keepdims=True)
    x = jnp.cross(y, z)
    return jnp.stack([x, y, z], axis=-1)


@functools.partial(jax.jit, static_argnames=("cfg",))
def approach_setpoints(chain: kin.Chain, ep: Episodes, cfg: PushConfig):
    """Joint setpoints of the approach start and stop (DLS IK on the true tip).

    Start: tip at ``x_o - standoff n``; stop: tip at ``x_o - h_cmd n``
    (seeded from the start). Returns q_start, q_end (n, nq) and the worst
    position error (n,) of the two solves.
    """
    dt = chain.dtype
    q_seed = jnp.asarray(Q_SEED, dt)
    damping = jnp.asarray(0.01, dt)
    zero = jnp.zeros((3,), dt)
    R_tip = tip_frames(ep.n)
    p0 = ep.x_o - cfg.standoff * ep.n
    p1 = ep.x_o - ep.h_cmd[:, None] * ep.n

    def one(Rt, a, b):
        def solve(q, p):  # one compiled IK loop for both solves; the stop is seeded from the start
            q, e, _ = control.dls_ik(chain, q, Rt, p, zero, damping, site=TIP_SITE, iters=cfg.ik_iters)
            return q, (q, e)

        _, (q, e) = jax.lax.scan(solve, q_seed, jnp.stack([a, b]))
        return q[0], q[1], jnp.max(e)

    return jax.vmap(one)(R_tip, p0, p1)


def _fk(chain, q, site):
    return jax.vmap(lambda qq: kin.fk_site(chain, qq, site))(q)


@functools.partial(jax.jit, static_argnames=("cfg",))
def measure(chain: kin.Chain, ep: Episodes, q_final, obj_final, cfg: PushConfig):
    """Event records, outcome and ground truth from the final state.

    q_final (n, nq) arm joints, obj_final (n, 3) box position. Returns
    (ApproachRecords, y no-translation (n,) bool, h_true (n,), disp (n,)).
    """
    R_ee, p_ee = _fk(chain, q_final, EE_SITE)
    _, p_tip = _fk(chain, q_final, TIP_SITE)
    h_true = jnp.sum(ep.n * (ep.x_o - p_tip), axis=-1)
    disp = jnp.linalg.norm(obj_final - ep.c, axis=-1)
    y = disp < cfg.disp_threshold
    # exact bound of the uniform measurement errors projected on n
    h_err = (cfg.x_o_noise + cfg.p_noise) * jnp.sum(jnp.abs(ep.n), axis=-1)
    rec = R.ApproachRecords(
        p_base_ee=p_ee + ep.p_noise, R_base_ee=R_ee, x_o=ep.x_o + ep.xo_noise, n_approach=ep.n, h_meas_err=h_err
    )
    return rec, y, h_true, disp


def true_tip_offset(chain: kin.Chain):
    """r_true: the tip site in the ee (flange) frame, (3,)."""
    q = jnp.asarray(kin.FR3_READY, chain.dtype)
    R_ee, p_ee = kin.fk_site(chain, q, EE_SITE)
    _, p_tip = kin.fk_site(chain, q, TIP_SITE)
    return jnp.matmul(R_ee.T, p_tip - p_ee, precision=jax.lax.Precision.HIGHEST)


# --------------------------------------------------------------------------
# Physics backends: run(q_start, q_end, c) (B, 7), (B, 7), (B, 3) -> (q_final (B, 7), obj (B, 3), ok (B,))
# --------------------------------------------------------------------------


class _Indices(NamedTuple):
    arm_qpos: np.ndarray
    arm_act: np.ndarray
    finger_qpos: np.ndarray
    gripper_act: int
    obj_qpos: int


def _indices(model, chain) -> _Indices:
    import mujoco

    io = control.ArmIO.from_model(model, chain)
    fingers = [model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)]
               for n in ("finger_left", "finger_right")]
    oid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "object")
    return _Indices(np.asarray(io.qpos_adr), np.asarray(io.act), np.asarray(fingers), int(io.gripper_act),
                    int(model.jnt_qposadr[model.body_jntadr[oid]]))


def _initial_data(model):
    import mujoco

    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "ready"))
    return d


class MujocoBackend:
    """C MuJoCo rollouts, one episode at a time (float64)."""

    name = "mujoco"
    fixed_batch = False

    def __init__(self, model, chain, cfg: PushConfig):
        self.model, self.cfg, self.idx = model, cfg, _indices(model, chain)

    def __call__(self, q_start, q_end, c):
        import mujoco

        m, cfg, ix = self.model, self.cfg, self.idx
        q_start, q_end, c = (np.asarray(a, np.float64) for a in (q_start, q_end, c))
        B = q_start.shape[0]
        qf, of, ok = np.zeros((B, 7)), np.zeros((B, 3)), np.zeros((B,), bool)
        s = np.minimum(1.0, (np.arange(cfg.n_steps) + 1.0) / cfg.ramp_steps)
        s = s * s * (3.0 - 2.0 * s)
        d = mujoco.MjData(m)
        for b in range(B):
            mujoco.mj_resetDataKeyframe(m, d, 0)
            d.qpos[ix.arm_qpos] = q_start[b]
            d.qpos[ix.finger_qpos] = 0.0
            d.qpos[ix.obj_qpos:ix.obj_qpos + 3] = c[b]
            d.qpos[ix.obj_qpos + 3:ix.obj_qpos + 7] = (1.0, 0.0, 0.0, 0.0)
            d.qvel[:] = 0.0
            d.ctrl[ix.gripper_act] = 0.0
            dq = q_end[b] - q_start[b]
            for k in range(cfg.n_steps):
                d.ctrl[ix.arm_act] = q_start[b] + s[k] * dq
                mujoco.mj_step(m, d)
            qf[b] = d.qpos[ix.arm_qpos]
            of[b] = d.qpos[ix.obj_qpos:ix.obj_qpos + 3]
            ok[b] = np.all(np.isfinite(d.qpos))
        return qf, of, ok


class MjxBackend:
    """MJX rollouts vmapped over a fixed chunk of episodes (one compiled shape).

    ``compile_s`` holds the first call's trace + compile time.
    """

    name = "mjx"
    fixed_batch = True

    def __init__(self, model, chain, cfg: PushConfig, chunk: int = 32):
        from knowbody_jax.sim.mjx_util import put_data, put_model

        self.model, self.cfg, self.chunk, self.idx = model, cfg, int(chunk), _indices(model, chain)
        d = _initial_data(model)
        d.qpos[self.idx.finger_qpos] = 0.0
        d.ctrl[self.idx.gripper_act] = 0.0
        self.mx = put_model(model)
        self.dx0 = put_data(model, d)
        self._fn = jax.jit(self._rollout)
        self.compile_s = None

    def _rollout(self, q_start, q_end, c):
        from mujoco import mjx

        from knowbody_jax.sim.mjx_util import mjx_traced

        cfg, ix, mx = self.cfg, self.idx, self.mx

        @mjx_traced
        def run(q_start, q_end, c):
            dx0 = self.dx0
            if jax.config.jax_enable_x64:  # step returns int64 index fields: keep the scan carry's types
                out = jax.eval_shape(mjx.step, mx, dx0)
                dx0 = jax.tree_util.tree_map(lambda x, s: x.astype(s.dtype), dx0, out)
            dt = dx0.qpos.dtype
            arm_q, arm_a = jnp.asarray(ix.arm_qpos), jnp.asarray(ix.arm_act)
            quat = jnp.asarray([1.0, 0.0, 0.0, 0.0], dt)
            k = jnp.arange(cfg.n_steps, dtype=dt)
            s = jnp.minimum(1.0, (k + 1.0) / cfg.ramp_steps)
            s = s * s * (3.0 - 2.0 * s)

            def one(qa, qb, cb):
                qa, qb, cb = qa.astype(dt), qb.astype(dt), cb.astype(dt)
                qpos = dx0.qpos.at[arm_q].set(qa).at[jnp.asarray(ix.finger_qpos)].set(0.0)
                qpos = qpos.at[ix.obj_qpos:ix.obj_qpos + 3].set(cb).at[ix.obj_qpos + 3:ix.obj_qpos + 7].set(quat)
                ctrl = dx0.ctrl.at[arm_a].set(qa).at[ix.gripper_act].set(0.0)
                dx = dx0.replace(qpos=qpos, qvel=jnp.zeros_like(dx0.qvel), ctrl=ctrl)

                def body(dx, sk):
                    dx = dx.replace(ctrl=dx.ctrl.at[arm_a].set(qa + sk * (qb - qa)))
                    return mjx.step(mx, dx), None

                dx, _ = jax.lax.scan(body, dx, s)
                q = dx.qpos
                return q[arm_q], q[ix.obj_qpos:ix.obj_qpos + 3], jnp.all(jnp.isfinite(q))

            return jax.vmap(one)(q_start, q_end, c)

        return run(q_start, q_end, c)

    def __call__(self, q_start, q_end, c):
        B = q_start.shape[0]
        if B != self.chunk:
            raise ValueError(f"MjxBackend runs chunks of {self.chunk} episodes, got {B}")
        t0 = time.perf_counter()
        out = jax.block_until_ready(self._fn(q_start, q_end, c))
        if self.compile_s is None:
            self.compile_s = time.perf_counter() - t0
        return tuple(np.asarray(o) for o in out)


# --------------------------------------------------------------------------
# Block simulation
# --------------------------------------------------------------------------


class Simulator:
    """Episode generation + physics + measurement in fixed-size chunks.

    ``simulate(key, n)`` pads to a multiple of ``chunk`` (extra episodes are
    simulated and dropped) so that IK, physics and measurement compile once.
    """

    def __init__(self, backend, chain: kin.Chain, cfg: PushConfig, chunk: int, progress=None):
        self.backend, self.chain, self.cfg, self.chunk = backend, chain, cfg, int(chunk)
        self.progress = progress
        self.sim_s = 0.0
        self.n_simulated = 0
        self.ik_s = None

    def simulate(self, key, n: int, label: str = "") -> Block:
        dt = self.chain.dtype
        nc = -(-n // self.chunk)
        task = self.progress.add_task(f"{label} ({n} episodes)", total=nc) if self.progress is not None else None
        parts = []
        for i in range(nc):
            idx = jnp.arange(i * self.chunk, (i + 1) * self.chunk, dtype=jnp.int32)
            ep = sample_episodes(key, idx, self.cfg, dt)
            t0 = time.perf_counter()
            q0, q1, ik_err = jax.block_until_ready(approach_setpoints(self.chain, ep, self.cfg))
            if self.ik_s is None:
                self.ik_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            if self.backend.fixed_batch:
                qf, of, ok = self.backend(q0, q1, ep.c)
                self.n_simulated += self.chunk
            else:  # run only the episodes kept; pad the rest with the last one
                m = min(self.chunk, n - i * self.chunk)
                qf, of, ok = self.backend(np.asarray(q0)[:m], np.asarray(q1)[:m], np.asarray(ep.c)[:m])
                pad = lambda a: np.concatenate([a, np.repeat(a[-1:], self.chunk - m, axis=0)], axis=0)  # noqa: E731
                qf, of, ok = pad(qf), pad(of), pad(ok)
                self.n_simulated += m
            self.sim_s += time.perf_counter() - t0
            rec, y, h_true, disp = measure(self.chain, ep, jnp.asarray(qf, dt), jnp.asarray(of, dt), self.cfg)
            valid = jnp.asarray(ok) & (ik_err <= self.cfg.ik_tol) & jnp.isfinite(h_true)
            parts.append(Block(rec, y, valid, h_true, disp, ep.h_cmd))
            if task is not None:
                self.progress.update(task, advance=1)
        out = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a, axis=0)[:n], *parts)
        return out


def build_simulator(backend: str = "mjx", chunk: int = 32, push: PushConfig = PushConfig(), progress=None):
    """(Simulator, r_true) for the push scene with the given backend
    (``"mjx"`` or ``"mujoco"``)."""
    from knowbody_jax.sim.assets import load_model

    model = load_model(SCENE)
    chain = control.chain_for(model)
    if backend == "mjx":
        be = MjxBackend(model, chain, push, chunk)
    elif backend == "mujoco":
        be = MujocoBackend(model, chain, push)
    else:
        raise ValueError(f"unknown backend {backend!r} (mjx, mujoco)")
    return Simulator(be, chain, push, chunk, progress), true_tip_offset(chain)
