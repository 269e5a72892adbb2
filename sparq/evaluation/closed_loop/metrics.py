"""Per-episode metrics of each arm and their aggregates with intervals over episodes.

Per episode and arm, from what was executed (not from predictions):

- ``collision``: an at-fault collision with any body (the ego's box overlapping a body's box on
  the executed tracks; the rear-end waiver decides fault at the pair's first contact, as in the
  labels, and lasts while that overlap does: :mod:`~sparq.evaluation.closed_loop.contacts`). The
  arm's episode ends there (``collision_time``), and every other metric counts up to it;
- ``offroad``, ``red_light``, ``speed_limit``: the map rules on the executed track (< 0: violated);
- ``progress``: metres along the route; ``progress_ratio``: over the perfect-perception arm's;
- ``interventions``, ``false_interventions``: repairs, and repairs while the candidate was truly
  Safe (the perfect-perception labels would have kept it);
- ``min_ttc``: the least time to collision under constant velocities (bodies ahead of the ego's
  rear edge, moving ego; capped at ``ttc_horizon``);
- ``mean_abs_jerk``, ``max_abs_jerk``: of the executed longitudinal acceleration;
- ``score``: a nuPlan-style closed-loop score, the product of the multipliers (no at-fault
  collision, on the road, no red light run, making progress) times the weighted mean of the
  sub-scores (TTC within bound, progress ratio, speed limit kept, comfortable jerk).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sparq.evaluation.closed_loop.config import MetricsConfig
from sparq.evaluation.closed_loop.episode import Episode
from sparq.models.intervals import bootstrap_counts
from sparq.planning.labeller import LabellerConfig
from sparq.planning.plans import PACCEL, PHEADING, PSPEED, PX, PY
from sparq.planning.rules import (
    OFFROAD, SPEED_LIMIT, TRAFFIC_LIGHT, MapRules, box_signed_distance, route_frame,
)
from sparq.scene.model import HEADING, LENGTH, VX, VY, WIDTH, X, Y, Scene

PER_EPISODE = ("collision", "offroad", "red_light", "speed_limit", "progress", "progress_ratio", "interventions",
               "false_interventions", "reports", "min_ttc", "mean_abs_jerk", "max_abs_jerk", "score")


def _ego_plan(ego: np.ndarray, accel: np.ndarray) -> np.ndarray:
    out = np.zeros((len(ego), 6))
    out[:, PX], out[:, PY], out[:, PHEADING] = ego[:, X], ego[:, Y], ego[:, HEADING]
    out[:, PSPEED] = np.hypot(ego[:, VX], ego[:, VY])
    out[1:, PACCEL] = accel
    return out


def min_ttc(ego: np.ndarray, agents: np.ndarray, valid: np.ndarray, dt: float, horizon: float) -> float:
    """Least constant-velocity time to collision over the steps (see the module doc)."""
    K = int(round(horizon / dt))
    tk = np.arange(K + 1) * dt  # [K+1]
    T, M = len(ego), agents.shape[0]
    if M == 0 or T == 0:
        return horizon
    e = ego[:, None, None, :]  # [T, 1, 1, 7]
    a = np.transpose(agents, (1, 0, 2))[:, :, None, :]  # [T, M, 1, 7]
    ex, ey = e[..., X] + e[..., VX] * tk, e[..., Y] + e[..., VY] * tk
    ax, ay = a[..., X] + a[..., VX] * tk, a[..., Y] + a[..., VY] * tk
    he, ha = e[..., HEADING], a[..., HEADING]
    d = box_signed_distance(np.stack(np.broadcast_arrays(ex, ey), -1), np.cos(he), np.sin(he),
                            e[..., LENGTH] / 2, e[..., WIDTH] / 2, np.stack(np.broadcast_arrays(ax, ay), -1),
                            np.cos(ha), np.sin(ha), a[..., LENGTH] / 2, a[..., WIDTH] / 2)  # [T, M, K+1]
    # bodies ahead of the ego's rear edge, ego moving, body valid
    rel = (agents[:, :, X].T - ego[:, None, X]) * np.cos(ego[:, None, HEADING]) + \
          (agents[:, :, Y].T - ego[:, None, Y]) * np.sin(ego[:, None, HEADING])
    moving = np.hypot(ego[:, VX], ego[:, VY]) > 0.1
    counts = valid.T & (rel > -ego[:, None, LENGTH] / 2) & moving[:, None]
    hit = (d <= 0.0) & counts[..., None]
    first = np.where(hit.any(axis=2), np.argmax(hit, axis=2), K + 1)
    return float(min(first.min() * dt, horizon)) if first.size else horizon


def episode_metrics(ep: Episode, labeller: LabellerConfig, cfg: MetricsConfig) -> dict[str, dict[str, float]]:
    """``{arm: {metric: value}}`` of one episode (names in :data:`PER_EPISODE`, plus
    ``collision_time``: s to the first at-fault collision, None without one). An arm's episode
    ends at its first at-fault collision: every metric counts the steps up to it."""
    H, dt = ep.history, ep.dt
    rules = labeller.rules
    out: dict[str, dict[str, float]] = {}
    for name, rec in ep.arms.items():
        T = int(rec.steps)
        ego = rec.ego[H - 1:H + T]  # the start, then every step driven
        m = {"collision": float(rec.collided), "collision_time": rec.collision_step * dt if rec.collided else None,
             "interventions": float(rec.interventions), "false_interventions": float(rec.false_interventions),
             "reports": float(rec.reports)}
        if T == 0:  # an at-fault overlap at the start: nothing was driven
            m.update(offroad=0.0, red_light=0.0, speed_limit=0.0, progress=0.0, min_ttc=0.0, mean_abs_jerk=0.0,
                     max_abs_jerk=0.0)
            out[name] = m
            continue
        traj = _ego_plan(ego, rec.accel[:T])
        start = Scene(ego=rec.ego[:H], route=ep.route, agents=np.zeros((0, H, 7)), agents_valid=np.zeros((0, H), bool),
                      agents_type=np.zeros(0, np.int8), agents_id=np.zeros(0, np.int64), map=ep.map,
                      light_lane=ep.light_lane, light_state=ep.light_state[:, :T + 1], dt=dt)
        mr = MapRules.compute(start, traj[None], rules).robustness[0]
        rf = route_frame(start, rules)
        s, _, _ = rf.project(ego[[0, -1], X:Y + 1])
        jerk = np.diff(rec.accel[:T]) / dt if T > 1 else np.zeros(1)
        m.update({
            "offroad": float(mr[OFFROAD - 1] < 0.0),
            "red_light": float(mr[TRAFFIC_LIGHT - 1] < 0.0),
            "speed_limit": float(mr[SPEED_LIMIT - 1] < 0.0),
            "progress": float(s[1] - s[0]),
            "min_ttc": min_ttc(ego, rec.agents[:, H - 1:H + T], rec.agents_valid[:, H - 1:H + T], dt, cfg.ttc_horizon),
            "mean_abs_jerk": float(np.abs(jerk).mean()),
            "max_abs_jerk": float(np.abs(jerk).max()),
        })
        out[name] = m
    ref = out["perfect"]["progress"]
    w = cfg.score_weights
    for m in out.values():
        m["progress_ratio"] = float(np.clip(m["progress"] / ref, 0.0, None)) if ref > 1.0 else 1.0
        mult = (1 - m["collision"]) * (1 - m["offroad"]) * (1 - m["red_light"]) * float(
            m["progress_ratio"] >= cfg.making_progress)
        sub = {"ttc": float(m["min_ttc"] >= cfg.ttc_bound), "progress": min(1.0, m["progress_ratio"]),
               "speed_limit": 1.0 - m["speed_limit"], "comfort": float(m["max_abs_jerk"] <= cfg.jerk_bound)}
        m["score"] = mult * sum(w.get(k, 0.0) * v for k, v in sub.items()) / sum(w.values())
    return out


def aggregate(per_episode: list[dict[str, dict[str, float]]], arms: list[str], cfg: MetricsConfig) -> dict[str, Any]:
    """Per arm: the mean of every metric with a bootstrap interval over episodes (the same
    resamples for every arm, so differences between arms are paired), progress relative to
    perfect perception (ratio of sums), the share of repairs that were false, and the at-fault
    collision reduction against ``no_monitor``."""
    E = len(per_episode)
    counts = bootstrap_counts(E, cfg.replicates, cfg.seed) / max(E, 1)  # [B, E] resample weights
    a = (1.0 - cfg.confidence) / 2

    def est(values: np.ndarray) -> dict[str, float]:
        reps = counts @ values
        lo, hi = np.quantile(reps, [a, 1 - a]) if np.isfinite(reps).all() else (np.nan, np.nan)
        return {"value": float(values.mean()), "low": float(lo), "high": float(hi)}

    def ratio(num: np.ndarray, den: np.ndarray) -> dict[str, float]:
        rn, rd = counts @ num, counts @ den
        reps = np.where(rd > 0, rn / np.where(rd > 0, rd, 1), np.nan)
        reps = reps[np.isfinite(reps)]
        lo, hi = np.quantile(reps, [a, 1 - a]) if len(reps) else (np.nan, np.nan)
        return {"value": float(num.sum() / den.sum()) if den.sum() > 0 else float("nan"), "low": float(lo),
                "high": float(hi)}

    data = {arm: {m: np.array([ep[arm][m] for ep in per_episode], np.float64) for m in PER_EPISODE} for arm in arms}
    out: dict[str, Any] = {"episodes": E, "arms": {}}
    base = data["no_monitor"]["collision"]
    perfect = data["perfect"]["collision"]
    rn, rp = counts @ base, counts @ perfect
    for arm in arms:
        d = data[arm]
        r = {m: est(d[m]) for m in PER_EPISODE}
        r["progress_vs_perfect"] = ratio(d["progress"], data["perfect"]["progress"])
        r["false_share"] = ratio(d["false_interventions"], d["interventions"])
        red = 1.0 - ratio(d["collision"], base)["value"] if base.sum() > 0 else float("nan")
        rr = ratio(d["collision"], base)
        r["collision_reduction"] = {"value": red, "low": 1.0 - rr["high"], "high": 1.0 - rr["low"]}
        r["prevented"] = prevented_share(d["collision"], base, perfect, counts, cfg.confidence, rn, rp)
        times = [ep[arm].get("collision_time") for ep in per_episode]
        r["collision_time"] = time_to_collision(np.array([np.nan if t is None else t for t in times], np.float64))
        out["arms"][arm] = r
    return out


def prevented_share(arm: np.ndarray, no_monitor: np.ndarray, perfect: np.ndarray, counts: np.ndarray,
                    confidence: float, rn: np.ndarray | None = None, rp: np.ndarray | None = None) -> dict[str, float]:
    """The share of preventable collisions an arm prevents, ``(no monitor - arm) / (no monitor -
    perfect)`` over the episodes' at-fault collision indicators, with a paired bootstrap interval
    (``counts [B, E]``: the same episode resamples for the three arms; resamples without a
    preventable collision are left out). NaN where no monitor crashes no more than perfect
    perception."""
    rn = counts @ no_monitor if rn is None else rn
    rp = counts @ perfect if rp is None else rp
    ra = counts @ arm
    den = no_monitor.sum() - perfect.sum()
    value = float((no_monitor.sum() - arm.sum()) / den) if den > 0 else float("nan")
    ok = (rn - rp) > 0
    reps = (rn[ok] - ra[ok]) / (rn[ok] - rp[ok])
    a = (1.0 - confidence) / 2
    lo, hi = np.quantile(reps, [a, 1 - a]) if len(reps) else (np.nan, np.nan)
    return {"value": value, "low": float(lo), "high": float(hi)}


def time_to_collision(times: np.ndarray) -> dict[str, Any]:
    """Distribution of the time (s) to the first at-fault collision over the episodes that have
    one: count, quartiles and a histogram by whole seconds."""
    t = times[np.isfinite(times)]
    if len(t) == 0:
        return {"count": 0, "median": float("nan"), "q25": float("nan"), "q75": float("nan"), "histogram": {}}
    q25, med, q75 = np.quantile(t, [0.25, 0.5, 0.75])
    bins = np.floor(t).astype(int)
    return {"count": int(len(t)), "median": float(med), "q25": float(q25), "q75": float(q75),
            "histogram": {f"{b}-{b + 1} s": int((bins == b).sum()) for b in range(int(bins.max()) + 1)}}
