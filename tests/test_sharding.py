"""Batch sharding helpers and the sharded calibration sweep (1 vs 2 devices)."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from knowbody_jax import sharding


def test_pad_batch_to_device_multiple_and_unpad():
    tree = {"a": jnp.arange(5), "b": jnp.ones((5, 3))}
    padded, n = sharding.pad_batch(tree, 4)
    assert n == 5 and padded["a"].shape == (8,) and padded["b"].shape == (8, 3)
    assert np.array_equal(np.asarray(padded["a"][5:]), [4, 4, 4])  # repeats the last row
    same, n1 = sharding.pad_batch(tree, 5)
    assert n1 == 5 and same["a"].shape == (5,)
    with pytest.raises(ValueError):
        sharding.pad_batch({"a": jnp.arange(3), "b": jnp.arange(4)}, 2)
    mesh = sharding.batch_mesh()
    placed, n2, _ = sharding.shard_batch(tree, mesh)
    assert placed["a"].sharding.is_equivalent_to(sharding.batch_sharding(mesh), 1)
    back = sharding.unpad(jax.jit(lambda t: jax.tree_util.tree_map(lambda x: 2 * x, t))(placed), n2)
    assert np.array_equal(back["a"], 2 * np.arange(5)) and back["b"].shape == (5, 3)
    assert mesh.axis_names == (sharding.BATCH_AXIS,) and mesh.size == len(jax.devices())


SWEEP_ARGS = [
    "--n-candidates", "40", "--resamples", "200", "--groups", "8", "--batch", "32",
    "--skip-power", "--skip-boundary", "--skip-throughput", "--no-plot",
]


def _launch(tmp_path, n_devices):
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith("--xla_force_host_platform_device_count")]
    if n_devices > 1:
        flags = [f"--xla_force_host_platform_device_count={n_devices}"] + flags
    env["XLA_FLAGS"] = " ".join(flags)
    env.pop("JAX_ENABLE_X64", None)
    js, npz = tmp_path / f"sweep{n_devices}.json", tmp_path / f"sweep{n_devices}.npz"
    cmd = [sys.executable, "-m", "knowbody_jax.studies.calibration_sweep", *SWEEP_ARGS,
           "--json", str(js), "--save-arrays", str(npz), "--out", str(tmp_path / "plots")]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    return proc, js, npz


def test_sweep_same_result_on_two_forced_host_devices(tmp_path):
    runs = [_launch(tmp_path, n) for n in (1, 2)]
    outs = []
    for proc, js, npz in runs:
        log, _ = proc.communicate(timeout=240)
        assert proc.returncode == 0, log
        outs.append((json.loads(js.read_text()), dict(np.load(npz))))
    (j1, a1), (j2, a2) = outs
    assert j1["n_devices"] == 1 and j2["n_devices"] == 2
    assert j1["n_candidates"] == j2["n_candidates"] >= 40
    assert j1["null_publication_rate"] == j2["null_publication_rate"]
    assert set(a1) == set(a2)
    for k in ("candidate", "published", "disc_reason", "val_reason", "n_groups_scored", "group_mask"):
        np.testing.assert_array_equal(a1[k], a2[k], err_msg=k)
    for k in ("threshold", "bound", "estimate", "D"):
        np.testing.assert_allclose(a1[k], a2[k], rtol=1e-6, atol=1e-7, equal_nan=True, err_msg=k)
    # the sweep did real work: candidates reached validation with several outcomes
    assert a1["candidate"].sum() >= 40 and len(np.unique(a1["val_reason"][a1["candidate"]])) >= 2
