"""Output heads (config group ``model/head``): what the network's per-plan outputs mean.

- ``classification``: 3 logits (0 Safe, 1 Risky, 2 Critical), cross-entropy with class weights.
- ``regression``: one number, the predicted reward R (SPEC 6.2); classes by the thresholds of
  SPEC 6.3 (Safe R > safe_above, Critical R < critical_below, Risky in between, inclusive).

Both give hard classes ``[M]`` and class scores ``[M, 3]`` (for AUROC): for regression the
scores are soft versions of the thresholds (sigmoids of width ``temperature``); the hard classes
always come from the thresholds themselves.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sparq.config import ConfigError, require
from sparq.planning.reward import CRITICAL, NUM_CLASSES, RISKY, SAFE



class ClassificationHead(nn.Module):
    out_dim = NUM_CLASSES

    def __init__(self, class_weights: list[float], label_smoothing: float = 0.0):
        super().__init__()
        require(len(class_weights) == NUM_CLASSES and all(w > 0 for w in class_weights),
                "model.head.class_weights", f"must be {NUM_CLASSES} positive numbers, got {list(class_weights)}")
        require(0.0 <= label_smoothing < 1.0, "model.head.label_smoothing", f"must be in [0, 1), got {label_smoothing}")
        self.register_buffer("class_weights", torch.tensor(list(class_weights), dtype=torch.float32))
        self.label_smoothing = float(label_smoothing)

    def loss(self, out: Tensor, cls: Tensor, reward: Tensor) -> Tensor:
        """Weighted cross-entropy over the ``[M]`` valid plans (``out [M, 3]``)."""
        return F.cross_entropy(out, cls, weight=self.class_weights, label_smoothing=self.label_smoothing)

    def probs(self, out: Tensor) -> Tensor:
        return out.softmax(dim=-1)

    def classes(self, out: Tensor) -> Tensor:
        return out.argmax(dim=-1)


class RegressionHead(nn.Module):
    """Predicts R normalised as ``(R - reward_offset) / reward_scale``; Huber loss on that."""

    out_dim = 1

    def __init__(self, safe_above: float, critical_below: float, reward_offset: float, reward_scale: float,
                 huber_delta: float, temperature: float, class_weights: list[float]):
        super().__init__()
        require(critical_below < safe_above, "model.head.critical_below",
                f"must be below safe_above={safe_above}, got {critical_below}")
        require(reward_scale > 0, "model.head.reward_scale", f"must be > 0, got {reward_scale}")
        require(huber_delta > 0, "model.head.huber_delta", f"must be > 0, got {huber_delta}")
        require(temperature > 0, "model.head.temperature", f"must be > 0, got {temperature}")
        require(len(class_weights) == NUM_CLASSES and all(w > 0 for w in class_weights),
                "model.head.class_weights", f"must be {NUM_CLASSES} positive numbers, got {list(class_weights)}")
        self.safe_above, self.critical_below = float(safe_above), float(critical_below)
        self.reward_offset, self.reward_scale = float(reward_offset), float(reward_scale)
        self.huber_delta, self.temperature = float(huber_delta), float(temperature)
        self.register_buffer("class_weights", torch.tensor(list(class_weights), dtype=torch.float32))

    def reward(self, out: Tensor) -> Tensor:
        """Predicted R ``[M]``."""
        return out[..., 0] * self.reward_scale + self.reward_offset

    def loss(self, out: Tensor, cls: Tensor, reward: Tensor) -> Tensor:
        target = (reward - self.reward_offset) / self.reward_scale
        per_plan = F.huber_loss(out[..., 0], target, delta=self.huber_delta, reduction="none")
        w = self.class_weights[cls]
        return (per_plan * w).sum() / w.sum().clamp(min=1e-12)

    def classes_of_reward(self, r: Tensor) -> Tensor:
        """SPEC 6.3: Safe R > safe_above, Critical R < critical_below, Risky otherwise."""
        return torch.where(r > self.safe_above, SAFE, torch.where(r < self.critical_below, CRITICAL, RISKY))

    def classes(self, out: Tensor) -> Tensor:
        return self.classes_of_reward(self.reward(out))

    def probs(self, out: Tensor) -> Tensor:
        r = self.reward(out)
        p_safe = torch.sigmoid((r - self.safe_above) / self.temperature)
        p_crit = torch.sigmoid((self.critical_below - r) / self.temperature)
        p_risky = (1.0 - p_safe - p_crit).clamp(min=0.0)
        p = torch.stack([p_safe, p_risky, p_crit], dim=-1)
        return p / p.sum(dim=-1, keepdim=True).clamp(min=1e-12)


HEADS = {"classification": ClassificationHead, "regression": RegressionHead}


def build_head(cfg: Mapping[str, Any]) -> nn.Module:
    """The head named by ``cfg.name`` with the rest of ``cfg`` as its settings."""
    d = dict(cfg)
    name = d.pop("name", None)
    if name not in HEADS:
        raise ConfigError(f"must be one of {sorted(HEADS)}, got {name!r}", key="model.head.name")
    params = inspect.signature(HEADS[name]).parameters
    for key in d:
        require(key in params, f"model.head.{key}", f"unknown key of the {name} head (known: {', '.join(params)})")
    for key, p in params.items():
        require(key in d or p.default is not inspect.Parameter.empty, f"model.head.{key}", "missing")
    return HEADS[name](**d)
