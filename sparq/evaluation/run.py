"""``evaluate(cfg)``: the paper's experiments on one dataset split for one SPARQ checkpoint.

Every plan of every sample of the split is classified by every method (SPARQ, the baselines,
"ignore the monitor", "always Critical"); then Table I (all plans and candidate plans), the
general safety filter, plan repair, the conformal Critical threshold (calibrated on another
split) and the figures are computed and written to the run directory. See docs/evaluation.md.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from sparq.config import ConfigError, read_config, require, require_int
from sparq.evaluation import figures
from sparq.evaluation.conformal import MODES, calibrate, reliability
from sparq.evaluation.methods import (AlwaysCritical, BaselineMethod, IgnoreMonitor, Method, MethodOutput, ScorerByLog,
                                     MonteCarloRuleCheck, RuleCheck, SparqMethod)
from sparq.models.intervals import (classification_report, confusion, estimates_to_dict, ratio_estimate,
                                    scores_from_confusion)
from sparq.evaluation.plan_repair import choose_repair, repair_report
from sparq.evaluation.safety_filter import safety_filter_report
from sparq.evaluation.samples import (EvalSample, SampleRecord, dataset_labeller_config, dataset_report_config,
                                      dataset_reward_config, read_groups, read_manifest, samples_of)
from sparq.failures import MonteCarloConfig
from sparq.evaluation.tables import table1_text, write_tables
from sparq.planning.reward import CRITICAL, SAFE, RewardConfig, classify
from sparq.planning.labeller import LabellerConfig

log = logging.getLogger(__name__)
CLUSTERS = ("scene", "log")


SCORERS = ("checkpoint", "monitor")
OVERRIDE_KEY = "data.allow_calibration_on_evaluated_split"
SELECTION_OVERRIDE_KEY = "data.allow_calibration_on_selection_split"


def _whole(cfg: DictConfig, key: str, minimum: int, null_means: str | None = None) -> int | None:
    """The whole number at ``key`` (``>= minimum``; null allowed when ``null_means`` says what it
    means), refused naming the key, the value and the bound."""
    value = OmegaConf.select(cfg, key)
    bound = f"a whole number >= {minimum}" + (f" or null ({null_means})" if null_means else "")
    try:
        return require_int(value, key, minimum, allow_none=null_means is not None)
    except ConfigError:
        raise ConfigError(f"must be {bound}, got {value!r}", key=key) from None


def _open_unit(cfg: DictConfig, key: str) -> float:
    """The number at ``key``, strictly between 0 and 1 (a confidence level, a miss rate)."""
    value = OmegaConf.select(cfg, key)
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and 0.0 < float(value) < 1.0
    require(ok, key, f"must be a number in the open interval (0, 1), got {value!r}")
    return float(value)


def validate_config(cfg: DictConfig) -> dict[str, bool]:
    """Refuse every bad evaluation setting before a model or a scene is loaded, each with a
    :class:`ConfigError` naming the key, the value and the allowed range; the splits must be
    splits of the dataset's manifest, and the calibration split must hold scenes. Calibrating the
    conformal threshold on the evaluated split or on the split that chose the checkpoint
    (``data.selection_split``) is refused unless its override is set; returns
    ``{"on_evaluated_split": ..., "on_selection_split": ...}`` (what was overridden, logged)."""
    require(cfg.metrics.cluster in CLUSTERS, "metrics.cluster", f"must be one of {CLUSTERS}, got {cfg.metrics.cluster!r}")
    _whole(cfg, "data.max_scenes", 1, "every scene group")
    _whole(cfg, "data.max_calibration_scenes", 1, "every scene group")
    _whole(cfg, "data.failures_per_scene", 1, "every failure")
    _whole(cfg, "metrics.replicates", 1)
    _whole(cfg, "metrics.auroc_replicates", 1)
    _whole(cfg, "metrics.seed", 0)
    _open_unit(cfg, "metrics.confidence")
    _whole(cfg, "runtime.threads", 1)
    _whole(cfg, "runtime.warmup", 0)
    _open_unit(cfg, "conformal.alpha")
    require(cfg.conformal.mode in MODES, "conformal.mode", f"must be one of {MODES}, got {cfg.conformal.mode!r}")
    _whole(cfg, "calibration.bins", 1)
    _whole(cfg, "conformal.draws", 1)
    allow = cfg.data.allow_calibration_on_evaluated_split
    require(isinstance(allow, bool), OVERRIDE_KEY, f"must be true or false, got {allow!r}")
    allow_sel = cfg.data.get("allow_calibration_on_selection_split", False)
    require(isinstance(allow_sel, bool), SELECTION_OVERRIDE_KEY, f"must be true or false, got {allow_sel!r}")
    splits = read_manifest(str(cfg.data.dir)).get("splits") or {}
    split, calib, selection = cfg.data.split, cfg.data.calibration_split, cfg.data.get("selection_split")
    for key, value in (("data.split", split), ("data.calibration_split", calib)):
        if value is None and key == "data.calibration_split":
            continue  # null: no conformal calibration
        require(isinstance(value, str) and value in splits, key,
                f"{value!r} is not a split of {cfg.data.dir} (its manifest lists: {', '.join(splits) or 'none'})"
                + ("; null skips the conformal calibration" if key == "data.calibration_split" else ""))
    notes = {"on_evaluated_split": False, "on_selection_split": False}
    # the threshold is calibrated only when SPARQ is evaluated (its P(Critical) is what is thresholded)
    if not cfg.methods.sparq or calib is None:
        return notes
    require(int((splits.get(calib) or {}).get("groups") or 0) > 0, "data.calibration_split",
            f"split {calib!r} of {cfg.data.dir} holds no scene: generate the dataset with a calib split "
            "(dataset.splits.calib > 0: scenes used neither for training nor for choosing the checkpoint), skip "
            f"the threshold with data.calibration_split=null, or calibrate on val with {SELECTION_OVERRIDE_KEY}=true")
    if calib == split:
        require(allow, "data.calibration_split",
                f"{calib!r} is the evaluated split (data.split): a threshold calibrated on the scenes it is measured "
                "on has no coverage guarantee; calibrate on another split (calib), skip it with null, or set "
                f"{OVERRIDE_KEY}=true to do it anyway")
        log.warning("the conformal threshold is calibrated on the evaluated split %r (override %s=true): the "
                    "coverage guarantee does not hold", calib, OVERRIDE_KEY)
        notes["on_evaluated_split"] = True
    if calib == selection:
        require(allow_sel, "data.calibration_split",
                f"{calib!r} is the split that chose the checkpoint (data.selection_split): its scenes are not "
                "exchangeable with the test scenes, which the guarantee assumes; calibrate on a calib split, skip it "
                f"with null, set data.selection_split=null if the checkpoint was trained on another dataset, or set "
                f"{SELECTION_OVERRIDE_KEY}=true to do it anyway")
        log.warning("the conformal threshold is calibrated on the split that chose the checkpoint %r (override "
                    "%s=true): the coverage guarantee does not strictly hold", calib, SELECTION_OVERRIDE_KEY)
        notes["on_selection_split"] = True
    return notes


def load_sparq_scorer(ckpt: str | Path, scorer: str = "checkpoint", threads: int | None = None) -> Any:
    """The scorer SPARQ is evaluated through (``score(scene, report, plans)``): ``monitor``, the
    runtime monitor (``sparq.monitor.SparqMonitor``, what is deployed), or ``checkpoint``, the
    Lightning checkpoint scored one sample at a time (builds without the monitor)."""
    require(scorer in SCORERS, "sparq.scorer", f"must be one of {SCORERS}, got {scorer!r}")
    if scorer == "monitor":
        from sparq.monitor import SparqMonitor

        return SparqMonitor.load(ckpt, threads=threads)
    from sparq.evaluation.checkpoint_scorer import CheckpointScorer

    return CheckpointScorer.load(ckpt)


def load_fold_scorers(path: str | Path, scorer: str = "checkpoint", threads: int | None = None) -> ScorerByLog:
    """The leave-one-log-out folds of ``path`` (``sparq.folds``: JSON ``{"by_log": {log_id:
    checkpoint}}``, relative paths from the file's folder), one scorer per log, refusing a missing
    file, a malformed one or a missing checkpoint with the file and the log named."""
    path = Path(path)
    require(path.is_file(), "sparq.folds", f"{path} does not exist (a JSON file {{\"by_log\": {{log_id: checkpoint}}}})")
    try:
        by_log = json.loads(path.read_text()).get("by_log")
    except (ValueError, AttributeError) as e:
        raise ConfigError(f"{path}: not a JSON object with by_log ({e})", key="sparq.folds") from e
    require(isinstance(by_log, dict) and len(by_log) > 0 and all(isinstance(v, str) for v in by_log.values()),
            "sparq.folds", f"{path}: by_log must map each log id to its checkpoint, got {by_log!r}")
    scorers = {}
    for log_id, ckpt in by_log.items():
        ckpt_path = Path(ckpt) if Path(ckpt).is_absolute() else path.parent / ckpt
        require(ckpt_path.is_file(), "sparq.folds", f"{path}: the checkpoint of log {log_id!r}, {ckpt_path}, does not exist")
        scorers[str(log_id)] = load_sparq_scorer(ckpt_path, scorer, threads)
    return ScorerByLog(scorers, str(path))


def monte_carlo_configs(mc: Any) -> list[tuple[MonteCarloConfig, int]]:
    """``methods.monte_carlo`` (draws: a list of K, quantile, seed) as one config per K, refusing
    unknown keys and bad values with their key."""
    mc = {} if mc is None else (OmegaConf.to_container(mc, resolve=True) if OmegaConf.is_config(mc) else dict(mc))
    unknown = sorted(set(mc) - {"draws", "quantile", "seed"})
    require(not unknown, f"methods.monte_carlo.{unknown[0]}" if unknown else "", "unknown key (known: draws, quantile, seed)")
    draws = mc.get("draws") or []
    require(isinstance(draws, list), "methods.monte_carlo.draws", f"must be a list of K (draws per row), got {draws!r}")
    seed = require_int(mc.get("seed", 0), "methods.monte_carlo.seed", minimum=0)
    return [(read_config(MonteCarloConfig, {"draws": k, "quantile": mc.get("quantile")}, "methods.monte_carlo"), seed)
            for k in draws]


def build_methods(cfg: DictConfig, scorer: Any, reward_config: RewardConfig) -> list[Method]:
    """The methods of ``cfg.methods`` in Table I order."""
    m = cfg.methods
    out: list[Method] = []
    if m.sparq:
        out.append(SparqMethod(scorer))
    names = list(m.get("baselines") or [])
    if names:
        from sparq.evaluation.baselines import DISPLAY_NAMES, BaselineConfig, make_baselines

        unknown = [n for n in names if n not in DISPLAY_NAMES]
        require(not unknown, "methods.baselines", f"unknown baselines {unknown}; known: {sorted(DISPLAY_NAMES)}")
        report_config = dataset_report_config(cfg.data.dir)
        for name, baseline in make_baselines(BaselineConfig.from_conf(cfg.baseline) if "baseline" in cfg else None,
                                                names=tuple(names)).items():
            out.append(BaselineMethod(baseline.prepare(), DISPLAY_NAMES[name], report_config))
    if m.get("rule_check") or m.get("monte_carlo"):
        labeller_config, report_config = dataset_labeller_config(cfg.data.dir), dataset_report_config(cfg.data.dir)
        if m.get("rule_check"):
            out.append(RuleCheck(labeller_config, report_config))
        for cfg_k, seed in monte_carlo_configs(m.get("monte_carlo")):
            out.append(MonteCarloRuleCheck(labeller_config, report_config, cfg_k, seed=seed))
    if m.ignore_monitor:
        out.append(IgnoreMonitor(reward_config))
    if m.always_critical:
        out.append(AlwaysCritical())
    require(len(out) > 0, "methods", "enables no method")
    return out


class Collection:
    """Records of every sample and every method's output and timing on it."""

    def __init__(self, methods: Sequence[Method], reward_config: RewardConfig | None = None,
                 agent_labeller: LabellerConfig | None = None):
        self.methods = list(methods)
        self.reward_config = reward_config  # the dataset's: gives each record its perceived class
        self.agent_labeller = agent_labeller  # actual futures: each record's class from the missed agent alone
        self.records: list[SampleRecord] = []
        self.rewards: list[np.ndarray] = []
        self.outputs: dict[str, list[MethodOutput]] = {m.name: [] for m in methods}
        self.seconds: dict[str, list[float]] = {m.name: [] for m in methods}

    def add(self, sample: EvalSample) -> dict[str, MethodOutput]:
        self.records.append(SampleRecord.of(sample, self.reward_config, self.agent_labeller))
        self.rewards.append(np.asarray(sample.reward, np.float32))
        got = {}
        for m in self.methods:
            t0 = time.perf_counter()
            o = m.classify(sample)
            dt = time.perf_counter() - t0
            o = MethodOutput(classes=o.classes.astype(np.int8),
                             critical_score=None if o.critical_score is None else o.critical_score.astype(np.float64),
                             probs=None if o.probs is None else o.probs.astype(np.float32))
            self.outputs[m.name].append(o)
            self.seconds[m.name].append(dt)
            got[m.name] = o
        return got


def _cluster_of(r: SampleRecord, cluster: str) -> str:
    return r.log_id if cluster == "log" else r.scene_key


def populations(records: Sequence[SampleRecord], cluster: str) -> dict[str, dict[str, np.ndarray]]:
    """Index arrays of the populations over the concatenated plans of ``records``: ``all_plans``
    (every valid plan), ``changed_plans`` (the valid plans whose true class differs from their
    class on the perceived scene: the monitor's actual job; only when every record knows its
    perceived class), ``agent_changed_plans`` (actual-futures data: the valid plans whose class
    with the true failure's agent and every agent predicted differs from the perceived class,
    i.e. those the missed agent changes, not the predictor's errors) and ``candidates`` (each
    sample's candidate)."""
    offs = np.cumsum([0] + [len(r.mask) for r in records])
    valid = np.concatenate([r.mask for r in records]) if records else np.zeros(0, bool)
    clusters = np.concatenate([np.full(len(r.mask), _cluster_of(r, cluster), dtype=object) for r in records]) \
        if records else np.zeros(0, object)
    cand = np.array([offs[i] + r.candidate for i, r in enumerate(records)], np.int64)
    out = {"all_plans": {"index": np.flatnonzero(valid), "cluster": clusters}}
    if records and all(r.cls_perceived is not None for r in records):
        changed = np.concatenate([r.cls != r.cls_perceived for r in records]) & valid
        out["changed_plans"] = {"index": np.flatnonzero(changed), "cluster": clusters}
        if all(r.cls_agent is not None for r in records):
            by_agent = np.concatenate([r.cls_agent != r.cls_perceived for r in records]) & valid
            out["agent_changed_plans"] = {"index": np.flatnonzero(by_agent), "cluster": clusters}
    out["candidates"] = {"index": cand, "cluster": clusters}
    return out


def _concat(arrays: Iterable[np.ndarray | None]) -> np.ndarray | None:
    arrays = list(arrays)
    if any(a is None for a in arrays):
        return None
    return np.concatenate(arrays)


def _runtime(seconds: Sequence[float], warmup: int) -> dict[str, float] | None:
    s = np.asarray(seconds[warmup:] if len(seconds) > warmup else seconds, np.float64)
    if len(s) == 0:
        return None
    return {"hz": float(1.0 / s.mean()), "mean_ms": float(s.mean() * 1e3), "p50_ms": float(np.median(s) * 1e3),
            "p90_ms": float(np.quantile(s, 0.9) * 1e3), "calls": int(len(s))}


def _by_log(y: np.ndarray, pred: np.ndarray, logs: np.ndarray) -> dict[str, dict[str, float]]:
    """Point estimates per log (``metrics.cluster=log``): how each log fares, e.g. the held-out
    log of each leave-one-log-out fold."""
    out = {}
    for log_id in sorted(set(logs.tolist())):
        at = logs == log_id
        sc = scores_from_confusion(confusion(y[at], pred[at]))
        out[str(log_id)] = {"plans": int(at.sum()), **{k: float(sc[k]) for k in
                                                        ("f1_macro", "recall_critical", "precision_critical")}}
    return out


def method_metrics(col: Collection, cfg: DictConfig) -> dict[str, Any]:
    """Table I, safety filter and plan repair of every method."""
    mc = cfg.metrics
    kw = dict(replicates=int(mc.replicates), confidence=float(mc.confidence), seed=int(mc.seed))
    pops = populations(col.records, mc.cluster)
    y = np.concatenate([r.cls for r in col.records]).astype(np.int64)
    out: dict[str, Any] = {}
    for m in col.methods:
        outs = col.outputs[m.name]
        pred = np.concatenate([o.classes for o in outs]).astype(np.int64)
        score = _concat(o.critical_score for o in outs)
        res: dict[str, Any] = {}
        for pop, p in pops.items():
            i = p["index"]
            est = classification_report(y[i], pred[i], p["cluster"][i], None if score is None else score[i],
                                        auroc_replicates=int(mc.auroc_replicates), **kw)
            res[pop] = estimates_to_dict(est)
            res[pop]["confusion"] = confusion(y[i], pred[i]).tolist()
            if mc.cluster == "log":
                res[pop]["by_log"] = _by_log(y[i], pred[i], p["cluster"][i])
        res["runtime"] = _runtime(col.seconds[m.name], int(cfg.runtime.warmup)) if m.timed else None
        res["safety_filter"] = safety_filter_report(col.records, outs, cluster=mc.cluster, **kw)
        res["plan_repair"] = repair_report(col.records, outs, cluster=mc.cluster, **kw)
        if res["runtime"] and res["plan_repair"].get("rule_latency_ms"):
            res["plan_repair"]["score_and_repair_ms"] = (res["runtime"]["mean_ms"]
                                                         + res["plan_repair"]["rule_latency_ms"]["median"])
        out[m.name] = res
    return out


def _per_scene(records: Sequence[SampleRecord], outs: Sequence[MethodOutput]) -> tuple[list, list, list]:
    """P(Critical) and "truly Critical" of every valid plan, grouped by scene group."""
    keys: dict[str, int] = {}
    ps: list[list[np.ndarray]] = []
    cs: list[list[np.ndarray]] = []
    for r, o in zip(records, outs):
        j = keys.setdefault(r.scene_key, len(keys))
        if j == len(ps):
            ps.append([])
            cs.append([])
        ps[j].append(np.asarray(o.critical_score)[r.mask])
        cs[j].append((r.cls == CRITICAL)[r.mask])
    return [np.concatenate(p) for p in ps], [np.concatenate(c) for c in cs], list(keys)


def conformal_metrics(col: Collection, calib: Collection, name: str, cfg: DictConfig,
                      on_evaluated_split: bool = False, on_selection_split: bool = False) -> dict[str, Any]:
    """Calibrate the P(Critical) threshold on ``calib`` and measure it on ``col``;
    ``on_evaluated_split`` / ``on_selection_split`` record an override (the calibration split is
    the evaluated one, or the one that chose the checkpoint: no strict guarantee then)."""
    c = cfg.conformal
    cal_p, cal_c, _ = _per_scene(calib.records, calib.outputs[name])
    th = calibrate(cal_p, cal_c, float(c.alpha), str(c.mode))
    mc = cfg.metrics
    kw = dict(replicates=int(mc.replicates), confidence=float(mc.confidence), seed=int(mc.seed))
    pops = populations(col.records, mc.cluster)
    y = np.concatenate([r.cls for r in col.records]) == CRITICAL
    p = np.concatenate([o.critical_score for o in col.outputs[name]])
    test: dict[str, Any] = {}
    for pop, pp in pops.items():
        i, cl = pp["index"], pp["cluster"][pp["index"]]
        flag = p[i] >= th.tau
        test[pop] = {"recall_critical": ratio_estimate((flag & y[i]).astype(float), y[i].astype(float), cl, **kw).as_dict(),
                     "precision_critical": ratio_estimate((flag & y[i]).astype(float), flag.astype(float), cl,
                                                          **kw).as_dict(),
                     "flagged": ratio_estimate(flag.astype(float), np.ones(len(i)), cl, **kw).as_dict()}
    te_p, te_c, keys = _per_scene(col.records, col.outputs[name])
    has = np.array([bool(cc.any()) for cc in te_c])
    caught = np.array([bool(np.all(pp[cc] >= th.tau)) for pp, cc in zip(te_p, te_c)])
    test["scenes_with_critical"] = int(has.sum())
    test["scenes_all_caught"] = ratio_estimate(caught[has].astype(float), np.ones(int(has.sum())),
                                               np.array(keys, dtype=object)[has], **kw).as_dict()
    draws = int(c.get("draws", 1))
    if draws > 1:
        test["draws"] = calibration_draws(cal_p, cal_c, te_p, te_c, draws, float(c.alpha), str(c.mode), int(mc.seed))
    return {"alpha": th.alpha, "mode": th.mode, "tau": th.tau, "calibration_split": str(cfg.data.calibration_split),
            "calibrated_on_evaluated_split": bool(on_evaluated_split),
            "calibrated_on_selection_split": bool(on_selection_split), "calibration_scenes": th.calibration_scenes,
            "calibration_scenes_with_critical": th.calibration_scenes_with_critical, "test": test}


def calibration_draws(cal_p: list, cal_c: list, te_p: list, te_c: list, draws: int, alpha: float, mode: str,
                      seed: int) -> dict[str, Any]:
    """The calibration scenes split at random into ``draws`` disjoint draws; each calibrates its
    own threshold, measured on the same test scenes: the share of test scenes (with a Critical
    plan) whose every Critical plan is flagged, per draw and its mean, spread and range. The
    spread is that of the guarantee over calibration sets, which one calibration cannot show."""
    require(len(cal_p) >= draws, "conformal.draws", f"{draws} draws need as many calibration scenes, got {len(cal_p)}")
    order = np.random.default_rng([seed, 17]).permutation(len(cal_p))
    has = [bool(cc.any()) for cc in te_c]
    rows = []
    for part in np.array_split(order, draws):
        th = calibrate([cal_p[i] for i in part], [cal_c[i] for i in part], alpha, mode)
        caught = [bool(np.all(pp[cc] >= th.tau)) for pp, cc, h in zip(te_p, te_c, has) if h]
        rows.append({"scenes": int(len(part)), "tau": float(th.tau),
                     "scenes_all_caught": float(np.mean(caught)) if caught else float("nan")})
    v = np.array([r["scenes_all_caught"] for r in rows])
    return {"count": draws, "per_draw": rows,
            "scenes_all_caught": {"mean": float(np.nanmean(v)), "std": float(np.nanstd(v, ddof=1)),
                                  "min": float(np.nanmin(v)), "max": float(np.nanmax(v))}}


def _collect(data_dir: str, split: str, methods: Sequence[Method], max_scenes: int | None,
             max_failures: int | None, keep: Any = None, desc: str = "", key: str = "data.split") -> Collection:
    """Every method's output on ``split``; ``key``: the setting that named the split (for errors)."""
    futures = ((read_manifest(data_dir).get("config") or {}).get("labels") or {}).get("futures", "predicted")
    col = Collection(methods, dataset_reward_config(data_dir),
                     dataset_labeller_config(data_dir) if futures == "actual" else None)
    n_groups = read_manifest(data_dir)["splits"][split]["groups"]
    total = n_groups if max_scenes is None else min(n_groups, int(max_scenes))
    log.info("%s: reading %d scenes of split %r from %s (%d methods)", desc or "evaluation", total, split, data_dir,
             len(methods))
    # the bar draws on a terminal only; a log line every ~10 % keeps a redirected run from looking stalled
    every, t0 = max(1, total // 10), time.perf_counter()
    with tqdm(total=total, desc=desc, unit="scene", disable=None) as bar:
        for n, group in enumerate(read_groups(data_dir, split, max_scenes), start=1):
            for s in samples_of(group, max_failures):
                got = col.add(s)
                if keep is not None:
                    keep(s, got)
            bar.update(1)
            if n % every == 0 or n == total:
                log.info("%s: %d / %d scenes, %d samples, %.0f s", desc or "evaluation", n, total,
                         len(col.records), time.perf_counter() - t0)
    require(len(col.records) > 0, key, f"{data_dir}: split {split!r} holds no sample")
    return col


class _Examples:
    """Keeps the few samples the figures need (the scenes are not kept otherwise)."""

    def __init__(self, sparq: str | None, repair_pool: int):
        self.sparq, self.pool = sparq, repair_pool
        self.heatmap: EvalSample | None = None
        self.repairs: list[tuple[EvalSample, dict[str, MethodOutput]]] = []

    def __call__(self, s: EvalSample, got: dict[str, MethodOutput]) -> None:
        if self.sparq is None:
            return
        crit = s.cls[s.candidate] == CRITICAL
        if self.heatmap is None and s.branch == 3 and crit:
            self.heatmap = s
        o = got[self.sparq]
        if crit and o.classes[s.candidate] != SAFE and len(self.repairs) < self.pool:
            self.repairs.append((s, got))


def _figures(col: Collection, ex: _Examples, metrics: dict, scorer: Any, reward_config: RewardConfig,
             cfg: DictConfig, out_dir: Path) -> list[str]:
    fc = cfg.figures
    paths = []
    cms = {name: np.asarray(m["all_plans"]["confusion"]) for name, m in metrics["methods"].items()}
    paths.append(figures.plot_confusions(cms, out_dir / "confusion_matrices.png"))
    cms_c = {name: np.asarray(m["candidates"]["confusion"]) for name, m in metrics["methods"].items()}
    paths.append(figures.plot_confusions(cms_c, out_dir / "confusion_matrices_candidates.png", "candidate plans"))
    r_all = np.concatenate([r[rec.mask] for r, rec in zip(col.rewards, col.records)])
    r_cand = np.array([r[rec.candidate] for r, rec in zip(col.rewards, col.records)])
    paths.append(figures.plot_reward_histogram(r_all, r_cand, reward_config, out_dir / "reward_histogram.png"))
    if ex.sparq is not None:
        rel = metrics.get("calibration")
        if rel:
            tau = (metrics.get("conformal") or {}).get("tau")
            paths.append(figures.plot_reliability(rel, out_dir / "reliability.png", ex.sparq, tau))
        if ex.heatmap is not None:
            one = scorer.for_log(ex.heatmap.log_id) if isinstance(scorer, ScorerByLog) else scorer
            xs, ys, p = figures.candidate_critical_map(one, ex.heatmap, float(fc.heatmap.half_width),
                                                       float(fc.heatmap.step))
            paths.append(figures.plot_critical_map(ex.heatmap, xs, ys, p, out_dir / "critical_map.png"))
        # repair examples: prefer a repair that is truly Safe, then one truly Risky (paper Fig. 6)
        chosen: list[tuple[EvalSample, dict, int]] = []
        for want in (SAFE, 1, 2):
            for s, got in ex.repairs:
                o = got[ex.sparq]
                rep = choose_repair(o.classes, o.critical_score, s.reward_perceived, s.candidate, s.plans.mask)
                if int(s.cls[rep.index]) == want and all(c[0] is not s for c in chosen):
                    chosen.append((s, got, rep.index))
                    break
        other_name = next((m.name for m in col.methods if m.name.startswith("FRT")), None)
        for n, (s, got, idx) in enumerate(chosen[: int(fc.repair_examples)]):
            planner = classify(s.reward_perceived, reward_config)
            other = (other_name, got[other_name].classes) if other_name else None
            paths.append(figures.plot_repair_example(s, planner, got[ex.sparq].classes, idx, other,
                                                     out_dir / f"repair_example_{n + 1}.png"))
    return [str(p) for p in paths]


def evaluate(cfg: DictConfig, scorer: Any | None = None) -> dict[str, Any]:
    """Run every experiment (module docstring); returns the metrics written to ``metrics.json``."""
    overrides = validate_config(cfg)
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(int(cfg.runtime.threads))
    data_dir = str(cfg.data.dir)
    reward_config = dataset_reward_config(data_dir)
    folds = cfg.sparq.get("folds")
    if cfg.methods.sparq and scorer is None:
        if folds:
            scorer = load_fold_scorers(folds, str(cfg.sparq.scorer), int(cfg.runtime.threads))
        else:
            require(cfg.get("ckpt") is not None, "ckpt", "SPARQ needs a checkpoint: ckpt=PATH (or sparq.folds=FILE)")
            scorer = load_sparq_scorer(cfg.ckpt, str(cfg.sparq.scorer), int(cfg.runtime.threads))
        for one in (scorer.scorers.values() if isinstance(scorer, ScorerByLog) else [scorer]):
            if getattr(one, "labeller_config", False) is None:  # a checkpoint: the planner of the evaluated data
                one.labeller_config = dataset_labeller_config(data_dir)
    methods = build_methods(cfg, scorer, reward_config)
    sparq_name = methods[0].name if isinstance(methods[0], SparqMethod) else None
    ex = _Examples(sparq_name, int(cfg.figures.repair_pool))
    col = _collect(data_dir, str(cfg.data.split), methods, cfg.data.max_scenes, cfg.data.failures_per_scene, ex,
                   desc=f"{cfg.data.split}")
    metrics: dict[str, Any] = {
        "data_dir": data_dir, "split": str(cfg.data.split), "ckpt": str(folds if folds else cfg.get("ckpt")),
        "cluster": str(cfg.metrics.cluster), "confidence": float(cfg.metrics.confidence),
        "threads": int(cfg.runtime.threads),
        "populations": {}, "methods": method_metrics(col, cfg),
    }
    pops = populations(col.records, cfg.metrics.cluster)
    for pop, p in pops.items():
        metrics["populations"][pop] = {"plans": int(len(p["index"])), "samples": len(col.records),
                                       "scenes": len({r.scene_key for r in col.records}),
                                       "logs": len({r.log_id for r in col.records})}
    if sparq_name is not None:
        p = np.concatenate([o.critical_score for o in col.outputs[sparq_name]])[pops["all_plans"]["index"]]
        y = (np.concatenate([r.cls for r in col.records]) == CRITICAL)[pops["all_plans"]["index"]]
        metrics["calibration"] = reliability(p, y, int(cfg.calibration.bins))
        if cfg.data.calibration_split:
            calib = _collect(data_dir, str(cfg.data.calibration_split), [methods[0]], cfg.data.max_calibration_scenes,
                             cfg.data.failures_per_scene, desc=f"{cfg.data.calibration_split} (calibration)",
                             key="data.calibration_split")
            metrics["conformal"] = conformal_metrics(col, calib, sparq_name, cfg, overrides["on_evaluated_split"],
                                                     overrides["on_selection_split"])
    if cfg.figures.enabled:
        metrics["figures"] = _figures(col, ex, metrics, scorer, reward_config, cfg, out_dir)
    metrics["files"] = {k: str(v) for k, v in write_tables(metrics, out_dir).items()}
    print(table1_text(metrics))
    if (metrics.get("conformal") or {}).get("calibrated_on_evaluated_split"):
        print(f"Conformal threshold calibrated on the evaluated split {cfg.data.split!r} (override "
              f"{OVERRIDE_KEY}=true): the coverage guarantee does not hold")
    if (metrics.get("conformal") or {}).get("calibrated_on_selection_split"):
        print(f"Conformal threshold calibrated on the split that chose the checkpoint {cfg.data.selection_split!r} "
              f"(override {SELECTION_OVERRIDE_KEY}=true): the coverage guarantee does not strictly hold")
    print(f"wrote {', '.join(metrics['files'].values())}")
    return metrics
