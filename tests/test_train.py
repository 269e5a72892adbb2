"""The Hydra training framework: every experiment and group option, resuming, DDP, multirun."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import hydra
import lightning as L
import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from model_data import RecordPredictions, write_dataset
from omegaconf import DictConfig, open_dict
from sklearn.metrics import f1_score

from sparq.config import ConfigError
from sparq.models.intervals import classification_report
from sparq.models.train import instantiate_group, train

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
EXPERIMENTS = sorted(p.stem for p in (CONF / "experiment").glob("*.yaml"))
RECORD = "+callbacks.record._target_=model_data.RecordPredictions"
ON_CPU = {"sparq_paper": ["trainer=cpu", "compile=false"]}  # what its GPU settings need to run here
SMALL = ["data.batch_size=4", "data.eval_batch_size=8", "data.num_workers=0", "data.plans_per_sample=16",
         "model.net.d_model=32", "model.net.num_heads=4"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("toy"), {"train": 6, "val": 2, "test": 2},
                         groups_per_shard=2, failures=2, num_plans=32)


def make_cfg(overrides: list[str], out: Path) -> DictConfig:
    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose("train", overrides=overrides, return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    with open_dict(cfg):
        cfg.paths.root_dir = str(REPO)
        cfg.paths.output_dir = str(out)
    return cfg


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_experiment_runs_fast_dev_run(experiment, dataset, tmp_path):
    on_cpu = ON_CPU.get(experiment, [])
    cfg = make_cfg([f"+experiment={experiment}", "+debug=fdr", f"data.dir={dataset}", *SMALL, *on_cpu, RECORD], tmp_path)
    value = train(cfg)
    # the returned value is the macro F1 of the validation plans, recomputed from the predictions
    pred, true = RecordPredictions.last.classes("val")
    assert len(true) > 0
    assert value == pytest.approx(f1_score(true, pred, average="macro"), abs=1e-6)


def test_experiments_set_what_they_promise(tmp_path):
    paper = make_cfg(["+experiment=sparq_paper"], tmp_path)
    assert paper.model.optimizer._target_ == "torch.optim.Adam" and paper.model.optimizer.lr == 2e-5
    assert paper.model.scheduler._target_.endswith("LinearLR") and paper.model.scheduler.end_factor == 0.0
    assert paper.trainer.max_epochs == 25 and paper.data.batch_size == 256
    assert paper.trainer.accelerator == "gpu" and paper.trainer.precision == "bf16-mixed" and paper.compile is True
    assert paper.data.num_workers == 8 and paper.data.pin_memory is True and paper.data.dir.endswith("/paper")
    on_cpu = make_cfg(["+experiment=sparq_paper", *ON_CPU["sparq_paper"]], tmp_path)
    assert on_cpu.trainer.accelerator == "cpu" and on_cpu.compile is False
    ref = make_cfg(["+experiment=cpu_reference"], tmp_path)
    assert ref.data.dir.endswith("/paper") and ref.trainer.accelerator == "cpu" and ref.compile is False
    assert ref.data.train_batches_per_epoch * ref.trainer.max_epochs == 4800 and ref.callbacks.early_stopping is None
    assert ref.data.test_failures_per_scene == 2 and ref.data.test_shards is None  # every test scene
    att = make_cfg(["+experiment=ablation_attention"], tmp_path)
    assert att.hydra.mode.name == "MULTIRUN" and att.hydra.sweeper.params["model/backbone"] == "axial,full"
    head = make_cfg(["+experiment=ablation_head"], tmp_path)
    assert head.hydra.sweeper.params["model/head"] == "classification,regression"
    inputs = make_cfg(["+experiment=[quickstart,ablation_inputs]"], tmp_path)
    assert inputs.hydra.sweeper.params["+model/inputs"] == "paper,rules,rules_effect,rules_collision"
    assert inputs.model.net.d_model == 64  # the recipe listed first stays
    for variant, head_name, base_score in (("paper", "classification", "none"), ("rules", "classification", "rules"),
                                           ("rules_effect", "effect", "rules"), ("rules_collision", "collision", "rules")):
        v = make_cfg(["+experiment=quickstart", f"+model/inputs={variant}"], tmp_path)
        assert (v.model.head.name, v.model.features.base_score) == (head_name, base_score)
        assert list(v.model.head.class_weights) == [1.0, 1.5, 3.5]  # the recipe's weights reach every head
    base = make_cfg([], tmp_path)
    assert "experiment" not in base and base.logger.wandb.offline is True and "csv" in base.logger


def _toy_batch(dataset: Path, cfg: DictConfig) -> dict:
    dm = hydra.utils.instantiate(cfg.data)
    return next(iter(dm.val_dataloader()))


@pytest.mark.parametrize("backbone", sorted(p.stem for p in (CONF / "model" / "backbone").glob("*.yaml")))
@pytest.mark.parametrize("head", sorted(p.stem for p in (CONF / "model" / "head").glob("*.yaml")))
def test_model_options_instantiate_and_run(backbone, head, dataset, tmp_path):
    base = ["model.features.base_score=rules"] if head in ("effect", "collision") else []  # they compose with it
    cfg = make_cfg([f"model/backbone={backbone}", f"model/head={head}", f"data.dir={dataset}", *base, *SMALL], tmp_path)
    model = hydra.utils.instantiate(cfg.model)
    batch = _toy_batch(dataset, cfg)
    out = model(batch)
    assert out.shape[:2] == batch["plans"].shape[:2] and torch.isfinite(out).all()
    cls, probs = model.predict_plans(batch)
    assert ((cls >= 0) & (cls <= 2)).all() and torch.allclose(probs.sum(-1), torch.ones(()))


# What each trainer option promises: (accelerator, devices, precision, strategy, DDP settings).
# GPU options are checked on a CPU by instantiating them with the accelerator (and the device
# count, which a CPU cannot honour for "all GPUs") swapped to the CPU: everything else is theirs.
TRAINER_OPTIONS = {
    "cpu": ("cpu", 1, "32-true", "SingleDeviceStrategy", None),
    "default": ("cpu", 1, "32-true", "SingleDeviceStrategy", None),
    "gpu": ("gpu", 1, "bf16-mixed", "SingleDeviceStrategy", None),
    "ddp": ("gpu", -1, "bf16-mixed", "DDPStrategy", None),
    "ddp_cpu": ("cpu", 2, "32-true", "DDPStrategy", "gloo"),
}


def test_every_trainer_option_is_listed():
    assert sorted(TRAINER_OPTIONS) == sorted(p.stem for p in (CONF / "trainer").glob("*.yaml"))


@pytest.mark.parametrize("trainer", sorted(TRAINER_OPTIONS))
def test_trainer_options(trainer, tmp_path):
    accelerator, devices, precision, strategy, backend = TRAINER_OPTIONS[trainer]
    cfg = make_cfg([f"trainer={trainer}", "logger=none"], tmp_path)
    assert cfg.trainer.accelerator == accelerator and cfg.trainer.devices == devices
    assert cfg.trainer.precision == precision  # (Lightning turns 16-mixed into bf16-mixed on a CPU)
    on_cpu = {"accelerator": "cpu", "devices": 2 if strategy == "DDPStrategy" else 1} if accelerator == "gpu" else {}
    t = hydra.utils.instantiate(cfg.trainer, logger=False, enable_checkpointing=False, **on_cpu)
    assert type(t.accelerator).__name__ == "CPUAccelerator"
    assert t.num_devices == (devices if not on_cpu else on_cpu["devices"])
    assert t.precision == precision and type(t.strategy).__name__ == strategy
    assert t.max_epochs == 10 and t.gradient_clip_val == 1.0  # trainer/default.yaml, shared by all
    if strategy == "DDPStrategy":
        # evaluation shards are split unevenly across ranks: no per-step collective may run
        assert t.strategy._ddp_kwargs == {"forward_sync_buffers": False, "find_unused_parameters": False}
        if backend:
            assert t.strategy._process_group_backend == backend


# The objects each option of the logger and callbacks groups builds (class names, sorted).
GROUP_OPTIONS = {
    "logger": {"csv": ["CSVLogger"], "none": [], "wandb": ["CSVLogger", "WandbLogger"]},
    "callbacks": {
        "default": sorted(["ModelCheckpoint", "ModelCheckpoint", "EarlyStopping", "LearningRateMonitor",
                           "TQDMProgressBar", "PlotValidationScenes", "WandbCheckpointArtifacts", "DataThroughput", "ExportMonitorBundle"]),
        "minimal": ["ModelCheckpoint", "ModelCheckpoint", "TQDMProgressBar"],
    },
}


@pytest.mark.parametrize("group,options", [
    ("logger", sorted(p.stem for p in (CONF / "logger").glob("*.yaml"))),
    ("callbacks", sorted(p.stem for p in (CONF / "callbacks").glob("*.yaml"))),
    ("data", sorted(p.stem for p in (CONF / "data").glob("*.yaml"))),
])
def test_group_options_instantiate(group, options, dataset, tmp_path):
    for option in options:
        cfg = make_cfg([f"{group}={option}", f"data.dir={dataset}"], tmp_path)
        node = cfg[group]
        if group == "data":
            assert hydra.utils.instantiate(node).batches_per_epoch(1) >= 1
            continue
        objs = [hydra.utils.instantiate(v) for v in (node or {}).values() if v is not None]
        assert sorted(type(o).__name__ for o in objs) == GROUP_OPTIONS[group][option], option
        for o in objs:
            if type(o).__name__ in ("ModelCheckpoint", "EarlyStopping") and o.monitor is not None:
                assert o.monitor == "val/f1_macro" and o.mode == "max"  # the optimised metric
            if type(o).__name__ == "ModelCheckpoint":
                assert Path(o.dirpath) == tmp_path / "checkpoints"
            if type(o).__name__ == "CSVLogger":
                assert Path(o.save_dir) == tmp_path


@pytest.mark.parametrize("group,overrides", [
    ("data", []), ("trainer", []), ("callbacks", ["callbacks=default"]), ("callbacks", ["callbacks=minimal"]),
    ("logger", ["logger=csv"]), ("logger", ["logger=wandb"]), ("model.optimizer", []), ("model.scheduler", []),
])
def test_a_mistyped_key_in_an_instantiated_group_is_refused_naming_it(group, overrides, dataset, tmp_path):
    """The groups Hydra instantiates (no library reader of their own) refuse an unknown key in
    every object they build, naming the key and the node it sits in."""
    from omegaconf import OmegaConf

    cfg = make_cfg([*overrides, f"data.dir={dataset}"], tmp_path)
    node = OmegaConf.select(cfg, group)
    # the group's own node, or each object of a group of objects (callbacks, loggers)
    paths = [group] if "_target_" in node else [f"{group}.{k}" for k, v in node.items() if v is not None]
    assert paths, group
    for path in paths:
        cfg = make_cfg([*overrides, f"data.dir={dataset}"], tmp_path)
        keys = sorted(k for k in OmegaConf.select(cfg, path) if not k.startswith("_"))
        first = keys[0] if keys else "option"  # an object configured by its target alone
        with open_dict(cfg):
            OmegaConf.update(cfg, f"{path}.{first}x", 1, force_add=True)
        target = OmegaConf.select(cfg, path)
        partial = "model." in path  # optimizer and scheduler are partials, called with the model's parameters
        with pytest.raises(Exception) as e:
            made = instantiate_group({path.split(".")[1]: target}, group)[0] if group in ("callbacks", "logger") \
                else hydra.utils.instantiate(target)
            if partial:
                made([torch.nn.Parameter(torch.zeros(1))]) if path.endswith("optimizer") else \
                    made(torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=0.1))
        text = str(e.value)
        assert f"{first}x" in text, (path, text[:300])
        assert partial or f"full_key: {path}" in text or text.startswith(f"{path}.{first}x: "), (path, text[:300])


@pytest.mark.parametrize("debug", sorted(p.stem for p in (CONF / "debug").glob("*.yaml")))
def test_debug_options_compose(debug, tmp_path):
    cfg = make_cfg([f"+debug={debug}"], tmp_path)
    assert cfg.task_name == "debug" and cfg.data.num_workers == 0 and "wandb" not in cfg.logger


def test_hparams_search_composes(tmp_path):
    cfg = make_cfg(["+hparams_search=optuna"], tmp_path)  # the sweeper comes with the dev extras
    assert cfg.hydra.sweeper._target_.endswith("OptunaSweeper")
    assert cfg.hydra.sweeper.direction == "maximize" and cfg.optimized_metric == "val/f1_macro"


def test_optuna_sweep_runs_trials_and_reports_the_best(dataset, tmp_path):
    import csv

    import yaml

    _run(["+experiment=quickstart", "+hparams_search=optuna", "hydra.sweeper.n_trials=2", "+debug=limit",
          f"data.dir={dataset}", "data.train_batches_per_epoch=1", "trainer.max_epochs=1", "test=false",
          "callbacks.plot_scenes=null", f"hydra.sweep.dir={tmp_path}", *SMALL[:-2]], tmp_path)
    values, params = [], []
    for job in (tmp_path / "0", tmp_path / "1"):
        rows = list(csv.DictReader((job / "csv" / "version_0" / "metrics.csv").open()))
        values.append([float(r["val/f1_macro"]) for r in rows if r.get("val/f1_macro")][-1])
        params.append(yaml.safe_load((job / ".hydra" / "overrides.yaml").read_text()))
    result = yaml.safe_load((tmp_path / "optimization_results.yaml").read_text())
    assert result["best_value"] == pytest.approx(max(values), abs=1e-6)  # direction: maximize
    best = params[int(max(range(2), key=lambda i: values[i]))]
    assert {f"{k}={v}" for k, v in result["best_params"].items()} <= set(best)
    assert 1e-4 <= result["best_params"]["model.optimizer.lr"] <= 3e-3
    assert result["best_params"]["model.net.d_model"] in (32, 64, 128)


def test_resuming_from_last_checkpoint_continues_the_step_count(dataset, tmp_path):
    common = [f"data.dir={dataset}", "data.train_batches_per_epoch=2", "logger=csv", "callbacks=minimal",
              "trainer.num_sanity_val_steps=0", "test=false", *SMALL]
    train(make_cfg([*common, "trainer.max_epochs=1"], tmp_path / "a"))
    last = tmp_path / "a" / "checkpoints" / "last.ckpt"
    assert torch.load(last, weights_only=False)["global_step"] == 2
    train(make_cfg([*common, "trainer.max_epochs=2", f"ckpt_path={last}"], tmp_path / "b"))
    resumed = torch.load(tmp_path / "b" / "checkpoints" / "last.ckpt", weights_only=False)
    assert resumed["global_step"] == 4 and resumed["epoch"] == 1


def test_ddp_inside_a_multirun_is_refused(tmp_path):
    cfg = make_cfg(["trainer=ddp_cpu", "hydra.mode=MULTIRUN"], tmp_path)
    with pytest.raises(ConfigError, match="trainer.strategy"):
        train(cfg)


def _run(args: list[str], out: Path, env: dict | None = None, timeout: int = 300) -> subprocess.CompletedProcess:
    e = {**os.environ, "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1", **(env or {})}
    r = subprocess.run([sys.executable, "train.py", *args], cwd=REPO, env=e, capture_output=True, text=True,
                       timeout=timeout)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r


def test_command_line_run_prints_the_test_table(dataset, tmp_path):
    r = _run(["+experiment=quickstart", "+debug=fdr", f"data.dir={dataset}", f"hydra.run.dir={tmp_path}", *SMALL],
             tmp_path)
    assert "test metrics        all plans   candidates" in r.stdout and "recall critical" in r.stdout


@pytest.mark.slow
def test_ddp_cpu_ranks_see_the_same_number_of_batches(dataset, tmp_path):
    _run(["trainer=ddp_cpu", f"data.dir={dataset}", "data.train_batches_per_epoch=3", "trainer.max_epochs=2",
          "logger=csv", "callbacks.plot_scenes=null", f"hydra.run.dir={tmp_path}", *SMALL], tmp_path)
    stats = [json.loads((tmp_path / f"throughput_rank{r}.json").read_text()) for r in (0, 1)]
    assert [[e["batches"] for e in s] for s in stats] == [[3, 3], [3, 3]]
    assert (tmp_path / "checkpoints" / "last.ckpt").is_file()


@pytest.mark.slow
def test_multirun_jobs_get_their_own_folder_and_wandb_run(dataset, tmp_path):
    _run(["+experiment=ablation_attention", "+debug=limit", "logger=wandb", f"data.dir={dataset}",
          "data.train_batches_per_epoch=1", "trainer.max_epochs=1", "callbacks.plot_scenes=null",
          f"hydra.sweep.dir={tmp_path}", *SMALL], tmp_path, env={"WANDB_MODE": "offline"}, timeout=500)
    runs = sorted(tmp_path.glob("*/wandb/offline-run-*"))
    assert len(runs) == 2 and runs[0].parent.parent != runs[1].parent.parent
    backbones = sorted((p / ".hydra" / "overrides.yaml").read_text().split("model/backbone=")[1].split()[0]
                       for p in (tmp_path / "0", tmp_path / "1"))
    assert backbones == ["axial", "full"]


class _Losses(L.Callback):
    """Records the loss of every training step; raises after step ``crash_at`` (a killed run:
    Lightning runs checkpoint callbacks last, so last.ckpt holds the step before)."""

    def __init__(self, crash_at: int | None = None):
        self.losses: dict[int, float] = {}
        self.crash_at = crash_at

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.losses[trainer.global_step] = float(outputs["loss"])
        if trainer.global_step == self.crash_at:
            raise RuntimeError("killed")


def _fit(dataset: Path, out: Path, max_steps: int, crash_at: int | None = None, ckpt: Path | None = None,
         workers: int = 2) -> dict[int, float]:
    from lightning.pytorch.callbacks import ModelCheckpoint

    cfg = make_cfg([f"data.dir={dataset}", "data.train_batches_per_epoch=3", *SMALL, f"data.num_workers={workers}"], out)
    L.seed_everything(0)
    rec = _Losses(crash_at)
    last = ModelCheckpoint(dirpath=out / "checkpoints", filename="last", every_n_train_steps=1, monitor=None,
                           enable_version_counter=False)
    trainer = L.Trainer(max_steps=max_steps, callbacks=[last, rec], logger=False, enable_progress_bar=False,
                        num_sanity_val_steps=0, limit_val_batches=0, accelerator="cpu", enable_model_summary=False)
    try:
        trainer.fit(hydra.utils.instantiate(cfg.model), datamodule=hydra.utils.instantiate(cfg.data),
                    ckpt_path=str(ckpt) if ckpt else None)
    except RuntimeError as e:
        assert "killed" in str(e)
    return rec.losses


def test_resume_mid_epoch_continues_the_data_stream_exactly(dataset, tmp_path):
    """Killed in step 5, so last.ckpt holds step 4 (batch 1 of epoch 2, 3 batches per epoch, 2
    loader workers): the resumed run's losses of steps 5..7 (the rest of epoch 2, then epoch 3)
    equal the uninterrupted run's."""
    full = _fit(dataset, tmp_path / "full", 7)
    _fit(dataset, tmp_path / "killed", 7, crash_at=5)
    resumed = _fit(dataset, tmp_path / "resumed", 7, ckpt=tmp_path / "killed" / "checkpoints" / "last.ckpt")
    assert sorted(resumed) == [5, 6, 7]
    assert resumed == pytest.approx({k: full[k] for k in resumed}, abs=1e-6)
    assert len(set(round(v, 6) for v in full.values())) == len(full)  # not a constant stream


def test_a_checkpoint_that_does_not_fit_or_is_truncated_is_refused_naming_it(dataset, tmp_path):
    cfg = make_cfg([f"data.dir={dataset}", *SMALL], tmp_path)
    model = hydra.utils.instantiate(cfg.model)
    ckpt = tmp_path / "small.ckpt"
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": dict(model.hparams)}, ckpt)
    bigger = make_cfg([f"data.dir={dataset}", *SMALL, "model.net.d_model=64", f"ckpt_path={ckpt}"], tmp_path)
    with pytest.raises(ConfigError, match=r"small.ckpt does not fit the model config \(model.net.d_model: 32 in the "
                                          r"checkpoint, 64 in the config"):
        train(bigger)
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(ckpt.read_bytes()[:2000])
    with pytest.raises(ConfigError, match="cut.ckpt: unreadable checkpoint"):
        train(make_cfg([f"data.dir={dataset}", *SMALL, f"ckpt_path={cut}"], tmp_path))


def _predict(model, loader) -> tuple[np.ndarray, np.ndarray]:
    model.eval()
    cls, probs = [], []
    for batch in loader:
        c, p = model.predict_plans(batch)
        cls.append(c[batch["plans_mask"]].numpy())
        probs.append(p[batch["plans_mask"]].numpy())
    return np.concatenate(cls), np.concatenate(probs)


def test_checkpoint_round_trip_best_checkpoint_tested_and_a_test_only_run(dataset, tmp_path):
    from sparq.models.module import SparqModule

    common = [f"data.dir={dataset}", "data.train_batches_per_epoch=2", "logger=csv", "callbacks=minimal",
              "trainer.num_sanity_val_steps=0", "model.optimizer.lr=0.02", *SMALL, RECORD]
    train(make_cfg([*common, "trainer.max_epochs=3"], tmp_path / "fit"))
    tested_cls = np.concatenate([c for c, _ in RecordPredictions.last.seen["test"]])
    tested_probs = np.concatenate(RecordPredictions.last.probs["test"])
    ckpts = tmp_path / "fit" / "checkpoints"
    (best,) = [p for p in ckpts.glob("epoch_*.ckpt")]
    last = torch.load(ckpts / "last.ckpt", weights_only=False)
    state = torch.load(best, weights_only=False)
    assert state["epoch"] < last["epoch"]  # the best is not the last epoch: testing the last would differ
    import csv
    rows = list(csv.DictReader((tmp_path / "fit" / "csv" / "version_0" / "metrics.csv").open()))
    f1 = {int(r["epoch"]): float(r["val/f1_macro"]) for r in rows if r.get("val/f1_macro")}
    assert state["epoch"] == max(f1, key=lambda e: (f1[e], -e))  # the first epoch of the best val F1
    # load_from_checkpoint rebuilds the model from the checkpoint alone and predicts what trainer.test saw
    model = SparqModule.load_from_checkpoint(best)
    dm = hydra.utils.instantiate(make_cfg(common, tmp_path / "x").data)
    cls, probs = _predict(model, dm.test_dataloader())
    np.testing.assert_array_equal(cls, tested_cls)
    np.testing.assert_allclose(probs, tested_probs, atol=1e-6)
    last_model = SparqModule.load_from_checkpoint(ckpts / "last.ckpt")
    assert not np.allclose(_predict(last_model, dm.test_dataloader())[1], tested_probs, atol=1e-4)
    # a test-only run of the best checkpoint: no fitting, the same predictions, no error
    assert train(make_cfg([*common, "train=false", f"ckpt_path={best}"], tmp_path / "test_only")) is None
    np.testing.assert_array_equal(np.concatenate([c for c, _ in RecordPredictions.last.seen["test"]]), tested_cls)
    assert not (tmp_path / "test_only" / "checkpoints").exists()
    # the test metrics carry 95 % intervals over the test scenes, as the evaluation computes them
    pred, true = RecordPredictions.last.classes("test")
    scenes = np.concatenate(RecordPredictions.last.scenes["test"])
    ref = classification_report(true, pred, scenes, replicates=1000, confidence=0.95, seed=0)
    saved = json.loads((tmp_path / "test_only" / "test_metrics.json").read_text())
    assert saved["test/scenes"] == len(set(scenes)) == 2
    for name, key in (("f1_macro", "f1_macro"), ("balanced_accuracy", "acc_balanced"), ("recall_critical", "recall_critical")):
        assert saved[f"test/{key}"] == pytest.approx(ref[name].value, abs=1e-5)
        assert (saved[f"test/ci/{key}_low"], saved[f"test/ci/{key}_high"]) == pytest.approx((ref[name].low, ref[name].high))


def test_extra_train_datasets_from_the_command_line(dataset, tmp_path):
    """``data.extra_train`` as a user types it reaches the data module: the extra dataset's
    shards join training with their share, validation stays data.dir's."""
    extra = write_dataset(tmp_path / "extra", {"train": 4}, groups_per_shard=2, failures=2, num_plans=32)
    cfg = make_cfg([f"data.dir={dataset}", f"data.extra_train=[{{dir: {extra}, share: 0.4}}]"], tmp_path)
    dm = hydra.utils.instantiate(cfg.data)
    train = dm.entries("train")
    assert sorted({e["source"] for e in train}) == [0, 1] and len(train) == 5
    assert all(e["source"] == 0 for e in dm.entries("val"))
    w = {e["source"]: 0.0 for e in train}
    for e, p in zip(train, dm.train_weights()):
        w[e["source"]] += p * e["num_samples"]
    assert w[1] / sum(w.values()) == pytest.approx(0.4)
    assert make_cfg([], tmp_path).data.extra_train == []
