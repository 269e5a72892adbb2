"""The SPARQ DataModule: streams scene-group shards into batches of model inputs (SPEC 10).

Training reads shards *resampled* (an endless random stream of shards, seeded per rank and
worker), split by node and by worker, shuffles samples in a buffer and cuts an explicit epoch
of ``train_batches_per_epoch`` batches *per rank*, so every rank runs the same number of steps
(DDP needs that; exact splitting of shards across ranks gives unequal counts). Validation and
test read every sample exactly once: shards are split across ranks and workers, never resampled.

Each scene group expands into its K samples (one per failure k): the perceived scene of
failure k, the monitor report and the plans go through :func:`sparq.models.features.build_features`
(the road graph and plan features are computed once per group), the targets are ``cls[k]``
and ``reward[k]``. Training may keep only the candidate plus random other plans per sample.

Shards are opened with plain ``open`` and members decoded with numpy (``allow_pickle=False``)
and json, so reading works with ``WDS_SECURE=1`` (whose ``gopen`` refuses local files).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
import webdataset as wds
from webdataset.tariterators import group_by_keys, tar_file_expander

from sparq.config import require
from sparq.dataset.manifest import MANIFEST, shard_paths
from sparq.dataset.schema import decode_group
from sparq.models.features import FeatureCache, FeatureConfig, build_features, collate


def open_local_shards(src: Iterator[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    """``{url}`` -> ``{url, stream}`` for local paths (the opener ``WDS_SECURE=1`` allows)."""
    for sample in src:
        url = sample["url"]
        with open(url, "rb") as stream:
            yield {**sample, "stream": stream}


class ExpandGroups:
    """Pipeline stage: raw scene-group samples -> per-failure feature dicts with targets.

    ``plans_per_sample``: None keeps every plan; an int keeps the candidate plan plus that many
    minus one other valid plans drawn at random (padded with masked plans when there are fewer).
    The random stream is seeded by (seed, rank, worker, pass over the data).
    """

    def __init__(self, features: FeatureConfig, plans_per_sample: int | None, seed: int):
        self.features, self.plans_per_sample, self.seed = features, plans_per_sample, seed
        self.passes = 0

    def __call__(self, src: Iterator[dict[str, Any]]) -> Iterator[dict[str, np.ndarray]]:
        self.passes += 1
        rank, _, worker, _ = wds.utils.pytorch_worker_info()
        rng = np.random.default_rng([self.seed, rank, worker, self.passes])
        for raw in src:
            group = decode_group(raw)
            cache = FeatureCache()
            lab = group.labels
            for k in range(group.num_failures):
                x = build_features(group.perceived_scene(k), lab["failure"][k], group.plans, self.features, cache)
                cand = int(lab["candidate"][k])
                cls, reward = lab["cls"][k].astype(np.int64), lab["reward"][k].astype(np.float32)
                if self.plans_per_sample is not None:
                    keep = self._subsample(x["plans_mask"], cand, rng)
                    x["plans"], x["plans_mask"] = x["plans"][keep], x["plans_mask"][keep] & (keep >= 0)
                    cls, reward = cls[keep], reward[keep]
                    x["plans"][keep < 0] = 0.0
                    cand = 0
                x["cls"], x["reward"] = cls, reward
                x["candidate"] = np.int64(cand)
                x["branch"] = np.int64(lab["branch"][k])
                x["key"] = f"{group.key}/{k}"  # collated as a list of str
                yield x

    def _subsample(self, mask: np.ndarray, cand: int, rng: np.random.Generator) -> np.ndarray:
        """Plan indices ``[M]``: the candidate first, then random valid plans, -1 for padding."""
        M = self.plans_per_sample
        others = np.flatnonzero(mask)
        others = others[others != cand]
        pick = rng.choice(others, size=min(M - 1, len(others)), replace=False) if len(others) else others
        keep = np.full(M, -1, np.int64)
        keep[0] = cand
        keep[1:1 + len(pick)] = pick
        return keep


class SparqDataModule(L.LightningDataModule):
    """Train / val / test loaders over ``dir`` (a dataset with ``manifest.json``)."""

    def __init__(self, dir: str, features: Mapping[str, Any], batch_size: int = 64,
                 eval_batch_size: int | None = None, num_workers: int = 0,
                 train_batches_per_epoch: int | None = None, shuffle_buffer: int = 1000,
                 resampled: bool = True, shardshuffle: int | bool = 100,
                 plans_per_sample: int | None = 64, eval_plans_per_sample: int | None = None,
                 trim: bool = True, pin_memory: bool = False, prefetch_factor: int | None = 2,
                 seed: int = 0):
        super().__init__()
        require(batch_size >= 1, "data.batch_size", f"must be >= 1, got {batch_size}")
        require(num_workers >= 0, "data.num_workers", f"must be >= 0, got {num_workers}")
        require(train_batches_per_epoch is None or int(train_batches_per_epoch) >= 1,
                "data.train_batches_per_epoch", f"must be >= 1 or null, got {train_batches_per_epoch}")
        for key, v in (("plans_per_sample", plans_per_sample), ("eval_plans_per_sample", eval_plans_per_sample)):
            require(v is None or int(v) >= 1, f"data.{key}", f"must be >= 1 or null, got {v}")
        require(not isinstance(shardshuffle, bool) or shardshuffle is False, "data.shardshuffle",
                "must be an int (shard buffer size) or false")
        self.dir = Path(dir)
        self.features = features if isinstance(features, FeatureConfig) else FeatureConfig.from_conf(features)
        self.batch_size = int(batch_size)
        self.eval_batch_size = int(eval_batch_size or batch_size)
        self.num_workers = int(num_workers)
        self.train_batches_per_epoch = train_batches_per_epoch
        self.shuffle_buffer, self.resampled, self.shardshuffle = int(shuffle_buffer), bool(resampled), shardshuffle
        self.plans_per_sample, self.eval_plans_per_sample = plans_per_sample, eval_plans_per_sample
        self.trim, self.pin_memory, self.prefetch_factor, self.seed = trim, pin_memory, prefetch_factor, int(seed)

    # ---- the dataset on disk --------------------------------------------------------------
    def shards(self, split: str) -> list[str]:
        paths = [str(p) for p in shard_paths(self.dir, split)]
        if not paths:
            raise FileNotFoundError(f"{self.dir / MANIFEST}: no {split} shards listed")
        return paths

    def num_samples(self, split: str) -> int:
        """Samples (scene group x failure) of ``split`` according to the manifest."""
        m = json.loads((self.dir / MANIFEST).read_text())
        return int(sum(s["num_samples"] for s in m["shards"] if s["split"] == split))

    def batches_per_epoch(self, world_size: int | None = None) -> int:
        """Training batches per rank and epoch: the configured number, else one pass over the
        training samples shared by all ranks."""
        if self.train_batches_per_epoch is not None:
            return int(self.train_batches_per_epoch)
        ws = world_size or (self.trainer.world_size if self.trainer is not None else 1)
        return max(1, math.ceil(self.num_samples("train") / (self.batch_size * ws)))

    # ---- pipelines ------------------------------------------------------------------------
    def _collate(self, samples: list[dict[str, np.ndarray]]) -> dict[str, torch.Tensor]:
        return collate(samples, trim=self.trim)

    def train_dataset(self) -> wds.DataPipeline:
        urls = self.shards("train")
        if self.resampled:
            source = [wds.ResampledShards(urls, seed=self.seed, deterministic=True), wds.split_by_node,
                      wds.split_by_worker]
        else:
            source = [wds.SimpleShardList(urls), wds.split_by_node, wds.split_by_worker]
            if self.shardshuffle:
                source.append(wds.filters.detshuffle(int(self.shardshuffle), seed=self.seed))
        return wds.DataPipeline(
            *source, open_local_shards, tar_file_expander, group_by_keys,
            ExpandGroups(self.features, self.plans_per_sample, self.seed),
            wds.shuffle(self.shuffle_buffer, initial=min(self.shuffle_buffer, 100), seed=self.seed),
            wds.batched(self.batch_size, collation_fn=self._collate, partial=False),
        )

    def eval_dataset(self, split: str) -> wds.DataPipeline:
        """Every sample of ``split`` exactly once, split across ranks and workers."""
        return wds.DataPipeline(
            wds.SimpleShardList(self.shards(split)), wds.split_by_node, wds.split_by_worker,
            open_local_shards, tar_file_expander, group_by_keys,
            ExpandGroups(self.features, self.eval_plans_per_sample, self.seed),
            wds.batched(self.eval_batch_size, collation_fn=self._collate, partial=True),
        )

    def _loader(self, dataset: wds.DataPipeline, persistent: bool) -> wds.WebLoader:
        kw: dict[str, Any] = {}
        if self.num_workers > 0:
            kw = {"prefetch_factor": self.prefetch_factor, "persistent_workers": persistent}
        return wds.WebLoader(dataset, batch_size=None, shuffle=False, num_workers=self.num_workers,
                             pin_memory=self.pin_memory, **kw)

    def train_dataloader(self) -> wds.WebLoader:
        n = self.batches_per_epoch()
        # Persistent workers keep their resampling state, so each epoch draws new shards.
        return self._loader(self.train_dataset(), persistent=True).with_epoch(n).with_length(n, silent=True)

    def val_dataloader(self) -> wds.WebLoader:
        return self._loader(self.eval_dataset("val"), persistent=False)

    def test_dataloader(self) -> wds.WebLoader:
        return self._loader(self.eval_dataset("test"), persistent=False)


def monitor_inputs(data_dir: str | Path, features: FeatureConfig, split: str = "test",
                   limit: int | None = None) -> Iterator[tuple[tuple[np.ndarray, ...], np.ndarray]]:
    """``(network inputs, plans_mask)`` of the samples of ``split``, one sample per batch with
    every plan, as the runtime monitor sends them (for export parity checks). ``limit``: at most
    that many samples, taken one per scene group first (the first failure of each group), then
    the following failures."""
    from sparq.monitor.net import NET_INPUTS

    urls = shard_paths(Path(data_dir), split)
    if not urls:
        raise FileNotFoundError(f"{Path(data_dir) / MANIFEST}: no {split} shards listed")
    groups = [decode_group(raw) for raw in group_by_keys(tar_file_expander(open_local_shards({"url": str(u)} for u in urls)))]
    order = [(g, k) for k in range(max((g.num_failures for g in groups), default=0)) for g in groups if k < g.num_failures]
    for g, k in order[:limit]:
        x = build_features(g.perceived_scene(k), g.labels["failure"][k], g.plans, features)
        batch = collate([x], trim=True)
        yield tuple(batch[n].numpy() for n in NET_INPUTS), batch["plans_mask"].numpy()
