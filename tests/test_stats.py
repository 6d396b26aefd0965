"""``knowbody_jax.stats.wilson_interval``: the one Wilson interval the
study, the run report and the calibration sweep print."""

import math

import pytest

from knowbody_jax.report import run_report
from knowbody_jax.stats import wilson_interval
from knowbody_jax.studies import ablation, calibration_sweep


def test_wilson_values_edges_and_bad_input():
    # 17 of 20 at 95 % (z = 1.959964), worked by hand: centre 0.793609, half-width 0.154027
    lo, hi = wilson_interval(17, 20)
    assert lo == pytest.approx(0.63958, abs=1e-5) and hi == pytest.approx(0.94763, abs=1e-5)
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == 1.0
    assert wilson_interval(0, 0) is None
    a, b = wilson_interval(17, 20, conf=0.99), wilson_interval(17, 20, conf=0.90)
    assert a[0] < lo < b[0] and b[1] < hi < a[1]  # wider at 99 %, narrower at 90 %
    for bad in ((21, 20), (-1, 20)):
        with pytest.raises(ValueError, match="0 <= k <= n"):
            wilson_interval(*bad)
    with pytest.raises(ValueError, match="conf"):
        wilson_interval(1, 2, conf=1.0)


def test_every_caller_prints_the_same_interval():
    for k, n in ((0, 1), (1, 1), (3, 8), (19, 20)):
        w = wilson_interval(k, n)
        assert run_report.wilson_interval(k, n) == w == ablation.wilson_interval(k, n)
        assert calibration_sweep.wilson(k, n) == w
    assert all(math.isnan(x) for x in calibration_sweep.wilson(0, 0))
