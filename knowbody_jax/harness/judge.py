"""The judge: the only harness module that reads privileged simulator state.

Paper: section "Real-Robot Evaluation" (success is scored by the
experimenters, not by the system under test). The reviewer
(``harness.verifier``) decides from sensed evidence and may be wrong or
unsure; the reported success metric is the judge's verdict from the
simulator's ground truth (``MujocoRobot.success`` / ``privileged``,
``Task.success``). The judgement is recorded apart from the reviewer's
reviews, as a ``judgement`` evidence record, and never fed back to the
planner, the skills or the reviewer.

``judge(robot) -> Judgement``; ``record_judgement(evidence, judgement,
episode_id, verifier_success, source_ids)`` appends the record with the
reviewer's completion verdict next to it and whether they disagree.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

from knowbody_jax.wire import jsonable

__all__ = ["Judgement", "judge", "record_judgement"]


@dataclasses.dataclass(frozen=True)
class Judgement:
    """``success`` (the task's ground-truth success criterion), ``details``
    (``Task.success``'s quantities) and ``objects`` (ground-truth object
    poses at judgement time); ``privileged`` is always True."""

    success: bool
    details: Mapping[str, Any]
    objects: Mapping[str, Any]
    privileged: bool = True

    def to_json(self) -> dict:
        return jsonable({"success": bool(self.success), "details": dict(self.details),
                         "objects": dict(self.objects), "privileged": True,
                         "source": "simulator ground truth (harness.judge); not available to the robot"})


def judge(robot) -> Judgement:
    """Score the episode from ``robot``'s privileged accessors (a robot
    without them cannot be judged: ValueError)."""
    succ = getattr(robot, "success", None)
    priv = getattr(robot, "privileged", None)
    if not callable(succ):
        raise ValueError(f"robot {getattr(robot, 'name', robot)!r} has no privileged success(): cannot judge")
    ok, details = succ()
    objects = (priv() or {}).get("objects", {}) if callable(priv) else {}
    return Judgement(bool(ok), dict(details), dict(objects))


def record_judgement(evidence, judgement: Judgement, *, episode_id: str, verifier_success: bool,
                     source_ids: Sequence[str] = ()):
    """Append the ``judgement`` record (the judge's verdict, the reviewer's
    completion verdict and whether they disagree)."""
    content = judgement.to_json() | {"episode_id": episode_id, "verifier_success": bool(verifier_success),
                                     "disagrees_with_verifier": bool(verifier_success) != bool(judgement.success)}
    return evidence.append("judgement", content, episode_id=episode_id,
                           source_ids=[s for s in source_ids if s in evidence])
