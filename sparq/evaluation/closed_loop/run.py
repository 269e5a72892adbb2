"""``python simulate.py``: build the episodes, run every arm on each (in parallel processes),
aggregate the metrics and write the tables (markdown, csv, json) and a filmstrip."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from sparq.dataset.shards import atomic_write_text
from sparq.evaluation.closed_loop.config import SimulateConfig
from sparq.evaluation.closed_loop.episode import Context, Episode, EpisodeSpec, run_episode
from sparq.evaluation.closed_loop.metrics import PER_EPISODE, aggregate, episode_metrics
from sparq.evaluation.closed_loop.worlds import World, replay_log
from sparq.failures import FailureConfig
from sparq.planning.labeller import LabellerConfig
from sparq.planning.tree import TreeConfig
from sparq.scenes.synthetic import SyntheticSource, derive_seed

_CONTEXT: dict[str, Any] = {}


def make_context(cfg: DictConfig | dict, with_methods: bool = True) -> Context:
    """Configs, monitor and baselines for the episodes (the monitor and tables loaded once)."""
    cfg = OmegaConf.create(cfg) if not isinstance(cfg, DictConfig) else cfg
    sim = SimulateConfig.from_conf(cfg, float(cfg.time.dt))
    ctx = Context(sim=sim, tree=TreeConfig.from_conf(cfg.planner.tree),
                  labeller=LabellerConfig.from_conf(cfg.planner.rules, cfg.planner.predictor),
                  failure=FailureConfig.from_conf(cfg.failure),
                  agent_radius=float(cfg.generator.get("agent_radius", 100.0)) if "generator" in cfg else 100.0)
    if with_methods:
        if sim.arms.sparq:
            from sparq.monitor import SparqMonitor
            ctx.monitor = SparqMonitor.load(sim.ckpt, backend=sim.monitor.backend, threads=sim.monitor.threads)
        if sim.arms.baselines:
            from sparq.evaluation.baselines import BaselineConfig, make_baseline
            bcfg = BaselineConfig.from_conf(cfg.baseline)
            ctx.baselines = {b: make_baseline(b, bcfg, ctx.labeller, build=False, progress=False).prepare()
                             for b in sim.arms.baselines}
    return ctx


def _source(cfg: DictConfig) -> Any:
    sim_src = cfg.episodes.source
    if sim_src == "synthetic":
        return SyntheticSource.from_conf(cfg.generator)
    from sparq.config import load_conf
    from sparq.scenes.scenarionet import ScenarioNetSource
    sn = load_conf("generator/scenarionet", **{"paths": list(cfg.episodes.scenarionet_paths)})
    return ScenarioNetSource.from_conf(sn)


def episode_world(source: Any, sim: SimulateConfig, index: int, steps: int) -> tuple[Any, int]:
    """A factory of the world of episode ``index`` and the seed it was built from. Synthetic
    scenes without any agent are skipped (the next derived seed, ``max_redraws`` times)."""
    e = sim.episodes
    if isinstance(source, SyntheticSource):
        for attempt in range(e.max_redraws + 1):
            seed = derive_seed(e.seed, index + attempt * e.count)
            world = source.world(seed, steps, visible_lateral=e.visible_lateral)
            if len(world.scene0.agents):
                break
        return (lambda: world), seed
    n = len(source)
    i = (e.seed + index) % n
    world = replay_log(source, i, steps)
    return (lambda: world), i


def episode_spec(sim: SimulateConfig, index: int, seed: int, dt: float) -> EpisodeSpec:
    rng = np.random.default_rng([sim.episodes.seed, index, 3])
    lo, hi = sim.failure.duration
    return EpisodeSpec(index=index, seed=int(seed) & 0x7FFFFFFF,
                       onset_step=int(round(sim.failure.onset / dt)),
                       duration_steps=int(round(rng.uniform(lo, hi) / dt)))


def _worker_run(cfg_yaml: str, indices: list[int]) -> list[tuple[int, dict, float, Episode | None]]:
    """Run the episodes ``indices`` in this process (the context is built once per process)."""
    ctx = _CONTEXT.get(cfg_yaml)
    cfg = OmegaConf.create(cfg_yaml)
    if ctx is None:
        ctx = _CONTEXT[cfg_yaml] = make_context(cfg)
        _CONTEXT[cfg_yaml + "/source"] = _source(cfg)
    source = _CONTEXT[cfg_yaml + "/source"]
    sim = ctx.sim
    steps = int(round(sim.episodes.duration / float(cfg.time.dt)))
    keep = sim.figures.episode
    out = []
    for i in indices:
        t, c = time.perf_counter(), time.process_time()
        make, seed = episode_world(source, sim, i, steps)
        spec = episode_spec(sim, i, seed, float(cfg.time.dt))
        ep = run_episode(make, spec, ctx, sim.arm_names())
        m = episode_metrics(ep, ctx.labeller, sim.metrics)
        wanted = sim.figures.filmstrip and (i == keep if keep is not None else i < 8)
        out.append((i, m, (time.perf_counter() - t, time.process_time() - c), ep if wanted else None))
    return out


def run_episodes(cfg: DictConfig, indices: list[int] | None = None) -> tuple[list[dict], list[float], dict[int, Episode]]:
    """Per-episode metrics (in episode order), (wall, CPU) seconds per episode, and the kept
    episodes."""
    sim = SimulateConfig.from_conf(cfg, float(cfg.time.dt))
    idx = list(range(sim.episodes.count)) if indices is None else list(indices)
    cfg_yaml = OmegaConf.to_yaml(cfg, resolve=True)
    chunks = [idx[k:k + sim.chunk] for k in range(0, len(idx), sim.chunk)]
    if sim.workers == 1:
        results = [r for c in chunks for r in _worker_run(cfg_yaml, c)]
    else:
        from joblib import Parallel, delayed
        results = [r for part in Parallel(n_jobs=sim.workers, backend="loky")(
            delayed(_worker_run)(cfg_yaml, c) for c in chunks) for r in part]
    results.sort(key=lambda r: r[0])
    keep: dict[int, Episode] = {}
    for i, _, _, ep in results:
        if ep is not None:
            keep[i] = ep
    return [r[1] for r in results], [r[2] for r in results], keep


LABELS = {"perfect": "Perfect perception", "no_monitor": "Failure, no monitor", "sparq": "Failure + SPARQ",
          "frt3d": "Failure + FRT-3D", "frt4d": "Failure + FRT-4D", "game": "Failure + 2P-Game",
          "brake_on_report": "Failure + brake on report", "oracle": "Failure + oracle labels"}
COLUMNS = [("collision", "At-fault collisions", 100, "%"), ("collision_reduction", "Reduction vs no monitor", 100, "%"),
           ("offroad", "Off-road", 100, "%"), ("red_light", "Red light", 100, "%"),
           ("progress_vs_perfect", "Progress vs perfect", 100, "%"),
           ("false_interventions", "False interventions / ep.", 1, ""), ("interventions", "Repairs / ep.", 1, ""),
           ("min_ttc", "Min TTC (s)", 1, ""), ("mean_abs_jerk", "Mean abs. jerk (m/s3)", 1, ""),
           ("score", "nuPlan-style score", 1, "")]


def _cell(e: dict[str, float], scale: float, unit: str) -> str:
    if not np.isfinite(e["value"]):
        return "n/a"
    return f"{e['value'] * scale:.1f}{unit} [{e['low'] * scale:.1f}, {e['high'] * scale:.1f}]" if scale == 100 else \
        f"{e['value']:.2f} [{e['low']:.2f}, {e['high']:.2f}]"


def tables(agg: dict[str, Any]) -> tuple[str, str]:
    """Markdown and csv of the aggregate (value [low, high] with the 95 % interval)."""
    head = "| Arm | " + " | ".join(c[1] for c in COLUMNS) + " |"
    md = [head, "|" + "---|" * (len(COLUMNS) + 1)]
    csv = ["arm," + ",".join(f"{c[0]},{c[0]}_low,{c[0]}_high" for c in COLUMNS)]
    for arm, r in agg["arms"].items():
        md.append(f"| {LABELS.get(arm, arm)} | " + " | ".join(_cell(r[c[0]], c[2], c[3]) for c in COLUMNS) + " |")
        csv.append(arm + "," + ",".join(f"{r[c[0]]['value']:.6g},{r[c[0]]['low']:.6g},{r[c[0]]['high']:.6g}"
                                        for c in COLUMNS))
    return "\n".join(md) + "\n", "\n".join(csv) + "\n"


def simulate(cfg: DictConfig) -> dict[str, Any]:
    """The whole closed-loop run of ``conf/simulate.yaml``; returns the aggregate."""
    sim = SimulateConfig.from_conf(cfg, float(cfg.time.dt))  # refuse bad values before any work
    out_dir = Path(str(cfg.out_dir))
    out_dir.mkdir(parents=True, exist_ok=True)
    t = time.time()
    per_ep, secs, kept = run_episodes(cfg)
    wall = time.time() - t
    arms = sim.arm_names()
    agg = aggregate(per_ep, arms, sim.metrics)
    agg["wall_s"] = wall
    agg["episode_s_mean"] = float(np.mean([s[0] for s in secs]))
    agg["episode_cpu_s_mean"] = float(np.mean([s[1] for s in secs]))
    agg["workers"] = sim.workers
    agg["load"] = os.getloadavg()
    md, csv = tables(agg)
    atomic_write_text(out_dir / "closed_loop.md", md)
    atomic_write_text(out_dir / "closed_loop.csv", csv)
    atomic_write_text(out_dir / "closed_loop.json", json.dumps(agg, indent=1))
    atomic_write_text(out_dir / "episodes.json", json.dumps(per_ep))
    if sim.figures.filmstrip and kept:
        from sparq.evaluation.closed_loop.filmstrip import pick_episode, render_filmstrip
        ep = kept[sim.figures.episode] if sim.figures.episode in kept else pick_episode(kept, per_ep)
        render_filmstrip(ep, Path(sim.figures.out), sim.figures.frames)
    print(md)
    print(f"{len(per_ep)} episodes x {len(arms)} arms in {wall:.0f} s with {sim.workers} workers "
          f"({agg['episode_s_mean']:.2f} s wall, {agg['episode_cpu_s_mean']:.2f} s CPU per episode, all arms; "
          f"load {agg['load'][0]:.1f})")
    return agg


__all__ = ["simulate", "run_episodes", "make_context", "episode_world", "episode_spec", "tables", "PER_EPISODE"]
