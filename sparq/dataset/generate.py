"""Dataset generation (SPEC sections 7-8): scenes -> failures -> tree -> labels -> shards.

Everything is a pure function of (config, seed, shard): a shard holds a fixed list of scene
indices, every scene index has a fixed seed and a fixed split, so jobs can run in any order, in
parallel or on many machines, and a restarted run regenerates exactly the incomplete shards.
"""

from __future__ import annotations

import dataclasses
import json
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from sparq.config import ConfigError, require
from sparq.dataset.schema import encode_group
from sparq.dataset.shards import atomic_write_text, shard_complete, write_shard
from sparq.dataset.stats import GroupStats
from sparq.failures import BRANCH_MISSED_AGENT, FailureConfig, sample_failures
from sparq.planning.labeller import Labeller, LabellerConfig
from sparq.planning.plans import Plans
from sparq.planning.reward import classify, reward as reward_fn
from sparq.planning.tree import TreeConfig, build_tree

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class SetSpec:
    """One set of scenes of a dataset (the paper has a 25-failure and a 1-failure set)."""

    name: str
    num_scenes: int
    failures_per_scene: int


@dataclass(frozen=True)
class ShardSpec:
    set: SetSpec
    split: str
    index: int  # shard number within (set, split)
    scenes: tuple[int, ...]  # scene indices within the set

    @property
    def name(self) -> str:
        return f"{self.set.name}-{self.index:06d}"

    def path(self, out_dir: Path) -> Path:
        return out_dir / self.split / f"{self.name}.tar"


def set_specs(ds: DictConfig) -> list[SetSpec]:
    """The sets of the dataset config: ``dataset.sets`` or one set from the top-level keys."""
    sets = ds.get("sets")
    if sets:
        out = [SetSpec(str(s["name"]), int(s["num_scenes"]), int(s["failures_per_scene"])) for s in sets]
    else:
        require(ds.num_scenes is not None, "dataset.num_scenes",
                "must be a number for an endless source such as generator=synthetic")
        out = [SetSpec(str(ds.get("set_name", "main")), int(ds.num_scenes), int(ds.failures_per_scene))]
    names = [s.name for s in out]
    require(len(set(names)) == len(names), "dataset.sets", f"set names must be unique, got {names}")
    for i, s in enumerate(out):
        key = f"dataset.sets[{i}]" if sets else "dataset"
        require(s.num_scenes >= 1, f"{key}.num_scenes", f"must be >= 1, got {s.num_scenes}")
        require(s.failures_per_scene >= 1, f"{key}.failures_per_scene", f"must be >= 1, got {s.failures_per_scene}")
        require(s.name.replace("_", "").isalnum(), f"{key}.name", f"must be alphanumeric, got {s.name!r}")
    return out


def _set_id(name: str) -> int:
    return zlib.crc32(name.encode())


def split_scenes(ds: DictConfig, s: SetSpec, groups: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Scene indices of each split, in exact proportions of ``dataset.splits``. Splits are by
    scene (no scene is in two splits); with ``groups`` (a group id per scene, e.g. the log a
    real scene was cut from) whole groups are assigned, so overlapping scenes never leak."""
    fr = {k: float(ds.splits[k]) for k in SPLITS}
    require(all(v >= 0 for v in fr.values()) and abs(sum(fr.values()) - 1.0) < 1e-6, "dataset.splits",
            f"fractions must be >= 0 and sum to 1, got {fr}")
    ids = np.arange(s.num_scenes) if groups is None else np.unique(groups[:s.num_scenes])
    perm = ids[np.random.default_rng([int(ds.seed), _set_id(s.name), 7]).permutation(len(ids))]
    n_val = int(round(fr["val"] * len(ids)))
    n_test = int(round(fr["test"] * len(ids)))
    n_train = len(ids) - n_val - n_test
    parts = {"train": perm[:n_train], "val": perm[n_train:n_train + n_val], "test": perm[n_train + n_val:]}
    if groups is None:
        return {k: np.sort(v) for k, v in parts.items()}
    g = groups[:s.num_scenes]
    return {k: np.flatnonzero(np.isin(g, v)) for k, v in parts.items()}


def plan_shards(ds: DictConfig, groups: np.ndarray | None = None) -> list[ShardSpec]:
    """Every shard of the dataset in a fixed global order."""
    per = int(ds.scenes_per_shard)
    require(per >= 1, "dataset.scenes_per_shard", f"must be >= 1, got {per}")
    out = []
    for s in set_specs(ds):
        for split, idx in split_scenes(ds, s, groups).items():
            for j in range(0, len(idx), per):
                out.append(ShardSpec(s, split, j // per, tuple(int(i) for i in idx[j:j + per])))
    return out


def job_shards(ds: DictConfig, groups: np.ndarray | None = None) -> list[ShardSpec]:
    """The shards of job ``dataset.job`` out of ``dataset.num_jobs`` (round robin)."""
    n, j = int(ds.num_jobs), int(ds.job)
    require(n >= 1, "dataset.num_jobs", f"must be >= 1, got {n}")
    require(0 <= j < n, "dataset.job", f"must be in [0, {n}), got {j}")
    return [sh for i, sh in enumerate(plan_shards(ds, groups)) if i % n == j]


def scene_seed(ds: DictConfig, s: SetSpec, scene_index: int, finite: bool = False) -> int:
    """The seed the source builds scene ``scene_index`` of set ``s`` from. A finite source (real
    logs, with ``__len__``) is indexed directly, so every scene is used once."""
    if finite:
        return scene_index
    return int(np.random.SeedSequence([int(ds.seed), _set_id(s.name), scene_index]).generate_state(1)[0])


def fit_to_source(cfg: DictConfig, source: Any) -> tuple[DictConfig, np.ndarray | None]:
    """For a finite source: check the dataset fits it (``dataset.num_scenes: null`` means all of
    it) and return its split groups; an infinite source is returned unchanged."""
    if not hasattr(source, "__len__"):
        return cfg, None
    n = len(source)
    ds = cfg.dataset
    if ds.get("sets"):
        raise ConfigError("dataset.sets: several sets need an endless source (e.g. generator=synthetic); "
                          f"this source has {n} scenes")
    if ds.num_scenes is None:
        cfg = cfg.copy()
        OmegaConf.update(cfg, "dataset.num_scenes", n, merge=False)
    elif int(ds.num_scenes) > n:
        raise ConfigError(f"dataset.num_scenes: {int(ds.num_scenes)} requested but the source has only {n} "
                          "scenes (use dataset.num_scenes=null for all of them)")
    groups = source.split_groups() if hasattr(source, "split_groups") else None
    return cfg, groups


@dataclass
class Pipeline:
    """The offline labelling pipeline for one scene (shared by every job of a run)."""

    source: Any
    tree_cfg: TreeConfig
    labeller_cfg: LabellerConfig
    failure_cfg: FailureConfig
    timings: dict[str, float] = field(default_factory=lambda: {"scene": 0.0, "tree": 0.0, "label": 0.0})

    def group(self, seed: int, num_failures: int) -> tuple[Any, Plans, dict[str, np.ndarray]]:
        """The ego-frame scene, its tree and the labels of all plans under ``num_failures``
        failures drawn for it (Algorithm 1)."""
        t0 = time.perf_counter()
        scene = self.source.scene(seed).to_ego_frame()
        t1 = time.perf_counter()
        plans = build_tree(scene, self.tree_cfg).as_plans()
        t2 = time.perf_counter()
        lab = Labeller(scene, plans, self.labeller_cfg)
        full = lab.labels()
        rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
        failures = sample_failures(scene, rng, self.failure_cfg, num=num_failures)
        rcfg = self.labeller_cfg.reward
        K, N = num_failures, plans.traj.shape[0]
        out = {
            "branch": np.zeros(K, np.int8), "failure": np.zeros((K, 8), np.float32),
            "failure_agent": np.full(K, -1, np.int16), "monitor_xy": np.zeros((K, 2), np.float32),
            "robustness": np.zeros((K, N, 7), np.float32), "reward": np.zeros((K, N), np.float32),
            "cls": np.zeros((K, N), np.int8), "reward_perceived": np.zeros((K, N), np.float32),
            "candidate": np.zeros(K, np.int16),
        }
        for k, f in enumerate(failures):
            if f.branch == BRANCH_MISSED_AGENT:
                perceived, monitored = lab.without_agent(f.agent_index), full
            else:
                perceived, monitored = full, lab.with_agent(f.state, f.agent_type)
            # Labels are defined from float32 robustness so that stored robustness reproduces
            # the stored reward and class exactly.
            rob32 = monitored.robustness.astype(np.float32)
            rew = reward_fn(rob32.astype(np.float64), rcfg).astype(np.float32)
            per_rew = reward_fn(perceived.robustness.astype(np.float32).astype(np.float64), rcfg).astype(np.float32)
            out["branch"][k] = f.branch
            out["failure"][k] = f.network_vector()
            out["failure_agent"][k] = f.agent_index
            out["monitor_xy"][k] = f.monitor_xy
            out["robustness"][k] = rob32
            out["reward"][k] = rew
            out["cls"][k] = classify(rew.astype(np.float64), rcfg)
            out["reward_perceived"][k] = per_rew
            # The candidate: what the ego would execute, chosen on the perceived scene.
            out["candidate"][k] = dataclasses.replace(perceived, reward=per_rew.astype(np.float64)).candidate
        t3 = time.perf_counter()
        self.timings["scene"] += t1 - t0
        self.timings["tree"] += t2 - t1
        self.timings["label"] += t3 - t2
        return scene, plans, out


def shard_samples(pipe: Pipeline, ds: DictConfig, sh: ShardSpec, stats: GroupStats,
                  progress: Any = None) -> Iterator[dict[str, Any]]:
    finite = hasattr(pipe.source, "__len__")
    for i in sh.scenes:
        seed = scene_seed(ds, sh.set, i, finite)
        scene, plans, labels = pipe.group(seed, sh.set.failures_per_scene)
        stats.add(plans.mask, labels)
        meta = {"set": sh.set.name, "split": sh.split, "scene_index": i, "seed": seed,
                "source": scene.source, "log_id": scene.log_id, "num_failures": sh.set.failures_per_scene,
                "num_plans": int(plans.mask.sum())}
        yield encode_group(f"{sh.set.name}-{i:07d}", scene, plans, labels, meta)
        if progress is not None:
            progress.update(sh.set.failures_per_scene)


def build_pipeline(cfg: DictConfig, source: Any = None) -> Pipeline:
    from hydra.utils import instantiate

    return Pipeline(source=instantiate(cfg.generator) if source is None else source, tree_cfg=TreeConfig.from_conf(cfg.planner.tree),
                    labeller_cfg=LabellerConfig.from_conf(cfg.planner.rules, cfg.planner.predictor),
                    failure_cfg=FailureConfig.from_conf(cfg.failure))


def generate(cfg: DictConfig) -> dict[str, Any]:
    """Write this job's shards under ``cfg.out_dir`` (skipping complete ones), then merge the
    manifest if every shard of the dataset is complete. Returns a summary."""
    from tqdm import tqdm

    from sparq.dataset.manifest import write_manifest

    from hydra.utils import instantiate

    source = instantiate(cfg.generator)
    cfg, groups = fit_to_source(cfg, source)
    ds = cfg.dataset
    out_dir = Path(cfg.out_dir)
    claim_out_dir(out_dir, cfg)
    shards = job_shards(ds, groups)
    todo = [sh for sh in shards if not shard_complete(sh.path(out_dir))]
    pipe = build_pipeline(cfg, source) if todo else None
    total = sum(len(sh.scenes) * sh.set.failures_per_scene for sh in todo)
    t0 = time.perf_counter()
    with tqdm(total=total, unit="sample", desc=f"job {int(ds.job)}/{int(ds.num_jobs)}",
              disable=not bool(ds.get("progress", True)), smoothing=0.1) as bar:
        for sh in todo:
            stats = GroupStats()
            ts = time.perf_counter()
            samples = shard_samples(pipe, ds, sh, stats, bar)

            def info(sh=sh, stats=stats, ts=ts) -> dict[str, Any]:
                return {"shard": sh.name, "split": sh.split, "set": sh.set.name, "scenes": list(sh.scenes),
                        "num_groups": len(sh.scenes), "num_samples": len(sh.scenes) * sh.set.failures_per_scene,
                        "seconds": round(time.perf_counter() - ts, 3), **stats.to_json()}

            write_shard(sh.path(out_dir), samples, info)
    elapsed = time.perf_counter() - t0
    summary = {"job": int(ds.job), "num_jobs": int(ds.num_jobs), "shards": len(shards),
               "written": len(todo), "skipped": len(shards) - len(todo), "samples_written": total,
               "seconds": round(elapsed, 3), "samples_per_s": round(total / elapsed, 2) if elapsed > 0 else None,
               "timings": pipe.timings if pipe else {}}
    jobs_dir = out_dir / "jobs"
    atomic_write_text(jobs_dir / f"job-{int(ds.job)}-of-{int(ds.num_jobs)}.json", json.dumps(summary, indent=1))
    if all(shard_complete(sh.path(out_dir)) for sh in plan_shards(ds, groups)):
        write_manifest(out_dir, cfg)
    return summary


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out = {}
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def claim_out_dir(out_dir: Path, cfg: DictConfig) -> None:
    """Record the dataset's config in ``out_dir/jobs/config.yaml``, or check that the dataset
    already there was generated with the same one (``out_dir`` and the job keys aside): resuming
    with another config would mix incompatible shards, so it is refused, naming the keys."""
    path = out_dir / "jobs" / "config.yaml"
    current = _without_job_keys(cfg)
    if path.exists():
        try:
            recorded = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
        except Exception as e:  # unreadable: refuse rather than guess what the shards hold
            raise ConfigError(f"{path}: cannot read the recorded dataset config ({e}); fix or delete it, "
                              "or use a new out_dir") from e
        old = _flat(recorded)
        new = _flat(OmegaConf.to_container(current, resolve=True))
        old.pop("out_dir", None)
        new.pop("out_dir", None)
        diff = sorted(k for k in old.keys() | new.keys() if old.get(k, "<absent>") != new.get(k, "<absent>"))
        if diff:
            shown = ", ".join(f"{k}: {old.get(k, '<absent>')!r} -> {new.get(k, '<absent>')!r}" for k in diff[:6])
            more = f" (and {len(diff) - 6} more)" if len(diff) > 6 else ""
            raise ConfigError(f"{path}: the dataset in {out_dir} was generated with another config ({shown}{more}); "
                              "use a new out_dir, or delete that one to regenerate it")
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, OmegaConf.to_yaml(current))


def _without_job_keys(cfg: DictConfig) -> DictConfig:
    """The config minus what differs between jobs of one dataset (job number, progress bar)."""
    c = OmegaConf.to_container(cfg, resolve=True)
    for k in ("job", "num_jobs", "progress"):
        c.get("dataset", {}).pop(k, None)
    c.pop("hydra", None)
    return OmegaConf.create(c)


def config_for_manifest(cfg: DictConfig) -> dict[str, Any]:
    return OmegaConf.to_container(_without_job_keys(cfg), resolve=True)


__all__ = ["generate", "plan_shards", "job_shards", "split_scenes", "set_specs", "Pipeline", "ConfigError"]
