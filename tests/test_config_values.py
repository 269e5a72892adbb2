"""Config values of the wrong type, fractional counts and unusable inputs are refused naming the
key or the file (behaviour of the entry points, whatever reads the config)."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_generate import SMALL, make_cfg

from sparq.config import ConfigError, load_conf
from sparq.dataset.generate import generate

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("override,match", [
    ("dataset.num_scenes=2.7", r"dataset.num_scenes: must be a whole number, got 2.7"),
    ("dataset.num_scenes=abc", r"dataset.num_scenes: must be a whole number, got 'abc'"),
    ("dataset.failures_per_scene=1.5", r"dataset.failures_per_scene"),
    ("dataset.scenes_per_shard=x", r"dataset.scenes_per_shard"),
    ("dataset.set_name=../x", r"dataset.set_name: must be alphanumeric"),
    ("dataset.splits.val=abc", r"dataset.splits.val"),
    ("+dataset.failures_per_scen=3", r"^dataset.failures_per_scen: unknown key"),  # mistyped keys
    ("+dataset.splits.tran=0.9", r"^dataset.splits.tran: unknown key"),
    ("dataset.sets=[{name: a, num_scenes: 4, failures_per_scene: 1, scene: 2}]", r"^dataset.sets\[0\].scene: unknown key"),
])
def test_bad_dataset_values_are_refused_naming_the_key(tmp_path, override, match):
    with pytest.raises(ConfigError, match=match):
        generate(make_cfg(tmp_path, *SMALL, override))
    assert not (tmp_path / "jobs" / "config.yaml").exists()  # a refused config claims nothing


def test_a_dataset_too_small_for_its_splits_is_refused(tmp_path):
    with pytest.raises(ConfigError, match=r"dataset.num_scenes.*too few.*\['val', 'test'\] would be empty"):
        generate(make_cfg(tmp_path, "dataset.num_scenes=5", "dataset.failures_per_scene=1"))


@pytest.mark.parametrize("key,value", [("batch_size", "abc"), ("batch_size", 2.5), ("num_workers", "two"),
                                       ("train_batches_per_epoch", 1.5), ("shuffle_buffer", "x")])
def test_bad_data_values_are_refused_naming_the_key(tmp_path, key, value):
    from datamodules import SparqDataModule

    with pytest.raises(ConfigError, match=f"data.{key}:"):
        SparqDataModule(str(tmp_path), load_conf("model/features/default"), **{key: value})


def test_generate_works_with_wds_secure(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO), "WDS_SECURE": "1"}
    r = subprocess.run([sys.executable, str(REPO / "generate.py"), f"out_dir={tmp_path / 'ds'}", "dataset.progress=false",
                        f"hydra.run.dir={tmp_path / 'run'}", "dataset.num_scenes=4", "dataset.failures_per_scene=1",
                        "dataset.scenes_per_shard=2", "dataset.splits.train=1.0", "dataset.splits.val=0.0",
                        "dataset.splits.test=0.0"], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "ds" / "manifest.json").is_file()


def test_a_log_whose_ego_is_all_nan_is_named(tmp_path, scenarionet_dir):
    from sparq.scenes.scenarionet.reader import load_pickle

    src = sorted(scenarionet_dir.glob("*.pkl"))[0]
    d = load_pickle(src)
    ego = d["tracks"][str(d["metadata"]["sdc_id"])]["state"]
    ego["position"] = np.full_like(np.asarray(ego["position"], dtype=np.float64), np.nan)
    bad = tmp_path / "nan_ego.pkl"
    bad.write_bytes(pickle.dumps(d))
    with pytest.raises(ConfigError, match=r"generator.paths.*no usable scene in 1 file.*ego_invalid"):
        generate(make_cfg(tmp_path / "out", "generator=scenarionet", f"generator.paths=[{bad}]",
                          "dataset.num_scenes=null"))
