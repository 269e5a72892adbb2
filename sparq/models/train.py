"""Training entry point behind ``python train.py`` (everything is chosen by the Hydra config).

:func:`train` builds the DataModule, model, callbacks, loggers and trainer from ``cfg``, fits
(resuming from ``cfg.ckpt_path`` when given), tests the best checkpoint, prints the test
metrics table and returns the value of ``cfg.optimized_metric`` for hyper-parameter sweepers.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import hydra
import lightning as L
import torch
from lightning.pytorch.loggers import Logger, WandbLogger
from omegaconf import DictConfig, OmegaConf

from sparq.config import ConfigError
from sparq.dataset.shards import atomic_write_text
from sparq.planning.reward import CLASS_NAMES

log = logging.getLogger(__name__)


def instantiate_group(group: DictConfig | None, path: str) -> list[Any]:
    """Instantiate every entry of a ``{name: {_target_: ...}}`` group at config key ``path``
    (``callbacks``, ``logger``; null entries are skipped)."""
    made = []
    for name, c in (group or {}).items():
        if isinstance(c, Mapping) and "_target_" in c:
            _refuse_unknown_wandb_keys(c, f"{path}.{name}")
            made.append(hydra.utils.instantiate(c))
    return made


def _refuse_unknown_wandb_keys(node: Mapping[str, Any], path: str) -> None:
    """``WandbLogger`` hands keyword arguments it does not know to ``wandb.init``, and only at the
    first log, so a mistyped key would pass instantiation: check the keys against both."""
    target = hydra.utils.get_class(node["_target_"])
    if isinstance(target, type) and issubclass(target, WandbLogger):
        import inspect

        import wandb

        known = {*inspect.signature(target.__init__).parameters, *inspect.signature(wandb.init).parameters}
        for key in (k for k in node if not str(k).startswith("_") and k not in known):
            raise ConfigError(f"{path}.{key}: unknown key of {target.__name__} and wandb.init")


def _check(cfg: DictConfig) -> None:
    try:
        from hydra.core.hydra_config import HydraConfig

        mode = HydraConfig.get().mode.name if HydraConfig.initialized() else "RUN"
    except Exception:  # noqa: BLE001 - outside a Hydra job
        mode = "RUN"
    strategy = cfg.trainer.get("strategy", "auto")
    strategy = str(strategy.get("_target_", "")).lower() if OmegaConf.is_dict(strategy) else str(strategy)
    if mode == "MULTIRUN" and "ddp" in strategy:
        raise ConfigError("DDP inside a multirun relaunches the whole sweep; run DDP jobs one at a time",
                          key="trainer.strategy")
    if cfg.get("optimized_metric") is not None and not str(cfg.optimized_metric).startswith(("val/", "test/")):
        raise ConfigError(f"expected a val/ or test/ metric, got {cfg.optimized_metric!r}", key="optimized_metric")


def _flat(d: Any, prefix: str) -> dict[str, Any]:
    if isinstance(d, Mapping):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}.{k}"))
        return out
    return {prefix: d}


def check_checkpoint(path: str | Path, model: L.LightningModule) -> None:
    """Refuse, before training starts, a checkpoint that cannot be read (naming the file) or
    that does not fit ``model`` (naming the model config key, else the tensor, that differs)."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - any failure is an unusable checkpoint
        raise ConfigError(f"ckpt_path: {path}: unreadable checkpoint, truncated or not a checkpoint "
                          f"({type(e).__name__}: {e})") from e
    if not isinstance(ckpt, Mapping) or "state_dict" not in ckpt:
        raise ConfigError(f"ckpt_path: {path}: not a Lightning checkpoint (no 'state_dict')")
    saved = ckpt.get("hyper_parameters") or {}
    for part in ("net", "backbone", "head", "features"):
        if part not in saved or part not in model.hparams:
            continue
        old, new = _flat(saved[part], f"model.{part}"), _flat(model.hparams[part], f"model.{part}")
        diff = sorted(k for k in old.keys() | new.keys() if old.get(k, "<absent>") != new.get(k, "<absent>"))
        if diff:
            shown = ", ".join(f"{k}: {old.get(k, '<absent>')!r} in the checkpoint, {new.get(k, '<absent>')!r} in "
                              "the config" for k in diff[:4])
            raise ConfigError(f"ckpt_path: {path} does not fit the model config ({shown})")
    mine = model.state_dict()
    for name, t in ckpt["state_dict"].items():
        if name in mine and tuple(mine[name].shape) != tuple(t.shape):
            raise ConfigError(f"ckpt_path: {path}: tensor {name} has shape {tuple(t.shape)} in the "
                              f"checkpoint, {tuple(mine[name].shape)} in the model")


def metrics_table(metrics: Mapping[str, Any], stage: str = "test") -> str:
    """The stage's headline metrics as a text table (all valid plans and candidate plans)."""
    def val(key: str) -> str:
        v = metrics.get(key)
        return "   -  " if v is None else f"{float(v):6.3f}"

    rows = [("acc (plain)", "acc"), ("acc (balanced)", "acc_balanced"), ("precision (macro)", "precision_macro"),
            ("recall (macro)", "recall_macro"), ("F1 (macro)", "f1_macro"), ("AUROC (macro)", "auroc_macro")]
    for c in CLASS_NAMES:
        rows += [(f"precision {c}", f"precision_{c}"), (f"recall {c}", f"recall_{c}"), (f"F1 {c}", f"f1_{c}")]
    def interval(key: str) -> str:
        lo, hi = metrics.get(f"{stage}/ci/{key}_low"), metrics.get(f"{stage}/ci/{key}_high")
        return "" if lo is None or hi is None else f"   [{float(lo):.3f}, {float(hi):.3f}]"

    scenes = metrics.get(f"{stage}/scenes")
    head = f"   95 % interval ({int(float(scenes))} scenes)" if scenes is not None else ""
    lines = [f"{stage} metrics        all plans   candidates{head}", "-" * (42 + len(head))]
    lines += [f"{name:<20} {val(f'{stage}/{k}'):>9}   {val(f'{stage}/cand/{k}'):>9}{interval(k)}" for name, k in rows]
    cm = [[metrics.get(f"{stage}/cm/{t}_as_{p}") for p in CLASS_NAMES] for t in CLASS_NAMES]
    if all(v is not None for r in cm for v in r):
        lines += ["", "confusion (rows true, columns predicted): " + " / ".join(CLASS_NAMES)]
        lines += [f"  {t:<9}" + "".join(f"{int(float(v)):>10d}" for v in r) for t, r in zip(CLASS_NAMES, cm)]
    return "\n".join(lines)


def train(cfg: DictConfig) -> float | None:
    """Fit and test the model described by ``cfg``; returns ``cfg.optimized_metric`` (None in a
    test-only run, ``train=false``, when it is a validation metric)."""
    _check(cfg)
    if cfg.get("seed") is not None:
        L.seed_everything(int(cfg.seed), workers=True)
    datamodule: L.LightningDataModule = hydra.utils.instantiate(cfg.data)
    model: L.LightningModule = hydra.utils.instantiate(cfg.model)
    if cfg.get("ckpt_path"):
        check_checkpoint(cfg.ckpt_path, model)
    callbacks = instantiate_group(cfg.get("callbacks"), "callbacks")
    loggers: list[Logger] = instantiate_group(cfg.get("logger"), "logger")
    trainer: L.Trainer = hydra.utils.instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False)
    try:
        hparams = {k: OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v
                   for k, v in cfg.items() if k != "hydra"}  # (the hydra node is there in tests only)
        for lg in trainer.loggers:
            lg.log_hyperparams(hparams)
        metric_dict: dict[str, float] = {}
        if cfg.get("train", True):
            fitted = torch.compile(model, dynamic=True) if cfg.get("compile") else model  # Lightning unwraps it
            trainer.fit(fitted, datamodule=datamodule, ckpt_path=cfg.get("ckpt_path"))
            metric_dict.update({k: float(v) for k, v in trainer.callback_metrics.items()})
        if cfg.get("test", True):
            best = trainer.checkpoint_callback.best_model_path if trainer.checkpoint_callback else ""
            ckpt = best if best and Path(best).is_file() else (None if cfg.get("train", True) else cfg.get("ckpt_path"))
            if ckpt is None and not cfg.get("train", True):
                log.warning("testing an untrained model (no ckpt_path)")
            trainer.test(model, datamodule=datamodule, ckpt_path=ckpt)
            metric_dict.update({k: float(v) for k, v in trainer.callback_metrics.items()})
            if trainer.is_global_zero:
                print(metrics_table(metric_dict, "test"), flush=True)
                tested = {k: v for k, v in metric_dict.items() if k.startswith("test/")}
                out = Path(cfg.paths.output_dir) / "test_metrics.json"
                out.parent.mkdir(parents=True, exist_ok=True)
                atomic_write_text(out, json.dumps({"ckpt": str(ckpt or ""), **tested}, indent=1, sort_keys=True))
                log.info("test metrics: %s", out)
        name = cfg.get("optimized_metric")
        if name is None:
            return None
        if name not in metric_dict and not cfg.get("train", True) and str(name).startswith("val/"):
            log.info("test-only run: %s is a validation metric and there was no validation; returning None", name)
            return None
        if name not in metric_dict:
            raise ConfigError(f"{name!r} was not logged "
                              f"(logged: {sorted(k for k in metric_dict if k.startswith('val/'))[:8]} ...)",
                              key="optimized_metric")
        return metric_dict[name]
    finally:
        if any(isinstance(lg, WandbLogger) for lg in trainer.loggers):
            import wandb

            wandb.finish()  # one wandb run per job, also in a multirun
