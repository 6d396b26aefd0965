"""Visibility-aware observation: which task-relevant points are visible now,
in which camera, judged from the current depth images; and the rule that an
effect that cannot be seen is unknown, never "no effect".

Paper: section "Body-Conditioned Interaction" (the harness reports what the
current observation can and cannot support) and appendix "Context
Construction and Canonical Prompts" (CURRENT SCENE block).

``observation_visibility(ctx, points)``: for every named base-frame point
estimate (``None`` = no estimate) and every camera with a depth image in
the latest observation and known extrinsics (``body.cameras.camera_view``),
the point is projected into the camera and compared with the measured depth
at its pixel: behind the camera or outside the image -> not visible; the
measured depth much nearer than the point (``occlusion_margin``) ->
occluded (not visible); no valid depth there or no estimate -> ``null``
(unknown); else visible. Items are the ``PlannerInputs.visibility`` format
(WAVE2 item 1)::

    {"point": name, "camera": "wrist" | "left" | "right",
     "visible": true | false | null, "reason": str,
     "p_base": [x, y, z] | null, "source_ids": [...]}

``task_points(ctx, perception=...)``: the points to check: the functional
tip now (the held tool's tip from M's attachment, else G's fingertip centre
at the measured opening, placed by the observation's flange pose) and the
sensed object estimates (perception items ``{"object", "p_base",
"source_ids"}``).

``effect_observable(items, point)`` and ``judge_effect(seen, observable)``:
the helpers a verifier / skill calls before concluding from a view that an
expected effect did not happen: an effect whose point is visible in no
camera is ``unknown``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from knowbody_jax.body import cameras as cams
from knowbody_jax.body import declared

__all__ = ["observation_visibility", "task_points", "effect_observable", "judge_effect", "with_visibility",
           "TIP_POINT"]

TIP_POINT = "functional_tip"


def _depth_tolerance(Z: float, margin_m: float, rel: float) -> float:
    return margin_m + rel * Z


def observation_visibility(ctx, points: Mapping[str, Any], *, cameras: Sequence[str] = cams.CAMERAS,
                           source_ids: Mapping[str, Sequence[str]] | None = None, occlusion_margin_m: float = 0.015,
                           occlusion_rel: float = 0.02) -> list[dict]:
    """Visibility items of ``points`` (name -> base-frame [x, y, z] or None)
    in the latest observation of ``ctx`` (a ``queries.QueryContext``):
    module docstring. A point is occluded when the measured depth at its
    pixel is nearer than its own depth by more than ``occlusion_margin_m``
    + ``occlusion_rel`` x depth. Never raises on missing data (those items
    are ``null`` with the reason)."""
    rec = ctx.latest_observation()
    srcs = dict(source_ids or {})
    out: list[dict] = []
    if rec is None:
        return [{"point": n, "camera": c, "visible": None, "reason": "no observation in E", "p_base": None,
                 "source_ids": list(srcs.get(n, ()))} for n in points for c in cameras]
    R_f, p_f = cams.flange_pose_of(rec.content)
    depth: dict[str, np.ndarray | None] = {}
    views: dict[str, tuple[Any, str | None]] = {}
    for c in cameras:
        blob = f"{c}_depth"
        d = ctx.store.evidence.load_blob(rec, blob) if blob in (rec.blobs or {}) else None
        depth[c] = None if d is None else np.asarray(d, float)
        views[c] = ((None, f"no depth image from the {c} camera in observation {rec.observation_id}") if d is None
                    else cams.camera_view(ctx.view, c, R_f, p_f, d.shape[1], d.shape[0]))
    for name, p in points.items():
        ids = [rec.record_id, *srcs.get(name, ())]
        x = None
        if p is not None:
            try:
                x = np.asarray(p, float).reshape(3)
            except (TypeError, ValueError):
                x = None
            if x is not None and not np.all(np.isfinite(x)):
                x = None
        for c in cameras:
            item = {"point": name, "camera": c, "visible": None, "p_base": None if x is None else x.tolist(),
                    "source_ids": ids}
            cam, why = views[c]
            if x is None:
                out.append(item | {"reason": "no estimate of the point"})
                continue
            if cam is None:
                out.append(item | {"reason": why})
                continue
            uv, Z = cam.project(x)
            if Z <= 0.0:
                out.append(item | {"visible": False, "reason": f"behind the {c} camera"})
                continue
            if not cam.in_image(uv):
                out.append(item | {"visible": False, "reason": f"outside the {c} image (pixel [{uv[0]:.0f}, "
                                                             f"{uv[1]:.0f}])"})
                continue
            d = float(depth[c][int(math.floor(uv[1])), int(math.floor(uv[0]))])
            lo, hi = declared.DEPTH_RANGE_M.get(c, (0.0, math.inf))
            if not (math.isfinite(d) and lo <= d <= hi):
                out.append(item | {"reason": f"no valid depth at its {c} pixel [{uv[0]:.0f}, {uv[1]:.0f}]"})
                continue
            tol = _depth_tolerance(Z, occlusion_margin_m, occlusion_rel)
            if d < Z - tol:
                out.append(item | {"visible": False, "reason": f"occluded in {c}: the depth at its pixel is "
                                                               f"{d:.3f} m, nearer than the point's {Z:.3f} m"})
            else:
                at = f"in the {c} image at [{uv[0]:.0f}, {uv[1]:.0f}]"
                why = (f"{at}, depth {Z:.3f} m agrees with the measurement" if d <= Z + tol else
                       f"{at}, line of sight clear (the surface there is farther, {d:.3f} m: the estimate may be off)")
                out.append(item | {"visible": True, "reason": why})
    return out


def task_points(ctx, perception: Sequence[Mapping] = ()) -> tuple[dict[str, list | None], dict[str, list[str]]]:
    """(points, source_ids) to check: the functional tip now and the sensed
    object estimates (module docstring)."""
    from knowbody_jax.queries import query

    points: dict[str, list | None] = {}
    srcs: dict[str, list[str]] = {}
    rec = ctx.latest_observation()
    if rec is not None:
        st = ctx.state
        held = [a for a in (getattr(st, "attachments", ()) if st is not None else ())
                if getattr(a.status, "value", a.status) != "released"]
        part = held[-1].functional_part if held else declared.FINGERTIP_PART
        r = query(ctx, "active_part_relation", {"observation_id": rec.observation_id, "body_id": ctx.body_id,
                                                "functional_part": part, "target": None})
        if r.get("status") == "supported":
            points[TIP_POINT] = list(r["result"]["functional_point_base"])
            srcs[TIP_POINT] = [s for s in r.get("source_ids") or () if s != rec.record_id]
        else:
            points[TIP_POINT] = None
    for it in perception or ():
        n = it.get("object")
        if isinstance(n, str) and n:
            points[n] = it.get("p_base")
            srcs[n] = list(it.get("source_ids") or ())
    return points, srcs


def effect_observable(items: Sequence[Mapping], point: str, cameras: Sequence[str] | None = None) -> dict:
    """Can an effect at ``point`` be seen in the current observation?
    ``{"observable": True, "cameras": [...]}`` when the point is visible in
    at least one camera (of ``cameras``, default all), else
    ``{"observable": False, "status": "unknown", "reason": ...}``: an
    occluded or out-of-view effect is unknown, never "no effect"."""
    mine = [i for i in items if i.get("point") == point and (cameras is None or i.get("camera") in cameras)]
    seen = [i["camera"] for i in mine if i.get("visible") is True]
    if seen:
        return {"observable": True, "status": "supported", "cameras": seen,
                "reason": f"{point} is visible in {', '.join(seen)}"}
    why = "; ".join(f"{i['camera']}: {i.get('reason')}" for i in mine) or f"no visibility item for {point}"
    return {"observable": False, "status": "unknown", "cameras": [],
            "reason": f"{point} is visible in no camera ({why}): an effect there cannot be judged from this view"}


def judge_effect(seen: bool | None, observable: Mapping) -> str:
    """"effect" (seen), "no_effect" (not seen although observable) or
    "unknown" (not seen and not observable, or not judged)."""
    if seen is True:
        return "effect"
    if seen is False and observable.get("observable"):
        return "no_effect"
    return "unknown"


def with_visibility(inputs, items: Sequence[Mapping]):
    """``inputs`` (``PlannerInputs``) with its ``visibility`` field set,
    where the context has one (else unchanged)."""
    if dataclasses.is_dataclass(inputs) and "visibility" in {f.name for f in dataclasses.fields(inputs)}:
        return dataclasses.replace(inputs, visibility=tuple(items))
    return inputs
