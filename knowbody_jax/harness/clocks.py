"""The four clocks and the task's resource budget (paper appendix "Harness
Execution and Timescales", table ``tab:clocks``; section "Tasks and metrics").

Clocks
------
- call ``i``: advances when a model role is invoked (planner, verifier and
  evidence-assistant calls are counted separately as well);
- interaction ``t``: advances when a new observation is captured or a
  dispatched action's achieved prefix is observed; read-only queries never
  advance it;
- episode ``e``: advances when a new physical evidence group begins (a process
  restart or pause does not by itself make a new group); ``t`` restarts at 0;
- task ``tau``: advances with a new task contract (goal, criteria, scope and
  the resource accounting shared by its episodes).

Reasoning-round limits
----------------------
The paper's limits 30, 30, 80 and 100 are per *task*, not per clock: "The
respective reasoning-round limits are 30, 30, 80, and 100" for (a) duck
placement, (b) apple pushing, (c) writing and (d) pouring, and "A round is a
model decision in the interaction loop, rather than a robot motion segment".
So a round is one planner decision on the call clock ``i`` (planner role),
and the limit is part of the task ``tau``'s accounting, shared by all its
episodes ``e`` (a trial exceeding it is unsuccessful). ``REASONING_ROUND_LIMITS``
maps this project's simulated task names to them.

Accounting used here: a planner call that returns a final answer (valid or
rejected) is one round; a read-only tool call inside it is one analysis call
and no round; a re-ask after a rejected decision is a new round.

``Budget`` is a small mutable ledger (Python, not jitted) with a JSON form,
so a restarted process continues the same task's accounting.
"""

from __future__ import annotations

import dataclasses
import enum
import time
from collections.abc import Mapping

from knowbody_jax.harness.contracts import TaskContract

__all__ = [
    "RobotClock",
    "REASONING_ROUND_LIMITS",
    "ROLES",
    "Resource",
    "Clocks",
    "Charge",
    "Budget",
    "StampedEvidence",
]

#: Section "Tasks and metrics": duck placement 30, apple pushing 30, writing 80, pouring 100.
REASONING_ROUND_LIMITS: Mapping[str, int] = {"duck_box": 30, "push_apple": 30, "marker_write": 80, "pour": 100}

ROLES = ("planner", "verifier", "assistant")


class Resource(str, enum.Enum):
    REASONING_ROUND = "reasoning_round"  # one planner decision (call clock i, planner role)
    MODEL_CALL = "model_call"  # a verifier or assistant call (planner calls come with rounds)
    ANALYSIS_CALL = "analysis_call"  # a read-only tool / query call inside a model call
    DIAGNOSTIC_ACTION = "diagnostic_action"  # a motion that carries an evidence request
    INTERACTION = "interaction"  # interaction clock t


@dataclasses.dataclass(frozen=True)
class Clocks:
    """Indices ``i`` (model calls in this task), ``t`` (interactions in this
    episode), ``e`` (episode index, global), ``tau`` (task index).
    ``calls`` counts model calls per role: ((role, n), ...) sorted."""

    i: int = 0
    t: int = 0
    e: int = 0
    tau: int = 0
    calls: tuple[tuple[str, int], ...] = ()

    def calls_of(self, role: str) -> int:
        return dict(self.calls).get(role, 0)

    def advance_call(self, role: str = "planner", n: int = 1) -> Clocks:
        if role not in ROLES:
            raise ValueError(f"unknown model role {role!r}; roles: {ROLES}")
        c = dict(self.calls)
        c[role] = c.get(role, 0) + n
        return dataclasses.replace(self, i=self.i + n, calls=tuple(sorted(c.items())))

    def advance_interaction(self, n: int = 1) -> Clocks:
        return dataclasses.replace(self, t=self.t + n)

    def new_episode(self) -> Clocks:
        return dataclasses.replace(self, e=self.e + 1, t=0)

    def new_task(self) -> Clocks:
        """A new task contract: ``tau`` + 1, the call count restarts (its
        accounting is the new task's), a new episode begins."""
        return Clocks(i=0, t=0, e=self.e + 1, tau=self.tau + 1, calls=())

    def to_json(self) -> dict:
        return {"i": self.i, "t": self.t, "e": self.e, "tau": self.tau, "calls": dict(self.calls)}

    @classmethod
    def from_json(cls, d: Mapping) -> Clocks:
        return cls(i=int(d["i"]), t=int(d["t"]), e=int(d["e"]), tau=int(d["tau"]),
                   calls=tuple(sorted((str(k), int(v)) for k, v in dict(d.get("calls", {})).items())))


@dataclasses.dataclass(frozen=True)
class Charge:
    """Result of ``Budget.charge``.

    ``ok``: the units were granted (and counted); ``exhausted``: no unit of
    this resource remains after this charge (or the charge was refused);
    ``reason``: why, in words, when ``exhausted`` (else None).
    """

    resource: Resource
    ok: bool
    exhausted: bool
    reason: str | None
    used: int
    limit: int | None

    @property
    def remaining(self) -> int | None:
        return None if self.limit is None else max(self.limit - self.used, 0)


_LIMIT_NAMES = {
    Resource.REASONING_ROUND: "reasoning-round",
    Resource.MODEL_CALL: "model-call",
    Resource.ANALYSIS_CALL: "analysis-call",
    Resource.DIAGNOSTIC_ACTION: "diagnostic-action",
    Resource.INTERACTION: "interaction",
}


class Budget:
    """The resource ledger of one task ``tau`` (limits from its contract).

    Limits (``None`` = unlimited, still counted): reasoning rounds
    (``max_reasoning_rounds`` of the contract, else ``REASONING_ROUND_LIMITS``
    by ``task_name``), model calls of every role (``max_model_calls``; a
    planner round is a model call too), analysis calls
    (``max_analysis_calls``), diagnostic actions (``max_diagnostic_actions``),
    interactions (``max_interactions``, not in the paper's contract; default
    None). Stagnation: ``stagnant`` once ``stagnation_window`` interactions
    pass without ``note_progress`` (a verifier trigger, not exhaustion).
    """

    def __init__(self, *, max_reasoning_rounds: int | None = None, max_model_calls: int | None = None,
                 max_analysis_calls: int | None = None, max_diagnostic_actions: int | None = None,
                 max_interactions: int | None = None, stagnation_window: int = 5, task_id: str = "",
                 clocks: Clocks | None = None):
        for name, v in (("max_reasoning_rounds", max_reasoning_rounds), ("max_model_calls", max_model_calls),
                        ("max_analysis_calls", max_analysis_calls),
                        ("max_diagnostic_actions", max_diagnostic_actions), ("max_interactions", max_interactions)):
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 0):
                raise ValueError(f"{name} must be a non-negative int or None, got {v!r}")
        if not isinstance(stagnation_window, int) or stagnation_window < 1:
            raise ValueError(f"stagnation_window must be a positive int, got {stagnation_window!r}")
        self.task_id = task_id
        self.limits: dict[Resource, int | None] = {
            Resource.REASONING_ROUND: max_reasoning_rounds,
            Resource.MODEL_CALL: max_model_calls,
            Resource.ANALYSIS_CALL: max_analysis_calls,
            Resource.DIAGNOSTIC_ACTION: max_diagnostic_actions,
            Resource.INTERACTION: max_interactions,
        }
        self.used: dict[Resource, int] = {r: 0 for r in Resource}
        self.stagnation_window = stagnation_window
        self.since_progress = 0
        self.clocks = clocks or Clocks()

    @classmethod
    def for_task(cls, contract: TaskContract, task_name: str | None = None, *, clocks: Clocks | None = None,
                 max_interactions: int | None = None) -> Budget:
        """The budget a task contract declares; the reasoning-round limit comes
        from ``contract.max_reasoning_rounds`` or else from
        ``REASONING_ROUND_LIMITS[task_name]`` (None when neither is set)."""
        rounds = contract.max_reasoning_rounds
        if rounds is None and task_name is not None:
            rounds = REASONING_ROUND_LIMITS.get(task_name)
        return cls(max_reasoning_rounds=rounds, max_model_calls=contract.max_model_calls,
                   max_analysis_calls=contract.max_analysis_calls,
                   max_diagnostic_actions=contract.max_diagnostic_actions, max_interactions=max_interactions,
                   stagnation_window=contract.stagnation_window, task_id=contract.task_id, clocks=clocks)

    # -- queries ----------------------------------------------------------
    def remaining(self, resource: Resource | str) -> int | None:
        r = Resource(resource)
        lim = self.limits[r]
        return None if lim is None else max(lim - self.used[r], 0)

    def _refusal(self, r: Resource, n: int) -> str | None:
        lim = self.limits[r]
        if lim is not None and self.used[r] + n > lim:
            what = f" for task {self.task_id}" if self.task_id else ""
            return f"{_LIMIT_NAMES[r]} limit {lim} reached{what} ({self.used[r]}/{lim} used, {n} more requested)"
        return None

    @property
    def exhausted(self) -> tuple[bool, str | None]:
        """Whether the task can take no further planner decision, and why
        (reasoning rounds or model calls used up)."""
        for r in (Resource.REASONING_ROUND, Resource.MODEL_CALL):
            why = self._refusal(r, 1)
            if why is not None:
                return True, why
        return False, None

    @property
    def stagnant(self) -> bool:
        return self.since_progress >= self.stagnation_window

    # -- charging ----------------------------------------------------------
    def charge(self, resource: Resource | str, n: int = 1, *, role: str = "planner") -> Charge:
        """Count ``n`` units of ``resource`` if the limits allow it.

        A refused charge counts nothing (``ok=False``). ``REASONING_ROUND``
        also counts ``n`` model calls and advances the call clock ``i``
        (planner role); ``MODEL_CALL`` advances ``i`` for ``role``;
        ``INTERACTION`` advances ``t`` and the stagnation counter.
        """
        r = Resource(resource)
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int, got {n!r}")
        if r is Resource.MODEL_CALL and role not in ROLES:
            raise ValueError(f"unknown model role {role!r}; roles: {ROLES}")
        linked = [r] + ([Resource.MODEL_CALL] if r is Resource.REASONING_ROUND else [])
        for x in linked:
            why = self._refusal(x, n)
            if why is not None:
                return Charge(r, ok=False, exhausted=True, reason=why, used=self.used[r], limit=self.limits[r])
        for x in linked:
            self.used[x] += n
        if r is Resource.REASONING_ROUND:
            self.clocks = self.clocks.advance_call("planner", n)
        elif r is Resource.MODEL_CALL:
            self.clocks = self.clocks.advance_call(role, n)
        elif r is Resource.INTERACTION:
            self.clocks = self.clocks.advance_interaction(n)
            self.since_progress += n
        why = None
        for x in linked:
            lim = self.limits[x]
            if lim is not None and self.used[x] >= lim:
                what = f" for task {self.task_id}" if self.task_id else ""
                why = f"{_LIMIT_NAMES[x]} limit {lim} now used up{what} ({self.used[x]}/{lim})"
                break
        return Charge(r, ok=True, exhausted=why is not None, reason=why, used=self.used[r], limit=self.limits[r])

    def summary(self) -> dict:
        """Remaining units per resource (None = unlimited), the clocks and
        stagnation, for the context's AUTHORITATIVE TASK METHOD CONTEXT."""
        return {"remaining": {r.value: self.remaining(r) for r in Resource},
                "used": {r.value: self.used[r] for r in Resource}, "clocks": self.clocks.to_json(),
                "stagnant": self.stagnant, "since_progress": self.since_progress}

    def note_progress(self) -> None:
        """A verified milestone: the stagnation counter restarts."""
        self.since_progress = 0

    def new_episode(self) -> None:
        """A new evidence group of the same task (accounting carries over)."""
        self.clocks = self.clocks.new_episode()

    def next_task(self, contract: TaskContract, task_name: str | None = None, *,
                  max_interactions: int | None = None) -> Budget:
        """The budget of the next task contract: ``tau`` + 1 and a new episode
        on the same run clocks (``Clocks.new_task``); nothing of this task's
        accounting carries over."""
        return Budget.for_task(contract, task_name, clocks=self.clocks.new_task(), max_interactions=max_interactions)

    # -- persistence ---------------------------------------------------------
    def to_json(self) -> dict:
        return {
            "task_id": self.task_id,
            "limits": {r.value: v for r, v in self.limits.items()},
            "used": {r.value: v for r, v in self.used.items()},
            "stagnation_window": self.stagnation_window,
            "since_progress": self.since_progress,
            "clocks": self.clocks.to_json(),
        }

    @classmethod
    def from_json(cls, d: Mapping) -> Budget:
        lim = {Resource(k): v for k, v in d["limits"].items()}
        b = cls(max_reasoning_rounds=lim[Resource.REASONING_ROUND], max_model_calls=lim[Resource.MODEL_CALL],
                max_analysis_calls=lim[Resource.ANALYSIS_CALL],
                max_diagnostic_actions=lim[Resource.DIAGNOSTIC_ACTION], max_interactions=lim[Resource.INTERACTION],
                stagnation_window=int(d["stagnation_window"]), task_id=d.get("task_id", ""),
                clocks=Clocks.from_json(d["clocks"]))
        b.used = {Resource(k): int(v) for k, v in d["used"].items()}
        b.since_progress = int(d["since_progress"])
        return b

    def __repr__(self) -> str:
        parts = ", ".join(f"{r.value}={self.used[r]}/{self.limits[r]}" for r in Resource)
        return f"Budget({self.task_id!r}: {parts}; clocks={self.clocks.to_json()})"


class StampedEvidence:
    """An evidence store view that writes the current clocks into every
    mapping record it appends (``content["clocks"] = clocks().to_json()``,
    table ``tab:clocks``); reads and everything else go to ``evidence``.
    ``clocks``: a callable returning the current ``Clocks`` (e.g.
    ``lambda: budget.clocks``), read at each append."""

    def __init__(self, evidence, clocks):
        self._evidence = evidence
        self._clocks = clocks

    @property
    def unwrapped(self):
        return self._evidence

    def append(self, kind: str, content, **kw):
        if isinstance(content, Mapping) and "clocks" not in content:
            content = dict(content) | {"clocks": self._clocks().to_json()}
        return self._evidence.append(kind, content, **kw)

    def __contains__(self, record_id) -> bool:
        return record_id in self._evidence

    def __getattr__(self, name):
        return getattr(self._evidence, name)


class RobotClock:
    """Time spent inside a robot's methods (outermost calls only): physics,
    rendering and simulator reads. ``wrap(robot)`` times every public
    method of that robot object (its class is swapped for a timed
    subclass); ``seconds``, ``calls``. Episode wall time minus ``seconds``
    is the harness's own time (planner, queries, gates, perception,
    verifier, context, evidence writes)."""

    def __init__(self):
        self.seconds, self.calls, self._depth = 0.0, 0, 0

    def wrap(self, robot):
        clock = self

        class Timed(type(robot)):
            pass

        for name in dir(type(robot)):
            attr = getattr(type(robot), name)
            if name.startswith("_") or not callable(attr) or isinstance(attr, type):
                continue

            def timed(self, *a, __f=attr, **k):
                clock._depth += 1
                t0 = time.perf_counter()
                try:
                    return __f(self, *a, **k)
                finally:
                    clock._depth -= 1
                    if clock._depth == 0:
                        clock.seconds += time.perf_counter() - t0
                        clock.calls += 1

            setattr(Timed, name, timed)
        robot.__class__ = Timed
        return robot
