"""Training speed on this machine, the settings side by side in one run: training samples/s of
one experiment under thread counts, batch sizes, plans per sample and CPU autocast.

    python benchmarks/bench_train_speed.py [--data DIR] [--experiment quickstart] [--steps 6] [--rounds 3]

A sample is one monitored scene (scene group x failure). Each variant trains a fresh copy of the
experiment's model (same seed) on batches read beforehand from the experiment's DataModule with
that variant's ``batch_size`` and ``plans_per_sample`` (so reading is not timed), through the
LightningModule's own training step (forward, loss, training metrics) plus backward and an Adam
step. Variants run in turns, ``--steps`` steps each per round, over ``--rounds`` rounds: a
machine that slows down mid-run slows every variant alike. Printed per variant: median samples/s
over the rounds and the ratio to the first variant (the experiment as configured). The
DataModule's own rate, features included, is timed once per batch size / plans setting, so the
table also says whether loading keeps up (``data / train`` >= 3).

``torch.compile`` is not among the default variants: on this CPU its first step compiles for
minutes and the compiled steps were no faster than eager (docs/benchmarks.md, "Training speed");
``--compile`` adds it.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import torch
from omegaconf import open_dict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_training import REPO, config  # noqa: E402  (the experiment's config, as bench_training composes it)


@dataclass
class Variant:
    name: str
    threads: int
    batch_size: int
    plans_per_sample: int | None
    autocast: bool = False
    compile: bool = False
    rates: list[float] = field(default_factory=list)


def read_batches(cfg, batch_size: int, plans: int | None, n: int) -> tuple[list, float]:
    """``n`` training batches of the DataModule with these settings, and its rate (samples/s)."""
    with open_dict(cfg):
        cfg.data.batch_size, cfg.data.plans_per_sample = batch_size, plans
    dm = hydra.utils.instantiate(cfg.data)
    it = iter(dm.train_dataloader())
    next(it)  # worker start, first shards
    t, out = time.perf_counter(), []
    for _ in range(n):
        out.append(next(it))
    return out, sum(b["plans"].shape[0] for b in out) / (time.perf_counter() - t)


def train_steps(model, opt, batches: list, steps: int, start: int, autocast: bool) -> float:
    """Samples/s of ``steps`` training steps (the module's training step, backward, Adam)."""
    cast = torch.autocast("cpu", dtype=torch.bfloat16) if autocast else contextlib.nullcontext()
    t, n = time.perf_counter(), 0
    for i in range(steps):
        b = batches[(start + i) % len(batches)]
        with cast:
            loss = model.training_step(b, i)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        n += b["plans"].shape[0]
    return n / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=REPO / "data" / "quickstart")
    ap.add_argument("--experiment", default="quickstart")
    ap.add_argument("--steps", type=int, default=6, help="training steps per variant and round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--compile", action="store_true", help="add a torch.compile variant (slow to compile)")
    ap.add_argument("overrides", nargs="*", help="extra Hydra overrides of the experiment")
    args = ap.parse_args()
    if not (args.data / "manifest.json").is_file():
        sys.exit(f"--data {args.data}: no manifest.json (write one with generate.py, e.g. `make demo`)")
    warnings.filterwarnings("ignore", message=".*self.log.*")  # no Trainer: the module's logging is a no-op
    cfg = config(args.data, args.experiment, args.overrides)
    B, P, T = int(cfg.data.batch_size), cfg.data.plans_per_sample, torch.get_num_threads()
    variants = [Variant(f"as configured (batch {B}, {P} plans, {T} threads, fp32)", T, B, P),
                Variant("1 thread", 1, B, P),
                Variant(f"batch {B // 2}", T, B // 2, P), Variant(f"batch {B * 2}", T, B * 2, P),
                Variant("bf16 autocast", T, B, P, autocast=True)]
    if P is not None:  # (None: every plan)
        variants[4:4] = [Variant(f"{P // 2} plans per sample", T, B, P // 2),
                         Variant(f"{P * 2} plans per sample", T, B, P * 2),
                         Variant(f"batch {B // 2} and {P // 2} plans per sample", T, B // 2, P // 2)]
    if args.compile:
        variants.append(Variant("torch.compile", T, B, P, compile=True))
    need = args.steps * args.rounds + 1
    data, data_rate = {}, {}
    for v in variants:
        key = (v.batch_size, v.plans_per_sample)
        if key not in data:
            data[key], data_rate[key] = read_batches(cfg, *key, min(need, 12))
    models = []
    for v in variants:
        torch.manual_seed(0)
        model = hydra.utils.instantiate(cfg.model)
        model.train()
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        if v.compile:  # the forward that training_step calls through self(...), as Lightning compiles it
            model.forward = torch.compile(model.forward, dynamic=True)
        run = model
        torch.set_num_threads(v.threads)
        t = time.perf_counter()
        train_steps(run, opt, data[(v.batch_size, v.plans_per_sample)], 1, 0, v.autocast)  # warm-up (compiles)
        if v.compile:
            print(f"# torch.compile: first step {time.perf_counter() - t:.0f} s")
        models.append((run, opt))
    for r in range(args.rounds):
        for v, (run, opt) in zip(variants, models):
            torch.set_num_threads(v.threads)
            v.rates.append(train_steps(run, opt, data[(v.batch_size, v.plans_per_sample)], args.steps,
                                       1 + r * args.steps, v.autocast))
    torch.set_num_threads(T)
    base = statistics.median(variants[0].rates)
    print(f"# dataset {args.data}, experiment {args.experiment}, {args.rounds} rounds x {args.steps} steps per variant")
    print("| variant | training samples/s (median over rounds) | vs as configured | DataModule samples/s | data / train |")
    print("| --- | --- | --- | --- | --- |")
    for v in variants:
        rate = statistics.median(v.rates)
        d = data_rate[(v.batch_size, v.plans_per_sample)]
        print(f"| {v.name} | {rate:.1f} | {rate / base:.2f}x | {d:.0f} | {d / rate:.1f}x |", flush=True)


if __name__ == "__main__":
    main()
