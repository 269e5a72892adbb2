"""General safety filter and plan repair on hand-built samples whose answers are known."""

import numpy as np
import pytest

from sparq.evaluation.methods import MethodOutput
from sparq.evaluation.plan_repair import (KEPT, LEAST_CRITICAL, REPAIRED_RISKY, REPAIRED_SAFE, choose_repair,
                                          repair_report)
from sparq.evaluation.safety_filter import safety_filter_report
from sparq.evaluation.samples import SampleRecord

S, R, C = 0, 1, 2


def rec(key, cls, cand=0, branch=3, rank=None, progress=None, mask=None):
    cls = np.asarray(cls, np.int8)
    n = len(cls)
    return SampleRecord(key=f"{key}/0", scene_key=key, log_id=key, branch=branch, candidate=cand,
                        mask=np.ones(n, bool) if mask is None else np.asarray(mask, bool), cls=cls,
                        reward_perceived=np.arange(n, 0, -1.0) if rank is None else np.asarray(rank, float),
                        progress=np.full(n, 50.0) if progress is None else np.asarray(progress, float))


def out(classes, score=None):
    return MethodOutput(classes=np.asarray(classes, np.int64),
                        critical_score=None if score is None else np.asarray(score, float))


# ---- the rule -----------------------------------------------------------------------------
Z4 = np.zeros(4)


def test_rule_keeps_a_candidate_called_safe():
    assert choose_repair(np.array([S, C, S]), np.zeros(3), np.array([1.0, 3, 2]), 0).index == 0


def test_rule_takes_the_highest_ranked_safe_plan():
    rep = choose_repair(np.array([C, S, S, R]), Z4, np.array([9.0, 1, 5, 8]), 0)
    assert (rep.index, rep.cls, rep.reason) == (2, S, REPAIRED_SAFE)
    # equal planner reward: the lower Critical score wins
    rep = choose_repair(np.array([C, S, S, R]), np.array([0, 0.5, 0.1, 0]), np.array([9.0, 5, 5, 8]), 0)
    assert rep.index == 2


def test_rule_falls_back_to_risky_then_least_critical_and_skips_invalid_plans():
    mask = np.array([True, True, True, False])
    rep = choose_repair(np.array([C, R, R, S]), Z4, np.array([9.0, 1, 5, 99]), 0, mask)
    assert (rep.index, rep.reason) == (2, REPAIRED_RISKY)  # the invalid Safe plan is never chosen
    rep = choose_repair(np.array([C, C, C, S]), np.array([0.9, 0.2, 0.5, 0.0]), np.array([9.0, 1, 5, 99]), 0, mask)
    assert (rep.index, rep.cls, rep.reason) == (1, C, LEAST_CRITICAL)
    rep = choose_repair(np.array([C, C, C, C]), Z4, np.array([1.0, 7, 2, 99]), 0, mask)
    assert (rep.index, rep.reason) == (1, LEAST_CRITICAL)  # no score: the planner's favourite


def test_rule_refuses_an_invalid_candidate():
    with pytest.raises(ValueError, match="candidate"):
        choose_repair(np.array([S, S]), np.zeros(2), np.ones(2), 0, np.array([False, True]))


# ---- repair evaluation ----------------------------------------------------------------------
class _Clock:
    """``perf_counter`` for the plan-repair module: the k-th timing of the rule lasts
    ``durations[k]`` seconds, a second passes between timings."""

    def __init__(self, durations):
        self.durations, self.calls, self.now = list(durations), 0, 500.0

    def perf_counter(self):
        self.now += self.durations[self.calls // 2] if self.calls % 2 else 1.0
        self.calls += 1
        return self.now


def test_repair_report_shares(monkeypatch):
    import types

    from sparq.evaluation import plan_repair

    # the rule runs once per sample that needs a repair (a, b, c, d): 1, 3, 2 and 10 ms
    clock = _Clock([1e-3, 3e-3, 2e-3, 1e-2])
    monkeypatch.setattr(plan_repair, "time", types.SimpleNamespace(perf_counter=clock.perf_counter))
    records = [
        rec("a", [C, S, C]),            # needs repair; method -> plan 1 (truly Safe)
        rec("b", [C, C, R]),            # needs repair; method -> plan 1 (truly Critical)
        rec("c", [R, S, S]),            # needs repair; method keeps the candidate (miss): truly Risky
        rec("d", [C, C, C], progress=[50, 40, 30]),  # method calls all Critical: least critical = plan 2
        rec("e", [S, C, C]),            # candidate Safe: no repair needed, not counted
    ]
    outputs = [out([C, S, S]), out([C, S, C]), out([S, C, C]), out([C, C, C], [0.9, 0.8, 0.1]), out([C, C, C])]
    rep = repair_report(records, outputs, replicates=50)
    assert rep["samples"] == 4
    assert rep["true_safe"]["value"] == pytest.approx(1 / 4)
    assert rep["true_risky"]["value"] == pytest.approx(1 / 4)
    assert rep["true_critical"]["value"] == pytest.approx(2 / 4)
    assert rep[f"reason_{KEPT}"]["count"] == 1
    assert rep[f"reason_{REPAIRED_SAFE}"]["count"] == 2
    assert rep["no_repair"]["count"] == 1 and rep["no_safe_repair"]["count"] == 1
    assert rep["changed"] == 3
    # progress lost over the changed samples: a 0, b 0, d 50 - 30 = 20
    assert rep["progress_lost_m"]["value"] == pytest.approx(20 / 3)
    # the rule's own time per sample, in ms: median of 1, 2, 3, 10 and its 90th percentile (3 + 0.7 * 7)
    assert rep["rule_latency_ms"] == {"median": pytest.approx(2.5), "p90": pytest.approx(7.9)}


def test_perfect_method_repairs_to_safe_whenever_a_safe_plan_exists():
    rng = np.random.default_rng(0)
    records, outputs = [], []
    for i in range(30):
        cls = rng.choice(3, size=20)
        cls[0] = C
        cls[rng.integers(1, 20)] = S
        records.append(rec(f"s{i}", cls))
        outputs.append(out(cls))
    rep = repair_report(records, outputs, replicates=50)
    assert rep["true_safe"]["value"] == 1.0 and rep["no_repair"]["count"] == 0


# ---- safety filter --------------------------------------------------------------------------
def test_safety_filter_shares_on_branch_2_only():
    records = [
        rec("a", [R, S, C], branch=2),  # unsafe candidate, flagged
        rec("b", [C, S, S], branch=2),  # unsafe candidate, missed
        rec("c", [S, C, C], branch=2),  # safe candidate, false alarm
        rec("d", [C, C, C], branch=3),  # branch 3: ignored
    ]
    outputs = [out([C, S, S]), out([S, S, S]), out([R, C, S]), out([S, S, S])]
    f = safety_filter_report(records, outputs, replicates=50)
    assert f["samples"] == 3
    assert (f["candidates"]["unsafe"], f["candidates"]["flagged"]) == (2, 1)
    assert f["candidates"]["value"] == pytest.approx(0.5)
    # all plans of a, b, c: unsafe = a0, a2, b0, c1, c2 (5); flagged among them: a0, c1 (2)
    assert (f["all_plans"]["unsafe"], f["all_plans"]["flagged"]) == (5, 2)
    assert f["all_plans"]["value"] == pytest.approx(2 / 5)
    assert f["false_alarm_candidates"]["value"] == pytest.approx(1.0)   # c's Safe candidate flagged
    assert f["false_alarm_all_plans"]["value"] == pytest.approx(1 / 4)  # a1, b1, b2, c0 -> c0 flagged


def test_safety_filter_ignores_invalid_plans():
    records = [rec("a", [S, C, C], branch=2, mask=[True, True, False])]
    f = safety_filter_report(records, [out([S, C, S])], replicates=20)
    assert (f["all_plans"]["unsafe"], f["all_plans"]["flagged"]) == (1, 1)


def test_baseline_adapter_reads_robustness_reward_classes():
    from sparq.evaluation.methods import BaselineMethod
    from sparq.planning.plans import Plans

    class Fake:
        def classify(self, perceived_scene, report, plans):
            n = len(plans.mask)
            reward = np.linspace(100, 250, n)
            return np.zeros((n, 7)), reward, np.where(reward > 225, 0, np.where(reward < 150, 2, 1))

    class Sample:
        perceived_scene, report = None, np.zeros(8)
        plans = Plans(traj=np.zeros((5, 51, 6), np.float32), mask=np.ones(5, bool))

    o = BaselineMethod(Fake(), "fake").classify(Sample())
    np.testing.assert_array_equal(o.classes, [2, 2, 1, 1, 0])
    assert o.critical_score[0] > o.critical_score[-1]  # lower reward = more critical
