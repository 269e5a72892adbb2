"""The generator's per-scene time, two checkouts side by side (before / after a change).

    OMP_NUM_THREADS=1 python benchmarks/bench_pipeline_ab.py BEFORE_DIR AFTER_DIR [--failures 1] [--scenes 60] [--reps 2]

Each checkout's own code runs in its own process (``PYTHONPATH`` = the checkout) on the same
scene seeds of the paper dataset's set with ``--failures`` failures per scene: the scene, its
tree, the labels of every failure and the encoding of the scene group. The processes alternate
``--reps`` times, so a machine whose load drifts hits both alike. It prints the CPU time per scene
group (process time: start-up, compilation and warm-up excluded) per stage and the ratio of the
medians.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

# Runs inside the checkout under test: only what every version of the generator has.
CHILD = r"""
import json, sys, time
tree, k, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
sys.path.insert(0, tree)
from hydra import compose, initialize_config_dir
from sparq.dataset.generate import SetSpec, build_pipeline, scene_seed
from sparq.dataset.schema import encode_group
with initialize_config_dir(config_dir=f"{tree}/conf", version_base="1.3"):
    cfg = compose("generate", overrides=["+dataset=paper", "out_dir=unused"])
pipe = build_pipeline(cfg)
s = SetSpec("single" if k == 1 else "multi", 60000, k)
for i in range(3):  # compiled kernels, caches
    pipe.group(scene_seed(cfg.dataset, s, 50_000 + i), k)
for key in pipe.timings:
    pipe.timings[key] = 0.0
enc, t0 = 0.0, time.process_time()
for i in range(n):
    seed = scene_seed(cfg.dataset, s, i)
    scene, plans, labels = pipe.group(seed, k)
    t = time.process_time()
    encode_group(f"x-{i}", scene, plans, labels, {"seed": seed})
    enc += time.process_time() - t
total = time.process_time() - t0
print(json.dumps({"total": total / n, **{key: v / n for key, v in pipe.timings.items()}, "encode": enc / n}))
"""


def run(tree: Path, k: int, n: int) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, "-c", CHILD, str(tree), str(k), str(n)], env=env, cwd=tree,
                         capture_output=True, text=True)
    if out.returncode:
        raise RuntimeError(f"{tree}: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("before", type=Path)
    p.add_argument("after", type=Path)
    p.add_argument("--failures", type=int, default=1, help="failures per scene (the paper's sets: 25 and 1)")
    p.add_argument("--scenes", type=int, default=60)
    p.add_argument("--reps", type=int, default=2)
    a = p.parse_args()
    rows: dict[str, list[dict[str, float]]] = {"before": [], "after": []}
    for _ in range(a.reps):
        for name, tree in (("before", a.before), ("after", a.after)):
            r = run(tree.resolve(), a.failures, a.scenes)
            rows[name].append(r)
            print(f"{name:7} " + "  ".join(f"{k} {v * 1e3:.1f}" for k, v in r.items()) + "  (ms per scene group)",
                  flush=True)
    b, f = (np.median([r["total"] for r in rows[n]]) for n in ("before", "after"))
    print(f"median per scene group: before {b * 1e3:.1f} ms, after {f * 1e3:.1f} ms, ratio {b / f:.2f}x")


if __name__ == "__main__":
    main()
