"""Throughput of the synthetic scene source on one core.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 python benchmarks/bench_synthetic.py

Prints scenes/s over ``--seeds`` seeds (median of ``--repeats`` passes), the per-family rate
(each family forced, ``--family-seeds`` seeds each) and the interaction statistics of the seeds.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from hydra.utils import instantiate  # noqa: E402

from sparq.config import load_conf  # noqa: E402
from sparq.scenes.synthetic.stats import scene_stats, summarize  # noqa: E402


def rate(fn, n: int, repeats: int) -> tuple[float, float]:
    """Median calls/s of ``fn(i)`` for i in range(n) over ``repeats`` passes, by wall-clock time
    and by this process's CPU time (the latter is less disturbed by other work on the machine)."""
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        for i in range(n):
            fn(i)
        wall.append(n / (time.perf_counter() - t))
        cpu.append(n / (time.process_time() - c))
    return statistics.median(wall), statistics.median(cpu)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=300)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--family-seeds", type=int, default=100)
    p.add_argument("--no-stats", action="store_true")
    args = p.parse_args()
    source = instantiate(load_conf("generator/synthetic"))
    source.scene(0)  # warm caches and imports
    wall, cpu = rate(source.scene, args.seeds, args.repeats)
    print(f"synthetic source: {wall:.1f} scenes/s wall-clock, {cpu:.1f} scenes/s CPU time "
          f"(seeds 0..{args.seeds - 1}, median of {args.repeats}, one core)")
    for fam in source.families:
        wall, cpu = rate(lambda i, f=fam: source.scene(i, family=f), args.family_seeds, args.repeats)
        print(f"  {fam:15s} {wall:7.1f} scenes/s wall-clock, {cpu:7.1f} CPU time")
    if not args.no_stats:
        scenes = [source.scene(i) for i in range(args.seeds)]
        agents = sum(s.num_agents for s in scenes) / len(scenes)
        print(f"mean agents per scene: {agents:.1f}")
        for k, v in summarize([scene_stats(s) for s in scenes]).items():
            print(f"  {k:28s} {v:.3f}")


if __name__ == "__main__":
    main()
