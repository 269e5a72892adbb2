"""Checkpoints as wandb artifacts, logged by hand (``WandbLogger(log_model=...)`` is rejected
in offline mode; a hand-made artifact works offline and is uploaded by ``wandb sync``)."""

from __future__ import annotations

from pathlib import Path

import lightning as L
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import WandbLogger


class WandbCheckpointArtifacts(L.Callback):
    """At the end of fitting, log the best and the last checkpoint as one ``model`` artifact."""

    def __init__(self, name: str = "model"):
        super().__init__()
        self.name = name
        self.logged: list[str] = []

    def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        loggers = [lg for lg in trainer.loggers if isinstance(lg, WandbLogger)]
        ckpt = trainer.checkpoint_callback  # the first ModelCheckpoint: the monitored one
        if not loggers or not isinstance(ckpt, ModelCheckpoint):
            return
        import wandb

        last = next((c.best_model_path for c in trainer.callbacks
                     if isinstance(c, ModelCheckpoint) and c.monitor is None), "") or ckpt.last_model_path
        files = {"best.ckpt": ckpt.best_model_path, "last.ckpt": last}
        files = {k: Path(v) for k, v in files.items() if v and Path(v).is_file()}
        if not files:
            return
        run = loggers[0].experiment
        score = ckpt.best_model_score
        art = wandb.Artifact(f"{self.name}-{run.id}", type="model",
                             metadata={"monitor": ckpt.monitor, "best_score": None if score is None else float(score),
                                       "global_step": trainer.global_step, "epoch": trainer.current_epoch})
        for name, path in files.items():
            art.add_file(str(path), name=name)
        run.log_artifact(art, aliases=["latest", "best"] if "best.ckpt" in files else ["latest"])
        self.logged = sorted(str(p) for p in files.values())
