"""Body estimators: response fit and direction query, offset pooling,
functional-part relations (and, from other modules, intervals and rules).

Each submodule is imported on its own; add new modules below.
"""

from knowbody_jax.estimators.response import (  # noqa: F401
    DirectionResult,
    FitMasks,
    Reason as ResponseReason,
    ResponseConfig,
    ResponseModel,
    ResponseStats,
    Transitions,
    TranslationResponse,
    camera_rotation_from_response,
    direction_query,
    fit_response,
    fit_response_with_masks,
    jacobian_at,
    normalized_intrinsics,
    response_from_camera,
    translation_response,
)
from knowbody_jax.estimators.synthetic import (  # noqa: F401
    random_rotation,
    synthetic_transitions,
)
from knowbody_jax.estimators.offsets import (  # noqa: F401
    PoolConfig,
    Reason as PoolReason,
    PooledOffset,
    pool_offsets,
)
from knowbody_jax.estimators.functional import (  # noqa: F401
    FunctionalConfig,
    Offset,
    PartOffsetTable,
    PartPoint,
    Reason as FunctionalReason,
    Relations,
    functional_inverse,
    functional_point,
    gap_condition,
    offset_at,
    relations,
    table_from_pooled,
)
from knowbody_jax.estimators import intervals  # noqa: F401
from knowbody_jax.estimators.rules import (  # noqa: F401
    ApproachRecords,
    BlockFeatures,
    BlockOutcomes,
    DiscoveryReason,
    Events,
    FingertipGeometry,
    FrozenPredictions,
    RuleCandidate,
    RuleConfig,
    RuleDependency,
    RuleState,
    SlotStatus,
    ValidationBlock,
    ValidationConfig,
    ValidationReason,
    ValidationReport,
    dependent_rules,
    discover,
    freeze_predictions,
    gap_feature,
    gap_revision,
    group_bootstrap,
    make_events,
    publish,
    register_block,
    revise_rule,
    validate,
)
