"""Per-rank training throughput: batches and samples per epoch, time spent waiting for data.

Writes ``out_dir/throughput_rank{R}.json`` (one entry per epoch) and logs
``train/samples_per_s`` and ``train/data_wait_fraction`` (rank 0's view). The batch counts
show whether every rank ran the same number of steps; the wait fraction whether the data
pipeline keeps up with training.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import lightning as L


class DataThroughput(L.Callback):
    def __init__(self, out_dir: str):
        super().__init__()
        self.out_dir = Path(out_dir)
        self.epochs: list[dict[str, Any]] = []

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._batches = self._samples = 0
        self._wait = self._busy = 0.0
        self._last_end = time.perf_counter()

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:  # noqa: ANN001
        now = time.perf_counter()
        self._wait += now - self._last_end
        self._start = now

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:  # noqa: ANN001
        now = time.perf_counter()
        self._busy += now - self._start
        self._last_end = now
        self._batches += 1
        self._samples += int(batch["plans_mask"].shape[0])

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        total = self._wait + self._busy
        entry = {"rank": trainer.global_rank, "epoch": trainer.current_epoch, "batches": self._batches,
                 "samples": self._samples, "seconds": round(total, 4),
                 "samples_per_s": round(self._samples / total, 3) if total > 0 else None,
                 "data_wait_fraction": round(self._wait / total, 4) if total > 0 else None}
        self.epochs.append(entry)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / f"throughput_rank{trainer.global_rank}.json").write_text(json.dumps(self.epochs, indent=1))
        if total > 0:
            pl_module.log_dict({"train/samples_per_s": entry["samples_per_s"],
                                "train/data_wait_fraction": entry["data_wait_fraction"]}, rank_zero_only=True)
