"""Task skills of the scripted planners (see ``skills.base``)."""

from knowbody_jax.harness.skills.base import (  # noqa: F401
    DOWN_QUAT, Done, Feedback, GiveUp, OracleOutcome, Round, Skill, Step, down_quat, execute_round_oracle,
    mat_to_quat, quat_to_mat, true_part_offset_ee,
)
