"""K and B learn in the loop (paper appendix "Evidence-Grounded Revision
Across Episodes", algorithm ``alg:revision``; appendix "Conditional Rule
Estimation"; appendix "Harness Execution and Timescales": "a slower
publication loop, which changes reusable body and interaction knowledge only
after validation").

In the episode (fast loop, nothing published):

* ``record_rule_event``: after a reviewed milestone, one ``rule_event``
  evidence record per qualifying event - the event-time record of an
  approach interaction (``body.revision.approach_event``: measured flange
  pose, the task target the skill probes, the approach direction, the
  opening) with the outcome from the verifier's review (PASS: the effect
  occurred; NEEDS_WORK / BLOCKED: it did not; anything else: unknown) and
  its physical group (the episode clock ``e``). Events (``EVENTS``):
  ``grasp_hold`` (fingertip-centre gap to the grasped object's top vs the
  object held after closing), ``press_ink`` (fingertip-centre height
  above the paper's top face vs ink appeared after a contact descent),
  ``push_contact`` (the overshoot of the commanded pusher tip beyond the
  pushed object's near face before the push, along the push, vs the object
  moved: the gap with ``n = -u``) and ``pour_flow`` (the commanded flange
  tilt from tool-down at the pour hold vs water flowed). The gap features
  are the gap of eq:relations, ``h = n^T (x_o - p_t - R_t r_j(g))``,
  computed under the pinned body: they depend on C and G
  (``revision.FEATURES["gap"]``); the tilt has no body component
  (``revision.FEATURES["tilt"]``); the recorded event never changes.
* ``record_fingertip_measurement``: at a verified grasp, a measurement of
  the fingertip-centre offset in the flange frame (simulated triangulation
  of the pads in the fixed views: simulator truth + N(0, 1.5 mm) per axis),
  the task motion evidence B's G is refitted from.

Between episodes (``after_episode``, after ``Registry.end_episode``):

1. B: ``fingertip_candidate`` fits a G candidate (the fingertip-centre
   table shifted by the mean residual of the measurements on alternate
   episodes) and validates it (new-domain improvement on the held-out
   episodes' measurements, old-domain retention on measurements taken under
   earlier G versions); on PASS ``body.revision.revise_between_episodes``
   publishes B_{e+1}, withholds every rule depending on G and refits it from
   its original events with a newly registered block.
2. Withheld refits: once a registered block is filled by rule events of
   later independent episodes, ``body.revision.validate_withheld_rule``
   scores it and submits it on PASS.
3. New candidates: a frozen candidate registered earlier is scored on its
   block (``rules.freeze_predictions`` then ``rules.validate``, group
   bootstrap) once the block is filled; on PASS it is submitted.
4. Discovery: for an event type with no rule and no open registration,
   ``body.revision.discover_rule`` (``rules.discover``, >= 2 groups a side)
   on all its events; a candidate is frozen and its validation block
   registered (a ``validation`` record) before any validation outcome.
5. ``Registry.publish_pending``: submitted candidates that passed enter K at
   this boundary; the next episode pins the new (B, K).

In the context: ``knowledge_for_context(store, pin, M)`` selects the pinned
K by applicability (``body.revision.select_rules``: status, suspension,
configuration, body dependencies, then three-valued conditions) into the
``knowledge`` block of ``PlannerInputs``; ``task_params_from_knowledge``
hands an applicable published rule to a skill (the press-depth rule).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = [
    "RULE_EVENT_KIND",
    "FINGERTIP_KIND",
    "EVENTS",
    "LearningConfig",
    "verdict_of",
    "rule_event_spec",
    "flange_tilt",
    "record_rule_event",
    "record_fingertip_measurement",
    "rule_events",
    "corrected_fingertip_body",
    "fingertip_candidate",
    "after_episode",
    "knowledge_for_context",
    "task_params_from_knowledge",
    "TASK_PARAMS",
]

RULE_EVENT_KIND = "rule_event"
FINGERTIP_KIND = "fingertip_measurement"
FINGERTIP_NOISE_M = 0.0015  # 1-sigma per axis of the simulated fingertip triangulation
DOWN = (0.0, 0.0, -1.0)

#: event type -> milestone reviewed, tasks, context id, feature (``body.revision.FEATURES``), effect,
#: the target the skill probes
EVENTS: Mapping[str, Mapping[str, Any]] = {
    "grasp_hold": {"milestone": "grasp", "tasks": ("duck_box", "marker_write", "pour"), "context": 1,
                   "feature": "gap", "effect": "object held after closing", "action_relation": "grasp descent",
                   "target": "the grasped object's top (or centre) point"},
    "press_ink": {"milestone": "contact", "tasks": ("marker_write",), "context": 2, "feature": "gap",
                  "effect": "ink appeared after the contact descent", "action_relation": "press descent",
                  "target": "the paper's top face under the flange"},
    "pour_flow": {"milestone": "poured", "tasks": ("pour",), "context": 3, "feature": "tilt",
                  "effect": "water flowed out of the tilted source", "action_relation": "pour tilt",
                  "target": "the commanded flange tilt from tool-down at the pour hold"},
    "push_contact": {"milestone": "contact", "tasks": ("push_apple",), "context": 4, "feature": "gap",
                     "effect": "the object moved along the push", "action_relation": "push stroke",
                     "target": "the pushed object's near face (before the push) along the push direction"},
}
PART = "fingertip_center"


@dataclasses.dataclass(frozen=True)
class LearningConfig:
    """Settings of the boundary step (``after_episode``).

    ``block``: the validation block registered for a new or refitted rule
    (``body.revision.BlockPlan``: groups x slots of earliest attempts, margin,
    minimum counts; the defaults are the calibrated 8-group plan of
    ``rules.ValidationConfig``); ``min_discovery_groups``: groups of an event
    type before discovery is tried (``rules.discover`` then needs >= 2 a
    side). ``min_body_groups``: episodes with fingertip
    measurements needed before a G candidate is fitted (half fit, half
    held out); ``retention_tolerance_m``: allowed RMS increase on the old
    domain; ``min_shift_m``: a correction smaller than this is not
    proposed; ``min_improvement``: held-out RMS residual must fall by this
    fraction.
    """

    block: Any = None
    min_body_groups: int = 4
    min_shift_m: float = 0.001
    min_improvement: float = 0.2
    retention_tolerance_m: float = 0.0005
    min_discovery_groups: int = 8
    learn_body: bool = True
    learn_rules: bool = True

    def plan(self):
        from knowbody_jax.body.revision import BlockPlan

        return self.block if self.block is not None else BlockPlan()


def verdict_of(review) -> str | None:
    """The review's status: ``s`` of a ``Review`` (wave-2 verifier) or
    ``verdict`` of a ``Verification``; None when it has neither."""
    s = getattr(review, "s", None)
    if s is None:
        s = getattr(review, "verdict", None)
    if s is None:
        return None
    return str(getattr(s, "value", s))


def _outcome(verdict: str | None) -> bool | None:
    return {"PASS": True, "NEEDS_WORK": False, "BLOCKED": False}.get(verdict or "")


def rule_event_spec(task: str, milestone: str) -> str | None:
    """The event type a reviewed ``milestone`` of ``task`` records, or None
    (plan phases name milestones ``grasp`` or ``milestone:<name>``)."""
    milestone = milestone.removeprefix("milestone:")
    for name, spec in EVENTS.items():
        if spec["milestone"] == milestone and task in spec["tasks"]:
            return name
    return None


def _commanded_flange(execution: Mapping | None, phase: str | None = None):
    """``(p, R)`` of the planned (commanded) flange waypoint of the last
    requested segment (of ``phase``) of an ``execution`` record's content
    (``harness.executor.ExecutionRecord``), or None when it has none."""
    from knowbody_jax.harness.robot import quat_wxyz_to_mat

    if not isinstance(execution, Mapping):
        return None
    wps = (execution.get("planned") or {}).get("waypoints_flange_base") or []
    segs = (execution.get("requested") or {}).get("segments") or []
    idx = [k for k in range(min(len(wps), len(segs))) if phase is None or segs[k].get("phase") == phase]
    if not idx:
        return None
    w = wps[idx[-1]]
    return np.asarray(w["position_m"], float).reshape(3), np.asarray(quat_wxyz_to_mat(w["quaternion_wxyz"]), float)


def _execution_of(E, source_ids: Sequence[str]) -> Mapping | None:
    for i in source_ids:
        if i in E:
            rec = E.get(i)
            if rec.kind == "execution":
                return rec.content
    return None


def flange_tilt(R) -> float:
    """Tilt of the flange's tool axis from straight down (rad): the bottle's
    tilt when it was grasped upright with the tool axis down."""
    return float(math.acos(max(-1.0, min(1.0, -float(np.asarray(R, float).reshape(3, 3)[2, 2])))))


def _push_geometry(execution: Mapping | None, before: Mapping | None, obj: str | None):
    """``(p, R, x_o, n)`` of a push: the commanded flange pose at the end of
    its ``push`` segment, the pushed object's near face before the push
    (``x_o = c - u r``: centre ``c``, radius ``r``) and ``n = -u``, ``u``
    the horizontal direction of the push (from the commanded flange before
    the push segment to its end), so that the gap of eq:relations,
    ``n^T (x_o - x_j)``, is the overshoot ``u^T (x_j - x_o)`` of the
    commanded pusher tip ``x_j`` beyond the near face. None when unknown."""
    end = _commanded_flange(execution, "push")
    o = ((before or {}).get("objects") or {}).get(obj or "") or {}
    if end is None or "p" not in o or "radius" not in o:
        return None
    wps = execution["planned"]["waypoints_flange_base"]
    segs = execution["requested"]["segments"]
    k = max(i for i in range(min(len(wps), len(segs))) if segs[i].get("phase") == "push")
    start = (np.asarray(wps[k - 1]["position_m"], float) if k > 0 else
             np.asarray(((execution.get("telemetry_before") or {}).get("p_t")) or np.full(3, np.nan), float))
    d = (end[0] - start)[:2]
    if not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-6:
        return None
    u = np.array([*(d / np.linalg.norm(d)), 0.0])
    c = np.asarray(o["p"], float).reshape(3)
    return end[0], end[1], c - u * float(o["radius"]), -u


def _target(event: str, sensed: Mapping, telemetry: Mapping, obj: str | None):
    objs = sensed.get("objects") or {}
    if event == "grasp_hold":
        o = objs.get(obj or "") or {}
        x = o.get("top", o.get("p"))
        return None if x is None else np.asarray(x, float).reshape(3)
    if event == "press_ink":
        paper = objs.get("paper") or {}
        if "top_z" not in paper:
            return None
        p = np.asarray(telemetry["p_t"], float).reshape(3)
        return np.array([p[0], p[1], float(paper["top_z"])])
    return None


def _approach(event: str, robot, tel: Mapping, execution: Mapping | None, before: Mapping | None,
              sensed: Mapping | None = None):
    """``(p_flange, R_flange, x_o, n)`` of the event (module docstring), or
    None when its target is unknown."""
    if event == "pour_flow":  # body-independent: the commanded tilt of the hold, else the achieved one
        pose = _commanded_flange(execution) or (np.asarray(tel["p_t"], float), np.asarray(tel["R_t"], float))
        return pose[0], pose[1], pose[0], DOWN
    if event == "push_contact":
        return _push_geometry(execution, before, "apple" if before and "apple" in (before.get("objects") or {})
                              else getattr(robot, "object", None))
    x_o = _target(event, dict(sensed or {}), tel, getattr(robot, "object", None))
    return None if x_o is None else (tel["p_t"], tel["R_t"], x_o, DOWN)


def record_rule_event(E, robot, *, task: str, episode_id: str, milestone: str, review, group: int,
                      observation_id: str | None = None, source_ids: Sequence[str] = (),
                      component_versions: Mapping[str, str] | None = None, sensed: Mapping | None = None,
                      execution: Mapping | None = None, before: Mapping | None = None):
    """Append one ``rule_event`` record for a reviewed milestone (module
    docstring), or return None when the milestone is no rule event of this
    task or its target is unknown. ``sensed``: the perceived scene (the
    skills' ``Feedback.sensed``: object estimates from the RGB-D views); the
    target is never read from the simulator. ``group``: the physical evidence group
    (the episode clock ``e``); ``component_versions``: the pinned body's
    versions, of which the feature's dependencies (C, G for the gap; none
    for the tilt) are recorded; ``execution``: the milestone's execution
    record content (default: the first ``execution`` record among
    ``source_ids``), whose commanded flange waypoints give the pour tilt and
    the push end; ``before``: the perceived scene before that motion (the
    pushed object's pose before the push)."""
    from knowbody_jax.body.revision import FEATURES, approach_event

    event = rule_event_spec(task, milestone)
    if event is None:
        return None
    tel = robot.telemetry()
    if execution is None:
        execution = _execution_of(E, source_ids)
    geo = _approach(event, robot, tel, execution, before, sensed)
    if geo is None:
        return None
    p, R, x_o, n = geo
    spec = EVENTS[event]
    verdict = verdict_of(review)
    content = approach_event(p, R, x_o, n, float(tel["opening"]), _outcome(verdict),
                             int(group), context=int(spec["context"]), t=float(tel.get("time_s", 0.0)), part=PART,
                             note=f"{event}: {spec['action_relation']} -> {spec['effect']}")
    feature = spec["feature"]
    content |= {"rule_event": event, "task": task, "milestone": milestone, "feature": feature,
                "body_dependencies": {c: (component_versions or {}).get(c) for c in FEATURES[feature][1]},
                "review": verdict, "target": spec["target"], "outcome_source": "the verifier's review of the milestone"}
    if event == "pour_flow":
        content["tilt_rad"] = flange_tilt(R)
    return E.append(RULE_EVENT_KIND, content, episode_id=episode_id, observation_id=observation_id,
                    source_ids=[s for s in source_ids if s in E])


def record_fingertip_measurement(E, robot, *, episode_id: str, g_version: str, rng, observation_id=None,
                                 source_ids: Sequence[str] = ()):
    """Append a fingertip-centre offset measurement (flange frame, m) at the
    current opening, taken under G version ``g_version``."""
    r = robot.measure_part_offset(PART, FINGERTIP_NOISE_M, rng)  # a sensor reading, not simulator truth
    return E.append(FINGERTIP_KIND, {
        "part": PART, "r_ee_m": r.tolist(), "opening_m": float(robot.telemetry()["opening"]), "frame": "flange",
        "sigma_m": FINGERTIP_NOISE_M, "under_G": g_version,
        "method": (f"simulated triangulation of the finger pads in the fixed views: simulator truth + N(0, "
                   f"{FINGERTIP_NOISE_M * 1e3:.1f} mm) per axis")},
        episode_id=episode_id, observation_id=observation_id, source_ids=[s for s in source_ids if s in E])


def rule_events(evidence, episode_id: str | None = None, event: str | None = None, after_seq: int = 0) -> list:
    """``rule_event`` records (of one episode / one event type / after a
    sequence number), in append order."""
    recs = evidence.find(kind=RULE_EVENT_KIND, episode=episode_id, after_seq=after_seq)
    return [r for r in recs if event is None or r.content.get("rule_event") == event]


# ------------------------------------------------------------------ B
def corrected_fingertip_body(body, delta, *, envelope: float | None = None, source_ids: Sequence[str] = (),
                             note: str = "fingertip-centre offset corrected"):
    """``body`` with G's fingertip-centre table shifted by ``delta`` (flange
    frame, m) at every opening (other parts unchanged), optionally with a
    stated envelope; provenance ``later_interaction``."""
    from knowbody_jax.body import declared
    from knowbody_jax.store import BodyComponent, Provenance
    from knowbody_jax.store.canonical import decode_array, encode_array

    G = body.G.data
    part = dict(G["parts"][declared.FINGERTIP_PART])
    part["r_ee"] = encode_array(decode_array(part["r_ee"]) + np.asarray(delta, float)[None, :])
    if envelope is not None:
        part["envelope"] = encode_array(np.full_like(decode_array(part["r_ee"]), float(envelope)))
    newG = BodyComponent("G", {**G, "parts": {**G["parts"], declared.FINGERTIP_PART: part}},
                         Provenance("later_interaction", tuple(source_ids), note), body.G.bound_config)
    return body.replace(newG)


def _predicted(body, openings):
    import jax
    import jax.numpy as jnp

    from knowbody_jax.body.codec import decode_body
    from knowbody_jax.estimators import functional as fn

    table = decode_body(body).parts[PART]
    off = jax.vmap(lambda g: fn.offset_at(table, g))(jnp.asarray(openings, table.r_ee.dtype))
    return np.asarray(off.r_ee), np.asarray(off.envelope)


def fingertip_candidate(store, config: LearningConfig = LearningConfig()):
    """A G candidate from the fingertip measurements under the published G
    and its frozen verdict: ``(body | None, validation dict)``.

    Groups are episodes, alternately fit and held out (in episode order).
    ``delta`` = mean residual (measured - predicted) over the fit episodes;
    proposed when ``|delta| >= min_shift_m`` and larger than twice its
    standard error. PASS needs new-domain improvement (held-out RMS residual
    down by ``min_improvement``) and old-domain retention (measurements taken
    under earlier G versions explained no worse than by the published G, up
    to ``retention_tolerance_m``; vacuous, and recorded as ``n = 0``, when
    there are none)."""
    reg, ev = store.registry, store.evidence
    body = reg.published_body()
    recs = [r for r in ev.find(kind=FINGERTIP_KIND) if r.content.get("under_G") == body.G.version]
    episodes = list(dict.fromkeys(r.episode_id for r in recs))
    if len(episodes) < config.min_body_groups:
        return None, {"passed": False, "reason": f"{len(episodes)} episodes with fingertip measurements under "
                                                 f"{body.G.version}, {config.min_body_groups} needed"}
    r = np.array([x.content["r_ee_m"] for x in recs], float)
    g = np.array([x.content["opening_m"] for x in recs], float)
    pred, _ = _predicted(body, g)
    if not np.all(np.isfinite(pred)):
        return None, {"passed": False, "reason": "the published G has no supported offset at a measured opening"}
    res = r - pred
    fit = np.array([episodes.index(x.episode_id) % 2 == 0 for x in recs])
    delta = res[fit].mean(axis=0)
    se = res[fit].std(axis=0, ddof=1) / math.sqrt(max(int(fit.sum()), 1)) if fit.sum() > 1 else np.full(3, np.inf)
    shift = float(np.linalg.norm(delta))
    if shift < config.min_shift_m or not np.any(np.abs(delta) > 2 * se):
        return None, {"passed": False, "reason": f"no significant correction (|delta| {shift * 1e3:.2f} mm)",
                      "delta_m": delta.tolist()}
    rms_old = float(np.sqrt(np.mean(np.sum(res[~fit] ** 2, axis=1))))
    rms_new = float(np.sqrt(np.mean(np.sum((res[~fit] - delta) ** 2, axis=1))))
    improved = rms_new <= (1.0 - config.min_improvement) * rms_old
    # old domain: measurements taken under earlier G versions must not be explained worse
    old = [x for x in ev.find(kind=FINGERTIP_KIND) if x.content.get("under_G") not in (None, body.G.version)]
    old_rms = {"published": None, "candidate": None}
    retained = True
    if old:
        ro = np.array([x.content["r_ee_m"] for x in old], float)
        po, _ = _predicted(body, np.array([x.content["opening_m"] for x in old], float))
        old_rms = {"published": float(np.sqrt(np.mean(np.sum((ro - po) ** 2, axis=1)))),
                   "candidate": float(np.sqrt(np.mean(np.sum((ro - po - delta) ** 2, axis=1))))}
        retained = old_rms["candidate"] <= old_rms["published"] + config.retention_tolerance_m
    cand = corrected_fingertip_body(body, delta, source_ids=[x.record_id for x in recs],
                                    note=f"fingertip-centre offset refitted from {int(fit.sum())} task "
                                         f"measurements on {len(episodes[::2])} episodes")
    return cand, {"passed": bool(improved and retained), "delta_m": delta.tolist(),
                  "heldout_rms_m": {"published": rms_old, "candidate": rms_new},
                  "new_domain_improvement": bool(improved), "old_domain_retention": bool(retained),
                  "old_domain": {"n": len(old), "rms_m": old_rms},
                  "fit_episodes": episodes[::2], "heldout_episodes": episodes[1::2],
                  "source_ids": [x.record_id for x in recs],
                  "note": "G validated on held-out task episodes (new domain) and against the published envelope"}


# ------------------------------------------------------------------ K
def _registrations(ev) -> list:
    return [r for r in ev.find(kind="validation") if r.content.get("what") == "rule candidate registration"]


def _reported(ev) -> set[str]:
    return {r.content.get("registration_record_id") for r in ev.find(kind="validation")
            if r.content.get("what") == "validation report"}


def _block_ids(ev, event: str, after_seq: int, exclude_groups: set, plan) -> list[list[str | None]] | None:
    """The registered block's slots: the earliest ``slots_per_group`` events
    of each of the first ``n_groups`` new groups after registration; None
    until the block is filled."""
    per: dict[int, list] = {}
    for r in rule_events(ev, event=event, after_seq=after_seq):
        g = int(r.content["group"])
        if g in exclude_groups:
            continue
        per.setdefault(g, []).append(r)
    groups = sorted(per, key=lambda g: min(x.seq for x in per[g]))[:plan.n_groups]
    if len(groups) < plan.n_groups:
        return None
    out = []
    for g in groups:
        evs = sorted(per[g], key=lambda x: (float(x.content["t"]), x.seq))[:plan.slots_per_group]
        out.append([x.record_id for x in evs] + [None] * (plan.slots_per_group - len(evs)))
    return out


def _groups_of(ev, ids) -> set:
    out = set()
    for i in ids:
        try:
            out.add(int(ev.get(i).content["group"]))
        except Exception:
            continue
    return out


def _validate_registered(store, reg_rec, block_ids, config) -> dict:
    """Score a registered new candidate on its filled block; submit on PASS."""
    import dataclasses as dc

    import jax
    import jax.numpy as jnp

    from knowbody_jax.body import revision as rev
    from knowbody_jax.estimators import intervals as iv
    from knowbody_jax.estimators import rules as rl
    from knowbody_jax.store import Rule

    reg, ev = store.registry, store.evidence
    c = reg_rec.content
    bj = c["block"]
    G, S = bj["n_groups"], bj["slots_per_group"]
    blk = rl.register_block(G, S, margin=bj["margin"], min_groups=bj["min_groups"],
                            min_per_branch=bj["min_per_branch"], min_coverage=bj["min_coverage"], seed=bj["seed"],
                            rule_revision=bj["rule_revision"], block_id=bj["block_id"])
    flat = [e for row in block_ids for e in row]
    ids = [e if e is not None else "" for e in flat]
    records_g, y, _, _, _, ok = rev.load_events(ev, ids)
    x, x_err, fok = rev.feature_values(reg.published_body(), records_g, c["feature"], c["part"])
    m = len(ids)
    dt = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    good = ok[:m] & fok[:m]
    bf = rl.BlockFeatures(x=jnp.asarray(np.where(good, x[:m], 0.0).reshape(G, S), dt),
                          x_err=jnp.asarray(np.where(good, x_err[:m], 0.0).reshape(G, S), dt))
    frozen = rl.freeze_predictions(rev.candidate_from_json(c["frozen_candidate"]), bf)
    status = np.where(good, int(rl.SlotStatus.OBSERVED),
                      np.where(ok[:m], int(rl.SlotStatus.UNOBSERVED), int(rl.SlotStatus.PENDING)))
    out = rl.BlockOutcomes(y=jnp.asarray(np.asarray(y)[:m].reshape(G, S), iv.TRUTH_DTYPE),
                           status=jnp.asarray(status.reshape(G, S), jnp.int32))
    report = rl.validate(frozen, out, blk, rl.ValidationConfig())
    rep = {f.name: np.asarray(getattr(report, f.name)).tolist() for f in dc.fields(report)}
    rep = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in rep.items()}
    rep["reason_name"] = rl.ValidationReason(int(report.reason)).name
    rep_rec = ev.append("validation", {"what": "validation report", "rule_id": c["rule"]["rule_id"],
                                       "rule_version": c["rule"]["version"], "report": rep,
                                       "registration_record_id": reg_rec.record_id},
                        source_ids=[reg_rec.record_id] + sorted({e for e in flat if e and e in ev}))
    passed = bool(report.passed)
    res = {"rule_id": c["rule"]["rule_id"], "passed": passed, "reason": rep["reason_name"],
           "report_record_id": rep_rec.record_id, "candidate_id": None}
    if passed:
        rule = dc.replace(Rule.from_json(c["rule"]), validation_report_id=rep_rec.record_id)
        res["candidate_id"] = reg.submit_rule_candidate(rule, {"passed": True, "report_record_id": rep_rec.record_id})
    return res


def _register(store, rule, cand, event: str, episode_id: str, plan) -> str:
    from knowbody_jax.body import revision as rev

    block = {"n_groups": plan.n_groups, "slots_per_group": plan.slots_per_group, "margin": plan.margin,
             "min_groups": plan.min_groups, "min_per_branch": plan.min_per_branch,
             "min_coverage": plan.min_coverage, "seed": plan.seed, "rule_revision": int(cand.revision),
             "block_id": 0}
    ev = store.evidence
    rec = ev.append("validation", {
        "what": "rule candidate registration", "event": event, "rule": rule.to_json(), "feature": rule.feature,
        "part": PART, "frozen_candidate": rev.candidate_to_json(cand), "threshold": float(cand.threshold),
        "block": block, "body_id": store.registry.published_body().body_id,
        "requires": "new independent groups (episodes after this registration, not the discovery groups)"},
        episode_id=episode_id, source_ids=[i for i in rule.payload["discovery_event_ids"] if i in ev])
    return rec.record_id


def after_episode(store, episode_id: str, *, config: LearningConfig = LearningConfig()) -> dict:
    """The boundary step after ``episode_id`` ended (module docstring, steps
    1-5); returns what it did (also appended to E as a ``learning`` record).
    Requires no open episode (publication only at a boundary)."""
    from knowbody_jax.body import revision as rev
    from knowbody_jax.store import RuleStatus

    reg, ev = store.registry, store.evidence
    if reg.open_episode() is not None:
        raise rev.RevisionError(f"episode {reg.open_episode().episode_id!r} is open: learning publishes only "
                                "at an episode boundary")
    plan = config.plan()
    out: dict = {"episode_id": episode_id, "body": None, "revalidated": [], "validated": [], "discovered": [],
                 "registered": [], "published": []}
    # 1. B
    if config.learn_body:
        cand, verdict = fingertip_candidate(store, config)
        out["body"] = {k: v for k, v in verdict.items() if k != "source_ids"}
        if cand is not None:
            rep = rev.revise_between_episodes(store, episode_id, cand, verdict, block_plan=plan,
                                              note=f"G refitted from task evidence after {episode_id}")
            out["body"] |= {"candidate_body_id": cand.body_id, "published": rep.body_published,
                            "changed_components": list(rep.changed_components),
                            "withheld": [r["rule_id"] for r in rep.withheld],
                            "refitted": [r["rule_id"] for r in rep.refitted]}
    if config.learn_rules:
        K = reg.published_knowledge()
        body = reg.published_body()
        # 2. withheld refits with a registered block
        for rule in K.rules:
            blk_id = rule.payload.get("validation_block_record_id")
            if rule.status is not RuleStatus.WITHHELD or blk_id is None or blk_id not in ev:
                continue
            if any(c["kind"] == "rule" and c["object"]["rule_id"] == rule.rule_id
                   for c in reg.candidates(status="pending")):
                continue
            if any(r.content.get("block_record_id") == blk_id for r in ev.find(kind="validation")):
                continue  # its registered block was scored (a failed refit stays withheld)
            blk_rec = ev.get(blk_id)
            event = rule.context.get("event") or _event_of_context(rule.context.get("context_id"))
            ids = _block_ids(ev, event, blk_rec.seq, _groups_of(ev, rule.payload.get("discovery_event_ids", ())),
                             plan)
            if ids is None or event is None:
                continue
            v = rev.validate_withheld_rule(store, rule.rule_id, ids)
            out["revalidated"].append({"rule_id": rule.rule_id, "passed": v["passed"],
                                       "report_record_id": v["report_record_id"]})
        # 3. registered new candidates
        done = _reported(ev)
        open_events = set()
        for rr in _registrations(ev):
            if rr.record_id in done:
                continue
            c = rr.content
            deps = c["rule"]["body_dependencies"]
            if any(body.component_versions.get(k) != v for k, v in deps.items()):
                ev.append("validation", {"what": "validation report", "rule_id": c["rule"]["rule_id"],
                                         "registration_record_id": rr.record_id, "report": None,
                                         "superseded": f"the body changed since registration ({body.body_id}); "
                                                       "rediscovered under the new body"},
                          source_ids=[rr.record_id])
                continue
            ids = _block_ids(ev, c["event"], rr.seq, _groups_of(ev, c["rule"]["payload"]["discovery_event_ids"]),
                             plan)
            if ids is None:
                open_events.add(c["event"])
                continue
            out["validated"].append(_validate_registered(store, rr, ids, config))
        # 4. discovery
        pending = {c["object"]["rule_id"] for c in reg.candidates(status="pending") if c["kind"] == "rule"}
        for event, spec in EVENTS.items():
            rid = f"rule.{event}"
            if event in open_events or rid in K or rid in pending:
                continue
            recs = rule_events(ev, event=event)
            ids = [r.record_id for r in recs]
            if len({int(r.content["group"]) for r in recs}) < config.min_discovery_groups:
                continue
            rule, cand = rev.discover_rule(store, ids, body, rule_id=rid, feature=spec["feature"], part=PART,
                                           context_id=int(spec["context"]), effect=spec["effect"],
                                           action_relation=spec["action_relation"])
            out["discovered"].append({"rule_id": rid, "events": len(ids), "candidate": rule is not None,
                                      "reason": int(cand.reason)})
            if rule is None:
                continue
            rule = dataclasses.replace(rule, context=dict(rule.context) | {"event": event})
            out["registered"].append({"rule_id": rid, "record_id": _register(store, rule, cand, event, episode_id,
                                                                             plan),
                                      "threshold": float(cand.threshold)})
    # 5. publish at this boundary
    if reg.open_episode() is None and reg.candidates(status="pending"):
        b = reg.publish_pending()
        out["published"] = list(b.published)
        out["published_knowledge_id"] = b.published_knowledge_id
    h = reg.head()
    out["head"] = {"body_id": h[0], "knowledge_id": h[1]}
    ev.append("learning", out, episode_id=episode_id)
    return out


def _event_of_context(context_id) -> str | None:
    for name, spec in EVENTS.items():
        if spec["context"] == context_id:
            return name
    return None


# ------------------------------------------------------------------ context
def _statement(rule) -> str:
    p = rule.payload
    thr, pr = p.get("threshold"), p.get("p") or [None, None]
    if thr is None or None in pr:
        return f"{rule.action_relation}: {rule.effect}"
    if rule.feature == "tilt":
        return (f"{rule.action_relation}: P({rule.effect}) = {pr[1]:.2f} when the flange tilt >= "
                f"{math.degrees(thr):.1f} deg, {pr[0]:.2f} below ({p.get('n_groups')} groups; tilt of the tool "
                "axis from straight down, no body component)")
    return (f"{rule.action_relation}: P({rule.effect}) = {pr[1]:.2f} when {rule.feature} >= {thr * 1e3:.1f} mm, "
            f"{pr[0]:.2f} below ({p.get('n_groups')} groups; {rule.feature} of the {p.get('part', PART)} "
            "to the target along the approach, eq:relations)")


def knowledge_for_context(store, pin, M=None, features: Mapping[str, tuple[float, float] | None] | None = None
                          ) -> dict:
    """The ``knowledge`` block of ``PlannerInputs`` (WAVE2 interface 1):
    the episode's pinned K (with rules withheld during it) selected by
    applicability under the pin's configuration and component versions
    (``body.revision.select_rules``); conditions evaluated three-valued on
    measured feature intervals ``features`` (``{feature: (lo, hi)}``; absent
    = unknown, with the evidence to acquire). Applicable and undetermined
    rules are listed under ``applicable`` with per-condition truth; rules
    ineligible (withheld, retired, suspended, dependency changed) under
    ``withheld`` with their reason."""
    from knowbody_jax.body.revision import interval_evaluator, select_rules

    reg = store.registry
    K = reg.episode_knowledge(pin.episode_id)
    suspended = M.suspended() if M is not None and hasattr(M, "suspended") else None
    feats = dict(features or {})
    evaluator = interval_evaluator(feats)
    sel = select_rules(K, pin.config_id, pin.component_versions, evaluator, suspended)
    applicable = []
    for a in sel.applicable + sel.undetermined:
        r = K.get(a.rule_id)
        conds = []
        for c in r.conditions:
            truth = evaluator(r, c)
            v = feats.get(c.get("feature", r.feature))
            conds.append({"feature": c.get("feature", r.feature), "interval": c.get("threshold"),
                          "value": None if v is None else [float(v[0]), float(v[1])],
                          "truth": {True: "true", False: "false", None: "unknown"}[truth],
                          "acquire": None if truth is not None else
                          f"measure {c.get('feature', r.feature)} of the {r.context.get('part', PART)} before the "
                          f"{r.action_relation}"})
        applicable.append({"rule_id": r.rule_id, "statement": _statement(r), "conditions": conds,
                           "branch_probabilities": {"below": r.payload.get("p", [None, None])[0],
                                                    "above": r.payload.get("p", [None, None])[1],
                                                    "threshold_m": r.payload.get("threshold")},
                           "source_ids": list(r.source_event_ids), "version": r.version,
                           "verdict": a.verdict, "validation_report_id": r.validation_report_id})
    withheld = [{"rule_id": a.rule_id, "reason": a.reason} for a in sel.ineligible]
    return {"knowledge_id": pin.knowledge_id, "applicable": applicable, "withheld": withheld,
            "not_applicable": [{"rule_id": a.rule_id, "reason": a.reason} for a in sel.not_applicable]}


#: event type -> (task parameter suffix, the branch where the effect is expected)
TASK_PARAMS = {"grasp_hold": ("gap_threshold_m", "below"), "press_ink": ("gap_threshold_m", "below"),
               "pour_flow": ("tilt_threshold_rad", "above"), "push_contact": ("overshoot_threshold_m", "above")}


def task_params_from_knowledge(knowledge: Mapping) -> dict[str, float]:
    """Task parameters a skill reads from applicable published rules
    (``TASK_PARAMS``): ``rule.grasp_hold.gap_threshold_m`` /
    ``rule.press_ink.gap_threshold_m`` - the gap below which the effect is
    the likelier branch; ``rule.pour_flow.tilt_threshold_rad`` - the tilt
    above which water flows; ``rule.push_contact.overshoot_threshold_m`` -
    the overshoot above which the object moves. Only when the rule says so
    (the effect's branch has the larger probability); the threshold is in
    the feature's unit (``threshold_m`` of the context block, rad for the
    tilt)."""
    out: dict[str, float] = {}
    for r in knowledge.get("applicable", ()):
        bp = r.get("branch_probabilities") or {}
        lo, hi, thr = bp.get("below"), bp.get("above"), bp.get("threshold_m")
        event = str(r.get("rule_id", "")).removeprefix("rule.")
        if event not in TASK_PARAMS or None in (lo, hi, thr):
            continue
        name, side = TASK_PARAMS[event]
        if (lo > hi) if side == "below" else (hi > lo):
            out[f"{r['rule_id']}.{name}"] = float(thr)
    return out
