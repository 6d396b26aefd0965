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


# ------------------------------------------------- declared object appearance
#: How each task's objects look and how big they are (the task contract's
#: object descriptors; chosen from the objects' declared colours and sizes in
#: sim_assets/task_*.xml, never read from the simulator at run time).
#: ``hsv``: OpenCV HSV ranges (H 0..180, S, V 0..255), a pixel matching any
#: range is a candidate; ``shape``: "sphere" (``radius_m``: the centre is
#: behind the visible surface), "upright" (a vertical body of horizontal
#: radius ``radius_m``; ``ref_below_top_m``: the reported point lies that far
#: under the highest visible point), "footprint" (a flat or open object of
#: ``half_size_m`` (x, y) resting on the table, reported at ``ref_z_m``);
#: ``min_top_z_m``: a candidate region's highest point must reach this height
#: (rejects the flat table landmarks of the same colour); ``max_point_z_m``: points higher than this are not the object's (flat and
#: low objects);  ``max_extent_m``:
#: the largest horizontal size a region of the object may have;
#: ``geometry``: declared sizes the skills use (m).
OBJECT_APPEARANCE = {
    "duck_box": {
        "duck": {"hsv": [((18, 120, 90), (34, 255, 255))], "shape": "upright", "radius_m": 0.032,
                 "ref_below_top_m": 0.066, "min_top_z_m": 0.045, "max_extent_m": 0.16,
                 "geometry": {"body_radius": 0.032, "head_radius": 0.02, "top_to_body_centre": 0.066,
                              "top_to_head_centre": 0.02}},
        "paper_box": {"hsv": [((17, 8, 70), (32, 46, 255))], "shape": "footprint", "half_size_m": (0.078, 0.078),
                      "ref_z_m": 0.0, "min_top_z_m": 0.02, "max_point_z_m": 0.075, "max_extent_m": 0.30,
                      "geometry": {"inner_half_size": (0.07, 0.07, 0.035), "inner_centre_z": 0.039}},
    },
    "push_apple": {
        "apple": {"hsv": [((0, 120, 80), (8, 255, 255)), ((172, 120, 80), (180, 255, 255))], "shape": "sphere",
                  "radius_m": 0.04, "min_top_z_m": 0.05, "max_extent_m": 0.14, "geometry": {"radius": 0.04}},
        "paper_region": {"hsv": [((0, 0, 205), (180, 28, 255))], "shape": "footprint",
                         "half_size_m": (0.075, 0.105), "ref_z_m": 0.0005, "min_top_z_m": -1.0, "max_point_z_m": 0.006,
                         "max_extent_m": 0.40, "geometry": {"half_size": (0.075, 0.105, 0.0005), "top_z": 0.001}},
    },
    "marker_write": {
        "marker": {"hsv": [((100, 80, 15), (130, 255, 200))], "shape": "upright", "radius_m": 0.008,
                   "ref_below_top_m": 0.0665, "min_top_z_m": 0.05, "max_extent_m": 0.16,
                   "geometry": {"radius": 0.008, "top_to_centre": 0.0665, "centre_to_tip": 0.065,
                                "centre_to_top_site": 0.065}},
        "paper": {"hsv": [((0, 0, 205), (180, 28, 255))], "shape": "footprint", "half_size_m": (0.105, 0.075),
                  "ref_z_m": 0.0005, "min_top_z_m": -1.0, "max_point_z_m": 0.006, "max_extent_m": 0.40,
                  "geometry": {"half_size": (0.105, 0.075, 0.0005), "top_z": 0.001}},
    },
    "pour": {
        "bottle_src": {"hsv": [((96, 90, 100), (112, 205, 255))], "shape": "upright", "radius_m": 0.032,
                       "ref_below_top_m": 0.11, "min_top_z_m": 0.05, "max_extent_m": 0.16,
                       "geometry": {"outer_half_size": (0.032, 0.032, 0.055), "inner_half_size": (0.026, 0.026, 0.052),
                                    "inner_centre_z": 0.058, "top_z": 0.11}},
        "bottle_dst": {"hsv": [((36, 25, 90), (62, 120, 255))], "shape": "footprint", "half_size_m": (0.043, 0.043),
                       "ref_z_m": 0.0, "min_top_z_m": 0.02, "max_point_z_m": 0.095, "max_extent_m": 0.20,
                       "geometry": {"inner_half_size": (0.035, 0.035, 0.042), "inner_centre_z": 0.048}},
    },
}
#: Task-state appearance: the pour task's water (blue spheres of radius
#: ``radius_m``, ``n`` of them) and the marker's ink (dark blue on white).
TASK_STATE_APPEARANCE = {
    "pour": {"water": {"hsv": [((100, 150, 120), (118, 255, 255))], "radius_m": 0.006, "n": 30}},
    "marker_write": {"ink": {"hsv": [((95, 60, 20), (135, 255, 200)), ((0, 0, 0), (180, 255, 90))],
                             "max_height_m": 0.004, "digit_height_m": 0.06}},
}
