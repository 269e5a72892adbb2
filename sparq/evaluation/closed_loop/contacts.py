"""At-fault contacts of the executed ego track, step by step (the episode ends at the first).

A contact is the ego's box overlapping a body's box (exact signed distance <= 0). The rule
hierarchy's rear-end waiver decides fault at the pair's first contact: a body whose centre is
behind the ego's rear edge, in its path and heading its way ran into the ego
(:func:`~sparq.planning.rules.is_rear_end`), and that overlap stays waived while it lasts (a
follower that stays inside the ego's box is still not the ego's fault); once it ends, the next
contact is judged afresh. An overlap already under way at the episode's start is judged as the
labels judge it (:func:`~sparq.planning.rules.overlaps_waived`).
"""

from __future__ import annotations

import numpy as np

from sparq.planning.rules import RuleConfig, box_signed_distance, is_rear_end, overlaps_waived
from sparq.scene.model import HEADING, LENGTH, WIDTH, X, Y


def _distances(ego: np.ndarray, agents: np.ndarray) -> np.ndarray:
    """``[M]`` signed box distance of the ego state ``[7]`` to each body ``[M, 7]``."""
    return box_signed_distance(ego[None, [X, Y]], np.cos(ego[HEADING]), np.sin(ego[HEADING]), 0.5 * ego[LENGTH],
                               0.5 * ego[WIDTH], agents[:, [X, Y]], np.cos(agents[:, HEADING]),
                               np.sin(agents[:, HEADING]), 0.5 * agents[:, LENGTH], 0.5 * agents[:, WIDTH])


class ContactTracker:
    """Which bodies are in a waived (rear-end) overlap with the ego, and the first at-fault contact."""

    def __init__(self, ego_history: np.ndarray, agents_history: np.ndarray, valid_history: np.ndarray,
                 rules: RuleConfig) -> None:
        """Start from the histories (``[H, 7]``, ``[M, H, 7]``, ``[M, H]``; t0 the last step)."""
        self.rules = rules
        self.waived = overlaps_waived(ego_history, agents_history, valid_history, rules)
        self.start_hit = self._hit(ego_history[-1], agents_history[:, -1], valid_history[:, -1], start=True)

    def _hit(self, ego: np.ndarray, agents: np.ndarray, valid: np.ndarray, start: bool = False) -> int:
        if len(agents) == 0:
            return -1
        over = np.asarray(valid, bool) & (_distances(ego, agents) <= 0.0)
        new = over & ~self.waived
        if start:  # at t0 the history already judged every overlap (waived or not)
            at_fault = new
        else:
            rear = is_rear_end(ego[None, [X, Y]], ego[HEADING], 0.5 * ego[LENGTH], agents[:, [X, Y]],
                               agents[:, HEADING], self.rules, "rear_edge")
            self.waived = self.waived | (new & rear & self.rules.ignore_rear_end)
            at_fault = new & ~self.waived
        self.waived = self.waived & over  # a waiver lasts while its overlap does
        hits = np.flatnonzero(at_fault)
        return int(hits[0]) if len(hits) else -1

    def step(self, ego: np.ndarray, agents: np.ndarray, valid: np.ndarray) -> int:
        """Row of a body the ego is at fault against at this step (-1: none)."""
        return self._hit(ego, agents, valid)


__all__ = ["ContactTracker"]
