"""Generation time of the report models and label futures, side by side in one run
(docs/benchmarks.md, "Generation with report models and label futures").

    python benchmarks/bench_generation.py [--work DIR] [--scenes 400] [--failures 25] [--rounds 2]

Generates the quickstart-sized set (one job, one process) once per variant and round, the
variants interleaved so that a change of machine load hits all of them alike, each into a fresh
folder, and prints each variant's samples/s (median over rounds) and its ratio to the paper's
data (exact reports, predicted futures).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VARIANTS = (("exact", "predicted"), ("noisy", "predicted"), ("position", "predicted"), ("noisy", "actual"))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, default=REPO / "outputs" / "bench_generation")
    p.add_argument("--scenes", type=int, default=400)
    p.add_argument("--failures", type=int, default=25)
    p.add_argument("--rounds", type=int, default=2)
    a = p.parse_args()
    rates: dict[tuple[str, str], list[float]] = {v: [] for v in VARIANTS}
    for r in range(a.rounds):
        for report, futures in VARIANTS:
            out = a.work / f"{report}_{futures}"
            if out.exists():  # a fresh folder each round: only ever remove a dataset this script wrote
                if not (out / "jobs" / "config.yaml").is_file():
                    raise SystemExit(f"{out} exists and is not a dataset written by generate.py; "
                                     "choose another --work")
                shutil.rmtree(out)
            subprocess.run([sys.executable, "generate.py", f"out_dir={out}", f"failure/report={report}",
                            f"labels.futures={futures}", "dataset.progress=false", f"dataset.num_scenes={a.scenes}",
                            f"dataset.failures_per_scene={a.failures}", "dataset.scenes_per_shard=20",
                            f"hydra.run.dir={a.work / 'logs' / f'{report}_{futures}_{r}'}"],
                           check=True, cwd=REPO, capture_output=True)
            job = json.loads((out / "manifest.json").read_text())["throughput"]["jobs"][0]
            rates[(report, futures)].append(job["samples_per_s"])
            print(f"round {r}: {report:8s} {futures:9s} {job['samples_per_s']:7.1f} samples/s "
                  f"({job['seconds']:.1f} s; scene {job['timings']['scene']:.1f} s, tree {job['timings']['tree']:.1f} s, "
                  f"labels {job['timings']['label']:.1f} s)", flush=True)
    base = statistics.median(rates[VARIANTS[0]])
    print("\n| reports | label futures | samples/s (median of rounds) | time vs exact/predicted |")
    print("|---|---|---|---|")
    for v in VARIANTS:
        m = statistics.median(rates[v])
        print(f"| {v[0]} | {v[1]} | {m:.0f} | {base / m:.2f}x |")


if __name__ == "__main__":
    main()
