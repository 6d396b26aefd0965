"""The four stores (paper appendix "Representations and Model-Facing Contracts").

- ``evidence``: E, append-only, content-addressed, hash-chained (SQLite WAL + blobs).
- ``state``: M_t, the episode's working state with selective staleness.
- ``knowledge``: K, its rules and their status (applicability is evaluated in
  ``knowbody_jax.body.revision``).
- ``registry``: versioned bodies B = (C, G, R, D, V), episode pins, publication
  at episode boundaries.
- ``facade``: the directory layout (``Store``) and CLI helpers.

No jax import here: the stores are plain Python with I/O.
"""

from knowbody_jax.store.blobs import BlobCorrupt, BlobMissing, BlobRef, BlobStore
from knowbody_jax.store.canonical import (
    CanonicalJSONError,
    canonical_json,
    content_hash,
    decode_array,
    encode_array,
    normalize,
    sha256_hex,
)
from knowbody_jax.store.evidence import (
    GENESIS_HASH,
    KNOWN_KINDS,
    EvidenceError,
    EvidenceStore,
    MissingSource,
    NotAnEvidenceStore,
    Problem,
    Record,
    RecordNotFound,
    TamperedEvidence,
    VerifyReport,
)
from knowbody_jax.store.facade import (
    STORE_VERSION,
    NotAStore,
    Store,
    StoreError,
    StoreFormatError,
    StoreReport,
    StoreTampered,
    inspect_record,
    inspect_records,
    is_store,
    list_records,
    read_marker,
    remove_store,
    show_record,
    verify_store,
)
from knowbody_jax.store.knowledge import (
    Knowledge,
    Rule,
    RuleStatus,
    changed_components,
)
from knowbody_jax.store.registry import (
    COMPONENTS,
    PROVENANCE_KINDS,
    Body,
    BodyComponent,
    BoundaryReport,
    ConfigurationMismatch,
    EpisodeOpen,
    EpisodePin,
    NoPublishedBody,
    NotARegistry,
    Provenance,
    Registry,
    RegistryError,
    blob_field,
    config_id_of,
    decode_field,
)
from knowbody_jax.store.state import (
    DEPENDENCY_KINDS,
    Attachment,
    AttachmentStatus,
    Counterevidence,
    Dependency,
    EpistemicStatus,
    Hypothesis,
    PendingTest,
    ProgressItem,
    SceneClaim,
    StaleDependency,
    WorkingState,
)

__all__ = [
    # canonical / blobs
    "CanonicalJSONError", "canonical_json", "content_hash", "decode_array", "encode_array", "normalize",
    "sha256_hex", "BlobCorrupt", "BlobMissing", "BlobRef", "BlobStore",
    # evidence
    "GENESIS_HASH", "KNOWN_KINDS", "EvidenceError", "EvidenceStore", "MissingSource", "NotAnEvidenceStore", "Problem",
    "Record", "RecordNotFound", "TamperedEvidence", "VerifyReport",
    # facade
    "STORE_VERSION", "NotAStore", "Store", "StoreError", "StoreFormatError", "StoreReport", "StoreTampered",
    "inspect_record", "inspect_records", "is_store", "list_records", "read_marker", "remove_store", "show_record", "verify_store",
    # knowledge
    "Knowledge", "Rule", "RuleStatus", "changed_components",
    # registry
    "COMPONENTS", "PROVENANCE_KINDS", "Body", "BodyComponent", "BoundaryReport", "ConfigurationMismatch",
    "EpisodeOpen", "EpisodePin", "NoPublishedBody", "NotARegistry", "Provenance", "Registry", "RegistryError", "blob_field",
    "config_id_of", "decode_field",
    # state
    "DEPENDENCY_KINDS", "Attachment", "AttachmentStatus", "Counterevidence", "Dependency", "EpistemicStatus",
    "Hypothesis", "PendingTest", "ProgressItem", "SceneClaim", "StaleDependency", "WorkingState",
]
