"""Simulator references for the skill tests (simulator truth, never used
by the harness loop): a functional part's true offset from the flange, and
a skill round executed in C MuJoCo with the true acting-part geometry.
The harness executes through the executor and the pinned body instead."""

from __future__ import annotations

import dataclasses

import numpy as np

from knowbody_jax._host import quat_to_mat

__all__ = ["true_part_offset_ee", "OracleOutcome", "execute_round_oracle"]


def true_part_offset_ee(model, data, functional_part: str = "fingertip_center") -> np.ndarray:
    """Simulator truth: the functional part's offset from the flange in the
    flange frame (m). ``fingertip_center``: midpoint of the ``left_tip`` /
    ``right_tip`` sites at the current opening; any other name is read as a
    site of that name (e.g. ``marker_tip``)."""
    from knowbody_jax.sim import control

    Rf, pf = control.site_pose(model, data, "flange")
    if functional_part == "fingertip_center":
        _, pl = control.site_pose(model, data, "left_tip")
        _, pr = control.site_pose(model, data, "right_tip")
        x = 0.5 * (pl + pr)
    else:
        _, x = control.site_pose(model, data, functional_part)
    return Rf.T @ (x - pf)


@dataclasses.dataclass(frozen=True)
class OracleOutcome:
    ok: bool
    reason: str
    steps_done: int
    final_part_p_base: np.ndarray | None
    gripper: list = dataclasses.field(default_factory=list)


def execute_round_oracle(model, data, chain, rnd, *, on_step=None, offset_fn=None,
                         speed: float = 0.12) -> OracleOutcome:
    """Execute ``rnd`` in C MuJoCo using the simulator's true acting-part
    geometry (the reference for skill tests; the harness executes through
    the executor and the pinned body instead).

    ``offset_fn(model, data, functional_part) -> r_ee`` overrides the truth
    (e.g. a biased offset, or zeros = the naive flange-as-part planner).
    Each step: flange target = position_m - R_target r_ee(current opening);
    straight-line move of the flange (``control.move_tip_to`` with
    ``tip_site="flange"``), then the gripper command. Stops at the first
    step that fails IK ("ik_unreachable") or tracks badly ("tracking_error").
    """
    from knowbody_jax.sim import control

    offset_fn = offset_fn or true_part_offset_ee
    if rnd.kind == "observe":
        return OracleOutcome(True, "ok", 0, None)
    grip = []
    part_p = None
    for k, st in enumerate(rnd.steps):
        Rf, _ = control.site_pose(model, data, "flange")
        R_t = Rf if st.quaternion_wxyz is None else quat_to_mat(st.quaternion_wxyz)
        r = np.asarray(offset_fn(model, data, st.functional_part), float)
        p_flange = np.asarray(st.position_m) - R_t @ r
        res = control.move_tip_to(model, data, chain, p_flange, R_t, tip_site="flange",
                                  speed=st.speed_m_s or speed, on_step=on_step, tol=0.01)
        if not res.ok:
            return OracleOutcome(False, res.reason, k, None, grip)
        if st.gripper_opening_m is not None:
            grip.append(control.set_gripper(model, data, st.gripper_opening_m, on_step=on_step))
        Rf, pf = control.site_pose(model, data, "flange")
        part_p = pf + Rf @ true_part_offset_ee(model, data, st.functional_part)
    return OracleOutcome(True, "ok", len(rnd.steps), part_p, grip)
