"""The study modules' library shape (``knowbody_jax.studies``): ``Config``,
``run(config) -> StudyResult``, ``summarize`` (JSON-ready figures),
``print_report``; and the import rules between studies, benchmarks and the
simulation package."""

import ast
import io
import json
import math
from pathlib import Path

import knowbody_jax  # noqa: F401

import pytest

from knowbody_jax.studies import calibration_sweep as SW
from knowbody_jax.studies import common as C

STUDIES_DIR = Path(__file__).resolve().parents[1] / "knowbody_jax" / "studies"
STUDY_MODULES = ("response_study", "revision_study", "calibration_sweep", "bench_response", "bench_feasibility",
                 "bench_queries", "ablation")


def _imported_modules(path: Path) -> set[str]:
    """Dotted names of every module ``path`` imports (absolute or relative to
    ``knowbody_jax.studies``), including ``from pkg import mod`` targets."""
    pkg = "knowbody_jax.studies"
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(pkg.split(".")[: len(pkg.split(".")) - node.level + 1])
                mod = f"{base}.{node.module}" if node.module else base
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
    return out


def test_import_rule_parser_sees_every_import_form(tmp_path):
    p = tmp_path / "m.py"
    p.write_text("import knowbody_jax.studies.bench_a\nfrom knowbody_jax.studies import bench_b as B\n"
                 "from .bench_c import f\nfrom knowbody_jax.studies.bench_d import g\n")
    mods = {m.rsplit(".", 1)[-1] for m in _imported_modules(p)}
    assert {"bench_a", "bench_b", "bench_c", "bench_d"} <= mods


def test_no_study_imports_a_benchmark():
    """Studies share code through neutral modules (``common``, ``baselines``),
    never through a ``bench_*`` module."""
    files = sorted(STUDIES_DIR.glob("*.py"))
    assert {f.stem for f in files} >= set(STUDY_MODULES) | {"common", "baselines"}
    bad = []
    for f in files:
        if f.stem.startswith("bench_"):
            continue
        for mod in _imported_modules(f):
            if mod.rsplit(".", 1)[-1].startswith("bench_"):
                bad.append((f.name, mod))
    assert not bad, bad


def test_studies_keep_mjx_in_the_sim_package():
    """MJX episode code lives in ``knowbody_jax.sim`` (e.g. ``sim.mjx_episodes``,
    ``sim.push_episodes``); no study module imports ``mujoco.mjx`` itself."""
    bad = [(f.name, m) for f in sorted(STUDIES_DIR.glob("*.py")) for m in _imported_modules(f)
           if m in ("mujoco.mjx", "mjx")]
    assert not bad, bad


@pytest.mark.parametrize("name", STUDY_MODULES)
def test_every_study_has_the_library_shape(name):
    import importlib

    mod = importlib.import_module(f"knowbody_jax.studies.{name}")
    for attr in ("Config", "run", "summarize", "print_report", "main", "config_from_args"):
        assert callable(getattr(mod, attr, None)), (name, attr)
    cfg = mod.Config(quick=True)  # every flag has a default
    assert cfg.quick is True
    # the parsed defaults give the default Config (flags and fields agree)
    assert mod.config_from_args(mod.build_parser().parse_args([])) == mod.Config()


def test_sweep_run_summarize_report_tiny():
    """The cheapest study end to end as a library call: a tiny null sweep and
    boundary null, no power or throughput."""
    cfg = SW.Config(n_candidates=12, resamples=64, batch=64, boundary_groups=(8,), boundary_n=128,
                    skip_power=True, skip_throughput=True)
    res = SW.run(cfg)
    assert isinstance(res, C.StudyResult)
    null = res.arrays["null"]
    assert null["candidate"].shape == null["published"].shape and null["candidate"].sum() >= 12
    s = SW.summarize(res)
    json.dumps(s, allow_nan=False)  # JSON-ready: no NaN / inf, plain Python types
    for k in ("device", "n_devices", "alpha", "n_resamples", "null_publication_rate", "null_publication_ci",
              "null_publication_ci_wilson", "null_published", "n_candidates", "n_datasets", "null_val_reasons",
              "boundary_null", "resamples_per_s", "scipy_ratio"):
        assert k in s, k
    assert "power" not in s and s["resamples_per_s"] is None
    assert s["n_resamples"] == 64 and s["n_candidates"] >= 12
    # the rate is published / candidates and lies inside its own intervals
    assert s["null_publication_rate"] == s["null_published"] / s["n_candidates"]
    lo, hi = s["null_publication_ci"]
    assert 0.0 <= lo <= s["null_publication_rate"] <= hi <= 1.0
    assert sum(s["null_val_reasons"].values()) == s["n_candidates"]
    assert s["n_datasets"] >= s["n_candidates"] and 0 < s["null_candidate_rate"] <= 1
    (row,) = [r for r in s["boundary_null"] if r["scenario"] == "common"]
    assert row["m"] == 8 and row["n"] == 128
    for kind in ("plain", "expanded", "configured"):
        r = row[kind]["rate"]
        assert 0.0 <= r <= 1.0 and math.isclose(r * 128, round(r * 128))
    # the expansion only widens the bound: fewer blocks above the margin
    assert row["expanded"]["rate"] <= row["plain"]["rate"]
    # the same config gives the same figures (deterministic apart from timings)
    s2 = SW.summarize(SW.run(cfg))
    for k in ("null_publication_rate", "null_published", "n_datasets", "boundary_null"):
        assert s2[k] == s[k], k

    from rich.console import Console

    buf = io.StringIO()
    SW.print_report(s, Console(file=buf, width=150))
    text = buf.getvalue()
    assert f"{s['null_published']}/{s['n_candidates']} candidates published" in text
    assert "boundary null" in text and "power G=" not in text
