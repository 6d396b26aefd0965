"""Endpoint reachability and sampled-path feasibility of proposed tip motions.

The paper's third body relation (sec:interaction, paragraph "Expose full-arm
feasibility"; fig:pipeline (c); no equation label): a valid
endpoint does not certify the path to it. For every proposed path this module

1. solves the final waypoint by damped least squares / Levenberg-Marquardt
   from several seeds (the measured joints q0 first, then deterministic Halton
   restarts) -> ``endpoint_reachable``;
2. samples each segment (start -> waypoint 0 -> waypoint 1 ...) with positions
   linear and orientations by slerp, at most ``max_translation`` m and
   ``max_rotation`` rad apart, solves each sample from the previous sample's
   joint solution, and checks convergence, joint limits, workspace, capsule
   self-collision and joint-step continuity -> ``path_feasible`` and the first
   failed stage (segment, sample, ``Stage``).

Where the sequential solve fails (IK or joint limit) but a cold multi-seed
solve of the same sample pose succeeds, the pose is reachable only on another
IK branch: the failure is reported as ``Stage.DISCONTINUITY`` (a branch flip),
like a converged sample whose joint step exceeds ``max_joint_step``.

Joint limits are respected inside the solver by saturating each step (the
step is scaled so q stays in [q_min + m, q_max - m]; joints pinned at a bound
whose last step pushed outward are removed from the Jacobian), never by
clamping a solution after the fact.

Declared scene geometry (``DeclaredScene``: support planes such as the table
top z = 0, axis-aligned boxes; padded and masked, so one compile serves every
scene) is checked at every sample against the moving capsules, fingers
included (``scene_margin``; ``finger_scene_depth`` for the fingers folded at
the closed pose): a contact is ``Stage.SCENE_CONTACT``, and a feasible path
has ``scene_clearance_status`` SUPPORTED (clear of what was declared). With
no declared scene it is ``Status.UNKNOWN``: geometry nothing declared is
never assumed clear. ``attachment_clearance_status`` is ``UNKNOWN`` unless the
caller asserts ``attachment_known`` (the held tool, if any, is covered by the
chain's capsules), and never reported clear for an invalid path.

Only the failures are escalated (``FeasibilityConfig.escalate``): a path
whose tracking failed is tracked again with more LM iterations a sample and
a joint-centring null-space term (``escalated_config``;
``kinematics.lm_step``), so that the redundant arm's self-motion stays off
the limit margins (branch-consistent continuation); a path that fails that
too is tracked a third time with the pull going to its start configuration
instead of the middle of the ranges (``posture_config``: centring can carry
the self-motion far from the start and onto another joint's margin later);
each stage replaces the verdict only where the path then passes every
check, so an infeasible path stays rejected; an endpoint solve no
seed passed continues its best seed; a cold target of ``solve_ik_batch``
no seed reached gets ``escalation_seeds`` new Halton seeds too
(``cold_solve_escalated``). Batches re-solve only the failed lanes, in
chunks (``escalate_lanes``), so the cost follows the failures. A target that
``beyond_reach`` certifies unreachable (the tip frame's joint anchor, fixed
by the target pose, farther from the first joint than the sum of the link
offsets) is never escalated, and its cold solves try one seed: an
unreachable request stays cheap.

The cold solves (endpoint, flip classification) run after the path scans,
behind one ``lax.cond`` for the whole batch: a batch whose paths are all
feasible (the executor's usual single check) or invalid skips them.

One path at a time (``check_path`` / ``check_path_arm``, what a body query
runs) goes through a latency core with the same samples, solves and
verdicts: a ``while_loop`` over only the samples the path needs, stopping at
the first failure; the endpoint solve only when the path fails, the flip
solve only when it fails at IK / JOINT_LIMIT, each trying the q0 seed alone
before the Halton restarts (``cold_solve_seeded``; same valid verdict as
``cold_solve``). Its buffers are all kept at a few hundred bytes (frame lists
instead of stacks, capsule distances as coordinate rows, one constant per
Halton column): XLA's CPU runtime then runs the program sequentially in one
thread, whereas one buffer above ~512 bytes anywhere in it (even in an
untaken ``cond`` branch) switches it to concurrent thunk execution, measured
at ~80 us plus ~1 us per op on the 2 shared cores. Warm: 0.46 ms vs 5.5 ms
for the batched core on a batch of one (``bench_queries``, float32, 2-sample
path).

Everything is pure and jitted; ``check_paths_core`` is vmapped over paths and
one compile serves every batch of the same padded shape. ``check_paths`` pads
the batch to buckets (paths to a power of two, min 8; waypoints to a power of
two) so that common calls do not recompile.

Shapes: P paths, W waypoints, S = ``config.max_samples`` samples per segment,
nq joints. Frames: every pose is in the base (= world) frame; the tip frame is
the flange site composed with the attachment (R_flange_tip, p_flange_tip).
Units m, rad; quaternions wxyz.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from knowbody_jax import geometry as geo
from knowbody_jax import kinematics as kin
from knowbody_jax._pytree import pytree_dataclass
from knowbody_jax.status import Status, describe

HIGHEST = jax.lax.Precision.HIGHEST

# the solver's arm and IK live in ``kinematics`` (one kinematics, one IK
# solver); these names stay here for callers of the old module layout
Arm = kin.Arm
arm_from_chain = kin.arm_from_chain
arm_tip = kin.arm_tip
arm_tip_jacobian = kin.arm_tip_jacobian
arm_collision_distances = kin.arm_collision_distances
tip_pose = kin.tip_pose
halton = kin.halton


def _mm(A, B):
    """A @ B as a broadcast product and sum (fused by XLA; see
    ``kinematics.arm``)."""
    return jnp.sum(A[..., :, :, None] * B[..., None, :, :], axis=-2)


def _mv(A, x):
    return jnp.sum(A * x[..., None, :], axis=-1)


class Stage(enum.IntEnum):
    """First failed stage of a path (``NONE`` = feasible)."""

    NONE = 0
    IK = 1
    JOINT_LIMIT = 2
    WORKSPACE = 3
    SELF_COLLISION = 4
    DISCONTINUITY = 5
    INVALID_INPUT = 6
    SCENE_CONTACT = 7


class Reason(enum.IntEnum):
    """Per-path reason code. 1-2 accompany a SUPPORTED verdict; >= 3 INVALID."""

    OK = 0
    PATH_INFEASIBLE = 1
    ENDPOINT_UNREACHABLE = 2
    NONFINITE_INPUT = 3
    NON_UNIT_QUATERNION = 4
    EMPTY_MASK = 5
    TOO_MANY_SAMPLES = 6
    BAD_ATTACHMENT = 7
    START_OUT_OF_LIMITS = 8


@dataclasses.dataclass(frozen=True)
class FeasibilityConfig:
    """Static settings (hashable; a jit static argument).

    max_translation (m) / max_rotation (rad): spacing of path samples.
    max_samples: samples per segment cap S (static padding); a segment that
      needs more is reported invalid (``TOO_MANY_SAMPLES``), never
      under-sampled.
    tol_pos (m) / tol_rot (rad): IK convergence tolerances.
    ik_iterations: LM iterations per seed of a cold (endpoint) solve.
    path_iterations: LM iterations per path sample (warm-started).
    damping: LM damping floor lambda_0; the damping is lambda_0 + |e|^2 / 2
      (error-scaled, Sugihara's choice), so far seeds take cautious steps.
    max_iteration_step (rad): trust region, max |dq| of one LM iteration.
    n_seeds: cold-solve seeds (q0 + n_seeds - 1 Halton restarts).
    max_joint_step (rad): continuity bound on max |dq| between samples.
    workspace_lo / workspace_hi (m): box the tip position must stay in (the
      declared workspace; its floor lies below the table top, which is a
      declared support surface of the scene, checked as SCENE_CONTACT).
    scene_margin (m): smallest allowed distance of a moving capsule to a
      declared scene surface (``DeclaredScene``); less is SCENE_CONTACT.
    finger_capsules / finger_scene_depth (m): the capsules of the fingers,
      which C folds at the closed-finger pose, and how far each may reach
      past ``scene_margin`` into a declared surface: the closed-pose capsule
      reaches 20 mm below the pads of the open 2F-85-like gripper (14 mm of
      finger travel back plus the 6 mm round end past the pads, fr3.xml), and
      the fingertips are the acting part that touches what it grasps.
    collision_margin (m): smallest allowed capsule surface distance.
    joint_limit_margin (rad): the solver keeps q in [q_min + m, q_max - m].
    quat_tol: allowed | |quat| - 1 | of an input quaternion.
    classify_flips: run a cold solve at the first failed sample to tell a
      branch flip (DISCONTINUITY) from an unreachable pose.
    site: chain site the attachment is relative to.
    unroll_path_iterations: unroll the per-sample LM loop inside the path
      scan (None = on accelerators only). Default False: on one H100 the
      unrolled scan was not faster (1.08e7 vs 1.18e7 sample-solves/s at
      10240 paths), and on the CPU it only lengthens the compile.
    escalate: solve the failures again, harder (``escalated_config``,
      ``cold_solve_escalated``): a cold target that no seed reached, and a
      path whose tracking failed, unless the target lies beyond the arm's
      reach (``beyond_reach``). Only failures pay for it; what passed the
      first time is returned as it was.
    escalation_seeds / escalation_iterations: a failed cold target is solved
      again from its best first-round solution and ``escalation_seeds`` new
      Halton seeds (the sequence continued), ``escalation_iterations`` LM
      iterations each.
    escalation_path_iterations / escalation_null_gain: a failed path is
      tracked again with this many LM iterations a sample and the
      joint-centring null-space term of ``kinematics.lm_step`` (gain), so
      that the self-motion of the redundant arm stays off the limit margins
      (branch-consistent continuation).
    escalation_posture: with ``escalate``, a path the escalated tracking
      still misses is tracked a third time with the posture term
      (``posture_config``; off: the one-stage escalation of before).
    escalation_share: batches re-solve their failures in chunks of
      max(1, P // escalation_share) lanes, as many chunks as there are
      failures (a while loop: none when nothing failed).
    path_null_gain: null-space gain of the per-sample path solve (0 = plain
      LM; ``escalated_config`` sets it).
    path_substeps: the per-sample solve reaches its target from the previous
      solution's tip pose in this many equal steps (1 = directly).
    path_posture: the null-space term's weak pull goes to the path's start
      configuration (clipped into the margin limits) instead of the middle
      of the joint ranges (``kinematics.lm_step``'s ``q_ref``; the push off
      the bounds is the same): the self-motion stays near the start's
      branch. ``posture_config`` sets it for the second escalation stage.
    path_fallback: a path whose tracking failed is tracked once more with
      ``posture_config`` in the same program, even with ``escalate`` off
      (``rerun_config`` sets it: the host-level rerun of a failed path runs
      both escalation stages in one program). With ``escalate`` on the
      second stage runs where ``escalation_posture`` (default True).
    """

    max_translation: float = 0.02
    max_rotation: float = 0.1
    max_samples: int = 32
    tol_pos: float = 1e-3
    tol_rot: float = 1e-2
    ik_iterations: int = 16
    path_iterations: int = 4
    damping: float = 1e-4
    max_iteration_step: float = 0.5
    n_seeds: int = 16
    max_joint_step: float = 0.3
    workspace_lo: tuple = (-1.0, -1.0, -0.1)
    workspace_hi: tuple = (1.0, 1.0, 1.3)
    collision_margin: float = 0.01
    scene_margin: float = 0.005
    finger_capsules: tuple = ("sc_finger_left", "sc_finger_right")
    finger_scene_depth: float = 0.02
    joint_limit_margin: float = 0.02
    quat_tol: float = 1e-3
    classify_flips: bool = True
    site: str = "flange"
    unroll_path_iterations: bool | None = False
    escalate: bool = True
    escalation_seeds: int = 16
    escalation_iterations: int = 48
    escalation_path_iterations: int = 8
    escalation_null_gain: float = 0.05
    escalation_share: int = 128
    escalation_posture: bool = True
    path_null_gain: float = 0.0
    path_substeps: int = 1
    path_posture: bool = False
    path_fallback: bool = False

    def __post_init__(self):
        for name in ("max_translation", "max_rotation", "tol_pos", "tol_rot", "damping",
                     "max_iteration_step", "max_joint_step", "quat_tol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"FeasibilityConfig.{name} must be a finite positive number, got {v!r}")
        for name in ("max_samples", "ik_iterations", "path_iterations", "n_seeds", "escalation_seeds",
                     "escalation_iterations", "escalation_path_iterations", "escalation_share", "path_substeps"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"FeasibilityConfig.{name} must be an int >= 1, got {v!r}")
        for name in ("workspace_lo", "workspace_hi"):
            v = getattr(self, name)
            if not (isinstance(v, tuple) and len(v) == 3 and all(isinstance(x, (int, float)) for x in v)):
                raise ValueError(f"FeasibilityConfig.{name} must be a tuple of 3 numbers, got {v!r}")
        if not all(a < b for a, b in zip(self.workspace_lo, self.workspace_hi)):
            raise ValueError("FeasibilityConfig.workspace_lo must be below workspace_hi on every axis")
        if self.joint_limit_margin < 0 or self.collision_margin < -1:
            raise ValueError("joint_limit_margin must be >= 0")
        for name in ("scene_margin", "finger_scene_depth", "escalation_null_gain", "path_null_gain"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"FeasibilityConfig.{name} must be a finite number >= 0, got {v!r}")
        if not (isinstance(self.finger_capsules, tuple) and all(isinstance(x, str) for x in self.finger_capsules)):
            raise ValueError("FeasibilityConfig.finger_capsules must be a tuple of capsule names")


# ------------------------------------------------------------ declared scene
#: Padded sizes of ``DeclaredScene`` (one compile serves every scene).
MAX_PLANES = 4
MAX_BOXES = 4
#: The project's scenes put the table top at z = 0 in the base frame
#: (sim_assets/scene.xml): normal +z, offset 0.
TABLE_TOP = ((0.0, 0.0, 1.0), 0.0)


@pytree_dataclass
class DeclaredScene:
    """Static scene geometry the scene / task declares, padded and masked, so
    that every scene shares one compile (sec:interaction, "Expose full-arm
    feasibility": gates S check what is declared; what nothing declared stays
    ``unknown``).

    plane_n (MAX_PLANES, 3) unit normals toward the free side, plane_d
    (MAX_PLANES,) offsets: the free half-space is n . x >= d (m);
    plane_mask (MAX_PLANES,) bool. box_lo, box_hi (MAX_BOXES, 3): axis-aligned
    boxes in the base frame (m); box_mask (MAX_BOXES,) bool.
    """

    plane_n: jax.Array
    plane_d: jax.Array
    plane_mask: jax.Array
    box_lo: jax.Array
    box_hi: jax.Array
    box_mask: jax.Array

    @property
    def n_declared(self) -> int:
        return int(np.sum(np.asarray(self.plane_mask))) + int(np.sum(np.asarray(self.box_mask)))


def declared_scene(planes=(), boxes=(), dtype=None) -> DeclaredScene:
    """Host-side builder: ``planes`` [((nx, ny, nz), d), ...] (normal
    normalised here), ``boxes`` [((x0, y0, z0), (x1, y1, z1)), ...].
    ValueError on more than MAX_PLANES / MAX_BOXES, a zero normal, a
    non-finite number or an empty box."""
    dt = np.dtype(dtype or (jnp.float64 if jax.config.jax_enable_x64 else jnp.float32))
    planes, boxes = list(planes), list(boxes)
    if len(planes) > MAX_PLANES or len(boxes) > MAX_BOXES:
        raise ValueError(f"a declared scene holds at most {MAX_PLANES} planes and {MAX_BOXES} boxes, got "
                         f"{len(planes)} and {len(boxes)}")
    n = np.zeros((MAX_PLANES, 3))
    n[:, 2] = 1.0
    d, pm = np.zeros(MAX_PLANES), np.zeros(MAX_PLANES, bool)
    for k, (nk, dk) in enumerate(planes):
        nk = np.asarray(nk, float).reshape(3)
        if not (np.all(np.isfinite(nk)) and math.isfinite(float(dk)) and np.linalg.norm(nk) > 1e-9):
            raise ValueError(f"plane {k}: normal {nk.tolist()} / offset {dk!r} must be finite and non-zero")
        n[k], d[k], pm[k] = nk / np.linalg.norm(nk), float(dk), True
    lo, hi, bm = np.zeros((MAX_BOXES, 3)), np.zeros((MAX_BOXES, 3)), np.zeros(MAX_BOXES, bool)
    for k, (a, b) in enumerate(boxes):
        a, b = np.asarray(a, float).reshape(3), np.asarray(b, float).reshape(3)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.all(a < b)):
            raise ValueError(f"box {k}: corners {a.tolist()} / {b.tolist()} must be finite with lo < hi")
        lo[k], hi[k], bm[k] = a, b, True
    return DeclaredScene(plane_n=jnp.asarray(n, dt), plane_d=jnp.asarray(d, dt), plane_mask=jnp.asarray(pm),
                         box_lo=jnp.asarray(lo, dt), box_hi=jnp.asarray(hi, dt), box_mask=jnp.asarray(bm))


def table_scene(dtype=None) -> DeclaredScene:
    """The table top of the project's scenes (``TABLE_TOP``) as the one
    declared support surface."""
    return declared_scene(planes=[TABLE_TOP], dtype=dtype)


def scene_from_mjmodel(model, robot_root: str = "link0", dtype=None) -> DeclaredScene:
    """The static, colliding geometry of a MuJoCo scene: planes and
    axis-aligned boxes attached to the world body (no joint moves them;
    contype or conaffinity set), outside the robot's subtree; the tops of
    boxes are support surfaces like the table. ValueError when the scene
    declares more than the padded sizes."""
    import mujoco

    planes, boxes = [], []
    for g in range(model.ngeom):
        if model.geom_bodyid[g] != 0 or not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue
        R = _np_quat_mat(model.geom_quat[g])
        pos = np.asarray(model.geom_pos[g], float)
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            planes.append((R[:, 2], float(R[:, 2] @ pos)))
        elif model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX and np.allclose(np.abs(R), np.round(np.abs(R))):
            half = np.abs(R) @ np.asarray(model.geom_size[g], float)
            boxes.append((pos - half, pos + half))
    del robot_root  # world-body geoms are never part of the robot's subtree
    return declared_scene(planes, boxes, dtype)


def _np_quat_mat(q):
    w, x, y, z = (float(v) for v in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _empty_scene_like(dt) -> DeclaredScene:
    return DeclaredScene(plane_n=jnp.zeros((MAX_PLANES, 3), dt).at[:, 2].set(1.0), plane_d=jnp.zeros(MAX_PLANES, dt),
                         plane_mask=jnp.zeros(MAX_PLANES, bool), box_lo=jnp.zeros((MAX_BOXES, 3), dt),
                         box_hi=jnp.ones((MAX_BOXES, 3), dt), box_mask=jnp.zeros(MAX_BOXES, bool))


def _scene_or_empty(scene, dt) -> DeclaredScene:
    if scene is None:
        return _empty_scene_like(dt)
    return jax.tree_util.tree_map(lambda x: x if x.dtype == jnp.bool_ else jnp.asarray(x, dt), scene)


_GOLDEN = 0.5 * (math.sqrt(5.0) - 1.0)


def _box_sdf_rows(p, lo, hi):
    """Signed distance (n,) of points given as 3 rows of (n,) to the box
    [lo, hi] (3,): negative inside. Convex in p."""
    c = [0.5 * (lo[k] + hi[k]) for k in range(3)]
    h = [0.5 * (hi[k] - lo[k]) for k in range(3)]
    q = [jnp.abs(p[k] - c[k]) - h[k] for k in range(3)]
    out = jnp.sqrt(sum(jnp.maximum(qk, 0.0) ** 2 for qk in q))
    return out + jnp.minimum(jnp.maximum(jnp.maximum(q[0], q[1]), q[2]), 0.0)


def scene_slack(arm: kin.Arm, Rs, ps, scene: DeclaredScene, cfg: FeasibilityConfig):
    """Smallest (capsule surface distance to a declared scene surface) minus
    the capsule's allowed margin over the moving capsules: < 0 is
    SCENE_CONTACT; +inf when the scene declares nothing. Rs, ps: frame lists
    (``kinematics.frame_lists``). Capsules fixed to the world frame (the base
    link, mounted on the table) are not checked. Plane: exact (the lower end
    point); box: exact up to the golden-section tolerance (the distance of a
    segment point to a box is convex along the segment)."""
    dt = ps[0].dtype
    moving = [c for c, f in enumerate(arm.cap_frame) if f > 0]
    inf = jnp.asarray(jnp.inf, dt)
    if not moving:
        return inf
    w0, w1 = [], []
    for c in moving:
        f = arm.cap_frame[c]
        w0.append(ps[f] + _mv(Rs[f], arm.cap_c0[c]))
        w1.append(ps[f] + _mv(Rs[f], arm.cap_c1[c]))
    r0 = [jnp.stack([x[k] for x in w0]) for k in range(3)]
    r1 = [jnp.stack([x[k] for x in w1]) for k in range(3)]
    credit = np.array([cfg.finger_scene_depth if arm.cap_names[c] in cfg.finger_capsules else 0.0 for c in moving])
    rad = arm.cap_radius[np.asarray(moving, np.int32)] + jnp.asarray(cfg.scene_margin - credit, dt)
    best = jnp.full((len(moving),), jnp.inf, dt)
    for k in range(MAX_PLANES):
        n, d = scene.plane_n[k], scene.plane_d[k]
        h0 = n[0] * r0[0] + n[1] * r0[1] + n[2] * r0[2] - d
        h1 = n[0] * r1[0] + n[1] * r1[1] + n[2] * r1[2] - d
        best = jnp.minimum(best, jnp.where(scene.plane_mask[k], jnp.minimum(h0, h1), inf))
    for k in range(MAX_BOXES):
        lo, hi = scene.box_lo[k], scene.box_hi[k]
        at = lambda t: _box_sdf_rows([r0[i] + t * (r1[i] - r0[i]) for i in range(3)], lo, hi)  # noqa: E731

        def gs(_, c):
            a, b = c
            x1, x2 = b - _GOLDEN * (b - a), a + _GOLDEN * (b - a)
            left = at(x1) <= at(x2)
            return jnp.where(left, a, x1), jnp.where(left, x2, b)

        def box_distance():
            a, b = jax.lax.fori_loop(0, 24, gs, (jnp.zeros_like(best), jnp.ones_like(best)))
            return jnp.minimum(jnp.minimum(at(0.5 * (a + b)), at(jnp.zeros_like(best))), at(jnp.ones_like(best)))

        # an undeclared (masked) box costs nothing where the program is
        # sequential (a real branch); under vmap both sides run, as before
        dk = jax.lax.cond(scene.box_mask[k], box_distance, lambda: jnp.full_like(best, jnp.inf))
        best = jnp.minimum(best, jnp.where(scene.box_mask[k], dk, inf))
    return jnp.min(best - rad)


@pytree_dataclass
class FeasibilityResult:
    """Per-path verdicts (leading axis P; unbatched functions drop it).

    status, reason (P,) int32: ``Status`` and ``Reason``; INVALID paths carry
      no verdict (both booleans False, stage INVALID_INPUT).
    endpoint_reachable, path_feasible (P,) bool.
    stage (P,) int32 ``Stage``; fail_segment, fail_sample (P,) int32: first
      failed segment (0 = start -> waypoint 0) and sample within it (0-based;
      sample s sits at t = (s + 1) / n); -1 where none. For invalid input
      fail_segment is the offending waypoint where one is identifiable.
    q_path (P, W*S, nq): joint solution of every sample; path_mask (P, W*S):
      samples actually checked (valid, up to and including the first failure).
    n_samples (P,) int32: samples the path needs.
    q_end (P, nq), end_pos_err (P,) m, end_rot_err (P,) rad: best cold
      endpoint solution (the tracked path's last sample where that is valid).
    worst_pos_err, worst_rot_err (P,): largest residual over checked samples.
    min_collision_distance (P,) m: smallest capsule distance over checked
      samples; max_joint_step (P,) rad: largest |dq| between samples. These
      four (and end_*_err) are NaN for an invalid path, never a number.
    scene_clearance_status, attachment_clearance_status (P,) int32 ``Status``.
    """

    status: jax.Array
    reason: jax.Array
    endpoint_reachable: jax.Array
    path_feasible: jax.Array
    stage: jax.Array
    fail_segment: jax.Array
    fail_sample: jax.Array
    q_path: jax.Array
    path_mask: jax.Array
    n_samples: jax.Array
    q_end: jax.Array
    end_pos_err: jax.Array
    end_rot_err: jax.Array
    worst_pos_err: jax.Array
    worst_rot_err: jax.Array
    min_collision_distance: jax.Array
    max_joint_step: jax.Array
    scene_clearance_status: jax.Array
    attachment_clearance_status: jax.Array

    def explain(self, i: int | None = None) -> list[dict] | dict:
        """Words for path ``i`` (or all paths): status, reason, stage."""
        if i is None:
            return [self.explain(k) for k in range(int(np.asarray(self.status).shape[0]))]
        g = lambda x: np.asarray(x)[i]  # noqa: E731
        return {
            "status": Status(int(g(self.status))).word,
            "reason": describe(Reason, g(self.reason)),
            "endpoint_reachable": bool(g(self.endpoint_reachable)),
            "path_feasible": bool(g(self.path_feasible)),
            "stage": describe(Stage, g(self.stage)),
            "fail_segment": int(g(self.fail_segment)),
            "fail_sample": int(g(self.fail_sample)),
            "scene_clearance": Status(int(g(self.scene_clearance_status))).word,
            "attachment_clearance": Status(int(g(self.attachment_clearance_status))).word,
        }


def _sample_checks_small(arm: kin.Arm, q, R_t, p_t, lo, hi, cfg, scene):
    """``_sample_checks`` through ``kin.collision_distances_small``."""
    Rs, ps, _, _ = kin.frame_lists(arm, q)
    R = _mm(Rs[arm.tip_frame], arm.R_tip)
    p = ps[arm.tip_frame] + _mv(Rs[arm.tip_frame], arm.p_tip)
    dist = jnp.min(kin.collision_distances_small(arm, Rs, ps))
    return _verdicts(q, R, p, dist, scene_slack(arm, Rs, ps, scene, cfg), R_t, p_t, lo, hi, cfg)


def _verdicts(q, R, p, dist, slack, R_t, p_t, lo, hi, cfg):
    """(converged, at_bound, in_limits, in_ws, dist, pos_err, rot_err,
    scene_ok) of a solved sample with tip pose (R, p), min capsule distance
    ``dist`` and scene slack ``slack`` (``scene_slack``)."""
    eps = kin.bound_eps(q.dtype)
    pe, re = kin.residual(R_t, p_t, R, p)
    conv = (pe <= cfg.tol_pos) & (re <= cfg.tol_rot)
    at_bound = jnp.any((q >= hi - 10 * eps) | (q <= lo + 10 * eps))
    in_lim = jnp.all((q >= lo - 10 * eps) & (q <= hi + 10 * eps))
    wlo = jnp.asarray(cfg.workspace_lo, q.dtype)
    whi = jnp.asarray(cfg.workspace_hi, q.dtype)
    in_ws = jnp.all((p >= wlo) & (p <= whi))
    return conv, at_bound, in_lim, in_ws, dist, pe, re, slack >= 0



def _sample_checks(arm: kin.Arm, q, R_t, p_t, lo, hi, cfg, scene):
    """Checks at a solved sample: (converged, at_bound, in_limits, in_ws,
    min capsule distance, pos_err, rot_err, scene_ok)."""
    Rs, ps, _, _ = kin.frame_lists(arm, q)
    R = _mm(Rs[arm.tip_frame], arm.R_tip)
    p = ps[arm.tip_frame] + _mv(Rs[arm.tip_frame], arm.p_tip)
    dist = jnp.min(kin.arm_collision_distances(arm, q, jnp.stack(Rs), jnp.stack(ps)))
    return _verdicts(q, R, p, dist, scene_slack(arm, Rs, ps, scene, cfg), R_t, p_t, lo, hi, cfg)


def cold_solve(arm: kin.Arm, q0, R_t, p_t, cfg: FeasibilityConfig, scene: DeclaredScene | None = None):
    """Multi-seed IK of one tip target (R_t (3,3), p_t (3,)).

    Seeds: q0 first, then Halton restarts; each runs ``ik_iterations`` LM
    iterations; a seed is valid when converged, inside the margin limits, in
    the workspace, collision-free (>= collision_margin) and clear of the
    declared scene (``scene``, None = nothing declared). Returns (valid,
    q (nq,), pos_err, rot_err) of the best seed: valid ones first, then the
    smallest normalised residual max(pos/tol_pos, rot/tol_rot).
    """
    m = cfg.joint_limit_margin
    lo, hi = arm.q_min + m, arm.q_max - m
    seeds = kin.seeds(q0, lo, hi, cfg.n_seeds)
    scene = _scene_or_empty(scene, q0.dtype)

    def one(qs):
        q = kin.lm_iterations(arm, qs, R_t, p_t, lo, hi, cfg.ik_iterations, cfg)
        conv, _, in_lim, in_ws, dist, pe, re, clear = _sample_checks(arm, q, R_t, p_t, lo, hi, cfg, scene)
        ok = conv & in_lim & in_ws & (dist >= cfg.collision_margin) & clear
        return ok, q, pe, re

    ok, q, pe, re = jax.vmap(one)(seeds)
    score = jnp.maximum(pe / cfg.tol_pos, re / cfg.tol_rot)
    score = jnp.where(jnp.isfinite(score), score, jnp.full_like(score, jnp.inf))
    score = jnp.where(ok, score, score + jnp.asarray(1e6, score.dtype))
    k = jnp.argmin(score)
    return ok[k], q[k], pe[k], re[k]


def escalated_config(cfg: FeasibilityConfig) -> FeasibilityConfig:
    """The settings a failed path is tracked again with: more LM iterations
    a sample and the joint-centring null-space term (``escalate`` off, so
    the escalation is not escalated again)."""
    return dataclasses.replace(cfg, path_iterations=max(cfg.path_iterations, cfg.escalation_path_iterations),
                               path_null_gain=cfg.escalation_null_gain, escalate=False)


def posture_config(cfg: FeasibilityConfig) -> FeasibilityConfig:
    """The second escalation stage, for a path the escalated tracking
    (``escalated_config``) still misses: tracked once more with the posture
    term (``path_posture``: the null-space pull goes to the start
    configuration instead of the middle of the ranges). Centring can carry
    the self-motion of the redundant arm far from where the path started
    and onto another joint's margin later on; the posture term keeps it on
    the start's side of the self-motion manifold. Only paths that failed
    twice pay for it."""
    return dataclasses.replace(escalated_config(cfg), path_posture=True, path_fallback=False)


def _second_stage(cfg: FeasibilityConfig) -> bool:
    """Whether a failed tracking runs the second stage (``posture_config``)."""
    return (cfg.escalate and cfg.escalation_posture) or cfg.path_fallback


def reach_bound(arm: kin.Arm):
    """(o_base (3,), L): the anchor of the first joint that moves the tip
    (fixed in the world) and an upper bound on the distance from it to the
    anchor of the tip frame's joint: the triangle inequality over the
    ancestor joints, each anchor-to-anchor offset a constant length
    |p_loc_i - anchor_parent + R_loc_i anchor_i| in the parent frame."""
    anc = list(arm.tip_ancestors)
    f0 = anc[0] - 1
    o_base = arm.p_loc[f0] + _mv(arm.R_loc[f0], arm.anchor[f0])
    L = jnp.zeros((), arm.p_loc.dtype)
    for f in anc[1:]:
        i, j = f - 1, arm.parent_frame[f - 1] - 1
        L = L + geo.safe_norm(arm.p_loc[i] - arm.anchor[j] + _mv(arm.R_loc[i], arm.anchor[i]))
    return o_base, L


def beyond_reach(arm: kin.Arm, R_t, p_t, cfg: FeasibilityConfig):
    """True when no joint configuration can bring the tip within the
    tolerances of the target (R_t (3, 3), p_t (3,)), whatever the limits: the
    target fixes the tip frame's joint anchor o = p_t + R_t R_tip^T
    (anchor - p_tip), and o must lie within ``reach_bound`` of the first
    joint's anchor (slack: tol_pos, plus tol_rot times the anchor's lever
    arm, plus 1e-4 m of rounding). A cheap certificate of unreachability
    (never True for a reachable target); False says nothing."""
    o_base, L = reach_bound(arm)
    T = arm.tip_frame - 1
    lever = arm.anchor[T] - arm.p_tip
    o = p_t + _mv(_mm(R_t, arm.R_tip.T), lever)
    slack = cfg.tol_pos + cfg.tol_rot * geo.safe_norm(lever) + 1e-4
    return geo.safe_norm(o - o_base) > L + slack


@functools.partial(jax.jit, static_argnames=("cfg",))
def beyond_reach_quat(arm: kin.Arm, quat, p_t, cfg: FeasibilityConfig):
    """``beyond_reach`` of a target given as a unit wxyz quaternion (4,) and
    a position (3,) (jitted: a host-side check before escalating)."""
    return beyond_reach(arm, geo.quat_to_mat(jnp.asarray(quat, p_t.dtype)), p_t, cfg)


def rerun_config(cfg: FeasibilityConfig) -> FeasibilityConfig:
    """The settings of a host-level escalation of one failed path: the
    escalated tracking (``escalated_config``), and where that fails the
    second stage in the same program (``path_fallback``:
    ``posture_config``), with the cold solves cut to one seed, one
    iteration and no flip classification. Its result is used only where
    the path then passes (the endpoint is then the tracked path's last
    sample), so its cold solves never decide a verdict."""
    return dataclasses.replace(escalated_config(cfg), n_seeds=1, ik_iterations=1, classify_flips=False,
                               path_fallback=True)


def cold_solve_escalated(arm: kin.Arm, q0, R_t, p_t, q_best, cfg: FeasibilityConfig,
                         scene: DeclaredScene | None = None, new_seeds: bool = True):
    """The escalated cold solve of one target a first ``cold_solve`` missed:
    its best solution q_best continued, then (``new_seeds``)
    ``escalation_seeds`` Halton seeds that continue the first round's
    sequence (never the same seeds), ``escalation_iterations`` LM iterations
    each; the same checks and the same choice of the best as
    ``cold_solve``. Returns (valid, q, pos_err, rot_err). The endpoint
    solves of path checks use the continuation alone (as
    ``cold_solve_seeded`` does), so that one path and a batch agree."""
    del q0  # the seeds are q_best and the continued Halton sequence
    m = cfg.joint_limit_margin
    lo, hi = arm.q_min + m, arm.q_max - m
    seeds = jnp.clip(q_best, lo, hi)[None, :]
    if new_seeds:
        n1, E = cfg.n_seeds - 1, cfg.escalation_seeds
        h = jnp.asarray(kin.halton(n1 + E, q_best.shape[0])[n1:], q_best.dtype)
        seeds = jnp.concatenate([seeds, lo[None, :] + h * (hi - lo)[None, :]], axis=0)
    scene = _scene_or_empty(scene, q_best.dtype)

    def one(qs, checks=_sample_checks):
        q = kin.lm_iterations(arm, qs, R_t, p_t, lo, hi, cfg.escalation_iterations, cfg)
        conv, _, in_lim, in_ws, dist, pe, re, clear = checks(arm, q, R_t, p_t, lo, hi, cfg, scene)
        ok = conv & in_lim & in_ws & (dist >= cfg.collision_margin) & clear
        return ok, q, pe, re

    if not new_seeds:  # one seed: no vmap, small buffers (the latency core runs it)
        return one(seeds[0], _sample_checks_small)
    ok, q, pe, re = jax.vmap(one)(seeds)
    score = jnp.maximum(pe / cfg.tol_pos, re / cfg.tol_rot)
    score = jnp.where(jnp.isfinite(score), score, jnp.full_like(score, jnp.inf))
    score = jnp.where(ok, score, score + jnp.asarray(1e6, score.dtype))
    k = jnp.argmin(score)
    return ok[k], q[k], pe[k], re[k]


def _better_solve(new, old, cfg=None):
    """Take an escalated cold solve (valid, q, pos_err, rot_err) when it is
    valid, or (``cfg`` given) when its normalised residual is smaller, as
    ``cold_solve_seeded`` keeps its best seed."""
    if cfg is None:
        return new[0]
    score = lambda r: jnp.maximum(r[2] / cfg.tol_pos, r[3] / cfg.tol_rot)  # noqa: E731
    return new[0] | (~old[0] & (score(new) < score(old)))


def escalate_lanes(need, current, solve, better, share: int):
    """Re-solve only the lanes of a batch that need it, in chunks.

    need (B,) bool; current: pytree of (B, ...) results; solve(idx) -> the
    same pytree for the lanes idx (K,) (gathered by the caller);
    better(new, old) (K,) bool: take the new result over the old one. Chunks of K = max(1, B // share) lanes
    run in a ``while_loop`` until every needing lane is done (none when
    nothing needs it), so the cost follows the number of failures, not B.
    """
    B = need.shape[0]
    K = max(1, B // max(1, share))
    n_need = jnp.sum(need, dtype=jnp.int32)
    idx_all = jnp.nonzero(need, size=B, fill_value=B)[0].astype(jnp.int32)
    pad = (-B) % K
    if pad:
        idx_all = jnp.concatenate([idx_all, jnp.full((pad,), B, jnp.int32)])

    def cond(c):
        return c[0] * K < n_need

    def body(c):
        i, cur = c
        idx = jax.lax.dynamic_slice(idx_all, (i * K,), (K,))
        safe = jnp.minimum(idx, B - 1)
        new = solve(safe)
        old = jax.tree_util.tree_map(lambda a: a[safe], cur)
        tgt = jnp.where((idx < B) & better(new, old), idx, B)
        cur = jax.tree_util.tree_map(lambda a, b: a.at[tgt].set(b, mode="drop"), cur, new)
        return i + 1, cur

    return jax.lax.while_loop(cond, body, (jnp.int32(0), current))[1]


# --------------------------------------------------------------- path inputs
def _quat_angle(qa, qb):
    """Shortest-arc angle (rad) between unit quaternions: 2 atan2(|v|, |w|) of
    conj(qa) qb."""
    d = geo.quat_mul(geo.quat_conj(qa), qb)
    return 2.0 * jnp.arctan2(geo.safe_norm(d[1:]), jnp.abs(d[0]))


def _segments(p_start, quat_start, p_wp, quat_wp, mask, cfg: FeasibilityConfig):
    """Segment starts and sample counts of one path: segment w runs from the
    last valid waypoint before w (or the start) to waypoint w and needs n_w =
    ceil(max(dist / max_translation, angle / max_rotation)) samples (>= 1; 0
    for a masked waypoint). Returns p_a (W, 3), quat_a (W, 4), n (W,)."""
    W = p_wp.shape[0]
    idx = jnp.arange(W)
    last = jax.lax.cummax(jnp.where(mask, idx, -1))
    prev = jnp.concatenate([jnp.full((1,), -1, last.dtype), last[:-1]])
    has_prev = prev >= 0
    pc = jnp.clip(prev, 0, W - 1)
    p_a = jnp.where(has_prev[:, None], p_wp[pc], p_start[None, :])
    q_a = jnp.where(has_prev[:, None], quat_wp[pc], quat_start[None, :])
    dist = geo.safe_norm(p_wp - p_a)
    ang = jax.vmap(_quat_angle)(q_a, quat_wp)
    need = jnp.maximum(dist / cfg.max_translation, ang / cfg.max_rotation)
    # a few ulps of slack so that an exact multiple is not rounded up
    n = jnp.maximum(jnp.ceil(need * (1.0 - 1e-6)), 1.0)
    return p_a, q_a, jnp.where(mask, n, jnp.zeros_like(n))


def _path_samples(p_start, quat_start, p_wp, quat_wp, mask, cfg: FeasibilityConfig):
    """Sample targets of one path (segments by ``_segments``), at t = (s+1)/n_w.
    Returns p (W*S, 3), quat (W*S, 4), valid (W*S,), n (W,)."""
    W, S = p_wp.shape[0], cfg.max_samples
    p_a, q_a, n = _segments(p_start, quat_start, p_wp, quat_wp, mask, cfg)
    n_cap = jnp.minimum(n, float(S))
    s = jnp.arange(S, dtype=p_wp.dtype)
    t = jnp.clip((s[None, :] + 1.0) / jnp.maximum(n_cap, 1.0)[:, None], 0.0, 1.0)  # (W, S)
    valid = s[None, :] < n_cap[:, None]
    p = p_a[:, None, :] + t[:, :, None] * (p_wp - p_a)[:, None, :]
    slerp_w = jax.vmap(jax.vmap(geo.slerp, in_axes=(None, None, 0)), in_axes=(0, 0, 0))
    qs = slerp_w(q_a, quat_wp, t)
    return p.reshape(W * S, 3), qs.reshape(W * S, 4), valid.reshape(W * S), n


def path_sample_targets(arm: kin.Arm, q0, p_wp, quat_wp, mask, cfg: FeasibilityConfig):
    """The sample targets the path checker solves for one path from the start
    configuration q0 (the same arithmetic: ``_segments`` / ``_path_samples``).
    Returns R (W*S, 3, 3), p (W*S, 3), valid (W*S,), n (W,) samples a segment."""
    R0, p0 = kin.arm_tip(arm, q0)
    p_s, quat_s, valid, n = _path_samples(p0, geo.mat_to_quat(R0), p_wp, quat_wp, mask, cfg)
    return jax.vmap(geo.quat_to_mat)(quat_s), p_s, valid, n


def sample_checks(arm: kin.Arm, q, R_t, p_t, cfg: FeasibilityConfig, scene: DeclaredScene | None = None):
    """The checks the path checker applies at a solved sample q against the
    target (R_t, p_t), with the config's margin limits: (converged, at_bound,
    in_limits, in_ws, min capsule distance, pos_err, rot_err, scene_ok)."""
    m = cfg.joint_limit_margin
    return _sample_checks(arm, q, R_t, p_t, arm.q_min + m, arm.q_max - m, cfg, _scene_or_empty(scene, q.dtype))


def _sample_target(p_a, q_a, p_wp, quat_wp, n_cap, w, s):
    """Target (R (3, 3), p (3,)) of sample s of segment w: the arithmetic of
    ``_path_samples`` for one sample (so both give the same targets)."""
    t = jnp.clip((s.astype(p_wp.dtype) + 1.0) / jnp.maximum(n_cap[w], 1.0), 0.0, 1.0)
    p = p_a[w] + t * (p_wp[w] - p_a[w])
    return geo.quat_to_mat(geo.slerp(q_a[w], quat_wp[w], t)), p


# ------------------------------------------------------------------ the core
_TRACES = {"check_path": 0}


def trace_count() -> int:
    """How many times the path core has been traced (compiled) in this process."""
    return _TRACES["check_path"]


def _check_shapes(chain, q0, R_ft, p_ft, p_wp, quat_wp, mask, batched: bool):
    nq = chain.nq
    lead = ("P",) if batched else ()
    W = p_wp.shape[-2] if p_wp.ndim >= 2 else None
    want = {
        "p_base": (p_wp, (*lead, "W", 3)),
        "quat_base": (quat_wp, (*lead, "W", 4)),
        "mask": (mask, (*lead, "W")),
        "R_flange_tip": (R_ft, (3, 3)),
        "p_flange_tip": (p_ft, (3,)),
    }
    dims = {}
    for name, (x, shape) in want.items():
        ok = x.ndim == len(shape)
        if ok:
            for d, s in zip(x.shape, shape):
                if isinstance(s, str):
                    ok &= dims.setdefault(s, d) == d
                else:
                    ok &= d == s
        if not ok:
            raise ValueError(
                f"{name} must have shape {tuple(shape)} (P paths, W waypoints), got {tuple(x.shape)}"
                + (f"; W = {W}" if W is not None else "")
            )
    q_ok = q0.shape == (nq,) or (batched and q0.shape == (dims.get("P", -1), nq))
    if not q_ok:
        exp = f"({nq},) or (P, {nq})" if batched else f"({nq},)"
        raise ValueError(f"q0 must have shape {exp} for joints {chain.joint_names}, got {tuple(q0.shape)}")
    if dims.get("W", 1) < 1:
        raise ValueError("paths need at least one waypoint slot (W >= 1)")


def _attachment_ok(R_ft, p_ft):
    """Finite, orthonormal, right-handed attachment rotation."""
    eye = jnp.eye(3, dtype=R_ft.dtype)
    fin = jnp.all(jnp.isfinite(R_ft)) & jnp.all(jnp.isfinite(p_ft))
    R_s = jnp.where(fin, R_ft, eye)
    orth = jnp.max(jnp.abs(_mm(R_s.T, R_s) - eye)) <= 1e-3
    return fin, fin & orth & (jnp.linalg.det(R_s) > 0)


def _path_inputs(arm: kin.Arm, att_fin, att_ok, q0, p_wp, quat_wp, mask, cfg: FeasibilityConfig):
    """Input validity of one path (no exceptions: codes) and the sanitised
    inputs, so that invalid paths never poison the arithmetic. Returns a dict:
    lo, hi (nq,) margin limits, q0_s (nq,), safe_mask (W,), p_wp_s (W, 3),
    quat_wp_s (W, 4), p0 (3,), quat0 (4,) start tip pose, p_a, quat_a, n_seg
    (``_segments``), reason_invalid, invalid, bad_w."""
    W, S = p_wp.shape[0], cfg.max_samples
    m = cfg.joint_limit_margin
    lo, hi = arm.q_min + m, arm.q_max - m
    fin_wp = jnp.all(jnp.isfinite(p_wp), axis=-1) & jnp.all(jnp.isfinite(quat_wp), axis=-1)
    qn = geo.safe_norm(jnp.where(jnp.isfinite(quat_wp), quat_wp, jnp.zeros_like(quat_wp)))
    unit_wp = jnp.abs(qn - 1.0) <= cfg.quat_tol
    bad_fin_wp = mask & ~fin_wp
    bad_unit_wp = mask & fin_wp & ~unit_wp
    fin_q0 = jnp.all(jnp.isfinite(q0))
    q0_in = jnp.all((q0 >= arm.q_min - 1e-4) & (q0 <= arm.q_max + 1e-4))

    safe_mask = mask & fin_wp & unit_wp
    p_wp_s = jnp.where(fin_wp[:, None], p_wp, jnp.zeros_like(p_wp))
    quat_id = jnp.zeros_like(quat_wp).at[:, 0].set(1.0)
    quat_wp_s = jnp.where((fin_wp & unit_wp)[:, None], quat_wp / jnp.maximum(qn, 1e-12)[:, None], quat_id)
    q0_s = jnp.where(fin_q0, q0, 0.5 * (lo + hi))

    R0, p0 = kin.arm_tip(arm, q0_s)
    quat0 = geo.mat_to_quat(R0)
    p_a, quat_a, n_seg = _segments(p0, quat0, p_wp_s, quat_wp_s, safe_mask, cfg)
    too_many = safe_mask & (n_seg > S)

    widx = jnp.arange(W, dtype=jnp.int32)
    first_w = lambda b: jnp.min(jnp.where(b, widx, jnp.int32(W)))  # noqa: E731
    any_valid = jnp.any(mask)
    reason_invalid = jnp.int32(0)
    conds = [
        (~(fin_q0 & att_fin), Reason.NONFINITE_INPUT),
        (jnp.any(bad_fin_wp), Reason.NONFINITE_INPUT),
        (~any_valid, Reason.EMPTY_MASK),
        (jnp.any(bad_unit_wp), Reason.NON_UNIT_QUATERNION),
        (~att_ok, Reason.BAD_ATTACHMENT),
        (~q0_in, Reason.START_OUT_OF_LIMITS),
        (jnp.any(too_many), Reason.TOO_MANY_SAMPLES),
    ]
    for cond, code in reversed(conds):
        reason_invalid = jnp.where(cond, jnp.int32(code), reason_invalid)
    bad_w = jnp.where(
        (reason_invalid == Reason.NONFINITE_INPUT) & jnp.any(bad_fin_wp), first_w(bad_fin_wp),
        jnp.where(reason_invalid == Reason.NON_UNIT_QUATERNION, first_w(bad_unit_wp),
                  jnp.where(reason_invalid == Reason.TOO_MANY_SAMPLES, first_w(too_many), jnp.int32(W))))
    return dict(lo=lo, hi=hi, q0_s=q0_s, safe_mask=safe_mask, p_wp_s=p_wp_s, quat_wp_s=quat_wp_s, p0=p0,
                quat0=quat0, p_a=p_a, quat_a=quat_a, n_seg=n_seg, reason_invalid=reason_invalid,
                invalid=reason_invalid != 0, bad_w=jnp.where(bad_w < W, bad_w, jnp.int32(-1)))


def _sample_code(arm: kin.Arm, q, q_prev, R_t, p_t, lo, hi, cfg: FeasibilityConfig, unroll: bool, scene,
                 small: bool = False, q_ref=None):
    """Solve one path sample from the previous sample's joints q and check
    it: (q_new, Stage code, pos_err, rot_err, min capsule distance, |dq|).
    ``small``: checks through ``_sample_checks_small``; ``q_ref``: the
    path's start (in the margin limits), the posture of ``path_posture``."""
    q_ref = q_ref if cfg.path_posture else None
    if cfg.path_substeps > 1:
        # continuation: from the tip pose of q toward the sample's target in
        # path_substeps equal steps (lerp / slerp), each solved from the last
        R0, p0 = kin.arm_tip(arm, q)
        qa, qb = geo.mat_to_quat(R0), geo.mat_to_quat(R_t)
        qn_ = q
        for i in range(1, cfg.path_substeps):
            t = i / cfg.path_substeps
            qn_ = kin.lm_iterations(arm, qn_, geo.quat_to_mat(geo.slerp(qa, qb, t)), p0 + t * (p_t - p0), lo, hi,
                                    cfg.path_iterations, cfg, unroll, cfg.path_null_gain, q_ref)
        qn_ = kin.lm_iterations(arm, qn_, R_t, p_t, lo, hi, cfg.path_iterations, cfg, unroll, cfg.path_null_gain,
                                q_ref)
    else:
        qn_ = kin.lm_iterations(arm, q, R_t, p_t, lo, hi, cfg.path_iterations, cfg, unroll, cfg.path_null_gain,
                                q_ref)
    checks = _sample_checks_small if small else _sample_checks
    conv, at_bound, in_lim, in_ws, dist, pe, re, clear = checks(arm, qn_, R_t, p_t, lo, hi, cfg, scene)
    dq = jnp.max(jnp.abs(qn_ - q_prev))
    # a declared surface is named before the workspace box (a target below
    # the table is a scene contact, not a workspace exit)
    code = jnp.where(
        ~conv,
        jnp.where(at_bound, jnp.int32(Stage.JOINT_LIMIT), jnp.int32(Stage.IK)),
        jnp.where(~in_lim, jnp.int32(Stage.JOINT_LIMIT),
        jnp.where(~clear, jnp.int32(Stage.SCENE_CONTACT),
        jnp.where(~in_ws, jnp.int32(Stage.WORKSPACE),
        jnp.where(dist < cfg.collision_margin, jnp.int32(Stage.SELF_COLLISION),
        jnp.where(dq > cfg.max_joint_step, jnp.int32(Stage.DISCONTINUITY), jnp.int32(Stage.NONE)))))))
    return qn_, code, pe, re, dist, dq


def _unroll(cfg: FeasibilityConfig) -> bool:
    u = cfg.unroll_path_iterations
    return jax.default_backend() != "cpu" if u is None else bool(u)


def _scan_one(arm: kin.Arm, att_fin, att_ok, q0, attachment_known, p_wp, quat_wp, mask, cfg: FeasibilityConfig,
              scene):
    """Validity and the sequential solve of one path; returns what the cold
    solves and ``_finish_one`` need (arm built by the caller from the
    sanitised attachment; att_fin / att_ok flag the raw one)."""
    W, S = p_wp.shape[0], cfg.max_samples
    d = _path_inputs(arm, att_fin, att_ok, q0, p_wp, quat_wp, mask, cfg)
    lo, hi, q0_s, safe_mask = d["lo"], d["hi"], d["q0_s"], d["safe_mask"]
    p_s, quat_s, valid, n_seg = _path_samples(d["p0"], d["quat0"], d["p_wp_s"], d["quat_wp_s"], safe_mask, cfg)
    R_s = jax.vmap(geo.quat_to_mat)(quat_s)
    invalid, reason_invalid, bad_w = d["invalid"], d["reason_invalid"], d["bad_w"]

    # ---- sequential path solve (scan over W*S samples)
    q_start = jnp.clip(q0_s, lo, hi)
    unroll = _unroll(cfg)

    def step(carry, x):
        q, q_prev = carry
        R_t, p_t, v = x
        qn_, code, pe, re, dist, dq = _sample_code(arm, q, q_prev, R_t, p_t, lo, hi, cfg, unroll, scene,
                                                   q_ref=q_start)
        code = jnp.where(v, code, jnp.int32(Stage.NONE))
        q_keep = jnp.where(v, qn_, q)
        return (q_keep, jnp.where(v, qn_, q_prev)), (qn_, code, pe, re, dist, dq)

    _, (q_path, codes, pes, res, dists, dqs) = jax.lax.scan(step, (q_start, q0_s), (R_s, p_s, valid))

    L = W * S
    kidx = jnp.arange(L, dtype=jnp.int32)
    failed = valid & (codes != Stage.NONE)
    any_fail = jnp.any(failed)
    k_fail = jnp.min(jnp.where(failed, kidx, jnp.int32(L)))
    k_c = jnp.clip(k_fail, 0, L - 1)
    stage = jnp.where(any_fail, codes[k_c], jnp.int32(Stage.NONE))
    checked = valid & (kidx <= k_fail)

    n_total = jnp.sum(jnp.where(safe_mask, n_seg, jnp.zeros_like(n_seg))).astype(jnp.int32)

    # ---- targets of the cold solves: endpoint, first failed sample (flips)
    k_end = jnp.max(jnp.where(valid, kidx, jnp.int32(-1)))
    k_end = jnp.clip(k_end, 0, L - 1)
    if cfg.classify_flips:
        tgt_R = jnp.stack([R_s[k_end], R_s[k_c]])
        tgt_p = jnp.stack([p_s[k_end], p_s[k_c]])
    else:
        tgt_R, tgt_p = R_s[k_end][None], p_s[k_end][None]
    inter = dict(
        tgt_R=tgt_R, tgt_p=tgt_p, q0_s=q0_s, invalid=invalid, any_fail=any_fail, stage=stage, q_path=q_path,
        pes=pes, res=res, dists=dists, dqs=dqs, k_end=k_end, k_fail=k_fail, checked=checked,
        reason_invalid=reason_invalid, bad_w=bad_w, n_total=n_total, known=attachment_known,
        declared=jnp.any(scene.plane_mask) | jnp.any(scene.box_mask),
    )
    return inter


def _finish_one(d, ok_c, q_c, pe_c, re_c, cfg: FeasibilityConfig) -> FeasibilityResult:
    """Verdicts of one path from its scan (``d``) and its cold solves."""
    S = cfg.max_samples
    invalid, any_fail, stage, q_path = d["invalid"], d["any_fail"], d["stage"], d["q_path"]
    pes, res, dists, dqs = d["pes"], d["res"], d["dists"], d["dqs"]
    k_end, k_fail, checked = d["k_end"], d["k_fail"], d["checked"]
    reason_invalid, bad_w, n_total, attachment_known = d["reason_invalid"], d["bad_w"], d["n_total"], d["known"]
    dt = q_path.dtype
    if cfg.classify_flips:
        flip = ok_c[1] & ((stage == Stage.IK) | (stage == Stage.JOINT_LIMIT))
        stage = jnp.where(flip, jnp.int32(Stage.DISCONTINUITY), stage)

    path_ok = ~invalid & ~any_fail
    # the tracked path's last sample is itself a valid endpoint solution
    use_path = path_ok
    q_end = jnp.where(use_path, q_path[k_end], q_c[0])
    end_pe = jnp.where(use_path, pes[k_end], pe_c[0])
    end_re = jnp.where(use_path, res[k_end], re_c[0])
    endpoint_ok = ~invalid & (ok_c[0] | path_ok)

    chk = checked & ~invalid
    f_seg = jnp.where(any_fail, k_fail // S, jnp.int32(-1))
    f_smp = jnp.where(any_fail, k_fail % S, jnp.int32(-1))
    neg = jnp.asarray(-jnp.inf, dt)
    nan = jnp.asarray(jnp.nan, dt)
    none_checked = invalid | ~jnp.any(chk)
    reason_ok = jnp.where(~endpoint_ok, jnp.int32(Reason.ENDPOINT_UNREACHABLE),
                          jnp.where(~path_ok, jnp.int32(Reason.PATH_INFEASIBLE), jnp.int32(Reason.OK)))
    status = jnp.where(invalid, jnp.int32(Status.INVALID), jnp.int32(Status.SUPPORTED))
    unknown = jnp.int32(Status.UNKNOWN)
    att_status = jnp.where(invalid, jnp.int32(Status.INVALID),
                           jnp.where(attachment_known & path_ok, jnp.int32(Status.SUPPORTED), unknown))
    return FeasibilityResult(
        status=status,
        reason=jnp.where(invalid, reason_invalid, reason_ok),
        endpoint_reachable=endpoint_ok,
        path_feasible=path_ok,
        stage=jnp.where(invalid, jnp.int32(Stage.INVALID_INPUT), stage),
        fail_segment=jnp.where(invalid, bad_w, f_seg),
        fail_sample=jnp.where(invalid, jnp.int32(-1), f_smp),
        q_path=q_path,
        path_mask=chk,
        n_samples=n_total,
        q_end=q_end,
        end_pos_err=jnp.where(invalid, nan, end_pe),
        end_rot_err=jnp.where(invalid, nan, end_re),
        worst_pos_err=jnp.where(none_checked, nan, jnp.max(jnp.where(chk, pes, neg))),
        worst_rot_err=jnp.where(none_checked, nan, jnp.max(jnp.where(chk, res, neg))),
        min_collision_distance=jnp.where(none_checked, nan, jnp.min(jnp.where(chk, dists, -neg))),
        max_joint_step=jnp.where(none_checked, nan, jnp.max(jnp.where(chk, dqs, neg))),
        scene_clearance_status=_scene_status(invalid, path_ok, d["declared"]),
        attachment_clearance_status=att_status,
    )


def _scene_status(invalid, path_ok, declared):
    """INVALID for invalid input; SUPPORTED (clear of every declared
    surface) on a feasible path when the scene declares something; else
    UNKNOWN."""
    return jnp.where(invalid, jnp.int32(Status.INVALID),
                     jnp.where(path_ok & declared, jnp.int32(Status.SUPPORTED), jnp.int32(Status.UNKNOWN)))


def _check_batch(arm: kin.Arm, att_fin, att_ok, q0, known, p_wp, quat_wp, mask, cfg: FeasibilityConfig,
                 scene: DeclaredScene):
    """All paths: vmapped scans, then the cold solves (endpoint and flip
    classification) only where some path of the batch needs them: a path that
    is feasible already has its endpoint solution, and an invalid one gets no
    verdict. The branch is taken once for the whole batch (``lax.cond``
    outside the vmap), so an all-feasible batch skips the cold solves."""
    q_axis = 0 if q0.ndim == 2 else None
    scan = jax.vmap(_scan_one, in_axes=(None, None, None, q_axis, None, 0, 0, 0, None, None))
    inter = scan(arm, att_fin, att_ok, q0, known, p_wp, quat_wp, mask, cfg, scene)
    beyond = jax.vmap(beyond_reach, in_axes=(None, 0, 0, None))
    end_far = beyond(arm, inter["tgt_R"][:, 0], inter["tgt_p"][:, 0], cfg)
    # failed paths (endpoint not certainly out of reach) tracked again: the escalated tracking, then
    # (``posture_config``) what still fails, once more
    stages = ([escalated_config(cfg)] if cfg.escalate else []) + ([posture_config(cfg)] if _second_stage(cfg) else [])
    if stages:
        q0b = jnp.broadcast_to(q0, (p_wp.shape[0], q0.shape[-1]))
        scan_e = jax.vmap(_scan_one, in_axes=(None, None, None, 0, None, 0, 0, 0, None, None))
    for stage_cfg in stages:
        def track(idx, stage_cfg=stage_cfg):
            return scan_e(arm, att_fin, att_ok, q0b[idx], known, p_wp[idx], quat_wp[idx], mask[idx], stage_cfg,
                          scene)

        inter = escalate_lanes(~inter["invalid"] & inter["any_fail"] & ~end_far, inter, track,
                               lambda new, old: ~new["any_fail"], cfg.escalation_share)
    need = ~inter["invalid"] & inter["any_fail"]
    cold_b = jax.vmap(jax.vmap(cold_solve, in_axes=(None, None, 0, 0, None, None)),
                      in_axes=(None, 0, 0, 0, None, None))

    def run(_):
        return cold_b(arm, inter["q0_s"], inter["tgt_R"], inter["tgt_p"], cfg, scene)

    def skip(_):
        K = inter["tgt_p"].shape[:2]
        z = jnp.zeros(K, inter["pes"].dtype)
        return jnp.zeros(K, bool), jnp.zeros((*K, arm.nq), z.dtype), z, z

    ok_c, q_c, pe_c, re_c = jax.lax.cond(jnp.any(need), run, skip, None)
    if cfg.escalate:
        # endpoint solves no seed passed: the best seed continued (as in
        # ``cold_solve_seeded``)
        end = (ok_c[:, 0], q_c[:, 0], pe_c[:, 0], re_c[:, 0])

        def cont(idx):
            return jax.vmap(cold_solve_escalated, in_axes=(None, 0, 0, 0, 0, None, None, None))(
                arm, inter["q0_s"][idx], inter["tgt_R"][idx, 0], inter["tgt_p"][idx, 0], end[1][idx], cfg, scene,
                False)

        end = escalate_lanes(need & ~end[0] & ~end_far, end, cont, functools.partial(_better_solve, cfg=cfg),
                             cfg.escalation_share)
        ok_c, q_c, pe_c, re_c = (x.at[:, 0].set(y) for x, y in zip((ok_c, q_c, pe_c, re_c), end))
    return jax.vmap(_finish_one, in_axes=(0, 0, 0, 0, 0, None))(inter, ok_c, q_c, pe_c, re_c, cfg)



def cold_solve_seeded(arm: kin.Arm, q0, R_t, p_t, cfg: FeasibilityConfig, scene: DeclaredScene | None = None,
                      far=None):
    """``cold_solve`` for one target with the seeds tried one at a time, q0
    first, stopping at the first valid one: the Halton restarts run only when
    q0 (and the restarts before them) fail. Same ``valid`` verdict as
    ``cold_solve`` (valid iff some seed is valid); the solution returned is
    the first valid seed's, or, when none is valid, the smallest-score seed's
    as in ``cold_solve``. Sequential and unbatched: for one latency-bound
    query (``_check_one_sequential``); batches use ``cold_solve``.

    ``far`` (bool scalar, e.g. ``beyond_reach``): only the q0 seed is tried
    (the target cannot be valid; its residual is still reported)."""
    m = cfg.joint_limit_margin
    lo, hi = arm.q_min + m, arm.q_max - m
    dt = q0.dtype
    scene = _scene_or_empty(scene, dt)
    n_end = jnp.int32(cfg.n_seeds) if far is None else jnp.where(far, jnp.int32(1), jnp.int32(cfg.n_seeds))

    def cond(c):
        return (c["k"] < n_end) & ~c["ok"]

    def body(c):
        k = c["k"]
        q = kin.lm_iterations(arm, kin.seed(q0, lo, hi, k, cfg.n_seeds), R_t, p_t, lo, hi, cfg.ik_iterations, cfg)
        conv, _, in_lim, in_ws, dist, pe, re, clear = _sample_checks_small(arm, q, R_t, p_t, lo, hi, cfg, scene)
        ok = conv & in_lim & in_ws & (dist >= cfg.collision_margin) & clear
        score = jnp.maximum(pe / cfg.tol_pos, re / cfg.tol_rot)
        score = jnp.where(jnp.isfinite(score), score, jnp.full_like(score, jnp.inf))
        take = ok | (k == 0) | (score < c["score"])
        pick = lambda new, old: jnp.where(take, new, old)  # noqa: E731
        return dict(k=k + 1, ok=ok, q=pick(q, c["q"]), pe=pick(pe, c["pe"]), re=pick(re, c["re"]),
                    score=pick(score, c["score"]))

    nan = jnp.asarray(jnp.nan, dt)
    c = jax.lax.while_loop(cond, body, dict(k=jnp.int32(0), ok=jnp.asarray(False), q=jnp.zeros_like(q0), pe=nan,
                                            re=nan, score=jnp.asarray(jnp.inf, dt)))
    return c["ok"], c["q"], c["pe"], c["re"]


def _check_one_sequential(arm: kin.Arm, att_fin, att_ok, q0, attachment_known, p_wp, quat_wp, mask,
                          cfg: FeasibilityConfig, with_path: bool = True,
                          scene: DeclaredScene | None = None) -> FeasibilityResult:
    """One path, unbatched, for latency: the same samples, per-sample solve,
    checks and verdicts as ``_scan_one`` + ``_finish_one``, but

    * a ``while_loop`` visits only the samples the path needs (not all W*S
      padded slots) and stops at the first failed sample (later samples are
      never reported: ``path_mask`` ends there);
    * the cold solves are real ``lax.cond`` branches: the endpoint solve runs
      only when the path fails, the flip solve only when it fails at IK or
      JOINT_LIMIT, each by ``cold_solve_seeded`` (q0 alone first).

    ``with_path`` False leaves ``q_path`` NaN and ``path_mask`` empty (callers
    that read only the verdicts). q_path rows of samples not solved are NaN.
    """
    W, S = p_wp.shape[0], cfg.max_samples
    nq, L = arm.nq, W * S
    dt = arm.R_loc.dtype
    scene = _scene_or_empty(scene, dt)
    d = _path_inputs(arm, att_fin, att_ok, q0, p_wp, quat_wp, mask, cfg)
    lo, hi, q0_s, safe_mask = d["lo"], d["hi"], d["q0_s"], d["safe_mask"]
    p_a, quat_a, p_wp_s, quat_wp_s = d["p_a"], d["quat_a"], d["p_wp_s"], d["quat_wp_s"]
    invalid = d["invalid"]
    n_cap = jnp.minimum(d["n_seg"], float(S))
    n_int = n_cap.astype(jnp.int32)
    cum = jnp.cumsum(n_int, dtype=jnp.int32)
    n_total = jnp.sum(jnp.where(safe_mask, d["n_seg"], jnp.zeros_like(d["n_seg"]))).astype(jnp.int32)
    n_run = jnp.where(invalid, jnp.int32(0), cum[-1])
    unroll = _unroll(cfg)
    nan = jnp.asarray(jnp.nan, dt)
    inf = jnp.asarray(jnp.inf, dt)

    def locate(j):
        w = jnp.sum(cum <= j, dtype=jnp.int32)
        w = jnp.minimum(w, W - 1)
        return w, j - (cum[w] - n_int[w])

    def cond(c):
        return (c["j"] < n_run) & ~c["fail"]

    def track(cfg_t):
        def body(c):
            j = c["j"]
            w, s = locate(j)
            R_t, p_t = _sample_target(p_a, quat_a, p_wp_s, quat_wp_s, n_cap, w, s)
            qn_, code, pe, re, dist, dq = _sample_code(arm, c["q"], c["q_prev"], R_t, p_t, lo, hi, cfg_t, unroll,
                                                       scene, True, q_ref)
            fail = code != Stage.NONE
            out = dict(j=j + 1, q=qn_, q_prev=qn_, fail=fail, k=w * S + s, code=code, pe=pe, re=re,
                       worst_pe=jnp.maximum(c["worst_pe"], pe), worst_re=jnp.maximum(c["worst_re"], re),
                       min_d=jnp.minimum(c["min_d"], dist), max_dq=jnp.maximum(c["max_dq"], dq), R_f=R_t, p_f=p_t)
            if with_path:
                out["q_path"] = jax.lax.dynamic_update_slice(c["q_path"], qn_[None, :], (w * S + s, jnp.int32(0)))
            return out

        return jax.lax.while_loop(cond, body, c0)

    # as in the scan: the first sample starts from q0 saturated into the margin
    # limits, and its |dq| is measured against the measured q0
    q_ref = jnp.clip(q0_s, lo, hi)
    c0 = dict(j=jnp.int32(0), q=q_ref, q_prev=q0_s, fail=jnp.asarray(False), k=jnp.int32(-1),
              code=jnp.int32(Stage.NONE), pe=nan, re=nan, worst_pe=-inf, worst_re=-inf, min_d=inf, max_dq=-inf,
              R_f=jnp.eye(3, dtype=dt), p_f=jnp.zeros(3, dt))
    if with_path:
        c0["q_path"] = jnp.full((L, nq), nan)
    c = track(cfg)
    w_last = jnp.max(jnp.where(n_int > 0, jnp.arange(W, dtype=jnp.int32), jnp.int32(0)))
    zq = jnp.zeros(nq, dt)

    def failed():
        """Everything a failed path needs, behind one ``cond`` (a feasible
        path runs none of it): the escalated tracking, then the cold solves
        (a target beyond reach tries the q0 seed alone: it cannot be valid)."""
        R_e, p_e = _sample_target(p_a, quat_a, p_wp_s, quat_wp_s, n_cap, w_last, n_int[w_last] - 1)
        end_far = beyond_reach(arm, R_e, p_e, cfg)
        cc = c
        if cfg.escalate:
            # tracked again (``escalated_config``) unless the endpoint is
            # certainly out of reach; replaces the first only where it passes
            c2 = jax.lax.cond(end_far, lambda: c, lambda: track(escalated_config(cfg)))
            cc = jax.tree_util.tree_map(lambda x, y: jnp.where(c2["fail"], x, y), c, c2)
        if _second_stage(cfg):
            # the second stage (``posture_config``) where that fails too
            c3 = jax.lax.cond(end_far | ~cc["fail"], lambda: cc, lambda: track(posture_config(cfg)))
            cc = jax.tree_util.tree_map(lambda x, y: jnp.where(c3["fail"], x, y), cc, c3)
        fail = cc["fail"]
        stage = jnp.where(fail, cc["code"], jnp.int32(Stage.NONE))

        def end_solve():
            r = cold_solve_seeded(arm, q0_s, R_e, p_e, cfg, scene, far=end_far)
            if not cfg.escalate:
                return r
            # no seed passed: the best one continued (``cold_solve_escalated``
            # without new seeds, as the batch does)
            r2 = jax.lax.cond(~r[0] & ~end_far,
                              lambda: cold_solve_escalated(arm, q0_s, R_e, p_e, r[1], cfg, scene, new_seeds=False),
                              lambda: r)
            take = _better_solve(r2, r, cfg)
            return tuple(jnp.where(take, x, y) for x, y in zip(r2, r))

        ok_e, q_e, pe_e, re_e = jax.lax.cond(fail, end_solve, lambda: (jnp.asarray(False), zq, nan, nan))
        if cfg.classify_flips:
            need_flip = fail & ((stage == Stage.IK) | (stage == Stage.JOINT_LIMIT))
            flip = jax.lax.cond(need_flip, lambda: cold_solve_seeded(
                arm, q0_s, cc["R_f"], cc["p_f"], dataclasses.replace(cfg, escalate=False), scene,
                far=beyond_reach(arm, cc["R_f"], cc["p_f"], cfg))[0],
                lambda: jnp.asarray(False))
            stage = jnp.where(flip, jnp.int32(Stage.DISCONTINUITY), stage)
        return cc, stage, ok_e, q_e, pe_e, re_e

    def passed():
        return c, jnp.int32(Stage.NONE), jnp.asarray(False), zq, nan, nan

    c, stage, ok_e, q_e, pe_e, re_e = jax.lax.cond(~invalid & c["fail"], failed, passed)
    any_fail = c["fail"]
    k_fail = jnp.where(any_fail, c["k"], jnp.int32(L))

    path_ok = ~invalid & ~any_fail
    endpoint_ok = ~invalid & (ok_e | path_ok)
    none_checked = invalid | (c["j"] == 0)
    reason_ok = jnp.where(~endpoint_ok, jnp.int32(Reason.ENDPOINT_UNREACHABLE),
                          jnp.where(~path_ok, jnp.int32(Reason.PATH_INFEASIBLE), jnp.int32(Reason.OK)))
    unknown = jnp.int32(Status.UNKNOWN)
    att_status = jnp.where(invalid, jnp.int32(Status.INVALID),
                           jnp.where(attachment_known & path_ok, jnp.int32(Status.SUPPORTED), unknown))
    if with_path:
        sidx = jnp.arange(S, dtype=jnp.int32)
        kk = (jnp.arange(W, dtype=jnp.int32)[:, None] * S + sidx[None, :]).reshape(L)
        valid = (sidx[None, :] < n_int[:, None]).reshape(L)
        path_mask = valid & (kk <= k_fail) & ~invalid
        q_path = c["q_path"]
    else:
        path_mask, q_path = jnp.zeros(L, bool), jnp.full((L, nq), nan)
    fin = lambda x: jnp.where(none_checked, nan, x)  # noqa: E731
    return FeasibilityResult(
        status=jnp.where(invalid, jnp.int32(Status.INVALID), jnp.int32(Status.SUPPORTED)),
        reason=jnp.where(invalid, d["reason_invalid"], reason_ok),
        endpoint_reachable=endpoint_ok,
        path_feasible=path_ok,
        stage=jnp.where(invalid, jnp.int32(Stage.INVALID_INPUT), stage),
        fail_segment=jnp.where(invalid, d["bad_w"], jnp.where(any_fail, k_fail // S, jnp.int32(-1))),
        fail_sample=jnp.where(invalid | ~any_fail, jnp.int32(-1), k_fail % S),
        q_path=q_path,
        path_mask=path_mask,
        n_samples=n_total,
        q_end=jnp.where(path_ok, c["q"], q_e),
        end_pos_err=jnp.where(invalid, nan, jnp.where(path_ok, c["pe"], pe_e)),
        end_rot_err=jnp.where(invalid, nan, jnp.where(path_ok, c["re"], re_e)),
        worst_pos_err=fin(c["worst_pe"]),
        worst_rot_err=fin(c["worst_re"]),
        min_collision_distance=fin(c["min_d"]),
        max_joint_step=fin(c["max_dq"]),
        scene_clearance_status=_scene_status(invalid, path_ok, jnp.any(scene.plane_mask) | jnp.any(scene.box_mask)),
        attachment_clearance_status=att_status,
    )


def _prepare(chain, q0, R_ft, p_ft, attachment_known, p_wp, quat_wp, mask, batched):
    dt = chain.dtype
    q0, R_ft, p_ft = (jnp.asarray(x, dt) for x in (q0, R_ft, p_ft))
    p_wp, quat_wp = jnp.asarray(p_wp, dt), jnp.asarray(quat_wp, dt)
    mask = jnp.asarray(mask, bool)
    _check_shapes(chain, q0, R_ft, p_ft, p_wp, quat_wp, mask, batched)
    return q0, R_ft, p_ft, jnp.asarray(attachment_known, bool), p_wp, quat_wp, mask


def _arm_and_attachment(chain, R_ft, p_ft, site):
    att_fin, att_ok = _attachment_ok(R_ft, p_ft)
    R_s = jnp.where(att_ok, R_ft, jnp.eye(3, dtype=R_ft.dtype))
    p_s = jnp.where(att_ok, p_ft, jnp.zeros_like(p_ft))
    return kin.arm_from_chain(chain, R_s, p_s, site), att_fin, att_ok


@functools.partial(jax.jit, static_argnames=("config",))
def check_paths_core(chain: kin.Chain, q0, R_flange_tip, p_flange_tip, attachment_known,
                     p_base, quat_base, mask, config: FeasibilityConfig = FeasibilityConfig(),
                     scene: DeclaredScene | None = None) -> FeasibilityResult:
    """Jitted, vmapped path feasibility (sec:interaction, "Expose full-arm
    feasibility"; fig:pipeline (c)).

    chain: the pinned chain C; q0 (nq,) or (P, nq) measured joints;
    R_flange_tip (3, 3), p_flange_tip (3,): attachment (identity / zero when
    none); attachment_known: bool scalar; p_base (P, W, 3) tip positions,
    quat_base (P, W, 4) unit wxyz tip orientations, mask (P, W) valid
    waypoints; scene: the declared scene geometry (``DeclaredScene``; None =
    nothing declared: no SCENE_CONTACT check, scene clearance unknown). One
    compile per (P, W, dtype, config, scene given or not). Wrong static
    shapes raise ValueError at trace time; bad values give INVALID with a
    reason.
    """
    _TRACES["check_path"] += 1
    q0, R_ft, p_ft, known, p_wp, quat_wp, mask = _prepare(
        chain, q0, R_flange_tip, p_flange_tip, attachment_known, p_base, quat_base, mask, True)
    arm, att_fin, att_ok = _arm_and_attachment(chain, R_ft, p_ft, config.site)
    return _check_batch(arm, att_fin, att_ok, q0, known, p_wp, quat_wp, mask, config,
                        _scene_or_empty(scene, chain.dtype))


@functools.partial(jax.jit, static_argnames=("config",))
def check_path(chain: kin.Chain, q0, R_flange_tip, p_flange_tip, attachment_known,
               p_base, quat_base, mask, config: FeasibilityConfig = FeasibilityConfig(),
               scene: DeclaredScene | None = None) -> FeasibilityResult:
    """One path, unbatched, for latency (sec:interaction, "Expose full-arm
    feasibility"): q0 (nq,), p_base (W, 3), quat_base (W, 4), mask (W,);
    result fields without the leading P axis. Same samples and verdicts as
    ``check_paths_core`` (``_check_one_sequential``: only the needed samples
    are solved, up to the first failure; the cold solves run only where the
    verdict needs them, q0 seed first). q_path rows outside path_mask are NaN.
    Fast (sequential XLA CPU execution) while every buffer stays small: about
    W <= 16 waypoint slots in float64, 32 in float32, and q_path not needed
    (``check_path_arm(..., with_path=False)``); larger is correct, slower."""
    q0, R_ft, p_ft, known, p_wp, quat_wp, mask = _prepare(
        chain, q0, R_flange_tip, p_flange_tip, attachment_known, p_base, quat_base, mask, False)
    arm, att_fin, att_ok = _arm_and_attachment(chain, R_ft, p_ft, config.site)
    return _check_one_sequential(arm, att_fin, att_ok, q0, known, p_wp, quat_wp, mask, config, True, scene)


@functools.partial(jax.jit, static_argnames=("site",))
def prepare_arm(chain: kin.Chain, R_flange_tip, p_flange_tip, site: str = "flange"):
    """(arm, att_fin, att_ok): the solver's ``kin.Arm`` of chain C with the
    attachment (R_flange_tip (3, 3), p_flange_tip (3,)) folded in (a bad
    attachment is replaced by the identity and flagged: att_fin finite,
    att_ok finite and a proper rotation). Build once per body and attachment
    for ``check_path_arm``."""
    dt = chain.dtype
    return _arm_and_attachment(chain, jnp.asarray(R_flange_tip, dt), jnp.asarray(p_flange_tip, dt), site)


def check_path_arm(arm: kin.Arm, att_fin, att_ok, q0, attachment_known, p_base, quat_base, mask,
                   config: FeasibilityConfig = FeasibilityConfig(), with_path: bool = True,
                   scene: DeclaredScene | None = None) -> FeasibilityResult:
    """``check_path`` from a prebuilt ``prepare_arm`` (traceable; jit it or
    call it inside a jit): skips rebuilding the arm on every query.
    ``with_path`` False drops q_path / path_mask (NaN / empty); ``scene``
    the declared scene (``DeclaredScene``, None = nothing declared)."""
    dt = arm.R_loc.dtype
    q0, p_wp, quat_wp = jnp.asarray(q0, dt), jnp.asarray(p_base, dt), jnp.asarray(quat_base, dt)
    mask = jnp.asarray(mask, bool)
    if q0.shape != (arm.nq,) or p_wp.ndim != 2 or p_wp.shape[1] != 3 or quat_wp.shape != (p_wp.shape[0], 4) \
            or mask.shape != (p_wp.shape[0],):
        raise ValueError(f"check_path_arm needs q0 ({arm.nq},), p_base (W, 3), quat_base (W, 4), mask (W,); got "
                         f"{q0.shape}, {p_wp.shape}, {quat_wp.shape}, {mask.shape}")
    return _check_one_sequential(arm, att_fin, att_ok, q0, jnp.asarray(attachment_known, bool), p_wp, quat_wp,
                                 mask, config, with_path, scene)


@functools.partial(jax.jit, static_argnames=("config",))
def solve_ik_batch(chain: kin.Chain, q0, R_t, p_t, R_flange_tip, p_flange_tip,
                   config: FeasibilityConfig = FeasibilityConfig(), scene: DeclaredScene | None = None):
    """Cold multi-seed IK of a batch of tip targets: q0 (nq,) or (B, nq),
    R_t (B, 3, 3), p_t (B, 3). Returns (valid (B,), q (B, nq), pos_err (B,),
    rot_err (B,)); valid = converged, in limits, in workspace, collision-free
    and clear of the declared ``scene``. With ``config.escalate`` the
    targets no seed reached (and not ``beyond_reach``) are solved again by
    ``cold_solve_escalated`` (``escalate_lanes``: only they pay for it)."""
    arm = kin.arm_from_chain(chain, jnp.asarray(R_flange_tip, chain.dtype), jnp.asarray(p_flange_tip, chain.dtype),
                         config.site)
    q_axis = 0 if jnp.ndim(q0) == 2 else None
    first = jax.vmap(cold_solve, in_axes=(None, q_axis, 0, 0, None, None))(arm, q0, R_t, p_t, config, scene)
    if not config.escalate:
        return first
    q0b = jnp.broadcast_to(jnp.asarray(q0, chain.dtype), (p_t.shape[0], chain.nq))
    need = ~first[0] & ~jax.vmap(beyond_reach, in_axes=(None, 0, 0, None))(arm, R_t, p_t, config)

    def solve(idx):
        return jax.vmap(cold_solve_escalated, in_axes=(None, 0, 0, 0, 0, None, None))(
            arm, q0b[idx], R_t[idx], p_t[idx], first[1][idx], config, scene)

    return escalate_lanes(need, first, solve, _better_solve, config.escalation_share)


# ------------------------------------------------------------ Python entry
def _next_pow2(n: int, lo: int = 1) -> int:
    return max(lo, 1 << max(0, int(n) - 1).bit_length())


def bucket_shape(P: int, W: int) -> tuple[int, int]:
    """Padded (P, W): P to the next power of two (min 8), W to the next power
    of two (min 1)."""
    return _next_pow2(P, 8), _next_pow2(W, 1)


def check_paths(chain: kin.Chain, q0, p_base, quat_base, mask=None, *, R_flange_tip=None,
                p_flange_tip=None, attachment_known: bool = False,
                config: FeasibilityConfig = FeasibilityConfig(),
                scene: DeclaredScene | None = None) -> FeasibilityResult:
    """Check a batch of proposed tip paths; pads to bucketed shapes so that
    common calls reuse one compile, and slices the result back.

    q0 (nq,) or (P, nq); p_base (P, W, 3) or (W, 3); quat_base (P, W, 4) or
    (W, 4); mask (P, W) / (W,) (default all valid). A single unbatched path
    gives a result with P = 1. Shapes are validated here (ValueError naming
    the expected shape) before any padding.
    """
    dt = chain.dtype
    p_base = np.asarray(p_base, dtype=np.dtype(dt))
    quat_base = np.asarray(quat_base, dtype=np.dtype(dt))
    if p_base.ndim == 2:
        p_base = p_base[None]
    if quat_base.ndim == 2:
        quat_base = quat_base[None]
    if mask is None:
        mask = np.ones(p_base.shape[:2], bool)
    mask = np.asarray(mask, bool)
    if mask.ndim == 1:
        mask = mask[None]
    q0 = np.asarray(q0, dtype=np.dtype(dt))
    R_ft = np.eye(3, dtype=np.dtype(dt)) if R_flange_tip is None else np.asarray(R_flange_tip, np.dtype(dt))
    p_ft = np.zeros(3, np.dtype(dt)) if p_flange_tip is None else np.asarray(p_flange_tip, np.dtype(dt))
    _check_shapes(chain, q0, R_ft, p_ft, p_base, quat_base, mask, True)
    P, W = p_base.shape[:2]
    Pb, Wb = bucket_shape(P, W)
    pp = np.zeros((Pb, Wb, 3), p_base.dtype)
    qq = np.zeros((Pb, Wb, 4), p_base.dtype)
    qq[..., 0] = 1.0
    mm = np.zeros((Pb, Wb), bool)
    pp[:P, :W], qq[:P, :W], mm[:P, :W] = p_base, quat_base, mask
    # q0 always travels as (Pb, nq), so per-path and shared q0 share a compile
    q0p = np.empty((Pb, chain.nq), q0.dtype)
    q0p[:] = np.asarray(0.5 * (chain.q_min + chain.q_max), q0.dtype)
    q0p[:P] = q0
    q0 = q0p
    res = check_paths_core(chain, q0, R_ft, p_ft, bool(attachment_known), pp, qq, mm, config=config, scene=scene)
    S = config.max_samples

    def cut(x):
        x = x[:P]
        if x.ndim >= 2 and x.shape[1] == Wb * S:
            x = x[:, : W * S]
        return x

    return jax.tree_util.tree_map(cut, res)


def deltas_to_waypoints(R_base_tip, p_base_tip, deltas_ee):
    """End-effector-frame deltas -> base-frame tip waypoints.

    R_base_tip (3, 3), p_base_tip (3,): current tip pose. deltas_ee (W, 6) or
    (P, W, 6): [dx, dy, dz, rx, ry, rz], each expressed in the frame of the
    previous waypoint (cumulative): p_k = p_{k-1} + R_{k-1} d_k, R_k = R_{k-1}
    exp(r_k). Returns p_base (..., W, 3), quat_base (..., W, 4) wxyz.
    """
    deltas_ee = jnp.asarray(deltas_ee)
    if deltas_ee.ndim == 3:
        return jax.vmap(deltas_to_waypoints, in_axes=(None, None, 0))(R_base_tip, p_base_tip, deltas_ee)
    if deltas_ee.ndim != 2 or deltas_ee.shape[-1] != 6:
        raise ValueError(f"deltas_ee must have shape (W, 6) or (P, W, 6), got {tuple(deltas_ee.shape)}")
    R0 = jnp.asarray(R_base_tip, deltas_ee.dtype)
    p0 = jnp.asarray(p_base_tip, deltas_ee.dtype)

    def step(c, d):
        R, p = c
        p = p + jnp.matmul(R, d[:3], precision=HIGHEST)
        R = jnp.matmul(R, geo.so3_exp(d[3:]), precision=HIGHEST)
        return (R, p), (p, geo.mat_to_quat(R))

    _, (ps, qs) = jax.lax.scan(step, (R0, p0), deltas_ee)
    return ps, qs
