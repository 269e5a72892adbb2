"""The evaluation's unit of work: one monitored scene (a scene group and one of its failures).

A method sees what a deployed monitor sees: the perceived scene, the monitor's report and the
planner's plans. The truth it is scored against is the label of every plan on the monitored
scene (``cls``); the planner's own view is ``reward_perceived`` (its ranking of the plans and
the candidate it would execute).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sparq.dataset.manifest import MANIFEST, dataset_labeller_config, iter_shard  # noqa: F401 (re-exported)
from sparq.dataset.schema import SceneGroup
from sparq.config import load_conf
from sparq.dataset.shards import ShardError
from sparq.failures import ReportConfig, rule_check_labels
from sparq.planning.labeller import Labeller, LabellerConfig
from sparq.planning.plans import Plans
from sparq.planning.reward import RewardConfig, classify
from sparq.scene.model import Scene


@dataclass(frozen=True)
class EvalSample:
    """One monitored scene: inputs of a method and the labels it is scored against."""

    group: SceneGroup
    k: int                      # failure index within the group
    perceived_scene: Scene      # what the planner saw
    report: np.ndarray          # [10] the monitor report (SPEC 7.1): what every method reads
    failure: np.ndarray         # [8] the true failure (valid 0: nothing was missed): what the labels saw
    plans: Plans                # the planner's plans (traj [N, 51, 6], mask [N])
    cls: np.ndarray             # [N] true class on the monitored scene
    reward: np.ndarray          # [N] true reward on the monitored scene
    reward_perceived: np.ndarray  # [N] reward on the perceived scene (the planner's ranking)
    candidate: int              # the plan the planner would execute
    branch: int                 # Algorithm 1 branch (1 no agents, 2 not nearby, 3 missed agent; 4 false report)

    @property
    def key(self) -> str:
        return f"{self.group.key}/{self.k}"

    @property
    def scene_key(self) -> str:
        return self.group.key

    @property
    def log_id(self) -> str:
        return str(self.group.meta.get("log_id") or self.group.key)


def samples_of(group: SceneGroup, max_failures: int | None = None) -> Iterator[EvalSample]:
    """The monitored scenes (one per failure) of a scene group; ``max_failures``: only the first
    that many (failures are drawn independently, so the first K are a fair subsample)."""
    lab = group.labels
    n = group.num_failures if max_failures is None else min(group.num_failures, int(max_failures))
    for k in range(n):
        yield EvalSample(group=group, k=k, perceived_scene=group.perceived_scene(k),
                         report=np.asarray(lab["report"][k], np.float64),
                         failure=np.asarray(lab["failure"][k], np.float64), plans=group.plans,
                         cls=np.asarray(lab["cls"][k], np.int64), reward=np.asarray(lab["reward"][k]),
                         reward_perceived=np.asarray(lab["reward_perceived"][k]),
                         candidate=int(lab["candidate"][k]), branch=int(lab["branch"][k]))


def read_manifest(data_dir: str | Path) -> dict:
    path = Path(data_dir) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no manifest (is {data_dir} a dataset written by generate.py?)")
    return json.loads(path.read_text())


def read_groups(data_dir: str | Path, split: str, max_groups: int | None = None) -> Iterator[SceneGroup]:
    """The scene groups of ``split``, shard by shard, in manifest order; a shard holding fewer or
    more groups than the manifest lists raises :class:`ShardError` naming it."""
    data_dir = Path(data_dir)
    shards = [s for s in read_manifest(data_dir)["shards"] if s["split"] == split]
    if not shards:
        raise ValueError(f"{data_dir}: the manifest lists no shard of split {split!r}")
    seen = 0
    for info in shards:
        path = data_dir / info["path"]
        n = 0
        for group in iter_shard(path):
            n += 1
            yield group
            seen += 1
            if max_groups is not None and seen >= max_groups:
                return
        if n != int(info["num_groups"]):
            raise ShardError(f"{path}: holds {n} scene groups, the manifest lists {info['num_groups']}")


def dataset_reward_config(data_dir: str | Path) -> RewardConfig:
    """The reward and class thresholds the dataset was labelled with (from its manifest)."""
    cfg = read_manifest(data_dir).get("config") or {}
    rules = (cfg.get("planner") or {}).get("rules")
    if rules is None:
        raise ValueError(f"{Path(data_dir) / MANIFEST}: no planner.rules config recorded")
    return RewardConfig.from_conf(rules)


def dataset_report_config(data_dir: str | Path) -> ReportConfig:
    """The report model the dataset's reports were drawn with (from its manifest); a dataset
    recorded before reports were estimates has exact reports (``failure/report/exact``)."""
    cfg = read_manifest(data_dir).get("config") or {}
    recorded = (cfg.get("failure") or {}).get("report")
    return ReportConfig.from_conf(recorded if recorded is not None else load_conf("failure/report/exact"))


def path_length(plans: Plans) -> np.ndarray:
    """``[N]`` distance (m) each plan drives over its horizon: its progress."""
    xy = np.asarray(plans.traj[..., :2], np.float64)
    return np.linalg.norm(np.diff(xy, axis=1), axis=-1).sum(axis=1)


@dataclass(frozen=True)
class SampleRecord:
    """What the experiments need of a sample once every method has classified it (the scene
    itself is not kept: a test split would not fit in memory)."""

    key: str
    scene_key: str
    log_id: str
    branch: int
    candidate: int
    mask: np.ndarray              # [N] valid plans
    cls: np.ndarray               # [N] true class (monitored scene)
    reward_perceived: np.ndarray  # [N] the planner's ranking (perceived scene)
    progress: np.ndarray          # [N] path length (m)
    cls_perceived: np.ndarray | None = None  # [N] class on the perceived scene (None: not known)
    # [N] class on the perceived scene plus the true failure's agent, every agent predicted: what
    # the missed agent alone changes when the labels follow actual futures (None: not computed)
    cls_agent: np.ndarray | None = None

    @classmethod
    def of(cls, s: EvalSample, reward_config: RewardConfig | None = None,
           agent_labeller: LabellerConfig | None = None) -> SampleRecord:
        """The record of ``s``; with ``reward_config`` (the dataset's) also the perceived class,
        with ``agent_labeller`` also the class the true failure's agent alone gives (predicted)."""
        rp = s.reward_perceived.astype(np.float64)
        perceived = None if reward_config is None else classify(rp, reward_config).astype(np.int8)
        agent = None
        if agent_labeller is not None:
            agent = rule_check_labels(Labeller(s.perceived_scene, s.plans, agent_labeller), s.failure).cls.astype(np.int8)
        return cls(key=s.key, scene_key=s.scene_key, log_id=s.log_id, branch=s.branch, candidate=s.candidate,
                   mask=np.asarray(s.plans.mask, bool), cls=s.cls.astype(np.int8),
                   reward_perceived=rp, progress=path_length(s.plans), cls_perceived=perceived, cls_agent=agent)
