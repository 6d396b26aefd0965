"""The JAX chain against MuJoCo, the DH table, finite differences, itself."""

import knowbody_jax  # noqa: F401

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from knowbody_jax import kinematics as kin
from knowbody_jax.sim.assets import default_chain, load_model

N = 1000


@pytest.fixture(scope="module")
def model():
    return load_model()


@pytest.fixture(scope="module")
def chain():
    return default_chain()


@pytest.fixture(scope="module")
def qs(chain):
    return kin.random_configurations(jax.random.key(42), chain, N)


def test_fk_matches_mj_kinematics(model, chain, qs):
    Rb, pb = jax.jit(jax.vmap(kin.body_poses, in_axes=(None, 0)))(chain, qs)
    Rs, ps = jax.jit(jax.vmap(kin.site_poses, in_axes=(None, 0)))(chain, qs)
    data = mujoco.MjData(model)
    bid = [model.body(n).id for n in chain.body_names]
    sid = [model.site(n).id for n in chain.site_names]
    qs_np = np.asarray(qs)
    ep = er = 0.0
    for i in range(N):
        data.qpos[:] = model.qpos0
        data.qpos[:7] = qs_np[i]
        mujoco.mj_kinematics(model, data)
        ep = max(ep, np.abs(data.xpos[bid] - pb[i]).max(), np.abs(data.site_xpos[sid] - ps[i]).max())
        er = max(
            er,
            np.abs(data.xmat[bid].reshape(-1, 3, 3) - Rb[i]).max(),
            np.abs(data.site_xmat[sid].reshape(-1, 3, 3) - Rs[i]).max(),
        )
    # rotation-matrix entries within 1e-9 bound the rotation angle error by ~1e-9 rad
    assert ep < 1e-9, ep
    assert er < 1e-9, er


def test_flange_matches_dh_table(chain, qs):
    R0, p0 = kin.fk_body(chain, jnp.zeros(7), "link0")
    Rd, pd = jax.vmap(kin.dh_flange_pose)(qs)
    Rf, pf = kin.fk_site_batch(chain, qs, "flange")
    pf_rel = jnp.einsum("ji,bj->bi", R0, pf - p0[None, :])
    Rf_rel = jnp.einsum("ji,bjk->bik", R0, Rf)
    assert float(jnp.abs(pf_rel - pd).max()) < 1e-9
    ang = jax.vmap(lambda a, b: kin.geo.rotation_angle(a, b))(Rf_rel, Rd)
    assert float(ang.max()) < 1e-9


def test_ready_pose_matches_published_flange_position(chain):
    # Franka's "ready" flange position is about (0.307, 0, 0.590) in the base frame.
    _, p = kin.fk_site(chain, jnp.asarray(kin.FR3_READY), "flange")
    np.testing.assert_allclose(np.asarray(p), [0.3069, 0.0, 0.5903], atol=1e-3)


@pytest.mark.parametrize("site", ["tcp", "flange"])
def test_jacobian_matches_finite_differences_and_mujoco(model, chain, qs, site):
    J = jax.vmap(kin.site_jacobian, in_axes=(None, 0, None))(chain, qs[:20], site)
    fk = jax.jit(lambda q: kin.fk_site(chain, q, site))
    log = jax.jit(kin.geo.so3_log)
    eps = 1e-6
    data = mujoco.MjData(model)
    for i in range(20):
        q = qs[i]
        R0, p0 = fk(q)
        for k in range(7):
            dq = jnp.zeros(7).at[k].set(eps)
            R1, p1 = fk(q + dq)
            Rm, pm = fk(q - dq)
            np.testing.assert_allclose(J[i, :3, k], (p1 - pm) / (2 * eps), atol=1e-8)
            w = log(R1 @ R0.T) - log(Rm @ R0.T)
            np.testing.assert_allclose(J[i, 3:, k], w / (2 * eps), atol=1e-7)
        data.qpos[:] = model.qpos0
        data.qpos[:7] = np.asarray(q)
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, jp, jr, model.site(site).id)
        np.testing.assert_allclose(J[i], np.vstack([jp, jr])[:, :7], atol=1e-10)


def test_batched_equals_unbatched_and_no_recompile(chain, qs):
    traces = {"n": 0}

    @jax.jit
    def f(q):
        traces["n"] += 1
        return jax.vmap(lambda x: kin.fk_site(chain, x, "tcp")[1])(q)

    a = f(qs[:64])
    b = f(qs[64:128])  # new batch, same shape: no retrace
    assert traces["n"] == 1
    one = jnp.stack([kin.fk_site(chain, qs[64 + i], "tcp")[1] for i in range(4)])
    np.testing.assert_allclose(b[:4], one, atol=1e-12)
    assert not np.allclose(a, b)


def test_float32_agrees_with_float64(chain, qs):
    c32 = chain.astype(jnp.float32)
    _, p64 = kin.fk_site_batch(chain, qs[:100], "tcp")
    _, p32 = kin.fk_site_batch(c32, qs[:100].astype(jnp.float32), "tcp")
    assert p32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(p32), np.asarray(p64), atol=1e-5)


def test_wrong_joint_shape_raises_with_expected_shape(chain):
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        kin.fk_site(chain, jnp.zeros(6), "tcp")
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        jax.jit(lambda q: kin.fk_site(chain, q, "tcp"))(jnp.zeros((2, 7)))
    with pytest.raises(KeyError, match="no_such_site"):
        kin.fk_site(chain, jnp.zeros(7), "no_such_site")


def test_self_collision_positive_at_ready_negative_when_folded(chain):
    ready = jnp.asarray(kin.FR3_READY)
    assert float(kin.self_collision_distance(chain, ready)) > 0.03  # Franka's safety distance
    # Fold the arm into itself: elbow fully bent, wrist folded back onto the forearm/base.
    folded = {
        # elbow fully bent: the hand comes back onto the link1 column
        "elbow_folded": ([0.0, 0.0, 0.0, -3.04, 0.0, 0.6, 0.0], {"sc_link1", "sc_palm"}),
        # shoulder forward and elbow folded: the hand is driven into the column
        "shoulder_forward": ([0.0, 1.78, 0.0, -3.0, 0.0, 0.6, 0.0], {"sc_link1", "sc_palm"}),
    }
    for name, (q, pair) in folded.items():
        d = kin.self_collision_distances(chain, jnp.asarray(q))
        k = int(jnp.argmin(d))
        assert float(d[k]) < 0.0, name
        assert {chain.cap_names[chain.pair_i[k]], chain.cap_names[chain.pair_j[k]]} == pair, name


def test_self_collision_is_differentiable(chain, qs):
    g = jax.vmap(jax.grad(lambda q: kin.self_collision_distance(chain, q)))(qs[:50])
    assert bool(jnp.all(jnp.isfinite(g)))
    assert float(jnp.abs(g).max()) > 0.0
    # gradient matches finite differences at a generic point
    q = qs[3]
    dist = jax.jit(lambda x: kin.self_collision_distance(chain, x))
    gk = jax.grad(dist)(q)
    e = 1e-6
    fd = jnp.stack([(dist(q.at[k].add(e)) - dist(q.at[k].add(-e))) / (2 * e) for k in range(7)])
    np.testing.assert_allclose(gk, fd, atol=1e-6)


def test_segment_distance_known_cases():
    f = jax.jit(kin.segment_distance)
    z = jnp.zeros(3)
    ex, ey = jnp.array([1.0, 0, 0]), jnp.array([0, 1.0, 0])
    # crossing segments one unit apart in z
    assert float(f(-ex, ex, -ey + jnp.array([0, 0, 1.0]), ey + jnp.array([0, 0, 1.0]))) == pytest.approx(1.0)
    # parallel, overlapping, 0.5 apart
    assert float(f(z, ex, ey * 0.5, ex + ey * 0.5)) == pytest.approx(0.5)
    # collinear, disjoint: gap 1
    assert float(f(z, ex, 2 * ex, 3 * ex)) == pytest.approx(1.0)
    g = jax.grad(lambda a: f(z, ex, a, a + ex))(ey * 0.5)
    assert bool(jnp.all(jnp.isfinite(g)))
