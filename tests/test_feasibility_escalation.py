"""Escalation of the failures (``FeasibilityConfig.escalate``): hard but
reachable targets and feasible-by-construction paths that a deliberately
weak first round misses are accepted after escalation; unreachable targets
stay rejected; the reach certificate never fires on a reachable target; the
escalated tracker keeps the joints off their limit margins; the second
stage (``posture_config``) accepts the benchmark's hard constructed paths the
one-stage escalation misses, and a path that crosses a joint limit stays
rejected after both stages.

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


# ------------------------------------------- the second stage (posture_config)
#: the benchmark's path settings (``knowbody bench feasibility``: 5 mm /
#: 0.03 rad spacing, 3 LM steps a sample), escalation on
BENCH_PATH = F.FeasibilityConfig(n_seeds=16, ik_iterations=16, path_iterations=3, max_translation=0.005,
                                 max_rotation=0.03, max_samples=32)
ONE_STAGE = dataclasses.replace(BENCH_PATH, escalation_posture=False)

#: feasible-by-construction paths of the benchmark (1024 paths, seed 3072:
#: witnessed, every sample inside the margins, collision-free, joint steps
#: <= max_joint_step) that the one-stage escalation misses: its centring
#: null-space term carries the redundant arm's self-motion away from the
#: start and onto a joint's margin later on (path 754: q7 onto its lower
#: margin at segment 3; path 190: the shoulder toward q2 = 0, where the IK
#: stalls at segment 4). q0 (7,), p (8 waypoints x 3), quat (8 x 4) of each
#: path in turn, flat; float32 values as the benchmark ran them.
HARD_PATHS = (
    # bench path 190 (seed 3072, batch 1024)
    (
        1.4150033, 0.24539357, -1.3455048, -0.69276893, -0.014022384, 2.896107, 1.6004598,
    ), (
        0.25316492, 0.12539522, 1.1401464, 0.17290357, 0.033400387, 1.1681223, 0.15580472,
        -0.08978423, 1.1679171, 0.18215379, 0.030024428, 1.1697598, 0.23387693, 0.14056194,
        1.1452004, 0.29492933, 0.24061115, 1.097606, 0.4050385, 0.25720608, 1.0295465, 0.370423,
        0.3281069, 1.0080929,
    ), (
        0.6688058, -0.33831307, 0.24908236, -0.61335236, 0.73587775, -0.23845337, 0.22365795,
        -0.5929595, 0.5982652, -0.19926511, 0.2680819, -0.7283574, 0.5962808, -0.2797669, 0.2795629,
        -0.6985873, 0.57382166, -0.3569319, 0.226463, -0.70145774, 0.5415861, -0.531469, 0.25661597,
        -0.5986429, 0.44393575, -0.5869714, 0.3088106, -0.60251266, 0.6014502, -0.6265644,
        0.40292424, -0.28866377,
    ),
    # bench path 754 (seed 3072, batch 1024)
    (
        -0.044302512, 0.31606323, -1.3678172, -1.3443289, 1.7363553, 3.6937523, -1.9349456,
    ), (
        0.008811515, -0.47251666, 0.8678584, -0.105962306, -0.49977952, 0.819378, -0.21976736,
        -0.44720814, 0.8314039, -0.28282365, -0.4948237, 0.7350288, -0.27876452, -0.5299161,
        0.6176738, -0.18484557, -0.58563685, 0.56047696, -0.21250087, -0.5950064, 0.43885812,
        -0.15293637, -0.64928925, 0.53461903,
    ), (
        0.8260295, 0.43193755, -0.33568585, 0.13572092, 0.7757232, 0.5156363, -0.3518386,
        0.09264051, 0.7823779, 0.43659425, -0.4385275, 0.07045577, 0.65635717, 0.5773225,
        -0.45115894, 0.17986007, 0.56282294, 0.6204948, -0.50001705, 0.21954429, 0.4745091,
        0.648883, -0.49595693, 0.32835734, 0.3571273, 0.6687763, -0.53904176, 0.36692262, 0.3825119,
        0.75256824, -0.30511785, 0.4407139,
    ),
)


def hard_paths():
    """(q0 (2, 7), p (2, 8, 3), quat (2, 8, 4)) of ``HARD_PATHS`` (flat: q0,
    p, quat of each path in turn), float32 values in float64."""
    q0, p, quat = (np.stack([np.asarray(x, np.float32) for x in HARD_PATHS[k::3]]).astype(float) for k in range(3))
    n = len(q0)
    return q0, p.reshape(n, -1, 3), quat.reshape(n, -1, 4)


def test_second_stage_accepts_the_hard_constructed_paths(chain, arm):
    """The paths the one-stage escalation misses are accepted with the
    second stage (batched core and the single-path core the queries run,
    and the host-level rerun's program), and every accepted joint path
    passes the checks on its own: each sample's FK within tolerance of the
    sample's target, inside the margin limits, collision-free, joint steps
    within max_joint_step."""
    q0, p, quat = hard_paths()
    one = jax.device_get(F.check_paths(chain, q0, p, quat, config=ONE_STAGE))
    two = jax.device_get(F.check_paths(chain, q0, p, quat, config=BENCH_PATH))
    assert not one.path_feasible.any(), one.stage
    assert two.path_feasible.all(), two.stage
    cfg = BENCH_PATH
    m = cfg.joint_limit_margin
    lo, hi = np.asarray(chain.q_min) + m, np.asarray(chain.q_max) - m
    for i in range(len(q0)):
        R_s, p_s, valid, _ = F.path_sample_targets(arm, jnp.asarray(q0[i]), jnp.asarray(p[i]), jnp.asarray(quat[i]),
                                                   jnp.ones(p.shape[1], bool), cfg)
        valid = np.asarray(valid)
        assert np.array_equal(valid, two.path_mask[i])
        qp = two.q_path[i][valid]
        Rq, pq, d = jax.vmap(lambda q: kin.tip_and_distance(arm, q))(jnp.asarray(qp))
        pe, re = jax.vmap(kin.residual)(R_s[valid], p_s[valid], Rq, pq)
        assert np.all(np.asarray(pe) <= cfg.tol_pos) and np.all(np.asarray(re) <= cfg.tol_rot)
        assert np.all(qp >= lo - 1e-9) and np.all(qp <= hi + 1e-9)
        assert np.all(np.asarray(d) >= cfg.collision_margin)
        steps = np.abs(np.diff(np.concatenate([q0[i][None], qp]), axis=0)).max(axis=1)
        assert steps.max() <= cfg.max_joint_step
    eye, zero = jnp.eye(3), jnp.zeros(3)
    for i in range(len(q0)):
        args = (chain, jnp.asarray(q0[i]), eye, zero, False, jnp.asarray(p[i]), jnp.asarray(quat[i]),
                jnp.ones(p.shape[1], bool))
        assert bool(F.check_path(*args, config=BENCH_PATH).path_feasible), i
        # the host-level rerun of a failed query path runs both stages in one program
        assert bool(F.check_path(*args, config=F.rerun_config(BENCH_PATH)).path_feasible), i


def test_a_joint_limit_crossed_on_the_way_stays_rejected_after_both_stages(chain):
    """Joints 2-7 held within +-0.05 rad of READY and joint 1 within +-0.64
    rad (a narrowed chain), joint 1 swept from 0.25 to 1.0 (waypoints = FK):
    no joint path stays inside the range, so both escalation stages fail and
    the verdict stays JOINT_LIMIT (never a clamp past the limit)."""
    lo = np.r_[-0.64, READY[1:] - 0.05]
    hi = np.r_[0.64, READY[1:] + 0.05]
    narrow = chain.replace(q_min=jnp.asarray(lo), q_max=jnp.asarray(hi))
    qk = np.tile(READY, (4, 1))
    qk[:, 0] = np.linspace(0.25, 1.0, 4)
    R, pk = kin.fk_site_batch(chain, jnp.asarray(qk), "flange")
    quat = np.asarray(jax.vmap(geo.mat_to_quat)(R))
    # test_feasibility's settings (escalation on: both stages run)
    cfg = F.FeasibilityConfig(max_samples=16, n_seeds=4, ik_iterations=16, path_iterations=4, max_translation=0.03,
                              max_rotation=0.15, workspace_lo=(-1.0, -1.0, 0.0))
    m = cfg.joint_limit_margin
    r = jax.device_get(F.check_paths(narrow, READY, np.asarray(pk)[None], quat[None], config=cfg))
    assert not r.path_feasible[0] and not r.endpoint_reachable[0] and r.stage[0] == F.Stage.JOINT_LIMIT
    # the second stage alone (posture tracking from the start) rejects it too
    r2 = jax.device_get(F.check_paths(narrow, READY, np.asarray(pk)[None], quat[None], config=F.posture_config(cfg)))
    assert not r2.path_feasible[0] and not r2.endpoint_reachable[0]
    for res in (r, r2):  # the solver never left the range: saturated, not clamped past
        qp = res.q_path[0][res.path_mask[0]]
        assert np.all(qp >= lo + m - 1e-9) and np.all(qp <= hi - m + 1e-9)
    one = jax.device_get(F.check_path(narrow, jnp.asarray(READY), jnp.eye(3), jnp.zeros(3), False, jnp.asarray(pk),
                                      jnp.asarray(quat), jnp.ones(4, bool), config=cfg))
    assert not bool(one.path_feasible) and int(one.stage) == F.Stage.JOINT_LIMIT
