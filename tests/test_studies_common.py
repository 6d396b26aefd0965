"""Shared study plumbing (``knowbody_jax.studies.common``)."""

import argparse
import json
import math

import knowbody_jax  # noqa: F401

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from knowbody_jax.studies import common as C


def test_write_json_is_strict_and_keeps_structure(tmp_path):
    fig = {"a": float("nan"), "b": [1.5, float("inf"), np.float32(2.0)], "c": {"d": np.int64(3), "e": np.bool_(True)},
           "f": np.array([1.0, np.nan]), "g": None, "h": "text"}
    path = C.write_json(str(tmp_path / "deep" / "dir" / "fig.json"), fig)
    text = open(path).read()
    assert "NaN" not in text and "Infinity" not in text
    back = json.loads(text)
    assert back == {"a": None, "b": [1.5, None, 2.0], "c": {"d": 3, "e": True}, "f": [1.0, None], "g": None,
                    "h": "text"}
    assert isinstance(back["c"]["e"], bool) and isinstance(back["c"]["d"], int)


def test_common_args_defaults(monkeypatch):
    monkeypatch.delenv(C.CACHE_ENV, raising=False)
    p = argparse.ArgumentParser(prog="x")
    C.add_quick(p, "small")
    C.add_output(p, "x")
    C.add_seed(p)
    C.add_cache_dir(p)
    a = p.parse_args([])
    assert (a.quick, a.json, a.out, a.no_plot, a.seed, a.cache_dir) == (False, None, "out/x", False, 0, C.DEFAULT_CACHE)
    a = p.parse_args(["--quick", "--json", "f.json", "--out", "d", "--no-plot", "--seed", "3", "--cache-dir", ""])
    assert (a.quick, a.json, a.out, a.no_plot, a.seed, a.cache_dir) == (True, "f.json", "d", True, 3, "")
    q = argparse.ArgumentParser()
    C.add_output(q, "y", plot=False)
    assert not hasattr(q.parse_args([]), "no_plot")


def test_machine_names_the_backend():
    m = C.machine()
    assert m["backend"] == jax.default_backend() and m["n_devices"] == len(jax.devices())
    assert m["device"] == C.device_line() and jax.__version__ in m["device"]


def test_stats_ignore_nonfinite():
    s = C.stats([1.0, 2.0, 3.0, np.nan, np.inf])
    assert s["n"] == 3 and s["median"] == 2.0 and math.isclose(s["mean"], 2.0)
    assert C.stats([np.nan]) == {"n": 0, "median": None, "p95": None, "mean": None}
    assert C.fmt(None) == "-" and C.fmt(0.5, ".2f") == "0.50"


def test_precompiler_matches_jit_and_checks_shapes():
    f = jax.jit(lambda x, y: jnp.sin(x) * y + jnp.sum(x))
    g = jax.jit(lambda x: jnp.cumsum(x * x))
    x = jnp.linspace(0.0, 1.0, 7)
    with C.Precompiler(workers=2) as pc:
        pc.add("f", f, jax.ShapeDtypeStruct(x.shape, x.dtype), jax.ShapeDtypeStruct((), x.dtype))
        pc.add("g", g, x)
        assert "f" in pc and "h" not in pc
        np.testing.assert_allclose(pc["f"](x, jnp.asarray(2.0, x.dtype)), f(x, jnp.asarray(2.0, x.dtype)))
        np.testing.assert_allclose(pc["g"](x), g(x))
        assert set(pc.seconds) == {"f", "g"} and all(s > 0 for s in pc.seconds.values())
        with pytest.raises((TypeError, ValueError)):
            pc["g"](jnp.ones((3,), x.dtype))  # compiled for (7,)
