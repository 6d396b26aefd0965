"""The numbered examples under experiments/examples/ run as a user runs them
(a subprocess, default flags) and show what their docstrings claim."""

import json
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "experiments" / "examples"


def _run(name: str, tmp_path, *args) -> dict:
    out = tmp_path / f"{name}.json"
    proc = subprocess.run([sys.executable, str(EXAMPLES / name), "--json", str(out), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text())


def test_examples_are_short_and_numbered():
    files = sorted(p.name for p in EXAMPLES.glob("*.py"))
    assert files[:3] == ["01_fit_response.py", "02_check_path.py", "03_run_episode.py"][: len(files[:3])]
    for p in EXAMPLES.glob("*.py"):
        assert len(p.read_text().splitlines()) < 80, p.name


def test_example_01_direction_moves_content_as_asked(tmp_path):
    f = _run("01_fit_response.py", tmp_path)
    assert f["status"] == 0  # supported
    # the true image flow of the answered flange direction points image-right,
    # within a few times the stated 1-sigma uncertainty
    assert f["flow_angle_deg"] < max(3 * f["uncertainty_deg"], 1.0)
    assert f["abc_err"] < 0.1


def test_example_02_certifies_the_good_path_and_rejects_the_table(tmp_path):
    f = _run("02_check_path.py", tmp_path)
    good, bad = f["paths"]
    assert good["path_feasible"] and good["stage"] == "none"
    assert not bad["path_feasible"] and bad["stage"] == "scene contact"


@pytest.mark.slow  # a whole episode in a subprocess (tests/test_harness_loop.py covers episodes in the default set)
def test_example_03_runs_one_episode_and_records_it(tmp_path):
    f = _run("03_run_episode.py", tmp_path)
    assert f["success"] is True and f["verifier_success"] is True and f["chain_intact"] is True
    recs = f["records"]
    # one observation, perception, decision and progress record per round; a judgement apart from the reviews
    assert recs["observation"] == recs["perception"] == recs["decision"] == recs["progress"] == f["rounds"]
    assert recs["judgement"] == 1 and recs["verification"] >= 1 and recs["execution"] >= 1
