"""``knowbody body show STORE [BODY_ID]``: the body B = (C, G, R, D, V) as a
page and PNGs (paper eq:body_representation; section "Body Representation
and Initialization").

Written under ``OUT`` (default ``out/body/BODY_ID``)::

    index.html         components (version, provenance kind, note, sources,
                       bound configuration), publications, pinning episodes,
                       the figures below and each component's data
    response.png       R / D: the excitation singular values with the
                       excitation rank, the excited subspace U (the columns
                       in span) and the holdout errors (V's, else R's stats)
    fingertip.png      G: each part's offset r_j(g) (eq:functional_point)
                       per axis against the opening, with its envelope, and
                       the fingertip measurements E holds under this G
    camera_mount.png   C: the wrist camera's centre in the flange frame with
                       its 1-sigma / 3-sigma uncertainty and optical axis;
                       the table page compares C's mount rotation with the
                       rotation R implies (rank 3 only), with a Monte-Carlo
                       spread from R's covariance
    body.json          what was shown (versions, figures, the mount numbers)

Attachments of the last episode that pinned the body: its
``attachment_measurement`` records and the attachments of its last
working-state checkpoint (M, not B: an attachment lives for the episode).

Nothing is written to the store; the body is read from the registry as
stored (its content hash rechecked).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from knowbody_jax.report import html as H
from knowbody_jax.report.store_view import ReportError, StoreView, open_view

__all__ = ["render_body", "write_body_report", "mount_estimate", "main", "build_parser"]


def _dec(v):
    from knowbody_jax.body.codec import decode_value

    return decode_value(v)


def _arr(v, dtype=float) -> np.ndarray | None:
    try:
        a = np.asarray(_dec(v), dtype)
    except (TypeError, ValueError):
        return None
    return a


# ----------------------------------------------------------- computations
def mount_estimate(body, n_samples: int = 256, seed: int = 0) -> dict:
    """The wrist camera mount: C's declared / estimated mount (``R_ee_cam``,
    ``p_ee_cam``, flange frame) with the declared 1-sigma extrinsic
    uncertainty (``declared.CAMERA_EXTRINSIC_SIGMA``, unless C carries its
    own), and, for a rank-3 response, the mount rotation R implies
    (``estimators.calibration.rotation_from_response``): its angle to C's
    and the Monte-Carlo spread (median / 95th percentile angle of rotations
    from (a, b, c) ~ N(mean, cov_abc)) around it."""
    from knowbody_jax.body import declared

    cams = body.C.data.get("cameras") or {}
    w = cams.get("wrist")
    if not isinstance(w, dict) or "R_ee_cam" not in w or "p_ee_cam" not in w:
        return {"status": "unknown", "reason": "C declares no wrist camera mounting"}
    R_ee_cam = np.asarray(_dec(w["R_ee_cam"]), float).reshape(3, 3)
    p_ee_cam = np.asarray(_dec(w["p_ee_cam"]), float).reshape(3)
    sp, sr = declared.CAMERA_EXTRINSIC_SIGMA.get("wrist", (math.nan, math.nan))
    sig_src = "declared 1-sigma extrinsic uncertainty (declared.CAMERA_EXTRINSIC_SIGMA)"
    for k in ("sigma_p_m", "p_sigma_m"):
        if k in w:
            sp, sig_src = float(np.max(np.asarray(_dec(w[k]), float))), f"C wrist.{k}"
    out: dict[str, Any] = {"status": "supported", "frame": w.get("mount", "flange"), "p_ee_cam_m": p_ee_cam.tolist(),
                           "R_ee_cam": R_ee_cam.tolist(), "optical_axis_ee": R_ee_cam[:, 2].tolist(),
                           "sigma_p_m": sp, "sigma_rot_rad": sr, "sigma_source": sig_src}
    R = body.R.data
    rank = int(np.asarray(_dec(R.get("rank", 0))).reshape(-1)[0]) if "rank" in R else 0
    out["response_rank"] = rank
    if rank < 3 or not all(k in R for k in ("a", "b", "c")):
        out["response_rotation"] = {"status": "unknown",
                                    "reason": f"R's excitation rank is {rank}: the mount rotation is not identifiable "
                                              "from R (needs rank 3)"}
        return out
    import jax
    import jax.numpy as jnp

    from knowbody_jax.body.snapshot import float_dtype
    from knowbody_jax.estimators.calibration import rotation_angle_deg, rotation_from_response

    dt = float_dtype()
    intr = w.get("intrinsics") or {}
    try:
        pn = (float(intr["cx"]) / float(intr["width"]), float(intr["cy"]) / float(intr["height"]))
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        pn = (0.5, 0.5)
    abc = np.concatenate([np.asarray(_dec(R[k]), float).reshape(3) for k in ("a", "b", "c")])
    cov = np.asarray(_dec(R["cov_abc"]), float).reshape(9, 9) if "cov_abc" in R else np.zeros((9, 9))
    cov = 0.5 * (cov + cov.T)
    Rm, _ = rotation_from_response(*(jnp.asarray(abc[3 * i:3 * i + 3], dt) for i in range(3)), principal_n=pn)
    R_cam_ee_C = jnp.asarray(R_ee_cam.T, dt)
    out_rot = {"status": "supported", "R_cam_ee": np.asarray(Rm).tolist(),
               "angle_to_C_deg": float(rotation_angle_deg(Rm, R_cam_ee_C))}
    if np.all(np.isfinite(cov)):
        vals, vecs = np.linalg.eigh(cov)
        L = vecs * np.sqrt(np.clip(vals, 0.0, None))[None, :]
        z = np.random.default_rng(seed).standard_normal((n_samples, 9))
        S = jnp.asarray(abc[None, :] + z @ L.T, dt)
        Rs, _ = jax.vmap(lambda s: rotation_from_response(s[0:3], s[3:6], s[6:9], principal_n=pn))(S)
        ang = np.asarray(jax.vmap(lambda r: rotation_angle_deg(r, Rm))(Rs), float)
        out_rot |= {"mc_samples": n_samples, "mc_angle_median_deg": float(np.median(ang)),
                    "mc_angle_p95_deg": float(np.percentile(ang, 95))}
    out["response_rotation"] = out_rot
    return out


def _episodes_of(view: StoreView, body_id: str) -> list:
    try:
        return [p for p in view.registry.episodes() if p.body_id == body_id]
    except Exception:  # noqa: BLE001
        return []


def attachments_of_last_episode(view: StoreView, body_id: str) -> dict:
    """The last episode that pinned ``body_id``: its attachment
    measurements (E) and the attachments of its last checkpoint (M)."""
    pins = _episodes_of(view, body_id)
    if not pins:
        return {"episode_id": None, "reason": "no episode has pinned this body"}
    eid = pins[-1].episode_id
    meas = [r for r in view.records if r.episode_id == eid and r.kind == "attachment_measurement"]
    prog = [r for r in view.records if r.episode_id == eid and r.kind == "progress"]
    atts = []
    if prog and isinstance(prog[-1].content, dict):
        ws = prog[-1].content.get("working_state") or {}
        atts = [a for a in (ws.get("attachments") or []) if isinstance(a, dict)]
    return {"episode_id": eid, "measurements": meas, "attachments": atts,
            "checkpoint_id": prog[-1].record_id if prog else None}


# ------------------------------------------------------------------ plots
def _plot_response(body, path: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    R, D, V = body.R.data, body.D.data, body.V.data
    st = R.get("stats") or {}
    sv = np.asarray([np.nan if x is None else x for x in (st.get("singular_values") or [])], float)
    rank = int(np.asarray(_dec(R.get("rank", D.get("excitation_rank", 0)))).reshape(-1)[0])
    U = _arr(R.get("U", D.get("excited_basis_ee")))
    ho = V.get("response_holdout") if isinstance(V.get("response_holdout"), dict) else {}
    res_px = ho.get("residual_px", st.get("holdout_residual_px"))
    dir_deg = ho.get("direction_error_deg", st.get("holdout_direction_error_deg"))
    n_ho = ho.get("n_transitions", st.get("n_holdout_transitions"))
    fig, axs = plt.subplots(1, 3, figsize=(11, 3.2))
    ax = axs[0]
    if sv.size:
        ax.bar(range(len(sv)), np.nan_to_num(sv), color=["#3a6ea5" if i < rank else "#bbb" for i in range(len(sv))])
        ax.set_xticks(range(len(sv)), [f"s{i}" for i in range(len(sv))])
    ax.set_title(f"excitation singular values (rank {rank})", fontsize=9)
    ax.set_ylabel("m")
    ax = axs[1]
    if U is not None and U.shape == (3, 3):
        for j in range(3):
            ax.bar(np.arange(3) + (j - 1) * 0.27, U[:, j], 0.25, label=f"u{j}" + ("" if j < rank else " (not excited)"),
                   alpha=1.0 if j < rank else 0.3)
        ax.set_xticks(range(3), ["x", "y", "z"])
        ax.legend(fontsize=7)
    ax.set_title("excited subspace U (flange frame)", fontsize=9)
    ax = axs[2]
    vals = [np.nan if res_px is None else float(res_px), np.nan if dir_deg is None else float(dir_deg)]
    ax.bar([0, 1], np.nan_to_num(vals), color=["#7a5c99", "#2e7d32"])
    ax.set_xticks([0, 1], ["residual (px)", "direction (deg)"])
    for i, v in enumerate(vals):
        ax.annotate("n/a" if not math.isfinite(v) else f"{v:.3g}", (i, 0 if not math.isfinite(v) else v),
                    ha="center", va="bottom", fontsize=8)
    ax.set_title(f"holdout errors (median; {n_ho or 0} transitions)", fontsize=9)
    fig.suptitle(f"R / D of {body.body_id}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return {"rank": rank, "singular_values": sv.tolist(), "holdout_residual_px": res_px,
            "holdout_direction_error_deg": dir_deg, "n_holdout_transitions": n_ho,
            "support_box": None if _arr(D.get("image_box_normalized")) is None else
            _arr(D.get("image_box_normalized")).tolist(),
            "motion_range_m": None if _arr(D.get("motion_range_m")) is None else _arr(D.get("motion_range_m")).tolist()}


def _plot_fingertip(body, measured: list, path: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parts = (body.G.data.get("parts") or {})
    fig, axs = plt.subplots(1, 3, figsize=(11, 3.2), sharex=True)
    info = {}
    for name, p in parts.items():
        o = _arr(p.get("openings"))
        r = _arr(p.get("r_ee"))
        e = _arr(p.get("envelope"))
        valid = _arr(p.get("valid"), bool)
        if o is None or r is None or r.ndim != 2:
            continue
        order = np.argsort(o)
        o, r = o[order], r[order]
        e = e[order] if e is not None and e.shape == r.shape else np.zeros_like(r)
        info[name] = {"openings_m": o.tolist(), "r_ee_m": r.tolist(), "envelope_m": e.tolist(),
                      "valid": None if valid is None else valid[order].tolist()}
        for k, ax in enumerate(axs):
            ax.plot(o * 1e3, r[:, k] * 1e3, marker="o", label=f"{name} (G)")
            ax.fill_between(o * 1e3, (r[:, k] - e[:, k]) * 1e3, (r[:, k] + e[:, k]) * 1e3, alpha=0.25)
    pts = [(m.content.get("opening_m"), m.content.get("r_ee_m"), m.content.get("sigma_m")) for m in measured
           if isinstance(m.content, dict)]
    pts = [(float(g), np.asarray(v, float), float(s or 0)) for g, v, s in pts
           if isinstance(g, (int, float)) and isinstance(v, list) and len(v) == 3]
    for k, ax in enumerate(axs):
        if pts:
            ax.errorbar([g * 1e3 for g, _, _ in pts], [v[k] * 1e3 for _, v, _ in pts],
                        yerr=[3 * s * 1e3 for _, _, s in pts], fmt="x", color="k", label="measured in E (3 sigma)")
        ax.set_title(f"fingertip offset {'xyz'[k]} (flange)", fontsize=9)
        ax.set_xlabel("opening (mm)")
        ax.set_ylabel("mm")
    axs[0].legend(fontsize=7)
    fig.suptitle(f"G: offset and envelope vs opening ({body.G.version})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return {"parts": info, "measured": [{"opening_m": g, "r_ee_m": v.tolist(), "sigma_m": s} for g, v, s in pts]}


def _plot_mount(m: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(8, 3.6))
    if m.get("status") == "supported":
        p = np.asarray(m["p_ee_cam_m"]) * 1e3
        ax_dir = np.asarray(m["optical_axis_ee"])
        sp = float(m["sigma_p_m"]) * 1e3
        for ax, (i, j) in zip(axs, ((0, 1), (0, 2))):
            ax.plot([0], [0], "ks", label="flange origin")
            ax.plot([p[i]], [p[j]], "o", color="#3a6ea5", label="camera centre (C)")
            for k, ls in ((1, "-"), (3, "--")):
                if math.isfinite(sp):
                    ax.add_patch(plt.Circle((p[i], p[j]), k * sp, fill=False, ls=ls, color="#3a6ea5",
                                            label=f"{k} sigma ({k * sp:.1f} mm)"))
            ax.arrow(p[i], p[j], 30 * ax_dir[i], 30 * ax_dir[j], width=0.6, color="#b26a00")
            ax.set_xlabel(f"{'xyz'[i]} (mm, flange)")
            ax.set_ylabel(f"{'xyz'[j]} (mm, flange)")
            ax.set_aspect("equal", adjustable="datalim")
        axs[0].legend(fontsize=7, loc="best")
        axs[0].set_title("wrist camera mount, x-y (arrow: optical axis)", fontsize=9)
        axs[1].set_title("x-z", fontsize=9)
    else:
        axs[0].text(0.1, 0.5, m.get("reason", "unknown"), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ------------------------------------------------------------------- page
def _data_summary(v: Any, depth: int = 0) -> Any:
    """Component data for display: encoded arrays decoded to lists, long
    lists cut."""
    d = _dec(v)
    if isinstance(d, np.ndarray):
        return d.tolist() if d.size <= 64 else f"array {d.dtype} shape {list(d.shape)}"
    if isinstance(d, dict):
        if set(d) == {"__blob__"}:
            return f"blob {d['__blob__'].get('sha256', '')[:16]}... {d['__blob__'].get('shape')}"
        return {k: _data_summary(x, depth + 1) for k, x in d.items()}
    if isinstance(d, list):
        return [_data_summary(x, depth + 1) for x in d[:64]] + ([f"... {len(d)} items"] if len(d) > 64 else [])
    return d


def render_body(view: StoreView, body_id: str, out: Path, *, link_base: str | None = "../") -> Path:
    """Write the body page and its PNGs into ``out`` (module docstring);
    returns ``out/index.html``. ``link_base``: where the run report's
    evidence.html is, relative to ``out`` (None: evidence ids as text)."""
    if view.registry is None:
        raise ReportError(view.registry_problem or "the store has no readable body registry")
    try:
        body = view.registry.get_body(body_id)
    except KeyError:
        known = []
        try:
            known = sorted({p["body_id"] for p in view.registry.publications()})
        except Exception:  # noqa: BLE001
            pass
        raise ReportError(f"no body {body_id!r} in {view.root}; published bodies: {', '.join(known) or 'none'} "
                          "(omit BODY_ID for the published head)") from None
    out.mkdir(parents=True, exist_ok=True)
    ids = view.by_id

    def ev(rid: str) -> str:
        if link_base is not None and rid in ids:
            return f'<a class="ev" href="{H.href(link_base + "evidence.html#" + rid)}">{H.esc(rid)}</a>'
        return f"<code>{H.esc(rid)}</code>" + ("" if rid in ids else ' <span class="note">(not in E)</span>')

    parts = []
    comp_rows = []
    for name in ("C", "G", "R", "D", "V"):
        c = getattr(body, name)
        prov = c.provenance
        comp_rows.append([f"<b>{name}</b>", f"<code>{H.esc(c.version)}</code>", H.badge(prov.kind, "info"),
                          H.esc(prov.note), (" ".join(ev(s) for s in prov.source_ids) or "-", {"class": "wrap"}),
                          H.esc(c.bound_config or "configuration-independent"),
                          (H.esc(json.dumps(prov.details, default=str)[:300]) if prov.details else "",
                           {"class": "wrap"})])
    pubs = []
    try:
        pubs = [p for p in view.registry.publications() if p["body_id"] == body_id]
        head = view.registry.head()
    except Exception:  # noqa: BLE001
        head = None
    pins = _episodes_of(view, body_id)
    facts = [("body", f"<code>{H.esc(body_id)}</code>"), ("configuration", f"<code>{H.esc(body.config_id)}</code>"),
             ("published head", "yes" if head and head[0] == body_id else "no"),
             ("publications", H.esc("; ".join(f"#{p['seq']} {p['boundary']} {p['published_at']} ({p['note']})"
                                             for p in pubs) or "none (stored, never published)")),
             ("episodes pinning it", H.esc(str(len(pins))) + (": " + H.esc(", ".join(p.episode_id for p in pins[:12]))
                                                             + (" ..." if len(pins) > 12 else "") if pins else ""))]
    parts.append(H.table(["", ""], [[H.esc(a), b] for a, b in facts], tid="body-facts"))
    parts.append("<h2>Components</h2>" + H.table(["", "version", "provenance", "note", "sources", "bound to",
                                                  "details"], comp_rows, tid="components-table"))
    resp = _plot_response(body, out / "response.png")
    parts.append('<h2>Response R and support D</h2><img class="plot" src="response.png" alt="response">')
    parts.append(H.table(["", ""], [[H.esc(k), H.esc(H.fmt_vec(v))] for k, v in resp.items()], tid="response-table"))
    meas = [r for r in view.records if r.kind == "fingertip_measurement" and isinstance(r.content, dict)
            and r.content.get("under_G") == body.G.version]
    tip = _plot_fingertip(body, meas, out / "fingertip.png")
    parts.append('<h2>Fingertip envelope vs opening (G)</h2><img class="plot" src="fingertip.png" alt="fingertip">')
    rows = []
    for name, p in tip["parts"].items():
        for g, r, e in zip(p["openings_m"], p["r_ee_m"], p["envelope_m"]):
            rows.append([H.esc(name), (H.fmt(g * 1e3, 4), {"class": "num"}), H.esc(H.fmt_vec([x * 1e3 for x in r], 4)),
                         H.esc(H.fmt_vec([x * 1e3 for x in e], 3))])
    parts.append(H.table(["part", "opening (mm)", "offset r (mm, flange)", "envelope half-width (mm)"], rows,
                         tid="fingertip-table"))
    parts.append(f'<p class="note">{len(meas)} fingertip measurement(s) in E under {H.esc(body.G.version)}: '
                 + (" ".join(ev(m.record_id) for m in meas[:20]) or "none") + "</p>")
    mount = mount_estimate(body)
    _plot_mount(mount, out / "camera_mount.png")
    parts.append('<h2>Camera mount (C) with uncertainty</h2><img class="plot" src="camera_mount.png" alt="mount">')
    if mount.get("status") == "supported":
        rr = mount.get("response_rotation") or {}
        rows = [["centre in flange frame (mm)", H.esc(H.fmt_vec([x * 1e3 for x in mount["p_ee_cam_m"]], 4))],
                ["optical axis (flange)", H.esc(H.fmt_vec(mount["optical_axis_ee"], 4))],
                ["1-sigma position / rotation", H.esc(f"{mount['sigma_p_m'] * 1e3:.2g} mm / "
                                                      f"{math.degrees(mount['sigma_rot_rad']):.2g} deg "
                                                      f"({mount['sigma_source']})")],
                ["rotation implied by R", H.esc(
                    f"{rr.get('angle_to_C_deg', float('nan')):.3g} deg from C's; Monte-Carlo spread median "
                    f"{rr.get('mc_angle_median_deg', float('nan')):.3g} deg, 95 % "
                    f"{rr.get('mc_angle_p95_deg', float('nan')):.3g} deg ({rr.get('mc_samples', 0)} samples of "
                    "cov_abc)") if rr.get("status") == "supported" else H.esc(rr.get("reason", "-"))]]
        parts.append(H.table(["", ""], rows, tid="mount-table"))
    else:
        parts.append(f'<p class="note">{H.esc(mount.get("reason"))}</p>')
    att = attachments_of_last_episode(view, body_id)
    parts.append("<h2>Attachments of the last episode</h2>")
    if att["episode_id"] is None:
        parts.append(f'<p class="note" id="attachments">{H.esc(att["reason"])}.</p>')
    else:
        rows = [[ev(m.record_id), H.esc(m.content.get("tool")), H.esc(m.content.get("functional_part")),
                 H.esc(H.fmt_vec(m.content.get("r_flange_tip_m"), 4)), H.esc(H.fmt_vec(m.content.get("envelope_m"), 3)),
                 H.esc(m.content.get("method"))] for m in att["measurements"] if isinstance(m.content, dict)]
        parts.append(f"<p>episode <code>{H.esc(att['episode_id'])}</code></p>")
        parts.append(H.table(["measurement", "tool", "part", "r flange-tip (m)", "envelope (m)", "method"], rows,
                             tid="attachments") if rows else
                     '<p class="note" id="attachments">no attachment measured in this episode.</p>')
        if att["attachments"]:
            parts.append("<p>In M at its last checkpoint "
                         + (ev(att["checkpoint_id"]) if att["checkpoint_id"] else "") + ":</p>"
                         + H.table(["attachment", "status", "tool", "part", "r_tip_ee (m)", "envelope (m)"],
                                   [[H.esc(a.get("attachment_id")), H.esc(a.get("status")), H.esc(a.get("tool")),
                                     H.esc(a.get("functional_part")), H.esc(H.fmt_vec(a.get("r_tip_ee"), 4)),
                                     H.esc(H.fmt_vec(a.get("envelope"), 3))] for a in att["attachments"]]))
    parts.append("<h2>Component data</h2>")
    for name in ("C", "G", "R", "D", "V"):
        parts.append(H.json_details(_data_summary(getattr(body, name).data), f"{name} data "
                                    f"({getattr(body, name).version})", 30000))
    banner = None
    if not view.verify.ok:
        banner = (f"This store FAILED verification: {H.esc(view.verify.message)} (check it with "
                  f"<code>knowbody evidence verify {H.esc(view.root)}</code>).")
    nav = {"run report": link_base + "index.html"} if link_base is not None else {}
    (out / "index.html").write_text(H.page(f"body {body_id}", "\n".join(parts), nav=nav, banner=banner))
    (out / "body.json").write_text(json.dumps({
        "body_id": body_id, "config_id": body.config_id, "component_versions": body.component_versions,
        "provenance": {k: v.to_json() for k, v in body.provenance.items()}, "response": resp,
        "fingertip": tip, "mount": mount, "attachments_episode": att["episode_id"],
        "figures": ["response.png", "fingertip.png", "camera_mount.png"], "verified": view.verify.ok},
        indent=1, default=str))
    return out / "index.html"


def write_body_report(store_dir: str | Path, body_id: str | None = None, out: str | Path | None = None) -> Path:
    """The body page of ``body_id`` (default: the published head) of the
    store at ``store_dir``; returns its ``index.html``."""
    with open_view(store_dir) as view:
        if view.registry is None:
            raise ReportError(view.registry_problem)
        if body_id is None:
            h = view.registry.head()
            if h is None:
                raise ReportError(f"no body is published in {store_dir} (run `knowbody body init --store DIR` "
                                  "or `knowbody run`), or pass a BODY_ID")
            body_id = h[0]
        target = Path(out) if out is not None else Path("out/body") / body_id
        return render_body(view, body_id, target, link_base=None)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="knowbody body show",
        description="Write the body B = (C, G, R, D, V) of a store as a page and PNGs: each component with its "
                    "provenance and version, the response's excited subspace and holdout errors, the fingertip "
                    "envelope vs opening, the camera mount estimate with its uncertainty, and the attachments "
                    "of the last episode that pinned it.")
    p.add_argument("store", type=Path, metavar="STORE", help="store directory (holds STORE.json), e.g. OUT/store")
    p.add_argument("body_id", nargs="?", default=None, metavar="BODY_ID",
                   help="body id (body_...); default: the published head")
    p.add_argument("--out", type=Path, default=None, help="folder for the page and PNGs (default out/body/BODY_ID)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    store = args.store
    if not (store / "STORE.json").is_file() and (store / "store" / "STORE.json").is_file():
        store = store / "store"  # a run directory: its store
    try:
        idx = write_body_report(store, args.body_id, args.out)
    except ReportError as e:
        print(f"knowbody body show: error: {e}", file=sys.stderr)
        return 2
    print(f"body page: {idx}")
    for f in ("response.png", "fingertip.png", "camera_mount.png"):
        print(f"  {idx.parent / f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
