"""The body B = (C, G, R, D, V): declared hardware, snapshot, codec, B0, revision.

Paper: section "Body Representation and Initialization" and appendix
"Representations and Model-Facing Contracts". The components of B_k:

- C, configuration: the kinematic chain (Craig DH, joint limits), declared
  tcp, gripper and camera models (``declared``; ``BodySnapshot.chain``,
  ``R_ee_cam`` / ``p_ee_cam``, ``R_ee_tcp``, ``cameras``).
- G, geometry: functional-part offsets r_j(g) with envelopes over the
  gripper opening (eq:functional_point, eq:functional_inverse;
  ``BodySnapshot.parts``, padded ``PartOffsetTable``); the fingers' closing
  axis and the wrist camera's mount as estimated by B0 (when present they
  override C's declared ones in ``BodySnapshot.R_ee_tcp`` / ``R_ee_cam`` /
  ``p_ee_cam`` / ``cameras``).
- R, response: the local image response J_B(u, v) of the wrist camera
  (eq:method_projection, eq:response_parameterization, eq:motion_query;
  ``BodySnapshot.response``).
- D, support: where R and G were measured (image box, motion range,
  excitation rank, openings; ``BodySnapshot.support`` / ``support_box``).
- V, validation and versions: provenance and holdouts, the component
  versions a rule depends on (eq:dependency; ``BodySnapshot.versions``).

Modules, one floor above ``kinematics``, ``estimators`` and ``store`` and
below ``queries``, ``harness`` and ``studies``:

- ``declared``: every declared hardware fact (H) in one place.
- ``snapshot``: ``BodySnapshot``, the pytree the query cores take.
- ``codec``: store JSON <-> snapshot, and the observation-record codec.
- ``init``: B0 = C(tau_0, H) as record -> fit -> publish (its record step
  drives the simulator through ``sim.survey``; imported on use, so
  ``snapshot`` / ``codec`` never import ``sim``).
- ``revision``: dependency-aware revision (alg:revision, eq:gap_revision,
  eq:dependency) and the one evaluation of K's applicability.
"""

from knowbody_jax.body import declared  # noqa: F401
from knowbody_jax.body.codec import (  # noqa: F401
    chain_from_component,
    decode_body,
    decode_response,
    decode_value,
    encode_chain,
    encode_response,
    observation_content,
    record_observation,
    response_config_for,
    response_config_of,
)
from knowbody_jax.body.snapshot import (  # noqa: F401
    PART_TABLE_SIZE,
    BodySnapshot,
    SnapshotMeta,
    empty_table,
    float_dtype,
    pad_table,
)

__all__ = [
    "declared",
    "BodySnapshot",
    "SnapshotMeta",
    "PART_TABLE_SIZE",
    "float_dtype",
    "pad_table",
    "empty_table",
    "decode_value",
    "encode_chain",
    "chain_from_component",
    "encode_response",
    "decode_response",
    "response_config_of",
    "response_config_for",
    "decode_body",
    "observation_content",
    "record_observation",
]
