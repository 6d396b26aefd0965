"""Throughput of endpoint IK and sampled-path feasibility (knowbody_jax.feasibility).

Cold IK: random reachable tip targets (flange poses of uniform in-limit,
collision-free configurations whose tip lies in the workspace box), solved
from the ready pose by ``solve_ik_batch`` (q0 + Halton seeds, saturated LM).
Success = <= tol_pos (1 mm) and <= tol_rot (0.01 rad), inside the margin
joint limits, in the workspace, capsule self-collision >= margin, all
checked after the solve. Compile time is reported apart; the timed pass is
the second call.

Path feasibility: smooth joint paths (FK of smooth in-limit joint random
walks; 8 waypoints placed so each segment needs <= 25 samples at 5 mm /
0.03 rad, about 200 samples a path; padded to 8 x 32 sample slots). The
checker samples straight chords (lerp / slerp) between the waypoints, which
are not the FK of the walk, so a walk is kept as "feasible by construction"
only with a witness: a joint configuration for every sample target the
checker solves that passes the checker's own checks (margin limits,
workspace, self-collision, joint step), found by solves seeded from the
walk (``path_witness``) or, failing that, by a much stronger tracker
(``witness_config``); the rest (no witness found) are dropped and counted
(``construction``);
``check_paths_core`` over the whole batch: every sample solved from the
previous one (``path_iterations`` LM steps) and checked for convergence,
limits, workspace, self-collision and continuity, plus the multi-seed
endpoint solve and the flip classification. warm_sample_solves_per_s counts
the samples the paths need (not the padding); paths_per_s counts paths.

Baseline (same run, same machine): a per-path Python loop over the same
jitted single-path function ``check_path`` -> baseline_ratio = batched paths/s
over looped paths/s. For cold IK a second baseline: the same algorithm
(same seeds, iterations, damping, saturation) one target at a time with
MuJoCo's C kinematics (mj_kinematics + mj_jacSite) and NumPy
(cold_baseline_ratio).

Escalation (``FeasibilityConfig.escalate``, issue #18): every batch is run
twice in the same process on the same inputs, first round only ("before")
and with the failures escalated ("after"); the figures carry both
throughputs, the cost (1 - after / before) and the acceptance rates with
95 % Clopper-Pearson and Wilson intervals: random reachable targets, the
feasible-by-construction paths, and unreachable targets (1.2 m from the
shoulder, every one beyond reach: must stay 0 %).

Peer: where ``torch`` and ``pytorch_kinematics`` are installed (the
``peer`` extra), its batched ``PseudoInverseIK`` solves the largest cold
batch's targets on the same FR3 (``peer_chain``: our chain's frames, our
margin limits) from our own seeds, with our tolerances and dtype; a target
counts as accepted only by our post-solve checks (``feasibility.sample_checks``
on any retry: tolerances by our FK, margin limits, workspace,
self-collision). The figures carry its solves/s, acceptance and the ratio to
ours at the same batch in the same run (``PEER_RECIPES``); otherwise the peer
is reported as skipped with the reason (neither is a dependency).

PyRoki's published figure is printed for scale only: it was measured on a
different GPU (RTX 4090) with a different recipe.

Library use: ``summarize(run(Config(quick=True)))``, ``print_report``,
``plot``; ``main(argv)`` is ``knowbody bench feasibility``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import knowbody_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from knowbody_jax.studies import common as C

NAME = "bench_feasibility"
# FACTS.md, "Peers' figures": for context only (other GPU, other recipe)
PYROKI_FIGURE = ("PyRoki batched IK, Franka, RTX 4090: about 67 000 solves/s at batch 2000 "
                 "(64 seeds x 6 LM steps, then the best 4 x 10 more); cuRobo about 40 000/s")



def _block(x):
    return jax.block_until_ready(x)


# --------------------------------------------------------------------- data
def reachable_targets(chain, arm, n, seed, cfg):
    """n flange targets (R (n,3,3), p (n,3)) of in-limit, collision-free
    configurations with the tip inside the workspace box."""
    from knowbody_jax import kinematics as kin

    @jax.jit
    def cand(key):
        qs = kin.random_configurations(key, chain, 4 * n, cfg.joint_limit_margin + 0.01)
        R, p, d = jax.vmap(lambda q: kin.tip_and_distance(arm, q))(qs)
        return R, p, d

    R, p, d = (np.asarray(x) for x in cand(jax.random.key(seed)))
    lo, hi = np.array(cfg.workspace_lo), np.array(cfg.workspace_hi)
    ok = (d >= cfg.collision_margin + 0.005) & np.all((p >= lo + 0.01) & (p <= hi - 0.01), axis=1)
    idx = np.flatnonzero(ok)[:n]
    if len(idx) < n:  # pragma: no cover - 4x oversampling keeps ~3x
        idx = np.resize(idx, n)
    return R[idx], p[idx]


def smooth_paths(chain, arm, n, seed, W, per_segment, cfg, n_dense=640, stats=None):
    """n paths of W waypoints on smooth in-limit joint random walks (FK),
    with the waypoints placed so that every straight segment needs at most
    ``per_segment`` samples at the config's spacing (about W * per_segment
    samples a path: the chord is a little shorter than the walked arc)."""
    from knowbody_jax import geometry as geo
    from knowbody_jax import kinematics as kin

    if n > 8192:  # big batches repeat 8192 distinct paths (the work per lane is the same)
        q0, p, quat = smooth_paths(chain, arm, 8192, seed, W, per_segment, cfg, n_dense, stats)
        reps = -(-n // 8192)
        return tuple(np.concatenate([x] * reps)[:n] for x in (q0, p, quat))
    rng = np.random.default_rng(seed)
    m = 2 * n
    lo, hi = np.asarray(chain.q_min) + 0.15, np.asarray(chain.q_max) - 0.15
    q = np.asarray(kin.random_configurations(jax.random.key(seed), chain, m, 0.4)).astype(float)
    v = rng.normal(size=(m, chain.nq)) * 0.01
    dense = np.empty((m, n_dense, chain.nq))
    for k in range(n_dense):  # smooth walk: low-pass velocity, reflected at the limits
        v = 0.9 * v + 0.1 * rng.normal(size=v.shape) * 0.02
        q = q + v
        flip = (q < lo) | (q > hi)
        v = np.where(flip, -v, v)
        q = np.clip(q, lo, hi)
        dense[:, k] = q

    @jax.jit
    def fk(qs):
        R, p, d = jax.vmap(lambda x: kin.tip_and_distance(arm, x))(qs)
        return jax.vmap(geo.mat_to_quat)(R), p, d

    quat, p, d = (np.asarray(x) for x in fk(jnp.asarray(dense.reshape(-1, chain.nq), chain.dtype)))
    quat, p, d = quat.reshape(m, n_dense, 4), p.reshape(m, n_dense, 3), d.reshape(m, n_dense)
    # knots: the first dense point whose straight chord from the previous knot
    # needs >= per_segment - 0.5 samples (dense steps are ~0.1 sample apart)
    knots = np.full((m, W), n_dense - 1)
    count = np.zeros(m, int)
    last_p, last_q = p[:, 0].copy(), quat[:, 0].copy()
    rows = np.arange(m)
    for k in range(1, n_dense):
        dpk = np.linalg.norm(p[:, k] - last_p, axis=-1)
        ang = 2 * np.arccos(np.clip(np.abs(np.sum(quat[:, k] * last_q, -1)), 0, 1))
        hit = (np.maximum(dpk / cfg.max_translation, ang / cfg.max_rotation) >= per_segment - 0.5) & (count < W)
        knots[rows[hit], count[hit]] = k
        last_p[hit], last_q[hit] = p[hit, k], quat[hit, k]
        count += hit
    ok = count == W  # the walk was long enough for W segments
    wlo, whi = np.array(cfg.workspace_lo) + 0.02, np.array(cfg.workspace_hi) - 0.02
    ok &= np.all(d >= cfg.collision_margin + 0.02, axis=1) & np.all((p >= wlo) & (p <= whi), axis=(1, 2))
    cand = np.flatnonzero(ok)
    rows_c = np.arange(len(cand))[:, None]
    p_wp, quat_wp = p[cand][rows_c, knots[cand]], quat[cand][rows_c, knots[cand]]
    # the checker samples straight chords between the knots, which are not
    # the FK of the walk: keep only the paths with a witness (below)
    walk = path_witness(chain, arm, dense[cand], knots[cand], p_wp, quat_wp, cfg)
    wit = walk | tracked_witness(chain, dense[cand, 0], p_wp, quat_wp, ~walk, cfg)
    if stats is not None:
        stats.update({"candidates": int(len(cand)), "walk_witnessed": int(walk.sum()),
                      "tracker_witnessed": int((wit & ~walk).sum()), "witnessed": int(wit.sum()),
                      "no_witness": int(len(cand) - wit.sum())})
    idx = np.flatnonzero(wit)[:n]
    if len(idx) < n:  # pragma: no cover
        idx = np.resize(idx, n)
    return dense[cand[idx], 0], p_wp[idx], quat_wp[idx]


def witness_config(cfg):
    """A much stronger tracker than the benchmarked one (4 continuation
    substeps of 8 LM steps a sample, escalation on): a path it passes has a
    joint path through every sample that passed the checker's checks. Its
    escalation stays the one-stage escalation the set was built with
    (``escalation_posture`` off), so that the construction set does not
    depend on the checker's second stage that the benchmark measures."""
    return dataclasses.replace(cfg, path_iterations=8, path_substeps=4, escalate=True, escalation_posture=False)


def tracked_witness(chain, q0, p_wp, quat_wp, need, cfg):
    """``witness_config``'s verdict on the paths flagged ``need`` (others
    False), in one batch padded to a power of two."""
    from knowbody_jax import feasibility as F

    out = np.zeros(len(q0), bool)
    idx = np.flatnonzero(need)
    if not len(idx):
        return out
    take = np.resize(idx, 1 << int(np.ceil(np.log2(len(idx)))))
    dt = chain.dtype
    eye, zero = jnp.eye(3, dtype=dt), jnp.zeros(3, dt)
    res = F.check_paths_core(chain, jnp.asarray(q0[take], dt), eye, zero, False, jnp.asarray(p_wp[take], dt),
                             jnp.asarray(quat_wp[take], dt), jnp.ones(p_wp[take].shape[:2], bool),
                             config=witness_config(cfg))
    out[idx] = np.asarray(res.path_feasible)[:len(idx)]
    return out


WITNESS_ITERATIONS = 32
WITNESS_MAX_STEP = None  # rad; None: the checker's own max_joint_step


def path_witness(chain, arm, dense, knots, p_wp, quat_wp, cfg, chunk=256):
    """Which paths are feasible by construction: for every sample target the
    checker solves (``feasibility.path_sample_targets`` from the walk's first
    configuration, chords between the knots), a joint configuration solved
    from the walk's configuration at the same fraction of the segment
    (``WITNESS_ITERATIONS`` LM steps, an independent seed: not the checker's
    sample-to-sample tracking) that passes the checker's own sample checks
    (converged, inside the margin limits, in the workspace, capsule distance
    >= margin), each within the checker's ``max_joint_step`` of the previous
    sample's (the start's for the first). dense (m, n_dense, nq) walks, knots (m, W) dense
    indices of the waypoints; returns (m,) bool."""
    from knowbody_jax import feasibility as F
    from knowbody_jax import kinematics as kin

    W, S = p_wp.shape[1], cfg.max_samples
    max_step = cfg.max_joint_step if WITNESS_MAX_STEP is None else WITNESS_MAX_STEP
    m_ = cfg.joint_limit_margin
    lo, hi = arm.q_min + m_, arm.q_max - m_
    kk = jnp.arange(W * S)
    w_of, s_of = kk // S, kk % S

    def one(walk, kn, pw, qw):
        R_s, p_s, valid, n = F.path_sample_targets(arm, walk[0], pw, qw, jnp.ones(W, bool), cfg)
        a = jnp.where(w_of == 0, 0, kn[jnp.maximum(w_of - 1, 0)])
        b = kn[w_of]
        t = jnp.clip((s_of + 1.0) / jnp.maximum(n[w_of], 1.0), 0.0, 1.0)
        seeds = walk[jnp.round(a + t * (b - a)).astype(jnp.int32)]
        q = jax.vmap(lambda q_i, R, p: kin.lm_iterations(arm, q_i, R, p, lo, hi, WITNESS_ITERATIONS, cfg))(
            seeds, R_s, p_s)
        conv, _, in_lim, in_ws, dist, _, _, _ = jax.vmap(lambda x, R, p: F.sample_checks(arm, x, R, p, cfg))(
            q, R_s, p_s)
        good = conv & in_lim & in_ws & (dist >= cfg.collision_margin)
        last = jax.lax.cummax(jnp.where(valid, kk, -1))
        prev = jnp.concatenate([jnp.full((1,), -1, last.dtype), last[:-1]])
        q_prev = jnp.where((prev >= 0)[:, None], q[jnp.maximum(prev, 0)], walk[0][None, :])
        dq = jnp.max(jnp.abs(q - q_prev), axis=-1)
        return jnp.all(jnp.where(valid, good & (dq <= max_step), True)) & jnp.all(n <= S)

    f = jax.jit(jax.vmap(one))
    out = []
    for i in range(0, len(dense), chunk):
        sl = slice(i, i + chunk)
        out.append(np.asarray(f(*(jnp.asarray(x[sl], chain.dtype) if x.dtype.kind == "f" else jnp.asarray(x[sl])
                                  for x in (dense, knots, p_wp, quat_wp)))))
    return np.concatenate(out) if out else np.zeros(0, bool)


# ------------------------------------------------------------ NumPy baseline
class MujocoDLS:
    """The cold solve of ``feasibility.cold_solve`` one target at a time with
    MuJoCo's C kinematics and NumPy: same seeds (q0 + Halton), iterations,
    damping (lambda_0 + |e|^2 / 2), trust region, saturated steps with pinned
    joints, and the same post-solve checks (NumPy capsule distances)."""

    def __init__(self, chain, cfg):
        import mujoco

        from knowbody_jax import kinematics as kin
        from knowbody_jax.sim.assets import cached_model

        self.mj = mujoco
        self.model = cached_model()
        self.data = mujoco.MjData(self.model)
        self.cfg = cfg
        self.site = self.model.site(cfg.site).id
        self.jnt_adr = [self.model.jnt_qposadr[self.model.joint(n).id] for n in chain.joint_names]
        self.dof_adr = [self.model.jnt_dofadr[self.model.joint(n).id] for n in chain.joint_names]
        m = cfg.joint_limit_margin
        self.lo, self.hi = np.asarray(chain.q_min, float) + m, np.asarray(chain.q_max, float) - m
        self.halton = kin.halton(cfg.n_seeds - 1, chain.nq)
        self.body = [self.model.body(n).id for n in chain.body_names]
        self.cap_body = np.array([self.body[b] for b in chain.cap_body])
        self.c0, self.c1 = np.asarray(chain.cap_p0, float), np.asarray(chain.cap_p1, float)
        self.rad = np.asarray(chain.cap_radius, float)
        self.pi, self.pj = np.asarray(chain.pair_i), np.asarray(chain.pair_j)
        self.jacp = np.zeros((3, self.model.nv))
        self.jacr = np.zeros((3, self.model.nv))

    def _fk(self, q):
        d = self.data
        d.qpos[self.jnt_adr] = q
        self.mj.mj_kinematics(self.model, d)
        return d.site_xmat[self.site].reshape(3, 3).copy(), d.site_xpos[self.site].copy()

    def _jac(self):
        self.mj.mj_comPos(self.model, self.data)
        self.mj.mj_jacSite(self.model, self.data, self.jacp, self.jacr, self.site)
        return np.vstack([self.jacp[:, self.dof_adr], self.jacr[:, self.dof_adr]])

    @staticmethod
    def _log(R):
        c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
        th = np.arccos(c)
        v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        if th < 1e-6:
            return 0.5 * v
        if np.pi - th < 1e-4:  # near pi: axis from the symmetric part
            A = (R + np.eye(3)) / 2
            ax = A[np.argmax(np.diag(A))]
            ax = ax / np.linalg.norm(ax)
            return th * ax * (np.sign(ax @ v) or 1.0)
        return th / (2 * np.sin(th)) * v

    def _min_distance(self):
        d = self.data
        R = d.xmat[self.cap_body].reshape(-1, 3, 3)
        p = d.xpos[self.cap_body]
        w0 = p + np.einsum("cij,cj->ci", R, self.c0)
        w1 = p + np.einsum("cij,cj->ci", R, self.c1)
        out = np.inf
        for i, j in zip(self.pi, self.pj):
            p0, p1, q0, q1 = w0[i], w1[i], w0[j], w1[j]
            d1, d2, r = p1 - p0, q1 - q0, p0 - q0
            a, e, b, c, f = d1 @ d1, d2 @ d2, d1 @ d2, d1 @ r, d2 @ r
            den = a * e - b * b
            s = np.clip((b * f - c * e) / den, 0, 1) if den > 1e-12 * (a * e + 1e-12) else 0.0
            t = (b * s + f) / max(e, 1e-12)
            if t < 0:
                s, t = np.clip(-c / max(a, 1e-12), 0, 1), 0.0
            elif t > 1:
                s, t = np.clip((b - c) / max(a, 1e-12), 0, 1), 1.0
            out = min(out, np.linalg.norm(p0 + d1 * s - q0 - d2 * t) - self.rad[i] - self.rad[j])
        return out

    def solve(self, q0, R_t, p_t):
        cfg, lo, hi = self.cfg, self.lo, self.hi
        seeds = np.vstack([np.clip(q0, lo, hi), lo + self.halton * (hi - lo)])
        best = (False, np.inf, None)
        for q in seeds:
            q, out = q.copy(), np.zeros(len(q), bool)
            for _ in range(cfg.ik_iterations):
                R, p = self._fk(q)
                J = self._jac()
                e = np.r_[p_t - p, self._log(R_t @ R.T)]
                g = J.T @ e
                Jm = np.where(out[None, :], 0.0, J)
                lam = cfg.damping + 0.5 * e @ e
                dq = Jm.T @ np.linalg.solve(Jm @ Jm.T + lam * np.eye(6), e)
                dq *= min(1.0, cfg.max_iteration_step / max(np.abs(dq).max(), 1e-30))
                room = np.where(dq > 0, hi - q, lo - q)
                with np.errstate(divide="ignore", invalid="ignore"):
                    ratio = np.where(dq != 0, room / dq, np.inf)
                q_new = np.clip(q + np.clip(ratio.min(), 0, 1) * dq, lo, hi)
                at_hi, at_lo = q_new >= hi - 1e-9, q_new <= lo + 1e-9
                out = (at_hi & ((dq > 0) | (out & (g > 0)))) | (at_lo & ((dq < 0) | (out & (g < 0))))
                q = q_new
            R, p = self._fk(q)
            pe, re = np.linalg.norm(p_t - p), np.linalg.norm(self._log(R_t @ R.T))
            in_ws = np.all((p >= cfg.workspace_lo) & (p <= cfg.workspace_hi))
            ok = pe <= cfg.tol_pos and re <= cfg.tol_rot and in_ws and self._min_distance() >= cfg.collision_margin
            score = max(pe / cfg.tol_pos, re / cfg.tol_rot) + (0.0 if ok else 1e6)
            if score < best[1]:
                best = (ok, score, q)
        return best[0], best[2]


# ------------------------------------------------------------ acceptance
def rate(ok) -> dict:
    """Acceptance of a boolean array: k / n with 95 % Clopper-Pearson and
    Wilson intervals."""
    from knowbody_jax.studies.calibration_sweep import clopper_pearson, wilson

    ok = np.asarray(ok, bool).reshape(-1)
    k, n = int(ok.sum()), int(ok.size)
    return {"accepted": k, "n": n, "rate": k / n if n else None, "clopper_pearson_95": list(clopper_pearson(k, n)),
            "wilson_95": list(wilson(k, n))}


def unreachable_targets(arm, R_t, p_t):
    """The targets' orientations at 1.2 m from the first joint's anchor along
    the same direction: beyond the arm's reach (``feasibility.reach_bound``
    is below 0.9 m for the FR3), so none may be accepted."""
    from knowbody_jax import feasibility as F

    o = np.asarray(F.reach_bound(arm)[0], float)
    u = np.asarray(p_t, float) - o
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return R_t, (o + 1.2 * u).astype(np.asarray(p_t).dtype)


def _interleaved(calls: dict, repeats: int = 5) -> tuple[dict, dict]:
    """Best-of-``repeats`` wall time of each (compiled, args) in ``calls``,
    the calls interleaved round by round (a shared machine's load then
    falls on both sides alike), after one warm-up call each; returns
    ({name: seconds}, {name: last output})."""
    out = {k: _block(c(*a)) for k, (c, a) in calls.items()}
    best = {k: np.inf for k in calls}
    for _ in range(repeats):
        for k, (c, a) in calls.items():
            t0 = time.perf_counter()
            out[k] = _block(c(*a))
            best[k] = min(best[k], time.perf_counter() - t0)
    return best, out


# ------------------------------------------------------------------ the peer
#: The peer's recipes, all from the same seeds (ours: q0 then Halton,
#: ``kinematics.seeds``, passed as its ``retry_configs``), the same
#: tolerances and our margin limits as its chain's limits. "matched": our
#: first round's budget (``ik_iterations`` steps a seed), its defaults
#: otherwise (lr 1, LM damping 0.1, limits enforced after the solve by 2 pi
#: wrapping, clamping and 10 clamped refinement steps); the headline.
#: "peer_defaults": its default 50 iterations.
PEER_RECIPES = ("matched", "peer_defaults")
PEER_PROBE = 64  # targets of the CPU thread-count probe


def peer_chain(chain, site: str = "flange", dtype=None, device: str = "cpu", limit_margin: float = 0.0):
    """A ``pytorch_kinematics.SerialChain`` of ``chain`` from its root to the
    site ``site``: the same body offsets, hinge axes and anchors and site
    pose that ``Chain.from_mjmodel`` read from our compiled MJCF, with joint
    limits [q_min + limit_margin, q_max - limit_margin] (the limits its
    solver enforces). Built from the peer's public frame classes, not its
    MJCF reader: pytorch_kinematics 0.10.0's reader fails on mujoco 4.x
    models (its joint-type map is keyed by the mjtJoint enum, which mujoco
    4 returns as a plain int). dtype: a torch dtype (default: the chain's)."""
    import pytorch_kinematics as pk
    import torch
    from pytorch_kinematics import frame as pkf

    dtype = dtype or {"float32": torch.float32, "float64": torch.float64}[np.dtype(chain.dtype).name]
    s = chain.site_index(site)
    lo = np.asarray(chain.q_min, float) + limit_margin
    hi = np.asarray(chain.q_max, float) - limit_margin

    def tf(pos, quat=None):  # quat wxyz, as MuJoCo's and the peer's
        return pk.Transform3d(pos=np.asarray(pos, float), rot=None if quat is None else np.asarray(quat, float),
                              dtype=dtype)

    path, b = [], chain.site_body[s]
    while b >= 0:
        path.append(b)
        b = chain.body_parent[b]
    root = parent = pkf.Frame("world", link=pkf.Link("world"), joint=pkf.Joint(dtype=dtype))
    for b in reversed(path):
        name, k = chain.body_names[b], chain.body_q[b]
        if k >= 0:
            joint = pkf.Joint(chain.joint_names[k], offset=tf(chain.jnt_pos[b]), joint_type="revolute",
                              axis=np.asarray(chain.jnt_axis[b], float), dtype=dtype, limits=(lo[k], hi[k]))
        else:
            joint = pkf.Joint(f"{name}_fixed", dtype=dtype)
        frame = pkf.Frame(name, link=pkf.Link(name, offset=tf(chain.body_pos[b], chain.body_quat[b])), joint=joint)
        parent.children = parent.children + [frame]
        parent = frame
    parent.children = parent.children + [pkf.Frame(site, link=pkf.Link(site, tf(chain.site_pos[s], chain.site_quat[s])),
                                                   joint=pkf.Joint(f"{site}_fixed", dtype=dtype))]
    serial = pk.SerialChain(pk.Chain(root, dtype=dtype), site, dtype=dtype)
    if tuple(serial.get_joint_parameter_names()) != tuple(chain.joint_names):  # pragma: no cover
        raise ValueError(f"peer joint order {serial.get_joint_parameter_names()} != {chain.joint_names}")
    return serial.to(device=device)


def peer_pytorch_kinematics(chain, arm, R_t, p_t, cfg, q0, repeats: int = 2, recipes=PEER_RECIPES) -> dict:
    """``pytorch_kinematics.PseudoInverseIK`` (batched over targets and
    retries) on the same flange targets R_t (B, 3, 3), p_t (B, 3), from our
    seeds (``kinematics.seeds(q0, ...)``, cfg.n_seeds of them), with our
    tolerances, in the chain's dtype, on CUDA where torch sees one (else the
    CPU); ``PEER_RECIPES`` says the budgets. Acceptance is ours, not the
    peer's: a target is accepted when any of its retries' solutions passes
    ``feasibility.sample_checks`` (our FK: <= tol_pos and <= tol_rot at the
    flange, inside the margin limits, in the workspace, capsule distance >=
    collision_margin), which is ``cold_solve``'s rule. The arm must be the
    chain's ``cfg.site`` without attachment (the benchmark's). Time: best of
    ``repeats`` solves after a warm-up; on the CPU at torch's thread count or
    at one thread, whichever solved a probe (the first ``PEER_PROBE``
    targets, first recipe) faster (both probe times reported). Skipped (with the reason) when torch
    or pytorch_kinematics is not installed; a failure inside it is
    reported, never raised."""
    try:
        import pytorch_kinematics as pk
        import torch
    except ImportError as exc:
        return {"status": "skipped", "reason": f"not installed: {exc.name or exc}"}
    try:
        from importlib.metadata import version

        from knowbody_jax import feasibility as F
        from knowbody_jax import kinematics as kin

        dev = "cuda" if torch.cuda.is_available() else "cpu"
        serial = peer_chain(chain, cfg.site, device=dev, limit_margin=cfg.joint_limit_margin)
        tdt = serial.dtype
        m = cfg.joint_limit_margin
        seeds = np.asarray(kin.seeds(jnp.asarray(q0, chain.dtype), arm.q_min + m, arm.q_max - m, cfg.n_seeds))
        R_t, p_t = np.asarray(R_t), np.asarray(p_t)
        B = len(p_t)
        H = np.tile(np.eye(4), (B, 1, 1))
        H[:, :3, :3], H[:, :3, 3] = R_t, p_t
        goal = pk.Transform3d(matrix=torch.tensor(H, dtype=tdt, device=dev), dtype=tdt, device=dev)

        @jax.jit
        def ours(q, R, p):  # (B, K, nq) -> accepted (B, K), pos_err, rot_err
            def one(x, R_, p_):
                conv, _, in_lim, in_ws, dist, pe, re, clear = F.sample_checks(arm, x, R_, p_, cfg)
                return conv & in_lim & in_ws & (dist >= cfg.collision_margin) & clear, pe, re
            return jax.vmap(jax.vmap(one, (0, None, None)))(q, R, p)

        def summary(ik, best, sol):
            qs = sol.solutions.detach().cpu().numpy()  # (B, K, nq)
            ok_k, pe, re = (np.asarray(x) for x in ours(jnp.asarray(qs, chain.dtype), jnp.asarray(R_t, chain.dtype),
                                                         jnp.asarray(p_t, chain.dtype)))
            ok = ok_k.any(axis=1)
            # the retry our rule would return: accepted first, then the smallest normalised residual
            score = np.maximum(pe / cfg.tol_pos, re / cfg.tol_rot) + np.where(ok_k, 0.0, 1e6)
            k = np.argmin(np.where(np.isfinite(score), score, np.inf), axis=1)
            pe_b, re_b = pe[np.arange(B), k], re[np.arange(B), k]
            peer_conv = sol.converged_any.detach().cpu().numpy()
            return {"max_iterations": ik.max_iterations, "iterations_run": int(sol.iterations),
                    "solves_per_s": B / best, "seconds": best, "acceptance": rate(ok),
                    "peer_converged_rate": float(peer_conv.mean()),
                    "peer_converged_not_accepted": int((peer_conv & ~ok).sum()),
                    "pos_err_p50_m": float(np.percentile(pe_b, 50)), "pos_err_p99_m": float(np.percentile(pe_b, 99)),
                    "rot_err_p50_rad": float(np.percentile(re_b, 50)),
                    "rot_err_p99_rad": float(np.percentile(re_b, 99))}

        budgets = {"matched": {"max_iterations": cfg.ik_iterations}, "peer_defaults": {}}

        def timed(ik, goal, repeats):  # (best seconds, last solution); the first solve is the warm-up
            best = np.inf
            for i in range(repeats + 1):
                if dev == "cuda":
                    torch.cuda.synchronize()
                t0 = time.perf_counter()
                sol = ik.solve(goal)
                if dev == "cuda":
                    torch.cuda.synchronize()
                if i:
                    best = min(best, time.perf_counter() - t0)
            return best, sol

        def make(name):
            return pk.PseudoInverseIK(serial, retry_configs=torch.tensor(seeds, dtype=tdt, device=dev),
                                      pos_tolerance=cfg.tol_pos, rot_tolerance=cfg.tol_rot, **budgets[name])

        # CPU: torch's own thread count or one thread, whichever solves a probe of the first
        # PEER_PROBE targets faster (on a loaded machine OpenMP's barriers can cost more than the
        # second thread gives); that count is kept for every recipe
        threads0 = torch.get_num_threads()
        probe = {}
        try:
            if dev != "cuda" and threads0 > 1:
                n = min(B, PEER_PROBE)
                goal_p = pk.Transform3d(matrix=torch.tensor(H[:n], dtype=tdt, device=dev), dtype=tdt, device=dev)
                for nt in (threads0, 1):
                    torch.set_num_threads(nt)
                    probe[nt] = timed(make(recipes[0]), goal_p, 1)[0]
                torch.set_num_threads(min(probe, key=probe.get))
            threads = torch.get_num_threads()
            out = {name: summary(ik, *timed(ik, goal, repeats)) for name in recipes for ik in (make(name),)}
        finally:
            torch.set_num_threads(threads0)
        head = out[recipes[0]]
        return {"status": "measured", "package": f"pytorch_kinematics {version('pytorch-kinematics')}",
                "torch": torch.__version__, "device": dev, "torch_threads": threads,
                "probe_seconds_by_torch_threads": {str(nt): s for nt, s in probe.items()},
                "dtype": str(tdt).removeprefix("torch."), "seeds": int(len(seeds)), "headline": recipes[0],
                "solves_per_s": head["solves_per_s"], "acceptance": head["acceptance"],
                "recipe": (f"PseudoInverseIK from our {len(seeds)} seeds (retry_configs), "
                           f"{head['max_iterations']} iterations, lr 1, LM damping 0.1, limits = our margin limits "
                           "(enforced after the solve: wrap, clamp, 10 clamped refinement steps); accepted by our "
                           "checks on any retry"),
                "recipes": out}
    except Exception as exc:  # the peer never breaks the benchmark
        return {"status": "failed", "reason": f"{type(exc).__name__}: {exc}"[:300]}


# ---------------------------------------------------------------- command line
def build_parser():
    p = argparse.ArgumentParser(
        prog=NAME,
        description="Endpoint IK solves/s and sampled-path checks/s, batched (jit + vmap) vs a per-path "
                    "Python loop over the same jitted single-path function (and MuJoCo + NumPy for cold IK).",
    )
    C.add_quick(p, "batch 64 only, 8 baseline problems (< 1 min on 2 CPU cores)")
    p.add_argument("--cold-sizes", type=int, nargs="+", help="cold IK batch sizes (default 1024 10240 102400 on an "
                   "accelerator, 1024 10240 on the CPU; quick 64)")
    p.add_argument("--path-sizes", type=int, nargs="+",
                   help="path batch sizes (default 1024 10240; CPU 1024; quick 64)")
    p.add_argument("--baseline-n", type=int, help="problems in each baseline loop (default 32; quick 8)")
    p.add_argument("--seeds", type=int, default=16, help="cold IK seeds (q0 + Halton; default %(default)s)")
    p.add_argument("--ik-iterations", type=int, default=16, help="LM iterations per seed (default %(default)s)")
    p.add_argument("--path-iterations", type=int, default=3, help="LM iterations per path sample (default %(default)s)")
    p.add_argument("--waypoints", type=int, default=8, help="waypoints per path (default %(default)s)")
    p.add_argument("--per-segment", type=int, default=25,
                   help="samples a segment needs at most (default %(default)s: about 200 a path)")
    p.add_argument("--unroll", choices=("auto", "on", "off"), default="off",
                   help="unroll the per-sample LM loop in the path scan (auto: on accelerators; default off)")
    p.add_argument("--float64", action="store_true", help="run in float64 (default float32)")
    p.add_argument("--feasible-only", action="store_true",
                   help="time path batches made only of paths found feasible in a first pass (so the batch-level "
                        "cond skips the cold solves: isolates the sequential path solve)")
    p.add_argument("--only", choices=("cold", "paths"), help="run one half only (its baseline too)")
    p.add_argument("--no-peer", action="store_true", help="skip the pytorch_kinematics peer even where installed")
    C.add_seed(p)
    C.add_output(p, NAME)
    return p


# ------------------------------------------------ library: config, run, report
@dataclasses.dataclass(frozen=True)
class Config:
    """The benchmark's settings (the command-line flags); None = the default
    for ``quick`` and the backend."""

    quick: bool = False
    cold_sizes: tuple | None = None  # (1024 10240 102400 accelerator; 1024 10240 CPU; quick 64)
    path_sizes: tuple | None = None  # (1024 10240; CPU 1024; quick 64)
    baseline_n: int | None = None  # 32; quick 8
    seeds: int = 16
    ik_iterations: int = 16
    path_iterations: int = 3
    waypoints: int = 8
    per_segment: int = 25
    unroll: str = "off"  # "auto", "on", "off"
    float64: bool = False
    feasible_only: bool = False
    only: str | None = None  # "cold" or "paths"
    seed: int = 0
    no_peer: bool = False  # skip the pytorch_kinematics peer


def run(config: Config = Config(), progress=None) -> C.StudyResult:
    """Cold IK and path-feasibility throughput with their baselines (module docstring)."""
    args = config
    prog = progress if progress is not None else C.NullProgress()
    if args.float64:
        jax.config.update("jax_enable_x64", True)
    from knowbody_jax import feasibility as F
    from knowbody_jax import kinematics as kin
    from knowbody_jax.sim.assets import default_chain

    accel = jax.default_backend() != "cpu"
    cold_sizes = list(args.cold_sizes or ([64] if args.quick else ([1024, 10240, 102400] if accel else [1024, 10240])))
    path_sizes = list(args.path_sizes or ([64] if args.quick else ([1024, 10240] if accel else [1024])))
    cold_sizes = [] if args.only == "paths" else cold_sizes
    path_sizes = [] if args.only == "cold" else path_sizes
    nb = args.baseline_n or (8 if args.quick else 32)
    dtype_name = "float64" if args.float64 else "float32"
    chain = default_chain(dtype_name=dtype_name)
    dt = chain.dtype
    device = C.device_line()

    cold_cfg = F.FeasibilityConfig(n_seeds=args.seeds, ik_iterations=args.ik_iterations)
    path_cfg = F.FeasibilityConfig(n_seeds=args.seeds, ik_iterations=args.ik_iterations,
                                   path_iterations=args.path_iterations, max_translation=0.005,
                                   max_rotation=0.03, max_samples=32,
                                   unroll_path_iterations={"auto": None, "on": True, "off": False}[args.unroll])
    # the same settings without the escalation: the "before" of every batch
    before_cfg = dataclasses.replace(cold_cfg, escalate=False)
    path_before = dataclasses.replace(path_cfg, escalate=False)
    eye, zero = jnp.eye(3, dtype=dt), jnp.zeros(3, dt)
    arm = kin.arm_from_chain(chain, eye, zero)
    q_ready = jnp.asarray(kin.FR3_READY, dt)
    figures: dict = {"device": device, "machine": C.machine(), "dtype": dtype_name, "cold": [], "paths": [],
                     "peer": {"status": "skipped", "reason": "--no-peer" if args.no_peer else "cold half not run"}}

    cold_base = best_cold = None
    if cold_sizes:
        # ------------------------------------------------------------ cold IK
        for B in cold_sizes:
            R_t, p_t = reachable_targets(chain, arm, B, args.seed + B, cold_cfg)
            R_t, p_t = jnp.asarray(R_t, dt), jnp.asarray(p_t, dt)
            row = {"batch": B}
            comps, t_comp = {}, {}
            for tag, cfg in (("before", before_cfg), ("after", cold_cfg)):
                t0 = time.perf_counter()
                comps[tag] = (F.solve_ik_batch.lower(chain, q_ready, R_t, p_t, eye, zero, config=cfg).compile(),
                              (chain, q_ready, R_t, p_t, eye, zero))
                t_comp[tag] = time.perf_counter() - t0
            times, outs = _interleaved(comps, 3 if B > 4096 else 5)
            for tag in ("before", "after"):
                comp, t_compile, dt_run = comps[tag][0], t_comp[tag], times[tag]
                ok, q, pe, re = (np.asarray(x) for x in outs[tag])
                row[tag] = {"compile_s": t_compile, "solves_per_s": B / dt_run, "success_rate": float(ok.mean()),
                            "acceptance": rate(ok), "pos_err_p50_m": float(np.percentile(pe, 50)),
                            "pos_err_p99_m": float(np.percentile(pe, 99)),
                            "rot_err_p50_rad": float(np.percentile(re, 50)),
                            "rot_err_p99_rad": float(np.percentile(re, 99))}
                if tag == "after":
                    R_u, p_u = unreachable_targets(arm, R_t, p_t)
                    row["unreachable"] = rate(np.asarray(comp(chain, q_ready, R_u, p_u, eye, zero)[0]))
                    # within reach of the bound but under the workspace floor: escalated, still rejected
                    p_f = p_t.at[:, 2].set(-0.3)
                    row["unreachable_below_floor"] = rate(np.asarray(comp(chain, q_ready, R_t, p_f, eye, zero)[0]))
            row.update({k: row["after"][k] for k in ("compile_s", "solves_per_s", "success_rate", "pos_err_p50_m",
                                                      "pos_err_p99_m", "rot_err_p50_rad", "rot_err_p99_rad")})
            row["escalation_cost"] = 1.0 - row["after"]["solves_per_s"] / row["before"]["solves_per_s"]
            figures["cold"].append(row)
            if B == cold_sizes[-1] and not args.no_peer:
                peer = peer_pytorch_kinematics(chain, arm, np.asarray(R_t), np.asarray(p_t), cold_cfg, q_ready)
                peer["batch"] = B
                if peer["status"] == "measured":  # ours at the same batch, same targets, same run
                    peer.update({"ours_solves_per_s": row["after"]["solves_per_s"],
                                 "ours_acceptance": row["after"]["acceptance"],
                                 "ours_over_peer": row["after"]["solves_per_s"] / peer["solves_per_s"],
                                 "ours_before_over_peer": row["before"]["solves_per_s"] / peer["solves_per_s"]})
                figures["peer"] = peer

        # MuJoCo + NumPy baseline, same algorithm
        base = MujocoDLS(chain, cold_cfg)
        R_b, p_b = reachable_targets(chain, arm, nb, args.seed + 7, cold_cfg)
        okb = []
        task = prog.add_task("cold IK baseline (MuJoCo C + NumPy)", total=nb)
        t0 = time.perf_counter()
        for i in range(nb):
            okb.append(base.solve(np.asarray(kin.FR3_READY), R_b[i].astype(float), p_b[i].astype(float))[0])
            prog.advance(task)
        t_base = time.perf_counter() - t0
        cold_base = nb / t_base
        best_cold = max(r["solves_per_s"] for r in figures["cold"])

    loop_paths = ratio = None
    if path_sizes:
        # ------------------------------------------------------------ paths
        for B in path_sizes:
            built: dict = {}
            q0, p, quat = smooth_paths(chain, arm, B, args.seed + 3 * B, args.waypoints, args.per_segment, path_cfg,
                                       stats=built)
            cargs = (chain, jnp.asarray(q0, dt), eye, zero, False, jnp.asarray(p, dt), jnp.asarray(quat, dt),
                     jnp.ones(p.shape[:2], bool))
            row = {"batch": B, "construction": built}
            comps, t_comp = {}, {}
            for tag, cfg in (("before", path_before), ("after", path_cfg)):
                t0 = time.perf_counter()
                comp = F.check_paths_core.lower(*cargs, config=cfg).compile()
                t_comp[tag] = time.perf_counter() - t0
                run_args = cargs
                if args.feasible_only:
                    res = _block(comp(*cargs))
                    keep = np.flatnonzero(np.asarray(res.path_feasible))
                    take = np.resize(keep, B)
                    run_args = (chain, cargs[1][take], eye, zero, False, cargs[5][take], cargs[6][take], cargs[7])
                comps[tag] = (comp, run_args)
            times, outs = _interleaved(comps, 3)
            for tag, cfg in (("before", path_before), ("after", path_cfg)):
                t_compile, dt_run, res = t_comp[tag], times[tag], outs[tag]
                ns = np.asarray(res.n_samples)
                valid = np.asarray(res.status) != 2
                row[tag] = {"compile_s": t_compile, "samples_per_path": float(ns[valid].mean()),
                            "sample_solves_per_s": float(ns[valid].sum() / dt_run), "paths_per_s": B / dt_run,
                            "padded_slots_per_s": B * args.waypoints * cfg.max_samples / dt_run,
                            "feasible_rate": float(np.asarray(res.path_feasible).mean()),
                            "acceptance": rate(np.asarray(res.path_feasible)),
                            "endpoint_acceptance": rate(np.asarray(res.endpoint_reachable)),
                            "invalid_rate": float(1 - valid.mean())}
            row.update({k: row["after"][k] for k in ("compile_s", "samples_per_path", "sample_solves_per_s",
                                                      "paths_per_s", "padded_slots_per_s", "feasible_rate",
                                                      "invalid_rate")})
            row["escalation_cost"] = 1.0 - row["after"]["paths_per_s"] / row["before"]["paths_per_s"]
            figures["paths"].append(row)

        # per-path loop over the same jitted single-path function
        q0, p, quat = smooth_paths(chain, arm, nb, args.seed + 11, args.waypoints, args.per_segment, path_cfg)

        def one(i):
            return F.check_path(chain, jnp.asarray(q0[i], dt), eye, zero, False, jnp.asarray(p[i], dt),
                                jnp.asarray(quat[i], dt), jnp.ones(p.shape[1], bool), config=path_cfg)

        _block(one(0))
        task = prog.add_task("path baseline (loop over jitted check_path)", total=nb)
        t0 = time.perf_counter()
        for i in range(nb):
            _block(one(i))
            prog.advance(task)
        t_loop = time.perf_counter() - t0
        loop_paths = nb / t_loop
        best_paths = max(r["paths_per_s"] for r in figures["paths"])
        ratio = best_paths / loop_paths

    if cold_sizes:
        best_cold_row = max(figures["cold"], key=lambda r: r["solves_per_s"])
        figures.update({
            "ik_solves_per_s": best_cold_row["solves_per_s"],
            "cold_solves_per_s": best_cold_row["solves_per_s"],
            "cold_success_rate": best_cold_row["success_rate"],
            "cold_baseline": "MuJoCo C kinematics + NumPy DLS, one target at a time, same seeds/iterations/saturation",
            "cold_baseline_solves_per_s": cold_base,
            "cold_baseline_success_rate": float(np.mean(okb)),
            "cold_baseline_ratio": best_cold / cold_base,
            "cold_acceptance": best_cold_row["after"]["acceptance"],
            "cold_acceptance_before": best_cold_row["before"]["acceptance"],
            "cold_escalation_cost": best_cold_row["escalation_cost"],
            "unreachable_acceptance": best_cold_row["unreachable"],
            "unreachable_below_floor_acceptance": best_cold_row["unreachable_below_floor"],
        })
    if path_sizes:
        best_path_row = max(figures["paths"], key=lambda r: r["paths_per_s"])
        figures.update({
            "path_checks_per_s": best_path_row["paths_per_s"],
            "paths_per_s": best_path_row["paths_per_s"],
            "warm_sample_solves_per_s": best_path_row["sample_solves_per_s"],
            "baseline": "per-path Python loop over the jitted single-path check_path (same config, same machine)",
            "baseline_paths_per_s": loop_paths,
            "baseline_ratio": ratio,
            "path_acceptance": best_path_row["after"]["acceptance"],
            "path_acceptance_before": best_path_row["before"]["acceptance"],
            "path_escalation_cost": best_path_row["escalation_cost"],
        })
    figures.update({
        "config": {"seeds": args.seeds, "ik_iterations": args.ik_iterations, "path_iterations": args.path_iterations,
                   "waypoints": args.waypoints, "unroll": args.unroll, "feasible_only": args.feasible_only},
        "baseline_n": nb,
        "pyroki_context": PYROKI_FIGURE,
    })
    return C.StudyResult(figures)


def summarize(result: C.StudyResult) -> dict:
    """The figures, JSON-ready (non-finite floats as None)."""
    return C.finite_json(result.figures)


def print_report(summary: dict, con=None) -> None:
    """The cold-IK and path tables and the baseline ratios (from ``summarize``)."""
    from rich.table import Table

    con = con or C.console()
    s = summary
    nb = s["baseline_n"]
    con.print(f"[bold]{NAME}[/] on {s['device']}  ({s['dtype']})")
    if s["cold"]:
        table = Table(title="cold IK (q0 + Halton seeds, saturated LM)")
        for col in ("batch", "compile s", "solves/s", "success", "p50 pos mm", "p99 pos mm", "p99 rot mrad"):
            table.add_column(col, justify="right")
        for row in s["cold"]:
            table.add_row(str(row["batch"]), f"{row['compile_s']:.1f}", f"{row['solves_per_s']:.3g}",
                          f"{row['success_rate']:.4f}", f"{1e3 * row['pos_err_p50_m']:.3g}",
                          f"{1e3 * row['pos_err_p99_m']:.3g}", f"{1e3 * row['rot_err_p99_rad']:.3g}")
        con.print(table)
        con.print(f"cold baseline: {s['cold_baseline_solves_per_s']:.3g} solves/s, success "
                  f"{s['cold_baseline_success_rate']:.3f} on {nb} targets; "
                  f"batched/baseline = {s['cold_baseline_ratio']:.3g}x")
    if s["paths"]:
        c = s["config"]
        table = Table(title=f"path feasibility ({c['waypoints']} waypoints, 5 mm / 0.03 rad samples, "
                            f"{c['path_iterations']} LM steps a sample)")
        for col in ("batch", "compile s", "samples/path", "sample-solves/s", "paths/s", "feasible"):
            table.add_column(col, justify="right")
        for row in s["paths"]:
            table.add_row(str(row["batch"]), f"{row['compile_s']:.1f}", f"{row['samples_per_path']:.0f}",
                          f"{row['sample_solves_per_s']:.3g}", f"{row['paths_per_s']:.3g}",
                          f"{row['feasible_rate']:.3f}")
        con.print(table)
        con.print(f"path baseline: {s['baseline_paths_per_s']:.3g} paths/s (Python loop over jitted check_path, "
                  f"{nb} paths); batched/looped = {s['baseline_ratio']:.3g}x")
    ci = lambda a: (f"{a['accepted']}/{a['n']} = {a['rate']:.4%} (CP95 [{a['clopper_pearson_95'][0]:.4%}, "  # noqa: E731
                    f"{a['clopper_pearson_95'][1]:.4%}])")
    for row in s["cold"]:
        con.print(f"cold batch {row['batch']}: accepted before {ci(row['before']['acceptance'])}, after "
                  f"{ci(row['after']['acceptance'])}; unreachable accepted {ci(row['unreachable'])}; escalation "
                  f"cost {row['escalation_cost']:+.1%} ({row['before']['solves_per_s']:.3g} -> "
                  f"{row['after']['solves_per_s']:.3g} solves/s)")
    for row in s["paths"]:
        con.print(f"paths batch {row['batch']}: feasible before {ci(row['before']['acceptance'])}, after "
                  f"{ci(row['after']['acceptance'])}; escalation cost {row['escalation_cost']:+.1%} "
                  f"({row['before']['paths_per_s']:.3g} -> {row['after']['paths_per_s']:.3g} paths/s)")
    peer = s.get("peer") or {}
    if peer.get("status") == "measured":
        con.print(f"peer {peer['package']} (torch {peer['torch']}, {peer['device']}, {peer['dtype']}, "
                  f"{peer['torch_threads']} torch threads) at batch "
                  f"{peer['batch']}, {peer['recipe']}: {peer['solves_per_s']:.3g} solves/s, accepted "
                  f"{ci(peer['acceptance'])}; ours {peer['ours_solves_per_s']:.3g} solves/s, accepted "
                  f"{ci(peer['ours_acceptance'])}; ours/peer = {peer['ours_over_peer']:.3g}x")
        for name, r in peer["recipes"].items():
            con.print(f"  peer recipe {name} ({r['max_iterations']} iterations, ran {r['iterations_run']}): "
                      f"{r['solves_per_s']:.3g} solves/s, accepted {ci(r['acceptance'])}")
    else:
        con.print(f"peer (pytorch_kinematics): {peer.get('status')} ({peer.get('reason')})")
    con.print(f"[dim]for scale only (another GPU, another recipe): {s['pyroki_context']}[/]")


def plot(result: C.StudyResult, out: str) -> str | None:
    """throughput.png in ``out`` (needs both halves); returns the path or None."""
    s = result.figures
    if not (s["cold"] and s["paths"]):
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out, exist_ok=True)
    best_path_row = max(s["paths"], key=lambda r: r["paths_per_s"])
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
    ax[0].loglog([r["batch"] for r in s["cold"]], [r["solves_per_s"] for r in s["cold"]], "o-", label="batched")
    ax[0].axhline(s["cold_baseline_solves_per_s"], color="gray", ls="--", label="MuJoCo + NumPy loop")
    ax[0].set(xlabel="batch", ylabel="cold solves/s", title="cold IK")
    ax[1].loglog([r["batch"] for r in s["paths"]], [r["sample_solves_per_s"] for r in s["paths"]],
                 "o-", label="batched")
    ax[1].axhline(s["baseline_paths_per_s"] * best_path_row["samples_per_path"], color="gray", ls="--",
                  label="per-path loop")
    ax[1].set(xlabel="batch", ylabel="sample-solves/s", title="path feasibility")
    for a in ax:
        a.legend()
    fig.suptitle(s["device"], fontsize=8)
    fig.tight_layout()
    path = os.path.join(out, "throughput.png")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------- main
def config_from_args(args: argparse.Namespace) -> Config:
    """The ``Config`` of parsed command-line flags."""
    return Config(
        quick=args.quick, cold_sizes=tuple(args.cold_sizes) if args.cold_sizes else None,
        path_sizes=tuple(args.path_sizes) if args.path_sizes else None, baseline_n=args.baseline_n,
        seeds=args.seeds, ik_iterations=args.ik_iterations, path_iterations=args.path_iterations,
        waypoints=args.waypoints, per_segment=args.per_segment, unroll=args.unroll, float64=args.float64,
        feasible_only=args.feasible_only, only=args.only, seed=args.seed, no_peer=args.no_peer)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    con = C.console()
    with C.progress(con) as prog:
        result = run(config_from_args(args), progress=prog)
    summary = summarize(result)
    print_report(summary, con)
    if args.json:
        C.write_json(args.json, summary)
        con.print(f"wrote {args.json}")
    if not args.no_plot:
        path = plot(result, args.out)
        if path:
            con.print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
