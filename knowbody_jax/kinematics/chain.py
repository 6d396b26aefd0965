"""The declared kinematic chain C of a body snapshot, as a JAX pytree.

``Chain.from_mjmodel`` reads body offsets, joint axes, limits, sites and the
self-collision capsules (geoms named ``sc_*``) from an ``mujoco.MjModel``;
everything else here is pure JAX: forward kinematics to every body and site,
the geometric Jacobian, and a differentiable capsule self-collision distance.

Frames: every pose is in the model's world frame, which for the project's
scenes is the robot base frame (``link0`` at the origin). Units: m, rad.
Functions are unbatched over ``q`` of shape ``(nq,)``; wrap them in
``jax.vmap`` for batches (``fk_site_batch`` does). A wrongly shaped ``q``
raises ``ValueError`` at trace time naming the expected shape.
"""

from __future__ import annotations

import functools
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from knowbody_jax import geometry as geo
from knowbody_jax._pytree import pytree_dataclass, static_field

HIGHEST = jax.lax.Precision.HIGHEST

FR3_JOINTS = tuple(f"joint{i}" for i in range(1, 8))

# Franka's published Craig DH table: rows (a_{i-1}, d_i, alpha_{i-1}); last
# row is the flange (panda_link8), fixed. Source: Franka robot specifications.
FR3_DH = np.array(
    [
        [0.0, 0.333, 0.0],
        [0.0, 0.0, -np.pi / 2],
        [0.0, 0.316, np.pi / 2],
        [0.0825, 0.0, np.pi / 2],
        [-0.0825, 0.384, -np.pi / 2],
        [0.0, 0.0, np.pi / 2],
        [0.088, 0.0, np.pi / 2],
        [0.0, 0.107, 0.0],
    ]
)

# Ready pose used throughout (also the MJCF keyframe "ready").
FR3_READY = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])


@pytree_dataclass
class Chain:
    """Serial/tree chain, bodies in topological order (parents first).

    Leaves (arrays, dtype float32 or float64):
      body_pos (nb, 3), body_quat (nb, 4) wxyz: pose in the parent body
        (body 0's parent is the world), with passive joints folded in.
      jnt_axis (nb, 3), jnt_pos (nb, 3): hinge axis and anchor in the body
        frame (zeros where ``body_q[k] < 0``).
      q_min, q_max (nq,): position limits (rad); v_max (nq,) rad/s.
      site_pos (ns, 3), site_quat (ns, 4): site pose in its body.
      cap_p0, cap_p1 (nc, 3), cap_radius (nc,): capsule segment end points
        in their body frame, and radius (m).
    Static (hashable):
      body_names, body_parent (-1 = world), body_q (index into q or -1),
      joint_names, site_names, site_body, cap_names, cap_body,
      pair_i, pair_j: capsule index pairs checked for self-collision.
    """

    body_pos: jax.Array
    body_quat: jax.Array
    jnt_axis: jax.Array
    jnt_pos: jax.Array
    q_min: jax.Array
    q_max: jax.Array
    v_max: jax.Array
    site_pos: jax.Array
    site_quat: jax.Array
    cap_p0: jax.Array
    cap_p1: jax.Array
    cap_radius: jax.Array
    body_names: tuple = static_field()
    body_parent: tuple = static_field()
    body_q: tuple = static_field()
    joint_names: tuple = static_field()
    site_names: tuple = static_field()
    site_body: tuple = static_field()
    cap_names: tuple = static_field()
    cap_body: tuple = static_field()
    pair_i: tuple = static_field()
    pair_j: tuple = static_field()

    @property
    def nq(self) -> int:
        return len(self.joint_names)

    @property
    def dtype(self):
        return self.body_pos.dtype

    def astype(self, dtype) -> "Chain":
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), self)

    def site_index(self, name: str) -> int:
        try:
            return self.site_names.index(name)
        except ValueError:
            raise KeyError(f"site {name!r} not in chain; sites: {self.site_names}") from None

    def body_index(self, name: str) -> int:
        try:
            return self.body_names.index(name)
        except ValueError:
            raise KeyError(f"body {name!r} not in chain; bodies: {self.body_names}") from None

    # ------------------------------------------------------------------ build
    @classmethod
    def from_mjmodel(
        cls,
        model,
        root: str = "link0",
        joints: Sequence[str] = FR3_JOINTS,
        passive_qpos: Mapping[str, float] | None = None,
        exclude_pairs: Sequence[tuple[str, str]] = (),
        dtype=jnp.float64,
    ) -> "Chain":
        """Build from a compiled ``mujoco.MjModel``.

        Bodies: ``root`` and all its descendants. Joints in ``joints`` become
        the chain's q (in that order); any other joint in the subtree (the
        gripper's finger slides) is folded into its body's fixed offset at
        ``passive_qpos[name]`` (default: the model's ``qpos0``).
        Self-collision pairs: every pair of ``sc_*`` capsules whose links are
        neither the same nor adjacent (a link = the nearest ancestor-or-self
        body that carries a chain joint, or the root), minus ``exclude_pairs``
        (capsule names) and minus the pairs listed in the MJCF custom text
        ``sc_exclude``.
        """
        import mujoco

        passive_qpos = dict(passive_qpos or {})
        root_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, root)
        if root_id < 0:
            raise ValueError(f"model has no body {root!r}")
        # subtree of root, in MuJoCo's (topological) order
        bodies = [b for b in range(model.nbody) if _is_descendant(model, b, root_id)]
        index = {b: k for k, b in enumerate(bodies)}
        jnames = list(joints)
        jids = []
        for name in jnames:
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if j < 0:
                raise ValueError(f"model has no joint {name!r}")
            if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                raise ValueError(f"chain joint {name!r} must be a hinge")
            jids.append(j)

        body_pos, body_quat, jnt_axis, jnt_pos, body_q, parent = [], [], [], [], [], []
        for b in bodies:
            pos = np.array(model.body_pos[b], float)
            quat = np.array(model.body_quat[b], float)
            if b == root_id:  # compose the root's fixed ancestors into its pose
                a = model.body_parentid[b]
                while a != 0:
                    if model.body_jntnum[a]:
                        raise ValueError(f"root {root!r} has a jointed ancestor")
                    Ra = _np_quat_to_mat(model.body_quat[a])
                    pos = model.body_pos[a] + Ra @ pos
                    quat = _np_quat_mul(model.body_quat[a], quat)
                    a = model.body_parentid[a]
                parent.append(-1)
            else:
                parent.append(index[model.body_parentid[b]])
            qi, axis, anchor = -1, np.zeros(3), np.zeros(3)
            for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
                if j in jids:
                    if qi >= 0:
                        raise ValueError("at most one chain joint per body")
                    qi = jids.index(j)
                    axis = np.array(model.jnt_axis[j], float)
                    anchor = np.array(model.jnt_pos[j], float)
                else:  # passive joint: fold its displacement into the offset
                    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
                    val = float(passive_qpos.get(name, model.qpos0[model.jnt_qposadr[j]]))
                    R0 = _np_quat_to_mat(quat)
                    if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE:
                        pos = pos + R0 @ (np.asarray(model.jnt_axis[j]) * val)
                    elif model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
                        Rj = _np_axis_angle(np.asarray(model.jnt_axis[j]), val)
                        jp = np.asarray(model.jnt_pos[j])
                        pos = pos + R0 @ (jp - Rj @ jp)
                        quat = _np_mat_to_quat(R0 @ Rj)
                    else:
                        raise ValueError(f"passive joint {name!r}: only hinge/slide can be folded")
            body_pos.append(pos)
            body_quat.append(quat)
            jnt_axis.append(axis)
            jnt_pos.append(anchor)
            body_q.append(qi)
        if sorted(q for q in body_q if q >= 0) != list(range(len(jnames))):
            raise ValueError("every chain joint must lie in the root's subtree")

        site_ids = [s for s in range(model.nsite) if model.site_bodyid[s] in index]
        site_names = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, s) for s in site_ids)

        # link of each chain body: nearest ancestor-or-self with a chain joint
        link = []
        for k in range(len(bodies)):
            a = k
            while a > 0 and body_q[a] < 0 and parent[a] >= 0:
                a = parent[a]
            link.append(a)

        caps = []
        for g in range(model.ngeom):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
            if not name.startswith("sc_") or model.geom_bodyid[g] not in index:
                continue
            if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_CAPSULE:
                raise ValueError(f"self-collision geom {name!r} must be a capsule")
            R = _np_quat_to_mat(model.geom_quat[g])
            half = R[:, 2] * model.geom_size[g][1]
            c = np.asarray(model.geom_pos[g])
            caps.append((name, index[model.geom_bodyid[g]], c - half, c + half, model.geom_size[g][0]))
        # fold passive joints into capsule poses: geom pos/quat are in the body frame,
        # which we already moved, so nothing else to do.
        excl = {frozenset(p) for p in exclude_pairs}
        tid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXT, "sc_exclude")
        if tid >= 0:  # MJCF-declared exclusions: whitespace-separated name pairs
            adr, size = model.text_adr[tid], model.text_size[tid]
            words = bytes(model.text_data[adr : adr + size - 1]).decode().split()
            excl |= {frozenset(words[k : k + 2]) for k in range(0, len(words) - 1, 2)}
        pair_i, pair_j = [], []
        for i in range(len(caps)):
            for j in range(i + 1, len(caps)):
                li, lj = link[caps[i][1]], link[caps[j][1]]
                adjacent = li == lj or parent[li] == lj or parent[lj] == li
                if adjacent or frozenset((caps[i][0], caps[j][0])) in excl:
                    continue
                pair_i.append(i)
                pair_j.append(j)

        v_max = np.full(len(jnames), np.inf)
        nid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, "fr3_velocity_limits")
        if nid >= 0 and model.numeric_size[nid] == len(jnames):
            adr = model.numeric_adr[nid]
            v_max = np.array(model.numeric_data[adr : adr + len(jnames)])

        arr = lambda x, shape: jnp.asarray(np.asarray(x, float).reshape(shape), dtype)  # noqa: E731
        nc = len(caps)
        return cls(
            body_pos=arr(body_pos, (-1, 3)),
            body_quat=arr(body_quat, (-1, 4)),
            jnt_axis=arr(jnt_axis, (-1, 3)),
            jnt_pos=arr(jnt_pos, (-1, 3)),
            q_min=arr([model.jnt_range[j][0] for j in jids], (-1,)),
            q_max=arr([model.jnt_range[j][1] for j in jids], (-1,)),
            v_max=arr(v_max, (-1,)),
            site_pos=arr([model.site_pos[s] for s in site_ids], (-1, 3)),
            site_quat=arr([model.site_quat[s] for s in site_ids], (-1, 4)),
            cap_p0=arr([c[2] for c in caps], (nc, 3)),
            cap_p1=arr([c[3] for c in caps], (nc, 3)),
            cap_radius=arr([c[4] for c in caps], (nc,)),
            body_names=tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in bodies),
            body_parent=tuple(parent),
            body_q=tuple(body_q),
            joint_names=tuple(jnames),
            site_names=site_names,
            site_body=tuple(index[model.site_bodyid[s]] for s in site_ids),
            cap_names=tuple(c[0] for c in caps),
            cap_body=tuple(c[1] for c in caps),
            pair_i=tuple(pair_i),
            pair_j=tuple(pair_j),
        )


# ---------------------------------------------------------------- numpy utils
def _is_descendant(model, b: int, root: int) -> bool:
    while b != 0:
        if b == root:
            return True
        b = model.body_parentid[b]
    return root == 0


def _np_quat_to_mat(q):
    return np.asarray(geo.quat_to_mat(jnp.asarray(np.asarray(q, float))))


def _np_mat_to_quat(R):
    return np.asarray(geo.mat_to_quat(jnp.asarray(np.asarray(R, float))))


def _np_quat_mul(a, b):
    return np.asarray(geo.quat_mul(jnp.asarray(np.asarray(a, float)), jnp.asarray(np.asarray(b, float))))


def _np_axis_angle(axis, angle):
    return np.asarray(geo.axis_angle_to_mat(jnp.asarray(np.asarray(axis, float)), jnp.asarray(float(angle))))


# ------------------------------------------------------------------------ FK
def _check_q(chain: Chain, q) -> jax.Array:
    q = jnp.asarray(q)
    if q.shape != (chain.nq,):
        raise ValueError(
            f"joint vector must have shape ({chain.nq},) for joints {chain.joint_names}, "
            f"got {q.shape}; use jax.vmap (or the *_batch functions) for batches"
        )
    if q.dtype != chain.dtype:
        raise ValueError(f"q dtype {q.dtype} differs from chain dtype {chain.dtype}; use chain.astype")
    return q


def body_poses(chain: Chain, q) -> tuple[jax.Array, jax.Array]:
    """World rotation (nb, 3, 3) and position (nb, 3) of every chain body."""
    q = _check_q(chain, q)
    Rs, ps = [], []
    for k, par in enumerate(chain.body_parent):
        R_loc = geo.quat_to_mat(chain.body_quat[k])
        p_loc = chain.body_pos[k]
        qi = chain.body_q[k]
        if qi >= 0:
            Rj = geo.axis_angle_to_mat(chain.jnt_axis[k], q[qi])
            jp = chain.jnt_pos[k]
            p_loc = p_loc + jnp.matmul(R_loc, jp - jnp.matmul(Rj, jp, precision=HIGHEST), precision=HIGHEST)
            R_loc = jnp.matmul(R_loc, Rj, precision=HIGHEST)
        if par < 0:
            Rs.append(R_loc)
            ps.append(p_loc)
        else:
            Rs.append(jnp.matmul(Rs[par], R_loc, precision=HIGHEST))
            ps.append(ps[par] + jnp.matmul(Rs[par], p_loc, precision=HIGHEST))
    return jnp.stack(Rs), jnp.stack(ps)


def site_poses(chain: Chain, q) -> tuple[jax.Array, jax.Array]:
    """World rotation (ns, 3, 3) and position (ns, 3) of every chain site."""
    Rb, pb = body_poses(chain, q)
    idx = np.asarray(chain.site_body, dtype=np.int32)
    Rs_loc = jax.vmap(geo.quat_to_mat)(chain.site_quat)
    R = jnp.einsum("sij,sjk->sik", Rb[idx], Rs_loc, precision=HIGHEST)
    p = pb[idx] + jnp.einsum("sij,sj->si", Rb[idx], chain.site_pos, precision=HIGHEST)
    return R, p


def fk_site(chain: Chain, q, site: str = "tcp") -> tuple[jax.Array, jax.Array]:
    """World pose (R (3,3), p (3,)) of one named site."""
    s = chain.site_index(site)
    R, p = site_poses(chain, q)
    return R[s], p[s]


def fk_body(chain: Chain, q, body: str) -> tuple[jax.Array, jax.Array]:
    """World pose (R (3,3), p (3,)) of one named body."""
    b = chain.body_index(body)
    R, p = body_poses(chain, q)
    return R[b], p[b]


@functools.partial(jax.jit, static_argnames=("site",))
def fk_site_batch(chain: Chain, q, site: str = "tcp"):
    """Batched ``fk_site``: q (B, nq) -> R (B, 3, 3), p (B, 3)."""
    return jax.vmap(fk_site, in_axes=(None, 0, None))(chain, q, site)


def _ancestors(chain: Chain, k: int) -> set[int]:
    out = set()
    while k >= 0:
        out.add(k)
        k = chain.body_parent[k]
    return out


def site_jacobian(chain: Chain, q, site: str = "tcp") -> jax.Array:
    """Geometric Jacobian (6, nq) of a site in the world frame.

    Rows 0-2: d p_site / d q (linear velocity of the site point), rows 3-5:
    angular velocity, both expressed in the world frame (MuJoCo's jacp/jacr
    convention): column k = [z_k x (p - o_k); z_k] for joints supporting the
    site, zero otherwise.
    """
    s = chain.site_index(site)
    Rb, pb = body_poses(chain, q)
    b = chain.site_body[s]
    p = pb[b] + jnp.matmul(Rb[b], chain.site_pos[s], precision=HIGHEST)
    anc = _ancestors(chain, b)
    zero = jnp.zeros(3, chain.dtype)
    cols = [None] * chain.nq
    for k, qi in enumerate(chain.body_q):
        if qi < 0:
            continue
        if k in anc:
            z = jnp.matmul(Rb[k], chain.jnt_axis[k], precision=HIGHEST)
            o = pb[k] + jnp.matmul(Rb[k], chain.jnt_pos[k], precision=HIGHEST)
            cols[qi] = jnp.concatenate([jnp.cross(z, p - o), z])
        else:
            cols[qi] = jnp.concatenate([zero, zero])
    return jnp.stack(cols, axis=1)


# ------------------------------------------------------------ self-collision
def segment_distance(p0, p1, q0, q1):
    """Distance between segments [p0, p1] and [q0, q1] (each (3,)).

    Clamped closest-point parameters (Ericson, Real-Time Collision Detection
    5.1.9), with safe divisions so that it stays differentiable for parallel
    segments; the norm is NaN-safe at zero.
    """
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e = jnp.sum(d1 * d1), jnp.sum(d2 * d2)
    b, c, f = jnp.sum(d1 * d2), jnp.sum(d1 * r), jnp.sum(d2 * r)
    tiny = jnp.asarray(1e-12, a.dtype)
    denom = a * e - b * b
    s = jnp.where(denom > tiny * (a * e + tiny), (b * f - c * e) / jnp.maximum(denom, tiny), 0.0)
    s = jnp.clip(s, 0.0, 1.0)
    t = (b * s + f) / jnp.maximum(e, tiny)
    s = jnp.where(t < 0, jnp.clip(-c / jnp.maximum(a, tiny), 0.0, 1.0), s)
    s = jnp.where(t > 1, jnp.clip((b - c) / jnp.maximum(a, tiny), 0.0, 1.0), s)
    t = jnp.clip(t, 0.0, 1.0)
    return geo.safe_norm((p0 + d1 * s) - (q0 + d2 * t))


def capsule_world(chain: Chain, q) -> tuple[jax.Array, jax.Array]:
    """World end points (nc, 3) x 2 of the self-collision capsules."""
    Rb, pb = body_poses(chain, q)
    idx = np.asarray(chain.cap_body, dtype=np.int32)
    w0 = pb[idx] + jnp.einsum("cij,cj->ci", Rb[idx], chain.cap_p0, precision=HIGHEST)
    w1 = pb[idx] + jnp.einsum("cij,cj->ci", Rb[idx], chain.cap_p1, precision=HIGHEST)
    return w0, w1


def self_collision_distances(chain: Chain, q) -> jax.Array:
    """Signed surface distance (m) of every checked capsule pair, (npairs,).

    Negative means the capsules interpenetrate. Adjacent links are excluded
    (see ``Chain.from_mjmodel``).
    """
    w0, w1 = capsule_world(chain, q)
    i = np.asarray(chain.pair_i, dtype=np.int32)
    j = np.asarray(chain.pair_j, dtype=np.int32)
    d = jax.vmap(segment_distance)(w0[i], w1[i], w0[j], w1[j])
    return d - chain.cap_radius[i] - chain.cap_radius[j]


def self_collision_distance(chain: Chain, q) -> jax.Array:
    """Smallest signed capsule-capsule distance (m), a scalar; differentiable
    almost everywhere (the min selects the active pair)."""
    return jnp.min(self_collision_distances(chain, q))


# ----------------------------------------------------------------- DH check
def dh_flange_pose(q, dh=FR3_DH):
    """Flange (panda_link8) pose in DH frame 0 from the Craig DH table:
    T = prod_i RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(q_i) TransZ(d_i).

    Independent of any MJCF; used to check the assets. q (7,) -> (R, p).
    """
    q = jnp.asarray(q)
    dh = jnp.asarray(dh, q.dtype)
    T = jnp.eye(4, dtype=q.dtype)
    n = dh.shape[0]
    for i in range(n):
        a, d, alpha = dh[i, 0], dh[i, 1], dh[i, 2]
        theta = q[i] if i < q.shape[0] else jnp.zeros((), q.dtype)
        ca, sa, ct, st = jnp.cos(alpha), jnp.sin(alpha), jnp.cos(theta), jnp.sin(theta)
        z, o = jnp.zeros((), q.dtype), jnp.ones((), q.dtype)
        Ti = jnp.stack(
            [
                jnp.stack([ct, -st, z, a]),
                jnp.stack([st * ca, ct * ca, -sa, -d * sa]),
                jnp.stack([st * sa, ct * sa, ca, d * ca]),
                jnp.stack([z, z, z, o]),
            ]
        )
        T = jnp.matmul(T, Ti, precision=HIGHEST)
    return T[:3, :3], T[:3, 3]


def random_configurations(key, chain: Chain, n: int, margin: float = 0.0) -> jax.Array:
    """Uniform in-limit configurations (n, nq), ``margin`` rad inside limits."""
    u = jax.random.uniform(key, (n, chain.nq), dtype=chain.dtype)
    lo, hi = chain.q_min + margin, chain.q_max - margin
    return lo[None, :] + u * (hi - lo)[None, :]
