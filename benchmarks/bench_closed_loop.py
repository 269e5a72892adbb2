"""Cost of the closed loop (``simulate.py``) per episode, and the wall time of a full run.

Runs the same episodes twice in this process (``workers=1``): with the planner arms only
(``perfect``, ``no_monitor``) and with every arm of ``conf/simulate.yaml``; prints wall and CPU seconds per
episode for each, the share of the monitor arms, and the wall time extrapolated to
``--target`` episodes on ``--workers`` processes (episodes are independent, so the wall time is
the per-episode cost times episodes over workers, on a machine with that many free cores).

    nice -n 10 python benchmarks/bench_closed_loop.py ckpt=PATH [--episodes 20] [--target 1000] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from hydra import compose, initialize_config_dir

from sparq.evaluation.closed_loop.run import run_episodes

CONF = Path(__file__).resolve().parents[1] / "conf"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--target", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("overrides", nargs="*", help="simulate.yaml overrides, e.g. ckpt=PATH")
    a = ap.parse_args()
    base = [f"episodes.count={a.episodes}", "workers=1", "figures.filmstrip=false", "paths.output_dir=.",
            "paths.root_dir=.", *a.overrides]
    planner_only = ["arms.sparq=false", "arms.baselines=[]", "arms.brake_on_report=false", "arms.rule_check=false"]
    print(f"load average at start: {os.getloadavg()}")
    results = {}
    for name, extra in (("planner arms (perfect, no_monitor)", planner_only), ("every arm", [])):
        with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
            cfg = compose("simulate", overrides=[*base, *extra])
        run_episodes(cfg, [0])  # warm-up: numba caches, monitor, tables
        t = time.perf_counter()
        _, secs, _ = run_episodes(cfg)
        wall = time.perf_counter() - t
        cpu = sum(s[1] for s in secs) / a.episodes
        results[name] = cpu
        print(f"{name}: {wall / a.episodes:.2f} s wall, {cpu:.2f} s CPU per episode")
    every = results["every arm"]
    print(f"monitor arms add {every - results['planner arms (perfect, no_monitor)']:.2f} s per episode")
    print(f"{a.target} episodes x every arm on {a.workers} free cores: about {every * a.target / a.workers / 60:.0f} min "
          "(CPU seconds per episode x episodes / workers)")
    print(f"load average at end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
