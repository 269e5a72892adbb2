"""Small SPARQ shard sets for the model, DataModule and training tests.

Scene groups are built from hand-made straight-road scenes with a fan of simple plans and
synthetic labels that follow the geometry: a plan whose footprint comes within
``critical_gap`` of the reported agent (moving at constant velocity) is Critical, within
``risky_gap`` Risky, otherwise Safe. They are written with the project's own shard writer and
manifest, so the DataModule reads them exactly as it reads generated data.
"""

from __future__ import annotations

import json
from pathlib import Path

import lightning as L
import numpy as np

from sparq.dataset.schema import encode_group
from sparq.dataset.shards import write_shard
from sparq.failures import BRANCH_MISSED_AGENT, BRANCH_NO_AGENTS, BRANCH_NOT_NEARBY, as_report
from sparq.planning.plans import Plans
from sparq.scene.model import VEHICLE
from sparq.scenes.handmade import make_scene, straight_road

HORIZON, DT = 50, 0.1


def fan_of_plans(speed: float, num_plans: int = 48, num_valid: int | None = None) -> Plans:
    """Plans with constant acceleration and a smooth lateral shift (x, y, heading, speed, a, kappa)."""
    n_acc = 8
    acc = np.linspace(-4.0, 2.0, n_acc)
    lat = np.linspace(-3.5, 3.5, int(np.ceil(num_plans / n_acc)))
    a, d = (g.ravel()[:num_plans] for g in np.meshgrid(acc, lat, indexing="ij"))
    t = np.arange(HORIZON + 1) * DT
    v = np.maximum(speed + a[:, None] * t, 0.0)
    x = np.concatenate([np.zeros((num_plans, 1)), np.cumsum(v[:, 1:] * DT, axis=1)], axis=1)
    s = t / t[-1]
    y = d[:, None] * (3 * s**2 - 2 * s**3)
    heading = np.arctan2(np.gradient(y, axis=1), np.maximum(np.gradient(x, axis=1), 1e-3))
    traj = np.stack([x, y, heading, v, np.broadcast_to(a[:, None], v.shape), np.zeros_like(v)], axis=-1)
    mask = np.ones(num_plans, bool)
    if num_valid is not None:
        mask[num_valid:] = False
        traj[~mask] = traj[~mask][:, :1]  # padded rows hold the ego state
    return Plans(traj=traj.astype(np.float32), mask=mask)


def plan_classes(plans: Plans, failure: np.ndarray, critical_gap: float = 2.5,
                 risky_gap: float = 6.0) -> tuple[np.ndarray, np.ndarray]:
    """(cls [N] int8, reward [N]) of every plan against a constant-velocity reported agent."""
    t = np.arange(HORIZON + 1) * DT
    fx = failure[0] + failure[3] * np.cos(failure[2]) * t
    fy = failure[1] + failure[3] * np.sin(failure[2]) * t
    gap = np.hypot(plans.traj[..., 0] - fx, plans.traj[..., 1] - fy).min(axis=1)
    if failure[7] < 0.5:
        gap = np.full(len(gap), np.inf)
    cls = np.where(gap < critical_gap, 2, np.where(gap < risky_gap, 1, 0)).astype(np.int8)
    reward = np.array([240.0, 200.0, 100.0], np.float32)[cls] + np.tanh(gap.clip(0, 20)).astype(np.float32)
    return cls, reward


def make_group(rng: np.random.Generator, index: int, failures: int, num_plans: int = 48,
               split: str = "train") -> dict:
    """One encoded scene group (the webdataset sample dict)."""
    m = straight_road(2, breaks=(60.0,))
    speed = float(rng.uniform(4, 12))
    agents = []
    for _ in range(int(rng.integers(0, 5))):
        lane = int(rng.integers(0, 2))
        agents.append(((float(rng.uniform(5, 50)), 3.5 * lane, 0.0, float(rng.uniform(0, 10))), VEHICLE))
    red = [0, 1] if rng.random() < 0.3 else []
    scene = make_scene(m, (0.0, 0.0, 0.0, speed), agents=agents, red_lanes=red)
    plans = fan_of_plans(speed, num_plans, num_valid=num_plans - int(rng.integers(0, 4)))
    K = failures
    lab = {k: [] for k in ("branch", "failure", "report", "failure_agent", "monitor_xy", "robustness", "reward",
                           "cls", "reward_perceived", "candidate")}
    for _ in range(K):
        if scene.num_agents == 0:
            branch, j = BRANCH_NO_AGENTS, -1
            s = np.array([rng.uniform(5, 40), 3.5 * rng.integers(0, 2), 0.0, rng.uniform(0, 8), 4.6, 1.9])
        else:
            j = int(rng.integers(0, scene.num_agents))
            branch = BRANCH_MISSED_AGENT if rng.random() < 0.7 else BRANCH_NOT_NEARBY
            a = scene.agents[j, -1]
            s = np.array([a[0], a[1], a[2], np.hypot(a[3], a[4]), a[5], a[6]])
        failure = np.array([*s, float(VEHICLE), 1.0], np.float32)
        cls, reward = plan_classes(plans, failure)
        cls[~plans.mask] = 0
        valid = np.flatnonzero(plans.mask)
        lab["branch"].append(branch)
        lab["failure"].append(failure)
        lab["report"].append(as_report(failure).astype(np.float32))  # exact reports
        lab["failure_agent"].append(j)
        lab["monitor_xy"].append(failure[:2])
        lab["robustness"].append(np.zeros((num_plans, 7), np.float32))
        lab["reward"].append(reward)
        lab["cls"].append(cls)
        lab["reward_perceived"].append(reward)
        lab["candidate"].append(int(rng.choice(valid)))
    labels = {k: np.asarray(v) for k, v in lab.items()}
    meta = {"scene_index": index, "set": "toy", "source": "handmade", "split": split,
            "report_model": {"model": "exact"}}
    return encode_group(f"toy-{index:06d}", scene, plans, labels, meta)


def write_dataset(out_dir: Path, groups: dict[str, int] | None = None, groups_per_shard: int = 4,
                  failures: int = 3, num_plans: int = 48, seed: int = 0) -> Path:
    """Shards under ``out_dir/{split}/`` and a ``manifest.json`` that lists them."""
    groups = groups or {"train": 8, "val": 4, "test": 4}
    out_dir = Path(out_dir)
    rng = np.random.default_rng(seed)
    shards, index = [], 0
    for split, n in groups.items():
        for s in range(int(np.ceil(n / groups_per_shard))):
            count = min(groups_per_shard, n - s * groups_per_shard)
            samples = [make_group(rng, index + i, failures, num_plans, split) for i in range(count)]
            index += count
            path = out_dir / split / f"toy-{s:06d}.tar"
            rec = write_shard(path, samples, lambda c=count: {"num_groups": c, "num_samples": c * failures,
                                                              "split": split})
            shards.append({"path": str(path.relative_to(out_dir)), "set": "toy",
                           **{k: rec[k] for k in ("split", "num_groups", "num_samples", "bytes", "sha256")}})
    splits = {sp: {"groups": sum(s["num_groups"] for s in shards if s["split"] == sp),
                   "samples": sum(s["num_samples"] for s in shards if s["split"] == sp)} for sp in groups}
    (out_dir / "manifest.json").write_text(json.dumps({"shards": shards, "splits": splits}, indent=1))
    return out_dir



class RecordPredictions(L.Callback):
    """Test callback (``+callbacks.record._target_=model_data.RecordPredictions``): the classes
    that the module predicts for every valid plan of the last validation epoch and of the test
    batches, with the true classes, so that a test can recompute the logged metrics itself."""

    last: RecordPredictions | None = None

    def __init__(self) -> None:
        self.seen: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {"val": [], "test": []}
        self.probs: dict[str, list[np.ndarray]] = {"val": [], "test": []}
        self.scenes: dict[str, list[np.ndarray]] = {"val": [], "test": []}  # the scene of each valid plan
        RecordPredictions.last = self

    def _record(self, stage: str, trainer: L.Trainer, pl_module: L.LightningModule, batch: dict) -> None:
        if trainer.sanity_checking:
            return
        cls, probs = pl_module.predict_plans(batch)
        mask = batch["plans_mask"]
        self.seen[stage].append((cls[mask].cpu().numpy(), batch["cls"][mask].cpu().numpy()))
        self.probs[stage].append(probs[mask].cpu().numpy())
        scene = np.array([k.rsplit("/", 1)[0] for k in batch["key"]], dtype=object)
        self.scenes[stage].append(np.broadcast_to(scene[:, None], mask.shape)[mask.cpu().numpy()])

    def on_validation_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.sanity_checking:
            self.seen["val"], self.probs["val"], self.scenes["val"] = [], [], []

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        self._record("val", trainer, pl_module, batch)

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        self._record("test", trainer, pl_module, batch)

    def classes(self, stage: str) -> tuple[np.ndarray, np.ndarray]:
        """(predicted, true) classes of the stage's valid plans."""
        return (np.concatenate([p for p, _ in self.seen[stage]]),
                np.concatenate([t for _, t in self.seen[stage]]))
