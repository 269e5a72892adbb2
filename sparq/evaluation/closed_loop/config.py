"""Settings of the closed-loop simulation (``conf/simulate.yaml``), validated by key."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from sparq.config import (
    NonNegative, NonNegativeInt, Positive, PositiveInt, Probability, read_config, require, setting,
)
from sparq.evaluation.baselines import BASELINES


@dataclass(frozen=True)
class EpisodeConfig:
    source: Literal["synthetic", "scenarionet"]
    count: PositiveInt
    seed: NonNegativeInt
    duration: Positive[float]
    replan_interval: Positive[float]
    visible_lateral: NonNegative[float]
    max_redraws: NonNegativeInt
    scenarionet_paths: tuple[str, ...] = ()


@dataclass(frozen=True)
class FailureWindowConfig:
    onset: NonNegative[float]
    duration: NonNegative[tuple[float, float]]
    matters_only: bool

    def __post_init__(self) -> None:
        lo, hi = self.duration
        require(lo <= hi, "duration", f"must be [lo, hi] with lo <= hi, got {[lo, hi]}")


@dataclass(frozen=True)
class ArmsConfig:
    perfect: bool
    no_monitor: bool
    sparq: bool
    baselines: tuple[str, ...]
    brake_on_report: bool
    rule_check: bool
    mc_rule_check: bool
    oracle: bool

    def __post_init__(self) -> None:
        for b in self.baselines:
            require(b in BASELINES, "baselines", f"unknown baseline {b!r} (known: {', '.join(BASELINES)})")
        require(self.perfect and self.no_monitor, "perfect",
                "the perfect and no_monitor arms are the references of the metrics and must stay on")


@dataclass(frozen=True)
class BasePlannerConfig:
    """The closed loop's base planner on top of the tree and the rule hierarchy."""

    emergency_deceleration: NonNegative[float]  # m/s^2 of the tree's emergency-stop plan (0: none)
    clearance_margin: NonNegative[float]  # m a candidate keeps from every agent where a plan alike can (choose_with_margin)


@dataclass(frozen=True)
class MonteCarloArmConfig:
    draws: PositiveInt
    quantile: Probability | None
    seed: NonNegativeInt


@dataclass(frozen=True)
class MonitorConfig:
    backend: Literal["eager", "compile", "pt2", "onnx"]
    threads: PositiveInt


@dataclass(frozen=True)
class MetricsConfig:
    ttc_horizon: Positive[float]
    ttc_bound: NonNegative[float]
    jerk_bound: Positive[float]
    making_progress: Probability
    score_weights: NonNegative[dict[str, float]]
    replicates: PositiveInt
    confidence: float = setting(gt=0.0, lt=1.0)
    seed: NonNegativeInt

    def __post_init__(self) -> None:
        known = ("ttc", "progress", "speed_limit", "comfort")
        for k in self.score_weights:
            require(k in known, f"score_weights.{k}", f"unknown sub-score (known: {', '.join(known)})")
        require(sum(self.score_weights.values()) > 0, "score_weights", "the weights must not all be 0")


@dataclass(frozen=True)
class FiguresConfig:
    filmstrip: bool
    episode: int | None  # checked against episodes.count by SimulateConfig
    frames: PositiveInt
    out: str = ""


@dataclass(frozen=True)
class SimulateConfig:
    """Everything of ``conf/simulate.yaml`` the closed loop reads (other groups: their own readers)."""

    episodes: EpisodeConfig
    failure: FailureWindowConfig = setting(key="perception_failure")
    arms: ArmsConfig
    base_planner: BasePlannerConfig
    mc_rule_check: MonteCarloArmConfig
    monitor: MonitorConfig
    metrics: MetricsConfig
    workers: PositiveInt
    chunk: PositiveInt
    figures: FiguresConfig
    resume: bool
    ckpt: str | None = None

    def __post_init__(self) -> None:
        require(not self.arms.sparq or self.ckpt is not None, "ckpt",
                "the sparq arm needs a checkpoint or bundle: pass ckpt=PATH (or arms.sparq=false)")
        n, k = self.episodes.count, self.figures.episode
        # a filmstrip of an episode that is not run would otherwise be skipped without a word
        require(k is None or 0 <= k < n, "figures.episode",
                f"episode {k} is not run: episodes.count={n} runs episodes 0..{n - 1} (or null: the run "
                "picks one)")

    @classmethod
    def from_conf(cls, cfg: Any, dt: float) -> SimulateConfig:
        keys = ("episodes", "perception_failure", "arms", "base_planner", "mc_rule_check", "monitor", "metrics",
                "workers", "chunk", "figures", "resume", "ckpt")
        data = {k: cfg[k] for k in keys if k in cfg}
        out = read_config(cls, data, "")
        for key in ("replan_interval", "duration"):
            steps = getattr(out.episodes, key) / dt
            require(abs(steps - round(steps)) < 1e-6, f"episodes.{key}",
                    f"must be a whole number of time steps ({dt} s), got {getattr(out.episodes, key)}")
        return out

    def arm_names(self) -> list[str]:
        a = self.arms
        names = ["perfect", "no_monitor"]
        if a.sparq:
            names.append("sparq")
        names += list(a.baselines)
        if a.brake_on_report:
            names.append("brake_on_report")
        if a.rule_check:
            names.append("rule_check")
        if a.mc_rule_check:
            names.append("mc_rule_check")
        if a.oracle:
            names.append("oracle")
        return names
