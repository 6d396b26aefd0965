"""Shared plumbing of the study / benchmark modules (``knowbody_jax.studies``).

Every study / benchmark module has the same shape: a ``Config`` dataclass
(its command-line flags), ``run(config) -> StudyResult`` (a library call:
no printing), ``summarize(result) -> dict`` (the figures, JSON-ready),
``print_report(summary)``, ``plot(result, out)`` where a plot helps, and a
short ``main(argv)`` (``knowbody study|sweep|bench ...``).

What every study repeats: the common command-line flags (``--quick``,
``--json``, ``--out``, ``--seed``, ``--cache-dir``), the machine line and
dict that go into the figures, JSON writing (strict: non-finite floats
become ``null``, never ``NaN``), the JAX persistent compilation cache, rich
console / progress helpers, summary statistics, and ``precompile``:
ahead-of-time compilation of several jitted functions on a thread pool, so
that their XLA compiles (which release the GIL) overlap on a multi-core CPU.

Import ``knowbody_jax`` before jax (it is imported here first).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import math
import os
import platform
import sys
import time
from typing import Any

import knowbody_jax  # noqa: F401  (XLA flags before jax)
import jax
import numpy as np

DEFAULT_CACHE = os.path.join(os.path.expanduser("~"), ".cache", "knowbody_jax", "xla")
CACHE_ENV = "KNOWBODY_JAX_CACHE"


# --------------------------------------------------------------------------
# results


@dataclasses.dataclass
class StudyResult:
    """What a study's ``run`` returns: ``figures`` (the figures as computed;
    ``summarize`` makes them JSON-ready) and ``arrays`` (per-item data for
    plots and tests, not written to JSON)."""

    figures: dict
    arrays: dict = dataclasses.field(default_factory=dict)


class NullProgress:
    """A do-nothing stand-in for a rich Progress (``run`` without a display)."""

    def add_task(self, *args, **kwargs) -> int:
        return 0

    def advance(self, *args, **kwargs) -> None:
        pass

    def update(self, *args, **kwargs) -> None:
        pass


# --------------------------------------------------------------------------
# command line


def add_quick(p: argparse.ArgumentParser, help: str) -> None:
    p.add_argument("--quick", action="store_true", help=help)


def add_output(p: argparse.ArgumentParser, name: str, plot: bool = True) -> None:
    """``--json PATH`` and ``--out DIR`` (default ``out/<name>``); ``--no-plot`` too when ``plot``."""
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    p.add_argument("--out", metavar="DIR", default=f"out/{name}", help="plot directory (default %(default)s)")
    if plot:
        p.add_argument("--no-plot", action="store_true")


def add_seed(p: argparse.ArgumentParser, default: int = 0) -> None:
    p.add_argument("--seed", type=int, default=default)


def add_cache_dir(p: argparse.ArgumentParser) -> None:
    """``--cache-dir`` (default ``$KNOWBODY_JAX_CACHE`` or ``DEFAULT_CACHE``; '' = off)."""
    p.add_argument("--cache-dir", default=os.environ.get(CACHE_ENV, DEFAULT_CACHE),
                   help=f"JAX persistent compilation cache (default ${CACHE_ENV} or %(default)s; '' = off)")


# --------------------------------------------------------------------------
# machine, cache, output


def device_line() -> str:
    """One line naming the CPU, jax version, backend, device count and kind."""
    devs = jax.devices()
    return (f"{platform.processor() or platform.machine()} | jax {jax.__version__} "
            f"{jax.default_backend()} x{len(devs)}: {devs[0].device_kind}")


def machine() -> dict:
    """The machine as a dict (for a figures' ``machine`` entry)."""
    devs = jax.devices()
    return {
        "device": device_line(), "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(), "jax": jax.__version__, "backend": jax.default_backend(),
        "n_devices": len(devs), "device_kind": devs[0].device_kind, "cpu_count": os.cpu_count(),
    }


def setup_cache(cache_dir: str | None) -> str | None:
    """Turn on the JAX persistent compilation cache in ``cache_dir`` (every
    compile is stored); no-op for '' / None. Returns the directory or None."""
    if not cache_dir:
        return None
    os.makedirs(cache_dir, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return cache_dir


def finite_json(obj: Any) -> Any:
    """``obj`` with non-finite floats replaced by None and NumPy scalars /
    arrays converted to Python (so that ``json.dump(allow_nan=False)`` holds)."""
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite_json(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        return x if math.isfinite(x) else None
    return obj


def write_json(path: str, obj: Any) -> str:
    """Write ``obj`` (non-finite floats as null) to ``path``, creating its
    directory; strict JSON (``allow_nan=False``). Returns the path."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(finite_json(obj), fh, indent=2, allow_nan=False)
    return path


# --------------------------------------------------------------------------
# console


def console(wide: bool = False):
    """A rich Console; ``wide`` gives 150 columns when stdout is not a tty
    (wide tables in logs)."""
    from rich.console import Console

    return Console(width=None if (not wide or sys.stdout.isatty()) else 150)


def progress(con):
    """A transient rich Progress on ``con`` (use as a context manager)."""
    from rich.progress import Progress

    return Progress(console=con, transient=True)


def stats(x) -> dict:
    """n / median / p95 / mean of the finite entries (None when there are none)."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"n": 0, "median": None, "p95": None, "mean": None}
    return {"n": int(x.size), "median": float(np.median(x)), "p95": float(np.percentile(x, 95)),
            "mean": float(np.mean(x))}


def fmt(x, spec: str = ".3f") -> str:
    return "-" if x is None else format(x, spec)


# --------------------------------------------------------------------------
# compilation


class Precompiler:
    """Ahead-of-time compilation of several jitted programs on a thread pool.

    ``add(name, fn, *specs)`` lowers (traces) ``fn`` at ``specs`` (arrays or
    ``jax.ShapeDtypeStruct`` trees) in the calling thread - tracing holds the
    GIL - and hands the XLA compile, which releases it, to a pool of
    ``workers`` threads: compiles overlap each other, later lowerings, and
    whatever the caller runs meanwhile (e.g. a program compiled earlier).
    ``self[name]`` waits for that compile and returns the ``Compiled``
    (called with the dynamic arguments only; shapes and dtypes must match the
    specs). Persistent-cache hits are loaded instead of compiled.
    ``seconds[name]``: lowering + compile time of that program as seen by its
    job (compiles running side by side each count their own wall time).
    ``workers`` defaults to the CPU count, at most 4. Use as a context
    manager (or call ``close``).
    """

    def __init__(self, workers: int | None = None):
        self.workers = workers or max(1, min(4, os.cpu_count() or 1))
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=self.workers)
        self._futs: dict = {}
        self.seconds: dict = {}

    def add(self, name: str, fn, *specs) -> None:
        t0 = time.perf_counter()
        lowered = fn.lower(*specs)
        t_low = time.perf_counter() - t0

        def comp():
            t1 = time.perf_counter()
            c = lowered.compile()
            self.seconds[name] = t_low + time.perf_counter() - t1
            return c

        self._futs[name] = self._pool.submit(comp)

    def __getitem__(self, name: str):
        return self._futs[name].result()

    def __contains__(self, name: str) -> bool:
        return name in self._futs

    def close(self) -> None:
        self._pool.shutdown(wait=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
