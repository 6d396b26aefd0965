"""Task skills of the scripted planners (see ``skills.base``). The
simulator references the skill tests use (true part offsets, oracle round
execution) live in ``knowbody_jax.sim.oracle``."""

from knowbody_jax.harness.skills.base import (  # noqa: F401
    DOWN_QUAT, Done, Feedback, GiveUp, ImageGoal, Round, Skill, SkillBody, Step, down_quat, mat_to_quat, quat_to_mat,
)
