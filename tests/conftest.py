"""Test configuration (Kidger's habits): x64 on, strict dtype promotion,
rank promotion raises, full-precision matmuls, and a PRNG key fixture."""

import os

# XLA's default optimisation level costs 10-15 s per compile on a 2-core CPU;
# -O0 compiles ~4x faster and gives the same numbers at test sizes. Studies and
# benchmarks keep the default. A user's own XLA_FLAGS setting wins.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import knowbody_jax  # noqa: E402,F401  (sets the MJX CPU XLA flags before jax loads)

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_default_matmul_precision", "highest")


@pytest.fixture
def key():
    return jax.random.key(0)


@pytest.fixture
def getkey():
    """A fresh key per call, deterministic per test."""
    state = {"k": jax.random.key(1234)}

    def _next():
        state["k"], sub = jax.random.split(state["k"])
        return sub

    return _next
