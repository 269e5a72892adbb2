"""Hand-made ego plans for the rule and labeller tests (no trajectory tree needed)."""

import numpy as np


def make_plan(x0: float = 0.0, y0: float = 0.0, speed: float = 15.0, accel: float = 0.0,
              lateral: float = 0.0, lateral_time: float = 3.0, steps: int = 50, dt: float = 0.1) -> np.ndarray:
    """``[steps+1, 6]`` plan along +x: constant acceleration (speed held >= 0) and a smooth lateral
    move of ``lateral`` m completed after ``lateral_time`` s (cosine profile)."""
    t = np.arange(steps + 1) * dt
    v = np.maximum(speed + accel * t, 0.0)
    x = x0 + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
    u = np.clip(t / lateral_time, 0.0, 1.0)
    y = y0 + lateral * 0.5 * (1 - np.cos(np.pi * u))
    vy = np.where(t < lateral_time, lateral * 0.5 * np.pi / lateral_time * np.sin(np.pi * u), 0.0)
    plan = np.zeros((steps + 1, 6))
    plan[:, 0], plan[:, 1] = x, y
    plan[:, 2] = np.arctan2(vy, np.maximum(v, 1e-9))
    plan[:, 3] = np.hypot(v, vy)
    plan[:, 4] = np.where(v > 0, accel, 0.0)
    return plan


def stack(*plans: np.ndarray) -> np.ndarray:
    return np.stack(plans, axis=0)
