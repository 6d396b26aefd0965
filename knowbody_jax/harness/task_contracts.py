"""Task contracts of the four simulated evaluation tasks (paper section
"Real-Robot Evaluation", listing ``lst:task_evidence``).

Each contract carries the task text, success criteria, the diagnostic scope,
the reasoning-round limit of section "Tasks and metrics" (duck 30, push 30,
writing 80, pour 100) and the declared planner-facing motion limits (per
segment translation <= 0.6 m and rotation <= 2.4 rad, at most 16 segments,
gripper 0..85 mm, base-frame workspace box above the table).
"""

from __future__ import annotations

from knowbody_jax.body import declared
from knowbody_jax.harness.clocks import REASONING_ROUND_LIMITS
from knowbody_jax.harness.contracts import MotionLimits, TaskContract

__all__ = ["EVAL_TASKS", "TASK_TEXT", "contract_for", "DEFAULT_LIMITS"]

#: The evaluation tasks in the paper's order (a)-(d).
EVAL_TASKS = ("duck_box", "push_apple", "marker_write", "pour")

DEFAULT_LIMITS = MotionLimits(max_translation_m=0.6, max_rotation_rad=2.4, max_segments=16,
                              gripper_opening_m=(declared.GRIPPER_CLOSED_M, declared.GRIPPER_STROKE_M),
                              workspace_base_m=((0.15, 0.85), (-0.45, 0.45), (-0.05, 0.80)))

TASK_TEXT = {
    "duck_box": ("Pick up the rubber duck from the table and place it inside the paper box.",
                 ("the duck rests inside the box's inner volume", "the gripper no longer holds the duck")),
    "push_apple": ("Push the apple across the table until it rests on the white paper region. Do not grasp it.",
                   ("the apple's centre is over the white paper", "the apple is at rest")),
    "marker_write": ("Take the marker from its holder and write the requested digit on the paper.",
                     ("the ink trace on the paper matches the requested digit",)),
    "pour": ("Pick up the source bottle and pour its water into the target bottle.",
             ("at least half of the water is inside the target bottle",)),
}


def contract_for(task_name: str, *, digit: str | None = None) -> TaskContract:
    """The task contract of ``task_name`` (one of ``EVAL_TASKS`` or
    ``bread_basket``); ``digit`` is appended to the writing task's text."""
    if task_name not in TASK_TEXT:
        raise KeyError(f"no task contract for {task_name!r}; tasks: {', '.join(TASK_TEXT)}")
    text, criteria = TASK_TEXT[task_name]
    if task_name == "marker_write" and digit is not None:
        text = f"{text} The digit is {digit!r}."
    return TaskContract(
        task_id=task_name, task=text, success_criteria=criteria,
        diagnostic_scope="probing motions that test a stated body or contact hypothesis",
        max_diagnostic_actions=None, max_analysis_calls=None, max_model_calls=None, stagnation_window=8,
        max_reasoning_rounds=REASONING_ROUND_LIMITS[task_name] if task_name in REASONING_ROUND_LIMITS else 30,
        motion_limits=DEFAULT_LIMITS)
