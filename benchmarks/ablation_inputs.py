"""The planner's score as an input, and the heads that use it (docs/benchmarks.md, "Inputs x
heads"): SPARQ trained per input variant (``+model/inputs=paper|rules|rules_effect|rules_collision``)
on the settings of the matrix, scored on its test sets beside the rule check, the Monte-Carlo rule
check and the reachability baselines of that setting (``benchmarks/report_matrix.py``).

    python benchmarks/ablation_inputs.py [--work DIR] [--settings noisy/actual,exact/predicted]
        [--variants paper,rules,rules_effect,rules_collision] [--summary]

Per setting it uses (and generates unless complete) the matrix's quickstart training set and test
set (300 test scenes, 600 samples; 1 000 calib scenes for the conformal threshold). The variant
``paper`` is the matrix's own SPARQ run (``<setting>/run``); the others train into
``<setting>/inputs/<variant>`` with the quickstart recipe. ``evaluate.py`` then scores SPARQ alone
(``<setting>/inputs/<variant>/eval``; the monitor computes the planner's labels itself, so its Hz
include them), and every other method once per setting (``<setting>/eval_methods``, the
Monte-Carlo rule check at each K of ``--mc``). Every step is skipped when its output is complete,
so a rerun resumes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import report_matrix as rm  # noqa: E402

REPO = rm.REPO
SPARQ_ONLY = ["methods.baselines=[]", "methods.rule_check=false", "methods.monte_carlo.draws=[]",
              "methods.ignore_monitor=false", "methods.always_critical=false", "figures.enabled=false"]


def variant(work: Path, name: str, v: str, a: argparse.Namespace) -> None:
    d = rm.datasets(work, name, True, a)
    if v == "paper":
        ckpt = rm.train(d, d / "run", d / "trained.json", [], d / "logs" / "train.log")
    else:
        out = d / "inputs" / v
        ckpt = rm.train(d, out / "run", out / "trained.json", [f"+model/inputs={v}"], out / "train.log")
    ev = d / "inputs" / v / "eval"
    if not (ev / "metrics.json").is_file():
        rm.run([sys.executable, "evaluate.py", f"data.dir={d / 'test'}", f"ckpt={ckpt}", *SPARQ_ONLY,
                "conformal.draws=10", f"runtime.threads={a.threads}", f"out_dir={ev}", f"hydra.run.dir={ev}"],
               d / "inputs" / v / "evaluate.log")


def other_methods(work: Path, name: str, a: argparse.Namespace) -> None:
    """Every other method on the setting's test set, with this code's populations
    (``<setting>/eval_methods``): the reachability baselines, the rule check, the Monte-Carlo rule
    check at each K of ``--mc`` (the largest ones run at SPARQ's speed or slower), Ignore monitor,
    Always Critical."""
    d = rm.datasets(work, name, False, a)
    ev = d / "eval_methods"
    if not (ev / "metrics.json").is_file():
        rm.run([sys.executable, "evaluate.py", f"data.dir={d / 'test'}", "methods.sparq=false",
                "data.calibration_split=null", f"methods.monte_carlo.draws=[{a.mc}]", "figures.enabled=false",
                f"runtime.threads={a.threads}", f"out_dir={ev}", f"hydra.run.dir={ev}"], d / "logs" / "evaluate_methods.log")


ROW = ("| {name} | {all} | {changed} | {changed_rec} | {agent} | {agent_rec} | {cand} | {cand_rec} | {cand_prec} | {hz} |")


def _row(name: str, r: dict) -> str:
    hz = (r.get("runtime") or {}).get("hz")
    return ROW.format(name=name, all=rm._cell(r["all_plans"], "f1_macro"), changed=rm._cell(r["changed_plans"], "f1_macro"),
                      changed_rec=rm._cell(r["changed_plans"], "recall_critical"),
                      agent=rm._cell(r.get("agent_changed_plans") or {}, "f1_macro"),
                      agent_rec=rm._cell(r.get("agent_changed_plans") or {}, "recall_critical"),
                      cand=rm._cell(r["candidates"], "f1_macro"), cand_rec=rm._cell(r["candidates"], "recall_critical"),
                      cand_prec=rm._cell(r["candidates"], "precision_critical"), hz="-" if hz is None else f"{hz:.1f}")


def summary(work: Path, settings: list[str], variants: list[str]) -> str:
    lines = []
    for name in settings:
        d = work / name.replace("/", "_")
        lines.append(f"\n#### {name.replace('/', ' reports, ')} futures\n")
        lines.append("| method | all plans macro F1 | changed plans macro F1 | changed Critical recall | "
                     "missed agent's plans macro F1 | their Critical recall | "
                     "candidates macro F1 | candidates Critical recall | candidates Critical precision | Hz |")
        lines.append("|---|---|---|---|---|---|---|---|---|---|")
        for v in variants:
            f = d / "inputs" / v / "eval" / "metrics.json"
            if f.is_file():
                for r in json.loads(f.read_text())["methods"].values():
                    lines.append(_row(f"SPARQ, inputs {v}", r))
        base = d / "eval_methods" / "metrics.json"  # the other methods, scored with this code's populations
        base = base if base.is_file() else d / "eval" / "metrics.json"
        if base.is_file():
            for mname, r in json.loads(base.read_text())["methods"].items():
                if mname != "SPARQ":
                    lines.append(_row(mname, r))
        for v in variants:
            f = d / "inputs" / v / "eval" / "metrics.json"
            cov = (((json.loads(f.read_text()).get("conformal") or {}).get("test") or {}).get("draws")
                   if f.is_file() else None)
            if cov:
                s = cov["scenes_all_caught"]
                lines.append(f"\n{v}: conformal coverage {s['mean']:.3f} (sd {s['std']:.3f}, {cov['count']} draws)")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, default=REPO / "outputs" / "report_matrix")
    p.add_argument("--settings", default="noisy/actual,exact/predicted")
    p.add_argument("--variants", default="paper,rules,rules_effect,rules_collision")
    p.add_argument("--test-scenes", type=int, default=1300)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--mc", default="16,64,192")
    p.add_argument("--summary", action="store_true")
    a = p.parse_args()
    settings = [s for s in a.settings.split(",") if s]
    variants = [v for v in a.variants.split(",") if v]
    if not a.summary:
        for v in variants:  # every setting of a variant first: the first rows land early
            for name in settings:
                variant(a.work, name, v, a)
        for name in settings:
            other_methods(a.work, name, a)
    print(summary(a.work, settings, variants))


if __name__ == "__main__":
    main()
