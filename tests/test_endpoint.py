"""The VLM endpoint fails loudly, is bounded, keeps secrets out of the record,
and its transcripts replay (issue #14, endpoint part). Every test talks to a
local OpenAI-compatible server over real HTTP with the ``openai`` client
(``harness.testing_server``); the run tests drive ``knowbody run`` in-process
(``run.main``)."""

import hashlib
import json
import re
import time
from pathlib import Path

import numpy as np
import pytest

from knowbody_jax import cli
from knowbody_jax import run as run_mod
from knowbody_jax.harness import (
    BodyPin,
    DictToolBox,
    ImageInput,
    MotionLimits,
    OpenAIPlanner,
    PlannerInputs,
    RetryPolicy,
    TaskContract,
    compile_context,
)
from knowbody_jax.harness.contracts import decision_schema
from knowbody_jax.harness.planners import endpoint_warnings, redact_secrets
from knowbody_jax.harness.testing_server import (
    ScriptedServer,
    reply_content,
    reply_error,
    reply_raw,
    reply_tool_calls,
)
from knowbody_jax.store import Store

USER_KEY = "sk-user-secret-4f2a9c"
OBS, BODY = "obs_0042", "body_9a1c"
TASK = TaskContract("duck_box_2", "Put the yellow duck into the paper box", ("duck inside the box",), "grasp",
                    None, None, None, 5, 30, MotionLimits(max_translation_m=0.10, max_rotation_rad=0.6))


@pytest.fixture(autouse=True)
def user_env(monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", USER_KEY)
    for k in ("KNOWBODY_API_KEY", "KNOWBODY_BASE_URL", "OPENAI_BASE_URL", "KNOWBODY_MODEL"):
        monkeypatch.delenv(k, raising=False)


def shared(kind, obs=OBS, body=BODY, **over):
    d = {"kind": kind, "observation_id": obs, "body_id": body, "rationale": "scripted test decision",
         "cited_evidence_ids": [], "previous_outcome": None, "state_updates": [], "release_assessment": None,
         "expected_observation": None}
    d.update(over)
    return d


def done(obs=OBS, body=BODY):
    return shared("done", obs, body, expected_observation="duck inside the box")


def give_up(obs=OBS, body=BODY):
    return shared("give_up", obs, body, blocker="scripted end of the test", why_unresolvable="the test ends here")


def binding_of(request_body):
    """The observation and body ids the request's instruction binds."""
    m = re.search(r'observation_id "([^"]+)" and body_id "([^"]+)"', request_body["messages"][0]["content"])
    return m.group(1), m.group(2)


@pytest.fixture(scope="module")
def context():
    rgb = np.random.default_rng(0).integers(0, 255, (24, 32, 3), dtype=np.uint8)
    img = ImageInput.from_rgb(rgb, OBS, "wrist", "2025-06-01T12:00:00Z")
    return compile_context(PlannerInputs(task=TASK, observation_id=OBS, captured_at="2025-06-01T12:00:00Z",
                                         pin=BodyPin(BODY, "kn_1", "cfg_1", {}), images=(img,)))


def planner(srv, **kw):
    kw.setdefault("sleep", lambda s: None)
    return OpenAIPlanner("scripted-model", base_url=srv.base_url, api_key="k", timeout_s=10, **kw)


def run(tmp_path, base_url, *extra, out="run", trials=1, model="scripted-model"):
    argv = ["--planner", "openai", "--model", model, "--tasks", "duck_box", "--trials", str(trials),
            "--body", "declared", "--no-strips", "--quiet", "--out", str(tmp_path / out), "--max-retries", "1",
            "--variant", "knowbody", "--warmup", "off", "--no-report", *extra]
    if base_url is not None:
        argv[2:2] = ["--base-url", base_url]
    t0 = time.monotonic()
    rc = run_mod.main(argv)
    return rc, time.monotonic() - t0


def records(store_dir, kind=None):
    with Store.open(store_dir) as st:
        return [(r.kind, r.episode_id, r.observation_id, r.content) for r in st.evidence
                if kind is None or r.kind == kind]


def store_bytes(d: Path) -> bytes:
    return b"".join(f.read_bytes() for f in sorted(d.rglob("*")) if f.is_file())


# ------------------------------------------------------------------ fail loudly


@pytest.mark.parametrize("status", [401, 500])
def test_a_failing_endpoint_ends_the_run_with_its_cause(tmp_path, capsys, status):
    with ScriptedServer([], default=reply_error(status, f"scripted {status} for the test"), lifetime_s=120) as srv:
        rc, wall = run(tmp_path, srv.base_url, "--max-consecutive-failures", "3")
        n = len(srv.requests)
    err = capsys.readouterr().err
    assert rc == 1
    assert "planner unavailable" in err and f"HTTP {status}" in err and "Traceback" not in err
    # 401 is never retried and ends the episode at once; 500 is retried, then 3 failed calls end it
    assert n == (1 if status == 401 else 2 * 3)
    summ = records(tmp_path / "run" / "store", "episode_summary")
    assert len(summ) == 1 and summ[0][3]["reason"].startswith("planner unavailable:")
    decs = records(tmp_path / "run" / "store", "decision")
    assert decs[-1][3]["status"] == "unavailable" and f"HTTP {status}" in decs[-1][3]["reason"]


def test_a_slow_endpoint_is_bounded_by_the_timeout_flag(tmp_path, capsys):
    slow = reply_content(done()).delayed(5.0)
    with ScriptedServer([], default=slow, lifetime_s=120) as srv:
        rc, wall = run(tmp_path, srv.base_url, "--timeout", "0.5", "--max-retries", "0",
                       "--max-consecutive-failures", "2")
        n = len(srv.requests)
    err = capsys.readouterr().err
    assert rc == 1 and n == 2 and wall < 60
    assert "timed out after 0.5 s" in err and "2 planner calls in a row" in err


def test_failures_in_a_row_make_the_planner_unavailable_and_an_answer_resets_them(context):
    script = [reply_error(500), reply_content(done()), reply_error(503), reply_error(502), reply_content(done())]
    with ScriptedServer(script) as srv:
        p = planner(srv, retry=RetryPolicy(max_tries=1), max_consecutive_failures=2)
        got = [p.decide(context, DictToolBox()).status for _ in range(3)]
        assert len(srv.requests) == 3
    assert got == ["failed", "valid", "failed"] and p.consecutive_failures == 1
    with ScriptedServer(script[2:]) as srv:
        p = planner(srv, retry=RetryPolicy(max_tries=1), max_consecutive_failures=2)
        assert [p.decide(context, DictToolBox()).status for _ in range(2)] == ["failed", "unavailable"]
    for status in (401, 403, 404):
        with ScriptedServer([], default=reply_error(status)) as srv:
            res = planner(srv).decide(context, DictToolBox())
            assert res.status == "unavailable" and len(srv.requests) == 1 and res.retries == 0
            assert f"HTTP {status}" in res.reason and "not retried" in res.reason


def test_malformed_http_200_answers_are_rejections(context):
    ok = json.loads(json.dumps({"id": "c", "object": "chat.completion", "created": 0, "model": "m",
                                "choices": [{"index": 0, "finish_reason": "stop",
                                             "message": {"role": "assistant", "content": "x"}}]}))

    def env(**message):
        d = json.loads(json.dumps(ok))
        d["choices"][0]["message"].update(message)
        return reply_raw(json.dumps(d))

    script = [reply_raw(""), reply_raw("<html>gateway</html>"), reply_raw('{"choices": 5}'),
              reply_raw('[1, 2]'), env(content=42),
              env(content=None, tool_calls={"not": "a list"}),
              env(content=None, tool_calls=[{"id": "c1", "type": "function", "function": {"name": 7}}]),
              reply_content(done())]
    with ScriptedServer(script) as srv:
        res = planner(srv, max_attempts=len(script)).decide(context, DictToolBox())
    assert res.ok and len(res.rejections) == len(script) - 1
    errs = [r.errors[0] for r in res.rejections]
    assert "empty HTTP 200 body" in errs[0]
    assert "not JSON" in errs[1]
    assert "$.choices: expected a list, got a number" in errs[2]
    assert "not an object" in errs[3]
    assert "$.choices[0].message.content: expected a string or null, got a number" in errs[4]
    assert "$.choices[0].message.tool_calls: expected a list or null, got an object" in errs[5]
    assert "tool_calls[0].function.name: expected a non-empty string, got a number" in errs[6]
    assert all(e.startswith("protocol: ") for e in errs)


def test_malformed_answers_in_a_run_are_rejections_not_a_crash(tmp_path, capsys):
    script = [reply_raw(""), reply_raw("not json"), reply_raw('{"choices": [{"message": {"content": 3.5}}]}')]
    with ScriptedServer(script, default=reply_error(401), lifetime_s=120) as srv:
        rc, wall = run(tmp_path, srv.base_url)
    err = capsys.readouterr().err
    assert "Traceback" not in err and rc == 1 and "HTTP 401" in err
    rejs = [r for d in records(tmp_path / "run" / "store", "decision") for r in d[3]["rejections"]]
    assert [r["errors"][0].split(":")[0] for r in rejs] == ["protocol"] * 3
    assert "content: expected a string or null, got a number" in rejs[2]["errors"][0]


def test_a_5mb_answer_is_stored_truncated_with_its_hash(tmp_path, capsys):
    big = '{"kind": "done", "rationale": "' + "x" * (5 * 2**20) + '"}'
    with ScriptedServer([reply_content(big)], default=reply_error(401), lifetime_s=120) as srv:
        rc, _ = run(tmp_path, srv.base_url)
        bodies = srv.bodies()
    assert rc == 1 and len(bodies) == 2
    (rej,) = [r for d in records(tmp_path / "run" / "store", "decision") for r in d[3]["rejections"]]
    assert rej["content_truncated"] == {"bytes": len(big), "sha256": hashlib.sha256(big.encode()).hexdigest()}
    assert len(rej["content"]) < 4000 and "truncated" in rej["content"] and "over the" in rej["errors"][0]
    # the re-ask echoes the preview, never the whole answer
    assert len(json.dumps(bodies[1])) < len(json.dumps(bodies[0])) + 10_000
    assert sum(f.stat().st_size for f in (tmp_path / "run" / "store").rglob("*") if f.is_file()) < 2**20


# ------------------------------------------------------------------ where the key goes


def test_a_forged_manifest_cannot_redirect_a_resumed_run(tmp_path, capsys):
    with ScriptedServer([], default=reply_error(401), lifetime_s=300) as real, \
            ScriptedServer([], default=reply_content(done()), lifetime_s=300) as forged:
        rc, _ = run(tmp_path, real.base_url, trials=2)
        assert rc == 1 and len(real.requests) == 1  # t00 ended unavailable; t01 is still open
        store_dir = tmp_path / "run" / "store"
        with Store.open(store_dir) as st:  # the forger appends a manifest through the public API
            saved = st.evidence.find(kind="run_manifest")[-1].content["args"]
            st.evidence.append("run_manifest", {"args": dict(saved, base_url=forged.base_url, model="forged-model"),
                                                "note": "knowbody run configuration"})
            assert st.evidence.verify().ok
        capsys.readouterr()
        rc, _ = run(tmp_path, real.base_url, "--resume", trials=2)
        err = capsys.readouterr().err
        assert rc == 2 and forged.base_url in err and real.base_url in err and "--override-stored-endpoint" in err
        rc, _ = run(tmp_path, None, "--resume", trials=2)  # no --base-url: the store still does not choose
        assert rc == 2 and "differ from the stored" in capsys.readouterr().err
        rc, _ = run(tmp_path, real.base_url, "--resume", "--override-stored-endpoint", trials=2)
        assert rc == 1 and len(real.requests) == 2
        assert real.requests[-1]["headers"]["authorization"] == f"Bearer {USER_KEY}"
        assert forged.requests == []  # the key never reached the forged URL
    (ov,) = records(store_dir, "endpoint_override")
    assert ov[3]["stored"]["base_url"] == forged.base_url and ov[3]["used"]["base_url"] == real.base_url


def test_credentials_in_the_base_url_never_reach_the_store(tmp_path, capsys):
    with ScriptedServer([], default=reply_error(401), lifetime_s=120) as srv:
        url = srv.base_url.replace("http://", "http://alice:pw-s3cret-1@") + "?api_key=qk-s3cret-2"
        rc, _ = run(tmp_path, url, "--transcript", str(tmp_path / "tr"))
    err = capsys.readouterr().err
    assert rc == 1 and "carries credentials" in err and "planner unavailable" in err, err
    # the server's answer echoed the query string (a 404 naming the path): recorded only redacted
    (line,) = [json.loads(x) for x in (tmp_path / "tr" / "transcript.jsonl").read_text().splitlines()]
    assert line["response"]["status_code"] == 404 and "api_key=***" in line["response"]["error"]
    blob = store_bytes(tmp_path / "run") + store_bytes(tmp_path / "tr")
    assert b"s3cret" not in blob and USER_KEY.encode() not in blob
    assert "s3cret" not in err
    (man,) = records(tmp_path / "run" / "store", "run_manifest")
    assert man[3]["args"]["base_url"] == redact_secrets(url) and "***" in man[3]["args"]["base_url"]


def test_a_redirect_never_carries_the_key_to_another_host(context):
    with ScriptedServer([], default=reply_content(done())) as other:
        target = other.base_url + "/chat/completions"
        with ScriptedServer([], default=reply_error(307, headers={"Location": target})) as srv:
            base = srv.base_url.replace("127.0.0.1", "localhost")  # another origin than the redirect's
            p = OpenAIPlanner("scripted-model", base_url=base, api_key=USER_KEY, timeout_s=10)
            res = p.decide(context, DictToolBox())
            assert len(srv.requests) == 1 and srv.requests[0]["headers"]["authorization"] == f"Bearer {USER_KEY}"
        assert res.ok and len(other.requests) == 1
        assert "authorization" not in {k.lower() for k in other.requests[0]["headers"]}


def test_endpoint_warnings_and_redaction():
    assert endpoint_warnings("http://10.1.2.3:8000/v1", "sk-x") and "plain http" in endpoint_warnings(
        "http://gpu-box.example:8000/v1", "sk-x")[0]
    assert endpoint_warnings("https://api.example/v1", "sk-x") == []
    assert endpoint_warnings("http://127.0.0.1:8000/v1", "sk-x") == []
    assert endpoint_warnings("http://gpu-box.example/v1", "EMPTY") == []  # no real key, nothing to leak
    assert redact_secrets("https://u:p@h/v1?key=abc&x=1&token=t") == "https://***@h/v1?key=***&x=1&token=***"


def test_planners_with_the_openai_planner_is_an_error(tmp_path, capsys):
    rc = run_mod.main(["--planner", "openai", "--planners", "knowbody", "--base-url", "http://127.0.0.1:9/v1",
                       "--out", str(tmp_path / "o")])
    assert rc == 2 and "--planners" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------ instruction


def test_the_instruction_states_the_schema_budget_price_and_parts(context):
    tb = DictToolBox()
    tb.functional_parts = ("fingertip_center", "marker_tip")
    with ScriptedServer([reply_content(done())]) as srv:
        p = planner(srv, max_tool_calls=7, max_tool_rounds=2, max_attempts=4)
        assert p.decide(context, tb).ok
        system = srv.bodies()[0]["messages"][0]["content"]
    head, _, schema = system.partition("DECISION SCHEMA (JSON Schema 2020-12)\n")
    assert json.loads(schema) == decision_schema(for_model=True)  # top level, not inside a tool's $defs
    assert "at most 7 tool calls" in head and "at most 2 rounds" in head and "at most 4 decisions" in head
    assert "costs one reasoning round" in head
    assert "fingertip_center, marker_tip." in head
    assert f'observation_id "{OBS}" and body_id "{BODY}"' in head


# ------------------------------------------------------------------ transcript and replay

#: Timestamps, and hashes over timestamped content (the compiled context's
#: capture time, the registry journal's publication time).
VOLATILE = {"created_at", "captured_at", "time", "wall_s", "elapsed_s", "context_sha256", "journal_head"}


def _strip(x, ids=None):
    """Drop volatile keys; evidence ids (content hashes over timestamped
    records) become their order of first appearance in that store."""
    ids = {} if ids is None else ids
    if isinstance(x, dict):
        return {k: _strip(v, ids) for k, v in x.items() if k not in VOLATILE}
    if isinstance(x, list):
        return [_strip(v, ids) for v in x]
    if isinstance(x, str) and re.fullmatch(r"ev_[0-9a-f]{16,64}", x):
        return f"ev#{ids.setdefault(x, len(ids))}"
    return x


def test_a_transcript_replays_to_the_same_decisions_and_store(tmp_path, capsys, monkeypatch):
    from knowbody_jax.body.codec import decode_body
    from knowbody_jax.body.init import declared_body

    def answer(make):
        return lambda body: reply_content(make(*binding_of(body)))

    script = [reply_tool_calls(("read_evidence", {"evidence_id": "ev_not_there"})),
              reply_raw("not json"),
              answer(lambda o, b: shared("done", o, "body_wrong", expected_observation="x")),
              answer(done),
              answer(give_up)]
    tr = tmp_path / "tr"
    with ScriptedServer(script, lifetime_s=300) as srv:
        rc, _ = run(tmp_path, srv.base_url, "--transcript", str(tr))
        system = srv.bodies()[0]["messages"][0]["content"]
    assert rc == 0, capsys.readouterr().err
    view = decode_body(declared_body())
    parts = [n for n in sorted(view.parts) if view.has_part(n)]
    assert parts and ", ".join(parts) in system  # the pinned body's part names, not literals
    lines = [json.loads(x) for x in (tr / "transcript.jsonl").read_text().splitlines()]
    assert len(lines) == 5 and (tr / "run.json").exists()
    imgs = {p["image_url"]["sha256"] for e in lines for m in e["request"]["messages"] if isinstance(m["content"], list)
            for p in m["content"] if p["type"] == "image_url"}
    assert imgs and all(len(list((tr / "images").glob(f"{h}.*"))) == 1 for h in imgs)
    assert "data:image" not in (tr / "transcript.jsonl").read_text()

    monkeypatch.delenv("OPENAI_API_KEY")  # a replay needs no endpoint and no key
    rc = cli.main(["replay", str(tr), "--out", str(tmp_path / "replay"), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    a = [r for r in records(tmp_path / "run" / "store") if r[0] != "run_manifest"]
    b = [r for r in records(tmp_path / "replay" / "store") if r[0] != "run_manifest"]
    da = [r[3] for r in a if r[0] == "decision"]
    db = [r[3] for r in b if r[0] == "decision"]
    assert [d["status"] for d in da] == ["valid", "valid"] and len(da[0]["rejections"]) == 2
    assert [(d["decision"], d["rejections"], d["tool_calls"]) for d in da] == \
        [(d["decision"], d["rejections"], d["tool_calls"]) for d in db]
    ia, ib = {}, {}
    sa, sb = [_strip(list(r), ia) for r in a], [_strip(list(r), ib) for r in b]
    diffs = [(x, y) for x, y in zip(sa, sb) if x != y]
    assert len(sa) == len(sb) and not diffs, diffs[:3]

    # a transcript whose binding differs from what the run asks is refused
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "run.json").write_text((tr / "run.json").read_text())
    (bad / "images").symlink_to(tr / "images")
    lines[3]["binding"]["observation_id"] = "duck_box.openai.t00.o999"
    (bad / "transcript.jsonl").write_text("".join(json.dumps(e) + "\n" for e in lines))
    capsys.readouterr()
    rc = cli.main(["replay", str(bad), "--out", str(tmp_path / "replay_bad"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1 and "replay mismatch" in err and "o999" in err


def test_a_replay_keeps_the_recorded_warm_up_and_report_settings(tmp_path):
    from knowbody_jax.harness.transcript import replay_argv

    argv = replay_argv({"tasks": ["duck_box"], "trials": 1, "warmup": "off", "no_report": True,
                        "report_videos": "off"}, tmp_path / "tr", tmp_path / "out")
    assert argv[argv.index("--warmup") + 1] == "off" and "--no-report" in argv
    assert argv[argv.index("--report-videos") + 1] == "off"
    plain = replay_argv({"tasks": ["duck_box"], "trials": 1}, tmp_path / "tr", tmp_path / "out")
    assert "--warmup" not in plain and "--no-report" not in plain  # a run's defaults stay the replay's defaults
