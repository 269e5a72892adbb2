"""Paired comparison of closed-loop arms from a run's ``episodes.json``: the difference of two
arms' shares of preventable collisions prevented, of their progress (relative to perfect
perception) and of their false interventions, each with a paired bootstrap interval over
episodes (the same resamples for both arms, no monitor and perfect perception).

    python benchmarks/closed_loop_compare.py RUN_DIR [--arm sparq] [--against rule_check mc_rule_check ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sparq.models.intervals import bootstrap_counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--arm", default="sparq")
    ap.add_argument("--against", nargs="*", default=None)
    ap.add_argument("--replicates", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    per = json.loads((a.run / "episodes.json").read_text())
    arms = list(per[0])
    against = a.against or [x for x in arms if x not in (a.arm, "perfect", "no_monitor")]
    E = len(per)
    w = bootstrap_counts(E, a.replicates, a.seed) / E  # [B, E]

    def col(arm: str, m: str) -> np.ndarray:
        return np.array([e[arm][m] for e in per], np.float64)

    nm, pf = w @ col("no_monitor", "collision"), w @ col("perfect", "collision")
    ok = nm - pf > 0
    prog_pf = w @ col("perfect", "progress")

    def stats(arm: str) -> dict[str, np.ndarray]:
        return {"prevented": (nm - w @ col(arm, "collision"))[ok] / (nm - pf)[ok],
                "progress": (w @ col(arm, "progress"))[ok] / prog_pf[ok],
                "false": (w @ col(arm, "false_interventions"))[ok]}

    mine = stats(a.arm)
    print(f"{E} episodes, {ok.sum()} of {a.replicates} resamples with a preventable collision; "
          f"{a.arm} minus each arm, 95 % paired bootstrap interval:")
    print(f"| arm | prevented (pp) | progress vs perfect (pp) | false interventions / ep. |")
    print("|---|---|---|---|")
    for other in against:
        theirs = stats(other)
        cells = []
        for k, scale in (("prevented", 100), ("progress", 100), ("false", 1)):
            d = (mine[k] - theirs[k]) * scale
            lo, hi = np.quantile(d, [0.025, 0.975])
            cells.append(f"{np.mean(d):+.1f} [{lo:+.1f}, {hi:+.1f}]" if scale == 100 else
                         f"{np.mean(d):+.2f} [{lo:+.2f}, {hi:+.2f}]")
        print(f"| {other} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
