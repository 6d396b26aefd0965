"""The digits the writing task asks for, as stroke templates (task
knowledge, not simulator state): shared by the task scene that scores the
ink (``sim.tasks``) and the writing skill that plans the strokes
(``harness.skills.marker``). Plain NumPy."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["DIGIT_TEMPLATES", "sample_polyline", "template_points"]

# Template digits: polylines (strokes) in digit units (height 1, centred),
# x = right, y = up, as a person writes them.
DIGIT_TEMPLATES: dict[str, tuple[tuple[tuple[float, float], ...], ...]] = {
    "1": (((-0.12, 0.35), (0.0, 0.5), (0.0, -0.5)),),
    "7": (((-0.25, 0.5), (0.25, 0.5), (-0.05, -0.5)),),
    "4": (((0.1, 0.5), (-0.25, -0.15), (0.3, -0.15)), ((0.1, 0.2), (0.1, -0.5))),
    "0": (tuple((0.3 * math.sin(2 * math.pi * k / 24), 0.5 * math.cos(2 * math.pi * k / 24)) for k in range(25)),),
    "2": (((-0.25, 0.3), (-0.1, 0.47), (0.12, 0.47), (0.25, 0.3), (0.2, 0.1), (-0.25, -0.5), (0.28, -0.5)),),
    "3": (((-0.25, 0.45), (0.2, 0.45), (0.0, 0.05), (0.22, -0.1), (0.22, -0.35), (0.05, -0.5), (-0.25, -0.42)),),
}


def sample_polyline(poly, step: float) -> np.ndarray:
    """Points every <= ``step`` along the polyline ``poly`` (K, 2), ends included."""
    pts = [np.asarray(poly[0], float)]
    for a, b in zip(poly[:-1], poly[1:]):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / step)))
        pts.extend(a + (b - a) * (k / n) for k in range(1, n + 1))
    return np.array(pts)


def template_points(digit: str, height: float, centre=(0.0, 0.0), step: float = 0.002,
                    templates=DIGIT_TEMPLATES) -> list[np.ndarray]:
    """Template strokes scaled to ``height`` (m) about ``centre`` in the
    paper frame, sampled every ``step`` m: waypoints for a scripted writer."""
    out = []
    for s in templates[digit]:
        s = np.asarray(s, float) * height + np.asarray(centre, float)[None, :]
        out.append(sample_polyline(s, step))
    return out
