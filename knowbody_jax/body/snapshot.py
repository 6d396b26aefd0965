"""The body snapshot B = (C, G, R, D, V) as one JAX pytree.

Paper: section "Body Representation and Initialization" (B = (C, G, R, D,
V): configuration, geometry, response, support, validation/versions),
eq:functional_point (G's part offsets r_j(g)), eq:motion_query (R's local
response), appendix "Representations and Model-Facing Contracts".

``BodySnapshot`` is the numeric body a query core takes: its array leaves
(the kinematic chain, the response model, the padded part-offset tables,
the wrist mounting and the tool axis, D's support box) are pytree children;
everything a core never traces (ids, component versions, camera models,
support mapping, the stored ``store.Body``) is one static ``SnapshotMeta``
that hashes by body id and dtype. It is decoded from the store's JSON by
``body.codec.decode_body`` and never reads the simulator.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

import knowbody_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp

from knowbody_jax._pytree import pytree_dataclass, static_field
from knowbody_jax.estimators import functional as fn

__all__ = ["PART_TABLE_SIZE", "SnapshotMeta", "BodySnapshot", "float_dtype", "pad_table", "empty_table"]

#: Entries of every padded part-offset table (fixed shapes: one compile).
PART_TABLE_SIZE = 8


def float_dtype():
    """The float dtype of decoded bodies: float64 under x64, else float32."""
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


def pad_table(openings, r, env, valid, dtype=None) -> fn.PartOffsetTable:
    """A ``PartOffsetTable`` padded to ``PART_TABLE_SIZE`` entries (padding
    invalid). Raises ``ValueError`` on more entries than that."""
    dt = float_dtype() if dtype is None else dtype
    n = len(openings)
    if n > PART_TABLE_SIZE:
        raise ValueError(f"a part table has {n} entries > PART_TABLE_SIZE={PART_TABLE_SIZE}")
    o = np.zeros(PART_TABLE_SIZE)
    rr = np.zeros((PART_TABLE_SIZE, 3))
    ee = np.zeros((PART_TABLE_SIZE, 3))
    vv = np.zeros(PART_TABLE_SIZE, bool)
    o[:n], rr[:n], ee[:n], vv[:n] = openings, r, env, valid
    return fn.PartOffsetTable(openings=jnp.asarray(o, dt), r_ee=jnp.asarray(rr, dt),
                              envelope=jnp.asarray(ee, dt), valid=jnp.asarray(vv))


def empty_table(dtype=None) -> fn.PartOffsetTable:
    """A padded table with no valid entry (a feature with no G dependency)."""
    return pad_table([0.0], [[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], [False], dtype)


@dataclasses.dataclass(frozen=True, eq=False)
class SnapshotMeta:
    """The host-side (static) part of a snapshot.

    body: the stored ``store.Body``; versions (V): component -> version;
    response_config: R's static ``ResponseConfig``; image_size: (W, H) of
    the wrist mode; part_range (G): part -> (g_min, g_max) of valid
    entries; cameras (C): camera models; support (D): D's data;
    response_source_ids / geometry_source_ids: the R fit and G pooling
    records; excitation_rank (D); dtype of the leaves.
    Equality and hash are by (body_id, dtype): one body id is one content.
    """

    body: Any
    body_id: str
    config_id: str
    versions: Mapping[str, str]
    response_config: Any
    image_size: tuple[int, int]
    part_range: Mapping[str, tuple[float, float]]
    cameras: Mapping[str, Any]
    support: Mapping[str, Any]
    response_source_ids: tuple[str, ...]
    geometry_source_ids: tuple[str, ...]
    excitation_rank: int
    dtype: Any

    def _key(self):
        return (self.body_id, str(np.dtype(self.dtype)))

    def __eq__(self, other):
        return isinstance(other, SnapshotMeta) and self._key() == other._key()

    def __hash__(self):
        return hash(self._key())


@pytree_dataclass
class BodySnapshot:
    """B = (C, G, R, D, V) decoded for the query cores.

    C: ``chain`` (kinematics.Chain), ``R_ee_cam`` / ``p_ee_cam`` (wrist
    mounting, OpenCV axes, flange frame: G's estimate when present, else
    C's), ``R_ee_tcp`` (tool axis frame: C's declared tcp, yawed about its
    approach axis to G's closing axis when G has one); G: ``parts`` (name -> PartOffsetTable padded to
    PART_TABLE_SIZE); R: ``response`` (ResponseModel or None); D:
    ``support_box`` (normalized image box) and ``motion_range`` (m). The
    rest (V's versions, ids, camera models, D's mapping) is ``meta``; its
    fields read as attributes of the snapshot.
    """

    chain: Any
    response: Any
    parts: Mapping[str, fn.PartOffsetTable]
    R_ee_cam: np.ndarray
    p_ee_cam: np.ndarray
    R_ee_tcp: np.ndarray
    support_box: np.ndarray
    motion_range: np.ndarray
    meta: SnapshotMeta = static_field()

    def __getattr__(self, name: str):
        # only called for names that are not fields: the static meta's
        if name != "meta" and "meta" in self.__dict__ and hasattr(self.meta, name):
            return getattr(self.meta, name)
        raise AttributeError(f"BodySnapshot has no attribute {name!r}")

    def part(self, name: str) -> fn.PartOffsetTable | None:
        """G's table of functional part ``name`` (None when G has none)."""
        return self.parts.get(name)

    def has_part(self, name: str) -> bool:
        r = self.meta.part_range.get(name)
        return r is not None and not math.isnan(r[0])
