"""Training-side throughput, side by side: DataModule samples/s vs training samples/s, and the
inference latency of the default model for one scene with 256 plans.

    python benchmarks/bench_training.py [--data DIR] [--experiment quickstart] [--batches 20]

A sample is one monitored scene (scene group x failure). The DataModule is timed alone (its
configured workers, features included), training alone on batches already in memory
(forward, backward, optimiser step), so their ratio says whether data loading can keep up.
Inference: the default model (``conf/model``), eval mode, batch of one scene with every plan,
features timed separately; medians over repetitions, 1 thread and the default thread count.
Without ``--data`` it uses ``data/quickstart`` when present, else writes a small toy dataset.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import hydra
import torch
from hydra import compose, initialize_config_dir
from omegaconf import open_dict

REPO = Path(__file__).resolve().parents[1]


def config(data: Path, experiment: str | None, extra: list[str]):
    overrides = ([f"+experiment={experiment}"] if experiment else []) + [f"data.dir={data}", *extra]
    with initialize_config_dir(version_base="1.3", config_dir=str(REPO / "conf")):
        cfg = compose("train", overrides=overrides)
    with open_dict(cfg):
        cfg.paths.root_dir = str(REPO)
        cfg.paths.output_dir = tempfile.mkdtemp()
    return cfg


def data_rate(dm, batches: int) -> tuple[float, list]:
    it = iter(dm.train_dataloader())
    kept = [next(it) for _ in range(2)]  # warm-up: worker start, first shards
    t, n = time.perf_counter(), 0
    for _ in range(batches):
        b = next(it)
        n += b["plans"].shape[0]
        kept.append(b)
    return n / (time.perf_counter() - t), kept


def train_rate(model, batches: list, steps: int) -> float:
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    model.train()

    def step(b):
        out = model(b)
        m = b["plans_mask"]
        loss = model.head.loss(out[m], b["cls"][m].long(), b["reward"][m])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step(batches[0])  # warm-up
    t, n = time.perf_counter(), 0
    for i in range(steps):
        b = batches[1 + i % (len(batches) - 1)]
        step(b)
        n += b["plans"].shape[0]
    return n / (time.perf_counter() - t)


def latency(model, sample_batch, reps: int) -> float:
    model.eval()
    with torch.inference_mode():
        for _ in range(3):
            model(sample_batch)
        times = []
        for _ in range(reps):
            t = time.perf_counter()
            model(sample_batch)
            times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--experiment", default="quickstart", help="experiment of the training/data figures")
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("overrides", nargs="*", help="extra Hydra overrides, e.g. data.num_workers=2")
    args = ap.parse_args()
    data = args.data
    if data is None:
        data = REPO / "data" / "quickstart"
        if not (data / "manifest.json").is_file():
            sys.path.insert(0, str(REPO / "tests"))
            from model_data import write_dataset

            data = write_dataset(Path(tempfile.mkdtemp()) / "toy", {"train": 40, "val": 4, "test": 4},
                                 failures=10, num_plans=256)
            print(f"(no dataset given: toy data in {data})")
    threads = torch.get_num_threads()
    cfg = config(data, args.experiment, args.overrides)
    dm = hydra.utils.instantiate(cfg.data)
    model = hydra.utils.instantiate(cfg.model)
    d_rate, batches = data_rate(dm, args.batches)
    t_rate = train_rate(model, batches, args.batches)
    print(f"dataset {data}  experiment {args.experiment}  batch {cfg.data.batch_size}  "
          f"plans/sample {cfg.data.plans_per_sample}  workers {cfg.data.num_workers}  threads {threads}")
    print(f"{'DataModule':<28} {d_rate:9.1f} samples/s")
    print(f"{'training (fwd+bwd+step)':<28} {t_rate:9.1f} samples/s")
    print(f"{'ratio data / training':<28} {d_rate / t_rate:9.2f} x   (needs >= 3)")

    # Inference: default model, one scene, every plan (256 in generated data).
    from sparq.dataset.manifest import shard_paths
    from sparq.dataset.manifest import iter_shard
    from sparq.models.features import build_features, collate

    cfg0 = config(data, None, [])
    model0 = hydra.utils.instantiate(cfg0.model)
    g = next(iter_shard(shard_paths(data, "test")[0]))
    scene, failure = g.perceived_scene(0), g.labels["failure"][0]
    t_feat = []
    for _ in range(args.reps):
        t = time.perf_counter()
        x = build_features(scene, failure, g.plans, model0.feature_config)
        t_feat.append(time.perf_counter() - t)
    batch = collate([x], trim=False)
    n_params = sum(p.numel() for p in model0.parameters())
    print(f"\ninference, default model ({n_params / 1e6:.2f} M parameters), 1 scene x {g.plans.traj.shape[0]} plans "
          f"(padded to {model0.feature_config.max_agents} agents, {model0.feature_config.max_polylines} polylines)")
    print(f"{'features (numpy)':<28} {statistics.median(t_feat) * 1e3:9.2f} ms")
    for n in sorted({1, threads}):
        torch.set_num_threads(n)
        lat = latency(model0, batch, args.reps)
        total = lat + statistics.median(t_feat)
        print(f"{f'network, {n} thread(s)':<28} {lat * 1e3:9.2f} ms   {1 / lat:7.1f} Hz   "
              f"(with features {1 / total:6.1f} Hz)")
    torch.set_num_threads(threads)


if __name__ == "__main__":
    main()
