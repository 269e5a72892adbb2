"""Plan repair (paper, "Plan Repair"; SPEC 11): the one rule, as a pure function of arrays.

Given the predicted class of every plan, its predicted probability of being Critical and the
planner's own ranking of the plans on the perceived scene, :func:`choose_repair` returns the plan
to execute:

1. the candidate, when it is predicted Safe (``reason = "candidate_safe"``);
2. else the plan predicted Safe that the planner ranks highest (``"safe_alternative"``);
3. else the plan predicted Risky that the planner ranks highest (``"risky_alternative"``);
4. else (every plan predicted Critical) the plan with the lowest Critical probability
   (``"least_critical"``).

Ties in 2 and 3 go to the lower Critical probability, then to the lower index; ties in 4 go to
the higher planner reward, then to the lower index. Plans with ``valid == False`` (padding) are
never chosen. The classes can come from anything that labels plans Safe / Risky / Critical
(SPARQ, a reachability baseline, the ground truth), so the evaluation applies the same rule to
every method. Cost: a few vectorised numpy passes over N plans (microseconds for 256).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sparq.planning.reward import CRITICAL, RISKY, SAFE

REASONS = ("candidate_safe", "safe_alternative", "risky_alternative", "least_critical")


@dataclass(frozen=True)
class Repair:
    """The plan to execute: its ``index``, its predicted class ``cls`` (0 Safe, 1 Risky,
    2 Critical), ``reason`` (one of :data:`REASONS`) and whether it is the candidate."""

    index: int
    cls: int
    reason: str

    @property
    def repaired(self) -> bool:
        """True when the candidate was replaced."""
        return self.reason != "candidate_safe"


def _vector(a: np.ndarray, name: str, n: int | None, dtype: type) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 1 or (n is not None and len(a) != n):
        raise ValueError(f"choose_repair: {name} must have shape [{n if n is not None else 'N'}], got {a.shape}")
    a = a.astype(dtype, copy=False)
    if dtype is float and not np.isfinite(a).all():
        raise ValueError(f"choose_repair: {name} holds NaN or inf at plan(s) {np.flatnonzero(~np.isfinite(a))[:8].tolist()}")
    return a


def choose_repair(classes: np.ndarray, p_critical: np.ndarray, planner_reward: np.ndarray, candidate: int,
                  valid: np.ndarray | None = None) -> Repair:
    """The plan to execute instead of (or as) ``candidate`` (see the module docstring).

    ``classes [N]`` predicted classes (0 Safe, 1 Risky, 2 Critical); ``p_critical [N]`` predicted
    probability of Critical (any score where lower is safer); ``planner_reward [N]`` the
    planner's score of each plan on the perceived scene (higher = preferred); ``candidate`` the
    index of the plan the planner intends to execute; ``valid [N]`` optional plan mask.
    """
    classes = _vector(classes, "classes", None, np.int64)
    n = len(classes)
    p_critical = _vector(p_critical, "p_critical", n, float)
    planner_reward = _vector(planner_reward, "planner_reward", n, float)
    valid = np.ones(n, bool) if valid is None else _vector(valid, "valid", n, bool)
    if not np.isin(classes, (SAFE, RISKY, CRITICAL)).all():
        raise ValueError(f"choose_repair: classes must be 0, 1 or 2, got {np.unique(classes).tolist()}")
    candidate = int(candidate)
    if not 0 <= candidate < n or not valid[candidate]:
        raise ValueError(f"choose_repair: candidate {candidate} is not a valid plan index (N = {n})")
    if classes[candidate] == SAFE:
        return Repair(candidate, SAFE, REASONS[0])
    for cls, reason in ((SAFE, REASONS[1]), (RISKY, REASONS[2])):
        pool = np.flatnonzero(valid & (classes == cls))
        if len(pool):
            # lexsort: the last key is the primary one; ascending, so negate the reward.
            best = pool[np.lexsort((pool, p_critical[pool], -planner_reward[pool]))[0]]
            return Repair(int(best), cls, reason)
    pool = np.flatnonzero(valid)
    best = pool[np.lexsort((pool, -planner_reward[pool], p_critical[pool]))[0]]
    return Repair(int(best), int(classes[best]), REASONS[3])
