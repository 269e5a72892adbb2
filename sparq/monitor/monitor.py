"""The runtime monitor: score every plan of a scene under a monitor report, repair the candidate.

    monitor = SparqMonitor.load("bundle_dir")          # or a Lightning .ckpt; backend by config
    scores = monitor.score(scene, report, plans)         # PlanScores: probs [N, 3], classes [N]
    fix = monitor.repair(scene, report, plans, candidate)  # Repair: index, cls, reason

Inputs go through :func:`sparq.models.features.build_features`, the function the training data
went through, and :func:`sparq.models.features.collate` (agent and polyline padding cut to the
elements present). ``report`` is the monitor's 8-vector (x, y, heading, speed, length, width,
type, valid; SPEC 7) in the scene's frame, or ``None``; valid = 0 also means "no report". A
report outside the physical bounds of ``conf/monitor/default.yaml`` (``report``), a candidate
that is not an integer index of a valid plan, or plans with another number of steps than the
model was trained on are refused, naming the field and the bound.
Scenes with more agents or polylines than the model takes keep the nearest ones, exactly as in
training (``features.max_agents`` agents within ``agent_radius`` of the ego by last observed
position, ``max_polylines`` road-polyline chunks within ``map_radius`` by nearest point).

Only valid plans (``plans.mask``) are sent to the network (a plan's output does not depend on
the other plans); padded plans get class Critical and probabilities (0, 0, 1), as in the labels.
A stream of scenes on one map reuses what depends on the map alone (the lane index of the
route projection, the non-finite check of the map) and, for plans and scenes of the same
content, the road and plan features (:class:`sparq.models.features.FeatureCache`, keyed by
content: buffers edited in place between calls are scored afresh).

A bundle is checked at load (``verify_bundle``): ``monitor.json``'s digest and file hashes, and
that both the eager network it describes and the backend that will run reproduce the outputs
recorded at export (:func:`sparq.monitor.bundle.check_reference`).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sparq.config import ConfigError, load_conf
from sparq.failures import F_LENGTH, F_SPEED, F_TYPE, F_VALID, F_WIDTH, F_X, F_Y
from sparq.failures import FAILURE_DIM, R_SIZE_VALID, R_VELOCITY_VALID, REPORT_DIM, REPORT_FEATURES, as_report
from sparq.models.features import FeatureCache, FeatureConfig, build_features, collate
from sparq.models.heads import CRITICAL, SAFE, build_head
from sparq.monitor.backends import BACKENDS, OnnxBackend, Pt2Backend, TorchBackend
from sparq.monitor.bundle import (
    ONNX_FILE, BundleError, bundle_model, check_reference, model_from_checkpoint, read_bundle_info,
)
from sparq.monitor.net import NET_INPUTS
from sparq.monitor.repair import Repair, choose_repair
from sparq.planning.labeller import Labeller, LabellerConfig
from sparq.planning.plans import Plans
from sparq.scene.model import AGENT_TYPES, X, Y, Scene

REPORT_FIELDS = REPORT_FEATURES


@dataclass(frozen=True, eq=False)
class PlanScores:
    """The monitor's verdict on ``N`` plans.

    ``probs [N, 3]`` class probabilities (Safe, Risky, Critical), ``classes [N]`` (0 Safe,
    1 Risky, 2 Critical), ``mask [N]`` the valid plans; ``reward [N]`` the predicted reward R
    (regression head only, else None).
    """

    probs: np.ndarray
    classes: np.ndarray
    mask: np.ndarray
    reward: np.ndarray | None = None

    @property
    def p_critical(self) -> np.ndarray:
        return self.probs[:, CRITICAL]

    def __len__(self) -> int:
        return len(self.classes)


#: the keys of conf/monitor/default.yaml (anything else there, or given to load, is refused)
MONITOR_KEYS = ("backend", "threads", "onnx_graph_optimization", "verify_bundle", "scene_dt", "report")


@dataclass(frozen=True)
class ReportBounds:
    """Physical bounds of a monitor report (``conf/monitor/default.yaml``, ``report``)."""

    max_distance: float  # m from the ego at t0
    max_speed: float  # m/s
    min_size: float  # m
    max_size: float  # m

    @classmethod
    def from_conf(cls, cfg: Mapping[str, Any] | None = None) -> ReportBounds:
        cfg = dict(monitor_config()["report"] if cfg is None else cfg)
        names = [f for f in cls.__dataclass_fields__]
        unknown = sorted(set(cfg) - set(names))
        if unknown:
            raise ConfigError(f"monitor.report.{unknown[0]}: unknown key (known: {', '.join(names)})")
        missing = [k for k in names if k not in cfg]
        if missing:
            raise ConfigError(f"monitor.report.{missing[0]}: missing")
        vals = {}
        for k in names:
            v = cfg[k]
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (math.isfinite(v) and v > 0):
                raise ConfigError(f"monitor.report.{k}: must be a finite number > 0, got {v!r}")
            vals[k] = float(v)
        if vals["min_size"] >= vals["max_size"]:
            raise ConfigError(f"monitor.report.min_size: must be below max_size ({vals['max_size']}), "
                              f"got {vals['min_size']}")
        return cls(**vals)


def monitor_config(**overrides: Any) -> dict[str, Any]:
    """``conf/monitor/default.yaml`` with ``overrides`` applied (keys checked)."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(load_conf("monitor/default"), resolve=True)
    for k in [*cfg, *overrides]:
        if k not in MONITOR_KEYS:
            raise ConfigError(f"monitor.{k}: unknown key (known: {', '.join(MONITOR_KEYS)})")
    cfg.update({k: v for k, v in overrides.items() if v is not None})
    return cfg


def check_report(report: Any, scene: Scene, bounds: ReportBounds) -> np.ndarray | None:
    """The report as ``REPORT_DIM`` floats (``REPORT_FEATURES``; a bare ``FAILURE_DIM`` vector is
    a full report, every field group valid), or None for "no report" (None or valid = 0).
    Refuses, naming the field and the bound, anything a monitor cannot mean: not 8 or 10 real
    numbers, NaN/inf, a validity flag not exactly 0 or 1, an unknown type, a position beyond
    ``max_distance`` from the ego at t0, a speed outside [0, max_speed], a length or width
    outside [min_size, max_size] (speed and size only where their group is valid)."""
    if report is None:
        return None
    sizes = f"{REPORT_DIM} numbers {REPORT_FIELDS} (or {FAILURE_DIM}: a full report, without the two group flags)"
    try:
        a = np.asarray(report)
    except (ValueError, TypeError) as e:
        raise ValueError(f"report: expected {sizes}, got {report!r} ({e})") from e
    if a.dtype.kind not in "iuf":
        raise ValueError(f"report: expected {sizes} as real numbers, got values of dtype {a.dtype} "
                         f"({'complex' if a.dtype.kind == 'c' else 'not numeric'})")
    r = a.astype(np.float64).reshape(-1)
    if r.shape not in ((FAILURE_DIM,), (REPORT_DIM,)):
        raise ValueError(f"report: expected {sizes}, got shape {np.shape(report)}")
    r = as_report(r)
    bad = ~np.isfinite(r)
    if bad.any():
        raise ValueError(f"report: non-finite value in field(s) {[REPORT_FIELDS[i] for i in np.flatnonzero(bad)]}")
    for i in (F_VALID, R_VELOCITY_VALID, R_SIZE_VALID):
        if r[i] not in (0.0, 1.0):
            what = " (no report) or 1" if i == F_VALID else " (unknown) or 1"
            raise ValueError(f"report.{REPORT_FIELDS[i]}: must be exactly 0{what}, got {r[i]:g}")
    if r[F_VALID] == 0.0:
        return None
    t = r[F_TYPE]
    if not (float(t).is_integer() and 0 <= t < len(AGENT_TYPES)):
        raise ValueError(f"report.type: must be an integer agent type in 0..{len(AGENT_TYPES) - 1} "
                         f"{AGENT_TYPES}, got {t:g}")
    ego = scene.ego[-1]
    dist = math.hypot(r[F_X] - ego[X], r[F_Y] - ego[Y])
    if dist > bounds.max_distance:
        raise ValueError(f"report.x/y: ({r[F_X]:g}, {r[F_Y]:g}) is {dist:.4g} m from the ego at t0, beyond "
                         f"monitor.report.max_distance = {bounds.max_distance:g} m")
    if r[R_VELOCITY_VALID] == 1.0 and not 0.0 <= r[F_SPEED] <= bounds.max_speed:
        raise ValueError(f"report.speed: must be in [0, {bounds.max_speed:g}] m/s (monitor.report.max_speed), "
                         f"got {r[F_SPEED]:g}")
    if r[R_SIZE_VALID] == 1.0:
        for i, name in ((F_LENGTH, "length"), (F_WIDTH, "width")):
            if not bounds.min_size <= r[i] <= bounds.max_size:
                raise ValueError(f"report.{name}: must be in [{bounds.min_size:g}, {bounds.max_size:g}] m "
                                 f"(monitor.report.min_size / max_size), got {r[i]:g}")
    return r


def _check_candidate(candidate: Any, mask: np.ndarray) -> int:
    """``candidate`` as the index of a valid plan; a bool, float, string or out-of-range index is refused."""
    if isinstance(candidate, (bool, np.bool_)) or not isinstance(candidate, (numbers.Integral, np.integer)):
        raise TypeError(f"candidate: must be an integer plan index, got {candidate!r} ({type(candidate).__name__})")
    c = int(candidate)
    if not 0 <= c < len(mask):
        raise ValueError(f"candidate: {c} is not a plan index (0..{len(mask) - 1})")
    if not mask[c]:
        raise ValueError(f"candidate: plan {c} is padding (plans.mask[{c}] is False)")
    return c


def _as_plans(plans: Plans | np.ndarray) -> Plans:
    if isinstance(plans, Plans):
        if not np.isfinite(plans.traj).all():  # the arrays may have been edited since construction
            bad = np.flatnonzero(~np.isfinite(plans.traj).all(axis=(1, 2)))
            raise ValueError(f"plans.traj: non-finite values (NaN or inf) in plan(s) {bad[:8].tolist()}")
        return plans
    traj = np.asarray(plans, dtype=np.float64)
    return Plans(traj=traj, mask=np.ones(traj.shape[0], bool))  # (Plans refuses non-finite rows)


class SparqMonitor:
    """Scores plans with a trained SPARQ network through one backend (see the module docstring)."""

    def __init__(self, model: torch.nn.Module, head: torch.nn.Module, features: FeatureConfig, backend: Any,
                 scene_dt: float, info: Mapping[str, Any] | None = None,
                 report_bounds: ReportBounds | None = None):
        self.model, self.head, self.features, self.backend = model, head, features, backend
        self.scene_dt = float(scene_dt)
        self.info = dict(info or {})
        self.report_bounds = report_bounds or ReportBounds.from_conf()
        self._cache = FeatureCache()
        # the planner the training data was labelled with (bundle), else the shipped rules
        planner = (self.info.get("base_score") or {}).get("planner")
        self.labeller_config = (LabellerConfig.from_conf(planner["rules"], planner.get("predictor"))
                                if planner else None)

    # ---- loading --------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path, backend: str | None = None, threads: int | None = None,
             **config: Any) -> SparqMonitor:
        """A monitor from a bundle directory (:func:`sparq.monitor.export.export_bundle`) or a
        Lightning ``.ckpt``. ``backend`` (eager, compile, pt2, onnx), ``threads`` and the other
        keys of ``conf/monitor/default.yaml`` default to that file; a checkpoint has the eager
        and compile backends only."""
        cfg = monitor_config(backend=backend, threads=threads, **config)
        name, threads = str(cfg["backend"]), int(cfg["threads"])
        if name not in BACKENDS:
            raise ValueError(f"monitor.backend: must be one of {BACKENDS}, got {name!r}")
        bounds = ReportBounds.from_conf(cfg["report"])
        verify = bool(cfg["verify_bundle"])
        path = Path(path)
        if path.is_dir():
            info = read_bundle_info(path, verify=verify)
            model, features, program = bundle_model(path, info)
            scene_dt = float(info["scene"]["dt"])
            hp = info["hparams"]
        elif path.is_file():
            if name in ("pt2", "onnx"):
                raise BundleError(f"{path}: the {name} backend needs an exported bundle "
                                  f"(python export.py ckpt_path={path} out_dir=...)")
            model, features, hp = model_from_checkpoint(path)
            info, program, scene_dt = {"checkpoint": str(path), "hparams": hp}, None, float(cfg["scene_dt"])
        else:
            raise BundleError(f"{path}: neither a bundle directory nor a checkpoint file")
        if name == "eager":
            runner: Any = TorchBackend(model, threads)
        elif name == "compile":
            runner = TorchBackend.compiled(model, threads)
        elif name == "pt2":
            runner = Pt2Backend(program, threads)
        else:
            runner = OnnxBackend(path / ONNX_FILE, threads, str(cfg["onnx_graph_optimization"]))
        if path.is_dir() and verify:
            tol = float(info.get("parity", {}).get("tolerance", 1e-4))
            check_reference(path, runner if name == "eager" else TorchBackend(model, threads),
                            "the network of monitor.json with the weights of model.pt2", tol)
            if name in ("pt2", "onnx"):  # (compile runs the eager network checked above)
                check_reference(path, runner, f"the {name} backend ({'model.pt2' if name == 'pt2' else ONNX_FILE})", tol)
        return cls(model, build_head(hp["head"]), features, runner, scene_dt, info, bounds)

    # ---- inputs ---------------------------------------------------------------------------
    def check_scene(self, scene: Scene) -> None:
        """Refuse a scene the model was not trained for (history, time step) or holding NaN/inf."""
        if not isinstance(scene, Scene):
            raise TypeError(f"scene: expected a sparq Scene, got {type(scene).__name__}")
        if scene.history != self.features.history:
            raise ValueError(f"scene.ego: {scene.history} history steps, but the model was trained on "
                             f"{self.features.history} (features.history); resample the scene's history")
        if abs(scene.dt - self.scene_dt) > 1e-9:
            raise ValueError(f"scene.dt: {scene.dt} s, but the model was trained on scenes with dt = {self.scene_dt} s")
        if not np.isfinite(scene.ego).all():
            raise ValueError("scene.ego: non-finite values (NaN or inf)")
        if scene.num_agents and not np.isfinite(scene.agents[scene.agents_valid]).all():
            rows = np.flatnonzero((~np.isfinite(scene.agents).all(axis=2) & scene.agents_valid).any(axis=1))
            raise ValueError(f"scene.agents: non-finite values (NaN or inf) in agent(s) {rows[:8].tolist()}")
        m = scene.map
        mc = self._cache.map(m, self.features)  # keyed by the map's content: an edited map is checked again
        if not mc.finite_checked:
            for name in m.array_names():
                a = getattr(m, name)
                if np.issubdtype(a.dtype, np.floating) and not np.isfinite(a).all():
                    raise ValueError(f"scene.map.{name}: non-finite values (NaN or inf)")
            mc.finite_checked = True

    def check_report(self, scene: Scene, report: Any) -> np.ndarray | None:
        """The report checked against ``self.report_bounds`` (:func:`check_report`)."""
        return check_report(report, scene, self.report_bounds)

    def _plans(self, plans: Plans | np.ndarray) -> Plans:
        """``plans`` checked: finite, and as many steps as the model was trained on."""
        plans = _as_plans(plans)
        steps, want = plans.traj.shape[1], self.features.plan_horizon + 1
        if steps != want:
            raise ValueError(f"plans.traj: {steps} steps per plan, but the model takes {want} (t0 + "
                             f"features.plan_horizon = {self.features.plan_horizon} steps of {self.scene_dt} s); "
                             "plans of another horizon would be cut or padded silently")
        return plans

    @property
    def takes_planner_labels(self) -> bool:
        """Whether the network reads the planner's score of each plan (``features.base_score: rules``)."""
        return self.features.base_score == "rules"

    def planner_labels(self, scene: Scene, plans: Plans | np.ndarray) -> Any:
        """The planner's labels of the plans on the perceived scene (:class:`Labeller` with the
        rules the bundle's training data was labelled with, else the shipped ones): what a
        ``base_score: rules`` network reads when the caller has none."""
        return Labeller(scene, self._plans(plans), self.labeller_config).labels()

    def inputs(self, scene: Scene, report: Any, plans: Plans | np.ndarray,
               planner_labels: Any = None) -> tuple[tuple[np.ndarray, ...], Plans]:
        """The network inputs (:data:`NET_INPUTS` order, batch of 1, valid plans only) and the plans."""
        self.check_scene(scene)
        report = self.check_report(scene, report)
        plans = self._plans(plans)
        if self.takes_planner_labels and planner_labels is None:
            planner_labels = self.planner_labels(scene, plans)
        x = build_features(scene, report, plans, self.features, self._cache, planner_labels=planner_labels)
        if not x["plans_mask"].all():
            x = {**x, "plans": x["plans"][x["plans_mask"]], "plans_mask": x["plans_mask"][x["plans_mask"]]}
        batch = collate([x], trim=True)
        return tuple(np.ascontiguousarray(batch[k].numpy()) for k in NET_INPUTS), plans

    # ---- scoring and repair -----------------------------------------------------------------
    def score(self, scene: Scene, report: Any, plans: Plans | np.ndarray, planner_labels: Any = None) -> PlanScores:
        """Class probabilities and classes of every plan (see :class:`PlanScores`).
        ``planner_labels``: the planner's labels of ``plans`` on ``scene`` (robustness, reward,
        cls: ``Labeller(scene, plans).labels()``), read by a network that takes the planner's
        score; computed here when not given (about 3 ms)."""
        plans = self._plans(plans)
        N, mask = plans.traj.shape[0], np.asarray(plans.mask, bool)
        probs = np.zeros((N, 3), np.float32)
        probs[:, CRITICAL] = 1.0
        classes = np.full(N, CRITICAL, np.int64)
        reward = np.full(N, np.nan, np.float32) if hasattr(self.head, "reward") else None
        if not mask.any():
            self.check_scene(scene)
            self.check_report(scene, report)
            return PlanScores(probs, classes, mask, reward)
        x, plans = self.inputs(scene, report, plans, planner_labels)
        p, out = self.backend(x)
        out_t = torch.from_numpy(out)
        probs[mask] = p[0]
        classes[mask] = self.head.classes(out_t)[0].numpy()
        if reward is not None:
            reward[mask] = self.head.reward(out_t)[0].numpy()
        return PlanScores(probs, classes, mask, reward)

    def planner_reward(self, scene: Scene, plans: Plans | np.ndarray) -> np.ndarray:
        """The planner's ranking of the plans on the perceived scene: its reward (rule hierarchy,
        :class:`sparq.planning.Labeller`); padded plans get the lowest."""
        plans = self._plans(plans)
        return Labeller(scene, plans, self.labeller_config).labels().reward

    def repair(self, scene: Scene, report: Any, plans: Plans | np.ndarray, candidate: int,
               planner_reward: np.ndarray | None = None, scores: PlanScores | None = None,
               planner_labels: Any = None) -> Repair:
        """The plan to execute (:func:`sparq.monitor.repair.choose_repair`). ``planner_reward``:
        the planner's scores of the plans on the perceived scene, when the caller has them
        (from ``planner_labels``, or computed with :meth:`planner_reward` otherwise); ``scores``:
        from :meth:`score`."""
        plans = self._plans(plans)
        cand = _check_candidate(candidate, np.asarray(plans.mask, bool))
        if planner_labels is None and self.takes_planner_labels and (scores is None or planner_reward is None):
            planner_labels = self.planner_labels(scene, plans)  # once, for the scores and the ranking
        if planner_reward is None and planner_labels is not None:
            planner_reward = np.asarray(planner_labels.reward)
        scores = self.score(scene, report, plans, planner_labels) if scores is None else scores
        if len(scores) != len(plans.mask):
            raise ValueError(f"scores: {len(scores)} plans scored, but {len(plans.mask)} plans given")
        if planner_reward is None:
            keep = scores.classes[cand] == SAFE
            # the candidate stays when predicted Safe: no ranking needed then
            planner_reward = np.zeros(len(scores)) if keep else self.planner_reward(scene, plans)
        return choose_repair(scores.classes, scores.p_critical, planner_reward, cand, scores.mask)
