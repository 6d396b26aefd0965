"""Revision study (issue 5): a tiny run of the full protocol on push episodes.

The episodes use the study's own generator, JAX IK setpoints and control
schedule, with the C MuJoCo backend: the MJX backend's first trace + compile
(~40-70 s on this CPU) does not fit a test budget, so MJX runs only in the
study (which cross-checks it against C MuJoCo on the same setpoints).
"""

import json

import knowbody_jax  # noqa: F401

import numpy as np
import pytest

from knowbody_jax.studies import revision_study as rs

N_EPISODES = 96  # 24 discovery, 18 validation, 18 revalidation, 36 fresh


@pytest.fixture(scope="module")
def setup():
    sim, r_true = rs.build("mujoco", chunk=16)
    simulate = rs.block_simulator(sim, seed=0)
    blocks = {}

    def memo(label, n):  # the same physical episodes for every body / protocol variant
        if label not in blocks:
            blocks[label] = simulate(label, n)
        assert blocks[label].y.shape == (n,)
        return blocks[label]

    return memo, r_true


def _cfg(bias_mm):
    # the study's default validation plan (same static configs as main below: no recompiles)
    return rs.StudyConfig.from_total(N_EPISODES, bias=(0.0, 0.0, bias_mm * 1e-3))


@pytest.fixture(scope="module")
def biased(setup):
    memo, r_true = setup
    return rs.run_protocol(memo, r_true, _cfg(12.0))


def test_episodes_push_only_on_contact(setup):
    memo, _ = setup
    b = memo("discovery", _cfg(12.0).n_disc)
    h, disp, y = np.asarray(b.h_true), np.asarray(b.disp), np.asarray(b.y)
    assert np.all(np.asarray(b.valid))
    assert h.min() < -0.005 and h.max() > 0.005  # both contact and no-contact episodes
    assert np.all(disp[h > 0.002] < 0.001)  # no contact: the box stays put
    pushed = h < -0.004
    assert np.all(disp[pushed] > 0.5 * -h[pushed])  # penetration commanded -> the box translates
    np.testing.assert_array_equal(y, disp < rs.PushConfig().disp_threshold)


def test_revalidated_refit_beats_naive_reuse_under_large_bias(biased):
    fig = biased
    assert fig["validation"]["passed"] and fig["rule_old"]["state"] == "ELIGIBLE"
    c = fig["correction"]
    assert c["rule_marked_dependent"] and c["r_new_covers_truth"]
    assert c["gap_revision_max_dev"] < 1e-9  # recomputed gaps moved by -n^T R delta_r exactly
    # the refit threshold moves with the features (midpoint thresholds: a few mm resolution)
    assert abs((fig["threshold_new"] - fig["threshold_old"]) - c["mean_delta_h"]) < 0.004
    assert c["mean_delta_h"] > 0.009
    assert fig["frac_branch_changed"] > 0.05
    assert fig["refit_published"]
    assert fig["brier_revalidated"] < fig["brier_naive_reuse"]
    assert fig["brier_difference_ci"][0] > 0.0  # paired group-bootstrap interval excludes 0
    lo, hi = fig["brier_naive_reuse_ci"]
    assert lo <= fig["brier_naive_reuse"] <= hi


def test_refit_withheld_until_new_block_passes(biased, setup):
    w = biased["withheld"]
    assert w["after_revise"] == "WITHHELD"
    assert w["old_block_reason"] == "STALE_BLOCK" and w["after_old_block"] == "WITHHELD"
    assert w["pending_block_reason"] == "INCOMPLETE_BLOCK" and w["after_pending_block"] == "WITHHELD"
    assert biased["withheld_before_new_block"]
    assert dict(biased["states"])["revalidated"] == "ELIGIBLE"
    # a new block whose outcomes contradict the refit: it stays withheld and is not used
    memo, r_true = setup

    def contradicting(label, n):
        b = memo(label, n)
        return b._replace(y=~b.y) if label == "revalidation" else b

    fig = rs.run_protocol(contradicting, r_true, _cfg(12.0))
    assert fig["revalidation"]["reason"] != "OK"
    assert fig["rule_refit"]["state"] == "WITHHELD" and not fig["refit_published"]
    p = fig["arrays"]["p_reval"]
    assert np.all(p == p[0])  # base rate only: no rule for this context
    assert fig["brier_revalidated"] > biased["brier_revalidated"]


def test_no_bias_control_keeps_rule_and_scores(setup):
    memo, r_true = setup
    fig = rs.run_protocol(memo, r_true, _cfg(0.0))
    assert abs(fig["correction"]["mean_delta_h"]) < 0.0015  # pooled correction = measurement noise only
    assert abs(fig["threshold_new"] - fig["threshold_old"]) < 0.004
    assert fig["frac_branch_flipped"] <= 0.1
    assert abs(fig["brier_naive_reuse"] - fig["brier_revalidated"]) < 0.03


def test_main_writes_json_and_png(tmp_path):
    out = tmp_path / "out"
    path = tmp_path / "fig.json"
    rc = rs.main(["--backend", "mujoco", "--n-episodes", str(N_EPISODES), "--chunk", "16", "--json", str(path),
                  "--out", str(out), "--cache-dir", ""])
    assert rc == 0
    fig = json.loads(path.read_text())
    for k in ("brier_naive_reuse", "brier_revalidated", "brier_naive_reuse_ci", "brier_revalidated_ci",
              "n_episodes", "threshold_old", "threshold_new", "device", "frac_branch_changed"):
        assert k in fig, k
    assert fig["n_episodes"] == N_EPISODES and fig["backend"] == "mujoco"
    assert fig["brier_revalidated"] < fig["brier_naive_reuse"]
    assert (out / "revision_study.png").stat().st_size > 10_000
