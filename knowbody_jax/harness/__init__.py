"""The harness (paper appendices "Harness Execution and Timescales",
"Representations and Model-Facing Contracts", "Context Construction and
Canonical Prompts").

- ``contracts``: task contract, evidence record, evidence request and the
  decision contract (a strict discriminated union as a JSON Schema, parsed
  into dataclasses by ``parse_decision``, which never raises);
- ``clocks``: the four clocks (call i, interaction t, episode e, task tau)
  and the task budget with the paper's reasoning-round limits;
- ``context``: the context compiler (18 ordered blocks, 12k target / 24k
  hard bound, at most 10 images, loud ``ContextOverflow``);
- ``planners``: the ``Planner`` protocol, the read-only tools and their
  ``ToolBox``, and ``OpenAIPlanner`` (any OpenAI-compatible endpoint);
- ``testing_server``: a scripted local OpenAI-compatible HTTP server;
- ``task_contracts``: the contracts of the four simulated evaluation tasks.

The loop itself lives in modules that touch the simulator and the queries
(and so import jax / mujoco); import them directly:

- ``robot``: the ``Robot`` protocol and ``MujocoRobot``;
- ``executor``: ``Executor`` (gates S on fresh telemetry, retiming, records);
- ``verifier``: ``ScriptedVerifier`` (separate context, scoped verdicts);
- ``scripted``: ``ScriptedPlanner`` (knowbody, native and oracle modes) over ``skills``;
- ``memory``: ``EpisodeMemory`` (the episode's decisions, outcomes, tool
  digests, reviews, direction answers; checkpointed) and
  ``build_planner_inputs`` (every context block from its source);
- ``episode``: ``run_episode`` (algorithm alg:online_loop, checkpoints,
  experience).

This package's own namespace is plain Python with I/O; no jax import.
"""

from knowbody_jax.harness.clocks import REASONING_ROUND_LIMITS, ROLES, Budget, Charge, Clocks, Resource
from knowbody_jax.harness.context import (
    BLOCK_NAMES,
    BLOCKS,
    DEFAULT_CONTROL_CONTRACT,
    DEFAULT_DROP_ORDER,
    MANDATORY_BLOCKS,
    PLANNER_INSTRUCTION,
    BlockReport,
    BodyPin,
    CompiledContext,
    ContextConfig,
    ContextError,
    ContextOverflow,
    ImageInput,
    PlannerInputs,
    compile_context,
    decision_requirements,
)
from knowbody_jax.harness.contracts import (
    DECISION_KINDS,
    EPISTEMIC_STATUSES,
    ERROR_CODES,
    FRAMES,
    ContractError,
    Decision,
    DecisionBinding,
    Displacement,
    DoneDecision,
    EvidenceRecord,
    EvidenceRequest,
    FunctionalContract,
    GiveUpDecision,
    GripperCommand,
    MotionDecision,
    MotionLimits,
    MotionPlan,
    ObserveDecision,
    Orientation,
    PoseTarget,
    Segment,
    StateUpdateProposal,
    TaskContract,
    decision_schema,
    evidence_record_schema,
    evidence_request_schema,
    parse_decision,
    parse_evidence_record,
    parse_task_contract,
    task_contract_schema,
)
from knowbody_jax.harness.planners import (
    READ_ONLY_TOOLS,
    TOOL_SPECS,
    DictToolBox,
    OpenAIPlanner,
    Planner,
    PlannerResult,
    Rejection,
    RetryPolicy,
    ToolBox,
    ToolCallRecord,
    query_response,
    resolve_api_key,
    tool_specs,
)

__all__ = [
    # clocks
    "REASONING_ROUND_LIMITS", "ROLES", "Budget", "Charge", "Clocks", "Resource",
    # context
    "BLOCK_NAMES", "BLOCKS", "DEFAULT_CONTROL_CONTRACT", "DEFAULT_DROP_ORDER", "MANDATORY_BLOCKS",
    "PLANNER_INSTRUCTION", "BlockReport", "BodyPin", "CompiledContext", "ContextConfig", "ContextError",
    "ContextOverflow", "ImageInput", "PlannerInputs", "compile_context", "decision_requirements",
    # contracts
    "DECISION_KINDS", "EPISTEMIC_STATUSES", "ERROR_CODES", "FRAMES", "ContractError", "Decision",
    "DecisionBinding", "Displacement", "DoneDecision", "EvidenceRecord", "EvidenceRequest", "FunctionalContract",
    "GiveUpDecision", "GripperCommand", "MotionDecision", "MotionLimits", "MotionPlan", "ObserveDecision",
    "Orientation", "PoseTarget", "Segment", "StateUpdateProposal", "TaskContract", "decision_schema",
    "evidence_record_schema", "evidence_request_schema", "parse_decision", "parse_evidence_record",
    "parse_task_contract", "task_contract_schema",
    # planners
    "READ_ONLY_TOOLS", "TOOL_SPECS", "DictToolBox", "OpenAIPlanner", "Planner", "PlannerResult", "Rejection",
    "RetryPolicy", "ToolBox", "ToolCallRecord", "query_response", "resolve_api_key", "tool_specs",
]
