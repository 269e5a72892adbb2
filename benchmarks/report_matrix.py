"""The comparison SPARQ can lose (docs/benchmarks.md, "The matrix"): report model x label futures
x method on all plans, changed plans and candidates, intervals over scenes, Hz in one run.

    python benchmarks/report_matrix.py [--work DIR] [--settings noisy/actual,noisy/predicted,...]
        [--sparq noisy/actual,...] [--test-scenes 1300] [--mc 1,4,16,64]

Per setting (report model / label futures):
1. the quickstart training set of that setting (``+dataset=quickstart``, 400 scenes x 25 failures);
2. a test set of that setting, the same scenes for every setting (seed 21): 1 000 calib scenes
   (the conformal threshold, ``conformal.draws=10``) and 300 test scenes, 2 failures each;
3. for the settings named by ``--sparq``: SPARQ trained on (1) with the quickstart recipe;
4. ``evaluate.py`` on (2) with every method: SPARQ (where trained), the rule check on the report,
   the Monte-Carlo rule check at each K of ``--mc``, FRT-3D, FRT-4D, 2P-Game, Ignore monitor.

Every step is skipped when its output is complete (a dataset claims its folder; a finished
training leaves ``trained.json``; an evaluation its ``metrics.json``), so an interrupted run
resumes where it stopped. ``--summary`` only prints the table of what has finished.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from sparq.dataset.shards import atomic_write_text  # noqa: E402

POPULATIONS = ("all_plans", "changed_plans", "candidates")


def run(cmd: list[str], log: Path) -> None:
    log.parent.mkdir(parents=True, exist_ok=True)
    print("+", " ".join(cmd), flush=True)
    with log.open("a") as f:
        subprocess.run(cmd, check=True, cwd=REPO, stdout=f, stderr=subprocess.STDOUT)


def best_checkpoint(run_dir: Path) -> Path:
    found = sorted((run_dir / "checkpoints").glob("epoch_*.ckpt"))
    if not found:
        raise FileNotFoundError(f"{run_dir}/checkpoints: no best checkpoint")
    return found[-1]


def datasets(work: Path, name: str, train: bool, a: argparse.Namespace) -> Path:
    """The folder of setting ``name`` (report/futures) with its test set and, with ``train``, its
    quickstart training set (each generated unless complete)."""
    report, futures = name.split("/")
    d = work / f"{report}_{futures}"
    py = sys.executable
    common = [f"failure/report={report}", f"labels.futures={futures}", "dataset.progress=false"]
    if train:
        run([py, "generate.py", "+dataset=quickstart", f"out_dir={d / 'train'}", *common,
             f"hydra.run.dir={d / 'logs' / 'gen_train'}"], d / "logs" / "generate_train.log")
    calib = 1000 / a.test_scenes
    run([py, "generate.py", f"out_dir={d / 'test'}", *common, "dataset.seed=21", f"dataset.num_scenes={a.test_scenes}",
         "dataset.failures_per_scene=2", "dataset.scenes_per_shard=50",
         f"dataset.splits={{train: 0.0, val: 0.0, calib: {calib:.10f}, test: {1 - calib:.10f}}}",
         f"hydra.run.dir={d / 'logs' / 'gen_test'}"], d / "logs" / "generate_test.log")
    return d


def train(d: Path, run_dir: Path, marker: Path, overrides: list[str], log: Path, data_dir: Path | None = None) -> Path:
    """SPARQ trained on ``data_dir`` (default ``d/train``) with the quickstart recipe (plus
    ``overrides``) into ``run_dir``, resumed from its last checkpoint; the best checkpoint,
    recorded in ``marker`` (written atomically: a marker is a finished training)."""
    if not marker.is_file():
        last = run_dir / "checkpoints" / "last.ckpt"
        run([sys.executable, "train.py", "+experiment=quickstart", *overrides, f"data.dir={data_dir or d / 'train'}",
             "logger=csv", f"hydra.run.dir={run_dir}", *([f"ckpt_path={last}"] if last.is_file() else [])], log)
        atomic_write_text(marker, json.dumps({"ckpt": str(best_checkpoint(run_dir))}))
    return Path(json.loads(marker.read_text())["ckpt"])


def setting(work: Path, name: str, sparq: bool, a: argparse.Namespace) -> None:
    d = datasets(work, name, sparq, a)
    py = sys.executable
    over = []
    if sparq:
        ckpt = train(d, d / "run", d / "trained.json", [], d / "logs" / "train.log")
        over = [f"ckpt={ckpt}", "conformal.draws=10"]
    else:
        over = ["methods.sparq=false", "data.calibration_split=null"]
    if not (d / "eval" / "metrics.json").is_file():
        run([py, "evaluate.py", f"data.dir={d / 'test'}", *over, f"methods.monte_carlo.draws=[{a.mc}]",
             "figures.enabled=false", f"runtime.threads={a.threads}", f"out_dir={d / 'eval'}",
             f"hydra.run.dir={d / 'eval'}"], d / "logs" / "evaluate.log")


def _cell(m: dict, key: str) -> str:
    e = m.get(key) or {}
    v, lo, hi = e.get("value"), e.get("low"), e.get("high")
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.2f} [{lo:.2f}, {hi:.2f}]"


def summary(work: Path) -> str:
    lines = []
    for d in sorted(p for p in work.iterdir() if (p / "eval" / "metrics.json").is_file()):
        m = json.loads((d / "eval" / "metrics.json").read_text())
        pops = m.get("populations", {})
        lines.append(f"\n#### {d.name.replace('_', ' reports, ')} futures\n")
        lines.append("scenes / plans: " + ", ".join(
            f"{p.replace('_', ' ')} {pops.get(p, {}).get('scenes', '?')} / {pops.get(p, {}).get('plans', '?')}"
            for p in POPULATIONS))
        cov = ((m.get("conformal") or {}).get("test") or {}).get("draws")
        if cov:
            s = cov["scenes_all_caught"]
            lines.append(f"\nconformal (alpha {m['conformal'].get('alpha')}, {cov['count']} calibration draws): test "
                         f"scenes with every Critical plan flagged {s['mean']:.3f} (sd {s['std']:.3f}, "
                         f"range {s['min']:.3f}-{s['max']:.3f})")
        lines.append("\n| method | all plans macro F1 | changed plans macro F1 | changed Critical recall | "
                     "candidates macro F1 | candidates Critical recall | candidates Critical precision | Hz |")
        lines.append("|---|---|---|---|---|---|---|---|")
        for name, r in m["methods"].items():
            hz = (r.get("runtime") or {}).get("hz")
            lines.append(f"| {name} | {_cell(r['all_plans'], 'f1_macro')} | {_cell(r['changed_plans'], 'f1_macro')} | "
                         f"{_cell(r['changed_plans'], 'recall_critical')} | {_cell(r['candidates'], 'f1_macro')} | "
                         f"{_cell(r['candidates'], 'recall_critical')} | {_cell(r['candidates'], 'precision_critical')} | "
                         f"{'-' if hz is None else f'{hz:.1f}'} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, default=REPO / "outputs" / "report_matrix")
    p.add_argument("--settings", default="noisy/actual,noisy/predicted,exact/predicted,position/actual,"
                                         "exact/actual,position/predicted")
    p.add_argument("--sparq", default="noisy/actual,noisy/predicted,exact/predicted")
    p.add_argument("--test-scenes", type=int, default=1300)
    p.add_argument("--mc", default="1,4,16,64")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--summary", action="store_true")
    a = p.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    if not a.summary:
        trained = set(filter(None, a.sparq.split(",")))
        for name in filter(None, a.settings.split(",")):
            setting(a.work, name, name in trained, a)
    print(summary(a.work))


if __name__ == "__main__":
    main()
