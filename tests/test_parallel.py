"""Episodes in parallel (``knowbody_jax.parallel``): sharded ``knowbody run``
(1 vs 2 workers, Ray), the per-endpoint limit across processes, and 429
backoff against the local fake OpenAI-compatible server."""

import argparse
import json
import os
import time
from pathlib import Path

import pytest

#: minutes of spawned workers / full warm-up / large solves: run with `pytest -m slow` (not in the default test command)
pytestmark = pytest.mark.slow

from knowbody_jax import parallel as P
from knowbody_jax.harness import OpenAIPlanner, RetryPolicy
from knowbody_jax.harness.testing_server import ScriptedServer, reply_content, reply_error
from knowbody_jax.studies.bench_parallel import EndpointEpisode, endpoint_episode

# a tiny scripted run: two paired units (push_apple trials 0 and 1), datasheet robot, declared body
TINY = ["--tasks", "push_apple", "--trials", "2", "--planners", "knowbody", "--body", "declared", "--deviation",
        "none", "--no-strips", "--quiet"]
KEEP = ("episode_id", "task", "planner", "trial", "seed", "success", "rounds", "reason", "body_id")


def _episodes(summary: dict) -> list[dict]:
    return [{k: r.get(k) for k in KEEP} for r in summary["episodes"]]


def _check_index(out: Path, n_shards: int) -> dict:
    from knowbody_jax.store import verify_store

    index = json.loads((out / "index.json").read_text())
    assert len(index["shards"]) == n_shards
    for sh in index["shards"]:
        shard_summary = json.loads(Path(sh["summary"]).read_text())
        assert sh["evidence_head"] == shard_summary["evidence_head"]
        rep = verify_store(sh["store"], expected_head=sh["evidence_head"],
                           expected_registry_head=sh["registry_head"])
        assert rep.ok, rep.message
    return index


@pytest.fixture(scope="module")
def single_run(tmp_path_factory):
    from knowbody_jax.run import main

    out = tmp_path_factory.mktemp("w1")
    assert main(TINY + ["--out", str(out)]) == 0
    return json.loads((out / "summary.json").read_text())


def test_shard_units_keep_paired_trials_together():
    plan = [{"task": t, "trial": k, "planner": pl} for t in ("duck_box", "push_apple") for k in range(3)
            for pl in ("knowbody", "native", "oracle")]
    shards = P.shard_units(plan, 4)
    units = [u for s in shards for u in s]
    assert len(shards) == 4 and sorted(units) == sorted({(p["task"], p["trial"]) for p in plan})
    assert len(units) == len(set(units))  # each (task, trial), with all its planners, in exactly one shard
    assert P.shard_units(plan[:3], 8) == [[("duck_box", 0)]]  # one unit: one shard, never a split pair


def test_one_and_two_workers_give_the_same_scripted_results(single_run, tmp_path):
    from knowbody_jax.run import main

    out = tmp_path / "w2"
    assert main(TINY + ["--out", str(out), "--workers", "2"]) == 0
    merged = json.loads((out / "summary.json").read_text())
    assert _episodes(merged) == _episodes(single_run)
    assert merged["summary"] == single_run["summary"]
    index = _check_index(out, 2)
    assert [sh["episode_ids"] for sh in index["shards"]] == [["push_apple.knowbody.t00"], ["push_apple.knowbody.t01"]]
    assert {sh["body_id"] for sh in index["shards"]} == {single_run["published"][0]["body_id"]}
    # a second sharded run into the same shards is refused, not merged into them
    assert main(TINY + ["--out", str(out), "--workers", "2"]) == 2


def test_sharding_refusals(tmp_path, capsys):
    from knowbody_jax.run import main

    assert main(TINY + ["--out", str(tmp_path / "a"), "--workers", "2", "--protocol", "continual"]) == 2
    assert "continual" in capsys.readouterr().err
    assert main(TINY + ["--out", str(tmp_path / "b"), "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err
    assert main(TINY + ["--out", str(tmp_path / "c"), "--max-concurrency", "2"]) == 2
    assert "--max-concurrency goes with --planner openai" in capsys.readouterr().err


def test_shards_get_one_recorded_b0_from_the_cache(tmp_path):
    from knowbody_jax.body.init import InitResult, declared_body
    from knowbody_jax.sim.hardware import sample_hardware
    from knowbody_jax.store import Knowledge, verify_store

    calls = []

    def fake_init(store, config):  # stands in for the ~1 min recording: one evidence record and a publication
        calls.append(1)
        store.evidence.append("observation", {"note": "stand-in for tau_0"})
        body = declared_body()
        bid = store.registry.publish(body, Knowledge(), note="B0 stand-in")
        return InitResult(bid, store.registry.head()[1], body, {}, {}, {}, {}, (), ())

    hw = sample_hardware("typical", 3)
    dirs = [tmp_path / "shards" / str(i) for i in range(3)]
    got = P.prepare_b0(hw, dirs, cache_dir=tmp_path / "b0cache", log=lambda s: None, init_fn=fake_init)
    assert len(calls) == 1 and [hit for _, hit in got] == [False, True, True]  # recorded once, copied twice
    assert len({bid for bid, _ in got}) == 1
    heads = {verify_store(d / "store").evidence_head for d in dirs}
    assert len(heads) == 1 and all(verify_store(d / "store").ok for d in dirs)  # the same chain in every shard
    assert P.prepare_b0(hw, dirs, cache_dir=tmp_path / "b0cache", init_fn=fake_init) == []  # existing: untouched


def test_missing_ray_says_how_to_install(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_ray(name, *a, **k):
        if name == "ray":
            raise ImportError("No module named 'ray'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(RuntimeError, match=r"pip install 'knowbody-jax\[ray\]'"):
        P.ray_module()
    args = argparse.Namespace(workers=1, ray="auto", protocol="fixed", planner="scripted", transcript=None,
                              store=None, shard=None, max_concurrency=None)
    assert "pip install 'knowbody-jax[ray]'" in P.sharding_problem(args)


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # ray.init starts its daemons (fork + exec)
def test_ray_local_cluster_runs_two_shards_and_merges_them(single_run, tmp_path):
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'knowbody-jax[ray]')")
    from knowbody_jax.run import main

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join(p for p in os.sys.path if p)}})
    try:
        out = tmp_path / "ray"
        assert main(TINY + ["--out", str(out), "--workers", "2", "--ray", "local"]) == 0
    finally:
        ray.shutdown()
    merged = json.loads((out / "summary.json").read_text())
    assert merged["throughput"]["ray"] == "local" and len(merged["episodes"]) == 2
    assert _episodes(merged) == _episodes(single_run)
    _check_index(out, 2)


# ------------------------------------------------------------ endpoint limit and 429


def test_retry_policy_jitter_is_bounded_and_honours_retry_after():
    pol = RetryPolicy(base_delay_s=0.5, factor=2.0, max_delay_s=3.0, jitter=0.5)
    ds = [pol.delay(1) for _ in range(200)]
    assert all(1.0 <= d < 1.5 for d in ds) and max(ds) - min(ds) > 0.05  # jittered, within [d, d * 1.5)
    assert all(pol.delay(5) == 3.0 for _ in range(20))  # capped
    assert pol.delay(0, retry_after=2.5) == 2.5 and pol.delay(0, retry_after=99.0) == 3.0


def _context():
    import numpy as np

    from knowbody_jax.harness import BodyPin, ImageInput, PlannerInputs, compile_context
    from test_openai_planner import BODY, BUNDLE, EVIDENCE, OBS, TASK

    rgb = np.random.default_rng(0).integers(0, 255, (24, 32, 3), dtype=np.uint8)
    img = ImageInput.from_rgb(rgb, OBS, "wrist", "2025-06-01T12:00:00Z")
    return compile_context(PlannerInputs(task=TASK, observation_id=OBS, captured_at="2025-06-01T12:00:00Z",
                                         pin=BodyPin(BODY, BUNDLE, "cfg_1", {"G": "G-aa"}), images=(img,),
                                         retrieved_evidence=[EVIDENCE["ev_seed"]]))


def test_429_waits_for_retry_after_then_succeeds_and_persistent_429_fails_bounded():
    from test_openai_planner import done, toolbox

    ctx = _context()
    script = [reply_error(429, headers={"Retry-After": "1"})] * 2 + [reply_content(done())]
    with ScriptedServer(script) as srv:  # the real client, real HTTP, real sleeps
        pl = OpenAIPlanner("scripted-model", base_url=srv.base_url, api_key="k", timeout_s=10,
                           retry=RetryPolicy(max_tries=4, base_delay_s=0.01, jitter=0.5))
        t0 = time.perf_counter()
        res = pl.decide(ctx, toolbox())
        waited = time.perf_counter() - t0
        n = len(srv.requests)
    assert res.ok and res.retries == 2 and res.http_requests == 3 and n == 3
    assert waited >= 2.0  # Retry-After: 1 s, honoured twice (the exponential part alone is 0.01-0.03 s)
    with ScriptedServer([reply_error(429, headers={"Retry-After": "0.2"})] * 10) as srv:
        pl = OpenAIPlanner("scripted-model", base_url=srv.base_url, api_key="k", timeout_s=10,
                           retry=RetryPolicy(max_tries=3, base_delay_s=0.01))
        res = pl.decide(ctx, toolbox())
        n = len(srv.requests)
    assert res.status == "failed" and res.decision is None and n == 3  # bounded: 3 tries, then the failure path
    assert "after 3 tries" in res.reason and "429" in res.reason


@pytest.mark.parametrize("limit", [1, 3])
def test_endpoint_limit_holds_across_worker_processes(limit, tmp_path):
    with ScriptedServer(default=reply_content("ok").delayed(0.25), lifetime_s=120) as srv:
        jobs = [EndpointEpisode(srv.base_url, 4, 0.0, str(tmp_path / "slots"), limit) for _ in range(3)]
        spans = P.map_jobs(endpoint_episode, jobs, workers=3)
        n, peak = len(srv.requests), srv.max_in_flight
    assert n == 12
    if limit == 1:
        assert peak == 1  # three processes, one slot: never two requests in flight
    else:
        overlap = max(s["start"] for s in spans) < min(s["end"] for s in spans)
        assert peak >= 2 or not overlap  # the limit is what held them apart, not the scheduling


def test_a_sharded_vlm_run_keeps_the_endpoint_limit_and_stops_on_an_unavailable_planner(tmp_path, capsys):
    from knowbody_jax.run import main

    # every request waits 0.5 s, then 401 (the planner is unavailable: each shard's episode ends at its first call)
    with ScriptedServer([], default=reply_error(401, "scripted 401").delayed(0.5), lifetime_s=300) as srv:
        out = tmp_path / "vlm"
        rc = main(["--planner", "openai", "--model", "scripted-model", "--base-url", srv.base_url, "--variant",
                   "knowbody", "--tasks", "duck_box", "--trials", "2", "--body", "declared", "--no-strips",
                   "--quiet", "--out", str(out), "--workers", "2", "--max-concurrency", "1", "--warmup", "off"])
        n, peak = len(srv.requests), srv.max_in_flight
    assert rc == 1 and n == 2 and peak == 1  # two shards, one slot: never both requests in flight
    merged = json.loads((out / "summary.json").read_text())
    assert merged["stopped"] and "HTTP 401" in merged["stopped"]
    assert [len(sh["episode_ids"]) for sh in _check_index(out, 2)["shards"]] == [1, 1]
