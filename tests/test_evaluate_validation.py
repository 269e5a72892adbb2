"""evaluate(cfg) refuses bad settings before loading anything, naming the key, the value and the
allowed range; calibrating the conformal threshold on the evaluated split needs an explicit
override, and the output then says so (metrics.json, table1.md, the console)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from model_data import write_dataset
from omegaconf import DictConfig, OmegaConf, open_dict

from sparq.config import ConfigError, load_conf
from sparq.evaluation.run import evaluate

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
# no checkpoint, no baseline, no figure: only "ignore the monitor" (or a stub SPARQ scorer) runs
CHEAP = ["methods.sparq=false", "methods.baselines=[]", "methods.ignore_monitor=true", "methods.always_critical=false",
         "figures.enabled=false", "metrics.replicates=20", "metrics.auroc_replicates=5", "runtime.warmup=0"]
WITH_STUB = ["ckpt=stub", "methods.sparq=true", "methods.ignore_monitor=false"]


class StubScorer:
    """A stand-in for SPARQ's scorer (``score(scene, report, plans)``): fixed pseudo-random
    probabilities per sample, so the conformal threshold runs without a trained model."""

    def score(self, scene: Any, report: np.ndarray, plans: Any) -> SimpleNamespace:
        rng = np.random.default_rng(int(abs(float(np.sum(report))) * 1e3) % 2**32)
        probs = rng.dirichlet(np.ones(3), size=len(plans.mask))
        return SimpleNamespace(probs=probs, classes=probs.argmax(axis=1))


def _compose(overrides: list[str], out: Path) -> DictConfig:
    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose("evaluate", overrides=overrides, return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    with open_dict(cfg):
        cfg.paths.root_dir = str(REPO)
        cfg.paths.output_dir = str(out)
    return cfg


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    """A small dataset (splits train, val, test) with the shipped rules in its manifest."""
    d = write_dataset(tmp_path_factory.mktemp("evalcheck"), {"train": 2, "val": 4, "test": 4},
                      groups_per_shard=4, failures=2, num_plans=16)
    m = json.loads((d / "manifest.json").read_text())
    m["config"] = {"planner": {"rules": OmegaConf.to_container(load_conf("planner/rules"))}}
    (d / "manifest.json").write_text(json.dumps(m))
    return d


# (override, key the error must name, text of the allowed range or the listed splits)
BAD = [
    ("data.split=nosuch", "data.split", "train, val, test"),
    ("data.calibration_split=nosuch", "data.calibration_split", "train, val, test"),
    ("data.max_scenes=0", "data.max_scenes", ">= 1"),
    ("data.max_scenes=-1", "data.max_scenes", ">= 1"),
    ("data.max_calibration_scenes=0", "data.max_calibration_scenes", ">= 1"),
    ("data.max_calibration_scenes=-1", "data.max_calibration_scenes", ">= 1"),
    ("data.failures_per_scene=0", "data.failures_per_scene", ">= 1"),
    ("metrics.replicates=-5", "metrics.replicates", ">= 1"),
    ("metrics.auroc_replicates=-1", "metrics.auroc_replicates", ">= 1"),
    ("metrics.confidence=1.5", "metrics.confidence", "(0, 1)"),
    ("runtime.threads=0", "runtime.threads", ">= 1"),
    ("runtime.warmup=-1", "runtime.warmup", ">= 0"),
    ("conformal.alpha=0.0", "conformal.alpha", "(0, 1)"),
    ("conformal.alpha=1.2", "conformal.alpha", "(0, 1)"),
    ("calibration.bins=0", "calibration.bins", ">= 1"),
    ("conformal.mode=nosuch", "conformal.mode", "all_critical"),
]


@pytest.mark.parametrize("override,key,allowed", BAD, ids=[b[0] for b in BAD])
def test_a_bad_setting_is_refused_naming_key_value_and_range(toy, tmp_path, override, key, allowed):
    value = override.split("=", 1)[1]
    cfg = _compose([f"data.dir={toy}", *CHEAP, override], tmp_path / "run")
    with pytest.raises(ConfigError) as err:
        evaluate(cfg)
    msg = str(err.value)
    assert err.value.key == key and msg.startswith(f"{key}:"), msg
    assert value in msg and allowed in msg, msg
    assert not (tmp_path / "run").exists()  # refused before anything is read or written


def test_calibrating_on_the_evaluated_split_is_refused(toy, tmp_path):
    cfg = _compose([f"data.dir={toy}", *CHEAP, *WITH_STUB, "data.split=test", "data.calibration_split=test"],
                   tmp_path / "run")
    with pytest.raises(ConfigError) as err:
        evaluate(cfg, scorer=StubScorer())
    assert err.value.key == "data.calibration_split"
    assert "'test' is the evaluated split" in str(err.value)
    assert "data.allow_calibration_on_evaluated_split=true" in str(err.value)


def test_the_override_is_stated_in_metrics_and_tables(toy, tmp_path, capsys, caplog):
    cfg = _compose([f"data.dir={toy}", *CHEAP, *WITH_STUB, "data.split=test", "data.calibration_split=test",
                    "data.allow_calibration_on_evaluated_split=true"], tmp_path)
    with caplog.at_level(logging.WARNING, logger="sparq.evaluation.run"):
        m = evaluate(cfg, scorer=StubScorer())
    said = "calibrated on the evaluated split 'test' (override"
    consequence = "the coverage guarantee does not hold"
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(said in w and consequence in w for w in warned), warned
    assert m["conformal"]["calibrated_on_evaluated_split"] is True and m["conformal"]["calibration_split"] == "test"
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["conformal"]["calibrated_on_evaluated_split"] is True
    md = (tmp_path / "table1.md").read_text().lower()
    assert said in md and consequence in md
    printed = capsys.readouterr().out.lower()
    assert said in printed and consequence in printed


def test_the_default_calibration_split_is_calib_and_a_dataset_without_one_is_refused(toy, tmp_path):
    """The toy dataset has no calib split: the default calibration is refused with the ways out."""
    cfg = _compose([f"data.dir={toy}", *CHEAP, *WITH_STUB], tmp_path / "out")
    assert cfg.data.calibration_split == "calib"
    with pytest.raises(ConfigError, match=r"data.calibration_split: 'calib' is not a split of .*train, val, test"):
        evaluate(cfg, scorer=StubScorer())
    assert not (tmp_path / "out").exists()


def test_calibrating_on_the_split_that_chose_the_checkpoint_is_refused_unless_told(toy, tmp_path, capsys):
    cfg = _compose([f"data.dir={toy}", *CHEAP, *WITH_STUB, "data.calibration_split=val"], tmp_path / "a")
    with pytest.raises(ConfigError, match=r"'val' is the split that chose the checkpoint \(data.selection_split\)"):
        evaluate(cfg, scorer=StubScorer())
    # trained on another dataset: its val is clean
    cfg = _compose([f"data.dir={toy}", *CHEAP, *WITH_STUB, "data.calibration_split=val", "data.selection_split=null"],
                   tmp_path / "b")
    assert evaluate(cfg, scorer=StubScorer())["conformal"]["calibrated_on_selection_split"] is False
    cfg = _compose([f"data.dir={toy}", *CHEAP, *WITH_STUB, "data.calibration_split=val",
                    "data.allow_calibration_on_selection_split=true"], tmp_path / "c")
    m = evaluate(cfg, scorer=StubScorer())
    assert m["conformal"]["calibrated_on_selection_split"] is True
    assert "split that chose the checkpoint 'val' (override)" in (tmp_path / "c" / "table1.md").read_text()
    assert "calibrated on the split that chose the checkpoint 'val'" in capsys.readouterr().out


def test_an_empty_calib_split_is_refused_with_the_ways_out(tmp_path):
    d = write_dataset(tmp_path / "ds", {"train": 2, "val": 2, "calib": 0, "test": 2}, groups_per_shard=2,
                      failures=1, num_plans=8)
    m = json.loads((d / "manifest.json").read_text())
    m["config"] = {"planner": {"rules": OmegaConf.to_container(load_conf("planner/rules"))}}
    m["splits"]["calib"] = {"groups": 0, "samples": 0}
    (d / "manifest.json").write_text(json.dumps(m))
    cfg = _compose([f"data.dir={d}", *CHEAP, *WITH_STUB], tmp_path / "out")
    with pytest.raises(ConfigError, match=r"split 'calib' of .* holds no scene: generate the dataset with a calib split"):
        evaluate(cfg, scorer=StubScorer())


def test_calibration_draws_report_the_spread_of_the_coverage(tmp_path):
    """conformal.draws splits the calib scenes into disjoint draws, each with its own threshold;
    every draw's coverage is a share of the test scenes, the summary their mean and range."""
    from sparq.evaluation.run import calibration_draws

    rng = np.random.default_rng(0)
    def scenes(n):
        p = [rng.random(10) for _ in range(n)]
        return p, [pp > 0.3 for pp in p]
    cal_p, cal_c = scenes(200)
    te_p, te_c = scenes(100)
    d = calibration_draws(cal_p, cal_c, te_p, te_c, 10, 0.05, "all_critical", 0)
    assert d["count"] == 10 and [r["scenes"] for r in d["per_draw"]] == [20] * 10
    v = [r["scenes_all_caught"] for r in d["per_draw"]]
    assert all(0.0 <= x <= 1.0 for x in v) and d["scenes_all_caught"]["min"] == min(v)
    assert d["scenes_all_caught"]["mean"] == pytest.approx(np.mean(v))
    with pytest.raises(ConfigError, match="conformal.draws: 300 draws need as many calibration scenes"):
        calibration_draws(cal_p, cal_c, te_p, te_c, 300, 0.05, "all_critical", 0)
