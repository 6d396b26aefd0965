"""Knowledge K: published conditional action-effect rules and their eligibility.

Paper, section "Body-Conditioned Interaction" ("Rule applicability is checked
before relevance: a rule must match the current configuration, body
dependencies, and observed conditions") and table "Stores and Lifetimes"
(K is withheld on a false/unknown condition, changed dependency,
incompatible configuration, or counterevidence; only eligible rules are
ranked and shown). Eq. ``eq:dependency``: a rule derived under body
components D_r needs revalidation when D_r intersects the revised components.

A ``Rule`` carries an opaque ``payload`` (whatever the rules estimator
produced: threshold, branch probabilities, ...) plus the fields this module
checks: ``config_id``, ``body_dependencies`` (component -> version, e.g.
``{"G": "G-3fa2...", "R": "R-91c0..."}``), ``conditions`` and ``status``
(eligible / withheld / retired, with a reason).

The store keeps K; it does not evaluate it. Applicability (status,
suspension, configuration, body dependencies, then three-valued conditions
through ``estimators.intervals``) is ``knowbody_jax.body.revision``'s
(``applicable``, ``select_rules``); ``Knowledge.select`` calls it.

A ``Knowledge`` snapshot is an immutable set of rules with a content-hash id
(``kn_...``); withheld and retired rules stay in it, visible with reasons.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from knowbody_jax.store.canonical import content_hash, normalize

__all__ = [
    "RuleStatus",
    "Rule",
    "Knowledge",
    "changed_components",
]


class RuleStatus(str, enum.Enum):
    ELIGIBLE = "eligible"
    WITHHELD = "withheld"
    RETIRED = "retired"


@dataclasses.dataclass(frozen=True)
class Rule:
    """One rule of K (paper listing "validated-rule records").

    ``conditions``: JSON mappings, each with a ``name``; their meaning is the
    evaluator's (``interval_evaluator`` reads ``feature`` / ``op`` /
    ``threshold``). ``context``: matched action, orientation, support,
    surface and role conditions (used for relevance, after eligibility).
    """

    rule_id: str
    feature: str
    config_id: str
    body_dependencies: Mapping[str, str]
    conditions: tuple[Mapping[str, Any], ...] = ()
    context: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    action_relation: str = ""
    effect: str = ""
    payload: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    support: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    status: RuleStatus = RuleStatus.ELIGIBLE
    status_reason: str = ""
    version: int = 1
    parent_rule_version: int | None = None
    source_event_ids: tuple[str, ...] = ()
    counterexample_ids: tuple[str, ...] = ()
    validation_report_id: str | None = None

    def __post_init__(self):
        if not self.rule_id:
            raise ValueError("rule_id must be non-empty")
        object.__setattr__(self, "status", RuleStatus(self.status))
        object.__setattr__(self, "body_dependencies", {str(k): str(v) for k, v in
                                                       dict(self.body_dependencies).items()})
        conds = tuple(normalize(c) for c in self.conditions)
        names = []
        for c in conds:
            if not isinstance(c, dict) or not isinstance(c.get("name"), str) or not c["name"]:
                raise ValueError(f"rule {self.rule_id}: every condition is a mapping with a 'name', got {c!r}")
            names.append(c["name"])
        if len(set(names)) != len(names):
            raise ValueError(f"rule {self.rule_id}: duplicate condition names {names}")
        object.__setattr__(self, "conditions", conds)
        for f in ("context", "payload", "support"):
            object.__setattr__(self, f, normalize(dict(getattr(self, f))))
        object.__setattr__(self, "source_event_ids", tuple(self.source_event_ids))
        object.__setattr__(self, "counterexample_ids", tuple(self.counterexample_ids))
        if self.status is not RuleStatus.ELIGIBLE and not self.status_reason:
            raise ValueError(f"rule {self.rule_id}: a {self.status.value} rule needs a status_reason")

    def to_json(self) -> dict:
        return {
            "rule_id": self.rule_id, "version": self.version, "parent_rule_version": self.parent_rule_version,
            "feature": self.feature, "config_id": self.config_id,
            "body_dependencies": dict(sorted(self.body_dependencies.items())),
            "conditions": list(self.conditions), "context": self.context,
            "action_relation": self.action_relation, "effect": self.effect, "payload": self.payload,
            "support": self.support, "status": self.status.value, "status_reason": self.status_reason,
            "source_event_ids": list(self.source_event_ids), "counterexample_ids": list(self.counterexample_ids),
            "validation_report_id": self.validation_report_id,
        }

    @classmethod
    def from_json(cls, d: Mapping) -> Rule:
        return cls(
            rule_id=d["rule_id"], feature=d["feature"], config_id=d["config_id"],
            body_dependencies=d.get("body_dependencies", {}), conditions=tuple(d.get("conditions", ())),
            context=d.get("context", {}), action_relation=d.get("action_relation", ""),
            effect=d.get("effect", ""), payload=d.get("payload", {}), support=d.get("support", {}),
            status=RuleStatus(d.get("status", "eligible")), status_reason=d.get("status_reason", ""),
            version=int(d.get("version", 1)), parent_rule_version=d.get("parent_rule_version"),
            source_event_ids=tuple(d.get("source_event_ids", ())),
            counterexample_ids=tuple(d.get("counterexample_ids", ())),
            validation_report_id=d.get("validation_report_id"),
        )

    def content_id(self) -> str:
        return content_hash(self.to_json())


def changed_components(dependencies: Mapping[str, str], versions: Mapping[str, str]) -> tuple[str, ...]:
    """Components in ``dependencies`` whose version differs from (or is
    absent in) ``versions``: D_r intersect Delta D of eq:dependency."""
    return tuple(sorted(c for c, v in dependencies.items() if versions.get(c) != v))


@dataclasses.dataclass(frozen=True)
class Knowledge:
    """An immutable K snapshot: one current version per rule id, sorted."""

    rules: tuple[Rule, ...] = ()

    def __post_init__(self):
        rules = tuple(sorted(self.rules, key=lambda r: r.rule_id))
        ids = [r.rule_id for r in rules]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate rule ids in a knowledge snapshot: {ids}")
        object.__setattr__(self, "rules", rules)

    @property
    def knowledge_id(self) -> str:
        return "kn_" + content_hash(self.to_json())[:24]

    def get(self, rule_id: str) -> Rule:
        for r in self.rules:
            if r.rule_id == rule_id:
                return r
        raise KeyError(f"no rule {rule_id!r} in {self.knowledge_id}")

    def __contains__(self, rule_id: object) -> bool:
        return any(r.rule_id == rule_id for r in self.rules)

    def __len__(self) -> int:
        return len(self.rules)

    def with_rule(self, rule: Rule) -> Knowledge:
        """Add ``rule`` or replace the rule with the same id."""
        return Knowledge(tuple(r for r in self.rules if r.rule_id != rule.rule_id) + (rule,))

    def _set_status(self, rule_id: str, status: RuleStatus, reason: str) -> Knowledge:
        if not reason:
            raise ValueError("a reason is required")
        return self.with_rule(dataclasses.replace(self.get(rule_id), status=status, status_reason=reason))

    def withhold(self, rule_id: str, reason: str) -> Knowledge:
        return self._set_status(rule_id, RuleStatus.WITHHELD, reason)

    def retire(self, rule_id: str, reason: str) -> Knowledge:
        return self._set_status(rule_id, RuleStatus.RETIRED, reason)

    def dependent_on(self, component_versions: Mapping[str, str]) -> tuple[Rule, ...]:
        """Rules whose body dependencies differ from ``component_versions``
        (eq:dependency): these need revalidation under that body."""
        return tuple(r for r in self.rules if changed_components(r.body_dependencies, component_versions))

    def select(self, config_id: str, body_component_versions: Mapping[str, str],
               condition_evaluator: Callable | None, suspended: Mapping[str, str] | None = None,
               include_retired: bool = False):
        """Rules sorted by applicability verdict (``body.revision.select_rules``,
        which evaluates them; imported here on use: the store sits below body)."""
        from knowbody_jax.body.revision import select_rules

        return select_rules(self, config_id, body_component_versions, condition_evaluator, suspended,
                            include_retired)

    def to_json(self) -> dict:
        return {"rules": [r.to_json() for r in self.rules]}

    @classmethod
    def from_json(cls, d: Mapping) -> Knowledge:
        return cls(tuple(Rule.from_json(x) for x in d.get("rules", ())))

    @classmethod
    def of(cls, rules: Iterable[Rule]) -> Knowledge:
        return cls(tuple(rules))
