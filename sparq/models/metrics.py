"""Classification metrics of a stage, over all valid plans and over candidate plans (SPEC 10).

Names (``{stage}/`` is prepended by the LightningModule; candidates get ``cand/`` as well):
``acc`` (plain accuracy), ``acc_balanced`` (macro accuracy = mean per-class recall; what the
paper calls accuracy), ``precision_macro``, ``recall_macro``, ``f1_macro``, ``auroc_macro``,
per class ``acc_{c}``, ``precision_{c}``, ``recall_{c}``, ``f1_{c}``, ``auroc_{c}`` for c in
safe, risky, critical, and the confusion matrix as counts ``cm/{true}_as_{pred}``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn
from torchmetrics import MetricCollection
from torchmetrics.classification import (
    MulticlassAccuracy, MulticlassAUROC, MulticlassConfusionMatrix, MulticlassF1Score,
    MulticlassPrecision, MulticlassRecall,
)

from sparq.models.intervals import confusion_report
from sparq.planning.reward import CLASS_NAMES, NUM_CLASSES


def _hard_metrics() -> MetricCollection:
    C = NUM_CLASSES
    return MetricCollection({
        "acc": MulticlassAccuracy(C, average="micro"),
        "acc_balanced": MulticlassAccuracy(C, average="macro"),
        "acc_per_class": MulticlassAccuracy(C, average="none"),
        "precision_macro": MulticlassPrecision(C, average="macro"),
        "precision_per_class": MulticlassPrecision(C, average="none"),
        "recall_macro": MulticlassRecall(C, average="macro"),
        "recall_per_class": MulticlassRecall(C, average="none"),
        "f1_macro": MulticlassF1Score(C, average="macro"),
        "f1_per_class": MulticlassF1Score(C, average="none"),
        "cm": MulticlassConfusionMatrix(C),
    }, compute_groups=False)  # equal collective calls on every rank, updated or not


def _soft_metrics(thresholds: int | None) -> MetricCollection:
    C = NUM_CLASSES
    return MetricCollection({
        "auroc_macro": MulticlassAUROC(C, average="macro", thresholds=thresholds),
        "auroc_per_class": MulticlassAUROC(C, average="none", thresholds=thresholds),
    }, compute_groups=False)  # equal collective calls on every rank, updated or not


def _flatten(values: dict[str, Tensor], prefix: str) -> dict[str, Tensor]:
    out: dict[str, Tensor] = {}
    for name, v in values.items():
        if name == "cm":
            for i, t in enumerate(CLASS_NAMES):
                for j, p in enumerate(CLASS_NAMES):
                    out[f"{prefix}cm/{t}_as_{p}"] = v[i, j].float()
        elif name.endswith("_per_class"):
            base = name[: -len("_per_class")]
            for i, c in enumerate(CLASS_NAMES):
                out[f"{prefix}{base}_{c}"] = v[i]
        else:
            out[f"{prefix}{name}"] = v
    return out


class SafetyMetrics(nn.Module):
    """Accumulates predictions of one stage and computes every metric at once.

    ``auroc_thresholds``: None computes the exact AUROC (stores every score); an int bins the
    scores (constant memory, for large validation sets).
    """

    def __init__(self, auroc_thresholds: int | None = 200):
        super().__init__()
        self.plans_hard, self.plans_soft = _hard_metrics(), _soft_metrics(auroc_thresholds)
        self.cand_hard, self.cand_soft = _hard_metrics(), _soft_metrics(auroc_thresholds)
        self.count = 0  # plans seen since the last reset (on this rank)

    def update(self, preds: Tensor, probs: Tensor, target: Tensor,
               cand_preds: Tensor, cand_probs: Tensor, cand_target: Tensor) -> None:
        """``preds [M]`` classes, ``probs [M, 3]`` scores, ``target [M]`` of the valid plans, and
        the same for the candidate plans."""
        if target.numel():
            self.plans_hard.update(preds, target)
            self.plans_soft.update(probs, target)
            self.count += int(target.numel())
        if cand_target.numel():
            self.cand_hard.update(cand_preds, cand_target)
            self.cand_soft.update(cand_probs, cand_target)

    def compute(self) -> dict[str, Tensor]:
        out = {**_flatten(self.plans_hard.compute(), ""), **_flatten(self.plans_soft.compute(), "")}
        out.update(_flatten(self.cand_hard.compute(), "cand/"))
        out.update(_flatten(self.cand_soft.compute(), "cand/"))
        return out

    def reset(self) -> None:
        for m in (self.plans_hard, self.plans_soft, self.cand_hard, self.cand_soft):
            m.reset()
        self.count = 0


# Lightning metric names of the interval report's metrics (sparq.models.intervals names them
# as scikit-learn does).
_INTERVAL_NAMES = {"balanced_accuracy": "acc_balanced", "accuracy": "acc"}


class SceneConfusion:
    """Per-scene confusion counts of every valid plan of a stage, for 95 % intervals over
    scenes: the plans of one scene (and its K failures) are correlated, so a test split's
    uncertainty comes from its scenes, not its plans. Single process (the counts stay on the
    rank that saw them)."""

    def __init__(self) -> None:
        self.counts: dict[str, np.ndarray] = {}

    def update(self, keys: Sequence[str], preds: Tensor, target: Tensor, mask: Tensor) -> None:
        """``keys[b]``: ``"<scene>/<failure>"`` of sample b; ``preds``, ``target``, ``mask``: ``[B, N]``."""
        B = mask.shape[0]
        if len(keys) != B:
            raise ValueError(f"{len(keys)} sample keys for a batch of {B}")
        C2 = NUM_CLASSES * NUM_CLASSES
        row = torch.arange(B, device=mask.device)[:, None].expand_as(mask)
        idx = row[mask] * C2 + target[mask].long() * NUM_CLASSES + preds[mask].long()
        per_sample = torch.bincount(idx, minlength=B * C2).view(B, C2).cpu().numpy()
        for key, c in zip(keys, per_sample):
            scene = str(key).rsplit("/", 1)[0]
            if scene in self.counts:
                self.counts[scene] += c
            else:
                self.counts[scene] = c.astype(np.int64)

    @property
    def num_scenes(self) -> int:
        return len(self.counts)

    def intervals(self, replicates: int, confidence: float, seed: int) -> dict[str, tuple[float, float]]:
        """``{lightning metric name: (low, high)}`` from a bootstrap over the scenes seen."""
        per_scene = np.stack(list(self.counts.values())) if self.counts else np.zeros((0, NUM_CLASSES**2))
        report = confusion_report(per_scene, replicates=replicates, confidence=confidence, seed=seed)
        return {_INTERVAL_NAMES.get(k, k): (e.low, e.high) for k, e in report.items()}

    def reset(self) -> None:
        self.counts = {}
