"""Label statistics of a dataset, accumulated per shard and merged into the manifest."""

from __future__ import annotations

from typing import Any

import numpy as np

from sparq.failures import BRANCH_NAMES
from sparq.planning.reward import NUM_CLASSES

RULES = 7
HIST_EDGES = np.arange(-1.0, 256.0, 1.0)  # reward histogram: unit bins over (-1, 255)


class GroupStats:
    """Counts over valid plans and candidate plans: classes (overall and per failure branch),
    per-rule violations and the reward histogram."""

    def __init__(self) -> None:
        self.groups = 0
        self.samples = 0
        self.plans = 0
        self.cls_all = np.zeros(NUM_CLASSES, np.int64)
        self.cls_candidate = np.zeros(NUM_CLASSES, np.int64)
        self.branch_samples = {b: 0 for b in BRANCH_NAMES}
        self.branch_cls_all = {b: np.zeros(NUM_CLASSES, np.int64) for b in BRANCH_NAMES}
        self.branch_cls_candidate = {b: np.zeros(NUM_CLASSES, np.int64) for b in BRANCH_NAMES}
        self.violations = np.zeros(RULES, np.int64)
        self.violations_candidate = np.zeros(RULES, np.int64)
        self.hist = np.zeros(len(HIST_EDGES) - 1, np.int64)
        self.hist_candidate = np.zeros(len(HIST_EDGES) - 1, np.int64)

    def add(self, mask: np.ndarray, labels: dict[str, np.ndarray]) -> None:
        cls, rew, rob = labels["cls"][:, mask], labels["reward"][:, mask], labels["robustness"][:, mask]
        K = cls.shape[0]
        cand = labels["candidate"].astype(np.int64)
        cand_cls = labels["cls"][np.arange(K), cand]
        cand_rew = labels["reward"][np.arange(K), cand]
        cand_rob = labels["robustness"][np.arange(K), cand]
        self.groups += 1
        self.samples += K
        self.plans += cls.size
        self.cls_all += np.bincount(cls.ravel(), minlength=NUM_CLASSES)
        self.cls_candidate += np.bincount(cand_cls, minlength=NUM_CLASSES)
        for k in range(K):
            b = int(labels["branch"][k])
            self.branch_samples[b] += 1
            self.branch_cls_all[b] += np.bincount(cls[k], minlength=NUM_CLASSES)
            self.branch_cls_candidate[b][int(cand_cls[k])] += 1
        self.violations += (rob <= 0).reshape(-1, RULES).sum(axis=0)
        self.violations_candidate += (cand_rob <= 0).sum(axis=0)
        self.hist += np.histogram(rew.ravel(), bins=HIST_EDGES)[0]
        self.hist_candidate += np.histogram(cand_rew, bins=HIST_EDGES)[0]

    def to_json(self) -> dict[str, Any]:
        return {"stats": {
            "groups": self.groups, "samples": self.samples, "plans": self.plans,
            "class_counts": self.cls_all.tolist(), "candidate_class_counts": self.cls_candidate.tolist(),
            "branch_samples": {BRANCH_NAMES[b]: n for b, n in self.branch_samples.items()},
            "branch_class_counts": {BRANCH_NAMES[b]: v.tolist() for b, v in self.branch_cls_all.items()},
            "branch_candidate_class_counts": {BRANCH_NAMES[b]: v.tolist() for b, v in self.branch_cls_candidate.items()},
            "rule_violations": self.violations.tolist(),
            "candidate_rule_violations": self.violations_candidate.tolist(),
            "reward_hist": self.hist.tolist(), "candidate_reward_hist": self.hist_candidate.tolist(),
        }}


def merge_stats(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Sum the ``stats`` blocks of several shards (nested dicts of counts and count lists)."""
    def add(a: Any, b: Any) -> Any:
        if isinstance(a, dict):
            return {k: add(a[k], b[k]) for k in a}
        if isinstance(a, list):
            return [x + y for x, y in zip(a, b)]
        return a + b

    out = None
    for it in items:
        out = it if out is None else add(out, it)
    return out or GroupStats().to_json()["stats"]


def shares(counts: list[int]) -> list[float]:
    tot = sum(counts)
    return [c / tot if tot else 0.0 for c in counts]
