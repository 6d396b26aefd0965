"""Working state M_t: current scene claims, attachments, progress, hypotheses.

Paper, section "Evidence Interpretation and Episode State" and appendix
"Task, Evidence, and State Records": M is rebuilt for each episode from
sensor-grounded updates and source-checked proposals; an entity, camera,
gripper, body or attachment change stales *only* the claims that depend on it.

Planner proposals (the decision contract's ``state_updates``) enter M only
through ``WorkingState.propose``: an update must cite evidence ids that exist
in E (``lookup``), it is recorded with its epistemic status (a planner's
update is at most ``model_assessed``: only sensor records are ``observed``)
and its dependencies (one ``entity`` per subject ref); a refused update is
kept in ``refused`` with its reason, so the next call can see why. Motions
that touch an object record it (``touch``): claims about that object made
before are stale, and a claim citing an observation older than the motion
that last touched its subject is stale at birth (``stale_note``).

Dependencies are revision counters. ``WorkingState.revisions`` maps a
dependency key ``(kind, name)`` - kind one of ``entity``, ``camera``,
``gripper``, ``attachment``, ``body`` - to its current revision. A claim
records the revision of every key it depends on when it is made; it is stale
as soon as any of those keys has moved on (``stale_reasons`` says which). A
regrasp is a new attachment revision: it stales claims that depend on that
attachment and leaves permanent finger geometry (in B) untouched.

Everything is a frozen dataclass; every "update" returns a new state. JSON
round trip: ``WorkingState.from_json(s.to_json()) == s``; the JSON also
carries derived fields (``stale``, ``depends_on_attachment``) for the model
view, which ``from_json`` ignores.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Iterable, Mapping
from typing import Any

from knowbody_jax.store.canonical import canonical_json, content_hash, normalize

__all__ = [
    "DEPENDENCY_KINDS",
    "EpistemicStatus",
    "AttachmentStatus",
    "Dependency",
    "SceneClaim",
    "Attachment",
    "ProgressItem",
    "Hypothesis",
    "Counterevidence",
    "PendingTest",
    "WorkingState",
    "StaleDependency",
    "RefusedUpdate",
    "PLANNER_EPISTEMIC",
    "MAX_REFUSED",
]

DEPENDENCY_KINDS = ("entity", "camera", "gripper", "attachment", "body")


class EpistemicStatus(str, enum.Enum):
    OBSERVED = "observed"          # read directly from a current view or sensor
    INFERRED = "inferred"          # derived from observations (program-assessed)
    MODEL_ASSESSED = "model_assessed"  # a model's reading of the evidence (a planner's proposal)
    HYPOTHESIS = "hypothesis"      # proposed, awaiting a discriminating test
    UNKNOWN = "unknown"            # cannot be determined from present evidence


#: The statuses a planner's proposal may carry (decision contract ``epistemic_status``).
PLANNER_EPISTEMIC = ("model_assessed", "hypothesis", "unknown")
#: Refused proposals kept in M (the newest).
MAX_REFUSED = 16


class AttachmentStatus(str, enum.Enum):
    ATTACHED = "attached"
    RELEASED = "released"
    UNCERTAIN = "uncertain"


def _check_kind(kind: str) -> None:
    if kind not in DEPENDENCY_KINDS:
        raise ValueError(f"dependency kind must be one of {DEPENDENCY_KINDS}, got {kind!r}")


@dataclasses.dataclass(frozen=True)
class Dependency:
    """A claim's dependence on ``(kind, name)`` at ``revision``.

    ``revision=None`` means "the current one" and is resolved by
    ``WorkingState.add_claim``.
    """

    kind: str
    name: str
    revision: int | None = None

    def __post_init__(self):
        _check_kind(self.kind)
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"dependency name must be a non-empty string, got {self.name!r}")

    @property
    def key(self) -> tuple[str, str]:
        return (self.kind, self.name)

    def to_json(self) -> dict:
        return {"kind": self.kind, "name": self.name, "revision": self.revision}

    @classmethod
    def from_json(cls, d: Mapping) -> Dependency:
        return cls(d["kind"], d["name"], d.get("revision"))


@dataclasses.dataclass(frozen=True)
class StaleDependency:
    """Why a claim is stale: it used ``claimed`` but ``(kind, name)`` is now ``current``."""

    kind: str
    name: str
    claimed: int
    current: int


@dataclasses.dataclass(frozen=True)
class SceneClaim:
    """A current-scene relation (paper listing "current-state records").

    ``value`` is any JSON value; numerical claims also give ``frame``,
    ``unit`` and ``uncertainty`` (or ``"unknown"``). ``views`` are the camera
    roles it was read from; ``source_ids`` the evidence records it rests on.
    """

    claim_id: str
    subject_refs: tuple[str, ...]
    relation: str
    value: Any
    epistemic_status: EpistemicStatus
    views: tuple[str, ...] = ()
    depends_on: tuple[Dependency, ...] = ()
    source_ids: tuple[str, ...] = ()
    observation_id: str | None = None
    frame: str | None = None
    unit: str | None = None
    uncertainty: Any = None
    t: int | None = None
    origin: str = "harness"  # "harness" (sensors, programs) | "planner" (a source-checked proposal)
    decision_id: str | None = None  # the decision record that proposed it
    stale_note: str = ""  # stale at birth: why (it cites evidence older than a change of its subject)

    def __post_init__(self):
        object.__setattr__(self, "epistemic_status", EpistemicStatus(self.epistemic_status))
        object.__setattr__(self, "subject_refs", tuple(self.subject_refs))
        object.__setattr__(self, "views", tuple(self.views))
        object.__setattr__(self, "depends_on", tuple(self.depends_on))
        object.__setattr__(self, "source_ids", tuple(self.source_ids))
        if not self.claim_id:
            raise ValueError("claim_id must be non-empty")
        object.__setattr__(self, "value", normalize(self.value))  # plain JSON (raises if not)
        object.__setattr__(self, "uncertainty", normalize(self.uncertainty))
        keys = [d.key for d in self.depends_on]
        if len(set(keys)) != len(keys):
            raise ValueError(f"claim {self.claim_id}: duplicate dependencies {keys}")

    @property
    def depends_on_attachment(self) -> bool:
        return any(d.kind == "attachment" for d in self.depends_on)

    def to_json(self) -> dict:
        return {
            "claim_id": self.claim_id,
            "subject_refs": list(self.subject_refs),
            "relation": self.relation,
            "value": self.value,
            "epistemic_status": self.epistemic_status.value,
            "views": list(self.views),
            "depends_on": [d.to_json() for d in self.depends_on],
            "depends_on_attachment": self.depends_on_attachment,
            "source_ids": list(self.source_ids),
            "observation_id": self.observation_id,
            "frame": self.frame,
            "unit": self.unit,
            "uncertainty": self.uncertainty,
            "t": self.t,
            "origin": self.origin,
            "decision_id": self.decision_id,
            "stale_note": self.stale_note,
        }

    @classmethod
    def from_json(cls, d: Mapping) -> SceneClaim:
        return cls(
            claim_id=d["claim_id"], subject_refs=tuple(d["subject_refs"]), relation=d["relation"],
            value=d["value"], epistemic_status=EpistemicStatus(d["epistemic_status"]),
            views=tuple(d.get("views", ())),
            depends_on=tuple(Dependency.from_json(x) for x in d.get("depends_on", ())),
            source_ids=tuple(d.get("source_ids", ())), observation_id=d.get("observation_id"),
            frame=d.get("frame"), unit=d.get("unit"), uncertainty=d.get("uncertainty"), t=d.get("t"),
            origin=d.get("origin", "harness"), decision_id=d.get("decision_id"), stale_note=d.get("stale_note", ""),
        )


def _vec3(v, label):
    if v is None:
        return None
    t = tuple(float(x) for x in v)
    if len(t) != 3:
        raise ValueError(f"{label} must have 3 components, got {len(t)}")
    canonical_json(list(t))  # finite
    return t


@dataclasses.dataclass(frozen=True)
class Attachment:
    """A held tool and its grip-to-tip relation (temporary: lives in M, not B).

    ``r_tip_ee`` (3,), metres, flange frame: offset from the flange origin
    to the tool's functional part; ``envelope`` (3,)
    non-negative half-widths of its error box. ``revision`` is this
    attachment's dependency revision (a regrasp is a new revision).
    """

    attachment_id: str
    revision: int
    status: AttachmentStatus
    tool: str
    functional_part: str
    r_tip_ee: tuple[float, float, float] | None = None
    envelope: tuple[float, float, float] | None = None
    frame: str = "flange"
    unit: str = "m"
    source_observation_id: str | None = None
    source_ids: tuple[str, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "status", AttachmentStatus(self.status))
        object.__setattr__(self, "r_tip_ee", _vec3(self.r_tip_ee, "r_tip_ee"))
        object.__setattr__(self, "envelope", _vec3(self.envelope, "envelope"))
        object.__setattr__(self, "source_ids", tuple(self.source_ids))
        if self.envelope is not None and min(self.envelope) < 0:
            raise ValueError(f"envelope half-widths must be >= 0, got {self.envelope}")
        if self.envelope is not None and self.r_tip_ee is None:
            raise ValueError("an envelope needs an offset r_tip_ee")
        if not isinstance(self.revision, int) or self.revision < 1:
            raise ValueError(f"attachment revision must be an int >= 1, got {self.revision!r}")

    @property
    def revision_id(self) -> str:
        return f"{self.attachment_id}@r{self.revision}"

    def to_json(self) -> dict:
        return {
            "attachment_id": self.attachment_id, "revision": self.revision,
            "revision_id": self.revision_id, "status": self.status.value, "tool": self.tool,
            "functional_part": self.functional_part,
            "r_tip_ee": None if self.r_tip_ee is None else list(self.r_tip_ee),
            "envelope": None if self.envelope is None else list(self.envelope),
            "frame": self.frame, "unit": self.unit,
            "source_observation_id": self.source_observation_id, "source_ids": list(self.source_ids),
        }

    @classmethod
    def from_json(cls, d: Mapping) -> Attachment:
        return cls(d["attachment_id"], int(d["revision"]), AttachmentStatus(d["status"]), d["tool"],
                   d["functional_part"], d.get("r_tip_ee"), d.get("envelope"), d.get("frame", "flange"),
                   d.get("unit", "m"), d.get("source_observation_id"), tuple(d.get("source_ids", ())))


_PROGRESS = ("met", "not_met", "unknown")
_HYP = ("open", "supported", "refuted", "withdrawn")
_TEST = ("pending", "done", "cancelled")


@dataclasses.dataclass(frozen=True)
class ProgressItem:
    criterion: str
    status: str = "unknown"   # met / not_met / unknown
    source_ids: tuple[str, ...] = ()
    note: str = ""

    def __post_init__(self):
        if self.status not in _PROGRESS:
            raise ValueError(f"progress status must be one of {_PROGRESS}, got {self.status!r}")
        object.__setattr__(self, "source_ids", tuple(self.source_ids))

    def to_json(self):
        return {"criterion": self.criterion, "status": self.status, "source_ids": list(self.source_ids),
                "note": self.note}

    @classmethod
    def from_json(cls, d):
        return cls(d["criterion"], d.get("status", "unknown"), tuple(d.get("source_ids", ())), d.get("note", ""))


@dataclasses.dataclass(frozen=True)
class Hypothesis:
    hypothesis_id: str
    statement: str
    status: str = "open"      # open / supported / refuted / withdrawn
    source_ids: tuple[str, ...] = ()

    def __post_init__(self):
        if self.status not in _HYP:
            raise ValueError(f"hypothesis status must be one of {_HYP}, got {self.status!r}")
        object.__setattr__(self, "source_ids", tuple(self.source_ids))

    def to_json(self):
        return {"hypothesis_id": self.hypothesis_id, "statement": self.statement, "status": self.status,
                "source_ids": list(self.source_ids)}

    @classmethod
    def from_json(cls, d):
        return cls(d["hypothesis_id"], d["statement"], d.get("status", "open"), tuple(d.get("source_ids", ())))


@dataclasses.dataclass(frozen=True)
class Counterevidence:
    """Evidence against a claim, body query or rule (``target_id``); stays
    visible until resolved."""

    counter_id: str
    target_id: str
    description: str
    source_ids: tuple[str, ...] = ()
    resolved: bool = False
    resolution: str = ""

    def __post_init__(self):
        object.__setattr__(self, "source_ids", tuple(self.source_ids))

    def to_json(self):
        return {"counter_id": self.counter_id, "target_id": self.target_id, "description": self.description,
                "source_ids": list(self.source_ids), "resolved": self.resolved, "resolution": self.resolution}

    @classmethod
    def from_json(cls, d):
        return cls(d["counter_id"], d["target_id"], d["description"], tuple(d.get("source_ids", ())),
                   bool(d.get("resolved", False)), d.get("resolution", ""))


@dataclasses.dataclass(frozen=True)
class PendingTest:
    """A diagnostic observation or action with a stated expectation and stop."""

    test_id: str
    purpose: str
    expected_observation: str
    stopping_condition: str
    hypothesis_ids: tuple[str, ...] = ()
    status: str = "pending"   # pending / done / cancelled
    result_ids: tuple[str, ...] = ()

    def __post_init__(self):
        if self.status not in _TEST:
            raise ValueError(f"test status must be one of {_TEST}, got {self.status!r}")
        object.__setattr__(self, "hypothesis_ids", tuple(self.hypothesis_ids))
        object.__setattr__(self, "result_ids", tuple(self.result_ids))

    def to_json(self):
        return {"test_id": self.test_id, "purpose": self.purpose,
                "expected_observation": self.expected_observation,
                "stopping_condition": self.stopping_condition, "hypothesis_ids": list(self.hypothesis_ids),
                "status": self.status, "result_ids": list(self.result_ids)}

    @classmethod
    def from_json(cls, d):
        return cls(d["test_id"], d["purpose"], d["expected_observation"], d["stopping_condition"],
                   tuple(d.get("hypothesis_ids", ())), d.get("status", "pending"), tuple(d.get("result_ids", ())))


@dataclasses.dataclass(frozen=True)
class RefusedUpdate:
    """A planner's state update that did not enter M, and why (shown to the
    next planner call)."""

    update: Any
    reason: str
    observation_id: str | None = None
    decision_id: str | None = None
    t: int = 0

    def __post_init__(self):
        object.__setattr__(self, "update", normalize(self.update))

    def to_json(self) -> dict:
        return {"update": self.update, "reason": self.reason, "observation_id": self.observation_id,
                "decision_id": self.decision_id, "t": self.t}

    @classmethod
    def from_json(cls, d: Mapping) -> RefusedUpdate:
        return cls(d["update"], d["reason"], d.get("observation_id"), d.get("decision_id"), int(d.get("t", 0)))


def _refusal(u: Any, lookup) -> str | None:
    """Why a proposed update cannot enter M (None: it can)."""
    if not isinstance(u, Mapping):
        return f"an update must be an object, got {type(u).__name__}"
    refs = u.get("subject_refs")
    if not isinstance(refs, (list, tuple)) or not refs or not all(isinstance(r, str) and r for r in refs):
        return "subject_refs must be a non-empty list of names"
    if not isinstance(u.get("relation"), str) or not u["relation"]:
        return "relation must be a non-empty string"
    ep = u.get("epistemic_status")
    if ep not in PLANNER_EPISTEMIC:
        return (f"epistemic_status {ep!r}: a planner's update is one of {', '.join(PLANNER_EPISTEMIC)} (only sensor "
                "records are observed)")
    src = u.get("source_ids")
    if not isinstance(src, (list, tuple)) or not src:
        return "cites no evidence: a state update must cite the evidence ids (in E) it rests on"
    missing = [i for i in src if not isinstance(i, str) or lookup(i) is None]
    if missing:
        return f"cites {', '.join(map(repr, missing[:4]))}, not evidence ids in E"
    return None


def _replace_by(items: tuple, attr: str, new) -> tuple:
    key = getattr(new, attr)
    kept = tuple(x for x in items if getattr(x, attr) != key)
    return tuple(sorted(kept + (new,), key=lambda x: getattr(x, attr)))


def _get_by(items: tuple, attr: str, key: str, what: str):
    for x in items:
        if getattr(x, attr) == key:
            return x
    raise KeyError(f"no {what} {key!r}")


@dataclasses.dataclass(frozen=True)
class WorkingState:
    """M_t for one episode. Collections are tuples sorted by id."""

    episode_id: str
    t: int = 0
    revisions: tuple[tuple[str, str, int], ...] = ()  # ((kind, name, revision), ...) sorted
    claims: tuple[SceneClaim, ...] = ()
    attachments: tuple[Attachment, ...] = ()
    progress: tuple[ProgressItem, ...] = ()
    hypotheses: tuple[Hypothesis, ...] = ()
    counterevidence: tuple[Counterevidence, ...] = ()
    pending_tests: tuple[PendingTest, ...] = ()
    touches: tuple[tuple[str, str, int], ...] = ()  # ((entity, execution id, its E seq), ...) the last per entity
    refused: tuple[RefusedUpdate, ...] = ()  # the newest MAX_REFUSED refused proposals, oldest first

    @classmethod
    def fresh(cls, episode_id: str, revisions: Mapping[tuple[str, str], int] | None = None) -> WorkingState:
        """An empty M for a new episode (optionally seeded revision counters)."""
        revs = tuple(sorted((k, n, int(r)) for (k, n), r in (revisions or {}).items()))
        for k, _, _ in revs:
            _check_kind(k)
        return cls(episode_id=episode_id, revisions=revs)

    # -- revisions -------------------------------------------------------
    def revision(self, kind: str, name: str) -> int:
        """Current revision of ``(kind, name)``; 0 if never changed."""
        _check_kind(kind)
        for k, n, r in self.revisions:
            if (k, n) == (kind, name):
                return r
        return 0

    def dep(self, kind: str, name: str) -> Dependency:
        """A dependency on ``(kind, name)`` at its current revision."""
        return Dependency(kind, name, self.revision(kind, name))

    def _with_revision(self, kind: str, name: str, rev: int) -> tuple:
        kept = tuple(x for x in self.revisions if (x[0], x[1]) != (kind, name))
        return tuple(sorted(kept + ((kind, name, rev),)))

    def bump(self, kind: str, name: str) -> WorkingState:
        """Record a change of an entity / camera / gripper / body (a new
        revision). Claims depending on it become stale; no others do.

        Attachments change through ``set_attachment`` / ``release_attachment``.
        """
        _check_kind(kind)
        if kind == "attachment":
            raise ValueError("attachments change through set_attachment / release_attachment")
        return dataclasses.replace(self, revisions=self._with_revision(kind, name, self.revision(kind, name) + 1))

    def advance(self, t: int | None = None) -> WorkingState:
        """Advance the interaction clock t (to ``t``, or by one)."""
        new_t = self.t + 1 if t is None else int(t)
        if new_t < self.t:
            raise ValueError(f"the interaction clock cannot go back ({self.t} -> {new_t})")
        return dataclasses.replace(self, t=new_t)

    # -- claims ----------------------------------------------------------
    def add_claim(self, claim: SceneClaim) -> WorkingState:
        """Add (or supersede, same id) a claim; unresolved dependency
        revisions are filled in with the current ones. A dependency given at
        an old revision is refused: the claim would be stale at birth."""
        deps = []
        for d in claim.depends_on:
            cur = self.revision(d.kind, d.name)
            if d.revision is None:
                d = Dependency(d.kind, d.name, cur)
            elif d.revision != cur:
                raise ValueError(f"claim {claim.claim_id} depends on {d.kind} {d.name!r} at revision "
                                 f"{d.revision}, but the current revision is {cur}")
            deps.append(d)
        if claim.depends_on_attachment:
            for d in deps:
                if d.kind == "attachment" and not any(a.attachment_id == d.name for a in self.attachments):
                    raise ValueError(f"claim {claim.claim_id} depends on unknown attachment {d.name!r}")
        claim = dataclasses.replace(claim, depends_on=tuple(deps), t=self.t if claim.t is None else claim.t)
        return dataclasses.replace(self, claims=_replace_by(self.claims, "claim_id", claim))

    def claim(self, claim_id: str) -> SceneClaim:
        return _get_by(self.claims, "claim_id", claim_id, "claim")

    def remove_claim(self, claim_id: str) -> WorkingState:
        self.claim(claim_id)
        return dataclasses.replace(self, claims=tuple(c for c in self.claims if c.claim_id != claim_id))

    def stale_reasons(self, claim_id: str) -> tuple[StaleDependency, ...]:
        """The dependencies of a claim that have changed since it was made."""
        c = self.claim(claim_id)
        out = []
        for d in c.depends_on:
            cur = self.revision(d.kind, d.name)
            if cur != d.revision:
                out.append(StaleDependency(d.kind, d.name, int(d.revision), cur))
        return tuple(out)

    def is_stale(self, claim_id: str) -> bool:
        return bool(self.stale_reasons(claim_id)) or bool(self.claim(claim_id).stale_note)

    def stale_reason(self, claim_id: str) -> str:
        """Why a claim is stale, in words ("" when current)."""
        c = self.claim(claim_id)
        touched = {n: by for n, by, _ in self.touches}
        out = [c.stale_note] if c.stale_note else []
        for r in self.stale_reasons(claim_id):
            by = f" (moved by {touched[r.name]})" if r.kind == "entity" and r.name in touched else ""
            out.append(f"{r.kind} {r.name!r} changed since the claim (revision {r.claimed} -> {r.current}){by}")
        return "; ".join(out)

    def stale_claims(self) -> tuple[SceneClaim, ...]:
        return tuple(c for c in self.claims if self.is_stale(c.claim_id))

    def current_claims(self) -> tuple[SceneClaim, ...]:
        return tuple(c for c in self.claims if not self.is_stale(c.claim_id))

    # -- planner proposals and motions ---------------------------------------
    def touch(self, entity: str, *, by: str, seq: int) -> WorkingState:
        """A motion (execution record ``by``, E sequence number ``seq``) moved
        or contacted ``entity``: a new entity revision (its claims go stale)."""
        s = self.bump("entity", entity)
        kept = tuple(x for x in self.touches if x[0] != entity)
        return dataclasses.replace(s, touches=tuple(sorted(kept + ((entity, str(by), int(seq)),))))

    def propose(self, updates: Iterable[Any], *, lookup, observation_id: str | None = None,
                decision_id: str | None = None) -> tuple[WorkingState, list[str], list[RefusedUpdate]]:
        """Source-check the planner's proposed updates (decision contract
        ``state_updates``) and add the accepted ones as scene claims.

        ``lookup(id)``: the E record of an evidence id, None when E has none
        (it needs ``.seq`` and ``.kind``). An update is refused (kept in
        ``refused`` with its reason) when it cites no evidence, cites an id
        not in E, or is malformed. An accepted one becomes a claim
        ``planner:<relation>:<subjects>`` (superseding the same relation of
        the same subjects), depending on every subject entity at its current
        revision; a claim citing an observation older than the motion that
        last touched one of its subjects is stale at birth. Returns (M',
        accepted claim ids, refused updates)."""
        s = self
        accepted, refused = [], []
        touched = {n: (by, seq) for n, by, seq in self.touches}
        for u in updates:
            u = u.to_json() if hasattr(u, "to_json") else u
            why = _refusal(u, lookup)
            if why is not None:
                r = RefusedUpdate(u if isinstance(u, Mapping) else repr(u), why, observation_id, decision_id, s.t)
                refused.append(r)
                continue
            refs = tuple(dict.fromkeys(u["subject_refs"]))
            recs = [lookup(i) for i in u["source_ids"]]
            obs_seqs = [r.seq for r in recs if getattr(r, "kind", None) == "observation"]
            notes = []
            for ref in refs:
                if ref in touched and obs_seqs and max(obs_seqs) < touched[ref][1]:
                    notes.append(f"it cites an observation older than {touched[ref][0]}, which touched {ref!r}")
            cid = f"planner:{u['relation']}:{'+'.join(refs)}"
            claim = SceneClaim(cid, refs, u["relation"], u.get("value"), u["epistemic_status"],
                               depends_on=tuple(Dependency("entity", r) for r in refs),
                               source_ids=tuple(u["source_ids"]), observation_id=observation_id, origin="planner",
                               decision_id=decision_id, stale_note="; ".join(notes))
            s = s.add_claim(claim)
            accepted.append(cid)
        if refused:
            s = dataclasses.replace(s, refused=(s.refused + tuple(refused))[-MAX_REFUSED:])
        return s, accepted, refused

    # -- attachments -----------------------------------------------------
    def attachment(self, attachment_id: str) -> Attachment:
        return _get_by(self.attachments, "attachment_id", attachment_id, "attachment")

    def set_attachment(self, attachment_id: str, *, tool: str, functional_part: str,
                       r_tip_ee=None, envelope=None, status: str | AttachmentStatus = "attached",
                       source_observation_id: str | None = None,
                       source_ids: Iterable[str] = ()) -> WorkingState:
        """A new revision of an attachment (a grasp or regrasp, or a new
        grip-to-tip estimate). Stales the claims that depend on it."""
        rev = self.revision("attachment", attachment_id) + 1
        att = Attachment(attachment_id, rev, AttachmentStatus(status), tool, functional_part, r_tip_ee,
                         envelope, "flange", "m", source_observation_id, tuple(source_ids))
        return dataclasses.replace(self, attachments=_replace_by(self.attachments, "attachment_id", att),
                                   revisions=self._with_revision("attachment", attachment_id, rev))

    def release_attachment(self, attachment_id: str, *, source_observation_id: str | None = None,
                           source_ids: Iterable[str] = (), status: str = "released") -> WorkingState:
        """Release (or mark uncertain) an attachment: a new revision without an offset."""
        old = self.attachment(attachment_id)
        return self.set_attachment(attachment_id, tool=old.tool, functional_part=old.functional_part,
                                   status=status, source_observation_id=source_observation_id,
                                   source_ids=source_ids)

    # -- progress, hypotheses, counterevidence, tests --------------------
    def set_progress(self, criterion: str, status: str, source_ids: Iterable[str] = (), note: str = "") -> WorkingState:
        return dataclasses.replace(self, progress=_replace_by(
            self.progress, "criterion", ProgressItem(criterion, status, tuple(source_ids), note)))

    def add_hypothesis(self, h: Hypothesis) -> WorkingState:
        return dataclasses.replace(self, hypotheses=_replace_by(self.hypotheses, "hypothesis_id", h))

    def set_hypothesis_status(self, hypothesis_id: str, status: str, source_ids: Iterable[str] = ()) -> WorkingState:
        h = _get_by(self.hypotheses, "hypothesis_id", hypothesis_id, "hypothesis")
        return self.add_hypothesis(dataclasses.replace(h, status=status,
                                                       source_ids=h.source_ids + tuple(source_ids)))

    def add_counterevidence(self, c: Counterevidence) -> WorkingState:
        return dataclasses.replace(self, counterevidence=_replace_by(self.counterevidence, "counter_id", c))

    def resolve_counterevidence(self, counter_id: str, resolution: str) -> WorkingState:
        c = _get_by(self.counterevidence, "counter_id", counter_id, "counterevidence")
        return self.add_counterevidence(dataclasses.replace(c, resolved=True, resolution=resolution))

    def unresolved_counterevidence(self, target_id: str | None = None) -> tuple[Counterevidence, ...]:
        return tuple(c for c in self.counterevidence
                     if not c.resolved and (target_id is None or c.target_id == target_id))

    def suspended(self) -> dict[str, str]:
        """target id -> reason, for every target with unresolved counterevidence
        (feed to ``body.revision.applicable(..., suspended=...)``)."""
        out: dict[str, str] = {}
        for c in self.unresolved_counterevidence():
            out.setdefault(c.target_id, f"unresolved counterevidence {c.counter_id}: {c.description}")
        return out

    def add_test(self, test: PendingTest) -> WorkingState:
        return dataclasses.replace(self, pending_tests=_replace_by(self.pending_tests, "test_id", test))

    def complete_test(self, test_id: str, result_ids: Iterable[str] = (), status: str = "done") -> WorkingState:
        t = _get_by(self.pending_tests, "test_id", test_id, "test")
        return self.add_test(dataclasses.replace(t, status=status, result_ids=t.result_ids + tuple(result_ids)))

    # -- serialisation ---------------------------------------------------
    def to_json(self) -> dict:
        claims = []
        for c in self.claims:
            d = c.to_json()
            reasons = self.stale_reasons(c.claim_id)
            d["stale"] = self.is_stale(c.claim_id)
            d["stale_because"] = [dataclasses.asdict(r) for r in reasons]
            d["status"] = "stale" if d["stale"] else "current"
            d["stale_reason"] = self.stale_reason(c.claim_id) or None
            claims.append(d)
        return {
            "episode_id": self.episode_id,
            "t": self.t,
            "revisions": [{"kind": k, "name": n, "revision": r} for k, n, r in self.revisions],
            "claims": claims,
            "attachments": [a.to_json() for a in self.attachments],
            "progress": [p.to_json() for p in self.progress],
            "hypotheses": [h.to_json() for h in self.hypotheses],
            "counterevidence": [c.to_json() for c in self.counterevidence],
            "pending_tests": [p.to_json() for p in self.pending_tests],
            "touches": [{"entity": n, "by": by, "seq": q} for n, by, q in self.touches],
            "refused": [r.to_json() for r in self.refused],
        }

    @classmethod
    def from_json(cls, d: Mapping) -> WorkingState:
        revs = tuple(sorted((r["kind"], r["name"], int(r["revision"])) for r in d.get("revisions", ())))
        for k, _, _ in revs:
            _check_kind(k)
        s = cls(
            episode_id=d["episode_id"], t=int(d.get("t", 0)), revisions=revs,
            claims=tuple(sorted((SceneClaim.from_json(x) for x in d.get("claims", ())), key=lambda c: c.claim_id)),
            attachments=tuple(sorted((Attachment.from_json(x) for x in d.get("attachments", ())),
                                     key=lambda a: a.attachment_id)),
            progress=tuple(sorted((ProgressItem.from_json(x) for x in d.get("progress", ())),
                                  key=lambda p: p.criterion)),
            hypotheses=tuple(sorted((Hypothesis.from_json(x) for x in d.get("hypotheses", ())),
                                    key=lambda h: h.hypothesis_id)),
            counterevidence=tuple(sorted((Counterevidence.from_json(x) for x in d.get("counterevidence", ())),
                                         key=lambda c: c.counter_id)),
            pending_tests=tuple(sorted((PendingTest.from_json(x) for x in d.get("pending_tests", ())),
                                       key=lambda p: p.test_id)),
            touches=tuple(sorted((x["entity"], x["by"], int(x["seq"])) for x in d.get("touches", ()))),
            refused=tuple(RefusedUpdate.from_json(x) for x in d.get("refused", ())),
        )
        for a in s.attachments:
            if s.revision("attachment", a.attachment_id) != a.revision:
                raise ValueError(f"attachment {a.attachment_id} is at revision {a.revision} but the "
                                 f"revision table says {s.revision('attachment', a.attachment_id)}")
        for c in s.claims:
            for dep in c.depends_on:
                if dep.revision is None or dep.revision > s.revision(dep.kind, dep.name):
                    raise ValueError(f"claim {c.claim_id}: dependency {dep} is ahead of the revision table")
        return s

    def state_hash(self) -> str:
        """sha256 of the canonical JSON (for citing a state snapshot)."""
        return content_hash(self.to_json())
