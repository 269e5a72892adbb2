"""The SPARQ LightningModule: network + head, loss, optimiser, scheduler and metrics.

Built by Hydra from ``conf/model/`` with ``_recursive_: false``: every argument is a plain
mapping, saved in the checkpoint's hyper-parameters, so ``SparqModule.load_from_checkpoint``
rebuilds the exact model (and its feature config) without the config tree.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import hydra
import lightning as L
import torch
from omegaconf import DictConfig, OmegaConf
from torch import Tensor
from torchmetrics import MeanMetric

from sparq.models.features import FeatureConfig
from sparq.models.heads import build_head, check_head_inputs
from sparq.models.metrics import SafetyMetrics, SceneConfusion
from sparq.models.network import NetConfig, SparqNet

STAGES = ("train", "val", "test")


def _plain(x: Any) -> Any:
    return OmegaConf.to_container(x, resolve=True) if isinstance(x, DictConfig) else x


def _instantiate(spec: Mapping[str, Any] | Callable, **kwargs: Any) -> Any:
    """A ``_partial_`` config (or a callable such as ``functools.partial``) called with kwargs."""
    if callable(spec) and not isinstance(spec, Mapping):
        return spec(**kwargs)
    return hydra.utils.instantiate(OmegaConf.create(dict(spec)))(**kwargs)


class SparqModule(L.LightningModule):
    """Classifies (or scores) every plan of a batch of monitored scenes."""

    def __init__(self, net: Mapping[str, Any], backbone: Mapping[str, Any], head: Mapping[str, Any],
                 features: Mapping[str, Any], optimizer: Mapping[str, Any] | Callable,
                 scheduler: Mapping[str, Any] | Callable | None = None,
                 metrics: Mapping[str, Any] | None = None, **_: Any):
        super().__init__()
        self.save_hyperparameters({
            "net": _plain(net), "backbone": _plain(backbone), "head": _plain(head), "features": _plain(features),
            "optimizer": _plain(optimizer) if isinstance(optimizer, Mapping) else None,
            "scheduler": _plain(scheduler) if isinstance(scheduler, Mapping) else None,
            "metrics": _plain(metrics) or {},
        })
        self._optimizer, self._scheduler = optimizer, scheduler
        self.feature_config = FeatureConfig.from_conf(self.hparams.features)
        self.head = build_head(self.hparams.head)
        check_head_inputs(self.head, self.feature_config.base_score)
        self.net = SparqNet(NetConfig.from_conf(net, backbone, self.feature_config), self.head.raw_dim)
        thresholds = (metrics or {}).get("auroc_thresholds", 200)
        for stage in STAGES:  # train_metrics, val_metrics, test_metrics (+ *_loss)
            setattr(self, f"{stage}_metrics", SafetyMetrics(thresholds))
            setattr(self, f"{stage}_loss", MeanMetric())
        self.test_scenes = SceneConfusion()  # per-scene counts: the test metrics' intervals over scenes

    def stage_metrics(self, stage: str) -> SafetyMetrics:
        return getattr(self, f"{stage}_metrics")

    # ---- inference ------------------------------------------------------------------------
    def forward(self, batch: Mapping[str, Tensor]) -> Tensor:
        """Head outputs ``[B, N, out_dim]`` for every plan (padded plans included)."""
        return self.head.compose(self.net(batch), self.net.base_score(batch["plans"]))

    @torch.no_grad()
    def predict_plans(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Classes ``[B, N]`` (0 Safe, 1 Risky, 2 Critical) and class scores ``[B, N, 3]``."""
        out = self(batch)
        return self.head.classes(out), self.head.probs(out)

    # ---- steps ----------------------------------------------------------------------------
    def _step(self, batch: Mapping[str, Tensor], stage: str) -> Tensor:
        out = self(batch)  # [B, N, out_dim]
        mask = batch["plans_mask"]
        cls, reward = batch["cls"].long(), batch["reward"].float()
        collision = batch["collision"].float()[mask] if "collision" in batch else None
        loss = self.head.loss(out[mask], cls[mask], reward[mask], collision=collision)
        B = mask.shape[0]
        with torch.no_grad():
            preds, probs = self.head.classes(out.detach()), self.head.probs(out.detach())
            cand = batch["candidate"].long()
            has = (cand >= 0) & mask.gather(1, cand.clamp(min=0)[:, None])[:, 0]
            rows, cols = torch.nonzero(has, as_tuple=True)[0], cand[has]
            self.stage_metrics(stage).update(preds[mask], probs[mask], cls[mask],
                                       preds[rows, cols], probs[rows, cols], cls[rows, cols])
            if stage == "test" and "key" in batch:
                self.test_scenes.update(batch["key"], preds, cls, mask)
        getattr(self, f"{stage}_loss").update(loss.detach(), weight=int(mask.sum()))
        if stage == "train":
            self.log("train/loss", loss, on_step=True, on_epoch=False, prog_bar=True, batch_size=B)
        return loss

    def training_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> Tensor:
        return self._step(batch, "train")

    def validation_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> None:
        self._step(batch, "val")

    def test_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> None:
        self._step(batch, "test")

    def _log_epoch(self, stage: str) -> None:
        metrics, loss = self.stage_metrics(stage), getattr(self, f"{stage}_loss")
        count = torch.tensor(float(metrics.count), device=self.device)
        if self.trainer is not None and self.trainer.world_size > 1:  # same decision on every rank
            count = self.trainer.strategy.reduce(count, reduce_op="sum")
        if int(count) > 0:
            values = {f"{stage}/{k}": v for k, v in metrics.compute().items()}
            values[f"{stage}/loss_epoch" if stage == "train" else f"{stage}/loss"] = loss.compute()
            f1 = values.pop(f"{stage}/f1_macro")
            self.log_dict(values)
            self.log(f"{stage}/f1_macro", f1, prog_bar=stage != "train")
            if stage == "test":
                self._log_intervals()
        metrics.reset()
        loss.reset()

    def _log_intervals(self) -> None:
        """``test/ci/<metric>_low`` and ``_high``: 95 % bootstrap intervals over the test scenes,
        and ``test/scenes``, the sample they rest on (one process only: the per-scene counts
        are not gathered across ranks)."""
        scenes = self.test_scenes
        if scenes.num_scenes == 0 or (self.trainer is not None and self.trainer.world_size > 1):
            scenes.reset()
            return
        cfg = self.hparams.metrics
        ci = scenes.intervals(int(cfg.get("interval_replicates", 1000)), float(cfg.get("interval_confidence", 0.95)),
                              int(cfg.get("interval_seed", 0)))
        values = {f"test/ci/{k}_{end}": v for k, (lo, hi) in ci.items() for end, v in (("low", lo), ("high", hi))}
        values["test/scenes"] = float(scenes.num_scenes)
        self.log_dict(values)
        scenes.reset()

    def on_train_epoch_end(self) -> None:
        self._log_epoch("train")

    def on_validation_epoch_end(self) -> None:
        self._log_epoch("val")

    def on_test_epoch_end(self) -> None:
        self._log_epoch("test")

    # ---- optimisation ---------------------------------------------------------------------
    def configure_optimizers(self) -> dict[str, Any]:
        optimizer = _instantiate(self._optimizer, params=self.parameters())
        if self._scheduler is None:
            return {"optimizer": optimizer}
        spec = self._scheduler
        kwargs: dict[str, Any] = {"optimizer": optimizer}
        if isinstance(spec, Mapping) and "total_iters" in spec and spec["total_iters"] is None:
            spec = {k: v for k, v in spec.items() if k != "total_iters"}
            kwargs["total_iters"] = self._total_steps()  # linear decay over the whole run
        scheduler = _instantiate(spec, **kwargs)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def _total_steps(self) -> int:
        steps = self.trainer.estimated_stepping_batches
        if not isinstance(steps, int) and (steps is None or steps == float("inf")):
            raise ValueError("scheduler total_iters: the number of training steps is unknown "
                             "(set trainer.max_steps or data.train_batches_per_epoch)")
        return max(1, int(steps))
