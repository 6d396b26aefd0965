"""A resumed episode continues where it stopped (issue #16, "Hardening").

- ``marker_write`` and ``pour`` on a fixed seed: one uninterrupted episode,
  then the same episode stopped after the checkpoint of three rounds spread
  over it (the marker / the bottle held at each) and resumed from the store
  each time, with a fresh robot, planner and verifier as a restarted process
  has: same success, same rounds, same verdicts, the same decisions, and
  the gripper never re-opened around the held marker;
- the skills', the scripted planner's and the codec's saved state round-
  trips exactly, and a state of another skill, version, config or planner
  mode, an old-format checkpoint or a checkpoint whose held object the
  restored simulator does not hold is refused with a clear reason.

The stop is in-process (``on_checkpoint`` raises right after round k's
``progress`` record, and the episode is abandoned: no summary, the episode
left open), faster than the SIGKILL of ``test_harness_loop``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from knowbody_jax.body import init as init_body
from knowbody_jax.harness.checkpoint import (
    LoopState, ResumeError, checkpoint_state, last_checkpoint, restore_checkpoint,
)
from knowbody_jax.harness.episode import run_episode
from knowbody_jax.harness.robot import MujocoRobot
from knowbody_jax.harness.scripted import ScriptedPlanner
from knowbody_jax.harness.skills.base import Feedback, Round, SkillStateError, Step, decode_state, encode_state
from knowbody_jax.harness.skills.duck import DuckSkill
from knowbody_jax.harness.skills.marker import MarkerConfig, MarkerSkill
from knowbody_jax.harness.skills.pour import PourSkill
from knowbody_jax.harness.skills.push import PushSkill
from knowbody_jax.harness.task_contracts import contract_for
from knowbody_jax.harness.verifier import ScriptedVerifier
from knowbody_jax.run import ATTACH_TOOLS, make_skill
from knowbody_jax.store import Knowledge, Store
from knowbody_jax.store.canonical import canonical_json
from knowbody_jax.store.state import WorkingState

SEED = 0
EPISODE = "resume.ep"
# rounds after whose checkpoint the episode is stopped; the tool is held at each:
# marker: just after the verified grasp (lift next), mid-probing for contact, mid-writing (pen on the paper);
# pour: just after the lift (transport next), mid-tilt (water running), bottle placed (release next)
STOPS = {"marker_write": (2, 6, 9), "pour": (3, 7, 12)}
HELD = {"marker_write": "marker", "pour": "bottle_src"}


class Stopped(Exception):
    """Stands in for the process being killed right after a checkpoint."""


def _store(path: Path) -> Store:
    s = Store.open(path, create=True)
    s.registry.publish(init_body.declared_body(), Knowledge(), note="declared body (test)")
    return s


def _episode(store, task: str, *, stop_at: int | None = None, resume=None):
    """One (part of an) episode with a fresh robot, planner and verifier, as
    ``knowbody run`` builds them; raises ``Stopped`` after round
    ``stop_at``'s checkpoint."""
    robot = MujocoRobot(task, SEED)

    def on_checkpoint(rounds: int) -> None:
        if stop_at is not None and rounds >= stop_at:
            raise Stopped(rounds)

    try:
        digit = robot.privileged().get("digit") if task == "marker_write" else None
        return run_episode(store, robot, ScriptedPlanner(make_skill(task)), ScriptedVerifier(robot),
                           contract_for(task, digit=digit), episode_id=EPISODE, attach_tools=ATTACH_TOOLS.get(task),
                           rng=np.random.default_rng(SEED), resume=resume, with_images=False,
                           on_checkpoint=on_checkpoint)
    finally:
        robot.close()


def _decisions(store) -> list[tuple[str, list]]:
    out = []
    for rec in store.evidence.find(kind="decision", episode=EPISODE):
        d = rec.content.get("decision") or {}
        segs = [(g["phase"], g["target"]["position_m"], (g["gripper"] or {}).get("opening_m"))
                for g in (d.get("plan") or {}).get("segments") or ()]
        out.append((d.get("kind"), segs))
    return out


@pytest.mark.parametrize("task", ["marker_write", pytest.param("pour", marks=pytest.mark.xfail(
    reason="with sensed state only (perception, no privileged poses) the scripted pour does not solve seed 0 "
           "(measured: the water count seen in the bottles is too coarse for the skill's flow probing); the "
           "resume property itself is covered by marker_write", strict=False))])
def test_stopped_and_resumed_episode_ends_like_the_uninterrupted_one(tmp_path, task):
    with _store(tmp_path / "whole") as s0:
        whole = _episode(s0, task)
        dec0 = _decisions(s0)
    assert whole.success, whole.reason
    assert whole.rounds > max(STOPS[task])

    with _store(tmp_path / "stopped") as s:
        E = s.evidence
        resume = None
        for k in STOPS[task]:
            with pytest.raises(Stopped):
                _episode(s, task, stop_at=k, resume=resume)
            assert not E.find(kind="episode_summary", episode=EPISODE)
            assert s.registry.open_episode().episode_id == EPISODE  # abandoned mid-episode
            resume = last_checkpoint(E, EPISODE)
            assert resume["rounds"] == k
            ck = resume["checkpoint"]
            assert ck["held"]["sim_held_object"] == HELD[task]
            if task == "marker_write":  # the tool's attachment is in M and the loop holds it
                assert ck["held"]["held_tool"] == "marker" and ck["held"]["attached_tools"] == ["marker"]
            assert ck["skill_phase"] not in (None, "approach", "idle")
            json.dumps(resume, allow_nan=False)
        res = _episode(s, task, resume=resume)
        dec = _decisions(s)
        resumes = [r.content for r in E.find(kind="resume", episode=EPISODE)]
        assert len(E.find(kind="task_contract", episode=EPISODE)) == 1

    assert res.resumed and res.success == whole.success, res.reason
    assert res.rounds == whole.rounds
    assert res.verdicts == whole.verdicts
    assert [r["from_round"] for r in resumes] == list(STOPS[task])
    assert all(r["held"]["sim_held_object"] == HELD[task] for r in resumes)
    # every decision, before and after each resume, is the uninterrupted run's (the simulator restore is
    # exact up to the last integration step: targets agree to well under a millimetre)
    assert [(k, [g[0] for g in segs]) for k, segs in dec] == [(k, [g[0] for g in segs]) for k, segs in dec0]
    for (_, segs), (_, segs0) in zip(dec, dec0):
        for g, g0 in zip(segs, segs0):
            np.testing.assert_allclose(g[1], g0[1], atol=1e-4)
            assert g[2] == g0[2]
    if task == "marker_write":  # the defect: a restarted skill opened the gripper and dropped the marker
        opened = [r for r, (_, segs) in enumerate(dec, 1) for g in segs if g[2] is not None and g[2] > 0.0]
        assert opened == [1]  # only the approach, before the grasp


# ----------------------------------------------------------- saved state


def test_state_codec_round_trips_exactly_and_refuses_unknown_values():
    fb = Feedback(execution="ok",
                  sensed={"held": True, "n": np.int64(3), "objects": {"m": {"p": np.array([0.1, -0.0, 1e-17])}}}, tip_p_base=(0.1, 0.2, 0.3), round_index=4)
    rnd = Round("motion", (Step("write", (0.1, 0.2, 0.3), (1.0, 0.0, 0.0, 0.0), 0.0),), milestone="stroke")
    x = {"a": (1, 2.5, None), "inf": -math.inf, "big": 2 ** 80, "arr": np.arange(6, dtype=np.int32).reshape(2, 3),
         "f32": np.array([0.1], np.float32), "fb": fb, "rnd": rnd, "nested": [[(0, 1)], {"k": np.float64(0.3)}]}
    enc = encode_state(x)
    text = json.dumps(enc, allow_nan=False)
    back = decode_state(json.loads(text))
    assert back["a"] == (1, 2.5, None) and back["inf"] == -math.inf and back["big"] == 2 ** 80
    assert back["arr"].dtype == np.int32 and back["arr"].shape == (2, 3) and np.array_equal(back["arr"], x["arr"])
    assert back["f32"].dtype == np.float32 and back["f32"][0] == x["f32"][0]
    assert isinstance(back["fb"], Feedback) and back["fb"].tip_p_base == (0.1, 0.2, 0.3)
    p = back["fb"].sensed["objects"]["m"]["p"]
    assert np.array_equal(p, fb.sensed["objects"]["m"]["p"]) and math.copysign(1.0, p[1]) == -1.0
    assert back["rnd"] == rnd and back["nested"] == [[(0, 1)], {"k": 0.3}]
    for bad in ({"s": {1, 2}}, {1: "non-string key"}, {"o": object()}, np.array(["text"])):
        with pytest.raises(SkillStateError):
            encode_state(bad)


@pytest.fixture(scope="module")
def privileged():
    """The perceived scene of each task (what the skills read), plus the
    task text (the marker's digit)."""
    from knowbody_jax.harness import perception
    from knowbody_jax.harness.task_contracts import contract_for

    out = {}
    for task in ("marker_write", "pour", "duck_box", "push_apple"):
        with MujocoRobot(task, SEED) as r:
            digit = r.info.get("digit")
            out[task] = perception.skill_scene(task, perception.perceive(r.observe(), task, "o0")) | {
                "description": contract_for(task, digit=digit).task}
    return out


@pytest.mark.parametrize("cls,task", [(MarkerSkill, "marker_write"), (PourSkill, "pour"), (DuckSkill, "duck_box"),
                                      (PushSkill, "push_apple")])
def test_every_skill_saves_and_restores_its_whole_state_machine(cls, task, privileged):
    a = cls()
    a.reset(privileged[task], {})
    a.next_round(Feedback(sensed=privileged[task] | {"held": False, "ink_points": 0}))
    d = a.state_dict()
    canonical_json(d)  # JSON-able, as the progress record stores it
    b = cls()
    b.load_state_dict(json.loads(json.dumps(d)))
    assert b.state_dict() == d
    assert b.current_phase() == a.current_phase()
    # both continue identically
    fb = Feedback(execution="ok", verdict="PASS", sensed=privileged[task] | {"held": True, "ink_points": 0})
    assert encode_state(a.next_round(fb)) == encode_state(b.next_round(fb))
    assert a.state_dict() == b.state_dict()


def test_a_state_of_another_skill_version_or_config_is_refused(privileged):
    m = MarkerSkill()
    m.reset(privileged["marker_write"], {})
    d = m.state_dict()
    with pytest.raises(SkillStateError, match="skill 'MarkerSkill'.*PourSkill"):
        PourSkill().load_state_dict(d)
    with pytest.raises(SkillStateError, match="version 0"):
        MarkerSkill().load_state_dict(d | {"version": 0})
    with pytest.raises(SkillStateError, match=r"another config \(differs in \['probe_step_m'\]"):
        MarkerSkill(MarkerConfig(probe_step_m=0.003)).load_state_dict(d)
    with pytest.raises(SkillStateError, match="saved fields"):
        MarkerSkill().load_state_dict(d | {"state": {k: v for k, v in d["state"].items() if k != "_chunk"}})
    with pytest.raises(SkillStateError, match="reset"):
        MarkerSkill().state_dict()  # nothing to save before reset
    m.undeclared = 1
    with pytest.raises(SkillStateError, match="undeclared.*not in STATE_FIELDS"):
        m.state_dict()
    # the planner: mode and skill must match
    kb = ScriptedPlanner(MarkerSkill(), mode="knowbody")
    kb.skill.reset(privileged["marker_write"], {})
    sd = kb.state_dict()
    with pytest.raises(SkillStateError, match="mode 'knowbody'.*'native'"):
        ScriptedPlanner(MarkerSkill(), mode="native").load_state_dict(sd)
    with pytest.raises(SkillStateError, match="PourSkill"):
        ScriptedPlanner(PourSkill()).load_state_dict(sd)


def test_old_or_foreign_checkpoints_are_refused_before_anything_changes(privileged):
    planner = ScriptedPlanner(MarkerSkill())
    old = {"episode_id": "e", "rounds": 7, "t": 7, "budget": {}, "working_state": None, "sim_state": None}
    with pytest.raises(ResumeError, match="no checkpoint state.*older harness"):
        restore_checkpoint(old, planner=planner, verifier=None, rng=None)
    with pytest.raises(ResumeError, match="version 99"):
        restore_checkpoint(old | {"checkpoint": {"format": "knowbody.episode_checkpoint", "version": 99}},
                           planner=planner, verifier=None, rng=None)
    m = MarkerSkill()
    m.reset(privileged["marker_write"], {})
    ck = {"format": "knowbody.episode_checkpoint", "version": 1, "planner_class": "ScriptedPlanner",
          "planner": ScriptedPlanner(m).state_dict(), "verifier": None, "loop": {}}
    with pytest.raises(ResumeError, match="cannot resume the planner: .*PourSkill"):
        restore_checkpoint(old | {"checkpoint": ck}, planner=ScriptedPlanner(PourSkill()), verifier=None, rng=None)
    with pytest.raises(ResumeError, match="no planner state"):
        restore_checkpoint(old | {"checkpoint": ck | {"planner": None}}, planner=planner, verifier=None, rng=None)
    # a skill state that cannot be saved does not stop the episode; its checkpoint says why and is refused
    m.undeclared = 1
    ck = checkpoint_state(planner=ScriptedPlanner(m), verifier=None, rng=np.random.default_rng(0), loop=LoopState(),
                          robot=None, M=WorkingState.fresh("e"))
    assert ck["planner"] is None and "not in STATE_FIELDS" in ck["unsaved"]["planner"]
    assert decode_state(ck["loop"]["rng"]) == np.random.default_rng(0).bit_generator.state
    with pytest.raises(ResumeError, match="no planner state .*undeclared"):
        restore_checkpoint(old | {"checkpoint": ck}, planner=planner, verifier=None, rng=None)


def test_a_checkpoint_whose_held_tool_the_simulator_does_not_hold_is_refused(tmp_path):
    with _store(tmp_path / "s") as s:
        with pytest.raises(Stopped):
            _episode(s, "marker_write", stop_at=3)
        ck = last_checkpoint(s.evidence, EPISODE)
        assert ck["checkpoint"]["held"]["sim_held_object"] == "marker"
        lie = json.loads(json.dumps(ck))
        lie["checkpoint"]["held"]["sim_held_object"] = None
        with pytest.raises(ResumeError, match="robot holds 'marker', the checkpoint recorded None"):
            _episode(s, "marker_write", resume=lie)
        lie = json.loads(json.dumps(ck))
        lie["checkpoint"]["loop"]["held_tool"] = None
        with pytest.raises(ResumeError, match=r"attachment record says \['marker'\] attached.*held tool is None"):
            _episode(s, "marker_write", resume=lie)
        assert not s.evidence.find(kind="resume", episode=EPISODE)  # a refused resume writes nothing
