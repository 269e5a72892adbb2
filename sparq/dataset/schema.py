"""The sample schema of SPARQ shards (documented key by key in ``docs/dataset.md``).

One webdataset sample is one *scene group*: a scene (ego frame at t0), its trajectory tree and
the K perception failures injected into it, with the labels of every plan under every failure.
The scene and the tree are stored once for all K failures, which is what keeps the paper-scale
dataset within its disk budget; a training sample (one monitored scene) is the pair
(group, failure index k) and :func:`expand_group` yields those pairs.

Members (no pickle, no ``.pth``; every member decodes with ``WDS_SECURE=1``):

- ``scene.npz``: :meth:`sparq.scene.Scene.to_arrays` of the ground-truth scene, compressed.
- ``plans.npz``: ``traj [N, 51, 6] float32`` and ``mask [N] bool``.
- ``labels.npz``: per failure k (``[K, ...]``): ``branch int8``, ``failure float32 [K, 8]`` (the true
  failure: what the labels see), ``report float32 [K, 10]`` (what the monitor says: what every
  method reads; ``sparq.failures.REPORT_FEATURES``),
  ``failure_agent int16``, ``monitor_xy float32 [K, 2]``, ``robustness float32 [K, N, 7]``,
  ``reward float32 [K, N]``, ``cls int8 [K, N]``, ``reward_perceived float32 [K, N]``,
  ``candidate int16 [K]``.
- ``meta.json``: provenance (set, split, scene index, seed, source, log id, counts) and the
  report model (``report_model``, ``failure.report``).

Schema 1 (before reports were estimates) had no ``report``: such a sample is read with the
exact report of its failure and ``report_model = {"model": "exact"}``.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from sparq.dataset.npz import npz_bytes
from sparq.failures import (
    BRANCH_MISSED_AGENT, BRANCH_NAMES, F_VALID, FAILURE_DIM, R_SIZE_VALID, R_VELOCITY_VALID, REPORT_DIM, as_report,
    perceived_scene,
)
from sparq.planning.labeller import Labeller, LabellerConfig, PlanLabels
from sparq.planning.plans import Plans
from sparq.planning.reward import NUM_CLASSES
from sparq.planning.rules import NUM_RULES
from sparq.scene.model import Scene

SCHEMA_VERSION = 2
EXACT_REPORT_MODEL = {"model": "exact"}  # what a schema-1 sample was made with
MEMBERS = ("scene.npz", "plans.npz", "labels.npz", "meta.json")

# Label arrays: name -> (dtype, shape suffix after [K]); "N" is the plan count.
LABEL_ARRAYS: dict[str, tuple[str, tuple]] = {
    "branch": ("int8", ()),
    "failure": ("float32", (FAILURE_DIM,)),
    "report": ("float32", (REPORT_DIM,)),
    "failure_agent": ("int16", ()),
    "monitor_xy": ("float32", (2,)),
    "robustness": ("float32", ("N", NUM_RULES)),
    "reward": ("float32", ("N",)),
    "cls": ("int8", ("N",)),
    "reward_perceived": ("float32", ("N",)),
    "candidate": ("int16", ()),
}


class SampleError(ValueError):
    """A stored sample does not match the schema; the message names the member and key."""


def _npz_load(data: Any, member: str) -> dict[str, np.ndarray]:
    if isinstance(data, dict):  # already decoded by webdataset's npz decoder
        return data
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any decoding failure is a corrupt member
        raise SampleError(f"{member}: cannot decode ({type(e).__name__}: {e})") from e


@dataclass(frozen=True)
class SceneGroup:
    """A decoded sample: the scene, its plans and the per-failure labels."""

    key: str
    scene: Scene
    plans: Plans
    labels: dict[str, np.ndarray]
    meta: dict

    @property
    def num_failures(self) -> int:
        return int(self.labels["branch"].shape[0])

    @property
    def report_model(self) -> dict:
        """The report model the sample's reports were drawn with (``failure.report``)."""
        return self.meta.get("report_model", EXACT_REPORT_MODEL)

    def planner_labels(self, labeller_config: LabellerConfig | None = None,
                       failures: int | None = None) -> list[PlanLabels]:
        """The planner's labels of the plans on the perceived scene of each of the first
        ``failures`` failures (all by default): what :class:`Labeller` gives on
        :meth:`perceived_scene`, the scene's labels computed once, every missed agent dropped in
        one step (predicted futures: the planner's view)."""
        K = self.num_failures if failures is None else min(self.num_failures, int(failures))
        lab = Labeller(self.scene, self.plans, labeller_config)
        out = [lab.labels()] * K
        branch, agent = self.labels["branch"][:K], self.labels["failure_agent"][:K]
        missed = np.flatnonzero(branch == BRANCH_MISSED_AGENT)
        if len(missed):
            dropped = lab.without_agents(agent[missed].astype(np.int64))
            for j, k in enumerate(missed):
                out[k] = dropped.row(j)
        return out

    def perceived_scene(self, k: int) -> Scene:
        """The scene the planner saw under failure ``k`` (missed agent removed in branch 3)."""
        return perceived_scene(self.scene, int(self.labels["branch"][k]), int(self.labels["failure_agent"][k]))


def encode_group(key: str, scene: Scene, plans: Plans, labels: dict[str, np.ndarray],
                 meta: dict) -> dict[str, Any]:
    """The webdataset sample dict (bytes per member) for one scene group."""
    check_labels(labels, plans.traj.shape[0], where=key, plan_mask=plans.mask, num_agents=scene.num_agents)
    return {
        "__key__": key,
        "scene.npz": npz_bytes(scene.to_arrays()),
        "plans.npz": npz_bytes({"traj": plans.traj.astype(np.float32), "mask": plans.mask}),
        "labels.npz": npz_bytes({k: np.asarray(labels[k], dtype=LABEL_ARRAYS[k][0]) for k in LABEL_ARRAYS}),
        "meta.json": json.dumps({"schema_version": SCHEMA_VERSION, **meta}, sort_keys=True).encode(),
    }


FINITE_LABELS = ("failure", "report", "monitor_xy", "robustness", "reward", "reward_perceived")


def check_labels(labels: dict[str, np.ndarray], num_plans: int, where: str = "",
                 plan_mask: np.ndarray | None = None, num_agents: int | None = None) -> None:
    """Raise :class:`SampleError` (naming ``where`` and the key) unless ``labels`` has every key
    with the right shape and values a training step can use: integer classes in 0..2, known
    branches, finite robustness, rewards and reports, a candidate that is a valid plan and a
    failure agent that exists (``-1`` only where no agent is missed)."""
    missing = [k for k in LABEL_ARRAYS if k not in labels]
    if missing:
        raise SampleError(f"{where} labels.npz: missing keys {missing}")
    K = np.asarray(labels["branch"]).shape[0]
    for k, (_, suffix) in LABEL_ARRAYS.items():
        want = (K, *[num_plans if s == "N" else s for s in suffix])
        got = np.asarray(labels[k]).shape
        if got != want:
            raise SampleError(f"{where} labels.npz: {k} has shape {got}, expected {want}")
    for k in ("branch", "cls", "candidate", "failure_agent"):
        if np.asarray(labels[k]).dtype.kind not in "iu":
            raise SampleError(f"{where} labels.npz: {k} must hold integers, got dtype {np.asarray(labels[k]).dtype}")
    for k in FINITE_LABELS:
        bad = ~np.isfinite(np.asarray(labels[k]))
        if bad.any():
            raise SampleError(f"{where} labels.npz: {k} holds {int(bad.sum())} non-finite values "
                              f"(first at index {tuple(int(i) for i in np.argwhere(bad)[0])})")
    cls = np.asarray(labels["cls"])
    if cls.size and (cls.min() < 0 or cls.max() >= NUM_CLASSES):
        raise SampleError(f"{where} labels.npz: cls must be in 0..{NUM_CLASSES - 1}, got values {sorted(set(np.unique(cls).tolist()) - set(range(NUM_CLASSES)))}")
    branch = np.asarray(labels["branch"])
    unknown = sorted(set(np.unique(branch).tolist()) - set(BRANCH_NAMES))
    if unknown:
        raise SampleError(f"{where} labels.npz: branch must be one of {sorted(BRANCH_NAMES)}, got {unknown}")
    report = np.asarray(labels["report"])
    flags = report[:, [F_VALID, R_VELOCITY_VALID, R_SIZE_VALID]] if report.size else np.zeros((0, 3))
    if not np.isin(flags, (0.0, 1.0)).all():
        raise SampleError(f"{where} labels.npz: report validity flags (valid, velocity_valid, size_valid) must be 0 "
                          f"or 1, got {sorted(set(np.unique(flags).tolist()) - {0.0, 1.0})[:4]}")
    cand = np.asarray(labels["candidate"])
    if cand.size and (cand.min() < 0 or cand.max() >= num_plans):
        raise SampleError(f"{where} labels.npz: candidate must index one of the {num_plans} plans, got {int(cand.max() if cand.max() >= num_plans else cand.min())}")
    if plan_mask is not None and cand.size and not np.asarray(plan_mask)[cand].all():
        raise SampleError(f"{where} labels.npz: candidate {int(cand[~np.asarray(plan_mask)[cand]][0])} is a padding (invalid) plan")
    agent = np.asarray(labels["failure_agent"])
    if num_agents is not None and agent.size:
        if agent.min() < -1 or agent.max() >= num_agents:
            raise SampleError(f"{where} labels.npz: failure_agent must be -1 or index one of the scene's "
                              f"{num_agents} agents, got {int(agent.max() if agent.max() >= num_agents else agent.min())}")
        if (agent[branch == BRANCH_MISSED_AGENT] < 0).any():
            raise SampleError(f"{where} labels.npz: failure_agent is -1 for a missed-agent failure (branch "
                              f"{BRANCH_MISSED_AGENT})")


def decode_group(sample: dict[str, Any]) -> SceneGroup:
    """Decode a raw (bytes) or webdataset-decoded sample into a :class:`SceneGroup`."""
    key = sample.get("__key__", "?")
    where = f"{sample.get('__url__', '')}:{key}".lstrip(":")
    missing = [m for m in MEMBERS if m not in sample]
    if missing:
        raise SampleError(f"{where}: missing members {missing}")
    scene_arrays = _npz_load(sample["scene.npz"], f"{where} scene.npz")
    try:
        scene = Scene.from_arrays(scene_arrays)
    except ValueError as e:
        raise SampleError(f"{where} scene.npz: {e}") from e
    p = _npz_load(sample["plans.npz"], f"{where} plans.npz")
    if "traj" not in p or "mask" not in p:
        raise SampleError(f"{where} plans.npz: expected keys traj and mask, got {sorted(p)}")
    plans = Plans(traj=p["traj"], mask=p["mask"].astype(bool))
    labels = _npz_load(sample["labels.npz"], f"{where} labels.npz")
    meta = sample["meta.json"]
    if isinstance(meta, (bytes, bytearray)):
        try:
            meta = json.loads(meta)
        except json.JSONDecodeError as e:
            raise SampleError(f"{where} meta.json: {e}") from e
    if meta.get("schema_version") == 1 and "report" not in labels and "failure" in labels:
        labels = {**labels, "report": np.stack([as_report(f) for f in np.asarray(labels["failure"])]).astype(np.float32)
                  if len(labels["failure"]) else np.zeros((0, REPORT_DIM), np.float32)}
        meta = {**meta, "report_model": EXACT_REPORT_MODEL}
    check_labels(labels, plans.traj.shape[0], where=where, plan_mask=plans.mask, num_agents=scene.num_agents)
    return SceneGroup(key=key, scene=scene, plans=plans, labels=labels, meta=meta)
