"""Response study sharded over forced host devices: 1 vs 2 devices give the
same figures (issue 8), and the sharding helpers it uses."""

import json
import os
import subprocess
import sys
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from knowbody_jax import sharding

# E = 3 episodes in chunks of 2: padded to 4, two chunks, the last one half
# padding; one device runs 2 episodes per call, two devices 1 each.
TINY = ["--episodes", "3", "--batch", "2", "--noise", "1", "--outliers", "0.2", "--throughput-episodes", "4",
        "--baseline-episodes", "1", "--repeats", "1", "--fast-compile", "--no-calibration", "--no-plot"]
# Float tolerance of the figures. Per episode the simulation and fit are the
# same program on every shard, but XLA CPU code for a batch of 1 and of 2
# rounds differently (float32 inputs differ by ~1e-7 relative, measured);
# the least-squares fit and the medians carry that to ~2e-4 relative.
RTOL = 1e-3


def _run(n_dev, path, cache):
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={n_dev}"
    env.pop("JAX_ENABLE_X64", None)
    cmd = [sys.executable, "-m", "knowbody_jax.studies.response_study", *TINY, "--cache-dir", cache,
           "--json", str(path)]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.mark.slow  # two study subprocesses (tests/test_sharding.py checks sharding in the default set)
def test_response_study_same_figures_on_one_and_two_devices(tmp_path):
    cache = os.path.join(tempfile.gettempdir(), "knowbody_jax_test_response_sharding_cache")
    paths = {n: tmp_path / f"dev{n}.json" for n in (1, 2)}
    procs = {n: _run(n, paths[n], cache) for n in (1, 2)}  # side by side (2 cores)
    for n, p in procs.items():
        out, _ = p.communicate(timeout=300)
        assert p.returncode == 0, out[-3000:]
    f1, f2 = (json.loads(paths[n].read_text()) for n in (1, 2))
    assert (f1["n_devices"], f2["n_devices"]) == (1, 2)
    assert f1["padded_episodes"] == f2["padded_episodes"] == 4 and f1["batch"] == f2["batch"] == 2
    for k in ("median_direction_error_deg", "p95_direction_error_deg", "median_camera_rotation_error_deg",
              "median_holdout_residual_px", "envelope_median_halfwidth_mm"):
        assert f1[k] is not None and f2[k] == pytest.approx(f1[k], rel=RTOL), k
    for k in ("unknown_rate_out_of_support", "n_out_of_support", "envelope_coverage"):
        assert f1[k] is not None and f2[k] == f1[k], k
    assert len(f1["conditions"]) == len(f2["conditions"])
    for c1, c2 in zip(f1["conditions"], f2["conditions"]):
        assert (c1["excitation"], c1["noise_px"], c1["outlier_fraction"]) == (
            c2["excitation"], c2["noise_px"], c2["outlier_fraction"])
        for k in ("fit_supported", "query_supported", "rank", "unknown_rate_out_of_support",
                  "supported_rate_in_support"):
            assert c1.get(k) == c2.get(k), (c1["excitation"], k)
        for k in ("direction_error_deg", "holdout_residual_px"):
            assert c1[k]["n"] == c2[k]["n"]
            if c1[k]["median"] is not None:
                assert c2[k]["median"] == pytest.approx(c1[k]["median"], rel=RTOL)


def test_pad_to_batch_map_and_placed_programs():
    mesh = sharding.batch_mesh()
    n = sharding.round_up(3, mesh.size)
    assert n % mesh.size == 0 and n >= 3 and sharding.round_up(0, 4) == 4
    x = np.arange(6.0).reshape(3, 2)
    xp = sharding.pad_to(x, n + 2)
    assert isinstance(xp, np.ndarray) and xp.shape == (n + 2, 2) and np.array_equal(xp[3:], np.repeat(x[-1:], n - 1, 0))
    with pytest.raises(ValueError):
        sharding.pad_to(x, 2)
    keys = sharding.pad_to(jax.random.split(jax.random.key(0), 3), n)
    bs = sharding.batch_sharding(mesh)

    def per_row(k, scale):  # per-episode draws from the episode's own key
        return jax.vmap(lambda kk: scale * jax.random.normal(kk, (2,), scale.dtype))(k)

    f = jax.jit(sharding.batch_map(per_row, mesh, (True, False)))
    spec = (sharding.sharded_spec(keys, bs), sharding.sharded_spec(jnp.float32(2.0), sharding.replicated(mesh)))
    assert spec[0].shape == (n,) and spec[0].sharding == bs
    run = sharding.placed(f.lower(*spec).compile())
    got = sharding.unpad(run(keys, jnp.float32(2.0)), 3)  # host keys: put on the mesh by ``placed``
    ref = np.asarray(per_row(jax.random.split(jax.random.key(0), 3), jnp.float32(2.0)))
    np.testing.assert_array_equal(got, ref)
