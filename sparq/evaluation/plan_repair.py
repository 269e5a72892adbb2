"""Plan repair: the repair rule applied to any method's classes, and its evaluation.

The rule (the runtime monitor's, SPEC 11): keep the candidate when the method calls it Safe;
otherwise the plan called Safe that the planner ranks highest on the perceived scene; else the
highest-ranked plan called Risky; else the plan with the lowest Critical score (P(Critical) for
SPARQ; with no score at all, the candidate is kept). The same rule runs on every method's classes
so the comparison measures the classifier, not the rule.

The evaluation takes the samples whose candidate is not Safe on the monitored scene (the ones
where a repair is needed) and reports, per method: how the rule decided, the true class of the
plan it returns, how often no repair exists, the progress lost against the candidate and the
latency of the rule on top of the scores.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sparq.evaluation.methods import MethodOutput
from sparq.evaluation.metrics import ratio_estimate
from sparq.evaluation.samples import SampleRecord
from sparq.planning.reward import CRITICAL, RISKY, SAFE

# How the rule chose (``Repair.reason``).
KEPT, REPAIRED_SAFE, REPAIRED_RISKY, LEAST_CRITICAL = "candidate_safe", "safe", "risky", "least_critical"
REASONS = (KEPT, REPAIRED_SAFE, REPAIRED_RISKY, LEAST_CRITICAL)


@dataclass(frozen=True)
class Repair:
    index: int      # the plan to execute
    reason: str     # one of REASONS


def choose_repair(classes: np.ndarray, planner_score: np.ndarray, mask: np.ndarray, candidate: int,
                  critical_score: np.ndarray | None = None) -> Repair:
    """The repair rule (module docstring) on one sample's predicted ``classes [N]``;
    ``planner_score [N]``: the planner's ranking (higher is preferred), ``mask [N]``: valid plans."""
    classes, mask = np.asarray(classes), np.asarray(mask, bool)
    if not 0 <= candidate < len(classes) or not mask[candidate]:
        raise ValueError(f"candidate {candidate} is not a valid plan of {len(classes)} (mask)")
    if classes[candidate] == SAFE:
        return Repair(int(candidate), KEPT)
    rank = np.where(mask, np.asarray(planner_score, np.float64), -np.inf)
    for cls, reason in ((SAFE, REPAIRED_SAFE), (RISKY, REPAIRED_RISKY)):
        ok = mask & (classes == cls)
        if ok.any():
            return Repair(int(np.argmax(np.where(ok, rank, -np.inf))), reason)
    if critical_score is None:
        return Repair(int(candidate), LEAST_CRITICAL)
    return Repair(int(np.argmin(np.where(mask, np.asarray(critical_score, np.float64), np.inf))), LEAST_CRITICAL)


def repair_report(records: Sequence[SampleRecord], outputs: Sequence[MethodOutput], *, replicates: int = 1000,
                  confidence: float = 0.95, seed: int = 0, cluster: str = "scene") -> dict:
    """The plan-repair figures of one method over the samples whose candidate is truly not Safe.

    Shares (with scene-bootstrap intervals): ``true_{safe,risky,critical}``: true class of the
    plan the rule returns; ``reason_{...}``: how the rule decided (``candidate_safe``: the method
    missed the problem and keeps the candidate); ``no_safe_repair``: no plan called Safe;
    ``no_repair``: no plan called Safe or Risky. ``progress_lost_m``: mean path length of the
    candidate minus that of the returned plan, over the samples where the plan changed.
    ``rule_latency_ms``: median time of the rule per sample.
    """
    idx = [i for i, r in enumerate(records) if r.cls[r.candidate] != SAFE]
    n = len(idx)
    out: dict = {"samples": n, "scenes": len({records[i].scene_key for i in idx})}
    if n == 0:
        return out
    true_cls, reasons, lost, changed, seconds, clusters = [], [], [], [], [], []
    for i in idx:
        r, o = records[i], outputs[i]
        t0 = time.perf_counter()
        rep = choose_repair(o.classes, r.reward_perceived, r.mask, r.candidate, o.critical_score)
        seconds.append(time.perf_counter() - t0)
        true_cls.append(int(r.cls[rep.index]))
        reasons.append(rep.reason)
        changed.append(rep.index != r.candidate)
        lost.append(float(r.progress[r.candidate] - r.progress[rep.index]))
        clusters.append(r.log_id if cluster == "log" else r.scene_key)
    true_cls, reasons, changed, lost = np.array(true_cls), np.array(reasons), np.array(changed), np.array(lost)
    clusters = np.array(clusters)
    ones = np.ones(n)

    def share(hit: np.ndarray) -> dict:
        e = ratio_estimate(hit.astype(float), ones, clusters, replicates=replicates, confidence=confidence,
                           seed=seed)
        return {**e.as_dict(), "count": int(hit.sum())}

    for c, name in ((SAFE, "safe"), (RISKY, "risky"), (CRITICAL, "critical")):
        out[f"true_{name}"] = share(true_cls == c)
    for reason in REASONS:
        out[f"reason_{reason}"] = share(reasons == reason)
    out["no_safe_repair"] = share(np.isin(reasons, (REPAIRED_RISKY, LEAST_CRITICAL)))
    out["no_repair"] = share(reasons == LEAST_CRITICAL)
    out["changed"] = int(changed.sum())
    if changed.any():
        e = ratio_estimate(lost * changed, changed.astype(float), clusters, replicates=replicates,
                           confidence=confidence, seed=seed)
        out["progress_lost_m"] = e.as_dict()
    out["rule_latency_ms"] = {"median": float(np.median(seconds) * 1e3), "p90": float(np.quantile(seconds, 0.9) * 1e3)}
    return out
