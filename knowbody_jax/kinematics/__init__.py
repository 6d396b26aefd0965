"""The one kinematics of the body's chain C.

* ``chain``: ``Chain`` (from an MJCF: bodies, joints, limits, velocity
  limits ``v_max`` from the custom numeric ``fr3_velocity_limits``, sites,
  self-collision capsules), forward kinematics, the geometric Jacobian and
  capsule self-collision distances.
* ``arm``: the same chain folded into per-joint frames with an attachment
  (``Arm``), the fast form the solver's inner loop evaluates (equal to
  ``chain`` to 1e-12 in float64).
* ``ik``: the one IK solver (saturated Levenberg-Marquardt; multi-seed cold
  solves are built on it in ``feasibility``).

``from knowbody_jax import kinematics as kin; kin.Chain, kin.fk_site, ...``
"""

from knowbody_jax import geometry as geo  # noqa: F401  (kept as kin.geo, as in the old module)
from knowbody_jax.kinematics.chain import (  # noqa: F401
    FR3_DH,
    FR3_JOINTS,
    FR3_READY,
    HIGHEST,
    Chain,
    body_poses,
    capsule_world,
    dh_flange_pose,
    fk_body,
    fk_site,
    fk_site_batch,
    random_configurations,
    segment_distance,
    self_collision_distance,
    self_collision_distances,
    site_jacobian,
    site_poses,
)
from knowbody_jax.kinematics.arm import (  # noqa: F401
    Arm,
    arm_collision_distances,
    arm_from_chain,
    arm_tip,
    arm_tip_jacobian,
    collision_distances_small,
    frame_lists,
    frames,
    segment_distances_rows,
    tip_and_distance,
    tip_pose,
)
from knowbody_jax.kinematics.ik import (  # noqa: F401
    bound_eps,
    cholesky_solve,
    halton,
    lm_iterations,
    lm_step,
    pose_error,
    residual,
    seed,
    seeds,
    solve,
)
