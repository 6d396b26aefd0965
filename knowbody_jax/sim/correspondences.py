"""Image correspondences on rendered pixels: corners + pyramidal Lucas-Kanade.

Paper: eq:method_projection needs normalized correspondences ``xi, xi'`` of
static scene points and the after-motion optical depth ``Z'`` (appendix
"Body Estimation": "image coordinates are normalized by image width and
height").

Pipeline (``track``), all on real rendered pixels with OpenCV:

1. Shi-Tomasi corners (``cv2.goodFeaturesToTrack``) in the *before* grey
   image, strongest first, at most ``max_corners``; pixels whose before-depth
   is below ``min_depth_m`` (the gripper, the held object, the camera's own
   mount: they move with the camera and are not static scene points), a
   ``near_margin_px`` band around them (their silhouette edges move with the
   camera too), depth discontinuities (occlusion boundaries: corners there
   are T-junctions of two surfaces, not scene points) and pixels within
   ``border_px`` of the edge are masked out before detection.
2. Pyramidal LK forward (before -> after), then backward (after -> before)
   from the forward result; a track is kept when both passes succeed, the
   forward-backward distance is at most ``fb_max_px`` and the after point
   lies ``border_px`` inside the image.
3. ``Z'`` is the after depth at the nearest pixel of the tracked point; it is
   rejected (track invalid) when it is not finite, outside
   [``min_depth_m``, ``max_depth_m``], or when the 3 x 3 neighbourhood spans
   more than ``depth_edge_rel * Z'`` (a depth discontinuity: the sample could
   belong to either surface).
4. Normalization, the convention of ``knowbody_jax.estimators.response``:
   ``u = px / W``, ``v = py / H`` with the continuous pixel coordinate whose
   pixel centres sit at index + 0.5 (the renderer's and
   ``sim.render.project``'s convention). OpenCV puts pixel centres at integer
   coordinates, so ``px = x_cv + 0.5``. (The offset cancels in displacements
   and only enters J_B(xi) through ``u c``.)
5. Padding: the first ``n_max`` kept tracks (strongest corners first), then
   zeros with ``valid = False``; the arrays always have shape (n_max, ...).

Plain numpy + OpenCV; no jax. ``Correspondences`` arrays are float64.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["TrackConfig", "Correspondences", "track", "to_gray", "normalize_px", "denormalize"]


@dataclasses.dataclass(frozen=True)
class TrackConfig:
    """Settings of ``track`` (hashable).

    n_max: padded correspondence count N of the output.
    max_corners / quality_level / min_distance_px / block_size: Shi-Tomasi.
    win_size / max_level / lk_iters / lk_eps: pyramidal LK.
    fb_max_px: forward-backward consistency bound (px).
    min_depth_m / max_depth_m: admissible depths (before: detection mask;
      after: Z').
    depth_edge_rel: max (max - min) / Z' over the 3 x 3 depth neighbourhood.
    border_px: margin kept free at the image edge.
    near_margin_px: the near-depth mask is grown by this many pixels, so no
      corner sits on the silhouette of the gripper (its edge moves with the
      camera even though the pixel behind it is the static scene).
    edge_rel / edge_margin_px: depth discontinuities (|4-neighbour Laplacian
      of the before depth| > edge_rel * Z) and a band of edge_margin_px
      around them are masked: a corner on an occlusion boundary (a
      T-junction of two surfaces) is not a static scene point.
    """

    n_max: int = 128
    max_corners: int = 300
    quality_level: float = 0.01
    min_distance_px: float = 6.0
    block_size: int = 5
    win_size: int = 21
    max_level: int = 3
    lk_iters: int = 30
    lk_eps: float = 0.01
    fb_max_px: float = 0.5
    min_depth_m: float = 0.12
    max_depth_m: float = 10.0
    depth_edge_rel: float = 0.02
    border_px: int = 4
    near_margin_px: int = 6
    edge_rel: float = 0.01
    edge_margin_px: int = 4

    def __post_init__(self):
        if self.n_max < 1 or self.max_corners < 1:
            raise ValueError("n_max and max_corners must be >= 1")
        if not (self.fb_max_px > 0 and self.min_depth_m >= 0 and self.max_depth_m > self.min_depth_m):
            raise ValueError("need fb_max_px > 0 and 0 <= min_depth_m < max_depth_m")


@dataclasses.dataclass(frozen=True)
class Correspondences:
    """Padded correspondences of one before/after image pair (N = n_max).

    xi, xi_next: (N, 2) image-normalized (u, v) before / after.
    px, px_next: (N, 2) continuous pixel coordinates (centres at index + 0.5).
    depth_next: (N,) after optical depth Z' (m); depth: (N,) before depth.
    valid: (N,) bool; fb_error_px: (N,) forward-backward distance.
    n_detected, n_tracked: corners detected, tracks kept (before padding).
    image_size: (W, H) px.
    """

    xi: np.ndarray
    xi_next: np.ndarray
    depth_next: np.ndarray
    depth: np.ndarray
    px: np.ndarray
    px_next: np.ndarray
    valid: np.ndarray
    fb_error_px: np.ndarray
    n_detected: int
    n_tracked: int
    image_size: tuple[int, int]

    def to_json(self) -> dict:
        """Summary plus the kept tracks (compact, for an evidence record)."""
        k = self.valid
        return {"n_detected": self.n_detected, "n_tracked": self.n_tracked,
                "n_valid": int(np.sum(k)), "image_size": list(self.image_size),
                "xi": self.xi[k], "xi_next": self.xi_next[k], "depth_next": self.depth_next[k],
                "fb_error_px": self.fb_error_px[k]}


def to_gray(img: np.ndarray) -> np.ndarray:
    """(H, W) uint8 grey image from (H, W) / (H, W, 3) RGB uint8."""
    import cv2

    a = np.asarray(img)
    if a.ndim == 2:
        return np.ascontiguousarray(a.astype(np.uint8))
    if a.ndim == 3 and a.shape[2] in (3, 4):
        code = cv2.COLOR_RGB2GRAY if a.shape[2] == 3 else cv2.COLOR_RGBA2GRAY
        return cv2.cvtColor(np.ascontiguousarray(a.astype(np.uint8)), code)
    raise ValueError(f"image must be (H, W) or (H, W, 3|4), got {a.shape}")


def normalize_px(px: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Continuous pixel coordinates (..., 2) -> normalized (u, v) = (px/W, py/H)."""
    W, H = image_size
    return np.asarray(px, float) / np.array([W, H], float)


def denormalize(xi: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Normalized (u, v) (..., 2) -> continuous pixel coordinates."""
    W, H = image_size
    return np.asarray(xi, float) * np.array([W, H], float)


def _depth_at(depth: np.ndarray, pts_cv: np.ndarray, cfg: TrackConfig) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-pixel depth and a usability flag for OpenCV points (n, 2)."""
    H, W = depth.shape
    n = pts_cv.shape[0]
    z = np.full(n, np.nan)
    ok = np.zeros(n, bool)
    if n == 0:
        return z, ok
    c = np.rint(pts_cv[:, 0]).astype(int)
    r = np.rint(pts_cv[:, 1]).astype(int)
    inside = (c >= 1) & (c < W - 1) & (r >= 1) & (r < H - 1)
    ci, ri = np.clip(c, 1, W - 2), np.clip(r, 1, H - 2)
    z = depth[ri, ci].astype(float)
    nb = np.stack([depth[ri + dr, ci + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1)], 1).astype(float)
    with np.errstate(invalid="ignore"):
        span = np.max(nb, 1) - np.min(nb, 1)
        ok = (inside & np.isfinite(z) & np.all(np.isfinite(nb), 1) & (z >= cfg.min_depth_m)
              & (z <= cfg.max_depth_m) & (span <= cfg.depth_edge_rel * z))
    return np.where(ok, z, np.nan), ok


def track(rgb: np.ndarray, rgb_next: np.ndarray, depth_next: np.ndarray, depth: np.ndarray | None = None,
          config: TrackConfig = TrackConfig(), points_px: np.ndarray | None = None) -> Correspondences:
    """Track corners from ``rgb`` to ``rgb_next``; sample Z' from ``depth_next``.

    rgb, rgb_next: (H, W, 3) uint8 RGB (or (H, W) grey); depth_next, depth:
    (H, W) metric optical depth (m). ``depth`` (before) masks near pixels out
    of detection (None: no mask). ``points_px`` (n, 2): track these
    continuous pixel points instead of detecting corners (e.g. a landmark).
    Never raises for degenerate images: no corners gives zero valid tracks.
    """
    import cv2

    g0, g1 = to_gray(rgb), to_gray(rgb_next)
    if g0.shape != g1.shape:
        raise ValueError(f"before/after images differ in size: {g0.shape} vs {g1.shape}")
    H, W = g0.shape
    dn = np.asarray(depth_next, np.float32)
    if dn.shape != (H, W):
        raise ValueError(f"depth_next must be {(H, W)}, got {dn.shape}")
    cfg = config
    b = cfg.border_px
    if points_px is None:
        mask = np.zeros((H, W), np.uint8)
        mask[b:H - b, b:W - b] = 255
        if depth is not None:
            d0 = np.asarray(depth, np.float32)
            if d0.shape != (H, W):
                raise ValueError(f"depth must be {(H, W)}, got {d0.shape}")
            with np.errstate(invalid="ignore"):
                near = ~(np.isfinite(d0) & (d0 >= cfg.min_depth_m) & (d0 <= cfg.max_depth_m))
            k = 2 * cfg.near_margin_px + 1
            near = cv2.dilate(near.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
            mask[near] = 0
            d0f = np.where(np.isfinite(d0), d0, 0.0).astype(np.float32)
            lap = np.abs(cv2.Laplacian(d0f, cv2.CV_32F, ksize=1))
            edge = (lap > cfg.edge_rel * np.maximum(d0f, 1e-6)).astype(np.uint8)
            k = 2 * cfg.edge_margin_px + 1
            mask[cv2.dilate(edge, np.ones((k, k), np.uint8)) > 0] = 0
        pts = cv2.goodFeaturesToTrack(g0, maxCorners=cfg.max_corners, qualityLevel=cfg.quality_level,
                                      minDistance=cfg.min_distance_px, mask=mask, blockSize=cfg.block_size)
        p0 = np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2).astype(np.float32)
    else:
        p0 = (np.asarray(points_px, np.float64).reshape(-1, 2) - 0.5).astype(np.float32)
    n_det = int(p0.shape[0])
    N = cfg.n_max
    out = dict(xi=np.zeros((N, 2)), xi_next=np.zeros((N, 2)), depth_next=np.zeros(N), depth=np.zeros(N),
               px=np.zeros((N, 2)), px_next=np.zeros((N, 2)), valid=np.zeros(N, bool),
               fb_error_px=np.full(N, np.nan))
    if n_det == 0:
        return Correspondences(**out, n_detected=0, n_tracked=0, image_size=(W, H))
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, cfg.lk_iters, cfg.lk_eps)
    lk = dict(winSize=(cfg.win_size, cfg.win_size), maxLevel=cfg.max_level, criteria=crit)
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0.reshape(-1, 1, 2), None, **lk)
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(g1, g0, p1, None, **lk)
    p1 = p1.reshape(-1, 2).astype(float)
    p0f = p0.astype(float)
    fb = np.linalg.norm(p0b.reshape(-1, 2).astype(float) - p0f, axis=1)
    inside = ((p1[:, 0] >= b) & (p1[:, 0] <= W - 1 - b) & (p1[:, 1] >= b) & (p1[:, 1] <= H - 1 - b))
    keep = (st1.reshape(-1) == 1) & (st2.reshape(-1) == 1) & np.isfinite(fb) & (fb <= cfg.fb_max_px) & inside
    z1, zok = _depth_at(dn, p1, cfg)
    keep &= zok
    if depth is not None:
        z0, _ = _depth_at(np.asarray(depth, np.float32), p0f, cfg)
    else:
        z0 = np.full(n_det, np.nan)
    idx = np.flatnonzero(keep)[:N]
    k = idx.size
    px0, px1 = p0f[idx] + 0.5, p1[idx] + 0.5
    out["px"][:k], out["px_next"][:k] = px0, px1
    out["xi"][:k], out["xi_next"][:k] = normalize_px(px0, (W, H)), normalize_px(px1, (W, H))
    out["depth_next"][:k], out["depth"][:k] = z1[idx], np.nan_to_num(z0[idx], nan=0.0)
    out["valid"][:k] = True
    out["fb_error_px"][:k] = fb[idx]
    return Correspondences(**out, n_detected=n_det, n_tracked=int(np.sum(keep)), image_size=(W, H))
