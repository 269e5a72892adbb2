"""Dataset generation throughput and size, extrapolated to the paper's 1.56 M samples.

    python benchmarks/bench_generate.py [--scenes 200] [--jobs 2] [generate.py overrides ...]

(e.g. ``labels.futures=actual`` or ``failure/report=exact``: the defaults are noisy reports and
predicted futures)

Generates a slice of each paper set (25 failures per scene and 1 failure per scene) with
``--jobs`` processes side by side (the jobs of one multirun), measures samples/s and bytes per
sample, and extrapolates to 60 000 x 25 + 60 000 x 1 samples on the same machine.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PAPER = {"multi": (60000, 25), "single": (60000, 1)}


def run_set(out: Path, scenes: int, k: int, jobs: int, overrides: list[str]) -> dict:
    """Run ``jobs`` generate.py processes in parallel on one set; wall time and sizes."""
    t0 = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, str(REPO / "generate.py"), f"out_dir={out}",
                               f"dataset.num_scenes={scenes}", f"dataset.failures_per_scene={k}",
                               "dataset.scenes_per_shard=10", f"dataset.job={j}", f"dataset.num_jobs={jobs}",
                               "dataset.progress=false", f"hydra.run.dir={out}/hydra/{j}", *overrides],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) for j in range(jobs)]
    for p in procs:
        _, err = p.communicate()
        if p.returncode:
            raise RuntimeError(err.decode()[-2000:])
    wall = time.perf_counter() - t0
    m = json.loads((out / "manifest.json").read_text())
    samples = m["stats"]["samples"]
    startup = max(json.loads(p.read_text())["seconds"] for p in (out / "jobs").glob("job-*.json"))
    return {"samples": samples, "wall_s": wall, "samples_per_s": samples / wall,
            "samples_per_s_excl_startup": samples / startup, "bytes": m["bytes_total"],
            "bytes_per_sample": m["bytes_total"] / samples}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, default=200, help="scenes per set in the measured slice")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("overrides", nargs="*", help="generate.py overrides, e.g. labels.futures=actual")
    a = p.parse_args()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, (_, k) in PAPER.items():
            results[name] = run_set(Path(tmp) / name, a.scenes, k, a.jobs, a.overrides)
    total_s = total_b = 0.0
    print(f"{'set':8} {'samples':>8} {'samples/s':>10} {'(no startup)':>12} {'bytes/sample':>13}")
    for name, r in results.items():
        n, k = PAPER[name]
        total_s += n * k / r["samples_per_s_excl_startup"]
        total_b += n * k * r["bytes_per_sample"]
        print(f"{name:8} {r['samples']:8d} {r['samples_per_s']:10.1f} {r['samples_per_s_excl_startup']:12.1f} "
              f"{r['bytes_per_sample']:13.0f}")
    print(f"paper scale (60 000 x 25 + 60 000 x 1 = 1.56 M samples) with {a.jobs} processes on this machine: "
          f"{total_s / 3600:.2f} h, {total_b / 1e9:.1f} GB")
    rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # KiB on Linux
    print(f"largest resident memory of one generator process: {rss:.0f} MiB")


if __name__ == "__main__":
    main()
