"""benchmarks/diagnose_real_errors.py: its metric, bin and table helpers on synthetic arrays."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def diag():
    spec = importlib.util.spec_from_file_location("diagnose_real_errors",
                                                  REPO / "benchmarks" / "diagnose_real_errors.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # (its dataclasses look their module up there)
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.modules.pop(spec.name, None)


# The real-log confusion of the issue (rows true, columns predicted: Safe, Risky, Critical).
CONF = np.array([[28337, 4872, 18061], [1673, 13569, 8638], [1326, 1884, 36340]])


def _expand(conf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    true = np.repeat(np.repeat(np.arange(3), 3), conf.ravel())
    pred = np.repeat(np.tile(np.arange(3), 3), conf.ravel())
    return true, pred


def test_confusion_and_rates_of_a_known_matrix(diag):
    true, pred = _expand(CONF)
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(true))
    conf = diag.confusion(true[perm], pred[perm])
    np.testing.assert_array_equal(conf, CONF)
    assert diag.false_critical_rate(conf) == pytest.approx(18061 / (28337 + 4872 + 18061))
    assert diag.missed_critical_rate(conf) == pytest.approx((1326 + 1884) / (1326 + 1884 + 36340))
    # the plan-level macro F1 on real (0.669), from the same matrix
    assert diag.macro_f1(conf) == pytest.approx(0.669, abs=5e-4)


def test_macro_f1_skips_absent_classes_and_handles_empty(diag):
    # only Safe plans, all right: F1 1 over the one class present (torchmetrics' macro rule)
    assert diag.macro_f1(diag.confusion([0, 0, 0], [0, 0, 0])) == 1.0
    # Safe plans predicted Critical: both classes present, both F1 0
    assert diag.macro_f1(diag.confusion([0, 0], [2, 2])) == 0.0
    assert math.isnan(diag.macro_f1(np.zeros((3, 3))))
    assert math.isnan(diag.false_critical_rate(diag.confusion([2], [2])))
    assert math.isnan(diag.missed_critical_rate(diag.confusion([0], [0])))


def test_bins_assign_half_open_intervals(diag):
    edges = (0.5, 3.0, 8.0)
    assert diag.bin_labels(edges, "m/s") == ["< 0.5 m/s", "0.5-3 m/s", "3-8 m/s", ">= 8 m/s"]
    got = diag.assign_bins([0.0, 0.49, 0.5, 2.99, 3.0, 7.9, 8.0, 40.0, -1.0], edges, "m/s")
    assert got.tolist() == ["< 0.5 m/s", "< 0.5 m/s", "0.5-3 m/s", "0.5-3 m/s", "3-8 m/s", "3-8 m/s",
                            ">= 8 m/s", ">= 8 m/s", "< 0.5 m/s"]
    assert diag._count_label((1, 6, 16), "agents") == ["< 1 agents", "1-5 agents", "6-15 agents", ">= 16 agents"]


def test_first_violated_rule(diag):
    names = ("a", "b", "c")
    rob = np.array([[1.0, 1.0, 1.0], [1.0, -0.1, -2.0], [0.0, 1.0, 1.0], [1.0, 1.0, -1.0]])
    assert diag.first_violated(rob, names).tolist() == ["none", "b", "a", "c"]


def test_agent_kinds(diag):
    types = np.array([0, 0, 1, 3, 2])
    speed = np.array([0.2, 5.0, 0.49, 3.0, 0.5])
    got = diag.agent_kinds(types, speed, ("vehicle", "pedestrian", "cyclist", "static"), 3)
    assert got.tolist() == ["stationary vehicle", "moving vehicle", "stationary pedestrian", "static object",
                            "moving cyclist"]


def test_bucket_stats_and_table(diag):
    #            sample 0 (bucket x)   sample 1 (y)     sample 2 (y)
    sample = np.array([0, 0, 0, 0, 1, 1, 2, 2])
    true = np.array([0, 0, 2, 1, 0, 0, 2, 2])
    pred = np.array([2, 0, 2, 1, 2, 2, 0, 2])
    bucket = np.array(["x", "x", "x", "x", "y", "y", "y", "y"], dtype=object)
    st = diag.bucket_stats(bucket, sample, true, pred)
    assert (st["x"].samples, st["x"].plans, st["y"].samples, st["y"].plans) == (1, 4, 2, 4)
    assert st["x"].fcr == pytest.approx(0.5) and st["y"].fcr == 1.0
    assert st["x"].mcr == 0.0 and st["y"].mcr == pytest.approx(0.5)
    data = {"d": {"sample": sample, "true": true, "pred": pred, "b": bucket}}
    text = diag.bucket_table("t", data, "b", ["y", "x"])
    rows = [r for r in text.splitlines() if r.startswith("| ") and not r.startswith("| bucket")]
    assert [r.split(" | ")[0] for r in rows] == ["| y", "| x", "| all"]
    # bucket y holds 2 of the 3 false Criticals
    assert rows[0].split(" | ")[-1].rstrip(" |") == "66.7"
    safe = diag.bucket_table("t", data, "b", None, only_true=0)
    x_row = next(r for r in safe.splitlines() if r.startswith("| x"))
    assert x_row.split(" | ")[1:] == ["2", "50/0/50", "50.0", "33.3 |"]
