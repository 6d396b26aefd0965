"""Batch sharding over every JAX device present (DESIGN.md "Scale").

A 1-D :class:`jax.sharding.Mesh` named ``"batch"`` over all devices, a
:class:`jax.sharding.NamedSharding` that splits the leading (batch) axis,
and padding of a batch to a multiple of the device count. Jitted vmapped
functions applied to arrays placed this way run data-parallel, one shard per
device; results come back sharded the same way. Multi-host runs use the same
calls after ``jax.distributed.initialize()``. Tests force several CPU devices
with ``XLA_FLAGS=--xla_force_host_platform_device_count=N``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

BATCH_AXIS = "batch"

__all__ = ["BATCH_AXIS", "batch_mesh", "batch_sharding", "replicated", "pad_batch", "shard_batch", "unpad"]


def batch_mesh(devices=None) -> Mesh:
    """1-D mesh with axis ``"batch"`` over ``devices`` (default: all)."""
    devs = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devs), (BATCH_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Split the leading axis over the mesh; other axes replicated."""
    return NamedSharding(mesh, PartitionSpec(BATCH_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def pad_batch(tree, multiple: int):
    """Pad every leaf's leading axis to a multiple of ``multiple`` by
    repeating the last element (valid inputs, results discarded).

    Returns ``(padded_tree, n)`` with ``n`` the original batch size.
    """
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        raise ValueError("pad_batch needs at least one array leaf")
    n = int(np.shape(leaves[0])[0])
    if any(int(np.shape(x)[0]) != n for x in leaves):
        raise ValueError("all leaves need the same leading (batch) size")
    if n == 0:
        raise ValueError("empty batch")
    pad = (-n) % multiple

    def _pad(x):
        if pad == 0:
            return x
        x = jnp.asarray(x)
        tail = jnp.repeat(x[-1:], pad, axis=0)
        return jnp.concatenate([x, tail], axis=0)

    return jax.tree_util.tree_map(_pad, tree), n


def shard_batch(tree, mesh: Mesh | None = None):
    """Pad to a multiple of the mesh size and place the batch axis sharded.

    Returns ``(sharded_tree, n, mesh)``; undo with :func:`unpad`.
    """
    mesh = batch_mesh() if mesh is None else mesh
    padded, n = pad_batch(tree, mesh.size)
    sh = batch_sharding(mesh)
    return jax.device_put(padded, sh), n, mesh


def unpad(tree, n: int):
    """Gather to host numpy and drop the padding rows."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[:n], tree)
