"""Real logs mixed into training, evaluated leave-one-log-out (docs/benchmarks.md, "Real logs
mixed into training"): for each real log, SPARQ trained on the synthetic set plus every *other*
log (``data.extra_train``, a fixed share of the training samples), then every real scene scored
by the model that never saw its log (``evaluate.py sparq.folds=...``), beside the same recipe
without real scenes and the rule checks, intervals over logs.

    python benchmarks/real_lolo.py --logs DIR_OF_SD_PKL --synthetic DATASET [--work DIR]
        [--variant rules] [--share 0.3] [--report noisy] [--futures actual] [--folds-only] [--summary]

Each training is scored twice: by its checkpoint of the best validation epoch (the recipe's
choice, on synthetic val scenes) and by its final model. ``--folds-only`` skips the
synthetic-only model (for another ``--share`` beside a finished run).

``--synthetic``: a synthetic training set of the same report model and futures (the matrix's
quickstart set, ``benchmarks/report_matrix.py``); generated there with ``+dataset=quickstart``
when absent. Every step is skipped when its output is complete (datasets claim their folder,
a finished training leaves ``trained.json``, an evaluation its ``metrics.json``), so a rerun
resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import report_matrix as rm  # noqa: E402

from sparq.dataset.manifest import iter_dataset, shard_paths  # noqa: E402
from sparq.dataset.shards import atomic_write_text  # noqa: E402

OTHERS = ["methods.rule_check=true", "methods.monte_carlo.draws=[16]", "methods.ignore_monitor=true"]
NO_OTHERS = ["methods.rule_check=false", "methods.monte_carlo.draws=[]", "methods.ignore_monitor=false"]


def generate_real(out: Path, logs: list[Path], a: argparse.Namespace, split: str) -> Path:
    """The scenes of ``logs`` as one dataset, every scene in ``split``."""
    splits = {s: (1.0 if s == split else 0.0) for s in ("train", "val", "test")}
    paths = ",".join(str(p) for p in logs)
    rm.run([sys.executable, "generate.py", "generator=scenarionet", f"generator.paths=[{paths}]",
            "dataset.num_scenes=null", "dataset.name=real", "dataset.set_name=real",
            f"dataset.failures_per_scene={a.failures}", f"failure/report={a.report}", f"labels.futures={a.futures}",
            "dataset.progress=false", "dataset.splits={" + ", ".join(f"{k}: {v}" for k, v in splits.items()) + "}",
            f"out_dir={out}", f"hydra.run.dir={out.parent / (out.name + '_logs')}"], out.parent / f"{out.name}.log")
    return out


def log_ids(data: Path, split: str) -> set[str]:
    return {str(g.meta.get("log_id") or g.key) for g in iter_dataset(shard_paths(data, split))}


def train(run_dir: Path, overrides: list[str], a: argparse.Namespace) -> Path:
    """The quickstart recipe with ``--variant`` inputs (plus ``overrides``) on ``--synthetic``,
    resumed from its last checkpoint; the best checkpoint, recorded in ``run_dir/../trained.json``."""
    return rm.train(run_dir.parent, run_dir, run_dir.parent / "trained.json", [f"+model/inputs={a.variant}", *overrides],
                    run_dir.parent / "train.log", data_dir=a.synthetic)


def evaluate(out: Path, real: Path, sparq: list[str], others: list[str], a: argparse.Namespace) -> None:
    if not (out / "metrics.json").is_file():
        rm.run([sys.executable, "evaluate.py", f"data.dir={real}", *sparq, *others, "data.calibration_split=null",
                "data.selection_split=null", "metrics.cluster=log", "methods.baselines=[]", "methods.always_critical=false",
                "figures.enabled=false", f"runtime.threads={a.threads}", f"out_dir={out}", f"hydra.run.dir={out}"],
               out.parent / f"{out.name}.log")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=Path, help="a folder of ScenarioNet logs (sd_*.pkl), one fold per log")
    ap.add_argument("--synthetic", type=Path, help="the synthetic training set (generated when absent)")
    ap.add_argument("--work", type=Path, default=rm.REPO / "outputs" / "real_lolo")
    ap.add_argument("--variant", default="rules", help="model/inputs of every training")
    ap.add_argument("--share", type=float, default=0.3, help="share of the training samples from the real logs")
    ap.add_argument("--report", default="noisy")
    ap.add_argument("--futures", default="actual")
    ap.add_argument("--failures", type=int, default=5, help="failures per real scene")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--folds-only", action="store_true",
                    help="skip the synthetic-only model (another share beside a finished run)")
    ap.add_argument("--summary", action="store_true", help="only print the table of what has finished")
    a = ap.parse_args()
    w = a.work
    if not a.summary:
        if a.logs is None or a.synthetic is None:
            ap.error("--logs and --synthetic are needed (except with --summary)")
        logs = sorted(a.logs.glob("**/sd_*.pkl"))
        if len(logs) < 2:
            ap.error(f"{a.logs}: {len(logs)} ScenarioNet logs (sd_*.pkl) found; leave-one-log-out needs at least 2")
        rm.run([sys.executable, "generate.py", "+dataset=quickstart", f"out_dir={a.synthetic}", f"failure/report={a.report}",
                f"labels.futures={a.futures}", "dataset.progress=false",
                f"hydra.run.dir={a.synthetic.parent / (a.synthetic.name + '_logs')}"], w / "generate_synthetic.log")
        real = generate_real(w / "real", logs, a, "test")
        every = log_ids(real, "test")
        folds, last = {}, {}
        for held in logs:
            f = w / "folds" / held.stem
            train_real = generate_real(f / "train_real", [p for p in logs if p != held], a, "train")
            held_ids = every - log_ids(train_real, "train")
            if len(held_ids) != 1:
                raise RuntimeError(f"{held}: {len(held_ids)} log ids outside its fold's training logs ({held_ids})")
            ckpt = train(f / "run", [f"data.extra_train=[{{dir: {train_real}, share: {a.share}}}]"], a)
            held_id = held_ids.pop()
            folds[held_id], last[held_id] = str(ckpt), str(f / "run" / "checkpoints" / "last.ckpt")
        atomic_write_text(w / "folds.json", json.dumps({"by_log": folds}, indent=1))
        atomic_write_text(w / "folds_last.json", json.dumps({"by_log": last}, indent=1))
        evaluate(w / "eval_lolo", real, [f"sparq.folds={w / 'folds.json'}"], NO_OTHERS if a.folds_only else OTHERS, a)
        # the final models too: the recipe keeps the best epoch on 20 synthetic val scenes, a noisy choice
        evaluate(w / "eval_lolo_last", real, [f"sparq.folds={w / 'folds_last.json'}"], NO_OTHERS, a)
        if not a.folds_only:
            synthetic_only = train(w / "synthetic_only" / "run", [], a)
            evaluate(w / "eval_synthetic_only", real, [f"ckpt={synthetic_only}"], NO_OTHERS, a)
            evaluate(w / "eval_synthetic_only_last", real,
                     [f"ckpt={w / 'synthetic_only' / 'run' / 'checkpoints' / 'last.ckpt'}"], NO_OTHERS, a)
    print(summary(w))


EVALS = (("eval_lolo", "SPARQ, real logs mixed in (leave-one-log-out), best val epoch"),
         ("eval_lolo_last", "SPARQ, real logs mixed in (leave-one-log-out), final model"),
         ("eval_synthetic_only", "SPARQ, synthetic only, best val epoch"),
         ("eval_synthetic_only_last", "SPARQ, synthetic only, final model"))
POPS = (("all_plans", "f1_macro"), ("all_plans", "recall_critical"), ("all_plans", "precision_critical"),
        ("changed_plans", "f1_macro"), ("agent_changed_plans", "f1_macro"), ("candidates", "f1_macro"),
        ("candidates", "recall_critical"), ("candidates", "precision_critical"))


def summary(w: Path) -> str:
    lines = ["| method | all plans macro F1 | Critical recall | Critical precision | changed plans macro F1 | "
             "missed agent's plans macro F1 | candidates macro F1 | candidates Critical recall | "
             "candidates Critical precision |", "|---" * 9 + "|"]
    for ev, label in EVALS:
        f = w / ev / "metrics.json"
        if not f.is_file():
            continue
        m = json.loads(f.read_text())
        for name, r in m["methods"].items():
            shown = label if name == "SPARQ" else name
            lines.append(f"| {shown} | " + " | ".join(rm._cell(r.get(pop) or {}, k) for pop, k in POPS) + " |")
    lines += ["", "all plans macro F1 per log (point estimates):", ""]
    logs: list[str] = []
    rows = []
    for ev, label in EVALS:
        f = w / ev / "metrics.json"
        if f.is_file():
            for name, r in json.loads(f.read_text())["methods"].items():
                per = r["all_plans"].get("by_log") or {}
                logs = logs or sorted(per)
                rows.append(f"| {label if name == 'SPARQ' else name} | "
                            + " | ".join(f"{per[g]['f1_macro']:.2f}" if g in per else "-" for g in logs) + " |")
    lines += ["| method | " + " | ".join(logs) + " |", "|---" * (len(logs) + 1) + "|", *rows]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
