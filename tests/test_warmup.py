"""Start-up warm-up (``harness.warmup``, issue #18 "No compile after
start"): after ``warm_start`` the first call of every tool and gate traces,
lowers and compiles nothing (counted with jax.monitoring events by
``CompileCounter``, not timed); a shape left out of the warm-up does compile
(the counter sees it). Two feasibility buckets keep the test short; the run
warms all of ``FEASIBILITY_BUCKETS``."""

import jax
import numpy as np
import pytest

from knowbody_jax import feasibility as feas
from knowbody_jax import queries as Q
from knowbody_jax.body.init import declared_body
from knowbody_jax.harness import warmup as WU


@pytest.fixture(scope="module")
def warmed():
    # what the counts below assert does not depend on what earlier tests of this process compiled
    jax.clear_caches()
    with WU._DONE_LOCK:
        WU._DONE.clear()
    body = declared_body()
    rep = WU.warm_start(body, ("duck_box", "marker_write"), buckets=(1,), workers=2)
    return body, rep


def test_buckets_cover_every_request_size():
    assert WU.FEASIBILITY_BUCKETS == (1, 2, 4, 8, 16, 32, 64)
    for w in range(1, Q.MAX_PATH_PIECES + 1):
        assert feas.bucket_shape(1, w)[1] in WU.FEASIBILITY_BUCKETS


def test_report(warmed):
    _, rep = warmed
    assert rep["startup_s"] > 0 and rep["buckets"] == [1] and rep["tasks"] == ["duck_box", "marker_write"]
    for name in ("motion_feasibility[W=1]", "certify_motion[W=1]", "motion_feasibility[W=1,rerun]",
                 "certify_motion[W=1,rerun]", "image_direction_core", "active_part_core"):
        assert name in rep["compiled"] and rep["seconds"][name] > 0
    assert {k.split("#")[0] for k in rep["tools_first_call_ms"]} == set(WU.TOOLS)
    assert rep["compile_events"]["lowerings"] >= len(rep["compiled"])


def test_first_calls_after_warm_up_do_not_compile(warmed):
    body, _ = warmed
    with WU.scratch_context(body, episode_id="after-warmup") as (ctx, oid):
        for name, reqs in WU.tool_requests(oid, ctx.body_id, ctx.view).items():
            for r in reqs:
                with WU.CompileCounter() as c:
                    out = WU.call_tool(ctx, oid, name, r)
                assert out["status"] == "supported", (name, out["limitations"])
                assert c.total() == 0, (name, c.to_json())
        for tool in ("motion_feasibility", "certify_motion"):
            with WU.CompileCounter() as c:
                out = WU.call_tool(ctx, oid, tool, WU.feasibility_request(oid, ctx.body_id, 1))
            assert out["status"] == "supported" and out["result"]["n_pieces"] == 1
            assert c.total() == 0, (tool, c.to_json())
        # a failed path's rerun (the escalated config) is warmed too: no compile when a path fails in an episode
        fcfg = feas.FeasibilityConfig()
        v, tel = ctx.view, WU._telemetry(ctx.view)
        P, Qw = np.asarray(tel["p_t"])[None], np.array([[1.0, 0.0, 0.0, 0.0]])
        for with_path in (False, True):
            with WU.CompileCounter() as c:
                r, _ = Q.check_one_path(v, tel["q"], P, Qw, True, feas.rerun_config(fcfg), with_path=with_path)
            assert r.status == 0 and c.total() == 0, (with_path, c.to_json())
        # the baseline: a bucket the warm-up left out (2 pieces) compiles on its first call
        with WU.CompileCounter() as c:
            out = WU.call_tool(ctx, oid, "motion_feasibility", WU.feasibility_request(oid, ctx.body_id, 2))
        assert out["status"] == "supported" and out["result"]["n_pieces"] == 2
        assert c.lowerings["jit(feasibility_flat)"] == 1 and c.traces["feasibility_flat"] == 1


def test_bad_input(warmed):
    with pytest.raises(ValueError, match="not feasibility buckets"):
        WU.warm_start(warmed[0], buckets=(3,))
    with pytest.raises(TypeError, match="Store, a store.Body or a BodySnapshot"):
        WU.warm_start({"not": "a body"})


def test_second_warm_start_and_a_new_body_compile_nothing(warmed):
    body, rep = warmed
    again = WU.warm_start(body, buckets=(1,), tools=False)
    assert again["compiled"] == [] and again["already_compiled"] == rep["compiled"]
    assert again["compile_events"]["lowerings"] == 0
    # a refit body (another G envelope: another body id, the same chain) needs its caches, not new programs
    body2 = declared_body(envelope_m=0.003)
    assert body2.body_id != body.body_id
    assert WU.warm_body(body2)["body_id"] == body2.body_id
    with WU.scratch_context(body2, episode_id="refit") as (ctx, oid):
        for name, reqs in WU.tool_requests(oid, ctx.body_id, ctx.view).items():
            with WU.CompileCounter() as c:
                out = WU.call_tool(ctx, oid, name, reqs[0])
            assert out["status"] == "supported" and c.total() == 0, (name, c.to_json())


def test_bench_harness_shape_and_report():
    """``studies.bench_harness`` has the study shape, and its report reads the
    recorded figures (experiments/results; the benchmark itself is not a test)."""
    import io
    import json
    from pathlib import Path

    from rich.console import Console

    from knowbody_jax.studies import bench_harness as BH

    assert BH.config_from_args(BH.build_parser().parse_args([])) == BH.Config()
    fig = json.loads((Path(__file__).parents[1] / "experiments/results/bench_harness_cpu_quick.json").read_text())
    assert fig["first_calls_within_limit"] and fig["first_call_compiles_after_warmup"] == 0
    assert all(t["first_call_after_warmup_ms"] <= BH.LIMIT_MS for t in fig["tools"].values())
    buf = io.StringIO()
    BH.print_report(fig, Console(file=buf, width=200))
    text = buf.getvalue()
    assert "start-up (warm_start)" in text and "per-round harness overhead" in text
    assert "motion_feasibility[bucket 8]" in text
