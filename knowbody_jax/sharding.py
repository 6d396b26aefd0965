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

__all__ = ["BATCH_AXIS", "batch_mesh", "batch_sharding", "replicated", "pad_batch", "shard_batch", "unpad",
           "round_up", "pad_to", "sharded_spec", "placed", "batch_map"]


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


def round_up(n: int, multiple: int) -> int:
    """Smallest multiple of ``multiple`` that is >= ``n`` (and >= ``multiple``)."""
    return max(1, -(-int(n) // int(multiple))) * int(multiple)


def pad_to(tree, size: int):
    """Pad every leaf's leading axis to exactly ``size`` rows by repeating the
    last row (host NumPy leaves stay NumPy, others become jax arrays).
    ``size`` below the batch size raises ValueError."""

    def _pad(x):
        n = int(np.shape(x)[0])
        if n > size:
            raise ValueError(f"batch of {n} rows does not fit {size}")
        if n == size:
            return x
        if isinstance(x, np.ndarray):
            return np.concatenate([x, np.repeat(x[-1:], size - n, axis=0)], axis=0)
        x = jnp.asarray(x)
        return jnp.concatenate([x, jnp.repeat(x[-1:], size - n, axis=0)], axis=0)

    return jax.tree_util.tree_map(_pad, tree)


def sharded_spec(tree, sharding):
    """``jax.ShapeDtypeStruct`` tree of ``tree`` (arrays or structs) carrying
    ``sharding``: specs to lower / compile a program for placed inputs."""
    return jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(tuple(x.shape) if hasattr(x, "shape") else np.shape(x),
                                       x.dtype if hasattr(x, "dtype") else jnp.result_type(x), sharding=sharding),
        tree)


def placed(compiled):
    """Wrap an ahead-of-time ``Compiled`` so that its positional arguments
    are first put on the shardings it was compiled for (a no-op for arrays
    already placed there; slices and host arrays are moved)."""
    in_sh = compiled.input_shardings[0]

    def call(*args):
        return compiled(*jax.device_put(args, tuple(in_sh)))

    call.compiled = compiled
    return call


def batch_map(fn, mesh: Mesh, batched):
    """``fn`` run per shard: ``jax.shard_map`` with the leading axis of the
    arguments flagged in ``batched`` (one bool per positional argument, each
    covering that argument's whole pytree) split over the mesh, the others
    replicated, and every output split over the mesh.

    Each device runs ``fn`` on its own rows only, so a per-row (vmapped)
    ``fn`` gives each row the result it gets unsharded; nothing is left to
    the automatic partitioner (which, for the MJX pose stage of the response
    study, returned wrong camera poses on the second shard).
    """
    specs = tuple(PartitionSpec(BATCH_AXIS) if b else PartitionSpec() for b in batched)
    return jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=PartitionSpec(BATCH_AXIS), check_vma=False)
