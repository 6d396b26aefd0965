"""The motion_feasibility latency path answers exactly as before (issue #18,
"Latency"): the responses and certified paths of a fixed set of requests -
passing, multi-segment, subdivided, tip-frame, rotated, unreachable, scene
contact, invalid (non-unit quaternion, beyond the workspace), unbound (stale
observation, wrong body) - equal, field for field, the ones recorded from
main at 2ad2d48 (before the latency work) in
``tests/data/motion_feasibility_golden.json``. Also: the single packed
device-to-host result reads the same verdicts as the two arrays did, and the
strict-JSON response check still rejects what ``json.dumps(allow_nan=False)``
rejects.

Regenerate the golden file (only when a change of verdicts is intended)::

    PYTHONPATH=$PWD python tests/test_query_latency.py --write tests/data/motion_feasibility_golden.json
"""

from __future__ import annotations

import json
import os
import sys

GOLDEN = os.path.join(os.path.dirname(__file__), "data", "motion_feasibility_golden.json")

if __name__ == "__main__":  # the test session's settings (tests/conftest.py), for --write
    if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
    import knowbody_jax  # noqa: F401
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_numpy_dtype_promotion", "strict")
    jax.config.update("jax_numpy_rank_promotion", "raise")
    jax.config.update("jax_default_matmul_precision", "highest")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from knowbody_jax import queries as Q  # noqa: E402
from knowbody_jax.body import codec  # noqa: E402
from knowbody_jax.body.init import declared_body, declared_fingertip  # noqa: E402
from knowbody_jax.sim import control  # noqa: E402
from knowbody_jax.sim.tasks import TASKS  # noqa: E402
from knowbody_jax.store import Knowledge, Store  # noqa: E402

EPISODE = "latep1"
OBS_ID = "latep1:o0"


def _world(root):
    model = TASKS["bread_basket"].load_model()
    data = mujoco.MjData(model)
    TASKS["bread_basket"].reset(model, data, 0)
    body = declared_body(model)
    store = Store.open(root, create=True)
    store.registry.publish(body, Knowledge(), note="latency golden body")
    store.registry.begin_episode(EPISODE)
    obs = control.observe(model, data, None)
    codec.record_observation(store.evidence, EPISODE, obs, OBS_ID)
    return store, body, obs


def _disp(frame, t, rot=None, **kw):
    return {"frame": frame, "target": {"kind": "displacement", "translation_m": t, "rotation": rot}, **kw}


def _pose(frame, p, o=None, **kw):
    return {"frame": frame, "target": {"kind": "pose", "position_m": p, "orientation": o}, **kw}


def requests(ctx, body, obs) -> dict[str, dict]:
    """The compared requests (name -> request), bound to the latest observation."""
    oid, bid = OBS_ID, ctx.body_id
    p_t, R_t = np.asarray(obs["p_t"], float), np.asarray(obs["R_t"], float)
    x_tip = p_t + R_t @ np.asarray(declared_fingertip(body.C.data, obs["opening"]), float)
    segs = {
        "pass_up_3cm": [_disp("base", [0.0, 0.0, 0.03])],
        "pass_three_segments": [_disp("base", [0.02, 0.0, 0.0]), _disp("flange", [0.0, 0.01, 0.0]),
                                _disp("base", [0.0, 0.0, -0.02], {"rotation_vector_rad": [0.0, 0.0, 0.2]})],
        "subdivided_long_move": [_disp("base", [0.0, 0.25, -0.1])],
        "tip_pose_down": [_pose("tip", (x_tip + [0.0, 0.0, -0.03]).tolist())],
        "tip_then_gripper": [_disp("tip", [0.01, 0.0, 0.0], gripper={"opening_m": 0.02}),
                             _disp("tip", [0.0, 0.0, 0.01])],
        "rotated_pose": [_pose("base", (p_t + [0.0, 0.05, 0.0]).tolist(),
                               {"quaternion_wxyz": [0.0, -0.9238795, 0.3826834, 0.0]})],
        "large_wrist_turn": [_disp("flange", [0.0, 0.0, 0.0], {"rotation_vector_rad": [0.0, 0.0, 2.8]})],
        "unreachable_far": [_disp("base", [0.6, 0.0, 0.0])],
        "scene_contact_down": [_disp("base", [0.0, 0.0, -0.6])],
        "invalid_quaternion": [_pose("base", [0.5, 0.0, 0.3], {"quaternion_wxyz": [1.0, 0.5, 0.0, 0.0]})],
        "invalid_workspace": [_disp("base", [2.0, 0.0, 0.0])],
    }
    reqs = {k: {"observation_id": oid, "body_id": bid, "segments": s} for k, s in segs.items()}
    reqs["stale_observation"] = {"observation_id": "latep1:o9", "body_id": bid, "segments": segs["pass_up_3cm"]}
    reqs["wrong_body"] = {"observation_id": oid, "body_id": "body_000000000000000000000000",
                          "segments": segs["pass_up_3cm"]}
    return reqs


def answers(root) -> dict:
    """{name: {"response", "certified"}} of every request: the query's
    response and ``certify_motion``'s response and path (q, segment, q_end
    rounded to 9 decimals, or None)."""
    store, body, obs = _world(root)
    try:
        ctx = Q.QueryContext(store, EPISODE)
        out = {}
        for name, req in requests(ctx, body, obs).items():
            resp = Q.query(ctx, "motion_feasibility", req)
            cresp, path = Q.certify_motion(ctx, req)
            cert = None if path is None else {
                "q": np.round(path.q, 9).tolist(), "segment": path.segment.tolist(),
                "q_end": np.round(path.q_end, 9).tolist(), "n_pieces": path.n_pieces}
            out[name] = {"response": _normal(resp), "certify_response": _normal(cresp), "certified": cert}
        return out
    finally:
        store.close()


def _normal(resp: dict) -> dict:
    """The response with the store-assigned record ids (the observation's
    evidence id, the knowledge bundle id) replaced by placeholders; they
    differ between two stores of the same content."""
    s = json.dumps(resp, allow_nan=False, sort_keys=True)
    r = json.loads(s)
    r["source_ids"] = ["<record>" if x.startswith("ev_") else x for x in r["source_ids"]]
    r["bundle_id"] = "<bundle>" if r["bundle_id"] else ""
    return r


@pytest.fixture(scope="module")
def current(tmp_path_factory):
    return answers(tmp_path_factory.mktemp("latstore"))


def test_responses_equal_the_recorded_ones(current):
    with open(GOLDEN) as f:
        golden = json.load(f)
    assert set(current) == set(golden)
    kinds = {g["response"]["status"] for g in golden.values()}
    assert kinds == {"supported", "invalid"}  # both sides of the contract are covered
    assert any(g["response"]["result"] and not g["response"]["result"]["path_feasible"] for g in golden.values())
    assert any(g["certified"] for g in golden.values())
    for name in golden:
        assert current[name] == golden[name], name


def test_finite_precheck_never_passes_what_the_full_check_rejects():
    nan, inf = float("nan"), float("inf")
    cases = [{"a": [1.0, 2, "x", None, True]}, {"a": {"b": [nan]}}, [inf], {"a": (1.0, 2.0)}, {1: 2.0},
             {"a": np.float64(1.0)}, {"a": np.float64(nan)}, {"a": object()}, -0.0, 3, "s", None]
    for c in cases:
        if Q._all_finite(c):
            assert Q._finite_tree(c) == [], c
    assert Q._all_finite({"segments": [{"target": {"translation_m": [0.0, 1e-3, 2]}}]})
    assert not Q._all_finite({"x": [nan]}) and Q._finite_tree({"x": [nan]}) == ["$.x[0]"]


def test_strict_json_check_rejects_non_finite_and_non_json():
    ok = Q.response("strictness_probe", "supported", observation_id="o", body_id="b", result={"x": 1.0},
                    limitations=["fine"])
    assert Q._fast_response_errors(ok) == []
    for bad in ({"x": float("nan")}, {"x": float("inf")}, {"x": object()}):
        r = Q.response("strictness_probe", "supported", observation_id="o", body_id="b", result=bad,
                       limitations=["bad"])
        assert any("not strict JSON" in e for e in Q._fast_response_errors(r)), bad
    assert Q._f(0.1234567) == 0.123457 and Q._f(np.float32(2.5), 2) == 2.5
    with pytest.raises(ValueError):
        Q._f(float("nan"))


if __name__ == "__main__":
    import tempfile

    if len(sys.argv) != 3 or sys.argv[1] != "--write":
        raise SystemExit("usage: test_query_latency.py --write PATH")
    with tempfile.TemporaryDirectory() as d:
        res = answers(d)
    os.makedirs(os.path.dirname(os.path.abspath(sys.argv[2])), exist_ok=True)
    with open(sys.argv[2], "w") as f:
        json.dump(res, f, indent=1, sort_keys=True, allow_nan=False)
    print({k: (v["response"]["status"], (v["response"]["result"] or {}).get("first_failed_stage")) for k, v in res.items()})
