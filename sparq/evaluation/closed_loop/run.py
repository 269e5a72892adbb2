"""``python simulate.py``: build the episodes, run every arm on each (in parallel processes),
aggregate the metrics and write the tables (markdown, csv, json) and a filmstrip."""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from sparq.config import ConfigError, describe_differences, flatten, require
from sparq.dataset.shards import atomic_write_text
from sparq.evaluation.closed_loop.config import SimulateConfig
from sparq.evaluation.closed_loop.episode import Context, Episode, EpisodeSpec, run_episode
from sparq.evaluation.closed_loop.metrics import PER_EPISODE, aggregate, episode_metrics
from sparq.evaluation.closed_loop.worlds import World, replay_log
from sparq.failures import FailureConfig, ReportConfig
from sparq.planning.labeller import LabellerConfig
from sparq.planning.tree import TreeConfig
from sparq.scenes.synthetic import SyntheticSource, derive_seed

_CONTEXT: dict[str, Any] = {}


def make_context(cfg: DictConfig | dict, with_methods: bool = True) -> Context:
    """Configs, monitor and baselines for the episodes (the monitor and tables loaded once)."""
    cfg = OmegaConf.create(cfg) if not isinstance(cfg, DictConfig) else cfg
    sim = SimulateConfig.from_conf(cfg, float(cfg.time.dt))
    tree = TreeConfig.from_conf(cfg.planner.tree)
    limit = tree.max_longitudinal_acceleration
    require(sim.base_planner.emergency_deceleration <= limit, "base_planner.emergency_deceleration",
            f"must be <= planner.tree.max_longitudinal_acceleration = {limit} m/s^2 (the braking limit), got "
            f"{sim.base_planner.emergency_deceleration}")
    tree = dataclasses.replace(tree, emergency_deceleration=sim.base_planner.emergency_deceleration)
    ctx = Context(sim=sim, tree=tree,
                  labeller=LabellerConfig.from_conf(cfg.planner.rules, cfg.planner.predictor),
                  failure=FailureConfig.from_conf(cfg.failure), report=ReportConfig.from_conf(cfg.failure.report),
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


def _context(cfg_yaml: str) -> tuple[Context, Any, DictConfig]:
    """The context and scene source of a config (built once per process)."""
    ctx = _CONTEXT.get(cfg_yaml)
    cfg = OmegaConf.create(cfg_yaml)
    if ctx is None:
        ctx = _CONTEXT[cfg_yaml] = make_context(cfg)
        _CONTEXT[cfg_yaml + "/source"] = _source(cfg)
    return ctx, _CONTEXT[cfg_yaml + "/source"], cfg


def run_one(cfg_yaml: str, index: int) -> Episode:
    """Episode ``index`` of the config (every arm): the same whichever process runs it."""
    ctx, source, cfg = _context(cfg_yaml)
    sim = ctx.sim
    # the worlds run a plan horizon past the episode: the oracle arm rolls them on to learn the missed
    # agent's true future
    steps = int(round(sim.episodes.duration / float(cfg.time.dt))) + ctx.tree.horizon_steps
    make, seed = episode_world(source, sim, index, steps)
    spec = episode_spec(sim, index, seed, float(cfg.time.dt))
    return run_episode(make, spec, ctx, sim.arm_names())


def _worker_run(cfg_yaml: str, indices: list[int], chunk_file: str | None = None) -> list[tuple[int, dict, tuple]]:
    """Run the episodes ``indices`` in this process; with ``chunk_file`` their metrics are
    written there (atomically) when the chunk is done, so that a resumed run skips it."""
    ctx, _, _ = _context(cfg_yaml)
    out = []
    for i in indices:
        t, c = time.perf_counter(), time.process_time()
        ep = run_one(cfg_yaml, i)
        m = episode_metrics(ep, ctx.labeller, ctx.sim.metrics)
        out.append((i, m, (time.perf_counter() - t, time.process_time() - c)))
    if chunk_file is not None:
        atomic_write_text(Path(chunk_file), json.dumps({"episodes": [[i, m, list(sec)] for i, m, sec in out]}))
    return out


CHUNKS = "chunks"  # out_dir/chunks/NNNNN.json: the metrics of each finished chunk of episodes


def _chunk_file(out_dir: Path | None, k: int) -> str | None:
    return None if out_dir is None else str(out_dir / CHUNKS / f"{k:05d}.json")


def _finished_chunk(path: str | None, indices: list[int], arms: list[str]) -> list[tuple[int, dict, tuple]] | None:
    """The results of a chunk a previous run finished (None: not finished). A file that is not
    this chunk's (other episodes, other arms, a missing metric) is refused, naming it."""
    if path is None or not os.path.isfile(path):
        return None
    again = "delete it to run those episodes again"
    try:
        rows = [(int(i), m, tuple(float(x) for x in sec)) for i, m, sec in json.loads(Path(path).read_text())["episodes"]]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"{path}: unreadable chunk of a previous run ({e}); {again}", key="resume") from e
    if [r[0] for r in rows] != list(indices):
        raise ConfigError(f"{path}: holds episodes {[r[0] for r in rows]}, this run's chunk is {list(indices)}; "
                          f"{again}", key="resume")
    for i, m, _ in rows:
        if not isinstance(m, dict) or sorted(m) != sorted(arms):
            raise ConfigError(f"{path}: episode {i} holds the arms {sorted(m) if isinstance(m, dict) else m}, this "
                              f"run's are {sorted(arms)}; {again}", key="resume")
        short = [f"{a}.{k}" for a in arms for k in (*PER_EPISODE, "collision_time") if k not in m[a]]
        if short:
            raise ConfigError(f"{path}: episode {i} lacks {', '.join(short[:3])}; {again}", key="resume")
    return rows


class Terminated(KeyboardInterrupt):
    """SIGTERM during a parallel run. joblib handles it as Ctrl-C: it kills its worker processes."""


def _kill_loky_workers() -> None:
    """Kill the workers of loky's reusable executor (the one joblib's loky backend runs on), in
    case the signal came before joblib's own abort could (while it was starting them)."""
    from joblib.externals.loky import reusable_executor

    executor = getattr(reusable_executor, "_executor", None)  # None: never started; no public getter
    if executor is not None:                                  # that does not start one
        executor.shutdown(wait=True, kill_workers=True)


@contextmanager
def _workers_end_on_sigterm() -> Iterator[None]:
    """While the block runs, SIGTERM stops the worker processes, as SIGINT does, before the
    process ends. Without it SIGTERM kills this process alone and the loky workers and resource
    trackers run on. Afterwards the previous handler is back; a SIGTERM that came is delivered
    again to it (default: this process ends by SIGTERM). Nothing changes where SIGTERM is ignored,
    its handler was not set from Python, or this is not the main thread (no handler can be set)."""
    previous = signal.getsignal(signal.SIGTERM)
    if previous in (signal.SIG_IGN, None) or threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_sigterm(signum: int, frame: Any) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not cut the cleanup short
        raise Terminated("SIGTERM: the closed-loop run is stopped, its worker processes too")

    signal.signal(signal.SIGTERM, on_sigterm)
    try:
        yield
    except Terminated:
        _kill_loky_workers()
        signal.signal(signal.SIGTERM, previous)
        os.kill(os.getpid(), signal.SIGTERM)  # end as SIGTERM would have, now that no worker is left
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_episodes(cfg: DictConfig, indices: list[int] | None = None,
                 out_dir: Path | None = None) -> tuple[list[dict], list[tuple], int]:
    """Per-episode metrics (in episode order), (wall, CPU) seconds per episode and the number of
    episodes run now. With ``out_dir`` every finished chunk is kept in ``out_dir/chunks/`` and
    the chunks found there are not run again (a resumed run). With ``workers`` > 1 a SIGTERM
    ends the worker processes too (see :func:`_workers_end_on_sigterm`)."""
    sim = SimulateConfig.from_conf(cfg, float(cfg.time.dt))
    idx = list(range(sim.episodes.count)) if indices is None else list(indices)
    cfg_yaml = OmegaConf.to_yaml(cfg, resolve=True)
    chunks = [idx[k:k + sim.chunk] for k in range(0, len(idx), sim.chunk)]
    if out_dir is not None:
        (out_dir / CHUNKS).mkdir(parents=True, exist_ok=True)
    results, todo = [], []
    for k, c in enumerate(chunks):
        done = _finished_chunk(_chunk_file(out_dir, k), c, sim.arm_names())
        if done is None:
            todo.append((k, c))
        else:
            results += done
    if sim.workers == 1 or len(todo) <= 1:
        results += [r for k, c in todo for r in _worker_run(cfg_yaml, c, _chunk_file(out_dir, k))]
    else:
        from joblib import Parallel, delayed
        with _workers_end_on_sigterm():
            results += [r for part in Parallel(n_jobs=sim.workers, backend="loky")(
                delayed(_worker_run)(cfg_yaml, c, _chunk_file(out_dir, k)) for k, c in todo) for r in part]
    results.sort(key=lambda r: r[0])
    return [r[1] for r in results], [r[2] for r in results], sum(len(c) for _, c in todo)


LABELS = {"perfect": "Perfect perception", "no_monitor": "Failure, no monitor", "sparq": "Failure + SPARQ",
          "frt3d": "Failure + FRT-3D", "frt4d": "Failure + FRT-4D", "game": "Failure + 2P-Game",
          "brake_on_report": "Failure + brake on report", "rule_check": "Failure + rule check on the report",
          "mc_rule_check": "Failure + MC rule check", "oracle": "Failure + oracle (true state and future)"}
COLUMNS = [("prevented", "Preventable collisions prevented", 100, "%"), ("collision", "At-fault collisions", 100, "%"),
           ("collision_reduction", "Reduction vs no monitor", 100, "%"),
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
    md += ["", "Time to the first at-fault collision (s; the arm's episode ends there), over the episodes "
           "with one:", "", "| Arm | episodes | median | quartiles | per second |", "|---|---|---|---|---|"]
    for arm, r in agg["arms"].items():
        t = r["collision_time"]
        hist = ", ".join(f"{k}: {v}" for k, v in t["histogram"].items() if v)
        md.append(f"| {LABELS.get(arm, arm)} | {t['count']} | {t['median']:.1f} | [{t['q25']:.1f}, {t['q75']:.1f}] | "
                  f"{hist or '-'} |" if t["count"] else f"| {LABELS.get(arm, arm)} | 0 | - | - | - |")
    return "\n".join(md) + "\n", "\n".join(csv) + "\n"


CLAIM = "simulate_config.yaml"  # the config of the run that claimed the folder
OUTPUTS = ("closed_loop.md", "closed_loop.csv", "closed_loop.json", "episodes.json", "filmstrip.png", CHUNKS)
# keys that say where and how fast, not what: an episode depends only on its index and the config
RUN_KEYS = ("out_dir", "resume", "paths.output_dir", "workers", "monitor.threads")


def _comparable(resolved: dict[str, Any]) -> dict[str, Any]:
    """The flat config without :data:`RUN_KEYS`, paths inside its ``out_dir`` made relative to it
    (``figures.out``), so the same folder spelt another way compares equal."""
    flat = flatten(resolved)
    root = os.path.normpath(str(flat.get("out_dir", "")))
    out = {}
    for k, v in flat.items():
        if k in RUN_KEYS:
            continue
        if isinstance(v, str) and (os.path.normpath(v) + "/").startswith(root + "/"):
            v = os.path.join("${out_dir}", os.path.relpath(os.path.normpath(v), root))
        out[k] = v
    return out


class _dir_locked:
    """An exclusive ``flock`` on the folder itself (no lock file left in it)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __enter__(self) -> None:
        self.fd = os.open(self.path, os.O_RDONLY)
        fcntl.flock(self.fd, fcntl.LOCK_EX)

    def __exit__(self, *exc: Any) -> None:
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)


def claim_out_dir(out_dir: Path, cfg: DictConfig, resume: bool) -> None:
    """Record ``cfg`` (resolved) in ``out_dir/simulate_config.yaml`` before any work, refusing a
    folder that already holds simulate output (:data:`OUTPUTS`, or a recorded config): a second
    run there would leave its tables beside the first one's figure. ``resume`` lets the run go on
    there if the recorded config equals ``cfg`` (:data:`RUN_KEYS` aside): its finished chunks
    are kept and the other episodes run (:func:`run_episodes`), then every output is written
    again. Hydra's own files (``.hydra/``, ``*.log``) do not count."""
    record = out_dir / CLAIM
    current = OmegaConf.to_container(cfg, resolve=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    with _dir_locked(out_dir):  # check and write are one step for runs started together
        used = [n for n in (*OUTPUTS, CLAIM) if (out_dir / n).exists()]
        if used and not resume:
            raise ConfigError(f"{out_dir} already holds a simulate run ({', '.join(used)}); use a new out_dir, "
                              "or resume=true to redo that run there with the same config", key="out_dir")
        if used and not record.is_file():
            raise ConfigError(f"{out_dir} holds simulate output ({', '.join(used)}) but no {CLAIM}, so the config "
                              "it was made with is unknown: use a new out_dir, or delete those files", key="resume")
        if used:
            try:
                recorded = OmegaConf.to_container(OmegaConf.load(record), resolve=True)
            except Exception as e:  # unreadable: refuse rather than guess what the outputs are
                raise ConfigError(f"{record}: cannot read the recorded config ({e}); fix or delete it, "
                                  "or use a new out_dir", key="resume") from e
            old, new = _comparable(recorded), _comparable(current)
            diff = describe_differences(old, new)
            if diff:
                raise ConfigError(f"{record}: the run in {out_dir} was made with another config ({diff}); "
                                  "use a new out_dir, or the same config to redo it", key="resume")
        atomic_write_text(record, OmegaConf.to_yaml(OmegaConf.create(current)))


def simulate(cfg: DictConfig) -> dict[str, Any]:
    """The whole closed-loop run of ``conf/simulate.yaml``; returns the aggregate. The config is
    validated before ``out_dir`` is claimed (:func:`claim_out_dir`), so a refused one claims nothing."""
    sim = SimulateConfig.from_conf(cfg, float(cfg.time.dt))  # refuse bad values before any work
    make_context(cfg, with_methods=False)  # the planner, rules and failure settings too
    require(not sim.arms.sparq or Path(str(sim.ckpt)).exists(), "ckpt", f"no such checkpoint or bundle: {sim.ckpt}")
    out_dir = Path(str(cfg.out_dir))
    claim_out_dir(out_dir, cfg, sim.resume)
    t = time.time()
    per_ep, secs, ran = run_episodes(cfg, out_dir=out_dir)
    wall = time.time() - t
    arms = sim.arm_names()
    agg = aggregate(per_ep, arms, sim.metrics)
    agg["wall_s"] = wall
    agg["episodes_run_now"] = ran  # the others were finished chunks of an interrupted run
    agg["episode_s_mean"] = float(np.mean([s[0] for s in secs]))
    agg["episode_cpu_s_mean"] = float(np.mean([s[1] for s in secs]))
    agg["workers"] = sim.workers
    agg["load"] = os.getloadavg()
    md, csv = tables(agg)
    atomic_write_text(out_dir / "closed_loop.md", md)
    atomic_write_text(out_dir / "closed_loop.csv", csv)
    atomic_write_text(out_dir / "closed_loop.json", json.dumps(agg, indent=1))
    atomic_write_text(out_dir / "episodes.json", json.dumps(per_ep))
    if sim.figures.filmstrip and per_ep:
        from sparq.evaluation.closed_loop.filmstrip import pick_episode, render_filmstrip
        k = sim.figures.episode if sim.figures.episode is not None else pick_episode(per_ep[:8])
        render_filmstrip(run_one(OmegaConf.to_yaml(cfg, resolve=True), k), Path(sim.figures.out), sim.figures.frames)
    print(md)
    print(f"{len(per_ep)} episodes x {len(arms)} arms ({ran} run now) in {wall:.0f} s with {sim.workers} workers "
          f"({agg['episode_s_mean']:.2f} s wall, {agg['episode_cpu_s_mean']:.2f} s CPU per episode, all arms; "
          f"load {agg['load'][0]:.1f})")
    return agg


__all__ = ["simulate", "run_episodes", "claim_out_dir", "make_context", "episode_world", "episode_spec", "tables",
           "PER_EPISODE"]
