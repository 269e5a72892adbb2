"""The evaluation on a hand-built sample set: every cell equals a value counted by hand (issue 30).

Three scenes (a, b in log L1; c in log L2) with two failures (samples) each, four plans per
sample (b/0's last plan is padding: truly Critical, so counting it would change Table I). The
true classes, the candidates, the branches, a method's classes and Critical scores, the
planner's reward and the plans' progress are chosen by hand (``SAMPLES``); the samples go
through the functions ``evaluate`` calls (``populations``, ``method_metrics``, which runs
``classification_report``, ``safety_filter_report`` and ``repair_report``, and
``conformal_metrics``), and each cell is compared with the fraction worked out in the comments.
The candidates sit at different positions in their samples (1, 0, 0, 3, 3, 1), so a candidate
indexed without its sample's offset picks other plans; branch 1 and branch 3 samples are there
with other outcomes than the branch-2 ones, so a safety filter over the wrong branch shows.
"""

from __future__ import annotations

from fractions import Fraction as Fr
from types import SimpleNamespace

import numpy as np
import pytest
from omegaconf import OmegaConf

from sparq.evaluation import plan_repair
from sparq.evaluation.methods import AlwaysCritical, MethodOutput
from sparq.evaluation.run import Collection, conformal_metrics, method_metrics, populations
from sparq.evaluation.samples import SampleRecord

S, R, C = 0, 1, 2
T, F = True, False

# key, log, branch, candidate, true classes, method M's classes, M's P(Critical), planner reward (perceived),
# progress (m), valid plans
SAMPLES = [
    ("a/0", "L1", 2, 1, [S, R, C, S], [S, C, C, R], [0.10, 0.60, 0.90, 0.30], [3, 4, 1, 2], [50, 40, 30, 20], None),
    ("a/1", "L1", 3, 0, [C, C, S, R], [C, R, C, R], [0.80, 0.50, 0.20, 0.40], [4, 1, 3, 2], [30, 25, 20, 10], None),
    ("b/0", "L1", 1, 0, [R, S, S, C], [C, C, C, C], [0.35, 0.05, 0.45, 0.01], [1, 2, 5, 9], [45, 35, 25, 99],
     [T, T, T, F]),
    ("b/1", "L1", 2, 3, [S, S, C, C], [S, R, C, S], [0.15, 0.50, 0.70, 0.30], [2, 2, 1, 0], [40, 30, 20, 35], None),
    ("c/0", "L2", 1, 3, [S, C, R, S], [S, C, S, S], [0.20, 0.85, 0.25, 0.75], [1, 2, 3, 4], [50, 50, 50, 50], None),
    ("c/1", "L2", 2, 1, [C, S, R, R], [R, R, R, C], [0.55, 0.00, 0.40, 0.65], [1, 4, 3, 2], [50, 50, 50, 50], None),
]
SECONDS_M = [0.01, 0.02, 0.03, 0.04, 0.05, 0.06]  # M's classify time per sample; warmup 2: mean of the last 4
RULE_SECONDS = [0.001, 0.002, 0.003, 0.010]      # the repair rule's time on the 4 samples that need a repair


def _record(key, log, branch, cand, cls, _pred, _score, reward, progress, mask) -> SampleRecord:
    n = len(cls)
    return SampleRecord(key=key, scene_key=key.split("/")[0], log_id=log, branch=branch, candidate=cand,
                        mask=np.ones(n, bool) if mask is None else np.array(mask, bool), cls=np.array(cls, np.int8),
                        reward_perceived=np.array(reward, float), progress=np.array(progress, float))


class Noisy:
    name, timed = "M", True


def _collection() -> Collection:
    ac = AlwaysCritical()
    col = Collection([Noisy(), ac])
    for row, sec in zip(SAMPLES, SECONDS_M):
        rec = _record(*row)
        col.records.append(rec)
        col.outputs["M"].append(MethodOutput(classes=np.array(row[5], np.int64), critical_score=np.array(row[6])))
        col.seconds["M"].append(sec)
        col.outputs[ac.name].append(ac.classify(SimpleNamespace(plans=SimpleNamespace(mask=rec.mask))))
        col.seconds[ac.name].append(0.0)
    return col


def _calibration() -> Collection:
    """Four calibration scenes; their scores s_j (the least P(Critical) of a truly Critical valid
    plan): x 0.5, y 0.3 (its padded Critical plan at 0.01 does not count), z 0.9, w +inf (no
    Critical plan). alpha = 0.5, n = 4: k = floor(0.5 * 5) = 2, tau = the 2nd smallest = 0.5."""
    col = Collection([Noisy()])
    for key, cls, p, mask in (("x", [C, S], [0.5, 0.1], None), ("y", [C, C, C], [0.3, 0.6, 0.01], [T, T, F]),
                              ("z", [S, C], [0.2, 0.9], None), ("w", [S, S], [0.7, 0.8], None)):
        n = len(cls)
        col.records.append(_record(f"{key}/0", key, 3, 0, cls, None, None, np.zeros(n), np.zeros(n), mask))
        col.outputs["M"].append(MethodOutput(classes=np.zeros(n, np.int64), critical_score=np.array(p)))
    return col


def _cfg(cluster: str = "scene"):
    return OmegaConf.create({"metrics": {"replicates": 200, "auroc_replicates": 50, "confidence": 0.95, "seed": 0,
                                         "cluster": cluster},
                             "runtime": {"warmup": 2}, "data": {"calibration_split": "val"},
                             "conformal": {"alpha": 0.5, "mode": "all_critical"}})


class FakeClock:
    """``perf_counter`` for the plan-repair module: call 2k starts the k-th timing, call 2k + 1
    ends it ``durations[k % len(durations)]`` seconds later (a second passes between timings)."""

    def __init__(self, durations):
        self.durations, self.calls, self.now = list(durations), 0, 1000.0

    def perf_counter(self) -> float:
        self.now += self.durations[(self.calls // 2) % len(self.durations)] if self.calls % 2 else 1.0
        self.calls += 1
        return self.now


@pytest.fixture(scope="module")
def metrics():
    mp = pytest.MonkeyPatch()
    mp.setattr(plan_repair, "time", SimpleNamespace(perf_counter=FakeClock(RULE_SECONDS).perf_counter))
    try:
        return method_metrics(_collection(), _cfg())
    finally:
        mp.undo()


def _check(est: dict, want: dict) -> None:
    """Every cell of ``want`` (Fractions or numbers) equals ``est``'s; intervals hold the value."""
    bad = []
    for k, v in want.items():
        got = est[k]
        value = got["value"] if isinstance(got, dict) else got
        if value != pytest.approx(float(v), abs=1e-12):
            bad.append(f"{k}: {value!r}, by hand {v} = {float(v):.6f}")
        elif isinstance(got, dict) and "low" in got and not got["low"] - 1e-12 <= value <= got["high"] + 1e-12:
            bad.append(f"{k}: {value!r} outside its interval [{got['low']}, {got['high']}]")
    assert not bad, "; ".join(bad)


# ---- populations ----------------------------------------------------------------------------
def test_populations_are_the_valid_plans_and_each_samples_candidate():
    recs = _collection().records
    pops = populations(recs, "scene")
    # plan rows: a/0 0-3, a/1 4-7, b/0 8-11 (11 padding), b/1 12-15, c/0 16-19, c/1 20-23
    np.testing.assert_array_equal(pops["all_plans"]["index"], [*range(11), *range(12, 24)])
    np.testing.assert_array_equal(pops["candidates"]["index"], [0 + 1, 4 + 0, 8 + 0, 12 + 3, 16 + 3, 20 + 1])
    cand = pops["candidates"]["index"]
    assert list(pops["candidates"]["cluster"][cand]) == ["a", "a", "b", "b", "c", "c"]
    assert list(populations(recs, "log")["candidates"]["cluster"][cand]) == ["L1", "L1", "L1", "L1", "L2", "L2"]
    assert list(pops["all_plans"]["cluster"][pops["all_plans"]["index"]]) == ["a"] * 8 + ["b"] * 7 + ["c"] * 8


# ---- Table I ----------------------------------------------------------------------------------
# M on all 23 valid plans, (true, predicted):
#   a/0 (S,S) (R,C) (C,C) (S,R)   a/1 (C,C) (C,R) (S,C) (R,R)   b/0 (R,C) (S,C) (S,C) [padding (C,C) left out]
#   b/1 (S,S) (S,R) (C,C) (C,S)   c/0 (S,S) (C,C) (R,S) (S,S)   c/1 (C,R) (S,R) (R,R) (R,C)
# confusion (rows true S, R, C; columns predicted): [[4, 3, 3], [1, 2, 3], [1, 2, 4]]; predicted S 6, R 7, C 10.
M_ALL_CM = [[4, 3, 3], [1, 2, 3], [1, 2, 4]]
M_ALL = {
    "precision_safe": Fr(4, 6), "precision_risky": Fr(2, 7), "precision_critical": Fr(4, 10),
    "recall_safe": Fr(4, 10), "recall_risky": Fr(2, 6), "recall_critical": Fr(4, 7),
    # f1 = 2 tp / (2 tp + fp + fn): S 8 / (8 + 2 + 6), R 4 / (4 + 5 + 4), C 8 / (8 + 6 + 3)
    "f1_safe": Fr(8, 16), "f1_risky": Fr(4, 13), "f1_critical": Fr(8, 17),
    "f1_macro": (Fr(1, 2) + Fr(4, 13) + Fr(8, 17)) / 3,
    "precision_macro": (Fr(2, 3) + Fr(2, 7) + Fr(2, 5)) / 3,
    "recall_macro": (Fr(2, 5) + Fr(1, 3) + Fr(4, 7)) / 3,
    "balanced_accuracy": (Fr(2, 5) + Fr(1, 3) + Fr(4, 7)) / 3,  # every class is present
    "accuracy": Fr(4 + 2 + 4, 23),
    # 7 Critical scores .9 .85 .8 .7 .55 .5 .3 against 16 others (.75 .65 .6 .5 .45 .4 .4 .35 .3 .25 .2 .2 .15 .1
    # .05 0): others below each = 16, 16, 16, 15, 13, 12 + 1/2 (tie at .5), 7 + 1/2 (tie at .3) -> 96 / 112
    "auroc_critical": Fr(96, 7 * 16),
}
# M on the 6 candidates: a/0 (R,C) .6, a/1 (C,C) .8, b/0 (R,C) .35, b/1 (C,S) .3, c/0 (S,S) .75, c/1 (S,R) 0
M_CAND_CM = [[1, 1, 0], [0, 0, 2], [1, 0, 1]]
M_CAND = {
    "precision_safe": Fr(1, 2), "precision_risky": 0, "precision_critical": Fr(1, 3),
    "recall_safe": Fr(1, 2), "recall_risky": 0, "recall_critical": Fr(1, 2),
    "f1_safe": Fr(2, 4), "f1_risky": 0, "f1_critical": Fr(2, 5),
    "f1_macro": (Fr(1, 2) + 0 + Fr(2, 5)) / 3, "precision_macro": (Fr(1, 2) + 0 + Fr(1, 3)) / 3,
    "recall_macro": (Fr(1, 2) + 0 + Fr(1, 2)) / 3, "balanced_accuracy": Fr(1, 3), "accuracy": Fr(2, 6),
    "auroc_critical": Fr(4 + 1, 2 * 4),  # .8 above all 4 others, .3 above 0 only
}
# Always Critical: every plan predicted Critical. All plans: 10 S, 6 R, 7 C; candidates: 2 of each class.
AC_ALL = {"precision_critical": Fr(7, 23), "recall_critical": 1, "f1_critical": Fr(14, 14 + 16),
          "precision_safe": 0, "recall_safe": 0, "f1_safe": 0, "f1_macro": Fr(7, 15) / 3,
          "precision_macro": Fr(7, 23) / 3, "recall_macro": Fr(1, 3), "balanced_accuracy": Fr(1, 3),
          "accuracy": Fr(7, 23)}
AC_CAND = {"precision_critical": Fr(1, 3), "recall_critical": 1, "f1_critical": Fr(4, 4 + 4),
           "f1_macro": Fr(1, 2) / 3, "precision_macro": Fr(1, 3) / 3, "recall_macro": Fr(1, 3),
           "balanced_accuracy": Fr(1, 3), "accuracy": Fr(1, 3)}


def test_table1_all_plans_equals_the_hand_counts(metrics):
    m = metrics["M"]["all_plans"]
    assert m["confusion"] == M_ALL_CM
    _check(m, M_ALL)


def test_table1_candidates_equals_the_hand_counts(metrics):
    m = metrics["M"]["candidates"]
    assert m["confusion"] == M_CAND_CM
    _check(m, M_CAND)


def test_table1_always_critical(metrics):
    ac = metrics["Always Critical"]
    assert ac["all_plans"]["confusion"] == [[0, 0, 10], [0, 0, 6], [0, 0, 7]]
    assert ac["candidates"]["confusion"] == [[0, 0, 2], [0, 0, 2], [0, 0, 2]]
    _check(ac["all_plans"], AC_ALL)
    _check(ac["candidates"], AC_CAND)
    assert "auroc_critical" not in ac["all_plans"]  # no score, no AUROC


def test_runtime_of_a_timed_method_after_warmup(metrics):
    # warmup 2: the last 4 calls, 30, 40, 50, 60 ms; p90 = 50 + 0.7 * 10 (linear interpolation)
    assert metrics["M"]["runtime"] == {"hz": pytest.approx(1 / 0.045), "mean_ms": pytest.approx(45.0),
                                       "p50_ms": pytest.approx(45.0), "p90_ms": pytest.approx(57.0), "calls": 4}
    assert metrics["Always Critical"]["runtime"] is None


# ---- general safety filter (branch-2 samples a/0, b/1, c/1) ---------------------------------
def test_safety_filter_cells(metrics):
    f = metrics["M"]["safety_filter"]
    # candidates: a/0 R flagged (C), b/1 C missed (S), c/1 S flagged (R)
    # all plans: not Safe a/0 R,C both flagged; b/1 C flagged, C missed; c/1 C,R,R all flagged -> 6 of 7;
    # Safe a/0 S (no), S (flagged R); b/1 S (no), S (flagged R); c/1 S (flagged R) -> 3 of 5
    _check(f, {"candidates": Fr(1, 2), "false_alarm_candidates": 1, "all_plans": Fr(6, 7),
               "false_alarm_all_plans": Fr(3, 5)})
    assert (f["candidates"]["unsafe"], f["candidates"]["flagged"], f["false_alarm_candidates"]["safe"]) == (2, 1, 1)
    assert (f["all_plans"]["unsafe"], f["all_plans"]["flagged"], f["false_alarm_all_plans"]["safe"]) == (7, 6, 5)
    assert (f["samples"], f["scenes"]) == (3, 3)
    ac = metrics["Always Critical"]["safety_filter"]
    _check(ac, {"candidates": 1, "false_alarm_candidates": 1, "all_plans": 1, "false_alarm_all_plans": 1})
    assert (ac["all_plans"]["unsafe"], ac["false_alarm_all_plans"]["safe"]) == (7, 5)


# ---- plan repair (candidate truly not Safe: a/0 R, a/1 C, b/0 R, b/1 C) --------------------------
def test_plan_repair_cells_of_a_method_with_a_score(metrics):
    r = metrics["M"]["plan_repair"]
    assert (r["samples"], r["scenes"], r["changed"]) == (4, 2, 3)
    # a/0: candidate called C, the only plan called Safe is 0 (truly S): safe_alternative, progress 40 - 50
    # a/1: nothing called Safe; called Risky: 1 (reward 1), 3 (reward 2) -> 3 (truly R), 30 - 10
    # b/0: all called C: the lowest P(Critical) of a valid plan, .05 -> 1 (truly S; the padded plan's .01 is
    #      never chosen), 45 - 35
    # b/1: candidate called Safe: kept (truly C)
    _check(r, {"true_safe": Fr(2, 4), "true_risky": Fr(1, 4), "true_critical": Fr(1, 4),
               "reason_candidate_safe": Fr(1, 4), "reason_safe_alternative": Fr(1, 4),
               "reason_risky_alternative": Fr(1, 4), "reason_least_critical": Fr(1, 4),
               "no_safe_repair": Fr(2, 4), "no_repair": Fr(1, 4),
               "progress_lost_m": Fr(-10 + 20 + 10, 3)})
    assert [r[k]["count"] for k in ("true_safe", "true_risky", "true_critical", "no_safe_repair", "no_repair")] == \
        [2, 1, 1, 2, 1]
    # the rule's time (fake clock): 1, 2, 3, 10 ms -> median 2.5, p90 3 + 0.7 * 7
    assert r["rule_latency_ms"] == {"median": pytest.approx(2.5), "p90": pytest.approx(7.9)}
    assert r["score_and_repair_ms"] == pytest.approx(45.0 + 2.5)


def test_plan_repair_without_a_score_takes_the_planners_favourite(metrics):
    """Always Critical has no Critical score: every plan ties, so the rule returns the valid plan
    the planner ranks highest (ties: the lower index), which need not be the candidate."""
    r = metrics["Always Critical"]["plan_repair"]
    # a/0 reward 3 4 1 2 -> 1 = the candidate (R); a/1 4 1 3 2 -> 0 = the candidate (C);
    # b/0 1 2 5 [9 padding] -> 2 (S), progress 45 - 25; b/1 2 2 1 0 -> 0 (S), progress 35 - 40
    assert (r["samples"], r["changed"]) == (4, 2)
    _check(r, {"true_safe": Fr(2, 4), "true_risky": Fr(1, 4), "true_critical": Fr(1, 4),
               "reason_least_critical": 1, "reason_candidate_safe": 0, "no_safe_repair": 1, "no_repair": 1,
               "progress_lost_m": Fr(20 - 5, 2)})
    assert "score_and_repair_ms" not in r  # not timed


# ---- conformal threshold ------------------------------------------------------------------------
def test_conformal_cells():
    c = conformal_metrics(_collection(), _calibration(), "M", _cfg())
    assert (c["tau"], c["alpha"], c["mode"]) == (0.5, 0.5, "all_critical")
    assert (c["calibration_scenes"], c["calibration_scenes_with_critical"]) == (4, 3)
    assert c["calibrated_on_evaluated_split"] is False
    t = c["test"]
    # flagged: P(Critical) >= 0.5. All plans: .6 .9 | .8 .5 | - | .5 .7 | .85 .75 | .55 .65 -> 10 of 23;
    # of the 7 Critical plans all but b/1's .3 -> 6. Candidates: .6 .8 .35 .3 .75 0 -> 3 flagged, of the
    # Critical candidates (a/1 .8, b/1 .3) 1.
    _check(t["all_plans"], {"recall_critical": Fr(6, 7), "precision_critical": Fr(6, 10), "flagged": Fr(10, 23)})
    _check(t["candidates"], {"recall_critical": Fr(1, 2), "precision_critical": Fr(1, 3), "flagged": Fr(3, 6)})
    # scenes: a every Critical plan flagged (.9 .8 .5), b not (.3), c yes (.85 .55)
    assert t["scenes_with_critical"] == 3
    _check(t, {"scenes_all_caught": Fr(2, 3)})
