"""The SPARQ DataModule: streams scene-group shards into batches of model inputs (SPEC 10).

Training reads shards *resampled* (an endless random stream of shards, seeded per rank and
worker), shuffles samples in a buffer and cuts an explicit epoch of ``train_batches_per_epoch``
batches *per rank*, so every rank runs the same number of steps (DDP needs that; exact splitting
of shards across ranks gives unequal counts). Validation and test read every sample exactly
once: shards are split across ranks and workers, never resampled.

The training stream is a pure function of (seed, epoch, rank, batch position): every epoch
reshuffles with its own seed, and resuming from a checkpoint taken after batch ``b`` of epoch
``e`` continues with batch ``b + 1`` of epoch ``e`` exactly as the uninterrupted run would have
(the skipped batches are replayed, not collated). Every shard is checked against its manifest
entry while it streams (size, sha256, group count, split), so a damaged shard stops training
with an error naming it instead of silently losing samples.

Each scene group expands into its K samples (one per failure k): the perceived scene of
failure k, the monitor report and the plans go through :func:`sparq.models.features.build_features`
(the road graph and plan features are computed once per group), the targets are ``cls[k]``,
``reward[k]`` and ``collision`` (the true collision robustness, ``robustness[k, :, 0]``). A
model that takes the planner's score (``features.base_score: rules``) gets it from the labeller
the dataset was labelled with, on each failure's perceived scene (:meth:`SceneGroup.planner_labels`).
Training may keep only the candidate plus random other plans per sample.

Shards are opened with plain ``open`` and members decoded with numpy (``allow_pickle=False``)
and json, so reading works with ``WDS_SECURE=1`` (whose ``gopen`` refuses local files).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from itertools import islice
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
import webdataset as wds

from sparq.config import require, require_int
from sparq.dataset.manifest import MANIFEST, check_compatible, dataset_labeller_config, iter_shard, shard_entries
from sparq.dataset.schema import decode_group
from sparq.dataset.shards import iter_raw_groups, verify_shard
from sparq.models.features import FeatureCache, FeatureConfig, build_features, collate
from sparq.planning.labeller import LabellerConfig
from sparq.planning.rules import RULE_NAMES

COLLISION = RULE_NAMES.index("collision")
log = logging.getLogger(__name__)


class ReadShards:
    """Pipeline stage: ``{url}`` -> raw scene groups, each shard checked against its manifest
    record while it streams (opened with plain ``open``: what ``WDS_SECURE=1`` allows)."""

    def __init__(self, records: Mapping[str, Mapping[str, Any]]):
        self.records = dict(records)

    def __call__(self, src: Iterator[dict[str, Any]]) -> Iterator[dict[str, Any]]:
        for sample in src:
            yield from iter_raw_groups(sample["url"], self.records[sample["url"]])


class ExpandGroups:
    """Pipeline stage: raw scene-group samples -> per-failure feature dicts with targets.

    ``plans_per_sample``: None keeps every plan; an int keeps the candidate plan plus that many
    minus one other valid plans drawn at random (padded with masked plans when there are fewer),
    from the generator ``rng`` (seeded by the caller: a pure function of the stream's position).
    """

    def __init__(self, features: FeatureConfig, plans_per_sample: int | None, seed: int | list[int],
                 max_failures: int | None = None, labeller_config: LabellerConfig | None = None):
        self.features, self.plans_per_sample, self.seed = features, plans_per_sample, seed
        self.max_failures = max_failures  # only the first K failures of each group (None: all)
        self.labeller_config = labeller_config  # the planner's score (base_score: rules)

    def __call__(self, src: Iterator[dict[str, Any]], rng: np.random.Generator | None = None,
                 ) -> Iterator[dict[str, np.ndarray]]:
        if rng is None:
            rank, _, worker, _ = wds.utils.pytorch_worker_info()
            rng = np.random.default_rng([*np.atleast_1d(self.seed), rank, worker])
        for raw in src:
            group = decode_group(raw)
            cache = FeatureCache()
            lab = group.labels
            K = group.num_failures if self.max_failures is None else min(group.num_failures, self.max_failures)
            base = (group.planner_labels(self.labeller_config, K) if self.features.base_score == "rules"
                    else [None] * K)
            for k in range(K):
                x = build_features(group.perceived_scene(k), lab["report"][k], group.plans, self.features, cache,
                                   planner_labels=base[k])
                cand = int(lab["candidate"][k])
                cls, reward = lab["cls"][k].astype(np.int64), lab["reward"][k].astype(np.float32)
                collision = lab["robustness"][k][:, COLLISION].astype(np.float32)
                if self.plans_per_sample is not None:
                    keep = self._subsample(x["plans_mask"], cand, rng)
                    x["plans"], x["plans_mask"] = x["plans"][keep], x["plans_mask"][keep] & (keep >= 0)
                    cls, reward, collision = cls[keep], reward[keep], collision[keep]
                    x["plans"][keep < 0] = 0.0
                    cand = 0
                x["cls"], x["reward"], x["collision"] = cls, reward, collision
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


class TrainStream(torch.utils.data.IterableDataset):
    """The training batches of one rank for one epoch, as a pure function of (seed, epoch, rank,
    position): set :attr:`epoch` and :attr:`skip` (batches of the epoch already trained on)
    before iterating. Loader worker ``w`` of ``W`` plays the *virtual* worker ``(w + skip) % W``,
    so the loader's round robin (which starts at worker 0) continues the epoch's global batch
    order ``i -> virtual worker i % W`` exactly where it stopped."""

    def __init__(self, urls: list[str], records: Mapping[str, Mapping[str, Any]], expand: ExpandGroups,
                 collate_fn: Callable, batch_size: int, shuffle_buffer: int, resampled: bool,
                 shardshuffle: int | bool, seed: int, weights: list[float] | None = None):
        super().__init__()
        self.urls, self.read, self.expand, self.collate_fn = list(urls), ReadShards(records), expand, collate_fn
        # resampled draws: shard i with probability weights[i] (None: every shard alike)
        self.cdf = None if weights is None else np.cumsum(np.asarray(weights, np.float64) / float(np.sum(weights)))
        self.batch_size, self.shuffle_buffer = batch_size, shuffle_buffer
        self.resampled, self.shardshuffle, self.seed = resampled, shardshuffle, seed
        self.epoch, self.skip = 0, 0

    def _shards(self, rank: int, world: int, worker: int, workers: int) -> Iterator[dict[str, str]]:
        rng = np.random.default_rng([self.seed, self.epoch, rank, worker, 1])
        if self.resampled:  # an endless random stream of shards
            while True:
                i = (int(rng.integers(len(self.urls))) if self.cdf is None
                     else min(int(np.searchsorted(self.cdf, rng.random(), side="right")), len(self.urls) - 1))
                yield {"url": self.urls[i]}
        mine = self.urls[rank::world][worker::workers]
        require(len(mine) > 0, "data.resampled", f"false needs >= one train shard per rank and worker "
                f"({len(self.urls)} shards, {world} ranks x {workers} workers)")
        for _ in iter(int, 1):  # endless passes over this worker's shards, each shuffled anew
            order = list(mine)
            if self.shardshuffle:
                order = [order[i] for i in rng.permutation(len(order))]
            yield from ({"url": u} for u in order)

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        import random

        rank, world, worker, workers = wds.utils.pytorch_worker_info()
        v = (worker + self.skip) % workers
        skip_local = max(0, -(-(self.skip - v) // workers))
        samples = self.expand(self.read(self._shards(rank, world, v, workers)),
                              rng=np.random.default_rng([self.seed, self.epoch, rank, v, 2]))
        samples = wds.filters._shuffle(samples, self.shuffle_buffer, min(self.shuffle_buffer, 100),
                                       rng=random.Random(int(np.random.SeedSequence(
                                           [self.seed, self.epoch, rank, v, 3]).generate_state(1)[0])))
        batch: list[dict[str, np.ndarray]] = []
        done = 0
        for x in samples:
            batch.append(x)
            if len(batch) == self.batch_size:
                if done >= skip_local:
                    yield self.collate_fn(batch)
                done += 1
                batch = []


class TrainLoader(torch.utils.data.DataLoader):
    """A loader of ``num_batches`` batches per epoch over a :class:`TrainStream`. Before each
    epoch, ``position()`` gives (epoch, batches of it already done): the trainer's counters,
    which a restored checkpoint sets, so a resumed run continues the stream where it stopped."""

    def __init__(self, stream: TrainStream, num_batches: int, position: Callable[[], tuple[int, int]], **kw: Any):
        super().__init__(stream, batch_size=None, shuffle=False, **kw)
        self.num_batches, self.position = num_batches, position

    def __len__(self) -> int:
        return self.num_batches

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        epoch, skip = self.position()
        skip = min(max(int(skip), 0), self.num_batches)
        self.dataset.epoch, self.dataset.skip = int(epoch), skip
        return islice(super().__iter__(), self.num_batches - skip)


class SparqDataModule(L.LightningDataModule):
    """Train / val / test loaders over ``dir`` (a dataset with ``manifest.json``)."""

    def __init__(self, dir: str, features: Mapping[str, Any], batch_size: int = 64,
                 eval_batch_size: int | None = None, num_workers: int = 0,
                 train_batches_per_epoch: int | None = None, shuffle_buffer: int = 1000,
                 resampled: bool = True, shardshuffle: int | bool = 100,
                 plans_per_sample: int | None = 64, eval_plans_per_sample: int | None = None,
                 trim: bool = True, pin_memory: bool = False, prefetch_factor: int | None = 2,
                 seed: int = 0, train_shards: int | None = None, test_shards: int | None = None,
                 test_failures_per_scene: int | None = None,
                 extra_train: Sequence[Mapping[str, Any]] | None = None):
        super().__init__()
        batch_size = require_int(batch_size, "data.batch_size", 1)
        eval_batch_size = require_int(eval_batch_size, "data.eval_batch_size", 1, allow_none=True)
        num_workers = require_int(num_workers, "data.num_workers", 0)
        train_batches_per_epoch = require_int(train_batches_per_epoch, "data.train_batches_per_epoch", 1,
                                              allow_none=True)
        plans_per_sample = require_int(plans_per_sample, "data.plans_per_sample", 1, allow_none=True)
        eval_plans_per_sample = require_int(eval_plans_per_sample, "data.eval_plans_per_sample", 1, allow_none=True)
        shuffle_buffer = require_int(shuffle_buffer, "data.shuffle_buffer", 1)
        seed = require_int(seed, "data.seed")
        self.train_shards = require_int(train_shards, "data.train_shards", 1, allow_none=True)
        self.test_shards = require_int(test_shards, "data.test_shards", 1, allow_none=True)
        self.test_failures_per_scene = require_int(test_failures_per_scene, "data.test_failures_per_scene", 1,
                                                   allow_none=True)
        require(not isinstance(shardshuffle, bool) or shardshuffle is False, "data.shardshuffle",
                "must be an int (shard buffer size) or false")
        if shardshuffle is not False:
            require_int(shardshuffle, "data.shardshuffle", 1)
        self.dir = Path(dir)
        self.extra_train = self._read_extra_train(extra_train, bool(resampled))
        self.features = features if isinstance(features, FeatureConfig) else FeatureConfig.from_conf(features)
        self.batch_size = batch_size
        self.eval_batch_size = eval_batch_size or batch_size
        self.num_workers = num_workers
        self.train_batches_per_epoch = train_batches_per_epoch
        self.shuffle_buffer, self.resampled, self.shardshuffle = shuffle_buffer, bool(resampled), shardshuffle
        self._entries: dict[str, list[dict[str, Any]]] = {}
        self._epochs_iterated = 0
        self.plans_per_sample, self.eval_plans_per_sample = plans_per_sample, eval_plans_per_sample
        self.trim, self.pin_memory, self.prefetch_factor, self.seed = trim, pin_memory, prefetch_factor, int(seed)

    # ---- the dataset on disk --------------------------------------------------------------
    @staticmethod
    def _read_extra_train(extra: Sequence[Mapping[str, Any]] | None, resampled: bool) -> list[dict[str, Any]]:
        """``data.extra_train`` as ``[{dir, split, share}]``, refusing unknown keys, a missing
        ``dir``, shares outside (0, 1) or summing to 1 or more, and shares without resampling."""
        if extra is None:
            return []
        require(isinstance(extra, Sequence) and not isinstance(extra, str), "data.extra_train",
                f"must be a list of {{dir, split, share}}, got {extra!r}")
        out = []
        for i, item in enumerate(extra):
            key = f"data.extra_train[{i}]"
            require(isinstance(item, Mapping), key, f"must be a mapping {{dir, split, share}}, got {item!r}")
            unknown = sorted(set(item) - {"dir", "split", "share"})
            require(not unknown, f"{key}.{unknown[0]}" if unknown else key, "unknown key (known: dir, split, share)")
            require(bool(item.get("dir")), f"{key}.dir", "missing: the folder of a dataset written by generate.py")
            split = item.get("split", "train")
            require(split in ("train", "val", "calib", "test"), f"{key}.split",
                    f"must be one of train, val, calib, test, got {split!r}")
            share = item.get("share")
            if share is not None:
                require(isinstance(share, (int, float)) and not isinstance(share, bool) and 0.0 < float(share) < 1.0,
                        f"{key}.share", f"must be a fraction in (0, 1) of the training shards drawn, or null, got {share!r}")
                require(resampled, f"{key}.share", "needs data.resampled=true (shares weight the shard draws)")
            out.append({"dir": Path(str(item["dir"])), "split": str(split), "share": None if share is None else float(share)})
        total = sum(e["share"] for e in out if e["share"] is not None)
        require(total < 1.0, "data.extra_train", f"the shares sum to {total:g}; data.dir needs the rest (< 1)")
        return out

    def entries(self, split: str) -> list[dict[str, Any]]:
        """The validated manifest entries of ``split``, each shard's size checked (cheap); the
        sha256 and group count are checked as each shard streams. ``train`` also holds the shards
        of every ``data.extra_train`` dataset (each entry's ``source``: 0 for ``data.dir``, i + 1
        for extra dataset i)."""
        if split not in self._entries:
            entries = shard_entries(self.dir, split)
            if not entries:
                raise FileNotFoundError(f"{self.dir / MANIFEST}: no {split} shards listed")
            limit = {"train": self.train_shards, "test": self.test_shards}.get(split)
            if limit is not None:
                entries = self._first_of_each_set(entries, limit, f"data.{split}_shards")
            entries = [{**e, "source": 0} for e in entries]
            if split == "train":
                for i, x in enumerate(self.extra_train):
                    key = f"data.extra_train[{i}].dir"
                    require((x["dir"] / MANIFEST).is_file(), key, f"{x['dir'] / MANIFEST}: no manifest (not a dataset "
                            f"written by generate.py, or not complete)")
                    check_compatible(self.dir, x["dir"], key)
                    more = shard_entries(x["dir"], x["split"])
                    require(len(more) > 0, key, f"{x['dir'] / MANIFEST}: no {x['split']} shards listed")
                    entries += [{**e, "source": i + 1} for e in more]
            for e in entries:
                verify_shard(Path(e["path"]), e, full=False)
            self._entries[split] = entries
        return self._entries[split]

    def train_weights(self) -> list[float] | None:
        """The draw probability of each training shard, such that a dataset of
        ``data.extra_train`` with a ``share`` gives that share of the training samples and the
        other datasets the rest, in proportion to their samples (every sample of one dataset as
        likely as any other). None without extra datasets: every shard alike, as before."""
        if not self.extra_train:
            return None
        entries = self.entries("train")
        shares = [None] + [x["share"] for x in self.extra_train]
        rest = 1.0 - sum(sh for sh in shares if sh is not None)
        samples = np.array([e["num_samples"] for e in entries], np.float64)
        src = np.array([e["source"] for e in entries])
        free = np.array([shares[s] is None for s in src])
        w = np.zeros(len(entries))
        for s, sh in enumerate(shares):
            if sh is not None:
                w[src == s] = sh / samples[src == s].sum()  # a drawn shard brings its samples
        w[free] = rest / samples[free].sum()
        return (w / w.sum()).tolist()

    def _first_of_each_set(self, entries: list[dict[str, Any]], n: int, key: str) -> list[dict[str, Any]]:
        """The first ``n`` shards of each set of a split (multi and single failure scenes keep
        their mix), refused naming ``key`` when a set has fewer."""
        sets: dict[str, list[dict[str, Any]]] = {}
        for e in entries:
            sets.setdefault(str(e.get("set", "")), []).append(e)
        short = {name: len(v) for name, v in sets.items() if len(v) < n}
        require(not short, key, f"{n} shards of each set asked, but {self.dir / MANIFEST} lists only "
                f"{', '.join(f'{c} of set {name!r}' for name, c in short.items())} in this split")
        return [e for v in sets.values() for e in v[:n]]

    def shards(self, split: str) -> list[str]:
        return [e["path"] for e in self.entries(split)]

    def num_samples(self, split: str) -> int:
        """Samples (scene group x failure) of ``split`` according to the manifest."""
        return int(sum(e["num_samples"] for e in self.entries(split)))

    def batches_per_epoch(self, world_size: int | None = None) -> int:
        """Training batches per rank and epoch: the configured number, else one pass over the
        training samples shared by all ranks."""
        if self.train_batches_per_epoch is not None:
            return int(self.train_batches_per_epoch)
        ws = world_size or (self.trainer.world_size if self.trainer is not None else 1)
        return max(1, math.ceil(self.num_samples("train") / (self.batch_size * ws)))

    def labeller_config(self) -> LabellerConfig | None:
        """The labeller the dataset was labelled with: the planner whose score a
        ``base_score: rules`` model takes (None for a model without it). A manifest that records
        no planner config (a dataset not written by generate.py) gets the shipped one, with a warning."""
        if self.features.base_score != "rules":
            return None
        try:
            return dataset_labeller_config(self.dir)
        except ValueError as e:
            log.warning("%s; the planner's score is computed with the shipped rules (conf/planner)", e)
            return LabellerConfig.from_conf()

    # ---- pipelines ------------------------------------------------------------------------
    def _collate(self, samples: list[dict[str, np.ndarray]]) -> dict[str, torch.Tensor]:
        return collate(samples, trim=self.trim)

    def train_dataset(self) -> TrainStream:
        entries = self.entries("train")
        return TrainStream([e["path"] for e in entries], {e["path"]: e for e in entries},
                           ExpandGroups(self.features, self.plans_per_sample, self.seed,
                                        labeller_config=self.labeller_config()), self._collate,
                           self.batch_size, self.shuffle_buffer, self.resampled, self.shardshuffle, self.seed,
                           weights=self.train_weights())

    def _position(self) -> tuple[int, int]:
        """(epoch, batches of it done) from the trainer; without one, each iteration is a new epoch."""
        t = self.trainer
        if t is None:
            self._epochs_iterated += 1
            return self._epochs_iterated - 1, 0
        loop = t.fit_loop
        return int(loop.epoch_progress.current.processed), int(loop.epoch_loop.batch_progress.current.ready)

    def eval_dataset(self, split: str) -> wds.DataPipeline:
        """Every sample of ``split`` exactly once, split across ranks and workers."""
        entries = self.entries(split)
        return wds.DataPipeline(
            wds.SimpleShardList([e["path"] for e in entries]), wds.split_by_node, wds.split_by_worker,
            ReadShards({e["path"]: e for e in entries}),
            ExpandGroups(self.features, self.eval_plans_per_sample, self.seed,
                         self.test_failures_per_scene if split == "test" else None, self.labeller_config()),
            wds.batched(self.eval_batch_size, collation_fn=self._collate, partial=True),
        )

    def _loader(self, dataset: wds.DataPipeline, persistent: bool) -> wds.WebLoader:
        kw: dict[str, Any] = {}
        if self.num_workers > 0:
            kw = {"prefetch_factor": self.prefetch_factor, "persistent_workers": persistent}
        return wds.WebLoader(dataset, batch_size=None, shuffle=False, num_workers=self.num_workers,
                             pin_memory=self.pin_memory, **kw)

    def train_dataloader(self) -> TrainLoader:
        # Workers are not persistent: each epoch starts them with the epoch's seed and position.
        kw: dict[str, Any] = {"prefetch_factor": self.prefetch_factor} if self.num_workers > 0 else {}
        return TrainLoader(self.train_dataset(), self.batches_per_epoch(), self._position,
                           num_workers=self.num_workers, pin_memory=self.pin_memory, **kw)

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

    entries = shard_entries(Path(data_dir), split)
    if not entries:
        raise FileNotFoundError(f"{Path(data_dir) / MANIFEST}: no {split} shards listed")
    groups = [g for e in entries for g in iter_shard(e["path"], record=e)]  # each shard checked against its entry
    order = [(g, k) for k in range(max((g.num_failures for g in groups), default=0)) for g in groups if k < g.num_failures]
    lcfg = dataset_labeller_config(data_dir) if features.base_score == "rules" else None
    scores: dict[int, list] = {}  # the planner's labels of every failure of a group, computed once
    for g, k in order[:limit]:
        base = None
        if lcfg is not None:
            if id(g) not in scores:
                scores[id(g)] = g.planner_labels(lcfg)
            base = scores[id(g)][k]
        x = build_features(g.perceived_scene(k), g.labels["report"][k], g.plans, features, planner_labels=base)
        batch = collate([x], trim=True)
        yield tuple(batch[n].numpy() for n in NET_INPUTS), batch["plans_mask"].numpy()
