"""evaluate.py end to end on small shard sets; the >= 200-scene and real-log runs (slow)."""

from __future__ import annotations

import csv
import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from model_data import write_dataset
from omegaconf import DictConfig, OmegaConf, open_dict

from sparq.config import load_conf
from sparq.dataset.shards import ShardError
from sparq.evaluation.checkpoint_scorer import CheckpointScorer
from sparq.dataset.manifest import ManifestError
from sparq.evaluation.run import evaluate
from sparq.monitor.bundle import BundleError
from sparq.evaluation.samples import read_groups

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
SMALL = ["data.batch_size=4", "data.eval_batch_size=8", "data.num_workers=0", "data.plans_per_sample=16",
         "model.net.d_model=32", "model.net.num_heads=4"]
FAST = ["metrics.replicates=50", "metrics.auroc_replicates=10", "figures.heatmap.half_width=10",
        "figures.heatmap.step=5", "runtime.warmup=1", "methods.baselines=[]", "methods.monte_carlo.draws=[2]"]
# the reachability baselines on small grids (tables built once per module, in a temporary cache)
SMALL_BASELINES = ["baseline.frt3d.grid=[51,51,24]", "baseline.frt4d.grid=[31,31,12,9]", "baseline.game.grid=[31,31,16]",
                   "baseline.frt4d.speed_edges.vehicle=[0.0,8.0,25.0]", "baseline.game.speed_shares=[0.0,0.5,1.0]"]


def _compose(name: str, overrides: list[str], out: Path) -> DictConfig:
    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose(name, overrides=overrides, return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    with open_dict(cfg):
        cfg.paths.root_dir = str(REPO)
        cfg.paths.output_dir = str(out)
    return cfg


def _with_rules(data_dir: Path) -> Path:
    """Record the shipped rule settings in a toy manifest, as generate.py does."""
    m = json.loads((data_dir / "manifest.json").read_text())
    m["config"] = {"planner": {"rules": OmegaConf.to_container(load_conf("planner/rules"))}}
    (data_dir / "manifest.json").write_text(json.dumps(m))
    return data_dir


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    d = write_dataset(tmp_path_factory.mktemp("evaltoy"), {"train": 4, "val": 20, "calib": 20, "test": 6},
                      groups_per_shard=4, failures=3, num_plans=24)
    return _with_rules(d)


@pytest.fixture(scope="module")
def ckpt(toy, tmp_path_factory) -> Path:
    from sparq.models.train import train

    out = tmp_path_factory.mktemp("evaltrain")
    cfg = _compose("train", [f"data.dir={toy}", "data.train_batches_per_epoch=2", "logger=csv", "callbacks=minimal",
                             "trainer.num_sanity_val_steps=0", "+trainer.limit_val_batches=1", "test=false",
                             "trainer.max_epochs=1", *SMALL], out)
    train(cfg)
    return out / "checkpoints" / "last.ckpt"


def test_evaluate_writes_table1_metrics_and_figures(toy, ckpt, tmp_path, capsys, caplog):
    cfg = _compose("evaluate", [f"ckpt={ckpt}", f"data.dir={toy}", *FAST], tmp_path)
    with caplog.at_level(logging.INFO, logger="sparq.evaluation.run"):
        m = evaluate(cfg)
    printed = capsys.readouterr().out
    # reading is logged (a redirected run has no progress bar): the start and the last scene
    assert any("reading 6 scenes of split 'test'" in r.getMessage() for r in caplog.records)
    assert any("6 / 6 scenes, 18 samples" in r.getMessage() for r in caplog.records)
    assert "Table I, all plans" in printed and "SPARQ" in printed and "Always Critical" in printed
    for f in ("table1.md", "table1.csv", "metrics.json", "confusion_matrices.png", "reward_histogram.png",
              "reliability.png"):
        assert (tmp_path / f).is_file(), f
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert list(saved["methods"]) == ["SPARQ", "Rule check on the report", "MC rule check (K=2, worst)",
                                      "Ignore monitor", "Always Critical"]
    assert saved["methods"]["Rule check on the report"]["runtime"]["hz"] > 0
    assert saved["populations"]["all_plans"]["scenes"] == 6
    assert saved["populations"]["candidates"]["plans"] == 18  # 6 scenes x 3 failures
    sparq = saved["methods"]["SPARQ"]
    assert sparq["runtime"]["hz"] > 0 and saved["methods"]["Always Critical"]["runtime"] is None
    # always Critical: Critical recall 1 and precision = the Critical share
    ac = saved["methods"]["Always Critical"]["all_plans"]
    assert ac["recall_critical"]["value"] == 1.0
    cm = np.array(ac["confusion"])
    assert ac["precision_critical"]["value"] == pytest.approx(cm[2].sum() / cm.sum())
    # ignore the monitor on the toy labels (reward_perceived == reward): perfect
    assert saved["methods"]["Ignore monitor"]["all_plans"]["f1_macro"]["value"] == pytest.approx(1.0)
    assert "auroc_critical" in sparq["all_plans"] and "auroc_critical" not in ac
    # conformal threshold calibrated on the 20 validation scenes
    c = saved["conformal"]
    assert c["calibration_scenes"] == 20 and 0.0 <= c["tau"] <= 1.0
    rows = list(csv.DictReader((tmp_path / "table1.csv").open()))
    assert {r["method"] for r in rows} == {"SPARQ", "Rule check on the report", "MC rule check (K=2, worst)",
                                           "Ignore monitor", "Always Critical"}
    assert any(r["population"] == "runtime" and r["method"] == "SPARQ" for r in rows)
    md = (tmp_path / "table1.md").read_text()
    assert "Table I, candidate plans" in md and "General safety filter" in md and "Plan repair" in md
    assert m["methods"]["SPARQ"]["all_plans"]["f1_macro"]["value"] == saved["methods"]["SPARQ"]["all_plans"]["f1_macro"]["value"]


def test_evaluate_scores_every_reachability_baseline_like_sparq(toy, ckpt, tmp_path, tmp_path_factory):
    """Each baseline's Table I rows are computed from that baseline's own verdicts: its classes
    and its Critical score (the negated reward) on the perceived scene and report of every test
    sample, recomputed here outside the evaluation and scored with scikit-learn against the true
    classes of the monitored scene."""
    from sklearn.metrics import confusion_matrix, f1_score, recall_score, roc_auc_score

    from sparq.evaluation.baselines import DISPLAY_NAMES, BaselineConfig, make_baselines
    from sparq.evaluation.samples import samples_of

    cache = tmp_path_factory.mktemp("baseline_tables")
    over = [f"ckpt={ckpt}", f"data.dir={toy}", *FAST, "methods.baselines=[frt3d,frt4d,game]", "figures.enabled=false",
            f"baseline.cache_dir={cache}", *SMALL_BASELINES]
    cfg = _compose("evaluate", over, tmp_path)
    m = evaluate(cfg)
    assert list(m["methods"])[:4] == ["SPARQ", "FRT (3D)", "FRT (4D)", "2P-Game"]
    samples = [s for g in read_groups(toy, "test") for s in samples_of(g)]
    assert len(samples) == m["populations"]["candidates"]["plans"] == 18
    truth = {"all_plans": np.concatenate([s.cls[s.plans.mask] for s in samples]),
             "candidates": np.array([s.cls[s.candidate] for s in samples])}
    assert 0 < (truth["all_plans"] == 2).sum() < len(truth["all_plans"])  # the all-plans AUROC is defined
    baselines = make_baselines(BaselineConfig.from_conf(cfg.baseline), names=("frt3d", "frt4d", "game"))
    for key, baseline in baselines.items():
        res = m["methods"][DISPLAY_NAMES[key]]
        verdicts = [baseline.classify(s.perceived_scene, s.report, s.plans) for s in samples]  # (rob, reward, cls)
        pred = {"all_plans": np.concatenate([v[2][s.plans.mask] for v, s in zip(verdicts, samples)]),
                "candidates": np.array([v[2][s.candidate] for v, s in zip(verdicts, samples)])}
        neg = [-np.asarray(v[1], np.float64) for v in verdicts]  # (kept in float64: float32 would tie close rewards)
        score = {"all_plans": np.concatenate([g[s.plans.mask] for g, s in zip(neg, samples)]),
                 "candidates": np.array([g[s.candidate] for g, s in zip(neg, samples)])}
        for pop, y in truth.items():
            got, p, crit = res[pop], pred[pop], y == 2
            where = f"{DISPLAY_NAMES[key]}, {pop}"
            np.testing.assert_array_equal(got["confusion"], confusion_matrix(y, p, labels=[0, 1, 2]), err_msg=where)
            assert got["f1_macro"]["value"] == pytest.approx(
                f1_score(y, p, labels=sorted(set(y.tolist())), average="macro", zero_division=0)), where
            assert got["recall_critical"]["value"] == pytest.approx(recall_score(crit, p == 2, zero_division=0)), where
            if 0 < crit.sum() < len(crit):
                assert got["auroc_critical"]["value"] == pytest.approx(roc_auc_score(crit, score[pop])), where
        assert res["runtime"]["hz"] > 0


def test_checkpoint_scorer_matches_the_lightning_module(toy, ckpt):
    """What evaluate scores is what the training loop's network predicts, batch or not."""
    from sparq.models.features import build_features, collate
    from sparq.models.module import SparqModule

    scorer = CheckpointScorer.load(ckpt)
    module = SparqModule.load_from_checkpoint(str(ckpt), map_location="cpu").eval()
    group = next(iter(read_groups(toy, "test")))
    xs = [build_features(group.perceived_scene(k), group.labels["failure"][k], group.plans, module.feature_config)
          for k in range(group.num_failures)]
    classes, probs = module.predict_plans(collate(xs))
    for k in range(group.num_failures):
        s = scorer.score(group.perceived_scene(k), group.labels["failure"][k], group.plans)
        np.testing.assert_allclose(s.probs, probs[k].numpy(), atol=1e-5)
        np.testing.assert_array_equal(s.classes, classes[k].numpy())


def test_a_shard_short_of_the_manifest_is_refused(toy, tmp_path):
    import shutil

    d = tmp_path / "short"
    shutil.copytree(toy, d)
    m = json.loads((d / "manifest.json").read_text())
    for s in m["shards"]:
        if s["split"] == "test":
            s["num_groups"] += 1
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ManifestError, match=r"num_groups 5 \(its record toy-000000.json: 4\)"):
        list(read_groups(d, "test"))


def test_bad_configs_are_refused_naming_the_key(toy, ckpt, tmp_path):
    from sparq.config import ConfigError

    cfg = _compose("evaluate", [f"ckpt={ckpt}", f"data.dir={toy}", "metrics.cluster=plan", *FAST], tmp_path)
    with pytest.raises(ConfigError, match="metrics.cluster"):
        evaluate(cfg)
    cfg = _compose("evaluate", [f"ckpt={tmp_path / 'missing.ckpt'}", f"data.dir={toy}", *FAST], tmp_path)
    with pytest.raises(BundleError, match="missing.ckpt: neither a bundle directory nor a checkpoint file"):
        evaluate(cfg)


def test_command_line(toy, ckpt, tmp_path):
    env = {**os.environ, "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    r = subprocess.run([sys.executable, "evaluate.py", f"ckpt={ckpt}", f"data.dir={toy}", f"hydra.run.dir={tmp_path}",
                        "figures.enabled=false", *FAST], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "Table I, candidate plans" in r.stdout
    assert (tmp_path / "table1.md").is_file()


def _generate(args: list[str], run_dir: Path, timeout: int = 1800) -> None:
    """generate.py in a subprocess; its Hydra run folder under ``run_dir`` (never the checkout)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "generate.py", "dataset.progress=false", f"hydra.run.dir={run_dir}", *args],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]


@pytest.mark.slow
def test_conformal_threshold_reaches_critical_recall_on_200_test_scenes(ckpt, tmp_path):
    """The guarantee is distribution-free: whatever the model, the threshold calibrated on 200
    calib scenes gives test Critical recall >= 1 - alpha on 300 exchangeable test scenes."""
    data = tmp_path / "data"
    _generate(["dataset.name=conformal", "dataset.set_name=conformal", "dataset.seed=5", "dataset.num_scenes=500",
               "dataset.failures_per_scene=2", "dataset.splits={train: 0.0, val: 0.0, calib: 0.4, test: 0.6}",
               f"out_dir={data}"],
              tmp_path / "generate")
    cfg = _compose("evaluate", [f"ckpt={ckpt}", f"data.dir={data}", "methods.ignore_monitor=false",
                                "methods.always_critical=false", "figures.enabled=false", *FAST], tmp_path / "run")
    m = evaluate(cfg)
    c = m["conformal"]
    assert c["calibration_scenes"] == 200 and m["populations"]["all_plans"]["scenes"] == 300
    assert c["test"]["all_plans"]["recall_critical"]["value"] >= 0.95
    assert c["test"]["scenes_all_caught"]["value"] >= 0.9


def test_real_logs_every_log_in_the_test_split(scenarionet_dir, ckpt, tmp_path):
    """The evaluation on a dataset generated from the shared ScenarioNet logs, all in test."""
    data = tmp_path / "real"
    _generate(["generator=scenarionet", f"generator.paths=[{scenarionet_dir}]", "dataset.num_scenes=null",
               "dataset.name=real", "dataset.set_name=real", "dataset.failures_per_scene=1",
               "dataset.splits={train: 0.0, val: 0.0, test: 1.0}", f"out_dir={data}"], tmp_path / "generate")
    manifest = json.loads((data / "manifest.json").read_text())
    assert manifest["splits"]["train"]["groups"] == 0 and manifest["splits"]["test"]["groups"] > 100
    cfg = _compose("evaluate", [f"ckpt={ckpt}", f"data.dir={data}", "data.calibration_split=null",
                                "metrics.cluster=log", "figures.enabled=false", *FAST], tmp_path / "run")
    m = evaluate(cfg)
    assert m["populations"]["all_plans"]["logs"] == 5 and m["cluster"] == "log"
    assert m["populations"]["candidates"]["plans"] == manifest["splits"]["test"]["samples"]
    assert (tmp_path / "run" / "table1.md").is_file()


def _test_logs(data: Path) -> list[str]:
    return [str(g.meta.get("log_id") or g.key) for g in read_groups(data, "test")]


def test_leave_one_log_out_folds_score_each_log_with_its_own_checkpoint(toy, ckpt, tmp_path):
    """``sparq.folds``: every log mapped to the same checkpoint scores exactly as ``ckpt=``; a
    log without a fold is refused naming it and the folds file."""
    logs = _test_logs(toy)
    folds = tmp_path / "folds.json"
    folds.write_text(json.dumps({"by_log": {log_id: str(ckpt) for log_id in logs}}))
    args = [f"data.dir={toy}", "data.calibration_split=null", "figures.enabled=false", "methods.rule_check=false",
            "methods.ignore_monitor=false", "methods.always_critical=false", *FAST, "methods.monte_carlo.draws=[]"]
    one = evaluate(_compose("evaluate", [f"ckpt={ckpt}", *args], tmp_path / "one"))
    by_log = evaluate(_compose("evaluate", [f"sparq.folds={folds}", *args], tmp_path / "folds"))
    assert by_log["ckpt"] == str(folds)
    # intervals over logs also give each log's own figures
    per_log = evaluate(_compose("evaluate", [f"sparq.folds={folds}", "metrics.cluster=log", *args], tmp_path / "logs"))
    rows = per_log["methods"]["SPARQ"]["all_plans"]["by_log"]
    assert sorted(rows) == sorted(logs) and sum(r["plans"] for r in rows.values()) == per_log["populations"]["all_plans"]["plans"]
    assert "by_log" not in by_log["methods"]["SPARQ"]["all_plans"]
    for pop in ("all_plans", "candidates"):
        assert by_log["methods"]["SPARQ"][pop]["confusion"] == one["methods"]["SPARQ"][pop]["confusion"]
    folds.write_text(json.dumps({"by_log": {log_id: str(ckpt) for log_id in logs[1:]}}))
    with pytest.raises(ValueError, match=f"no fold for log '{logs[0]}'") as e:
        evaluate(_compose("evaluate", [f"sparq.folds={folds}", *args], tmp_path / "short"))
    assert str(folds) in str(e.value)
    folds.write_text(json.dumps({"by_log": {logs[0]: str(tmp_path / "gone.ckpt")}}))
    with pytest.raises(ValueError, match="sparq.folds.*gone.ckpt, does not exist"):
        evaluate(_compose("evaluate", [f"sparq.folds={folds}", *args], tmp_path / "gone"))


def test_scorer_by_log_sends_each_sample_to_its_logs_scorer(toy):
    """The fold of a sample is chosen by its log, never by its position in the stream."""
    from sparq.evaluation.checkpoint_scorer import PlanScores
    from sparq.evaluation.methods import ScorerByLog, SparqMethod
    from sparq.evaluation.samples import samples_of

    class Constant:
        def __init__(self, cls: int):
            self.cls = cls

        def score(self, scene, report, plans):
            n = len(plans.mask)
            probs = np.zeros((n, 3))
            probs[:, self.cls] = 1.0
            return PlanScores(probs, np.full(n, self.cls))

    groups = list(read_groups(toy, "test"))
    logs = [str(g.meta.get("log_id") or g.key) for g in groups]
    method = SparqMethod(ScorerByLog({log_id: Constant(i % 3) for i, log_id in enumerate(logs)}, "folds.json"))
    for i, g in enumerate(groups):
        for s in samples_of(g, None):
            assert set(method.classify(s).classes.tolist()) == {i % 3}
