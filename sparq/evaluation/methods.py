"""The methods the evaluation compares, behind one small interface.

A *method* has a ``name`` and ``classify(sample) -> MethodOutput``: the class of every plan of
the sample (0 Safe, 1 Risky, 2 Critical) and, where it has one, a Critical score (higher = more
critical: SPARQ's P(Critical), a baseline's negated reward) and class probabilities. It sees only
what a deployed monitor sees (perceived scene, report, plans). ``timed`` says whether its
runtime means anything: the evaluation times ``classify`` of timed methods, features included.

- :class:`SparqMethod`: anything with ``score(scene, report, plans)`` returning ``probs [N, 3]``
  and ``classes [N]`` (the runtime monitor's interface).
- :class:`BaselineMethod`: anything with ``classify(perceived_scene, report, plans)`` returning
  ``(robustness [N, 7], reward [N], classes [N])`` (the reachability baselines' interface).
- :class:`RuleCheck`: the rule hierarchy on the perceived scene plus the reported agent (the
  report taken as exact at t0, predicted like any agent): what a user could write in an
  afternoon, and the label function itself when reports are exact and futures predicted.
- :class:`MonteCarloRuleCheck`: the rule check on ``K`` agents drawn from the report model given
  the report (its errors and the fields it leaves out), a plan flagged by the worst class of the
  draws or a quantile of them.
- :class:`IgnoreMonitor`: the planner's own view, the labels of the perceived scene (what
  happens without a monitor).
- :class:`AlwaysCritical`: flags every plan (the trivially safe, useless reference).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from sparq.evaluation.samples import EvalSample
from sparq.failures import MonteCarloConfig, ReportConfig, complete_report, monte_carlo_rule_check, rule_check_labels
from sparq.planning.labeller import Labeller, LabellerConfig
from sparq.planning.reward import CRITICAL, RewardConfig, classify


@dataclass(frozen=True)
class MethodOutput:
    """Per-plan output of a method on one sample (``[N]`` over every plan row, valid or not)."""

    classes: np.ndarray
    critical_score: np.ndarray | None = None
    probs: np.ndarray | None = None


class Method(Protocol):
    name: str
    timed: bool

    def classify(self, sample: EvalSample) -> MethodOutput: ...


def _as_numpy(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def _check_output(name: str, out: MethodOutput, n: int) -> MethodOutput:
    if out.classes.shape != (n,):
        raise ValueError(f"method {name!r}: classes have shape {out.classes.shape}, expected ({n},)")
    if out.critical_score is not None and out.critical_score.shape != (n,):
        raise ValueError(f"method {name!r}: critical scores have shape {out.critical_score.shape}, expected ({n},)")
    return out


class ScorerByLog:
    """One scorer per log, each trained without that log (leave-one-log-out folds): a sample is
    scored by the scorer of its own log, so no model scores a log it saw in training."""

    def __init__(self, scorers: dict[str, Any], source: str):
        self.scorers, self.source = dict(scorers), source  # source: the folds file (for errors)

    def for_log(self, log_id: str) -> Any:
        if log_id not in self.scorers:
            raise ValueError(f"{self.source}: no fold for log {log_id!r} (its folds: {', '.join(sorted(self.scorers))}); "
                             f"every evaluated log needs the checkpoint trained without it")
        return self.scorers[log_id]


class SparqMethod:
    """SPARQ through a scorer with the runtime monitor's ``score(scene, report, plans)``, or
    through a :class:`ScorerByLog` (each sample scored by its log's fold)."""

    timed = True

    def __init__(self, scorer: Any, name: str = "SPARQ"):
        self.scorer, self.name = scorer, name

    def classify(self, sample: EvalSample) -> MethodOutput:
        scorer = self.scorer.for_log(sample.log_id) if isinstance(self.scorer, ScorerByLog) else self.scorer
        s = scorer.score(sample.perceived_scene, sample.report, sample.plans)
        probs = _as_numpy(s.probs).astype(np.float64)
        out = MethodOutput(classes=_as_numpy(s.classes).astype(np.int64), critical_score=probs[:, CRITICAL],
                           probs=probs)
        return _check_output(self.name, out, len(sample.plans.mask))


class BaselineMethod:
    """A baseline with ``classify(perceived_scene, report, plans)`` returning
    ``(robustness [N, 7], reward [N], classes [N])`` (the reachability baselines' interface)."""

    timed = True

    def __init__(self, baseline: Any, name: str, report_config: ReportConfig | None = None):
        self.baseline, self.name = baseline, name
        self.unknown = None if report_config is None else report_config.unknown

    def classify(self, sample: EvalSample) -> MethodOutput:
        report = sample.report
        if self.unknown is not None:  # a tube starts from a full state: unknown fields as the rule check assumes
            report = complete_report(report, sample.perceived_scene, self.unknown)
        _, reward, classes = self.baseline.classify(sample.perceived_scene, report, sample.plans)
        out = MethodOutput(classes=_as_numpy(classes).astype(np.int64),
                           critical_score=-_as_numpy(reward).astype(np.float64))
        return _check_output(self.name, out, len(sample.plans.mask))


class RuleCheck:
    """The rule check on the report (SPEC 11): ``Labeller(perceived scene, plans)`` plus the
    reported agent (:func:`sparq.failures.rule_check_labels`), with the dataset's labeller
    config. Timed whole (the labeller on the perceived scene included; the planner has that part
    already, so a planner-side deployment pays only the reported agent's column)."""

    name = "Rule check on the report"
    timed = True

    def __init__(self, labeller_config: LabellerConfig, report_config: ReportConfig | None = None):
        self.labeller_config = labeller_config
        self.unknown = None if report_config is None else report_config.unknown

    def classify(self, sample: EvalSample) -> MethodOutput:
        labels = rule_check_labels(Labeller(sample.perceived_scene, sample.plans, self.labeller_config), sample.report,
                                   self.unknown)
        out = MethodOutput(classes=np.asarray(labels.cls, np.int64),
                           critical_score=-np.asarray(labels.reward, np.float64))
        return _check_output(self.name, out, len(sample.plans.mask))


class MonteCarloRuleCheck:
    """The Monte-Carlo rule check (:func:`sparq.failures.monte_carlo_rule_check`) with the
    dataset's labeller and report model; the Critical score is the share of draws that make a
    plan Critical plus, to break ties, its negated mean reward (scaled to less than one draw).
    Draws come from a generator seeded per sample key, so a rerun gives the same classes."""

    timed = True

    def __init__(self, labeller_config: LabellerConfig, report_config: ReportConfig, mc: MonteCarloConfig,
                 seed: int = 0):
        self.labeller_config, self.report_config, self.mc, self.seed = labeller_config, report_config, mc, int(seed)
        q = "worst" if mc.quantile is None else f"q{mc.quantile:g}"
        self.name = f"MC rule check (K={mc.draws}, {q})"

    def classify(self, sample: EvalSample) -> MethodOutput:
        key = np.frombuffer(sample.key.encode(), np.uint8).astype(np.uint32)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, *key.tolist()]))
        lab = Labeller(sample.perceived_scene, sample.plans, self.labeller_config)
        cls, reward, critical_share = monte_carlo_rule_check(lab, sample.report, self.report_config, self.mc, rng)
        score = critical_share - np.tanh(reward) / (2.0 * self.mc.draws)
        out = MethodOutput(classes=cls, critical_score=score.astype(np.float64))
        return _check_output(self.name, out, len(sample.plans.mask))


class IgnoreMonitor:
    """The labels of the perceived scene: the planner's belief, as if no monitor existed."""

    name = "Ignore monitor"
    timed = False  # the planner computes these anyway; nothing runs at monitoring time

    def __init__(self, reward_config: RewardConfig):
        self.reward_config = reward_config

    def classify(self, sample: EvalSample) -> MethodOutput:
        r = np.asarray(sample.reward_perceived, np.float64)
        return MethodOutput(classes=classify(r, self.reward_config).astype(np.int64), critical_score=-r)


class AlwaysCritical:
    """Every plan Critical."""

    name = "Always Critical"
    timed = False

    def classify(self, sample: EvalSample) -> MethodOutput:
        return MethodOutput(classes=np.full(len(sample.plans.mask), CRITICAL, np.int64))
