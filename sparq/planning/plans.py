"""The ego's candidate plans: a padded batch of trajectories (SPEC section 5)."""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

# Plan columns.
PX, PY, PHEADING, PSPEED, PACCEL, PCURVATURE = range(6)
PLAN_COLUMNS = ("x", "y", "heading", "speed", "acceleration", "curvature")
PLAN_DIM = 6


def check_finite(traj: np.ndarray) -> None:
    """Raise ``ValueError`` naming the plans (rows) of ``traj [N, T+1, 6]`` that hold NaN or inf."""
    bad = ~np.isfinite(traj).all(axis=(1, 2)) if traj.ndim == 3 else ~np.isfinite(traj)
    if bad.any():
        rows = np.flatnonzero(bad)
        raise ValueError(f"plans.traj: non-finite values (NaN or inf) in plan(s) {rows[:8].tolist()}"
                         f"{' ...' if len(rows) > 8 else ''}")


@numba.njit(cache=True, nogil=True)
def _first_unphysical_plan(traj: np.ndarray, max_coord: float, max_speed: float) -> int:
    """Index of the first plan with |x| or |y| > ``max_coord`` or |speed| > ``max_speed`` (-1: none)."""
    for i in range(traj.shape[0]):
        for t in range(traj.shape[1]):
            if (abs(traj[i, t, PX]) > max_coord or abs(traj[i, t, PY]) > max_coord
                    or abs(traj[i, t, PSPEED]) > max_speed):
                return i
    return -1


def check_kinematics(traj: np.ndarray) -> None:
    """Raise ``ValueError`` naming the plans whose positions or speeds are not physical (beyond
    the scene's plausibility bounds: a unit error or garbage, e.g. 1e6 m/s or 1e7 m). One
    compiled pass (numpy's strided column reductions cost ~10x more); rows located on failure."""
    from sparq.scene.model import _MAX_ABS_COORD, _MAX_SPEED

    if traj.size == 0 or _first_unphysical_plan(np.ascontiguousarray(traj), _MAX_ABS_COORD, _MAX_SPEED) < 0:
        return
    pos = np.abs(traj[..., [PX, PY]]).max(axis=(1, 2)) > _MAX_ABS_COORD
    speed = np.abs(traj[..., PSPEED]).max(axis=1) > _MAX_SPEED
    for bad, what, bound in ((pos, "position beyond", _MAX_ABS_COORD), (speed, "speed beyond", _MAX_SPEED)):
        if bad.any():
            rows = np.flatnonzero(bad)
            raise ValueError(f"plans.traj: {what} {bound:g} (m, m/s) in plan(s) {rows[:8].tolist()}"
                             f"{' ...' if len(rows) > 8 else ''}")


@dataclass(frozen=True, eq=False)
class Plans:
    """``traj [N, T+1, 6]`` (t0 and the T steps after it) with a validity ``mask [N]``.

    Padded rows (``mask == False``) hold a copy of the ego state at every step so that code
    which ignores the mask still sees finite, physically meaningful numbers.
    """

    traj: np.ndarray  # [N, T+1, 6] float64, columns PLAN_COLUMNS
    mask: np.ndarray  # [N] bool

    def __post_init__(self) -> None:
        if self.traj.ndim != 3 or self.traj.shape[-1] != PLAN_DIM:
            raise ValueError(f"plans.traj: expected shape [N, T+1, {PLAN_DIM}], got {self.traj.shape}")
        if self.mask.shape != self.traj.shape[:1]:
            raise ValueError(f"plans.mask: expected shape {self.traj.shape[:1]}, got {self.mask.shape}")
        check_finite(self.traj)
        check_kinematics(self.traj)

    @property
    def num_valid(self) -> int:
        return int(self.mask.sum())

    @property
    def valid(self) -> np.ndarray:
        """``[N_valid, T+1, 6]`` the unpadded plans."""
        return self.traj[self.mask]
