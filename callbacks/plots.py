"""Pictures of validation scenes with every plan coloured by predicted and by true class."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.loggers import WandbLogger

from sparq.dataset.schema import SceneGroup
from sparq.dataset.manifest import iter_shard
from sparq.failures import BRANCH_MISSED_AGENT
from sparq.models.features import build_features, collate

log = logging.getLogger(__name__)


def failure_state(failure: np.ndarray) -> np.ndarray | None:
    """The monitor report ``[8]`` as an agent state ``[7]`` for drawing (None: no report)."""
    x, y, h, v, length, width, _, valid = (float(a) for a in failure)
    if valid < 0.5:
        return None
    return np.array([x, y, h, v * np.cos(h), v * np.sin(h), length, width])


class PlotValidationScenes(L.Callback):
    """After each ``every_n_epochs``-th validation, draw ``num_scenes`` fixed validation samples
    (the first groups of the first shard; a missed-agent failure when a group has one) as
    predicted | true side by side, save ``out_dir/epoch_XXX.png`` and log it to wandb."""

    def __init__(self, out_dir: str, num_scenes: int = 4, every_n_epochs: int = 1, extent: float = 50.0):
        super().__init__()
        self.out_dir, self.num_scenes = Path(out_dir), int(num_scenes)
        self.every_n_epochs, self.extent = max(1, int(every_n_epochs)), float(extent)
        self._samples: list[tuple[SceneGroup, int]] | None = None

    def _load(self, trainer: L.Trainer) -> list[tuple[SceneGroup, int, Any]]:
        dm = trainer.datamodule
        out: list[tuple[SceneGroup, int, Any]] = []
        for g in (g for e in dm.entries("val") for g in iter_shard(e["path"], record=e)):
            missed = np.flatnonzero(g.labels["branch"] == BRANCH_MISSED_AGENT)
            k = int(missed[0]) if len(missed) else 0
            base = g.planner_labels(dm.labeller_config(), k + 1)[k] if dm.features.base_score == "rules" else None
            out.append((g, k, base))
            if len(out) >= self.num_scenes:
                break
        return out

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero or self.num_scenes < 1:
            return
        if (trainer.current_epoch + 1) % self.every_n_epochs:
            return
        if self._samples is None:
            self._samples = self._load(trainer)
        if not self._samples:
            return
        path = self.render(pl_module, self.out_dir / f"epoch_{trainer.current_epoch:03d}.png")
        for lg in trainer.loggers:
            if isinstance(lg, WandbLogger):
                lg.log_image(key="val/scenes", images=[str(path)], step=trainer.global_step)

    @torch.no_grad()
    def render(self, pl_module: L.LightningModule, path: Path) -> Path:
        import matplotlib.pyplot as plt

        from sparq.viz import plot_scene, save_figure

        feats = [build_features(g.perceived_scene(k), g.labels["report"][k], g.plans, pl_module.feature_config,
                                planner_labels=base) for g, k, base in self._samples]
        batch = {k: v.to(pl_module.device) for k, v in collate(feats).items()}
        was_training = pl_module.training
        pl_module.eval()
        pred, _ = pl_module.predict_plans(batch)
        pl_module.train(was_training)
        pred = pred.cpu().numpy()
        n = len(self._samples)
        fig, axes = plt.subplots(n, 2, figsize=(10, 5 * n), squeeze=False)
        for i, (g, k, _) in enumerate(self._samples):
            scene, cand = g.perceived_scene(k), int(g.labels["candidate"][k])
            true = g.labels["cls"][k]
            ok = float((pred[i][g.plans.mask] == true[g.plans.mask]).mean())
            fail = failure_state(g.labels["failure"][k])
            for ax, cls, what in ((axes[i, 0], pred[i], f"predicted (agree {ok:.0%})"), (axes[i, 1], true, "true")):
                plot_scene(scene, plans=g.plans, plan_classes=cls, failure=fail, ax=ax, extent=self.extent,
                           candidate=cand, title=f"{g.key} failure {k}: {what}")
        fig.tight_layout()
        return save_figure(fig, path, dpi=80)
