"""Binomial success-rate intervals shared by the studies, the run summary
and the report (one implementation, so a rate's interval is the same number
wherever it is printed)."""

from __future__ import annotations

import math
from statistics import NormalDist

__all__ = ["wilson_interval"]


def wilson_interval(k: int, n: int, conf: float = 0.95) -> tuple[float, float] | None:
    """The Wilson score interval of k successes in n trials:
    ``(p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)``,
    ``p = k/n``, ``z`` the two-sided normal quantile of ``conf``; None for
    n = 0 (no attempts, no interval). The ends are exact at k = 0 and k = n
    (0 and 1, where the closed form is) and clipped to [0, 1] otherwise.
    Raises ``ValueError`` unless 0 <= k <= n and 0 < conf < 1."""
    k, n = int(k), int(n)
    if n <= 0:
        return None
    if not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if not 0.0 < conf < 1.0:
        raise ValueError(f"conf must lie in (0, 1), got {conf}")
    z = NormalDist().inv_cdf(0.5 + conf / 2)
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (0.0 if k == 0 else max(0.0, c - h), 1.0 if k == n else min(1.0, c + h))
