"""Figures of the evaluation: confusion matrices, the reward histogram (paper Fig. 5), the
reliability diagram, the P(Critical) map over monitor positions (Fig. 6e) and plan-repair
examples (Fig. 6a-d). Every function writes one PNG and returns its path."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sparq.evaluation.samples import EvalSample  # noqa: E402
from sparq.planning.plans import Plans  # noqa: E402
from sparq.planning.reward import CLASS_TITLES as CLASS_NAMES  # noqa: E402
from sparq.planning.reward import CRITICAL, RewardConfig  # noqa: E402
from sparq.viz.plot import CLASS_COLORS, plot_scene, save_figure  # noqa: E402


def _save(fig: plt.Figure, path: Path) -> Path:
    return save_figure(fig, path, dpi=120, bbox_inches="tight")


def plot_confusions(confusions: Mapping[str, np.ndarray], path: Path, title: str = "all plans") -> Path:
    """One row-normalised confusion matrix per method (counts in the cells)."""
    n = len(confusions)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.3), squeeze=False, constrained_layout=True)
    for k, (ax, (name, cm)) in enumerate(zip(axes[0], confusions.items())):
        cm = np.asarray(cm, float)
        rows = cm.sum(1, keepdims=True)
        norm = np.divide(cm, rows, out=np.zeros_like(cm), where=rows > 0)
        ax.imshow(norm, vmin=0, vmax=1, cmap="Blues")
        for i in range(3):
            for j in range(3):
                ax.text(j, i, f"{norm[i, j]:.2f}\n{int(cm[i, j])}", ha="center", va="center", fontsize=7,
                        color="white" if norm[i, j] > 0.6 else "black")
        ax.set_xticks(range(3), CLASS_NAMES, fontsize=7)
        ax.set_yticks(range(3), CLASS_NAMES, fontsize=7)
        ax.set_xlabel("predicted", fontsize=8)
        if k == 0:
            ax.set_ylabel("true", fontsize=8)
        ax.set_title(name, fontsize=9)
    fig.suptitle(f"Confusion matrices ({title}; rows sum to 1)", fontsize=10)
    return _save(fig, path)


def plot_reward_histogram(reward_all: np.ndarray, reward_candidates: np.ndarray, cfg: RewardConfig,
                          path: Path, bins: int = 120) -> Path:
    """The true reward over all plans and over candidate plans with the class thresholds (Fig. 5)."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    lo, hi = cfg.reward_range
    for ax, r, title in ((axes[0], reward_all, "all plans"), (axes[1], reward_candidates, "candidate plans")):
        ax.hist(np.asarray(r), bins=bins, range=(lo, hi), color="#555555")
        ax.axvline(cfg.critical_below, color=CLASS_COLORS[2], ls="--", label=f"Critical < {cfg.critical_below:g}")
        ax.axvline(cfg.safe_above, color=CLASS_COLORS[0], ls="--", label=f"Safe > {cfg.safe_above:g}")
        ax.set_yscale("log")
        ax.set_xlabel("reward R (monitored scene)")
        ax.set_ylabel("plans")
        ax.set_title(f"{title} ({len(r)})", fontsize=9)
        ax.legend(fontsize=7)
    fig.suptitle("Reward distribution of the test split", fontsize=10)
    return _save(fig, path)


def plot_reliability(rel: Mapping[str, Any], path: Path, name: str = "SPARQ", tau: float | None = None) -> Path:
    """Reliability diagram of P(Critical) and the histogram of its values."""
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(4.5, 5.5), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    edges = np.asarray(rel["edges"])
    centers = 0.5 * (edges[1:] + edges[:-1])
    ok = np.asarray(rel["count"]) > 0
    ax.plot([0, 1], [0, 1], color="grey", ls=":", lw=1)
    ax.plot(np.asarray(rel["mean_predicted"])[ok], np.asarray(rel["observed"])[ok], "o-", color=CLASS_COLORS[2])
    if tau is not None:
        ax.axvline(tau, color="black", ls="--", lw=1, label=f"conformal tau = {tau:.3g}")
        ax.legend(fontsize=7, loc="upper left")
    ax.set_ylabel("observed Critical frequency")
    ax.set_title(f"{name}: reliability of P(Critical) (ECE {rel['ece']:.3f})", fontsize=9)
    ax2.bar(centers, np.asarray(rel["count"]), width=np.diff(edges), color="#888888")
    ax2.set_yscale("log")
    ax2.set_xlabel("predicted P(Critical)")
    ax2.set_ylabel("plans")
    return _save(fig, path)


def candidate_critical_map(scorer: Any, sample: EvalSample, half_width: float, step: float
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """P(Critical) of the sample's candidate for a reported agent at each grid position around
    the ego (the report's heading, speed, size and type kept): ``xs [W]``, ``ys [H]``, ``p [H, W]``."""
    ex, ey = sample.perceived_scene.ego[-1, 0], sample.perceived_scene.ego[-1, 1]
    xs = ex + np.arange(-half_width, half_width + 1e-9, step)
    ys = ey + np.arange(-half_width, half_width + 1e-9, step)
    one = Plans(traj=sample.plans.traj[sample.candidate:sample.candidate + 1],
                mask=np.ones(1, bool))
    p = np.zeros((len(ys), len(xs)))
    report = np.array(sample.report, np.float64)
    report[7] = 1.0
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            report[0], report[1] = x, y
            p[i, j] = float(np.asarray(scorer.score(sample.perceived_scene, report, one).probs)[0, CRITICAL])
    return xs, ys, p


def plot_critical_map(sample: EvalSample, xs: np.ndarray, ys: np.ndarray, p: np.ndarray, path: Path) -> Path:
    """Fig. 6e: the perceived scene with the candidate, and P(Critical) of the candidate for a
    missed agent reported at each position."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2))
    half = 0.5 * (xs[-1] - xs[0]) + 5.0
    cand = sample.plans.traj[sample.candidate:sample.candidate + 1]
    plot_scene(sample.perceived_scene, ax=axes[0], extent=half, candidate=0, plans=cand,
               title="perceived scene and candidate")
    plot_scene(sample.perceived_scene, ax=axes[1], extent=half, candidate=0, plans=cand)
    dx, dy = (xs[1] - xs[0]) / 2 if len(xs) > 1 else 1, (ys[1] - ys[0]) / 2 if len(ys) > 1 else 1
    im = axes[1].imshow(p, origin="lower", extent=(xs[0] - dx, xs[-1] + dx, ys[0] - dy, ys[-1] + dy),
                        cmap="coolwarm", vmin=0, vmax=1, alpha=0.6, zorder=12)
    fig.colorbar(im, ax=axes[1], fraction=0.046, label="P(Critical) of the candidate")
    r = sample.report
    axes[1].set_title(f"a missed agent reported at each position (heading {np.degrees(r[2]):.0f} deg, "
                      f"{r[3]:.1f} m/s)", fontsize=9)
    return _save(fig, path)


def plot_repair_example(sample: EvalSample, planner_classes: np.ndarray, sparq_classes: np.ndarray, repaired: int,
                        other: tuple[str, np.ndarray] | None, path: Path, extent: float = 45.0) -> Path:
    """Fig. 6a-d: (a) the perceived scene with the planner's view and the candidate, (b) the
    monitored scene with the report and the true classes, (c) SPARQ's classes and its repair,
    (d) another method's verdict (a baseline, when given; else the truth again)."""
    fig, axes = plt.subplots(1, 4, figsize=(20, 5.3))
    plans = sample.plans
    true_c = int(sample.cls[sample.candidate])
    plot_scene(sample.perceived_scene, plans, planner_classes, ax=axes[0], extent=extent, candidate=sample.candidate,
               title="(a) perceived scene: planner's classes, candidate")
    plot_scene(sample.group.scene, plans, sample.cls, failure=sample.report, ax=axes[1], extent=extent,
               candidate=sample.candidate, title=f"(b) monitored scene: true classes (candidate {CLASS_NAMES[true_c]})")
    plot_scene(sample.perceived_scene, plans, sparq_classes, failure=sample.report, ax=axes[2], extent=extent,
               candidate=sample.candidate,
               title=f"(c) SPARQ: repair -> plan {repaired} (true {CLASS_NAMES[int(sample.cls[repaired])]})")
    rxy = plans.traj[repaired, :, :2]
    axes[2].plot(rxy[:, 0], rxy[:, 1], color="black", lw=3.0, zorder=10, label="repair")
    axes[2].plot(rxy[:, 0], rxy[:, 1], color=CLASS_COLORS[int(sparq_classes[repaired])], lw=1.6, zorder=10)
    axes[2].legend(loc="upper right", fontsize=7)
    name, classes = other if other is not None else ("truth", sample.cls)
    plot_scene(sample.perceived_scene, plans, classes, failure=sample.report, ax=axes[3], extent=extent,
               candidate=sample.candidate,
               title=f"(d) {name}: candidate {CLASS_NAMES[int(classes[sample.candidate])]}")
    return _save(fig, path)
