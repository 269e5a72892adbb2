"""Test fidelity against training scenes and model size at one training budget: where the curve
flattens on this machine.

    python benchmarks/bench_fidelity_curve.py [--data data/paper] [--experiment cpu_reference]
        [--steps 1600] [--scenes 400 4000 all] [--d-model 64] [--parallel 2] [--out outputs/fidelity_curve]
        [-- extra train.py overrides]

Each row is one ``python train.py`` run of the experiment with ``data.train_shards`` set to the
row's scenes (the first shards of each set; the datasets of ``generate.py`` hold 100 scene groups
per shard, so a row's scenes are rounded to whole shards), ``model.net.d_model`` to the row's
width and ``--steps`` training steps (the learning rate decays over them). Every row is tested on
the same test scenes (``data.test_shards`` / ``data.test_failures_per_scene``, by default 1 000
scenes x at most 2 failures) and reports 95 % intervals over those scenes. ``--parallel N`` runs
N rows at once, one thread each (on 2 cores, two one-thread runs train 1.4x more samples than
one two-thread run). A row whose ``test_metrics.json`` exists is not run again (the sweep
resumes). Printed: a markdown table, also written to ``<out>/table.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
ROW_METRICS = [("macro F1", "f1_macro"), ("Critical recall", "recall_critical"),
               ("Critical precision", "precision_critical"), ("balanced accuracy", "acc_balanced")]


def shards_per_set(data: Path, scenes: str) -> tuple[int | None, int]:
    """(``data.train_shards`` for about ``scenes`` training scenes, the scenes that many shards of
    each set hold); ``"all"``: (None, every training scene)."""
    train = [e for e in json.loads((data / "manifest.json").read_text())["shards"] if e["split"] == "train"]
    sets: dict[str, list[int]] = {}
    for e in train:
        sets.setdefault(e["set"], []).append(int(e["num_groups"]))
    if scenes == "all":
        return None, sum(sum(v) for v in sets.values())
    per_set = max(1, round(int(scenes) / len(sets) / int(train[0]["num_groups"])))
    return per_set, sum(sum(v[:per_set]) for v in sets.values())


def run_dir(out: Path, scenes: str, d_model: int) -> Path:
    return out / f"scenes{scenes}_d{d_model}"


def command(args: argparse.Namespace, scenes: str, d_model: int, shards: int | None) -> list[str]:
    per_epoch = min(args.steps, 800)
    if args.steps % per_epoch:
        raise SystemExit(f"--steps {args.steps}: must be a multiple of {per_epoch} (the epoch length)")
    return [sys.executable, "train.py", f"+experiment={args.experiment}", f"data.dir={args.data}",
            f"data.train_shards={'null' if shards is None else shards}", f"model.net.d_model={d_model}",
            f"data.train_batches_per_epoch={per_epoch}", f"trainer.max_epochs={args.steps // per_epoch}",
            f"data.test_shards={args.test_shards}", f"data.test_failures_per_scene={args.test_failures}",
            "logger=csv", "task_name=fidelity_curve", f"hydra.run.dir={run_dir(args.out, scenes, d_model)}",
            *args.overrides]


def row(out_dir: Path, scenes: int, d_model: int) -> str:
    m = json.loads((out_dir / "test_metrics.json").read_text())
    wall = out_dir / "wall_time.json"
    seconds = json.loads(wall.read_text())["seconds"] if wall.is_file() else None
    params = sum(t.numel() for t in torch.load(m["ckpt"], map_location="cpu", weights_only=False)["state_dict"].values())
    cells = [f"{m[f'test/{k}']:.3f} [{m[f'test/ci/{k}_low']:.3f}, {m[f'test/ci/{k}_high']:.3f}]" for _, k in ROW_METRICS]
    took = "" if seconds is None else f"{seconds / 60:.0f} min"
    return f"| {scenes:,} | {d_model} | {params / 1e6:.3f} M | {took} | " + " | ".join(cells) + " |"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=REPO / "data" / "paper")
    p.add_argument("--experiment", default="cpu_reference")
    p.add_argument("--steps", type=int, default=1600)
    p.add_argument("--scenes", nargs="+", default=["400", "4000", "all"])
    p.add_argument("--d-model", type=int, nargs="+", default=[64])
    p.add_argument("--test-shards", type=int, default=5)
    p.add_argument("--test-failures", type=int, default=2)
    p.add_argument("--parallel", type=int, default=2)
    p.add_argument("--out", type=Path, default=REPO / "outputs" / "fidelity_curve")
    p.add_argument("overrides", nargs="*", help="more train.py overrides (after --)")
    args = p.parse_args()
    args.out = args.out.resolve()
    todo, rows = [], []
    for scenes in args.scenes:
        shards, n = shards_per_set(args.data, scenes)
        for d in args.d_model:
            rows.append((run_dir(args.out, scenes, d), n, d))
            if not (rows[-1][0] / "test_metrics.json").is_file():
                todo.append((scenes, d, shards))
    env = {**os.environ, "OMP_NUM_THREADS": "1"} if args.parallel > 1 else dict(os.environ)
    running: list[tuple[subprocess.Popen, Path, float]] = []
    while todo or running:
        while todo and len(running) < args.parallel:
            scenes, d, shards = todo.pop(0)
            out_dir = run_dir(args.out, scenes, d)
            out_dir.mkdir(parents=True, exist_ok=True)
            log = open(out_dir / "train.out", "w")
            print(f"start: {scenes} scenes, d_model {d} -> {out_dir}", flush=True)
            running.append((subprocess.Popen(command(args, scenes, d, shards), cwd=REPO, env=env,
                                             stdout=log, stderr=subprocess.STDOUT), out_dir, time.time()))
        time.sleep(5)
        for proc, out_dir, t0 in list(running):
            if proc.poll() is not None:
                running.remove((proc, out_dir, t0))
                if proc.returncode != 0:
                    raise SystemExit(f"{out_dir}: train.py exited with {proc.returncode} (see train.out there)")
                (out_dir / "wall_time.json").write_text(json.dumps({"seconds": time.time() - t0}))
    header = ("| training scenes | d_model | parameters | wall time (train + test) | "
              + " | ".join(name for name, _ in ROW_METRICS) + " |")
    lines = [header, "|" + " --- |" * (4 + len(ROW_METRICS))]
    lines += [row(out_dir, n, d) for out_dir, n, d in rows]
    table = "\n".join(lines)
    (args.out / "table.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
