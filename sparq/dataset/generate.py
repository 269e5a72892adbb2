"""Dataset generation (SPEC sections 7-8): scenes -> failures -> tree -> labels -> shards.

Everything is a pure function of (config, seed, shard): a shard holds a fixed list of scene
indices, every scene index has a fixed seed and a fixed split, so jobs can run in any order, in
parallel or on many machines, and a restarted run regenerates exactly the incomplete shards.
"""

from __future__ import annotations

import fcntl
import json
import logging
import math
import os
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from sparq.config import ConfigError, describe_differences, flatten, load_conf, require, require_int
from sparq.dataset.provenance import without_job_keys
from sparq.dataset.schema import encode_group
from sparq.dataset.shards import ShardError, atomic_write_text, shard_complete, verify_shard, write_shard
from sparq.dataset.stats import GroupStats
from sparq.dataset.manifest import SPLITS
from sparq.failures import (
    FAILURE_DIM, REPORT_DIM, FailureConfig, ReportConfig, draw_reports, failure_labels, sample_failures,
)
from sparq.planning.labeller import Labeller, LabellerConfig
from sparq.planning.plans import Plans
from sparq.planning.rules import NUM_RULES
from sparq.planning.tree import TreeConfig, build_tree
from sparq.planning.plans import PHEADING, PSPEED, PX, PY
from sparq.scene.model import HEADING, LENGTH, WIDTH, X, Y, Scene, transform_states
from sparq.scenes import FiniteSceneSource, SceneSource
from sparq.scenes.source import Rollout, RolloutSource

log = logging.getLogger(__name__)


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


#: the keys of the ``dataset`` section and of one of its ``sets`` (anything else is refused)
DATASET_KEYS = ("name", "seed", "num_scenes", "failures_per_scene", "set_name", "sets", "scenes_per_shard",
                "splits", "job", "num_jobs", "progress")
SET_KEYS = ("name", "num_scenes", "failures_per_scene")


def check_dataset_keys(ds: DictConfig) -> None:
    """Refuse a key of the ``dataset`` section that nothing reads, naming its full path."""
    nodes = [("dataset", ds, DATASET_KEYS), ("dataset.splits", ds.get("splits") or {}, SPLITS)]
    nodes += [(f"dataset.sets[{i}]", s, SET_KEYS) for i, s in enumerate(ds.get("sets") or [])]
    for path, node, known in nodes:
        for k in node:
            require(k in known, f"{path}.{k}", f"unknown key (known: {', '.join(known)})")


def set_specs(ds: DictConfig) -> list[SetSpec]:
    """The sets of the dataset config: ``dataset.sets`` or one set from the top-level keys."""
    sets = ds.get("sets")
    if sets:
        out = [SetSpec(str(s["name"]), require_int(s["num_scenes"], f"dataset.sets[{i}].num_scenes", 1),
                       require_int(s["failures_per_scene"], f"dataset.sets[{i}].failures_per_scene", 1))
               for i, s in enumerate(sets)]
        name_keys = [f"dataset.sets[{i}].name" for i in range(len(sets))]
    else:
        require(ds.num_scenes is not None, "dataset.num_scenes",
                "must be a number for an endless source such as generator=synthetic")
        out = [SetSpec(str(ds.get("set_name", "main")), require_int(ds.num_scenes, "dataset.num_scenes", 1),
                       require_int(ds.failures_per_scene, "dataset.failures_per_scene", 1))]
        name_keys = ["dataset.set_name"]
    names = [s.name for s in out]
    require(len(set(names)) == len(names), "dataset.sets", f"set names must be unique, got {names}")
    for s, key in zip(out, name_keys):
        require(s.name.replace("_", "").isalnum(), key, f"must be alphanumeric (it names files), got {s.name!r}")
    return out


def _set_id(name: str) -> int:
    return zlib.crc32(name.encode())


def split_scenes(ds: DictConfig, s: SetSpec, groups: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Scene indices of each split, in exact proportions of ``dataset.splits``. Splits are by
    scene (no scene is in two splits); with ``groups`` (a group id per scene, e.g. the log a
    real scene was cut from) whole groups are assigned, so overlapping scenes never leak.
    ``calib`` may be left out (0): the other splits are then exactly those of a config without
    it (a permutation cut in the order train, val, calib, test)."""
    fr = {}
    for k in SPLITS:
        v = ds.splits.get(k, 0.0 if k == "calib" else None)
        require(isinstance(v, (int, float)) and not isinstance(v, bool), f"dataset.splits.{k}", f"must be a number, got {v!r}")
        fr[k] = float(v)
    require(all(v >= 0 for v in fr.values()) and abs(sum(fr.values()) - 1.0) < 1e-6, "dataset.splits",
            f"fractions must be >= 0 and sum to 1, got {fr}")
    ids = np.arange(s.num_scenes) if groups is None else np.unique(groups[:s.num_scenes])
    perm = ids[np.random.default_rng([int(ds.seed), _set_id(s.name), 7]).permutation(len(ids))]
    n_val = int(round(fr["val"] * len(ids)))
    n_calib = int(round(fr["calib"] * len(ids)))
    n_test = int(round(fr["test"] * len(ids)))
    n_train = len(ids) - n_val - n_calib - n_test
    require(n_train >= 0, "dataset.splits", f"{fr} rounds to more than the {len(ids)} scenes")
    a, b = n_train + n_val, n_train + n_val + n_calib
    parts = {"train": perm[:n_train], "val": perm[n_train:a], "calib": perm[a:b], "test": perm[b:]}
    empty = [k for k in SPLITS if fr[k] > 0 and len(parts[k]) == 0]
    if empty:
        unit = "scenes" if groups is None else "logs (split groups)"
        raise ConfigError(f"dataset.num_scenes: {len(ids)} {unit} in set {s.name!r} are too few for "
                          f"dataset.splits={fr}: split(s) {empty} would be empty; use more scenes or set those "
                          "fractions to 0")
    if groups is None:
        return {k: np.sort(v) for k, v in parts.items()}
    g = groups[:s.num_scenes]
    return {k: np.flatnonzero(np.isin(g, v)) for k, v in parts.items()}


def plan_shards(ds: DictConfig, groups: np.ndarray | None = None) -> list[ShardSpec]:
    """Every shard of the dataset in a fixed global order."""
    per = require_int(ds.scenes_per_shard, "dataset.scenes_per_shard", 1)
    out = []
    for s in set_specs(ds):
        for split, idx in split_scenes(ds, s, groups).items():
            for j in range(0, len(idx), per):
                out.append(ShardSpec(s, split, j // per, tuple(int(i) for i in idx[j:j + per])))
    return out


def job_shards(ds: DictConfig, groups: np.ndarray | None = None) -> list[ShardSpec]:
    """The shards of job ``dataset.job`` out of ``dataset.num_jobs`` (round robin)."""
    n, j = require_int(ds.num_jobs, "dataset.num_jobs", 1), require_int(ds.job, "dataset.job")
    require(0 <= j < n, "dataset.job", f"must be in [0, {n}), got {j}")
    return [sh for i, sh in enumerate(plan_shards(ds, groups)) if i % n == j]


def scene_seed(ds: DictConfig, s: SetSpec, scene_index: int, finite: bool = False) -> int:
    """The seed the source builds scene ``scene_index`` of set ``s`` from. A finite source (real
    logs, a :class:`FiniteSceneSource`) is indexed directly, so every scene is used once."""
    if finite:
        return scene_index
    return int(np.random.SeedSequence([int(ds.seed), _set_id(s.name), scene_index]).generate_state(1)[0])


def fit_to_source(cfg: DictConfig, source: SceneSource) -> tuple[DictConfig, np.ndarray | None]:
    """For a finite source: check the dataset fits it (``dataset.num_scenes: null`` means all of
    it) and return its split groups; an infinite source is returned unchanged."""
    if not isinstance(source, FiniteSceneSource):
        return cfg, None
    n = len(source)
    ds = cfg.dataset
    if n == 0:
        skipped = dict(getattr(source, "skipped", {}))
        files = len(getattr(source, "files", []))
        raise ConfigError(f"generator.paths: no usable scene in {files} file(s) of the source "
                          f"(candidates skipped, by reason: {skipped}); e.g. 'ego_invalid' means the ego's track "
                          "is missing or NaN at every usable t0")
    if ds.get("sets"):
        raise ConfigError("dataset.sets: several sets need an endless source (e.g. generator=synthetic); "
                          f"this source has {n} scenes")
    if ds.num_scenes is None:
        cfg = cfg.copy()
        OmegaConf.update(cfg, "dataset.num_scenes", n, merge=False)
    elif require_int(ds.num_scenes, "dataset.num_scenes", 1) > n:
        raise ConfigError(f"dataset.num_scenes: {int(ds.num_scenes)} requested but the source has only {n} "
                          "scenes (use dataset.num_scenes=null for all of them)")
    return cfg, source.split_groups()


@dataclass
class Pipeline:
    """The offline labelling pipeline for one scene (shared by every job of a run)."""

    source: SceneSource
    tree_cfg: TreeConfig
    labeller_cfg: LabellerConfig
    failure_cfg: FailureConfig
    report_cfg: ReportConfig
    label_futures: str  # labels.futures (SPEC 7.2): predicted | actual
    visible_lateral: float  # labels.visible_lateral: the synthetic world's IDM leader test (m)
    timings: dict[str, float] = field(default_factory=lambda: {"scene": 0.0, "tree": 0.0, "label": 0.0})

    def group(self, seed: int, num_failures: int) -> tuple[Scene, Plans, dict[str, np.ndarray]]:
        """The ego-frame scene, its tree and the labels of all plans under ``num_failures``
        failures drawn for it (Algorithm 1)."""
        t0 = time.perf_counter()
        rollout = None
        if self.label_futures == "actual":
            rollout = self.source.rollout(seed, int(self.labeller_cfg.predictor.horizon_steps), self.visible_lateral)
            source_scene = rollout.scene
        else:
            source_scene = self.source.scene(seed)
        scene = source_scene.to_ego_frame()
        t1 = time.perf_counter()
        plans = build_tree(scene, self.tree_cfg).as_plans()
        t2 = time.perf_counter()
        lab = Labeller(scene, plans, self.labeller_cfg)
        truth, held = (None, 0) if rollout is None else actual_labeller(lab, source_scene, rollout)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
        failures = sample_failures(scene, rng, self.failure_cfg, num=num_failures)
        # the monitor's reports from a stream of their own: every report model sees the same
        # scenes and failures (an exact report is the data of before, bit for bit)
        failures, reports = draw_reports(failures, self.report_cfg, np.random.default_rng(np.random.SeedSequence([seed, 2])))
        K, N = num_failures, plans.traj.shape[0]
        out = {
            "branch": np.zeros(K, np.int8), "failure": np.zeros((K, FAILURE_DIM), np.float32),
            "report": reports.astype(np.float32).reshape(K, REPORT_DIM),
            "failure_agent": np.full(K, -1, np.int16), "monitor_xy": np.zeros((K, 2), np.float32),
            "robustness": np.zeros((K, N, NUM_RULES), np.float32), "reward": np.zeros((K, N), np.float32),
            "cls": np.zeros((K, N), np.int8), "reward_perceived": np.zeros((K, N), np.float32),
            "candidate": np.zeros(K, np.int16),
        }
        for k, f in enumerate(failures):
            out["branch"][k] = f.branch
            out["failure"][k] = f.network_vector()
            out["failure_agent"][k] = f.agent_index
            out["monitor_xy"][k] = f.monitor_xy
        if K:
            # every failure's labels at once (the same values as Failure.labels one by one); the
            # candidate is what the ego would execute, chosen on the perceived scene
            fl = failure_labels(lab, failures, stored=True, truth=truth)
            out["robustness"][:] = fl.robustness
            out["reward"][:] = fl.reward
            out["cls"][:] = fl.cls
            out["reward_perceived"][:] = fl.reward_perceived
            out["candidate"][:] = fl.candidate
        t3 = time.perf_counter()
        self.timings["scene"] += t1 - t0
        self.timings["tree"] += t2 - t1
        self.timings["label"] += t3 - t2
        out["_futures_held"] = held  # popped by the caller: not a label array
        return scene, plans, out


def shard_samples(pipe: Pipeline, ds: DictConfig, sh: ShardSpec, stats: GroupStats,
                  progress: Any = None) -> Iterator[dict[str, Any]]:
    finite = isinstance(pipe.source, FiniteSceneSource)
    for i in sh.scenes:
        seed = scene_seed(ds, sh.set, i, finite)
        scene, plans, labels = pipe.group(seed, sh.set.failures_per_scene)
        held = labels.pop("_futures_held")
        stats.add(plans.mask, labels)
        meta = {"set": sh.set.name, "split": sh.split, "scene_index": i, "seed": seed,
                "source": scene.source, "log_id": scene.log_id, "num_failures": sh.set.failures_per_scene,
                "num_plans": int(plans.mask.sum()), "report_model": pipe.report_cfg.describe(),
                "label_futures": pipe.label_futures}
        if pipe.label_futures == "actual":
            meta["futures_held_agents"] = held  # agents whose logged track ends within the horizon
        yield encode_group(f"{sh.set.name}-{i:07d}", scene, plans, labels, meta)
        if progress is not None:
            progress.update(sh.set.failures_per_scene)


def actual_labeller(lab: Labeller, source_scene: Scene, rollout: Rollout) -> tuple[Labeller, int]:
    """The labeller of ``lab``'s (ego-frame) scene and plans whose agents follow what they really
    did (SPEC 7.2): ``rollout`` driven by the ego on the candidate plan of the true scene (one
    rollout per scene, shared by its failures and plans). A track that ends early holds its last
    state; an agent with no state after t0 keeps its predicted future. Returns the labeller and
    the number of agents whose track was held."""
    scene = lab.scene
    traj = lab.plans.traj[lab.labels().candidate]  # [T + 1, 6], ego frame
    T = lab.futures.shape[1]
    ex, ey, eh = (float(v) for v in source_scene.ego[-1, [X, Y, HEADING]])
    c, s = np.cos(eh), np.sin(eh)
    h = traj[:T, PHEADING] + eh
    v = traj[:T, PSPEED]
    ego = np.stack([ex + c * traj[:T, PX] - s * traj[:T, PY], ey + s * traj[:T, PX] + c * traj[:T, PY], h,
                    v * np.cos(h), v * np.sin(h), np.full(T, source_scene.ego[-1, LENGTH]),
                    np.full(T, source_scene.ego[-1, WIDTH])], axis=1)
    states, valid = rollout.drive(ego)  # [A, T, 7] at steps 1..T, the source's frame
    cr, sr = np.cos(-eh), np.sin(-eh)
    rot = np.array([[cr, -sr], [sr, cr]])
    states = transform_states(states, rot, -rot @ np.array([ex, ey]), -eh)  # as Scene.to_ego_frame
    futures = np.array(lab.futures, dtype=np.float64)
    held = 0
    steps = np.arange(T)
    for i in range(scene.num_agents):
        ok = np.flatnonzero(valid[i])
        if len(ok) == 0:
            continue  # nothing known after t0: the prediction stands
        # every step takes the last observed state up to it (before the first: the first), so a
        # gap inside the track and the steps after its end hold the state last seen
        last_seen = np.maximum.accumulate(np.where(valid[i], steps, -1))
        futures[i] = states[i, np.where(last_seen >= 0, last_seen, ok[0])][:, [X, Y, HEADING]]
        held += int(ok[-1] < T - 1)
    return lab.with_futures(futures), held


def build_pipeline(cfg: DictConfig, source: SceneSource | None = None) -> Pipeline:
    from hydra.utils import instantiate

    source = instantiate(cfg.generator) if source is None else source
    labels = cfg.get("labels") or {}
    unknown = sorted(set(labels) - {"futures", "visible_lateral"})
    require(not unknown, f"labels.{unknown[0]}" if unknown else "labels", "unknown key (known: futures, visible_lateral)")
    futures = labels.get("futures", "predicted")  # a config from before label futures: predicted
    require(futures in ("predicted", "actual"), "labels.futures", f"must be predicted or actual, got {futures!r}")
    lateral = labels.get("visible_lateral", 2.0)
    require(isinstance(lateral, (int, float)) and not isinstance(lateral, bool) and math.isfinite(lateral)
            and lateral > 0, "labels.visible_lateral", f"must be a finite number > 0 (m), got {lateral!r}")
    require(futures == "predicted" or isinstance(source, RolloutSource), "labels.futures",
            f"actual futures need a source that can say what its agents did (a synthetic world or real logs); "
            f"{type(source).__name__} cannot")
    return Pipeline(source=source, tree_cfg=TreeConfig.from_conf(cfg.planner.tree),
                    labeller_cfg=LabellerConfig.from_conf(cfg.planner.rules, cfg.planner.predictor),
                    failure_cfg=FailureConfig.from_conf(cfg.failure),
                    report_cfg=ReportConfig.from_conf(cfg.failure.report), label_futures=futures,
                    visible_lateral=float(lateral))


def generate(cfg: DictConfig) -> dict[str, Any]:
    """Write this job's shards under ``cfg.out_dir`` (skipping intact ones, regenerating damaged
    ones), then merge the manifest if every shard of the dataset is complete. Returns a summary.

    The config is validated in full (shard plan, planner, failures) before ``out_dir`` is
    claimed, so a refused config never claims it; the claim itself is atomic (a lock), and each
    shard is written under its own lock, so the same job started twice waits instead of racing."""
    from hydra.utils import instantiate
    from tqdm import tqdm

    from sparq.dataset.manifest import PLAN, write_manifest

    check_dataset_keys(cfg.dataset)
    source = instantiate(cfg.generator)
    cfg, groups = fit_to_source(cfg, source)
    ds = cfg.dataset
    plan = plan_shards(ds, groups)
    shards = job_shards(ds, groups)
    pipe = build_pipeline(cfg, source)
    out_dir = Path(cfg.out_dir)
    with out_dir_lock(out_dir):
        claim_out_dir(out_dir, cfg)
        plan_json = json.dumps({"shards": [str(sh.path(out_dir).relative_to(out_dir)) for sh in plan]}, indent=1)
        plan_path = out_dir / "jobs" / PLAN
        if not plan_path.is_file() or plan_path.read_text() != plan_json:
            atomic_write_text(plan_path, plan_json)
    todo = [sh for sh in shards if not shard_intact(sh.path(out_dir))]
    total = sum(len(sh.scenes) * sh.set.failures_per_scene for sh in todo)
    written = 0
    t0 = time.perf_counter()
    with tqdm(total=total, unit="sample", desc=f"job {int(ds.job)}/{int(ds.num_jobs)}",
              disable=not bool(ds.get("progress", True)), smoothing=0.1) as bar:
        for sh in todo:
            with _locked(out_dir / "jobs" / "locks" / f"{sh.split}-{sh.name}.lock"):
                if shard_intact(sh.path(out_dir), quiet=True):  # another process wrote it meanwhile
                    bar.update(len(sh.scenes) * sh.set.failures_per_scene)
                    continue
                stats = GroupStats()
                ts = time.perf_counter()
                samples = shard_samples(pipe, ds, sh, stats, bar)

                def info(sh=sh, stats=stats, ts=ts) -> dict[str, Any]:
                    return {"shard": sh.name, "split": sh.split, "set": sh.set.name, "scenes": list(sh.scenes),
                            "num_groups": len(sh.scenes), "num_samples": len(sh.scenes) * sh.set.failures_per_scene,
                            "seconds": round(time.perf_counter() - ts, 3), **stats.to_json()}

                write_shard(sh.path(out_dir), samples, info)
                written += 1
    elapsed = time.perf_counter() - t0
    summary = {"job": int(ds.job), "num_jobs": int(ds.num_jobs), "shards": len(shards),
               "written": written, "skipped": len(shards) - written, "samples_written": total,
               "seconds": round(elapsed, 3), "samples_per_s": round(total / elapsed, 2) if elapsed > 0 else None,
               "timings": pipe.timings if written else {}}
    jobs_dir = out_dir / "jobs"
    atomic_write_text(jobs_dir / f"job-{int(ds.job)}-of-{int(ds.num_jobs)}.json", json.dumps(summary, indent=1))
    if all(shard_complete(sh.path(out_dir)) for sh in plan):
        with out_dir_lock(out_dir):
            write_manifest(out_dir, cfg)  # checks every shard against its record
    return summary


def shard_intact(tar_path: Path, quiet: bool = False) -> bool:
    """A complete shard whose tar matches its record (size, sha256); a damaged one is reported
    and counted as not complete, so it is regenerated."""
    if not shard_complete(tar_path):
        return False
    try:
        verify_shard(tar_path)
    except ShardError as e:
        if not quiet:
            log.warning("regenerating a damaged shard: %s", e)
        return False
    return True


class _locked:
    """An exclusive ``flock`` on ``path`` (created if needed), held while the block runs."""

    def __init__(self, path: Path):
        self.path = path

    def __enter__(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        fcntl.flock(self.fd, fcntl.LOCK_EX)

    def __exit__(self, *exc: Any) -> None:
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)


def out_dir_lock(out_dir: Path) -> _locked:
    """The lock that serialises claiming ``out_dir`` and merging its manifest."""
    return _locked(Path(out_dir) / "jobs" / ".lock")


def claim_out_dir(out_dir: Path, cfg: DictConfig) -> None:
    """Record the dataset's config in ``out_dir/jobs/config.yaml``, or check that the dataset
    already there was generated with the same one (``out_dir`` and the job keys aside): resuming
    with another config would mix incompatible shards, so it is refused, naming the keys. Call it
    holding :func:`out_dir_lock` (check and write are then one step for concurrent jobs)."""
    path = out_dir / "jobs" / "config.yaml"
    current = without_job_keys(cfg)
    if path.exists():
        try:
            recorded = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
        except Exception as e:  # unreadable: refuse rather than guess what the shards hold
            raise ConfigError(f"{path}: cannot read the recorded dataset config ({e}); fix or delete it, "
                              "or use a new out_dir") from e
        old = flatten(recorded)
        new = flatten(OmegaConf.to_container(current, resolve=True))
        old.pop("out_dir", None)
        new.pop("out_dir", None)
        old.setdefault("dataset.splits.calib", 0.0)  # recorded before the calib split existed: none
        if not any(k.startswith("failure.report.") for k in old):  # recorded before reports were estimates
            old.update(flatten({"failure": {"report": OmegaConf.to_container(load_conf("failure/report/exact"))}}))
        if "labels.futures" not in old:  # recorded before label futures were a choice: predicted ones,
            old["labels.futures"] = "predicted"  # for which the synthetic world's settings mean nothing
            if "labels.visible_lateral" in new:
                old["labels.visible_lateral"] = new["labels.visible_lateral"]
        diff = describe_differences(old, new)
        if diff:
            raise ConfigError(f"{path}: the dataset in {out_dir} was generated with another config ({diff}); "
                              "use a new out_dir, or delete that one to regenerate it")
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, OmegaConf.to_yaml(current))


__all__ = ["generate", "plan_shards", "job_shards", "split_scenes", "set_specs", "Pipeline", "ConfigError"]
