"""Rank-preserving reward of the rule hierarchy and the Safe / Risky / Critical classes
(SPEC sections 6.2 and 6.3, after Veer et al. 2023).

``R = sum_{i=1..7} base^(8-i) * 1[rho_i > 0] + (1/7) * sum_i tanh(s_i * rho_i)``

With ``base = 2`` the weights are 128, 64, ..., 2 and ``R`` lies in (-1, 255). The weight of a
rule exceeds the sum of all less important weights by 2 (``2^m - (2^m - 2)``) while the tanh term
of the other six rules can change ``R`` by less than ``12/7``: a plan that satisfies rule ``i``
always scores higher than one that violates it when both agree on the rules above ``i``, whatever
the less important rules and all robustness values are. :class:`RewardConfig` refuses a base for
which that margin does not hold (any base below about 1.996).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from omegaconf import DictConfig

from sparq.config import require
from sparq.planning.rules import CONFIG_PATH, NUM_RULES, RULE_NAMES, RulesFile, with_rules_path

SAFE, RISKY, CRITICAL = 0, 1, 2
CLASS_NAMES = ("safe", "risky", "critical")  # metric and key names, in class id order
CLASS_TITLES = tuple(n.capitalize() for n in CLASS_NAMES)  # for people: plots, reports, manifests
NUM_CLASSES = len(CLASS_NAMES)


@dataclass(frozen=True)
class RewardConfig:
    """Reward base, per-rule tanh scales (``RULE_NAMES`` order) and class thresholds; defaults
    in the ``reward`` and ``classes`` sections of ``conf/planner/rules.yaml``."""

    base: float
    scales: tuple[float, ...]
    safe_above: float
    critical_below: float

    def __post_init__(self) -> None:
        require(np.isfinite(self.base) and self.base > 1, "reward.base", f"must be > 1, got {self.base}")
        require(len(self.scales) == NUM_RULES, "reward.scales", f"needs one scale per rule {RULE_NAMES}")
        for name, s in zip(RULE_NAMES, self.scales):
            require(np.isfinite(s) and s > 0, f"reward.scales.{name}", f"must be > 0, got {s}")
        gap = self.rank_margin
        require(gap > 2.0 * (NUM_RULES - 1) / NUM_RULES, "reward.base",
                f"base {self.base} breaks rank preservation: a weight exceeds the sum of the less "
                f"important weights by only {gap:.4f} <= {2.0 * (NUM_RULES - 1) / NUM_RULES:.4f} "
                "(the most the tanh term can move R)")
        require(self.critical_below <= self.safe_above, "classes.critical_below",
                f"must be <= classes.safe_above ({self.safe_above}), got {self.critical_below}")

    @classmethod
    def from_conf(cls, conf: DictConfig | dict) -> RewardConfig:
        """Build from ``load_conf("planner/rules")`` (its ``reward`` and ``classes`` sections)."""
        f = RulesFile.read(conf)
        scales = f.reward.scales
        for k in scales:
            require(k in RULE_NAMES, f"{CONFIG_PATH}.reward.scales.{k}", f"unknown rule (rules: {RULE_NAMES})")
        for k in RULE_NAMES:
            require(k in scales, f"{CONFIG_PATH}.reward.scales.{k}", "missing scale")
        return with_rules_path(lambda: cls(
            base=f.reward.base, scales=tuple(scales[k] for k in RULE_NAMES),
            safe_above=f.classes.safe_above, critical_below=f.classes.critical_below))

    @cached_property
    def weights(self) -> np.ndarray:
        """``[7]`` rule weights ``base^(8-i)``, i = 1..7 (128 ... 2 for base 2; read-only)."""
        w = self.base ** (NUM_RULES - np.arange(NUM_RULES, dtype=np.float64))
        w.flags.writeable = False
        return w

    @cached_property
    def scale_array(self) -> np.ndarray:
        """``scales`` as a read-only ``[7]`` array."""
        a = np.asarray(self.scales, dtype=np.float64)
        a.flags.writeable = False
        return a

    @property
    def rank_margin(self) -> float:
        """Smallest excess of a rule's weight over the sum of all less important weights."""
        w = self.weights
        tail = np.concatenate([np.cumsum(w[::-1])[::-1][1:], [0.0]])
        return float(np.min(w - tail))

    @property
    def reward_range(self) -> tuple[float, float]:
        """Open interval that holds every reward."""
        return -1.0, float(self.weights.sum()) + 1.0


def _checked(robustness: np.ndarray, name: str = "robustness") -> np.ndarray:
    rho = np.asarray(robustness, dtype=np.float64)
    if rho.shape[-1] != NUM_RULES:
        raise ValueError(f"{name}: expected last dimension {NUM_RULES}, got shape {rho.shape}")
    return rho


def tanh_terms(robustness: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """``tanh(s_i * rho_i)`` ``[..., 7]``: the bounded part of the reward, per rule (elementwise,
    so the terms of rules shared by many robustness vectors can be computed once)."""
    return np.tanh(_checked(robustness) * cfg.scale_array)


def reward_from_terms(robustness: np.ndarray, terms: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """:func:`reward` given its :func:`tanh_terms` ``[..., 7]`` (the same values, bit for bit)."""
    rho = _checked(robustness)
    terms = _checked(terms, "terms")
    if terms.shape != rho.shape:
        raise ValueError(f"terms: shape {terms.shape} != robustness shape {rho.shape}")
    sat = (rho > 0.0) @ cfg.weights
    # sum / 7 is what ``mean`` computes, without its per-call overhead (the labeller calls this
    # once per failure and plan set)
    return sat + terms.sum(axis=-1) / NUM_RULES


def reward(robustness: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """Reward ``[...]`` of robustness vectors ``[..., 7]`` (``RULE_NAMES`` order)."""
    return reward_from_terms(robustness, tanh_terms(robustness, cfg), cfg)


def classify(r: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """Class index (0 Safe: R > safe_above, 1 Risky: in between inclusive, 2 Critical:
    R < critical_below) of rewards ``[...]`` as int8."""
    r = np.asarray(r, dtype=np.float64)
    out = np.full(r.shape, RISKY, np.int8)
    out[r > cfg.safe_above] = SAFE
    out[r < cfg.critical_below] = CRITICAL
    return out


__all__ = ["RewardConfig", "reward", "reward_from_terms", "tanh_terms", "classify", "SAFE", "RISKY", "CRITICAL", "CLASS_NAMES", "CLASS_TITLES", "NUM_CLASSES"]
