"""Plan repair: the repair rule applied to any method's classes, and its evaluation.

The rule (the runtime monitor's, SPEC 11): keep the candidate when the method calls it Safe;
otherwise the plan called Safe that the planner ranks highest on the perceived scene; else the
highest-ranked plan called Risky; else the plan with the lowest Critical score (P(Critical) for
SPARQ, the negated reward for a baseline; with no score at all, the plan the planner ranks
highest). The same rule runs on every method's classes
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

# How the rule chose (``Repair.reason``); the runtime monitor's names.
KEPT, REPAIRED_SAFE, REPAIRED_RISKY, LEAST_CRITICAL = "candidate_safe", "safe_alternative", "risky_alternative", "least_critical"
REASONS = (KEPT, REPAIRED_SAFE, REPAIRED_RISKY, LEAST_CRITICAL)


@dataclass(frozen=True)
class Repair:
    index: int      # the plan to execute
    cls: int        # its predicted class
    reason: str     # one of REASONS


def choose_repair(classes: np.ndarray, p_critical: np.ndarray, planner_reward: np.ndarray, candidate: int,
                  valid: np.ndarray | None = None) -> Repair:
    """The repair rule (module docstring) on one sample's predicted ``classes [N]``.

    ``p_critical [N]``: the method's Critical score (lower is safer; zeros for a method without
    one); ``planner_reward [N]``: the planner's ranking on the perceived scene (higher is
    preferred); ``valid [N]``: plan mask. Ties among Safe or Risky plans go to the lower Critical
    score, then the lower index; among all-Critical plans to the higher planner reward.
    This is the runtime monitor's rule with its signature, reasons and tie-breaks; it is kept
    here until the evaluation imports the monitor's own function.
    """
    classes = np.asarray(classes, np.int64)
    n = len(classes)
    p_critical = np.asarray(p_critical, np.float64)
    planner_reward = np.asarray(planner_reward, np.float64)
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    if p_critical.shape != (n,) or planner_reward.shape != (n,) or valid.shape != (n,):
        raise ValueError(f"choose_repair: p_critical, planner_reward and valid must have shape ({n},)")
    candidate = int(candidate)
    if not 0 <= candidate < n or not valid[candidate]:
        raise ValueError(f"choose_repair: candidate {candidate} is not a valid plan index (N = {n})")
    if classes[candidate] == SAFE:
        return Repair(candidate, SAFE, KEPT)
    for cls, reason in ((SAFE, REPAIRED_SAFE), (RISKY, REPAIRED_RISKY)):
        pool = np.flatnonzero(valid & (classes == cls))
        if len(pool):
            best = pool[np.lexsort((pool, p_critical[pool], -planner_reward[pool]))[0]]
            return Repair(int(best), cls, reason)
    pool = np.flatnonzero(valid)
    best = pool[np.lexsort((pool, -planner_reward[pool], p_critical[pool]))[0]]
    return Repair(int(best), int(classes[best]), LEAST_CRITICAL)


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
        score = np.zeros(len(o.classes)) if o.critical_score is None else o.critical_score
        rep = choose_repair(o.classes, score, r.reward_perceived, r.candidate, r.mask)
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
