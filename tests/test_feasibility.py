"""Endpoint and sampled-path feasibility: verdicts that could be wrong.

Every heavy test shares one compiled core per dtype: the small config TEST_CFG
and the bucketed shape (8 paths, 4 waypoints) through ``check_paths``, so the
whole module compiles the path core twice (float64, float32).
"""

import dataclasses

import knowbody_jax  # noqa: F401

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from knowbody_jax import feasibility as F
from knowbody_jax import geometry as geo
from knowbody_jax import kinematics as kin
from knowbody_jax.sim.assets import default_chain
from knowbody_jax.status import Status, describe

Stage = F.Stage
W = 4
TEST_CFG = F.FeasibilityConfig(
    max_samples=16, n_seeds=4, ik_iterations=16, path_iterations=4, max_translation=0.03, max_rotation=0.15,
    workspace_lo=(-1.0, -1.0, 0.0),  # a workspace floor at z = 0 (no declared scene in these tests)
)
READY = np.asarray(kin.FR3_READY)
# A configuration reached from READY along a straight joint line whose end
# interpenetrates (forearm capsules into the upper arm/base); found by a
# seeded random search over in-limit lines from READY (clear for the first
# half of the line, penetrating by >= 1 cm at its end). The test re-checks both
# properties with the reference capsule model.
Q_COLLIDE = np.array([0.947, -1.489, -1.265, -2.942, 0.041, 0.644, 0.567])


@pytest.fixture(scope="module")
def chain():
    return default_chain()


@pytest.fixture(scope="module")
def arm(chain):
    return F.arm_from_chain(chain, jnp.eye(3), jnp.zeros(3))


def fk_waypoints(chain, qs):
    """Tip (= flange) waypoints (k, 3), (k, 4) from joint configurations (k, 7),
    through the reference kinematics."""
    R, p = kin.fk_site_batch(chain, jnp.asarray(qs, chain.dtype), "flange")
    return np.asarray(p), np.asarray(jax.vmap(geo.mat_to_quat)(R))


def flange_pose(chain, q):
    R, p = kin.fk_site(chain, jnp.asarray(q, chain.dtype), "flange")
    return np.asarray(R), np.asarray(p)


def line_waypoints(p0, quat0, delta, n=W):
    """n waypoints evenly along p0 -> p0 + delta at a fixed orientation."""
    t = np.arange(1, n + 1) / n
    return p0[None] + t[:, None] * delta[None], np.tile(quat0, (n, 1))


def sample_targets(p_start, quat_start, p_wp, quat_wp, cfg):
    """Independent re-derivation of the checker's samples (numpy): list of
    (segment, sample, p (3,), R (3, 3))."""
    out, pa, qa = [], np.asarray(p_start), np.asarray(quat_start)
    for w in range(len(p_wp)):
        pb, qb = p_wp[w], quat_wp[w]
        ang = float(geo.rotation_angle(geo.quat_to_mat(jnp.asarray(qa)), geo.quat_to_mat(jnp.asarray(qb))))
        n = int(np.ceil(max(np.linalg.norm(pb - pa) / cfg.max_translation, ang / cfg.max_rotation) - 1e-9))
        for s in range(max(n, 1)):
            t = (s + 1) / n
            R = np.asarray(geo.quat_to_mat(geo.slerp(jnp.asarray(qa), jnp.asarray(qb), jnp.asarray(t))))
            out.append((w, s, pa + t * (pb - pa), R))
        pa, qa = pb, qb
    return out


# ------------------------------------------------------------------ cases
def case_smooth(chain, seed):
    """A small smooth in-limit joint path from near READY; waypoints = FK."""
    rng = np.random.default_rng(seed)
    q0 = READY + rng.uniform(-0.3, 0.3, 7)
    qk = q0[None] + np.cumsum(rng.normal(size=(W, 7)) * 0.08, axis=0)
    p, quat = fk_waypoints(chain, qk)
    return q0, p, quat


def case_collision(chain):
    t = np.arange(1, W + 1) / W
    qk = READY[None] * (1 - t[:, None]) + Q_COLLIDE[None] * t[:, None]
    p, quat = fk_waypoints(chain, qk)
    return READY, p, quat


def case_workspace(chain):
    """READY tip straight down by 0.7 m: reachable, but below the table
    plane z = 0 (TEST_CFG's workspace floor) after ~0.59 m."""
    R0, p0 = flange_pose(chain, READY)
    p, quat = line_waypoints(p0, np.asarray(geo.mat_to_quat(jnp.asarray(R0))), np.array([0.12, 0.0, -0.7]))
    return READY, p, quat


def case_reach(chain):
    """READY tip straight out along +x by 0.7 m: beyond the stretched arm."""
    R0, p0 = flange_pose(chain, READY)
    p, quat = line_waypoints(p0, np.asarray(geo.mat_to_quat(jnp.asarray(R0))), np.array([0.7, 0.0, 0.0]))
    return READY, p, quat


def case_roll(chain):
    """Wrist-roll past joint 7's limit. Start at READY with q7 = 2.6 (0.4 rad
    from its upper limit) and roll the tip by +2.5 rad about its own axis (a
    single waypoint; slerp takes this shortest arc). On the branch that
    continues from q0, q7 saturates and the other joints swing the arm until
    they too run out of range, so the sequential solve fails; yet the target
    is reachable on another branch (q7 about 2.6 + 2.5 - 2 pi = -1.18 with the
    rest near READY), which the multi-seed endpoint solve finds. Two
    waypoints (+1.25, +2.5 rad) keep each slerp segment an unambiguous arc.
    Expected:
    endpoint reachable, path infeasible at DISCONTINUITY."""
    q0 = READY.copy()
    q0[6] = 2.6
    R0, p0 = flange_pose(chain, q0)
    z = jnp.array([0.0, 0.0, 1.0])
    Rs = [R0 @ np.asarray(geo.axis_angle_to_mat(z, jnp.asarray(a))) for a in (1.25, 2.5)]
    p = np.tile(p0, (W, 1))
    quat = np.stack([np.asarray(geo.mat_to_quat(jnp.asarray(R))) for R in Rs + Rs])
    mask = np.array([True, True, False, False])
    return q0, p, quat, mask


def clear_cases(chain):
    """Eight paths with unambiguous verdicts; (q0 (8, 7), p, quat, mask, names)."""
    cases = {
        "smooth0": case_smooth(chain, 0),
        "smooth1": case_smooth(chain, 1),
        "collision": case_collision(chain),
        "workspace": case_workspace(chain),
        "reach": case_reach(chain),
        "roll": case_roll(chain),
        "smooth2": case_smooth(chain, 2),
        "smooth3": case_smooth(chain, 3),
    }
    names = list(cases)
    q0 = np.stack([cases[n][0] for n in names])
    p = np.stack([cases[n][1] for n in names])
    quat = np.stack([cases[n][2] for n in names])
    mask = np.stack([cases[n][3] if len(cases[n]) > 3 else np.ones(W, bool) for n in names])
    return q0, p, quat, mask, names


@pytest.fixture(scope="module")
def clear(chain):
    q0, p, quat, mask, names = clear_cases(chain)
    res = F.check_paths(chain, q0, p, quat, mask, config=TEST_CFG)
    return dict(q0=q0, p=p, quat=quat, mask=mask, names=names, res=jax.device_get(res))


def row(res, i):
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[i], res)


# ------------------------------------------------------- arm kinematics
def _reference_kinematics(chain):
    """kinematics.py's tcp pose, attachment-composed flange Jacobian and
    capsule distances, batched over 64 configurations (one compile)."""
    def ref(q):
        R, p = kin.fk_site(chain, q, "tcp")
        _, pf = kin.fk_site(chain, q, "flange")
        J = kin.site_jacobian(chain, q, "flange")
        Jv = J[:3] - jnp.matmul(geo.skew(p - pf), J[3:])
        return R, p, jnp.concatenate([Jv, J[3:]]), kin.self_collision_distances(chain, q)

    return jax.jit(jax.vmap(ref))


@pytest.fixture(scope="module")
def reference(chain):
    f = _reference_kinematics(chain)

    def call(qs):
        qs = np.asarray(qs)
        n = len(qs)
        padded = np.concatenate([qs, np.tile(READY, (-n % 64, 1))])
        chunks = [[np.asarray(y) for y in f(jnp.asarray(b))] for b in np.split(padded, len(padded) // 64)]
        return [np.concatenate(x)[:n] for x in zip(*chunks)]

    return call


def test_arm_kinematics_match_reference(chain, reference, getkey):
    """The solver's folded per-joint kinematics equal kinematics.py (tcp pose,
    attachment-composed Jacobian, capsule distances)."""
    qs = kin.random_configurations(getkey(), chain, 64)
    # tcp relative to the flange: gripper base 6 mm + tcp 0.144 m, rotated
    # -45 deg about z (fr3.xml)
    R_tcp = np.asarray(geo.quat_to_mat(jnp.asarray([np.cos(-np.pi / 8), 0, 0, np.sin(-np.pi / 8)])))
    p_tcp = np.array([0.0, 0.0, 0.006 + 0.144])
    arm_tcp = F.arm_from_chain(chain, jnp.asarray(R_tcp), jnp.asarray(p_tcp))

    def ours(q):
        R, p, J = F.arm_tip_jacobian(arm_tcp, q)
        return R, p, J, F.arm_collision_distances(arm_tcp, q)

    a = jax.jit(jax.vmap(ours))(qs)
    b = reference(qs)
    for x, y in zip(a, b):
        np.testing.assert_allclose(np.asarray(x), y, atol=1e-12)


def test_deltas_to_waypoints_compose_in_the_moving_frame():
    R0 = np.asarray(geo.axis_angle_to_mat(jnp.array([0.0, 1.0, 0.0]), jnp.asarray(np.pi)))
    p0 = np.array([0.4, 0.1, 0.3])
    d = np.array([[0, 0, 0.1, 0, 0, 0], [0, 0, 0, 0, 0, np.pi / 2], [0.05, 0, 0, 0, 0, 0]])
    p, quat = F.deltas_to_waypoints(jnp.asarray(R0), jnp.asarray(p0), jnp.asarray(d))
    # tool z points down (R0 flips z), so +0.1 along tool z is -0.1 in base z
    np.testing.assert_allclose(np.asarray(p[0]), p0 + [0, 0, -0.1], atol=1e-12)
    np.testing.assert_allclose(np.asarray(p[1]), np.asarray(p[0]), atol=1e-12)
    # after +90 deg about tool z, tool x is R0 @ y
    np.testing.assert_allclose(np.asarray(p[2]), np.asarray(p[1]) + 0.05 * (R0 @ [0, 1, 0]), atol=1e-12)
    R2 = np.asarray(geo.quat_to_mat(quat[2]))
    np.testing.assert_allclose(R2, R0 @ np.asarray(geo.so3_exp(jnp.array([0, 0, np.pi / 2]))), atol=1e-12)
    with pytest.raises(ValueError, match=r"\(W, 6\)"):
        F.deltas_to_waypoints(jnp.asarray(R0), jnp.asarray(p0), jnp.zeros((3, 5)))


def test_halton_is_deterministic_and_fills_the_box():
    h = F.halton(64, 7)
    assert np.array_equal(h, F.halton(64, 7))
    assert h.min() >= 0 and h.max() < 1 and len(np.unique(h[:, 0])) == 64
    # low discrepancy: every half of every axis gets about half the points
    assert np.all(np.abs((h < 0.5).mean(axis=0) - 0.5) <= 0.1)


# ------------------------------------------------------------- verdicts
def test_smooth_paths_are_feasible_with_margins(clear, chain):
    res = clear["res"]
    for i, n in enumerate(clear["names"]):
        if not n.startswith("smooth"):
            continue
        r = row(res, i)
        assert r.status == Status.SUPPORTED and r.path_feasible and r.endpoint_reachable, n
        assert r.stage == Stage.NONE and r.fail_segment == -1 and r.fail_sample == -1
        assert r.worst_pos_err <= TEST_CFG.tol_pos and r.worst_rot_err <= TEST_CFG.tol_rot
        assert r.max_joint_step <= TEST_CFG.max_joint_step
        assert r.min_collision_distance >= TEST_CFG.collision_margin
        # the reported joint path is in the margin limits and lands on the targets
        qp = r.q_path[r.path_mask]
        m = TEST_CFG.joint_limit_margin
        assert np.all(qp >= np.asarray(chain.q_min) + m - 1e-9) and np.all(qp <= np.asarray(chain.q_max) - m + 1e-9)
        assert r.path_mask.sum() == r.n_samples
        R_end, p_end = flange_pose(chain, qp[-1])
        assert np.linalg.norm(p_end - clear["p"][i, -1]) <= TEST_CFG.tol_pos
        # unmeasured clearances are never reported clear
        assert r.scene_clearance_status == Status.UNKNOWN
        assert r.attachment_clearance_status == Status.UNKNOWN


def test_self_collision_fails_at_the_first_penetrating_sample(clear, chain, reference):
    i = clear["names"].index("collision")
    r = row(clear["res"], i)

    def d_ref(qs):
        return reference(qs)[3].min(axis=1)

    # the construction: clear at the start, penetrating at its end
    d_ab = d_ref(np.stack([READY, Q_COLLIDE]))
    assert d_ab[0] > 0.03 and d_ab[1] < -0.01
    assert r.status == Status.SUPPORTED and not r.path_feasible
    assert r.stage == Stage.SELF_COLLISION
    # independent check on the reported joint path: the first sample whose
    # reference capsule distance is below the margin is the reported one
    S = TEST_CFG.max_samples
    k_fail = r.fail_segment * S + r.fail_sample
    valid = np.flatnonzero(r.path_mask)
    d = d_ref(r.q_path[valid])
    assert valid[-1] == k_fail
    assert d[-1] < TEST_CFG.collision_margin and np.all(d[:-1] >= TEST_CFG.collision_margin)
    assert r.min_collision_distance == pytest.approx(d[-1], abs=1e-9)
    # and the samples before it track their targets (this is not an IK failure)
    assert r.worst_pos_err <= TEST_CFG.tol_pos


def test_workspace_exit_fails_at_the_first_sample_below_the_floor(clear, chain):
    i = clear["names"].index("workspace")
    r = row(clear["res"], i)
    R0, p0 = flange_pose(chain, READY)
    samples = sample_targets(p0, geo.mat_to_quat(jnp.asarray(R0)), clear["p"][i], clear["quat"][i], TEST_CFG)
    lo, hi = np.array(TEST_CFG.workspace_lo), np.array(TEST_CFG.workspace_hi)
    outside = [np.any(p < lo) or np.any(p > hi) for (_, _, p, _) in samples]
    k = outside.index(True)
    # no sample sits within the IK tolerance of the floor, so the expectation is sharp
    assert min(abs(p[2]) for (_, _, p, _) in samples) > 2 * TEST_CFG.tol_pos
    assert r.stage == Stage.WORKSPACE and not r.path_feasible
    assert (r.fail_segment, r.fail_sample) == samples[k][:2]
    # the endpoint is below the floor too, so no endpoint solution counts
    assert not r.endpoint_reachable


def test_beyond_reach_fails_ik_at_the_first_unreachable_sample(clear, chain):
    """Reference (independent of the solver): the FR3 shoulder (joints 1-3) is
    spherical at link2's origin, and the wrist point (link5 = link6 origin)
    lies on a circle of radius 0.088 m about link7's axis, 0.107 m behind the
    flange. The shoulder-wrist distance depends on q4 alone; a sample whose
    nearest circle point is farther than its maximum over q4 is unreachable."""
    i = clear["names"].index("reach")
    r = row(clear["res"], i)
    b2, b5 = chain.body_index("link2"), chain.body_index("link5")
    m = TEST_CFG.joint_limit_margin
    q4 = np.linspace(float(chain.q_min[3]) + m, float(chain.q_max[3]) - m, 2001)
    qs = np.tile(READY, (len(q4), 1))
    qs[:, 3] = q4
    _, pb = jax.vmap(lambda q: kin.body_poses(chain, q))(jnp.asarray(qs))
    d_sw = np.linalg.norm(np.asarray(pb[:, b5] - pb[:, b2]), axis=1)
    d_max, shoulder = d_sw.max(), np.asarray(pb[0, b2])
    R0, p0 = flange_pose(chain, READY)
    samples = sample_targets(p0, geo.mat_to_quat(jnp.asarray(R0)), clear["p"][i], clear["quat"][i], TEST_CFG)
    dnear = []
    for _, _, p, R in samples:
        z = R[:, 2]
        v = shoulder - (p - 0.107 * z)
        vn = v @ z
        dnear.append(np.hypot(np.linalg.norm(v - vn * z) - 0.088, vn))
    k = int(np.argmax(np.array(dnear) > d_max))
    assert dnear[k] > d_max and k > 0
    assert r.stage == Stage.IK and not r.path_feasible and not r.endpoint_reachable
    got = r.fail_segment * TEST_CFG.max_samples + r.fail_sample
    flat = [s[0] * TEST_CFG.max_samples + s[1] for s in samples]
    # the stretched arm is singular at the boundary, so the sequential solve may
    # give up one sample early; never later, never earlier than that
    assert flat.index(got) in (k - 1, k), (samples[k][:2], (r.fail_segment, r.fail_sample))


def test_roll_past_joint7_is_endpoint_reachable_but_discontinuous(clear, chain):
    i = clear["names"].index("roll")
    r = row(clear["res"], i)
    assert r.status == Status.SUPPORTED
    assert r.endpoint_reachable and not r.path_feasible
    assert r.stage == Stage.DISCONTINUITY and r.fail_segment in (0, 1)
    # the endpoint solution is valid and lies on another branch: far (in joint
    # space) from where the continuous path got stuck
    assert r.end_pos_err <= TEST_CFG.tol_pos and r.end_rot_err <= TEST_CFG.tol_rot
    q_end = r.q_end
    R_end, p_end = flange_pose(chain, q_end)
    assert np.linalg.norm(p_end - clear["p"][i, 1]) <= TEST_CFG.tol_pos
    q_stuck = r.q_path[np.flatnonzero(r.path_mask)[-1]]
    assert np.max(np.abs(q_end - q_stuck)) > TEST_CFG.max_joint_step
    assert float(F.arm_collision_distances(F.arm_from_chain(chain, jnp.eye(3), jnp.zeros(3)),
                                           jnp.asarray(q_end)).min()) >= TEST_CFG.collision_margin


def test_joint_limit_fails_where_the_joint_path_leaves_the_range(chain):
    """A chain whose joints 2-7 are held within +-0.05 rad of READY and joint 1
    within +-0.64 rad: sweeping joint 1 from 0 to 1.0 (waypoints = FK) leaves
    the range [-0.62, 0.62] (margin 0.02) and no other joint can make up for
    it, so the path fails at JOINT_LIMIT at the first sample whose construction
    has q1 > 0.62 (the first one past, or at most one later: the other joints'
    0.03 rad of slack can absorb a fraction of a sample's rotation)."""
    lo = np.r_[-0.64, READY[1:] - 0.05]
    hi = np.r_[0.64, READY[1:] + 0.05]
    narrow = chain.replace(q_min=jnp.asarray(lo), q_max=jnp.asarray(hi))
    q1 = np.linspace(0.25, 1.0, W)
    qk = np.tile(READY, (W, 1))
    qk[:, 0] = q1
    p, quat = fk_waypoints(chain, qk)
    res = jax.device_get(F.check_paths(narrow, READY, p, quat, config=TEST_CFG))
    r = row(res, 0)
    R0, p0 = flange_pose(chain, READY)
    samples = sample_targets(p0, geo.mat_to_quat(jnp.asarray(R0)), p, quat, TEST_CFG)
    # construction's q1 at each sample: the samples' azimuth about the base z
    az = np.array([np.arctan2(s[2][1], s[2][0]) for s in samples])
    k = int(np.argmax(az > 0.64 - TEST_CFG.joint_limit_margin))
    assert r.stage == Stage.JOINT_LIMIT and not r.path_feasible and not r.endpoint_reachable
    flat = [s[0] * TEST_CFG.max_samples + s[1] for s in samples]
    got = flat.index(r.fail_segment * TEST_CFG.max_samples + r.fail_sample)
    assert got in (k, k + 1), (k, got)
    # the solver never left the (narrowed) range: the limit was saturated, not clamped past
    qp = r.q_path[r.path_mask]
    assert np.all(qp >= lo + TEST_CFG.joint_limit_margin - 1e-9)
    assert np.all(qp <= hi - TEST_CFG.joint_limit_margin + 1e-9)
    assert np.isclose(qp[-1, 0], 0.64 - TEST_CFG.joint_limit_margin, atol=1e-6)


# ------------------------------------------------- batching, dtypes, compiles
def test_batched_equals_one_at_a_time(clear, chain):
    res = clear["res"]
    for i in (0, 2, 5):
        one = jax.device_get(F.check_paths(chain, clear["q0"][i], clear["p"][i], clear["quat"][i],
                                           clear["mask"][i], config=TEST_CFG))
        for name in ("status", "reason", "stage", "fail_segment", "fail_sample", "path_feasible",
                     "endpoint_reachable", "path_mask", "n_samples"):
            assert np.array_equal(np.asarray(getattr(one, name))[0], np.asarray(getattr(res, name))[i]), name
        for name in ("q_path", "q_end", "worst_pos_err", "min_collision_distance"):
            np.testing.assert_allclose(np.asarray(getattr(one, name))[0], np.asarray(getattr(res, name))[i],
                                       rtol=0, atol=1e-12, err_msg=name)


def test_float32_agrees_with_float64_on_verdicts(clear, chain):
    """Same padded shape and config in float32. Compiled ahead of time at a
    low LLVM optimisation level only to keep this CPU test quick: the traced
    computation is the public core's."""
    c32 = chain.astype(jnp.float32)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    args = (c32, f32(clear["q0"]), f32(np.eye(3)), f32(np.zeros(3)), False, f32(clear["p"]), f32(clear["quat"]),
            jnp.asarray(clear["mask"]))
    core = F.check_paths_core.lower(*args, config=TEST_CFG).compile({"xla_backend_optimization_level": 0})
    res32 = jax.device_get(core(*args))
    assert res32.q_path.dtype == np.float32 and res32.q_end.dtype == np.float32
    res = clear["res"]
    for name in ("status", "reason", "stage", "fail_segment", "fail_sample", "path_feasible", "endpoint_reachable"):
        assert np.array_equal(np.asarray(getattr(res32, name)), np.asarray(getattr(res, name))), (
            name, np.asarray(getattr(res32, name)), np.asarray(getattr(res, name)))
    # the float32 joint paths track the float64 ones where both are checked
    both = res32.path_mask & np.asarray(res.path_mask)
    assert np.max(np.abs(res32.q_path[both] - res.q_path[both])) < 1e-2


def test_common_calls_do_not_recompile(clear, chain):
    """Batch sizes 1..8 and 3..4 waypoints share the (8, 4) bucket."""
    F.check_paths(chain, clear["q0"][:3], clear["p"][:3], clear["quat"][:3], config=TEST_CFG)
    before = F.trace_count()
    for P, Wn in ((1, 4), (5, 3), (8, 4), (2, 3)):
        out = F.check_paths(chain, clear["q0"][:P], clear["p"][:P, :Wn], clear["quat"][:P, :Wn], config=TEST_CFG)
        assert out.path_feasible.shape == (P,) and out.q_path.shape == (P, Wn * TEST_CFG.max_samples, 7)
    assert F.trace_count() == before
    assert F.bucket_shape(3, 3) == (8, 4) and F.bucket_shape(9, 5) == (16, 8) and F.bucket_shape(1000, 1) == (1024, 1)


# ------------------------------------------------------------- bad input
def test_bad_values_are_invalid_with_a_reason(clear, chain):
    q0, p, quat, mask = (np.array(clear[k][:8]) for k in ("q0", "p", "quat", "mask"))
    mask[:] = True
    mask[5] = [True, True, False, False]
    p[0, 2, 1] = np.nan                      # NaN position in waypoint 2
    quat[1, 1] *= 1.01                       # non-unit quaternion at waypoint 1
    mask[2] = False                          # nothing to check
    p[3, 3] += np.array([2.0, 0.0, 0.0])     # 2 m jump: needs > max_samples samples
    q0[4, 2] = np.inf                        # non-finite measured joint
    q0[6, 3] = 0.5                           # measured q4 above its hard limit
    res = jax.device_get(F.check_paths(chain, q0, p, quat, mask, config=TEST_CFG))
    R = F.Reason
    want = {0: (R.NONFINITE_INPUT, 2), 1: (R.NON_UNIT_QUATERNION, 1), 2: (R.EMPTY_MASK, -1),
            3: (R.TOO_MANY_SAMPLES, 3), 4: (R.NONFINITE_INPUT, -1), 6: (R.START_OUT_OF_LIMITS, -1)}
    for i, (reason, seg) in want.items():
        r = row(res, i)
        assert r.status == Status.INVALID and r.reason == reason, (i, r.reason)
        assert r.stage == Stage.INVALID_INPUT and r.fail_segment == seg
        assert not r.path_feasible and not r.endpoint_reachable  # never a verdict
        assert not r.path_mask.any() and np.isnan(r.worst_pos_err)
        assert r.scene_clearance_status == Status.INVALID == r.attachment_clearance_status
    # the other rows of the batch are untouched by their neighbours' NaNs
    assert row(res, 5).stage == Stage.DISCONTINUITY and row(res, 7).path_feasible
    assert describe(R, res.reason[1]) == "non unit quaternion"
    assert res.explain(3)["reason"] == "too many samples"
    # a bad attachment invalidates every path
    bad_att = jax.device_get(F.check_paths(chain, q0[7], p[7], quat[7], R_flange_tip=2 * np.eye(3), config=TEST_CFG))
    assert bad_att.status[0] == Status.INVALID and bad_att.reason[0] == R.BAD_ATTACHMENT


def test_wrong_shapes_raise_naming_the_expected_shape(chain):
    p, quat = np.zeros((2, 3, 3)), np.tile([1.0, 0, 0, 0], (2, 3, 1))
    with pytest.raises(ValueError, match=r"quat_base must have shape \('P', 'W', 4\)"):
        F.check_paths(chain, READY, p, quat[..., :3], config=TEST_CFG)
    with pytest.raises(ValueError, match=r"mask must have shape \('P', 'W'\)"):
        F.check_paths(chain, READY, p, quat, np.ones((2, 4), bool), config=TEST_CFG)
    with pytest.raises(ValueError, match=r"q0 must have shape \(7,\) or \(P, 7\)"):
        F.check_paths(chain, READY[:6], p, quat, config=TEST_CFG)
    with pytest.raises(ValueError, match=r"p_base must have shape"):
        F.check_paths_core(chain, jnp.asarray(READY), jnp.eye(3), jnp.zeros(3), False,
                           jnp.zeros((2, 3, 2)), jnp.asarray(quat), jnp.ones((2, 3), bool), config=TEST_CFG)
    with pytest.raises(ValueError, match="max_samples"):
        F.FeasibilityConfig(max_samples=0)
    with pytest.raises(ValueError, match="workspace_lo"):
        F.FeasibilityConfig(workspace_lo=(0.0, 0.0), workspace_hi=(1.0, 1.0, 1.0))


def test_known_attachment_is_supported_only_on_a_feasible_path(clear, chain):
    q0, p, quat = clear["q0"][:2], clear["p"][:2], clear["quat"][:2]
    res = jax.device_get(F.check_paths(chain, q0, p, quat, attachment_known=True, config=TEST_CFG))
    assert np.all(res.attachment_clearance_status == Status.SUPPORTED)
    assert np.all(res.scene_clearance_status == Status.UNKNOWN)
    i = clear["names"].index("collision")
    res = jax.device_get(F.check_paths(chain, clear["q0"][i], clear["p"][i], clear["quat"][i],
                                       attachment_known=True, config=TEST_CFG))
    assert res.attachment_clearance_status[0] == Status.UNKNOWN


# ------------------------------------------------ false negatives at scale
def smooth_batch(chain, arm, n, seed, cfg):
    """Random smooth joint paths and their FK waypoints, keeping those that
    satisfy the margins themselves: dense joint path in limits (+0.05 rad),
    collision-free (+0.02 m), well conditioned (tip Jacobian smallest singular
    value >= 0.02 along it), straight-line tip path inside the workspace
    (1 cm slack), and no segment needing more than max_samples samples."""
    rng = np.random.default_rng(seed)
    q0 = np.asarray(kin.random_configurations(jax.random.key(seed), chain, n, 0.3))
    qk = np.concatenate([q0[:, None], q0[:, None] + np.cumsum(rng.normal(size=(n, W, 7)) * 0.1, axis=1)], 1)
    u = np.linspace(0, 1, 9)[1:]
    dense = (qk[:, :-1, None] * (1 - u)[None, None, :, None] + qk[:, 1:, None] * u[None, None, :, None])
    dense = dense.reshape(n, -1, 7)
    m = cfg.joint_limit_margin + 0.05
    ok = np.all((dense >= np.asarray(chain.q_min) + m) & (dense <= np.asarray(chain.q_max) - m), axis=(1, 2))

    @jax.jit
    def margins(q):
        d = jax.vmap(jax.vmap(lambda x: F.arm_collision_distances(arm, x).min()))(q)
        sv = jax.vmap(jax.vmap(lambda x: jnp.linalg.svd(F.arm_tip_jacobian(arm, x)[2], compute_uv=False)[-1]))(q)
        return d.min(axis=1), sv.min(axis=1)

    d, sv = margins(jnp.asarray(dense))
    ok &= (np.asarray(d) >= cfg.collision_margin + 0.02) & (np.asarray(sv) >= 0.02)
    p, quat = fk_waypoints(chain, qk.reshape(-1, 7))
    p, quat = p.reshape(n, W + 1, 3), quat.reshape(n, W + 1, 4)
    lin = p[:, :-1, None] * (1 - u)[None, None, :, None] + p[:, 1:, None] * u[None, None, :, None]
    lo, hi = np.array(cfg.workspace_lo) + 0.01, np.array(cfg.workspace_hi) - 0.01
    ok &= np.all((lin >= lo) & (lin <= hi), axis=(1, 2, 3))
    step = np.linalg.norm(np.diff(p, axis=1), axis=-1)
    dot = np.abs(np.sum(quat[:, 1:] * quat[:, :-1], axis=-1)).clip(0, 1)
    ang = 2 * np.arccos(dot)
    need = np.ceil(np.maximum(step / cfg.max_translation, ang / cfg.max_rotation))
    ok &= np.all(need <= cfg.max_samples - 1, axis=1)
    return q0[ok], p[ok, 1:], quat[ok, 1:]


def test_false_negative_rate_on_constructed_feasible_paths(chain, arm):
    q0, p, quat = smooth_batch(chain, arm, 2000, 7, TEST_CFG)
    n = 1000
    assert len(q0) >= n
    feasible, reach, worst = [], [], []
    for s in range(0, n, 8):  # the shared (8, 4) compile
        r = F.check_paths(chain, q0[s:s + 8], p[s:s + 8], quat[s:s + 8], config=TEST_CFG)
        feasible.append(np.asarray(r.path_feasible))
        reach.append(np.asarray(r.endpoint_reachable))
        worst.append(np.asarray(r.end_pos_err))
    feasible, reach = np.concatenate(feasible)[:n], np.concatenate(reach)[:n]
    fn_rate = 1.0 - feasible.mean()
    assert fn_rate < 0.005, fn_rate
    assert reach.mean() >= 0.995


# ------------------------------------------ single-path core vs the batch
def test_single_path_core_gives_the_batched_verdicts(clear, chain):
    """``check_path`` (the latency core: a while loop over the needed samples
    only, stopping at the first failure, cold solves only where the verdict
    needs them, q0 seed first) reaches the batched multi-seed core's verdict
    on every clear case (feasible, collision, workspace, reach, a branch flip)
    and on invalid input, with the same checked samples and joint path."""
    res = clear["res"]
    cases = [(clear["q0"][i], clear["p"][i], clear["quat"][i], clear["mask"][i], row(res, i))
             for i in range(len(clear["names"]))]
    # invalid rows: NaN waypoint, non-unit quaternion, empty mask, too many samples
    q0, p, quat, mask = clear["q0"][7], clear["p"][7].copy(), clear["quat"][7].copy(), clear["mask"][7].copy()
    bad = [(p.copy(), quat, mask), (p, quat * np.array([[1.0], [1.02], [1.0], [1.0]]), mask),
           (p, quat, np.zeros(W, bool)), (p + np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0], [2.0, 0, 0]]), quat, mask)]
    bad[0][0][2, 1] = np.nan
    for pb, qb, mb in bad:
        ref = row(jax.device_get(F.check_paths(chain, q0, pb, qb, mb, config=TEST_CFG)), 0)
        cases.append((q0, pb, qb, mb, ref))
    eye, zero = np.eye(3), np.zeros(3)
    for k, (q0_, p_, quat_, mask_, ref) in enumerate(cases):
        one = jax.device_get(F.check_path(chain, q0_, eye, zero, False, p_, quat_, mask_, config=TEST_CFG))
        for name in ("status", "reason", "stage", "fail_segment", "fail_sample", "path_feasible",
                     "endpoint_reachable", "n_samples", "path_mask", "attachment_clearance_status"):
            assert np.array_equal(np.asarray(getattr(one, name)), np.asarray(getattr(ref, name))), (k, name)
        m = np.asarray(ref.path_mask)
        np.testing.assert_allclose(one.q_path[m], ref.q_path[m], rtol=0, atol=1e-9)
        assert np.all(np.isnan(one.q_path[~m]))  # samples never solved are not reported as numbers
        if ref.status == Status.SUPPORTED:
            for name in ("worst_pos_err", "min_collision_distance", "max_joint_step"):
                assert getattr(one, name) == pytest.approx(float(getattr(ref, name)), abs=1e-9), (k, name)
            if ref.endpoint_reachable:  # a valid endpoint solution, whichever seed gave it
                assert one.end_pos_err <= TEST_CFG.tol_pos and one.end_rot_err <= TEST_CFG.tol_rot
        else:
            assert np.isnan(one.worst_pos_err) and not one.endpoint_reachable


def test_seeded_cold_solve_agrees_with_all_seeds(chain, arm, getkey):
    """``cold_solve_seeded`` (q0 first, restarts only when it fails, first
    valid seed wins) is valid exactly where ``cold_solve`` (all seeds, best
    one) is: targets reachable from q0, reachable only from a restart (the
    wrist roll past joint 7's limit), and unreachable ones."""
    qs = np.asarray(kin.random_configurations(getkey(), chain, 10, 0.3))
    R, p = kin.fk_site_batch(chain, jnp.asarray(qs), "flange")
    R, p = np.asarray(R), np.asarray(p)
    q0s = np.tile(READY, (16, 1))
    q0s[:10] = np.clip(qs + 0.15, np.asarray(chain.q_min), np.asarray(chain.q_max))  # near: q0 converges
    roll_q0, _, roll_quat, _ = case_roll(chain)
    R_roll, p_roll = flange_pose(chain, roll_q0)
    R_far = np.tile(R[:1], (4, 1, 1))
    p_far = p[:4] + np.array([1.5, 0.0, 0.0])  # beyond reach
    q0s[10], q0s[11:15] = roll_q0, READY
    R_t = np.concatenate([R, np.asarray(geo.quat_to_mat(jnp.asarray(roll_quat[1])))[None], R_far,
                          R[:1]])
    p_t = np.concatenate([p, p_roll[None], p_far, p[:1] + np.array([0.0, 0.0, -0.9])])  # last: below the floor
    q0s[15] = READY
    full = jax.jit(jax.vmap(F.cold_solve, in_axes=(None, 0, 0, 0, None)), static_argnums=4)
    seeded = jax.jit(jax.vmap(F.cold_solve_seeded, in_axes=(None, 0, 0, 0, None)), static_argnums=4)
    ok_f, _, _, _ = jax.device_get(full(arm, q0s, R_t, p_t, TEST_CFG))
    ok_s, q_s, pe_s, re_s = jax.device_get(seeded(arm, q0s, R_t, p_t, TEST_CFG))
    assert np.array_equal(ok_s, ok_f), (ok_s, ok_f)
    # the set covers both verdicts and a target q0 alone does not solve
    assert ok_f[:10].sum() >= 8 and ok_f[10] and not ok_f[11:].any()
    q0_only = jax.device_get(seeded(arm, q0s[10:11], R_t[10:11], p_t[10:11],
                                    dataclasses.replace(TEST_CFG, n_seeds=1)))[0]
    assert not q0_only[0]
    # a valid seeded solution really is one
    assert np.all(pe_s[ok_s] <= TEST_CFG.tol_pos) and np.all(re_s[ok_s] <= TEST_CFG.tol_rot)
    _, p_chk = kin.fk_site_batch(chain, jnp.asarray(q_s[ok_s]), "flange")
    assert np.max(np.linalg.norm(np.asarray(p_chk) - p_t[ok_s], axis=1)) <= TEST_CFG.tol_pos
