"""Export of a checkpoint to a runtime monitor bundle, from ``export.py`` or at the end of fitting.

:func:`export_checkpoint` adds what only the training side knows to
:func:`sparq.monitor.bundle.export_bundle`: the dataset's manifest (its hash and the scenes' time
step) and its test samples, on which pt2 and ONNX are checked against eager PyTorch.
:class:`ExportMonitorBundle` calls it with the best checkpoint when fitting ends (off by
default: ``callbacks.export_bundle.enabled=true``).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import lightning as L

from datamodules.shards import monitor_inputs
from sparq.dataset.manifest import MANIFEST
from sparq.models.features import FeatureConfig
from sparq.monitor.bundle import check_export_target, export_bundle, read_checkpoint

log = logging.getLogger(__name__)


def export_checkpoint(ckpt_path: str | Path, out_dir: str | Path, data_dir: str | Path | None,
                      cfg: Mapping[str, Any]) -> Path:
    """Export ``ckpt_path`` to the bundle ``out_dir``; with ``data_dir``, parity on its
    ``cfg.parity_split`` samples (at most ``cfg.parity_samples``), its manifest hash and its dt."""
    scene_dt, manifest = float(cfg["scene_dt"]), None
    batches: Any = ()
    if data_dir is not None:
        manifest = Path(data_dir) / MANIFEST
        if not manifest.is_file():
            raise FileNotFoundError(f"data_dir: {manifest} does not exist")
        scene_dt = float(json.loads(manifest.read_text()).get("config", {}).get("generator", {}).get("dt", scene_dt))
        features = FeatureConfig.from_conf(read_checkpoint(ckpt_path)[0]["features"])
        batches = monitor_inputs(data_dir, features, str(cfg["parity_split"]), cfg.get("parity_samples"))
    return export_bundle(ckpt_path, out_dir, scene_dt=scene_dt, dataset_manifest=manifest, parity_batches=batches,
                         parity_tolerance=float(cfg["parity_tolerance"]), opset=cfg.get("opset"))


class ExportMonitorBundle(L.Callback):
    """At the end of fitting, export the best checkpoint (else the last) to ``out_dir``."""

    def __init__(self, out_dir: str, enabled: bool = False, parity_split: str = "test",
                 parity_samples: int | None = 200, parity_tolerance: float = 1e-4, scene_dt: float = 0.1,
                 opset: int | None = None):
        super().__init__()
        self.out_dir, self.enabled = Path(out_dir), bool(enabled)
        self.cfg = {"parity_split": parity_split, "parity_samples": parity_samples,
                    "parity_tolerance": parity_tolerance, "scene_dt": scene_dt, "opset": opset}
        self.exported: Path | None = None

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Refuse a bundle folder that export would not write into now, not after the training."""
        if self.enabled and trainer.is_global_zero:
            check_export_target(self.out_dir)

    def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self.enabled or not trainer.is_global_zero:
            return
        ckpt = trainer.checkpoint_callback
        path = (ckpt.best_model_path or ckpt.last_model_path) if ckpt is not None else ""
        if not path or not Path(path).is_file():
            log.warning("export_bundle: no checkpoint was saved, nothing exported")
            return
        data_dir = getattr(trainer.datamodule, "dir", None)
        self.exported = export_checkpoint(path, self.out_dir, data_dir, self.cfg)
        log.info("monitor bundle exported to %s", self.exported)
