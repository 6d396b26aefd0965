"""The offline ablation (issue #15, "The study"; issue #18, "Episodes in
parallel"): ``knowbody study ablation --quick`` writes the figures' keys,
the intervals are computed from the counts (Wilson's closed form, a seeded
bootstrap), paired trials share layouts and hardware samples (read back
from the shards' stores), and 1 vs 2 worker processes give the same
per-episode results.

One module-scoped quick study (on push_apple, the quickest task; levels
none and typical, the declared body, one trial, a two-attempt continual
part) serves every test that needs a run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from knowbody_jax.studies import ablation as A

PLANNERS = ("knowbody", "native", "oracle")
TASKS = ("push_apple",)  # the quickest task (a few rounds); the quick study's default is duck_box
Z95 = 1.959963984540054  # the two-sided 95 % normal quantile


def _have_oracle() -> bool:
    from knowbody_jax.body import init

    return callable(getattr(init, "oracle_body", None))


TEST_PLANNERS = PLANNERS if _have_oracle() else ("knowbody", "native")  # oracle_body: helper b0's branch


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """``knowbody study ablation --quick`` (in-process, one worker)."""
    from knowbody_jax import cli

    d = tmp_path_factory.mktemp("ablation")
    path = d / "quick.json"
    rc = cli.main(["study", "ablation", "--quick", "--tasks", *TASKS, "--planners", *TEST_PLANNERS,
                   "--out", str(d / "out"), "--json", str(path)])
    assert rc == 0
    return json.loads(path.read_text()), d


# ----------------------------------------------------------------- statistics


@pytest.mark.parametrize("k,n", [(0, 1), (1, 1), (0, 10), (10, 10), (3, 10), (7, 20), (0, 20), (20, 20), (13, 37)])
def test_wilson_interval_is_the_closed_form(k, n):
    lo, hi = A.wilson_interval(k, n)
    p = k / n
    centre = (p + Z95**2 / (2 * n)) / (1 + Z95**2 / n)
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95**2 / (4 * n * n)) / (1 + Z95**2 / n)
    assert lo == pytest.approx(max(0.0, centre - half), abs=1e-12)
    assert hi == pytest.approx(min(1.0, centre + half), abs=1e-12)
    assert 0.0 <= lo <= p <= hi <= 1.0
    if k == 0:
        assert lo == pytest.approx(0.0, abs=1e-12) and hi > 0  # no successes still leaves room above 0
    if k == n:
        assert hi == pytest.approx(1.0, abs=1e-12) and lo < 1


def test_wilson_interval_known_values_and_refusals():
    assert A.wilson_interval(0, 10)[1] == pytest.approx(0.2775, abs=1e-4)  # the textbook 0/10 upper bound
    assert A.wilson_interval(10, 10)[0] == pytest.approx(0.7225, abs=1e-4)
    assert A.wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert A.wilson_interval(0, 0) is None  # no attempts: no interval, not a number
    with pytest.raises(ValueError):
        A.wilson_interval(3, 2)


def test_bootstrap_interval_is_seeded_and_brackets_the_mean():
    v = [3, 4, 4, 5, 9, 12]
    a = A.bootstrap_mean_interval(v, seed=1)
    assert a == A.bootstrap_mean_interval(v, seed=1)  # seeded: reproducible
    assert a != A.bootstrap_mean_interval(v, seed=2)
    assert a[0] < np.mean(v) < a[1] and min(v) <= a[0] and a[1] <= max(v)
    assert A.bootstrap_mean_interval([7, 7, 7], seed=0) == (7.0, 7.0)
    assert A.bootstrap_mean_interval([], seed=0) is None


def test_aggregate_counts_and_intervals_from_the_rows():
    rows = [{"task": "duck_box", "level": "typical", "planner": pl, "k": k, "success": ok, "rounds": r}
            for pl, outcomes in (("knowbody", [(True, 3), (True, 5), (False, 9), (True, 4)]),
                                 ("native", [(False, 4), (True, 6), (False, 4), (False, 4)]))
            for k, (ok, r) in enumerate(outcomes)]
    agg = A.aggregate(rows, tasks=("duck_box",), levels=("typical",), planners=("knowbody", "native"))
    kb = agg["results"]["duck_box"]["typical"]["knowbody"]
    assert (kb["successes"], kb["attempts"], kb["success_rate"]) == (3, 4, 0.75)
    assert kb["success_ci"] == A.wilson_interval(3, 4)
    assert kb["mean_rounds"] == 4.0 and kb["rounds_on_successes"] == [3, 5, 4]
    assert kb["rounds_ci"][0] <= 4.0 <= kb["rounds_ci"][1]
    nv = agg["results"]["duck_box"]["typical"]["native"]
    assert nv["rounds_ci"] == (6.0, 6.0) and nv["success_ci"] == A.wilson_interval(1, 4)
    d = agg["paired"]["duck_box"]["typical"]["knowbody-native"]
    assert d["difference"] == pytest.approx(0.5) and d["pairs"] == 4 and d["ci"][0] <= 0.5 <= d["ci"][1]


# ----------------------------------------------------------------- the quick study


def test_quick_study_writes_the_issue_keys(quick):
    s, _ = quick
    assert isinstance(s["device"], str) and s["device"] and s["wall_s"] > 0
    cfg = s["config"]
    assert cfg["tasks"] == list(TASKS) and cfg["levels"] == ["none", "typical"] and cfg["trials"] == 1
    for task in cfg["tasks"]:
        for level in cfg["levels"]:
            for pl in TEST_PLANNERS:
                d = s["results"][task][level][pl]
                assert {"successes", "attempts", "success_rate", "success_ci", "mean_rounds", "rounds_ci"} <= set(d)
                assert d["attempts"] == cfg["trials"]
                assert d["success_rate"] == d["successes"] / d["attempts"]
                assert d["success_ci"] == pytest.approx(list(A.wilson_interval(d["successes"], d["attempts"])))
                assert (d["mean_rounds"] is None) == (d["successes"] == 0) == (d["rounds_ci"] is None)
    # one instance per (level, k) plus the continual one; each names its hardware digest and heads
    shards = {i["shard"]: i for i in s["instances"]}
    assert set(shards) == {"none-0", "typical-0", "continual-typical-0"}
    for i in shards.values():
        assert len(i["hardware_digest"]) == 64 and len(i["evidence_head"]) == 64 and len(i["registry_head"]) == 64
    idx = json.loads(open(s["index"]).read())
    assert {x["shard"]: x["evidence_head"] for x in idx["shards"]} == {k: v["evidence_head"] for k, v in shards.items()}
    cont = s["continual"]["tasks"][TASKS[0]]
    assert len(cont["attempts"]) >= 1 and len(cont["rounds_per_success"]) == sum(a["success"] for a in cont["attempts"])
    assert all("body_id" in a and "knowledge_id" in a and "published_after" in a for a in cont["attempts"])


def test_shards_verify_against_their_summaries(quick):
    from knowbody_jax.store import verify_store

    s, _ = quick
    for i in s["instances"]:
        rep = verify_store(i["store"], expected_head=i["evidence_head"])
        assert rep.ok, (i["shard"], rep.message)


def test_paired_trials_share_layouts_and_hardware_samples(quick):
    """Read back from the stores: every planner of an instance ran on the
    sampled robot named in the manifest, on the same layout seed, and was
    shown the same scene at its start (same hardware, same layout: the first
    observation's images and joint telemetry are identical; what each
    planner perceives from them may differ, since perception uses its own
    body's wrist mount); the levels of trial k share the layout seed but not
    the robot (the first wrist image differs)."""
    from knowbody_jax.sim.hardware import sample_hardware
    from knowbody_jax.store import Store

    s, _ = quick
    seeds, first_wrist = {}, {}
    for i in s["instances"]:
        if i["protocol"] != "fixed":
            continue
        with Store.open(i["store"]) as st:
            E = st.evidence
            man = E.find(kind="run_manifest")[-1].content
            want = sample_hardware(i["level"], i["hardware_seed"]).digest()
            assert man["hardware"]["digest"] == i["hardware_digest"] == want
            summaries = {r.content["episode_id"]: r.content for r in E.find(kind="episode_summary")}
            assert {e.split(".")[1] for e in summaries} == set(TEST_PLANNERS)
            shown = {}
            for eid in summaries:
                obs = E.find(kind="observation", episode=eid)[0].to_json()
                shown[eid.split(".")[1]] = json.dumps({"images": {k: b["sha256"] for k, b in obs["blobs"].items()},
                                                       "q": obs["value"]["q"]},
                                                      sort_keys=True)
                assert len(obs["blobs"]) >= 3  # the views were recorded
            assert len(set(shown.values())) == 1, shown  # the planners met the same scene on the same robot
            first_wrist[i["level"]] = json.loads(next(iter(shown.values())))["images"]["wrist_rgb"]
        eps = [e for e in s["episodes"] if e["shard"] == i["shard"]]
        assert len({e["seed"] for e in eps}) == 1 and len(eps) == len(TEST_PLANNERS)
        seeds[i["level"]] = eps[0]["seed"]
    assert seeds["none"] == seeds["typical"]  # trial k: the same layout at every level ...
    digests = {i["level"]: i["hardware_digest"] for i in s["instances"] if i["protocol"] == "fixed"}
    assert digests["none"] != digests["typical"] and first_wrist["none"] != first_wrist["typical"]  # ... another robot


@pytest.mark.slow  # spawned workers (tests/test_parallel.py, also slow, covers the same property)
def test_one_and_two_workers_give_the_same_episodes(quick, tmp_path):
    s, _ = quick
    cfg = A.Config(quick=True, tasks=TASKS, planners=TEST_PLANNERS, workers=2, continual_attempts=0,
                   out=str(tmp_path / "w2"))
    two = A.summarize(A.run(cfg))
    keys = ("shard", "episode_id", "level", "k", "seed", "success", "rounds", "reason", "body_id", "knowledge_id")
    one_rows = sorted(tuple(e[k] for k in keys) for e in s["episodes"])
    two_rows = sorted(tuple(e[k] for k in keys) for e in two["episodes"])
    assert one_rows == two_rows
    assert two["results"] == s["results"]


def test_bad_config_is_refused_before_any_work(tmp_path, capsys):
    assert A.main(["--quick", "--workers", "0", "--out", str(tmp_path / "o")]) == 2
    assert "--workers" in capsys.readouterr().err
    assert A.main(["--quick", "--trials", "5000", "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()


def test_the_oracle_pins_its_own_body_and_the_others_pin_b0(quick):
    """In each instance the knowbody / native episodes pin the run's first
    publication; the oracle's episodes (when the oracle planner is part of
    this build) pin the oracle body published after them."""
    from knowbody_jax.store import Store

    s, _ = quick
    for i in s["instances"]:
        if i["protocol"] != "fixed":
            continue
        with Store.open(i["store"]) as st:
            pubs = st.registry.publications()
            pins = {p.episode_id.split(".")[1]: p.body_id for p in st.registry.episodes()}
        assert pins["knowbody"] == pins["native"] == pubs[0]["body_id"]
        if "oracle" in pins:
            assert pins["oracle"] == pubs[-1]["body_id"] != pubs[0]["body_id"] and len(pubs) == 2
            assert pubs[-1]["note"].startswith("oracle body") and i["hardware_digest"] in pubs[-1]["note"]


def test_run_quick_runs_on_the_datasheet_robot_unless_told_and_checks_the_hardware_seed(tmp_path, capsys):
    from knowbody_jax.run import apply_quick, build_parser, main

    for argv, want in (([], "typical"), (["--quick"], "none"), (["--quick", "--deviation", "large"], "large"),
                       (["--deviation", "none"], "none")):
        args = build_parser().parse_args(argv)
        apply_quick(args)
        assert args.deviation == want, argv
    assert main(["--hardware-seed", "-1", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "--hardware-seed" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_resume_reuses_finished_shards_and_refuses_without_it(quick):
    s, d = quick
    cfg = A.Config(quick=True, tasks=TASKS, planners=TEST_PLANNERS, out=str(d / "out"))
    with pytest.raises(ValueError, match="holds a previous run"):
        A.run(cfg)  # an earlier study's stores are neither reused nor replaced unasked
    again = A.summarize(A.run(A.Config(quick=True, tasks=TASKS, planners=TEST_PLANNERS, out=str(d / "out"),
                                       resume=True)))
    assert again["throughput"]["reused_instances"] == len(s["instances"]) and again["throughput"]["episodes"] == 0
    assert again["results"] == s["results"]
    assert [i["evidence_head"] for i in again["instances"]] == [i["evidence_head"] for i in s["instances"]]
