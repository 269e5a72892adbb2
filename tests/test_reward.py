"""Rank-preserving reward and classes (SPEC 6.2, 6.3): properties, thresholds, config checks."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sparq.config import ConfigError, load_conf
from sparq.planning import reference
from sparq.planning.reward import CRITICAL, RISKY, SAFE, RewardConfig, classify, reward
from sparq.planning.rules import NUM_RULES, RuleConfig

CONF = load_conf("planner/rules")
CFG = RewardConfig.from_conf(CONF)
CFG_201 = RewardConfig.from_conf(load_conf("planner/rules", **{"reward.base": 2.01}))
CLIP = RuleConfig.from_conf(CONF).clip

positive = st.floats(min_value=1e-9, max_value=CLIP, allow_nan=False)
non_positive = st.floats(min_value=-CLIP, max_value=0.0, allow_nan=False)
any_rho = st.floats(min_value=-CLIP, max_value=CLIP, allow_nan=False)


def test_default_weights_and_range():
    assert np.allclose(CFG.weights, [128, 64, 32, 16, 8, 4, 2])
    assert CFG.reward_range == (-1.0, 255.0)
    # With base 2 a weight exceeds all less important weights together by exactly 2 > 12/7.
    assert CFG.rank_margin == pytest.approx(2.0)


@settings(max_examples=300, deadline=None)
@given(i=st.integers(0, NUM_RULES - 1), data=st.data(), base=st.sampled_from([CFG, CFG_201]))
def test_rank_preservation(i, data, base):
    """Satisfying rule i beats violating it when both plans agree on the rules above i, whatever
    the less important rules and all robustness values are."""
    above_sat = [data.draw(st.booleans()) for _ in range(i)]
    a, b = np.zeros(NUM_RULES), np.zeros(NUM_RULES)
    for j, sat in enumerate(above_sat):
        a[j] = data.draw(positive if sat else non_positive)
        b[j] = data.draw(positive if sat else non_positive)
    a[i] = data.draw(positive)
    b[i] = data.draw(non_positive)
    # Worst case for a: it violates everything below i, b satisfies everything below i.
    for j in range(i + 1, NUM_RULES):
        a[j] = data.draw(non_positive)
        b[j] = data.draw(positive)
    assert reward(a, base) > reward(b, base)


@settings(max_examples=300, deadline=None)
@given(rho=st.lists(any_rho, min_size=NUM_RULES, max_size=NUM_RULES))
def test_reward_in_open_range_and_matches_reference(rho):
    r = float(reward(np.array(rho), CFG))
    assert -1.0 < r < 255.0
    assert r == pytest.approx(float(reference.reward(np.array(rho), CFG)), abs=1e-12)


def test_saturated_extremes_stay_inside_range():
    assert reward(np.full(NUM_RULES, CLIP), CFG) < 255.0
    assert reward(np.full(NUM_RULES, -CLIP), CFG) > -1.0
    big = RewardConfig(base=2.0, scales=(1e6,) * NUM_RULES, safe_above=225, critical_below=150)
    assert reward(np.full(NUM_RULES, CLIP), big) <= 255.0 and reward(np.full(NUM_RULES, -CLIP), big) >= -1.0


def test_class_thresholds():
    r = np.array([225.0, 150.0, np.nextafter(225.0, 300), np.nextafter(150.0, 0), 254.0, 0.0, 200.0])
    want = [RISKY, RISKY, SAFE, CRITICAL, SAFE, CRITICAL, RISKY]
    assert classify(r, CFG).tolist() == want
    assert reference.classify(r, CFG).tolist() == want


def test_class_meaning_in_words():
    """Safe = no collision, on road, light respected and at least one more rule (SPEC 6.3)."""
    top3_only = np.array([1, 1, 1, -1, -1, -1, -1.0])
    top3_plus_one = np.array([1, 1, 1, -1, -1, -1, 1.0])
    collision = np.array([-1, 1, 1, 1, 1, 1, 1.0])
    assert classify(reward(top3_only, CFG), CFG) == RISKY
    assert classify(reward(top3_plus_one, CFG), CFG) == SAFE
    assert classify(reward(collision, CFG), CFG) == CRITICAL


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="reward.base"):
        RewardConfig.from_conf(load_conf("planner/rules", **{"reward.base": 1.9}))
    with pytest.raises(ConfigError, match="reward.scales.offroad"):
        RewardConfig.from_conf(load_conf("planner/rules", **{"reward.scales.offroad": 0.0}))
    with pytest.raises(ConfigError, match="classes.critical_below"):
        RewardConfig.from_conf(load_conf("planner/rules", **{"classes.critical_below": 230.0}))
    with pytest.raises(ConfigError, match="reward.shape"):
        RewardConfig.from_conf(load_conf("planner/rules", **{"reward.shape": 1}))
    with pytest.raises(ValueError, match="last dimension"):
        reward(np.zeros((3, 6)), CFG)


def test_reward_from_shared_terms_is_the_reward_bit_for_bit():
    """The labeller computes the map rules' tanh terms once for all failures of a scene: the
    reward from those terms must be the reward itself, and mismatched terms are refused."""
    from sparq.planning.reward import reward_from_terms, tanh_terms

    cfg = RewardConfig.from_conf(load_conf("planner/rules"))
    rho = np.random.default_rng(3).normal(0.0, 2.0, (5, 64, 7))
    terms = np.empty_like(rho)
    terms[:] = tanh_terms(rho[:1], cfg)  # the first edit's terms everywhere ...
    terms[..., 0] = np.tanh(rho[..., 0] * cfg.scale_array[0])  # ... but each edit's first rule
    rho[:, :, 1:] = rho[:1, :, 1:]  # the edits share every rule but the first
    np.testing.assert_array_equal(reward_from_terms(rho, terms, cfg), reward(rho, cfg))
    with pytest.raises(ValueError, match="terms: shape"):
        reward_from_terms(rho, terms[:1], cfg)
