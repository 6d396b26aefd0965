"""The solver's folded arm: chain C with fixed bodies, the site and an
attachment folded into per-joint frames (``Arm``, ``arm_from_chain``), its
tip pose and geometric Jacobian, and capsule distances in the small-buffer
forms the latency core needs.

Same kinematics as ``chain`` (``body_poses``, ``fk_site``, ``site_jacobian``,
``self_collision_distances``), checked to 1e-12 in float64
(tests/test_feasibility.py::test_arm_kinematics_match_reference): the arm is
the fast per-joint form of the one chain, not a second model. Frames: world
= robot base; units m, rad.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from knowbody_jax import geometry as geo
from knowbody_jax._pytree import pytree_dataclass, static_field
from knowbody_jax.kinematics import chain as kin

HIGHEST = jax.lax.Precision.HIGHEST

__all__ = ["Arm", "arm_from_chain", "tip_pose", "arm_tip", "arm_tip_jacobian", "frame_lists", "frames",
           "segment_distances_rows", "arm_collision_distances", "tip_and_distance", "collision_distances_small"]


def tip_pose(chain: kin.Chain, q, R_flange_tip, p_flange_tip, site: str = "flange"):
    """Tip pose (R (3,3), p (3,)) in the base frame: site pose composed with
    the attachment (R_flange_tip (3,3), p_flange_tip (3,)). Reference
    implementation through ``kinematics.fk_site``."""
    R_f, p_f = kin.fk_site(chain, q, site)
    return (jnp.matmul(R_f, R_flange_tip, precision=HIGHEST),
            p_f + jnp.matmul(R_f, p_flange_tip, precision=HIGHEST))


def _mm(A, B):
    """A @ B for (3, 3) blocks as a broadcast product and sum: XLA fuses it
    with its neighbours, where a dot is one more kernel call (each ~1 us
    on the CPU, and the kinematics has dozens)."""
    return jnp.sum(A[..., :, :, None] * B[..., None, :, :], axis=-2)


def _mv(A, x):
    """A @ x as a broadcast product and sum (see ``_mm``)."""
    return jnp.sum(A * x[..., None, :], axis=-1)


@pytree_dataclass
class Arm:
    """The chain C with the attachment folded in, in joint frames: what the
    solver's inner loop needs, built once per call (``arm_from_chain``).

    Frame 0 is the world; frame f >= 1 is the f-th jointed body after its
    joint rotation. Leaves: R_loc (nj, 3, 3), p_loc (nj, 3): pose of jointed
    body f before its joint, in its parent frame; axis, anchor (nj, 3): joint
    axis and anchor in that body; R_tip (3, 3), p_tip (3,): tip (site composed
    with the attachment) in frame ``tip_frame``; cap_c0, cap_c1 (nc, 3):
    capsule segments in frame ``cap_frame``; cap_radius (nc,); q_min, q_max.
    Static: parent_frame, q_index (joint of each frame), tip_frame,
    tip_ancestors (frames whose joints move the tip), cap_frame, pair_i, pair_j,
    cap_names (C's capsule names; the scene check tells the fingers by name).
    """

    R_loc: jax.Array
    p_loc: jax.Array
    axis: jax.Array
    anchor: jax.Array
    R_tip: jax.Array
    p_tip: jax.Array
    cap_c0: jax.Array
    cap_c1: jax.Array
    cap_radius: jax.Array
    q_min: jax.Array
    q_max: jax.Array
    parent_frame: tuple = static_field()
    q_index: tuple = static_field()
    tip_frame: int = static_field()
    tip_ancestors: tuple = static_field()
    cap_frame: tuple = static_field()
    pair_i: tuple = static_field()
    pair_j: tuple = static_field()
    cap_names: tuple = static_field(default=())

    @property
    def nq(self) -> int:
        return len(self.q_index)


def arm_from_chain(chain: kin.Chain, R_flange_tip, p_flange_tip, site: str = "flange") -> Arm:
    """Fold fixed bodies, the site and the attachment into per-joint frames."""
    dt = chain.dtype
    eye, zero = jnp.eye(3, dtype=dt), jnp.zeros(3, dt)
    frame_of, fixed = [], []  # per body: frame index, pose in that frame
    parent_frame, q_index, R_loc, p_loc, axis, anchor = [], [], [], [], [], []
    for k, par in enumerate(chain.body_parent):
        Rl, pl = geo.quat_to_mat(chain.body_quat[k]), chain.body_pos[k]
        if par < 0:
            fp, Rp, pp = 0, eye, zero
        else:
            fp, (Rp, pp) = frame_of[par], fixed[par]
        Rk, pk = _mm(Rp, Rl), pp + _mv(Rp, pl)
        if chain.body_q[k] >= 0:
            parent_frame.append(fp)
            q_index.append(chain.body_q[k])
            R_loc.append(Rk)
            p_loc.append(pk)
            axis.append(chain.jnt_axis[k])
            anchor.append(chain.jnt_pos[k])
            frame_of.append(len(q_index))
            fixed.append((eye, zero))
        else:
            frame_of.append(fp)
            fixed.append((Rk, pk))
    s = chain.site_index(site)
    b = chain.site_body[s]
    Rb, pb = fixed[b]
    R_site, p_site = _mm(Rb, geo.quat_to_mat(chain.site_quat[s])), pb + _mv(Rb, chain.site_pos[s])
    tip_frame = frame_of[b]
    anc, f = [], tip_frame
    while f > 0:
        anc.append(f)
        f = parent_frame[f - 1]
    caps_f = tuple(frame_of[cb] for cb in chain.cap_body)
    c0 = jnp.stack([fixed[cb][1] + _mv(fixed[cb][0], chain.cap_p0[i]) for i, cb in enumerate(chain.cap_body)])
    c1 = jnp.stack([fixed[cb][1] + _mv(fixed[cb][0], chain.cap_p1[i]) for i, cb in enumerate(chain.cap_body)])
    return Arm(
        R_loc=jnp.stack(R_loc), p_loc=jnp.stack(p_loc), axis=jnp.stack(axis), anchor=jnp.stack(anchor),
        R_tip=_mm(R_site, R_flange_tip), p_tip=p_site + _mv(R_site, p_flange_tip),
        cap_c0=c0, cap_c1=c1, cap_radius=chain.cap_radius, q_min=chain.q_min, q_max=chain.q_max,
        parent_frame=tuple(parent_frame), q_index=tuple(q_index), tip_frame=tip_frame,
        tip_ancestors=tuple(sorted(anc)), cap_frame=caps_f, pair_i=chain.pair_i, pair_j=chain.pair_j,
        cap_names=chain.cap_names,
    )


def _rodrigues(a, c, s):
    C = 1.0 - c
    x, y, z = a[0], a[1], a[2]
    return jnp.stack([
        jnp.stack([c + x * x * C, x * y * C - z * s, x * z * C + y * s]),
        jnp.stack([y * x * C + z * s, c + y * y * C, y * z * C - x * s]),
        jnp.stack([z * x * C - y * s, z * y * C + x * s, c + z * z * C]),
    ])


def frame_lists(arm: Arm, q):
    """World poses of all frames as lists of (3, 3) and (3,) arrays (frame 0
    = world), plus lists of the world joint axes z and anchors o (nj of
    each, (3,)). Lists, not stacks: every intermediate stays a small buffer
    (see ``_check_one_sequential``)."""
    dt = q.dtype
    Rs, ps, zs, os_ = [jnp.eye(3, dtype=dt)], [jnp.zeros(3, dt)], [], []
    cq, sq = jnp.cos(q), jnp.sin(q)
    for f in range(arm.nq):
        pf, qi = arm.parent_frame[f], arm.q_index[f]
        R_pre = _mm(Rs[pf], arm.R_loc[f])
        p_pre = ps[pf] + _mv(Rs[pf], arm.p_loc[f])
        Rj = _rodrigues(arm.axis[f], cq[qi], sq[qi])
        o = p_pre + _mv(R_pre, arm.anchor[f])
        Rs.append(_mm(R_pre, Rj))
        ps.append(o - _mv(Rs[-1], arm.anchor[f]))
        zs.append(_mv(R_pre, arm.axis[f]))
        os_.append(o)
    return Rs, ps, zs, os_


def frames(arm: Arm, q):
    """World poses of all frames, (nf, 3, 3) and (nf, 3), plus the world joint
    axes z (nj, 3) and anchors o (nj, 3)."""
    Rs, ps, zs, os_ = frame_lists(arm, q)
    return jnp.stack(Rs), jnp.stack(ps), zs, os_


def arm_tip(arm: Arm, q):
    """Tip pose (R (3,3), p (3,)) from the arm frames."""
    Rs, ps, _, _ = frame_lists(arm, q)
    return _mm(Rs[arm.tip_frame], arm.R_tip), ps[arm.tip_frame] + _mv(Rs[arm.tip_frame], arm.p_tip)


def arm_tip_jacobian(arm: Arm, q):
    """Tip pose and geometric Jacobian (6, nq), rows linear then angular, world
    frame (the ``kinematics.site_jacobian`` convention, composed with the
    attachment: column = [z x (p_tip - o); z])."""
    Rs, ps, zs, os_ = frame_lists(arm, q)
    R = _mm(Rs[arm.tip_frame], arm.R_tip)
    p = ps[arm.tip_frame] + _mv(Rs[arm.tip_frame], arm.p_tip)
    zero = jnp.zeros(6, q.dtype)
    cols = [zero] * arm.nq
    for f in arm.tip_ancestors:
        z, o = zs[f - 1], os_[f - 1]
        cols[arm.q_index[f - 1]] = jnp.concatenate([jnp.cross(z, p - o), z])
    return R, p, jnp.stack(cols, axis=1)


def segment_distances_rows(P0, P1, Q0, Q1):
    """Distances between segments [P0, P1] and [Q0, Q1], given component-major
    as (3, n) arrays or as lists of 3 (n,) rows (vectorised along the n
    pairs): the clamped
    closest-point parameters of ``kinematics.segment_distance`` (Ericson 5.1.9),
    with one reciprocal per denominator."""
    if isinstance(P0, (list, tuple)):  # rows: lists of 3 (n,) arrays
        sub = lambda u, v: [u[k] - v[k] for k in range(3)]  # noqa: E731
        axpy = lambda u, d, x: [u[k] + d[k] * x for k in range(3)]  # noqa: E731
    else:
        sub = lambda u, v: u - v  # noqa: E731
        axpy = lambda u, d, x: u + d * x[None, :]  # noqa: E731
    d1, d2, r = sub(P1, P0), sub(Q1, Q0), sub(P0, Q0)
    dot = lambda u, v: u[0] * v[0] + u[1] * v[1] + u[2] * v[2]  # noqa: E731
    a, e, b, c, f = dot(d1, d1), dot(d2, d2), dot(d1, d2), dot(d1, r), dot(d2, r)
    tiny = 1e-12
    denom = a * e - b * b
    inv_a, inv_e = 1.0 / jnp.maximum(a, tiny), 1.0 / jnp.maximum(e, tiny)
    s = jnp.where(denom > tiny * (a * e + tiny), (b * f - c * e) / jnp.maximum(denom, tiny), 0.0)
    s = jnp.clip(s, 0.0, 1.0)
    t = (b * s + f) * inv_e
    s = jnp.where(t < 0, jnp.clip(-c * inv_a, 0.0, 1.0), s)
    s = jnp.where(t > 1, jnp.clip((b - c) * inv_a, 0.0, 1.0), s)
    t = jnp.clip(t, 0.0, 1.0)
    dv = sub(axpy(P0, d1, s), axpy(Q0, d2, t))
    return jnp.sqrt(jnp.maximum(dot(dv, dv), 0.0))


def arm_collision_distances(arm: Arm, q, Rs=None, ps=None):
    """Signed capsule surface distances (npairs,) of the checked pairs."""
    if Rs is None:
        Rs, ps, _, _ = frames(arm, q)
    idx = np.asarray(arm.cap_frame, dtype=np.int32)
    w0 = ps[idx] + jnp.einsum("cij,cj->ci", Rs[idx], arm.cap_c0, precision=HIGHEST)
    w1 = ps[idx] + jnp.einsum("cij,cj->ci", Rs[idx], arm.cap_c1, precision=HIGHEST)
    i = np.asarray(arm.pair_i, dtype=np.int32)
    j = np.asarray(arm.pair_j, dtype=np.int32)
    d = segment_distances_rows(w0[i].T, w1[i].T, w0[j].T, w1[j].T)
    return d - arm.cap_radius[i] - arm.cap_radius[j]


def tip_and_distance(arm: Arm, q):
    """Tip pose and smallest capsule distance from one frame pass."""
    Rs, ps, _, _ = frames(arm, q)
    R = _mm(Rs[arm.tip_frame], arm.R_tip)
    p = ps[arm.tip_frame] + _mv(Rs[arm.tip_frame], arm.p_tip)
    return R, p, jnp.min(arm_collision_distances(arm, q, Rs, ps))


def collision_distances_small(arm: Arm, Rs, ps):
    """``arm_collision_distances`` from frame lists (``frame_lists``) with
    every intermediate one coordinate row: capsule endpoints as 3 rows of
    (nc,), pairs as rows of (npairs,), never an (npairs, 3) block. Same
    arithmetic per pair (``segment_distances_rows``)."""
    w0, w1 = [], []
    for c, f in enumerate(arm.cap_frame):
        w0.append(ps[f] + _mv(Rs[f], arm.cap_c0[c]))
        w1.append(ps[f] + _mv(Rs[f], arm.cap_c1[c]))
    i = np.asarray(arm.pair_i, dtype=np.int32)
    j = np.asarray(arm.pair_j, dtype=np.int32)
    rows = lambda w, idx: [jnp.stack([x[k] for x in w])[idx] for k in range(3)]  # noqa: E731
    d = segment_distances_rows(rows(w0, i), rows(w1, i), rows(w0, j), rows(w1, j))
    return d - arm.cap_radius[i] - arm.cap_radius[j]


