"""Table I and the other experiment tables as Markdown, CSV and JSON (written atomically)."""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from sparq.dataset.shards import atomic_write_text

# (metric key, column title) of Table I, in order.
TABLE1_COLUMNS = (
    ("f1_macro", "F1 macro"), ("f1_critical", "F1 Critical"),
    ("balanced_accuracy", "Bal. accuracy"), ("accuracy", "Accuracy"),
    ("precision_macro", "Precision macro"), ("precision_critical", "Precision Critical"),
    ("recall_macro", "Recall macro"), ("recall_critical", "Recall Critical"),
    ("auroc_critical", "AUROC Critical"),
)
POPULATIONS = (("all_plans", "all plans"), ("changed_plans", "changed plans (true class != perceived class)"),
               ("agent_changed_plans", "plans the missed agent changes (actual-futures data: its class with every "
                "agent predicted != perceived class)"),
               ("candidates", "candidate plans"))


def _fmt(e: Mapping[str, float] | None, interval: bool = True) -> str:
    if e is None or e.get("value") is None or (isinstance(e["value"], float) and math.isnan(e["value"])):
        return "-"
    if not interval or math.isnan(e.get("low", math.nan)):
        return f"{e['value']:.3f}"
    return f"{e['value']:.3f} [{e['low']:.2f}, {e['high']:.2f}]"


def _hz(rt: Mapping[str, Any] | None) -> str:
    return "-" if not rt or rt.get("hz") is None else f"{rt['hz']:.1f}"


def table1_markdown(metrics: Mapping[str, Any]) -> str:
    """Table I per population: one row per method, value [95 % interval over scenes]."""
    lines = []
    for pop, title in POPULATIONS:
        if pop not in metrics["populations"]:
            continue
        info = metrics["populations"][pop]
        lines.append(f"**Table I, {title}** ({info['plans']} plans of {info['samples']} samples in "
                     f"{info['scenes']} scenes; 95 % intervals over {metrics['cluster']}s)\n")
        lines.append("| Method | " + " | ".join(t for _, t in TABLE1_COLUMNS) + " | Runtime [Hz] |")
        lines.append("|---" * (len(TABLE1_COLUMNS) + 2) + "|")
        for name, m in metrics["methods"].items():
            cells = [_fmt(m[pop].get(k)) for k, _ in TABLE1_COLUMNS]
            lines.append(f"| {name} | " + " | ".join(cells) + f" | {_hz(m.get('runtime'))} |")
        lines.append("")
    return "\n".join(lines)


def table1_text(metrics: Mapping[str, Any]) -> str:
    """A compact console version (point estimates, macro (Critical) as in the paper)."""
    out = []
    w = max([18, *(len(name) + 2 for name in metrics["methods"])])
    for pop, title in POPULATIONS:
        if pop not in metrics["populations"]:
            continue
        out.append(f"Table I, {title}: macro (Critical)")
        out.append(f"{'method':<{w}}{'F1':>16}{'bal. acc':>10}{'acc':>8}{'precision':>16}{'recall':>16}"
                   f"{'AUROC':>8}{'Hz':>8}")
        for name, m in metrics["methods"].items():
            r = m[pop]

            def pair(a: str, b: str) -> str:
                return f"{r[a]['value']:.2f} ({r[b]['value']:.2f})"

            au = r.get("auroc_critical")
            au_s = "-" if au is None or math.isnan(au["value"]) else f"{au['value']:.3f}"
            out.append(f"{name:<{w}}{pair('f1_macro', 'f1_critical'):>16}{r['balanced_accuracy']['value']:>10.3f}"
                       f"{r['accuracy']['value']:>8.3f}{pair('precision_macro', 'precision_critical'):>16}"
                       f"{pair('recall_macro', 'recall_critical'):>16}{au_s:>8}{_hz(m.get('runtime')):>8}")
        out.append("")
    return "\n".join(out)


def table1_csv(metrics: Mapping[str, Any]) -> str:
    """Long format: population, method, metric, value, low, high (runtime rows: metric ``hz``)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["population", "method", "metric", "value", "low", "high"])
    for pop, _ in POPULATIONS:
        if pop not in metrics["populations"]:
            continue
        for name, m in metrics["methods"].items():
            for k, _ in TABLE1_COLUMNS:
                e = m[pop].get(k)
                if e is not None:
                    w.writerow([pop, name, k, e["value"], e["low"], e["high"]])
    for name, m in metrics["methods"].items():
        rt = m.get("runtime") or {}
        if rt.get("hz") is not None:
            w.writerow(["runtime", name, "hz", rt["hz"], "", ""])
    return buf.getvalue()


def experiments_markdown(metrics: Mapping[str, Any]) -> str:
    """Safety filter, plan repair and conformal threshold as Markdown."""
    lines = ["**General safety filter** (branch-2 samples: the report duplicates a perceived agent, labels as "
             "without failure): share of truly not-Safe plans flagged not Safe\n",
             "| Method | candidates | (n unsafe) | all plans | (n unsafe) | false alarms, all plans |",
             "|---|---|---|---|---|---|"]
    for name, m in metrics["methods"].items():
        f = m.get("safety_filter") or {}
        if "candidates" not in f:
            continue
        lines.append(f"| {name} | {_fmt(f['candidates'])} | {f['candidates']['unsafe']} | {_fmt(f['all_plans'])} | "
                     f"{f['all_plans']['unsafe']} | {_fmt(f['false_alarm_all_plans'])} |")
    lines += ["", "**Plan repair** (samples whose candidate is truly not Safe): true class of the plan the repair "
              "rule returns on each method's classes\n",
              "| Method | Safe | Risky | Critical | candidate kept | no Safe repair | no repair | progress lost [m] "
              "| rule latency [ms] |", "|---|---|---|---|---|---|---|---|---|"]
    for name, m in metrics["methods"].items():
        r = m.get("plan_repair") or {}
        if "true_safe" not in r:
            continue
        lat = r.get("rule_latency_ms", {})
        lines.append(f"| {name} | {_fmt(r['true_safe'])} | {_fmt(r['true_risky'])} | {_fmt(r['true_critical'])} | "
                     f"{_fmt(r['reason_candidate_safe'], False)} | {_fmt(r['no_safe_repair'], False)} | "
                     f"{_fmt(r['no_repair'], False)} | {_fmt(r.get('progress_lost_m'))} | "
                     f"{lat.get('median', float('nan')):.3f} |")
    c = metrics.get("conformal")
    if c:
        # the override data.allow_calibration_on_evaluated_split: said in words next to the threshold
        same = ([f"**Calibrated on the evaluated split {c['calibration_split']!r} (override): the coverage guarantee "
                 "does not hold.**\n"] if c.get("calibrated_on_evaluated_split") else [])
        same += ([f"**Calibrated on the split that chose the checkpoint {c['calibration_split']!r} (override): the "
                  "coverage guarantee does not strictly hold.**\n"] if c.get("calibrated_on_selection_split") else [])
        lines += ["", f"**Conformal Critical threshold** (alpha = {c['alpha']}, mode {c['mode']}, calibrated on "
                  f"{c['calibration_scenes']} scenes of the {c['calibration_split']} split): tau = {c['tau']:.4g}\n",
                  *same, "| population | Critical recall | Critical precision | flagged share |", "|---|---|---|---|"]
        for pop, title in POPULATIONS:
            if pop not in c["test"]:
                continue
            t = c["test"][pop]
            lines.append(f"| {title} | {_fmt(t['recall_critical'])} | {_fmt(t['precision_critical'])} | "
                         f"{_fmt(t['flagged'])} |")
        lines.append(f"\nTest scenes with every Critical plan flagged: {_fmt(c['test']['scenes_all_caught'])} "
                     f"({c['test']['scenes_with_critical']} scenes with a Critical plan)")
        d = c["test"].get("draws")
        if d:
            a = d["scenes_all_caught"]
            sizes = sorted({r["scenes"] for r in d["per_draw"]})
            lines.append(f"\nOver {d['count']} disjoint calibration draws of {'-'.join(map(str, sizes))} scenes each: "
                         f"{a['mean']:.3f} +- {a['std']:.3f} (range {a['min']:.3f} to {a['max']:.3f}), "
                         f"target >= {1 - c['alpha']:.2f}")
    return "\n".join(lines) + "\n"


def _json_default(x: Any) -> Any:
    if hasattr(x, "tolist"):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _clean(x: Any) -> Any:
    """NaN/inf -> None so that metrics.json is strict JSON."""
    if isinstance(x, float):
        return None if not math.isfinite(x) else x
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if hasattr(x, "tolist"):
        return _clean(x.tolist())
    return x


def write_tables(metrics: Mapping[str, Any], out_dir: str | Path) -> dict[str, Path]:
    """``table1.md`` (Table I and the experiments), ``table1.csv`` and ``metrics.json``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"table1.md": out_dir / "table1.md", "table1.csv": out_dir / "table1.csv",
             "metrics.json": out_dir / "metrics.json"}
    atomic_write_text(paths["table1.md"], table1_markdown(metrics) + "\n" + experiments_markdown(metrics))
    atomic_write_text(paths["table1.csv"], table1_csv(metrics))
    atomic_write_text(paths["metrics.json"], json.dumps(_clean(metrics), indent=1, default=_json_default,
                                                        allow_nan=False))
    return paths
