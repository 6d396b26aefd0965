"""``knowbody run`` wiring: the HTML report at the end (``--no-report``),
B0 from the cache (``--no-b0-cache``, ``--b0-cache-dir``), the start-up
warm-up (``--warmup``) and the per-round harness overhead in the summary.

In-process runs of one task (push_apple) and one scripted planner. The B0
cache runs replace ``body.init.initialize_body`` by a stand-in that
publishes the declared body and checks that it was called as the run calls
the real one (the sampled robot's model and encoder offsets), so the cache
is exercised without the minute-long recording.
"""

from __future__ import annotations

import json
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

#: minutes of spawned workers / full warm-up / large solves: run with `pytest -m slow` (not in the default test command)
pytestmark = pytest.mark.slow

from knowbody_jax import run as R
from knowbody_jax.body import init as body_init
from knowbody_jax.body.init import declared_body
from knowbody_jax.body.init import InitResult
from knowbody_jax.sim.hardware import sample_hardware
from knowbody_jax.store import Knowledge, verify_store

BASE = ["--tasks", "push_apple", "--planners", "knowbody", "--quiet"]


class _Cells(HTMLParser):
    """(planner, task) -> (successes, attempts) of the report's summary table."""

    def __init__(self):
        super().__init__()
        self.rows: list[list[dict]] = []
        self._in, self._cell = False, None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table" and a.get("id") == "summary-table":
            self._in = True
        elif self._in and tag == "tr":
            self.rows.append([])
        elif self._in and tag == "td":
            self._cell = a | {"text": ""}
            self.rows[-1].append(self._cell)

    def handle_endtag(self, tag):
        if tag == "td":
            self._cell = None
        elif tag == "table":
            self._in = False

    def handle_data(self, data):
        if self._cell is not None:
            self._cell["text"] += data

    def cells(self) -> dict:
        out = {}
        for row in self.rows:
            cols = {c.get("data-col"): c for c in row}
            if "successes" in cols and cols["task"]["text"].strip() != "all":
                out[(cols["planner"]["text"].strip(), cols["task"]["text"].strip())] = (
                    int(cols["successes"]["data-successes"]), int(cols["successes"]["data-attempts"]))
        return out


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory) -> Path:
    """``knowbody run --quick --warmup on`` (report on, the default)."""
    out = tmp_path_factory.mktemp("wiring") / "quick"
    assert R.main(["--quick", *BASE, "--warmup", "on", "--out", str(out)]) == 0
    return out


def test_report_written_and_matches_summary(quick_run):
    idx = quick_run / "report" / "index.html"
    assert idx.is_file()
    summary = json.loads((quick_run / "summary.json").read_text())
    p = _Cells()
    p.feed(idx.read_text())
    want = {(pl, t): (d["successes"], d["attempts"]) for pl, per in summary["summary"].items() for t, d in per.items()}
    assert want == {("knowbody", "push_apple"): (want[("knowbody", "push_apple")])}
    assert p.cells() == want
    assert json.loads((quick_run / "report" / "REPORT.json").read_text())["verified"] is True


def test_warmup_on_records_startup_and_episodes_compile_nothing(quick_run):
    s = json.loads((quick_run / "summary.json").read_text())
    st = s["startup"]
    assert st["warmup"] == "on" and st["startup_s"] > 0 and st["to_first_episode_s"] >= st["startup_s"]
    warmed = st["compiled"] + st["already_compiled"]
    assert "motion_feasibility[W=64]" in warmed and "certify_motion[W=1]" in warmed
    eps = s["harness_overhead"]["episodes"]
    assert [e["episode_id"] for e in eps] == ["push_apple.knowbody.t00"]
    assert all(e["compile_events"]["lowerings"] == 0 and e["compile_events"]["backend_compiles"] == 0 for e in eps)


def test_summary_has_per_round_overhead(quick_run):
    ov = json.loads((quick_run / "summary.json").read_text())["harness_overhead"]
    (e,) = ov["episodes"]
    assert e["rounds"] >= 1 and e["robot_calls"] > 0 and 0 < e["robot_s"] < e["wall_s"]
    assert e["harness_s"] == pytest.approx(e["wall_s"] - e["robot_s"])
    assert ov["harness_per_round_ms"] == pytest.approx(1e3 * e["harness_s"] / e["rounds"])
    assert ov["rounds"] == e["rounds"]


def test_warmup_auto_is_off_for_the_scripted_planner():
    args = R.build_parser().parse_args([])
    assert args.warmup == "auto" and not R.warmup_on(args)
    args.planner = "openai"
    assert R.warmup_on(args)
    args.warmup = "off"
    assert not R.warmup_on(args)


class _StandInInit:
    """``initialize_body`` stand-in: publishes the declared body; records how it was called."""

    def __init__(self):
        self.calls: list[dict] = []
        self.body = declared_body()

    def __call__(self, store, config, *, model=None, joint_offsets=None, **kw):
        self.calls.append({"model": model, "joint_offsets": joint_offsets, "config": config})
        bid = store.registry.publish(self.body, Knowledge(), note="stand-in B0")
        return InitResult(bid, store.registry.head()[1], self.body, self.body.provenance, {"n": 0},
                          {}, {}, (), ())


def test_b0_cache_reused_by_a_second_run(tmp_path, monkeypatch, quick_run):
    init = _StandInInit()
    monkeypatch.setattr(body_init, "initialize_body", init)
    cache = tmp_path / "b0cache"
    common = [*BASE, "--trials", "1", "--body", "b0", "--deviation", "typical", "--hardware-seed", "3",
              "--warmup", "off", "--no-report", "--b0-cache-dir", str(cache)]
    outs = [tmp_path / "first", tmp_path / "second"]
    for out in outs:
        assert R.main([*common, "--out", str(out)]) == 0
    assert len(init.calls) == 1  # recorded once, reused by the second run
    hw = sample_hardware("typical", 3)
    call = init.calls[0]
    assert call["model"] is not None and call["config"] == body_init.InitConfig()
    np.testing.assert_array_equal(np.asarray(call["joint_offsets"]), np.asarray(hw.joint_offsets_rad))
    first, second = (json.loads((o / "summary.json").read_text()) for o in outs)
    assert first["b0_cache"]["hit"] is False and second["b0_cache"]["hit"] is True
    assert first["b0_cache"]["key"] == second["b0_cache"]["key"] and second["b0_cache"]["seconds"] > 0
    assert first["b0_cache"]["body_id"] == second["b0_cache"]["body_id"] == second["episodes"][0]["body_id"]
    rep = verify_store(outs[1] / "store", "full", expected_head=second["evidence_head"],
                       expected_registry_head=second["registry_head"])
    assert rep.ok, rep.message
    assert not any((o / "report").exists() for o in outs)  # --no-report
    # --no-b0-cache: recorded afresh, the cache neither read nor written
    assert R.main([*common, "--no-b0-cache", "--out", str(tmp_path / "third")]) == 0
    third = json.loads((tmp_path / "third" / "summary.json").read_text())
    assert len(init.calls) == 2 and third["b0_cache"]["used"] is False and third["b0_cache"]["hit"] is False


def test_b0_key_is_the_physical_robot():
    """Level-none samples (the datasheet robot, any seed) share one B0; a deviating sample does not."""
    from knowbody_jax.body.cache import b0_key

    cfg = body_init.InitConfig()
    none0, none1 = (b0_key(R.b0_hardware_key(sample_hardware("none", k)), cfg) for k in (0, 1))
    assert none0 == none1 != b0_key(R.b0_hardware_key(sample_hardware("typical", 0)), cfg)
    assert b0_key(R.b0_hardware_key(sample_hardware("typical", 0)), cfg) != b0_key(
        R.b0_hardware_key(sample_hardware("typical", 1)), cfg)
