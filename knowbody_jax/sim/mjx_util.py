"""Helpers for running MJX inside this project's strict JAX settings.

The project (and its tests) run with strict dtype promotion and rank
promotion set to raise; MJX's own code relies on implicit promotion. Wrap any
function that traces MJX with ``@mjx_traced`` so its body traces under
permissive promotion while everything around it stays strict.
"""

from __future__ import annotations

import functools

import jax


def mjx_traced(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with jax.numpy_rank_promotion("allow"), jax.numpy_dtype_promotion("standard"):
            return fn(*args, **kwargs)

    return wrapper


def put_model(model):
    """``mjx.put_model`` under permissive promotion."""
    from mujoco import mjx

    return mjx_traced(mjx.put_model)(model)


def put_data(model, data):
    from mujoco import mjx

    return mjx_traced(mjx.put_data)(model, data)


@mjx_traced
def rollout(mx, dx, n_steps: int):
    """Step one MJX world ``n_steps`` times (jit/vmap-able).

    With x64 on, ``put_data`` makes int32 index fields that ``step`` returns
    as int64, and a scan carry must keep its types: the carry is cast to
    ``step``'s output types first (``eval_shape``, no extra compile).
    """
    from mujoco import mjx

    out = jax.eval_shape(mjx.step, mx, dx)
    dx = jax.tree_util.tree_map(lambda x, s: x.astype(s.dtype), dx, out)
    return jax.lax.scan(lambda s, _: (mjx.step(mx, s), None), dx, None, length=n_steps)[0]
