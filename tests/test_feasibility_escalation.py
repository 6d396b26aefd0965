"""Escalation of the failures (``FeasibilityConfig.escalate``): hard but
reachable targets and feasible-by-construction paths that a deliberately
weak first round misses are accepted after escalation; unreachable targets
stay rejected; the reach certificate never fires on a reachable target; the
escalated tracker keeps the joints off their limit margins.

Small batches, one padded shape per core (cold: 32 targets; paths: the
(8 paths, 4 waypoints) bucket), float64 as the suite runs.
"""

import dataclasses

import knowbody_jax  # noqa: F401

import jax
import jax.numpy as jnp
import numpy as np
import pytest

#: minutes of spawned workers / full warm-up / large solves: run with `pytest -m slow` (not in the default test command)
pytestmark = pytest.mark.slow

from knowbody_jax import feasibility as F
from knowbody_jax import geometry as geo
from knowbody_jax import kinematics as kin
from knowbody_jax.sim.assets import default_chain

# a weak first round, so that the fixed hard set has misses to escalate
WEAK = F.FeasibilityConfig(n_seeds=2, ik_iterations=6, escalate=False)
ESCALATED = dataclasses.replace(WEAK, escalate=True)
PATH_WEAK = F.FeasibilityConfig(max_samples=16, n_seeds=4, ik_iterations=16, path_iterations=1,
                                max_translation=0.03, max_rotation=0.15, escalate=False)
PATH_ESC = dataclasses.replace(PATH_WEAK, escalate=True)
READY = np.asarray(kin.FR3_READY)


@pytest.fixture(scope="module")
def chain():
    return default_chain()


@pytest.fixture(scope="module")
def arm(chain):
    return kin.arm_from_chain(chain, jnp.eye(3), jnp.zeros(3))


def hard_configs(chain, n, seed):
    """In-limit configurations near the limits and singularities, seed-fixed:
    each joint within 0.03-0.12 rad of its margin limit (side at random),
    or, for a third of them, the elbow stretched (q4 near its upper limit,
    the arm near its reach singularity)."""
    rng = np.random.default_rng(seed)
    m = F.FeasibilityConfig().joint_limit_margin
    lo, hi = np.asarray(chain.q_min) + m, np.asarray(chain.q_max) - m
    q = lo + rng.uniform(0.2, 0.8, (n, chain.nq)) * (hi - lo)
    near = rng.uniform(0.03, 0.12, (n, chain.nq))
    side = rng.random((n, chain.nq)) < 0.5
    pick = rng.random((n, chain.nq)) < 0.4
    q = np.where(pick & side, lo + near, np.where(pick, hi - near, q))
    q[: n // 3, 3] = hi[3] - rng.uniform(0.03, 0.1, n // 3)
    return q


def valid_targets(chain, arm, qs, cfg):
    """(R, p) of the configurations that satisfy every post-solve check
    themselves (in the workspace, collision-free with a margin): reachable by
    construction."""
    R, p, d = jax.vmap(lambda q: kin.tip_and_distance(arm, q))(jnp.asarray(qs))
    R, p, d = np.asarray(R), np.asarray(p), np.asarray(d)
    lo, hi = np.array(cfg.workspace_lo), np.array(cfg.workspace_hi)
    ok = (d >= cfg.collision_margin + 0.005) & np.all((p >= lo + 0.01) & (p <= hi - 0.01), axis=1)
    return R[ok], p[ok]


@pytest.fixture(scope="module")
def hard(chain, arm):
    R, p = valid_targets(chain, arm, hard_configs(chain, 96, 18), WEAK)
    assert len(p) >= 32
    return R[:32], p[:32]


def solve(chain, R, p, cfg):
    eye, zero = jnp.eye(3), jnp.zeros(3)
    return jax.device_get(F.solve_ik_batch(chain, jnp.asarray(READY), jnp.asarray(R), jnp.asarray(p), eye, zero,
                                           config=cfg))


def test_escalation_accepts_every_hard_reachable_target(chain, hard):
    R, p = hard
    ok_w = solve(chain, R, p, WEAK)[0]
    ok_e, q_e, pe_e, re_e = solve(chain, R, p, ESCALATED)
    assert ok_w.mean() < 1.0, "the weak first round should miss some of the hard set"
    assert ok_e.all(), np.flatnonzero(~ok_e)
    # what passed the first time is returned as it was
    first = solve(chain, R, p, WEAK)
    np.testing.assert_array_equal(np.asarray(q_e)[ok_w], np.asarray(first[1])[ok_w])
    # the escalated solutions really reach their targets, inside the margin limits
    Rq, pq = kin.fk_site_batch(chain, jnp.asarray(q_e), "flange")
    assert np.max(np.linalg.norm(np.asarray(pq) - p, axis=1)) <= WEAK.tol_pos
    assert np.all(pe_e <= WEAK.tol_pos) and np.all(re_e <= WEAK.tol_rot)
    m = WEAK.joint_limit_margin
    assert np.all(q_e >= np.asarray(chain.q_min) + m - 1e-9) and np.all(q_e <= np.asarray(chain.q_max) - m + 1e-9)


def test_unreachable_targets_stay_rejected_and_the_reach_bound_is_sound(chain, arm, hard):
    R, p = hard
    o_base = np.asarray(F.reach_bound(arm)[0])
    u = (p - o_base) / np.linalg.norm(p - o_base, axis=1, keepdims=True)
    far = o_base + 1.2 * u  # 1.2 m from the shoulder: beyond the arm's reach, every one of them
    below = p.copy()
    below[:, 2] = -0.5  # under the workspace floor: within reach of nothing valid
    ok_far = solve(chain, R, far, ESCALATED)[0]
    ok_below = solve(chain, R, below, ESCALATED)[0]
    assert not ok_far.any() and not ok_below.any()
    beyond = jax.vmap(F.beyond_reach, in_axes=(None, 0, 0, None))
    assert np.asarray(beyond(arm, jnp.asarray(R), jnp.asarray(far), ESCALATED)).all()
    # sound: never fires on a reachable target (hard set, and random in-limit poses)
    qs = np.array(kin.random_configurations(jax.random.key(3), chain, 512, 0.0))
    Rr, pr = jax.vmap(lambda q: kin.arm_tip(arm, q))(jnp.asarray(qs))
    assert not np.asarray(beyond(arm, jnp.asarray(R), jnp.asarray(p), ESCALATED)).any()
    assert not np.asarray(beyond(arm, Rr, pr, ESCALATED)).any()
    # and it is not vacuous: with the elbow stretched to its limit the wrist
    # anchor comes within 10 cm of the bound (the triangle inequality over
    # the link offsets ignores the right angle between 0.316 m and 0.0825 m)
    _, L = F.reach_bound(arm)
    T = arm.tip_frame - 1
    qs[:, 3] = float(chain.q_max[3])
    Rs, ps = jax.vmap(lambda q: kin.arm_tip(arm, q))(jnp.asarray(qs))
    o = np.asarray(ps) + np.einsum("nij,j->ni", np.asarray(Rs) @ np.asarray(arm.R_tip).T,
                                   np.asarray(arm.anchor[T] - arm.p_tip))
    d = np.linalg.norm(o - o_base, axis=1)
    assert d.max() <= float(L) and float(L) - d.max() < 0.1


def joint_walks(chain, n, seed, W=4):
    """n joint-space paths of W waypoints that are feasible by construction:
    smooth in-limit joint random walks (0.1 rad to 0.25 rad of margin), the
    waypoints their FK, a few samples a segment at PATH_WEAK's spacing."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(chain.q_min) + 0.1, np.asarray(chain.q_max) - 0.1
    q0 = lo + rng.uniform(0.1, 0.9, (n, chain.nq)) * (hi - lo)
    q = q0.copy()
    v = rng.normal(size=q.shape) * 0.02
    ws = []
    for _ in range(W):
        for _ in range(6):
            v = 0.8 * v + 0.2 * rng.normal(size=v.shape) * 0.03
            q = np.clip(q + v, lo, hi)
        ws.append(q.copy())
    qs = np.stack(ws, 1)
    R, p = kin.fk_site_batch(chain, jnp.asarray(qs.reshape(-1, chain.nq)), "flange")
    quat = np.asarray(jax.vmap(geo.mat_to_quat)(R)).reshape(n, W, 4)
    return q0, np.asarray(p).reshape(n, W, 3), quat, qs


@pytest.fixture(scope="module")
def walks(chain, arm):
    q0, p, quat, qs = joint_walks(chain, 64, 5)
    # keep the collision-free, in-workspace ones (both checked along the joint line)
    allq = np.concatenate([q0[:, None], qs], 1)
    t = np.linspace(0.0, 1.0, 9)
    dense = (allq[:, :-1, None, :] * (1 - t)[None, None, :, None] + allq[:, 1:, None, :] * t[None, None, :, None])
    _, pd, d = jax.vmap(lambda x: kin.tip_and_distance(arm, x))(jnp.asarray(dense.reshape(-1, chain.nq)))
    d = np.asarray(d).reshape(len(q0), -1)
    pd = np.asarray(pd).reshape(len(q0), -1, 3)
    wlo, whi = np.array(PATH_WEAK.workspace_lo) + 0.02, np.array(PATH_WEAK.workspace_hi) - 0.02
    ok = np.all(d >= PATH_WEAK.collision_margin + 0.02, axis=1) & np.all((pd >= wlo) & (pd <= whi), axis=(1, 2))
    idx = np.flatnonzero(ok)[:16]
    assert len(idx) == 16
    return q0[idx], p[idx], quat[idx]


def check(chain, q0, p, quat, cfg):
    out = [jax.device_get(F.check_paths(chain, q0[s:s + 8], p[s:s + 8], quat[s:s + 8], config=cfg))
           for s in range(0, len(q0), 8)]
    return jax.tree_util.tree_map(lambda *x: np.concatenate(x), *out)


def test_escalated_tracking_accepts_the_constructed_paths_off_the_margins(chain, walks):
    q0, p, quat = walks
    weak = check(chain, q0, p, quat, PATH_WEAK)
    esc = check(chain, q0, p, quat, PATH_ESC)
    assert weak.path_feasible.mean() < 1.0, "one LM step a sample should lose some of these paths"
    assert esc.path_feasible.all(), np.flatnonzero(~esc.path_feasible)
    assert esc.endpoint_reachable.all()
    # paths the first round passed are returned as they were
    keep = weak.path_feasible
    np.testing.assert_array_equal(esc.q_path[keep], weak.q_path[keep])
    # the escalated paths (the rescued ones) stay off the margin limits: never saturated
    m = PATH_ESC.joint_limit_margin
    lo, hi = np.asarray(chain.q_min) + m, np.asarray(chain.q_max) - m
    resc = ~keep
    qp = esc.q_path[resc][esc.path_mask[resc]]
    assert len(qp) > 0
    room = np.minimum(qp - lo, hi - qp)
    assert room.min() > 1e-3, room.min()


def test_null_space_term_moves_joints_toward_the_middle_without_moving_the_tip(chain, arm):
    """One LM step at a reached target with the null-space term: the tip stays
    put (to first order: the step is in the damped null space) and the
    joints' normalised distance from the middle of their range shrinks."""
    cfg = F.FeasibilityConfig()
    m = cfg.joint_limit_margin
    lo, hi = arm.q_min + m, arm.q_max - m
    q = jnp.asarray(READY).at[0].set(float(hi[0]) - 0.05)  # joint 1 near its margin
    R, p, J = kin.arm_tip_jacobian(arm, q)
    out = jnp.zeros(7, bool)
    q_plain, _ = kin.lm_step(q, out, R, p, J, R, p, lo, hi, cfg)
    q_null, _ = kin.lm_step(q, out, R, p, J, R, p, lo, hi, cfg, 0.05)
    np.testing.assert_allclose(np.asarray(q_plain), np.asarray(q), atol=1e-12)  # at the target: no task step
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    h = lambda x: float(jnp.sum(((x - mid) / half) ** 2))  # noqa: E731
    assert h(q_null) < h(q)
    R2, p2 = kin.arm_tip(arm, q_null)
    dq = float(jnp.max(jnp.abs(q_null - q)))
    assert dq > 1e-3
    assert float(jnp.linalg.norm(p2 - p)) < 0.05 * dq  # second order in the step
