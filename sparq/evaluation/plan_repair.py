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

import numpy as np

from sparq.evaluation.methods import MethodOutput
from sparq.models.intervals import ratio_estimate
from sparq.evaluation.samples import SampleRecord
from sparq.monitor.repair import REASONS, choose_repair
from sparq.planning.reward import CRITICAL, RISKY, SAFE

# How the rule chose (``Repair.reason``): the runtime monitor's one rule and its names.
KEPT, REPAIRED_SAFE, REPAIRED_RISKY, LEAST_CRITICAL = REASONS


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
