"""Start-up warm-up: every query and gate shape a run can hit, compiled
before the first episode (issue #18, "No compile after start").

Paper: section "Body-Conditioned Interaction" (the body queries and gates S
a planner reaches through its tools, listing ``lst:body_query``); a compile
inside an episode is seconds of latency in the middle of a planner's tool
round, so the run pays them once, at start-up, and reports the time.

What a run hits (found by tracing ``knowbody run --quick`` in both
protocols with ``CompileCounter``; every other jit of an episode is an
eager op of a few milliseconds):

* ``queries.feasibility_flat`` (``motion_feasibility``) and
  ``queries._feasibility_path`` (the executor's ``certify_motion``): one
  program per waypoint bucket and static config. ``queries.check_one_path``
  pads the piece count to ``feasibility.bucket_shape``'s power of two, and a
  request has at most ``queries.MAX_PATH_PIECES`` pieces, so the buckets
  are ``FEASIBILITY_BUCKETS`` = 1, 2, 4, ..., 64; with escalation on, a path
  is checked with the plain config first and a failed one again with the
  rerun config (``queries.gate_configs``): 7 shapes x 2 programs x 2
  configs. The arguments are built by the query path's own packing helpers
  (``queries.pack_flat``, ``queries.pad_waypoints``). The
  attachment enters as a traced bool and the declared scene as a padded
  pytree, so neither adds a shape;
* ``queries.image_direction_core``, ``queries.active_part_core``,
  ``functional.offset_at`` (tip-frame segments), ``feasibility.prepare_arm``
  (once per body);
* the tools' Python paths and their eager ops (``measure_depth`` and
  ``visibility`` are NumPy; ``read_evidence`` a store read).

How: ``warm_start`` lowers (traces) each program in the calling thread -
tracing holds the GIL - and compiles it on a thread pool
(``studies.common.Precompiler``; XLA compiles release the GIL, so they
overlap on a multi-core CPU; with the persistent compilation cache,
``studies.common.setup_cache``, a compile is a cache load). A
``lower(...).compile()`` fills the same in-memory caches a later call
looks up, so the first call after start-up neither traces nor compiles
(``tests/test_warmup.py`` checks this with ``CompileCounter``). Then every
tool is called once, through ``queries.QueryContext``, on a scratch store
holding the run's body (never the run's own store: nothing is appended to
its evidence), which also fills the per-body caches (decoded snapshot,
solver arm) the run's queries look up by body id.

Not warmed: the rule estimators of the continual protocol's episode
boundary (``harness.learning.after_episode``: ``estimators.rules``
discovery / validation), whose shapes follow the recorded evidence; they
run between episodes, never inside one.
"""

from __future__ import annotations

import collections
import contextlib
import os
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence

import numpy as np

import knowbody_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.monitoring as monitoring

from knowbody_jax import feasibility as feas
from knowbody_jax import queries as Q
from knowbody_jax.body import declared
from knowbody_jax.body.codec import decode_body, observation_content
from knowbody_jax.body.snapshot import BodySnapshot
from knowbody_jax.estimators import functional as fn

__all__ = ["FEASIBILITY_BUCKETS", "TOOLS", "CompileCounter", "warm_start", "warm_body", "scratch_context",
           "tool_requests", "call_tool", "feasibility_request"]

#: Waypoint buckets of the feasibility gate: every padded piece count a
#: request within ``queries.MAX_PATH_PIECES`` can produce.
FEASIBILITY_BUCKETS = tuple(sorted({feas.bucket_shape(1, w)[1] for w in range(1, Q.MAX_PATH_PIECES + 1)}))
#: The planner-facing tools (``QueryContext.call``) plus the executor's gate.
TOOLS = ("image_direction", "active_part_relation", "motion_feasibility", "visibility", "measure_depth",
         "read_evidence", "certify_motion")

# jax.monitoring event names (jax._src.dispatch's constants, spelled out: public strings)
_TRACE = "/jax/core/compile/jaxpr_trace_duration"
_LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
_COMPILE = "/jax/core/compile/backend_compile_duration"
_CACHE_HIT = "/jax/compilation_cache/cache_hits"


# ------------------------------------------------------------ compile counter
class _Listeners:
    """One process-wide jax.monitoring listener fanning out to the active
    counters (jax.monitoring has no public unregister)."""

    lock = threading.Lock()
    active: list = []
    installed = False

    @classmethod
    def install(cls) -> None:
        with cls.lock:
            if cls.installed:
                return
            monitoring.register_event_duration_secs_listener(cls.duration)
            monitoring.register_event_listener(cls.event)
            cls.installed = True

    @classmethod
    def duration(cls, event: str, secs: float, **kw) -> None:
        for c in list(cls.active):
            c._duration(event, secs, kw.get("fun_name"))

    @classmethod
    def event(cls, event: str, **kw) -> None:
        if event == _CACHE_HIT:
            for c in list(cls.active):
                c.cache_hits += 1


class CompileCounter:
    """Counts, while active (a context manager), the jit traces, lowerings and
    XLA backend compiles of this process by function name, and the persistent
    cache hits (``jax.monitoring`` events; eager ops count as their
    primitive's jit). A call served from the jit caches counts nothing.

    ``traces`` / ``lowerings`` / ``compiles``: Counters of function names;
    ``seconds``: time spent in each of the three; ``total()``: all events.
    """

    def __init__(self):
        self.traces: collections.Counter = collections.Counter()
        self.lowerings: collections.Counter = collections.Counter()
        self.compiles: collections.Counter = collections.Counter()
        self.seconds = {"trace": 0.0, "lower": 0.0, "compile": 0.0}
        self.cache_hits = 0
        self._lock = threading.Lock()

    def _duration(self, event: str, secs: float, name) -> None:
        kind = {_TRACE: ("traces", "trace"), _LOWER: ("lowerings", "lower"),
                _COMPILE: ("compiles", "compile")}.get(event)
        if kind is None:
            return
        with self._lock:
            getattr(self, kind[0])[str(name)] += 1
            self.seconds[kind[1]] += float(secs)

    def total(self) -> int:
        return sum(self.traces.values()) + sum(self.lowerings.values()) + sum(self.compiles.values())

    def to_json(self) -> dict:
        return {"traces": sum(self.traces.values()), "lowerings": sum(self.lowerings.values()),
                "backend_compiles": sum(self.compiles.values()), "persistent_cache_hits": self.cache_hits,
                "seconds": {k: round(v, 4) for k, v in self.seconds.items()},
                "lowered": sorted(self.lowerings)}

    def __enter__(self) -> CompileCounter:
        _Listeners.install()
        with _Listeners.lock:
            _Listeners.active.append(self)
        return self

    def __exit__(self, *exc) -> None:
        with _Listeners.lock:
            _Listeners.active.remove(self)


# ------------------------------------------------------------ scratch context
def _body_of(body_or_store):
    """(store.Body or None, BodySnapshot) of a Store (its published body,
    only read), a store.Body, or a BodySnapshot."""
    if isinstance(body_or_store, BodySnapshot):
        return None, body_or_store
    reg = getattr(body_or_store, "registry", None)
    body = reg.published_body() if reg is not None else body_or_store
    if not hasattr(body, "body_id") or not hasattr(body, "component_versions"):
        raise TypeError(f"warm_start needs a Store, a store.Body or a BodySnapshot, got {type(body_or_store).__name__}")
    return body, decode_body(body)


def _telemetry(v: BodySnapshot) -> dict:
    """A measured state of the declared FR3 (any valid state serves: the
    programs depend on shapes, not values): a pose near the ready pose
    (flange pose by C's forward kinematics; the tool point 0.1034 m along
    the flange z, the datasheet TCP), half-open gripper."""
    from knowbody_jax.kinematics import chain as kc

    q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])
    R, p = (np.asarray(x, float)[0] for x in kc.fk_site_batch(v.chain, np.asarray(q, np.dtype(v.dtype))[None],
                                                               site="flange"))
    return {"t": 0.0, "camera": "wrist", "q": q, "opening": 0.04, "R_t": R, "p_t": p, "R_ee": R,
            "p_ee": p + R @ np.array([0.0, 0.0, 0.1034]), "K": None, "rgb": None, "depth": None}


@contextlib.contextmanager
def scratch_context(body, *, episode_id: str = "warmup", depth_m: float = 0.45):
    """A ``queries.QueryContext`` on a temporary store that holds ``body``
    (a store.Body) published, one episode begun and one observation (the
    FR3 ready pose, a flat wrist depth image at ``depth_m``). Yields
    (ctx, observation_id); the store is removed afterwards."""
    from knowbody_jax.store import Knowledge, Store

    with tempfile.TemporaryDirectory(prefix="knowbody-warmup-") as tmp:
        store = Store.open(tmp, create=True)
        try:
            store.registry.publish(body, Knowledge(), note="warm-up scratch copy")
            store.registry.begin_episode(episode_id)
            v = decode_body(body)
            obs = _telemetry(v)
            W, H = declared.WRIST_MODE
            oid = f"{episode_id}:o0"
            store.evidence.append("observation", observation_content(obs, image_size=(W, H)), episode_id=episode_id,
                                  observation_id=oid, arrays={"wrist_depth": np.full((H, W), depth_m, np.float32)})
            yield Q.QueryContext(store, episode_id), oid
        finally:
            store.close()


def feasibility_request(oid: str, body_id: str, bucket: int,
                        config: feas.FeasibilityConfig | None = None) -> dict:
    """A well-formed ``motion_feasibility`` request whose pieces pad to
    ``bucket``: up to ``wire.MAX_SEGMENTS`` (16) short base-frame
    displacements of one piece each; above that 16 segments between two
    pose targets on a diagonal of the workspace, each long enough to split
    into ``bucket // 16`` pieces (a request reaches the buckets 32 and 64 only
    by splitting long segments)."""
    from knowbody_jax import wire

    cfg = config or feas.FeasibilityConfig()
    if bucket <= wire.MAX_SEGMENTS:
        segs = [{"frame": "base", "target": {"kind": "displacement",
                                             "translation_m": [0.0, 0.0, 0.004 if k % 2 == 0 else -0.004],
                                             "rotation": None}} for k in range(bucket)]
    else:
        k = bucket // wire.MAX_SEGMENTS  # pieces per segment: 15 k + (1 or 2) lands in (bucket / 2, bucket]
        d = (k - 0.5) * 0.95 * cfg.max_samples * cfg.max_translation  # splits into exactly k pieces
        u = np.array([1.0, -1.0, 0.0]) / np.sqrt(2.0)
        c = np.array([0.0, 0.0, 0.5])
        ends = [(c + 0.5 * d * u).tolist(), (c - 0.5 * d * u).tolist()]
        segs = [{"frame": "base", "target": {"kind": "pose", "position_m": ends[j % 2], "orientation": None}}
                for j in range(wire.MAX_SEGMENTS)]
    return {"observation_id": oid, "body_id": body_id, "segments": segs}


def tool_requests(oid: str, body_id: str, v: BodySnapshot) -> dict[str, list[dict]]:
    """Representative arguments of every tool (the forms a planner sends:
    both image-direction senses, a relation with and without a target, the
    three segment frames, a gripper change; one piece each: bucket 1), a
    visibility check at a proposed pose, a depth pixel), as ``QueryContext.call`` arguments (without the
    binding ids, which ``call`` adds)."""
    W, H = v.image_size if getattr(v, "image_size", None) else declared.WRIST_MODE
    tgt = {"frame": "base", "point_m": [0.45, 0.0, 0.12], "error_m": [0.002, 0.002, 0.002]}
    seg = lambda frame, **kw: {"frame": frame, "target": {"kind": "displacement",  # noqa: E731
                                                          "translation_m": [0.0, 0.0, 0.01], "rotation": None}} | kw
    return {
        "image_direction": [{"direction_image": [1.0, 0.3], "point_image": [0.5 * W, 0.45 * H]},
                            {"sense": "toward", "point_image": [0.6 * W, 0.5 * H]}],
        "active_part_relation": [{"functional_part": "fingertip_center"},
                                 {"functional_part": "fingertip_center", "target": tgt, "gripper_opening_m": 0.02}],
        "motion_feasibility": [{"segments": [seg("base")]}, {"segments": [seg("flange")]}, {"segments": [seg("tip")]},
                               {"segments": [seg("base", gripper={"opening_m": 0.0})]}],
        "visibility": [{"point_base_m": [0.45, 0.0, 0.05]},
                       {"point_base_m": [0.5, 0.05, 0.05], "p_base_flange": [0.45, 0.0, 0.35],
                        "quat_base_flange_wxyz": [0.0, 1.0, 0.0, 0.0], "gripper_opening_m": 0.06}],
        "measure_depth": [{"camera_role": "wrist", "pixel_uv": [0.5 * W, 0.5 * H]}],
        "read_evidence": [{"evidence_id": None}],  # filled with the observation record by call_tool
        "certify_motion": [{"segments": [seg("base")]}],
    }


def call_tool(ctx, oid: str, name: str, arguments: Mapping) -> dict:
    """One tool call as the run makes it: a planner tool through
    ``QueryContext.call``, ``certify_motion`` as the executor calls it."""
    args = dict(arguments)
    if name == "read_evidence" and args.get("evidence_id") is None:
        args["evidence_id"] = ctx.latest_observation().record_id
    if name == "certify_motion":
        return Q.certify_motion(ctx, args | {"observation_id": oid, "body_id": ctx.body_id})[0]
    return ctx.call(name, args, observation_id=oid, body_id=ctx.body_id)


# ------------------------------------------------------------ AOT programs
def _programs(v: BodySnapshot, fcfg: feas.FeasibilityConfig, ncfg: fn.FunctionalConfig, scene, buckets):
    """(name, jitted fn, args, kwargs) of every program: the arguments are
    built exactly as the query paths build theirs (dtypes, Python bools,
    padded tables), so the compiled program is the one their calls look up."""
    dt = np.dtype(v.dtype)
    tel = _telemetry(v)
    arm, att_fin, att_ok = Q.query_arm(v, fcfg)  # prepare_arm: traced and run here, once per body
    sc = jax.tree_util.tree_map(lambda x: x if x.dtype == np.bool_ else np.asarray(x, dt), scene)
    q0 = np.asarray(tel["q"], dt)
    out = []
    for W in buckets:
        P = np.tile(np.asarray(tel["p_t"], dt), (W, 1))
        Qw = np.tile(np.array([1.0, 0.0, 0.0, 0.0], dt), (W, 1))
        flat = (arm, att_fin, att_ok, Q.pack_flat(q0, P, Qw, True, W, dt), sc)
        path = (arm, att_fin, att_ok, q0, True, *Q.pad_waypoints(P, Qw, W, dt), sc)
        for k, cfg in enumerate(Q.gate_configs(fcfg)):  # the first call, then a failed path's rerun
            tag = "" if k == 0 else ",rerun"
            out.append((f"motion_feasibility[W={W}{tag}]", Q.feasibility_flat, flat, {"config": cfg}))
            out.append((f"certify_motion[W={W}{tag}]", Q.feasibility_path, path, {"config": cfg}))
    if v.response is not None:
        W_, H_ = v.response_config.image_size
        out.append(("image_direction_core", Q.image_direction_core,
                    (v.response, np.array([0.5 * W_, 0.5 * H_]), np.array([1.0, 0.0]), tel["R_t"]),
                    {"config": v.response_config}))
    table = v.part(declared.FINGERTIP_PART)
    if table is not None:
        g = float(tel["opening"])
        z3 = np.zeros(3)
        out.append(("active_part_core", Q.active_part_core,
                    (table, g, g, tel["p_t"], tel["R_t"], z3, z3, np.array([0.0, 0.0, -1.0]), z3, 0.0),
                    {"config": ncfg}))
    return out


_DONE: set = set()  # signatures compiled by warm_start in this process (a later call skips them)
_DONE_LOCK = threading.Lock()


def _signature(name: str, args, kwargs) -> tuple:
    """What the jit cache keys a call on: the pytree structure (static fields
    included), every leaf's shape and dtype (Python scalars by type), the
    static keyword arguments."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    return (name, tree, tuple((np.shape(x), str(getattr(x, "dtype", type(x).__name__))) for x in leaves),
            tuple(sorted(kwargs.items())))


def warm_body(body_or_store, *, feasibility_config: feas.FeasibilityConfig | None = None) -> dict:
    """The per-body caches a new body's first query would fill - the decoded
    snapshot (``queries.QueryContext``'s, by body id) and the solver arm
    (``queries.query_arm``) - filled now, e.g. right after a boundary step
    published a refit body (the compiled programs serve every body of the
    same chain: shapes do not change). Returns {"seconds", "body_id"}."""
    t0 = time.perf_counter()
    body, v = _body_of(body_or_store)
    Q.query_arm(v, feasibility_config or feas.FeasibilityConfig())
    if body is not None:
        with scratch_context(body, episode_id="warm-body"):
            pass
    return {"seconds": time.perf_counter() - t0, "body_id": v.body_id}


def warm_start(body_or_store, tasks: Sequence[str] = (), *, workers: int | None = None,
               buckets: Sequence[int] = FEASIBILITY_BUCKETS,
               feasibility_config: feas.FeasibilityConfig | None = None,
               functional_config: fn.FunctionalConfig | None = None, scene=None, tools: bool = True) -> dict:
    """Compile every query and gate shape of a run before its first episode.

    ``body_or_store``: the run's open Store (its published body is read;
    nothing is written to it), a ``store.Body`` or a ``BodySnapshot`` (cores
    only: without a body record the tools cannot be called). ``tasks``: the
    run's tasks (recorded; the shapes do not depend on the task: an
    attachment is a traced bool). ``workers``: compile threads (default
    ``studies.common.Precompiler``'s, min(4, CPUs)). ``buckets``: the
    feasibility waypoint buckets (default every bucket a request can hit).
    The configs and scene must be the ones the run's ``QueryContext`` uses
    (defaults: ``QueryContext``'s). ``tools``: afterwards call every tool
    once on a scratch store (``TOOLS``).

    A program this process already compiled through ``warm_start`` (the
    same signature: pytree structure, shapes, dtypes, static arguments) is
    not lowered again (``already_compiled``).

    Returns ``{"startup_s", "compiled": [programs compiled now], "already_compiled": [programs this process had],
    "seconds": {name: lowering + compile s}, "tools_first_call_ms": {tool: ms} (the calls after
    the compiles), "compile_events": CompileCounter.to_json(), "buckets",
    "tasks", "workers", "body_id"}``. Compile errors propagate (a program
    that cannot compile would fail inside the episode too).
    """
    from knowbody_jax.studies.common import Precompiler

    t0 = time.perf_counter()
    fcfg = feasibility_config or feas.FeasibilityConfig()
    ncfg = functional_config or fn.FunctionalConfig()
    sc = feas.table_scene() if scene is None else scene
    bad = [b for b in buckets if feas.bucket_shape(1, int(b))[1] != b]
    if bad:
        raise ValueError(f"buckets {bad} are not feasibility buckets (powers of two; see feasibility.bucket_shape)")
    body, v = _body_of(body_or_store)
    with CompileCounter() as counter:
        with Precompiler(workers) as pc:
            progs = _programs(v, fcfg, ncfg, sc, tuple(int(b) for b in buckets))
            sigs = {name: _signature(name, args, kwargs) for name, _, args, kwargs in progs}
            with _DONE_LOCK:
                todo = [p for p in progs if sigs[p[0]] not in _DONE]
            for name, fun, args, kwargs in todo:
                pc.add(name, _BoundLower(fun, kwargs), *args)
            for name, *_ in todo:
                pc[name]  # wait; re-raises a compile error
            with _DONE_LOCK:
                _DONE.update(sigs[name] for name, *_ in todo)
            seconds = dict(pc.seconds)
            n_workers = pc.workers
        compiled = [name for name, *_ in progs if name in seconds]
        skipped = [name for name, *_ in progs if name not in seconds]
        t_aot = time.perf_counter() - t0
        tools_ms: dict[str, float] = {}
        if tools and body is not None:
            with scratch_context(body) as (ctx, oid):
                for name, reqs in tool_requests(oid, ctx.body_id, ctx.view).items():
                    for k, r in enumerate(reqs):
                        t1 = time.perf_counter()
                        out = call_tool(ctx, oid, name, r)
                        ms = (time.perf_counter() - t1) * 1e3
                        key = name if k == 0 else f"{name}#{k}"
                        tools_ms[key] = round(ms, 3)
                        if out.get("status") == "invalid":  # a warm-up request must be well formed
                            raise RuntimeError(f"warm-up request {key} is invalid: {out.get('limitations')}")
                for W in buckets:  # the full Python path of every bucket (request sizes 1..64 pieces)
                    out = call_tool(ctx, oid, "motion_feasibility", feasibility_request(oid, ctx.body_id, int(W), fcfg))
                    if out.get("status") == "invalid":
                        raise RuntimeError(f"warm-up request of bucket {W} is invalid: {out.get('limitations')}")
    return {"startup_s": time.perf_counter() - t0, "aot_s": t_aot, "compiled": compiled, "already_compiled": skipped,
            "seconds": {k: round(s, 3) for k, s in seconds.items()}, "tools_first_call_ms": tools_ms,
            "compile_events": counter.to_json(), "buckets": [int(b) for b in buckets], "tasks": list(tasks),
            "workers": n_workers, "body_id": v.body_id, "backend": jax.default_backend(),
            "cpu_count": os.cpu_count()}


class _BoundLower:
    """``fun`` with its static keyword arguments bound, lowered like a jitted
    function (``Precompiler.add`` calls ``.lower(*specs)``)."""

    def __init__(self, fun, kwargs):
        self.fun, self.kwargs = fun, kwargs

    def lower(self, *args):
        return self.fun.lower(*args, **self.kwargs)
