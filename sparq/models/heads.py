"""Output heads (config group ``model/head``): what the network's per-plan outputs mean.

- ``classification``: 3 logits (0 Safe, 1 Risky, 2 Critical), cross-entropy with class weights.
- ``regression``: one number, the predicted reward R (SPEC 6.2); classes by the thresholds of
  SPEC 6.3 (Safe R > safe_above, Critical R < critical_below, Risky in between, inclusive).

Two heads use the structure of the labels and need the planner's score as an input
(``model.features.base_score: rules``): adding an agent to a scene only adds a collision term,
so the true class is never less severe than the perceived one (with predicted futures).

- ``effect``: 3 logits, the class of the reported agent's effect; composed with the perceived
  class as ``max(perceived, effect)`` (never less severe than the perceived one).
- ``collision``: one number, the collision robustness of the plan against the reported agent;
  the reward is composed exactly with the planner's robustness of the other six rules and its
  collision robustness against the perceived agents (``min``), classes by the thresholds.

Every head maps the network's raw output (``raw_dim`` per plan) to its output (``out_dim``)
with ``compose(raw, base)`` (the identity for the first two; ``base``: the planner's score in its
own units, ``SparqNet.base_score``). Heads give hard classes ``[M]`` and class scores ``[M, 3]``
(for AUROC) of that output: for regression the scores are soft versions of the thresholds
(sigmoids of width ``temperature``); the hard classes always come from the thresholds themselves.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sparq.config import ConfigError, require
from sparq.models.features import BASE_CLASS, BASE_REWARD, BASE_ROBUSTNESS
from sparq.planning.reward import CRITICAL, NUM_CLASSES, RISKY, SAFE
from sparq.planning.rules import NUM_RULES, RULE_NAMES

COLLISION = RULE_NAMES.index("collision")


class ClassificationHead(nn.Module):
    out_dim = raw_dim = NUM_CLASSES
    needs_base = False  # whether compose reads the planner's score

    def __init__(self, class_weights: list[float], label_smoothing: float = 0.0):
        super().__init__()
        require(len(class_weights) == NUM_CLASSES and all(w > 0 for w in class_weights),
                "model.head.class_weights", f"must be {NUM_CLASSES} positive numbers, got {list(class_weights)}")
        require(0.0 <= label_smoothing < 1.0, "model.head.label_smoothing", f"must be in [0, 1), got {label_smoothing}")
        self.register_buffer("class_weights", torch.tensor(list(class_weights), dtype=torch.float32))
        self.label_smoothing = float(label_smoothing)

    def loss(self, out: Tensor, cls: Tensor, reward: Tensor, collision: Tensor | None = None) -> Tensor:
        """Weighted cross-entropy over the ``[M]`` valid plans (``out [M, 3]``)."""
        return F.cross_entropy(out, cls, weight=self.class_weights, label_smoothing=self.label_smoothing)

    def compose(self, raw: Tensor, base: Tensor | None) -> Tensor:
        return raw

    def probs(self, out: Tensor) -> Tensor:
        return out.softmax(dim=-1)

    def classes(self, out: Tensor) -> Tensor:
        return out.argmax(dim=-1)


class EffectHead(ClassificationHead):
    """3 logits of the reported agent's effect ``e``; the output is ``log P(max(perceived, e) = c)``
    (floored at ``floor``), so cross-entropy, softmax and argmax read it like logits. A true class
    less severe than the perceived one (possible with actual futures) has probability ``floor``
    whatever the network says: a constant loss, no gradient."""

    needs_base = True

    def __init__(self, class_weights: list[float], label_smoothing: float = 0.0, floor: float = 1.0e-6):
        super().__init__(class_weights, label_smoothing)
        require(0.0 < floor < 1.0 / NUM_CLASSES, "model.head.floor", f"must be in (0, 1/3), got {floor}")
        self.floor = float(floor)

    def compose(self, raw: Tensor, base: Tensor | None) -> Tensor:
        require(base is not None, "model.features.base_score", "the effect head needs the planner's score: set rules")
        perceived = base[..., BASE_CLASS]  # one-hot [..., 3]
        # P(max(p, e) <= c) = P(e <= c) * 1[p <= c]; the class probabilities are its differences
        at_most = raw.softmax(dim=-1).cumsum(dim=-1) * perceived.cumsum(dim=-1)
        p = torch.cat([at_most[..., :1], at_most[..., 1:] - at_most[..., :-1]], dim=-1).clamp(min=0.0)
        return torch.log(p + self.floor)


class RegressionHead(nn.Module):
    """Predicts R normalised as ``(R - reward_offset) / reward_scale``; Huber loss on that."""

    out_dim = raw_dim = 1
    needs_base = False

    def compose(self, raw: Tensor, base: Tensor | None) -> Tensor:
        return raw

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

    def loss(self, out: Tensor, cls: Tensor, reward: Tensor, collision: Tensor | None = None) -> Tensor:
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
        return _soft_classes(self.reward(out), self.safe_above, self.critical_below, self.temperature)


def _soft_classes(r: Tensor, safe_above: float, critical_below: float, temperature: float) -> Tensor:
    """Class scores ``[..., 3]`` of rewards ``r``: sigmoids of width ``temperature`` at the thresholds."""
    p_safe = torch.sigmoid((r - safe_above) / temperature)
    p_crit = torch.sigmoid((critical_below - r) / temperature)
    p = torch.stack([p_safe, (1.0 - p_safe - p_crit).clamp(min=0.0), p_crit], dim=-1)
    return p / p.sum(dim=-1, keepdim=True).clamp(min=1e-12)


class CollisionHead(nn.Module):
    """Predicts ``a``, the collision robustness (m) of the plan against the reported agent, and
    composes the reward of the rule hierarchy exactly: collision robustness ``min(c, a)`` with
    ``c`` the planner's (against the perceived agents), the other six rules the planner's.

    Output ``[..., 4]``: the composed reward R, its soft form (the satisfied-collision step as a
    sigmoid of width ``margin_temperature``: the class scores), ``a`` and ``c``. Loss: Huber on
    ``(a - true collision robustness) / robustness_scale`` where the true robustness is below
    ``c`` (the reported agent decides it), else on how far ``a`` falls below ``c`` (only a lower
    bound is known), weighted by the true class."""

    out_dim, raw_dim = 4, 1
    needs_base = True

    def __init__(self, safe_above: float, critical_below: float, reward_base: float, collision_scale: float,
                 robustness_clip: float, robustness_scale: float, huber_delta: float, margin_temperature: float,
                 temperature: float, class_weights: list[float]):
        super().__init__()
        require(critical_below < safe_above, "model.head.critical_below",
                f"must be below safe_above={safe_above}, got {critical_below}")
        for key, v in (("reward_base", reward_base), ("collision_scale", collision_scale),
                       ("robustness_clip", robustness_clip), ("robustness_scale", robustness_scale),
                       ("huber_delta", huber_delta), ("margin_temperature", margin_temperature),
                       ("temperature", temperature)):
            require(v > 0, f"model.head.{key}", f"must be > 0, got {v}")
        require(len(class_weights) == NUM_CLASSES and all(w > 0 for w in class_weights),
                "model.head.class_weights", f"must be {NUM_CLASSES} positive numbers, got {list(class_weights)}")
        self.safe_above, self.critical_below = float(safe_above), float(critical_below)
        self.weight = float(reward_base) ** NUM_RULES  # the collision rule's weight base^7
        self.collision_scale, self.clip = float(collision_scale), float(robustness_clip)
        self.robustness_scale, self.huber_delta = float(robustness_scale), float(huber_delta)
        self.margin_temperature, self.temperature = float(margin_temperature), float(temperature)
        self.register_buffer("class_weights", torch.tensor(list(class_weights), dtype=torch.float32))

    def compose(self, raw: Tensor, base: Tensor | None) -> Tensor:
        require(base is not None, "model.features.base_score", "the collision head needs the planner's score: set rules")
        a = self.clip * torch.tanh(raw[..., 0] / self.clip)  # within the rules' clip, like every robustness
        c = base[..., BASE_ROBUSTNESS.start + COLLISION]
        held = (c > 0).to(a.dtype)
        rest = base[..., BASE_REWARD] - self.weight * held - torch.tanh(self.collision_scale * c) / NUM_RULES
        m = torch.minimum(c, a)
        smooth = torch.tanh(self.collision_scale * m) / NUM_RULES
        r = rest + self.weight * (m > 0).to(a.dtype) + smooth
        soft = rest + self.weight * held * torch.sigmoid(a / self.margin_temperature) + smooth
        return torch.stack([r, soft, a, c], dim=-1)

    def reward(self, out: Tensor) -> Tensor:
        """The composed reward R ``[M]``."""
        return out[..., 0]

    def loss(self, out: Tensor, cls: Tensor, reward: Tensor, collision: Tensor | None = None) -> Tensor:
        if collision is None:
            raise ValueError("the collision head trains on the true collision robustness: the batch has no "
                             "'collision' target (a DataModule of this code adds it)")
        a, c = out[..., 2], out[..., 3]
        decided = collision < c - 1e-4
        err = torch.where(decided, a - collision, (c - a).clamp(min=0.0)) / self.robustness_scale
        per_plan = F.huber_loss(err, torch.zeros_like(err), delta=self.huber_delta / self.robustness_scale,
                                reduction="none")
        w = self.class_weights[cls]
        return (per_plan * w).sum() / w.sum().clamp(min=1e-12)

    classes_of_reward = RegressionHead.classes_of_reward  # the same thresholds (SPEC 6.3)

    def classes(self, out: Tensor) -> Tensor:
        return self.classes_of_reward(self.reward(out))

    def probs(self, out: Tensor) -> Tensor:
        return _soft_classes(out[..., 1], self.safe_above, self.critical_below, self.temperature)


HEADS = {"classification": ClassificationHead, "regression": RegressionHead, "effect": EffectHead,
         "collision": CollisionHead}


def check_head_inputs(head: nn.Module, base_score: str) -> None:
    """Refuse a head that composes with the planner's score on inputs without it."""
    if head.needs_base and base_score != "rules":
        raise ConfigError(f"the {type(head).__name__} composes with the planner's score of each plan: it needs "
                          f"model.features.base_score=rules, got {base_score!r}", key="model.features.base_score")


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
