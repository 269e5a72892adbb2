"""Loading speed of the ScenarioNet scene source (scenes per second, log cache cold and warm).

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 \
        .venv/bin/python benchmarks/bench_scenarionet.py [--paths DIR_OR_FILES ...] [--repeats 3]

Without ``--paths`` it reads the sample logs at ``$SPARQ_SCENARIONET_DIR`` (default
``../shared/data/scenarionet`` next to the repository). Figures (medians over the repeats):

- ``parse+convert``: one log read with the restricted unpickler and converted (map, tracks, lights);
- ``index``: a fresh source's first pass over all logs (parse, convert, cut, derive routes);
- ``cold``: every scene cut once, in index order, right after the cache was emptied (each log
  parsed once, then its scenes cut from the cache);
- ``warm``: every scene cut again with all logs cached;
- ``random, cache_logs=1``: scenes in random order with a one-log cache (the worst case).

``--logged-plans`` also evaluates the ego's own logged future as a plan (rule hierarchy,
``sparq.planning.labeller``) on every scene with a full logged horizon and prints the class
shares and per-rule violation rates as a markdown table (docs/data.md).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np

from sparq.config import load_conf
from sparq.scenes.scenarionet import ScenarioNetSource, load_log

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DIR = Path(os.environ.get("SPARQ_SCENARIONET_DIR", REPO.parent / "shared" / "data" / "scenarionet"))


def timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--paths", nargs="+", default=[str(DEFAULT_DIR)])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--random-scenes", type=int, default=50)
    ap.add_argument("--logged-plans", action="store_true", help="print the logged-plan rule table")
    args = ap.parse_args()

    cfg = load_conf("generator/scenarionet", paths=args.paths)
    probe = ScenarioNetSource.from_conf(cfg)
    files = probe.files
    per_log, index_s, cold_s, warm_s, random_s = [], [], [], [], []
    n = 0
    for _ in range(args.repeats):
        per_log.append(statistics.median(timed(lambda f=f: load_log(f, probe.cfg)) for f in files))
        src = ScenarioNetSource.from_conf(cfg)
        index_s.append(timed(lambda: len(src)))
        n = len(src)
        src.clear_cache()
        cold_s.append(timed(lambda: [src.scene(i) for i in range(n)]))
        warm_s.append(timed(lambda: [src.scene(i) for i in range(n)]))
        one = ScenarioNetSource.from_conf(load_conf("generator/scenarionet", paths=args.paths, cache_logs=1))
        len(one)
        picks = np.random.default_rng(0).integers(0, n, args.random_scenes)
        random_s.append(timed(lambda: [one.scene(int(i)) for i in picks]) / args.random_scenes)
    med = statistics.median
    print(f"ScenarioNet source: {len(files)} logs, {n} scenes (stride {probe.cfg.stride} steps), "
          f"skipped {dict(src.skipped)}")
    print(f"  scenes per log: {src.scenes_per_log()}")
    print(f"  parse+convert one log: {med(per_log) * 1e3:.0f} ms (median over logs)")
    print(f"  index (first pass, all logs): {med(index_s):.2f} s = {len(files) / med(index_s):.1f} logs/s")
    print(f"  cold (cache emptied, index order): {n / med(cold_s):.0f} scenes/s")
    print(f"  warm (all logs cached): {n / med(warm_s):.0f} scenes/s")
    print(f"  random order, cache_logs=1: {1 / med(random_s):.1f} scenes/s")
    if args.logged_plans:
        logged_plan_table(src)


def logged_plan_table(src: ScenarioNetSource) -> None:
    """Class shares and per-rule violation rates (robustness <= 0) of the logged plans."""
    from sparq.planning.labeller import label_plans
    from sparq.planning.plans import Plans
    from sparq.planning.rules import RULE_NAMES

    rows: dict[str, list] = {}
    t = time.perf_counter()
    for i in range(len(src)):
        if src.entry(i).future < src.cfg.horizon:
            continue
        scene = src.scene(i)
        lab = label_plans(scene.to_ego_frame(), Plans(traj=src.logged_plan(i)[None], mask=np.ones(1, bool)))
        rows.setdefault(scene.source.split("/")[-1], []).append((int(lab.cls[0]), lab.robustness[0]))
    elapsed = time.perf_counter() - t
    groups = dict(sorted(rows.items()))
    groups["all"] = [r for v in rows.values() for r in v]
    head = ["scenes", "Safe", "Risky", "Critical", *RULE_NAMES]
    print(f"\nLogged ego futures as plans ({len(groups['all'])} scenes with a full 5 s future, "
          f"labelled in {elapsed:.1f} s); rule columns: share of scenes violating the rule (rho <= 0)")
    print("| dataset | " + " | ".join(head) + " |")
    print("|" + "---|" * (len(head) + 1))
    for name, r in groups.items():
        cls = np.array([c for c, _ in r])
        rob = np.array([x for _, x in r])
        cells = [str(len(r))] + [f"{np.mean(cls == k):.1%}" for k in range(3)]
        cells += [f"{np.mean(rob[:, j] <= 0):.1%}" for j in range(len(RULE_NAMES))]
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
