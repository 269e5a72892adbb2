"""Split-conformal Critical threshold: the quantile rule on synthetic scores, and calibration."""

import numpy as np
import pytest

from sparq.evaluation.conformal import (calibrate, conformal_rank, reliability, scene_scores,
                                        threshold_all_critical, threshold_scene_recall)


def test_rank_is_the_n_plus_one_rule():
    # k = floor(alpha (n + 1)): the ceil((n + 1)(1 - alpha))-th largest
    assert conformal_rank(18, 0.05) == 0   # fewer than 19 scenes: no finite threshold
    assert conformal_rank(19, 0.05) == 1
    assert conformal_rank(99, 0.05) == 5
    assert conformal_rank(200, 0.05) == 10
    for n in range(1, 300):
        k = conformal_rank(n, 0.1)
        assert n + 1 - k == int(np.ceil((n + 1) * 0.9 - 1e-9))
    with pytest.raises(ValueError):
        conformal_rank(10, 0.0)


def test_threshold_is_the_kth_smallest_and_zero_without_enough_scenes():
    s = np.arange(1, 40) / 40.0  # 39 scores
    assert threshold_all_critical(s, 0.05) == pytest.approx(s[1])  # k = floor(0.05 * 40) = 2
    assert threshold_all_critical(s[:10], 0.05) == 0.0
    assert threshold_all_critical(np.full(30, np.inf), 0.05) == 1.0  # no Critical plan anywhere


@pytest.mark.parametrize("alpha,n", [(0.05, 50), (0.1, 30), (0.05, 199)])
def test_coverage_on_exchangeable_synthetic_scores(alpha, n):
    """P(s_test >= tau) is in [1 - alpha, 1 - alpha + 1/(n + 1)] (continuous scores)."""
    rng = np.random.default_rng(0)
    trials = 4000
    cal = rng.beta(2, 5, size=(trials, n))
    test = rng.beta(2, 5, size=trials)
    tau = np.array([threshold_all_critical(c, alpha) for c in cal])
    coverage = float(np.mean(test >= tau))
    se = np.sqrt(coverage * (1 - coverage) / trials)
    assert coverage >= 1 - alpha - 3 * se
    assert coverage <= 1 - alpha + 1 / (n + 1) + 3 * se


def test_scene_scores_take_the_least_confident_critical_plan():
    p = [np.array([0.9, 0.2, 0.6]), np.array([0.1, 0.3])]
    c = [np.array([True, False, True]), np.array([False, False])]
    np.testing.assert_array_equal(scene_scores(p, c), [0.6, np.inf])


def test_calibrated_threshold_catches_every_critical_plan_in_most_test_scenes():
    rng = np.random.default_rng(1)

    def scenes(n):
        ps, cs = [], []
        for _ in range(n):
            m = int(rng.integers(5, 40))
            crit = rng.random(m) < 0.3
            p = np.clip(np.where(crit, rng.beta(5, 2, m), rng.beta(2, 5, m)), 0, 1)
            ps.append(p)
            cs.append(crit)
        return ps, cs

    cal_p, cal_c = scenes(400)
    th = calibrate(cal_p, cal_c, 0.05)
    assert th.calibration_scenes == 400 and 0 < th.tau < 1
    test_p, test_c = scenes(2000)
    all_caught = [bool(np.all(p[c] >= th.tau)) for p, c in zip(test_p, test_c)]
    assert np.mean(all_caught) >= 0.95 - 0.015
    recall = np.concatenate([p[c] >= th.tau for p, c in zip(test_p, test_c)]).mean()
    assert recall >= 0.95


def test_scene_recall_mode_controls_the_mean_miss_rate_and_is_less_conservative():
    rng = np.random.default_rng(2)
    ps = [rng.random(20) for _ in range(300)]
    cs = [rng.random(20) < 0.5 for _ in range(300)]
    tau_r = threshold_scene_recall(ps, cs, 0.1)
    tau_a = calibrate(ps, cs, 0.1).tau
    assert tau_r > tau_a
    miss = np.mean([np.mean(p[c] < tau_r) for p, c in zip(ps, cs) if c.any()])
    assert miss <= 0.1 + 0.01
    assert calibrate(ps, cs, 0.1, mode="scene_recall").tau == tau_r
    with pytest.raises(ValueError, match="mode"):
        calibrate(ps, cs, 0.1, mode="plan")


def test_reliability_of_a_calibrated_probability():
    rng = np.random.default_rng(3)
    p = rng.random(200_000)
    hit = rng.random(len(p)) < p
    r = reliability(p, hit, bins=10)
    assert r["ece"] < 0.01 and r["count"].sum() == len(p)
    np.testing.assert_allclose(r["observed"], r["mean_predicted"], atol=0.02)
    assert reliability(p, np.zeros(len(p), bool))["ece"] > 0.4
