"""The public batched-IK peer of ``knowbody bench feasibility``
(pytorch_kinematics' PseudoInverseIK, issue #18): skipped cleanly where it
is not installed; where it is, the same FR3 (its FK equals ours) and our
acceptance criteria, not its own."""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from knowbody_jax import feasibility as F
from knowbody_jax import kinematics as kin
from knowbody_jax.sim.assets import default_chain
from knowbody_jax.studies import bench_feasibility as BF


def test_peer_absent_is_skipped_and_the_benchmark_still_runs(monkeypatch):
    monkeypatch.setitem(sys.modules, "pytorch_kinematics", None)  # `import pytorch_kinematics` now fails
    direct = BF.peer_pytorch_kinematics(None, None, None, None, F.FeasibilityConfig(), None)
    assert direct["status"] == "skipped" and "pytorch_kinematics" in direct["reason"]

    res = BF.run(BF.Config(cold_sizes=(8,), only="cold", baseline_n=1, seeds=2, ik_iterations=2))
    s = BF.summarize(res)
    peer = s["peer"]
    assert peer["status"] == "skipped" and "not installed" in peer["reason"] and peer["batch"] == 8
    assert "ours_over_peer" not in peer
    (row,) = s["cold"]  # the rest ran: our cold solve, its acceptance, the baseline
    assert row["batch"] == 8 and row["after"]["acceptance"]["n"] == 8
    assert s["cold_baseline_solves_per_s"] > 0 and s["paths"] == []


@pytest.fixture(scope="module")
def peer_setup():
    pytest.importorskip("torch")
    pytest.importorskip("pytorch_kinematics")
    chain = default_chain(dtype_name="float64")
    eye, zero = jnp.eye(3, dtype=chain.dtype), jnp.zeros(3, chain.dtype)
    return chain, kin.arm_from_chain(chain, eye, zero)


def test_peer_chain_fk_equals_ours(peer_setup):
    import torch

    chain, arm = peer_setup
    serial = BF.peer_chain(chain, "flange", limit_margin=0.02)
    assert serial.dtype == torch.float64
    assert tuple(serial.get_joint_parameter_names()) == chain.joint_names
    np.testing.assert_allclose(serial.low.numpy(), np.asarray(chain.q_min) + 0.02)
    np.testing.assert_allclose(serial.high.numpy(), np.asarray(chain.q_max) - 0.02)
    q = np.asarray(kin.random_configurations(jax.random.key(3), chain, 256, 0.0))
    H = serial.forward_kinematics(torch.tensor(q)).get_matrix().numpy()
    R, p, _ = jax.vmap(lambda x: kin.tip_and_distance(arm, x))(jnp.asarray(q))
    assert np.abs(H[:, :3, 3] - np.asarray(p)).max() < 1e-5  # m
    assert np.abs(H[:, :3, :3] - np.asarray(R)).max() < 1e-5
    # and it is not trivially so: another site of the chain is elsewhere
    tcp = BF.peer_chain(chain, "tcp").forward_kinematics(torch.tensor(q)).get_matrix().numpy()
    assert np.linalg.norm(tcp[:, :3, 3] - np.asarray(p), axis=1).min() > 0.1


def test_peer_is_accepted_by_our_checks(peer_setup):
    chain, arm = peer_setup
    cfg = F.FeasibilityConfig(n_seeds=4, ik_iterations=16)
    R_t, p_t = BF.reachable_targets(chain, arm, 8, 11, cfg)
    q0 = jnp.asarray(kin.FR3_READY, chain.dtype)
    out = BF.peer_pytorch_kinematics(chain, arm, R_t, p_t, cfg, q0, repeats=1, recipes=("matched",))
    assert out["status"] == "measured", out
    assert out["seeds"] == 4 and out["dtype"] == "float64" and out["solves_per_s"] > 0
    r = out["recipes"]["matched"]
    assert r["max_iterations"] == 16 and out["acceptance"]["n"] == 8
    assert out["acceptance"]["accepted"] >= 6  # reachable targets, our seeds
    assert r["pos_err_p50_m"] <= cfg.tol_pos and r["rot_err_p50_rad"] <= cfg.tol_rot  # by our FK

    # the verdict is ours: a collision margin no pose meets rejects what the peer calls converged
    strict = F.FeasibilityConfig(n_seeds=4, ik_iterations=16, collision_margin=1.0)
    out2 = BF.peer_pytorch_kinematics(chain, arm, R_t, p_t, strict, q0, repeats=1, recipes=("matched",))
    r2 = out2["recipes"]["matched"]
    assert out2["acceptance"]["accepted"] == 0
    assert r2["peer_converged_rate"] >= 0.75 and r2["peer_converged_not_accepted"] == round(8 * r2["peer_converged_rate"])
