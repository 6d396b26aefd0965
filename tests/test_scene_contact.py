"""Gates S know the declared scene: the table top and axis-aligned boxes
(``feasibility.DeclaredScene``) are checked against the moving capsules at
every sample (``Stage.SCENE_CONTACT``); one kinematics package
(``kinematics.chain`` / ``arm`` / ``ik``) with the MJCF's velocity limits."""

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
from knowbody_jax.sim.tasks import TASKS

# escalation off (the file is about the scene checks; one compile for every test): the escalated cores are
# checked against the table in the slow variant of the descent test
CFG = F.FeasibilityConfig(max_samples=16, n_seeds=4, ik_iterations=16, path_iterations=4, max_translation=0.03,
                          max_rotation=0.15, escalate=False)
READY = np.asarray(kin.FR3_READY)


@pytest.fixture(scope="module")
def chain():
    return default_chain()


def _down_path(chain, z_end, n=3):
    R, p = kin.fk_site(chain, jnp.asarray(READY), "flange")
    quat = np.asarray(geo.mat_to_quat(R))
    P = np.stack([np.array([0.45, 0.0, z]) for z in np.linspace(0.3, z_end, n + 1)[1:]])
    return P, np.repeat(quat[None], n, axis=0)


def test_kinematics_package_keeps_the_public_names_and_the_velocity_limits():
    from knowbody_jax.kinematics import arm, chain as chain_mod, ik

    assert kin.Chain is chain_mod.Chain and kin.Arm is arm.Arm and kin.solve is ik.solve
    assert F.arm_from_chain is kin.arm_from_chain and F.halton is kin.halton
    model = TASKS["duck_box"].load_model()
    c = kin.Chain.from_mjmodel(model)
    np.testing.assert_array_equal(np.asarray(c.v_max), [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])


def test_the_one_ik_solver_reaches_a_pose_and_stays_in_limits(chain):
    arm = kin.arm_from_chain(chain, jnp.eye(3), jnp.zeros(3))
    q_goal = READY + np.array([0.2, 0.1, -0.1, 0.2, 0.1, -0.2, 0.3])
    R_t, p_t = kin.arm_tip(arm, jnp.asarray(q_goal))
    lo, hi = chain.q_min + 0.02, chain.q_max - 0.02
    q, pe, re = kin.solve(arm, jnp.asarray(READY), R_t, p_t, lo, hi, CFG, iterations=32)
    assert float(pe) < 1e-6 and float(re) < 1e-6
    assert np.all(np.asarray(q) >= np.asarray(lo)) and np.all(np.asarray(q) <= np.asarray(hi))


def test_box_distance_matches_dense_sampling(chain, getkey):
    """scene_slack for one box equals the brute-force capsule-box distance
    (dense points along each capsule axis, minus the radius and margin)."""
    arm = kin.arm_from_chain(chain, jnp.eye(3), jnp.zeros(3))
    lo, hi = np.array([0.3, -0.2, 0.0]), np.array([0.6, 0.2, 0.25])
    scene = F.declared_scene(boxes=[(lo, hi)])
    cfg = F.FeasibilityConfig(finger_scene_depth=0.0)
    qs = np.asarray(kin.random_configurations(getkey(), chain, 12, margin=0.1))

    def sdf(p):
        c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
        q = np.abs(p - c) - h
        return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(np.max(q, axis=-1), 0)

    t = np.linspace(0, 1, 4001)[:, None]
    for q in qs:
        Rs, ps, _, _ = kin.frame_lists(arm, jnp.asarray(q))
        got = float(F.scene_slack(arm, Rs, ps, scene, cfg))
        want = np.inf
        for c, f in enumerate(arm.cap_frame):
            if f == 0:
                continue
            R, p = np.asarray(Rs[f]), np.asarray(ps[f])
            a, b = p + R @ np.asarray(arm.cap_c0[c]), p + R @ np.asarray(arm.cap_c1[c])
            d = np.min(sdf(a + t * (b - a))) - float(arm.cap_radius[c]) - cfg.scene_margin
            want = min(want, d)
        assert abs(got - want) < 1e-5, (got, want)


@pytest.mark.parametrize("escalate", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_descending_into_the_table_is_scene_contact_in_both_cores(chain, escalate):
    """Both cores stop at the first sample within the table's margin; with
    the escalation on (slow: its two re-tracking stages compile), the
    re-tracked path is rejected the same way."""
    cfg = dataclasses.replace(CFG, escalate=escalate)
    P, Q = _down_path(chain, 0.05)
    table = F.table_scene()
    b = F.check_paths(chain, READY, P, Q, config=cfg, scene=table)
    assert int(b.stage[0]) == F.Stage.SCENE_CONTACT and not bool(b.path_feasible[0])
    s = F.check_path(chain, READY, np.eye(3), np.zeros(3), False, P, Q, np.ones(len(P), bool), config=cfg,
                     scene=table)
    assert int(s.stage) == F.Stage.SCENE_CONTACT
    assert (int(s.fail_segment), int(s.fail_sample)) == (int(b.fail_segment[0]), int(b.fail_sample[0]))
    # the failing sample is where the lowest capsule first comes within the margin
    arm = kin.arm_from_chain(chain, jnp.eye(3), jnp.zeros(3))
    idx = np.flatnonzero(np.asarray(b.path_mask[0]))  # checked samples; the last one failed
    q_ok = np.asarray(b.q_path[0, idx[-2]])
    Rs, ps, _, _ = kin.frame_lists(arm, jnp.asarray(q_ok))
    assert float(F.scene_slack(arm, Rs, ps, table, cfg)) >= 0
    # nothing declared: no contact is checked and the clearance is unknown, never clear
    n = F.check_paths(chain, READY, P, Q, config=cfg)
    assert int(n.stage[0]) != F.Stage.SCENE_CONTACT
    ok = F.check_paths(chain, READY, *_down_path(chain, 0.25), config=cfg)
    ok_t = F.check_paths(chain, READY, *_down_path(chain, 0.25), config=cfg, scene=table)
    assert bool(ok.path_feasible[0]) and bool(ok_t.path_feasible[0])
    assert int(ok.scene_clearance_status[0]) == F.Status.UNKNOWN
    assert int(ok_t.scene_clearance_status[0]) == F.Status.SUPPORTED


def test_declared_boxes_block_and_scenes_share_one_compile(chain):
    P, Q = _down_path(chain, 0.25)
    table = F.table_scene()
    F.check_paths(chain, READY, P, Q, config=CFG, scene=table)
    n0 = F.trace_count()
    block = F.declared_scene(planes=[F.TABLE_TOP], boxes=[((0.35, -0.1, 0.0), (0.55, 0.1, 0.22))])
    r = F.check_paths(chain, READY, P, Q, config=CFG, scene=block)
    assert int(r.stage[0]) == F.Stage.SCENE_CONTACT
    assert F.trace_count() == n0  # another scene, same compile


def test_scene_from_the_mujoco_model_declares_the_table_top():
    sc = F.scene_from_mjmodel(TASKS["duck_box"].load_model())
    boxes = np.asarray(sc.box_mask)
    tops = np.asarray(sc.box_hi)[boxes, 2]
    assert boxes.sum() >= 1 and np.any(np.abs(tops) < 1e-9)  # the table box: top face at z = 0
    with pytest.raises(ValueError, match="at most"):
        F.declared_scene(planes=[F.TABLE_TOP] * (F.MAX_PLANES + 1))
    with pytest.raises(ValueError, match="lo < hi"):
        F.declared_scene(boxes=[((0, 0, 0), (0, 1, 1))])
