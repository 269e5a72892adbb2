"""SPARQ as a general safety filter: catching the planner's own unsafe plans.

On branch-2 samples the report duplicates an agent the planner already perceived, so the
monitored scene's labels equal those without any perception failure: whatever is not Safe there
is the base planner's own mistake (a plan violating a rule on the scene it saw). The paper's
figure (96 %) is the share of those plans the monitor flags.

Definitions (every share with a scene-bootstrap interval):

- ``candidates``: over branch-2 samples whose candidate plan is truly not Safe (Risky or
  Critical), the share the method classifies as not Safe. This is what a filter in front of the
  executed plan catches.
- ``all_plans``: over every valid plan of the branch-2 samples that is truly not Safe, the share
  classified as not Safe (the same question for every plan the planner proposed).
- ``false_alarm_candidates`` / ``false_alarm_all_plans``: the share of truly Safe plans
  classified as not Safe (the price of the filter).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sparq.evaluation.methods import MethodOutput
from sparq.models.intervals import ratio_estimate
from sparq.evaluation.samples import SampleRecord
from sparq.failures import BRANCH_NOT_NEARBY
from sparq.planning.reward import SAFE


def safety_filter_report(records: Sequence[SampleRecord], outputs: Sequence[MethodOutput], *,
                         replicates: int = 1000, confidence: float = 0.95, seed: int = 0,
                         cluster: str = "scene") -> dict:
    """The general-safety-filter figures of one method (module docstring)."""
    idx = [i for i, r in enumerate(records) if r.branch == BRANCH_NOT_NEARBY]
    out: dict = {"samples": len(idx), "scenes": len({records[i].scene_key for i in idx})}
    if not idx:
        return out
    rows = {"candidates": ([], [], []), "all_plans": ([], [], [])}  # (unsafe, flagged, cluster) per entry
    for i in idx:
        r, o = records[i], outputs[i]
        c = r.log_id if cluster == "log" else r.scene_key
        unsafe, flagged = r.cls != SAFE, o.classes != SAFE
        rows["candidates"][0].append(unsafe[r.candidate])
        rows["candidates"][1].append(flagged[r.candidate])
        rows["candidates"][2].append(c)
        v = r.mask
        rows["all_plans"][0].extend(unsafe[v])
        rows["all_plans"][1].extend(flagged[v])
        rows["all_plans"][2].extend([c] * int(v.sum()))
    kw = dict(replicates=replicates, confidence=confidence, seed=seed)
    for name, (unsafe, flagged, clusters) in rows.items():
        unsafe, flagged, clusters = np.array(unsafe, bool), np.array(flagged, bool), np.array(clusters)
        out[name] = {**ratio_estimate((unsafe & flagged).astype(float), unsafe.astype(float), clusters, **kw).as_dict(),
                     "unsafe": int(unsafe.sum()), "flagged": int((unsafe & flagged).sum())}
        out[f"false_alarm_{name}"] = {
            **ratio_estimate((~unsafe & flagged).astype(float), (~unsafe).astype(float), clusters, **kw).as_dict(),
            "safe": int((~unsafe).sum())}
    return out
