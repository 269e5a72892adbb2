"""Failure injection follows Algorithm 1: three branches, near-agent-first sampling."""

import numpy as np
import pytest

from sparq.config import ConfigError, load_conf
from sparq.failures import (
    BRANCH_MISSED_AGENT, BRANCH_NO_AGENTS, BRANCH_NOT_NEARBY, FailureConfig, sample_failures,
)
from sparq.scene import VEHICLE, SceneValidationError
from sparq.scenes.handmade import make_scene, straight_road


@pytest.fixture()
def cfg() -> FailureConfig:
    return FailureConfig.from_conf(load_conf("failure/paper"))


def road_scene(agents):
    return make_scene(straight_road(2), (0, 0, 0, 10), agents=agents)


def test_missed_agent_branch_removes_it_from_the_perceived_scene(cfg):
    sc = road_scene([((20, 0, 0, 5), VEHICLE), ((60, 3.5, 0, 8), VEHICLE)])
    fs = sample_failures(sc, np.random.default_rng(0), cfg, num=400)
    missed = [f for f in fs if f.branch == BRANCH_MISSED_AGENT]
    assert missed
    for f in missed[:20]:
        per, mon = f.perceived(sc), f.monitored(sc)
        assert per.num_agents == 1 and mon is sc
        assert f.agent_index not in [int(i) for i in per.agents_id]
        np.testing.assert_array_equal(f.state, sc.agents[f.agent_index, -1])
        assert np.linalg.norm(f.monitor_xy - f.state[:2]) <= cfg.r_near


def test_not_nearby_branch_duplicates_a_perceived_agent(cfg):
    sc = road_scene([((20, 0, 0, 5), VEHICLE)])
    fs = sample_failures(sc, np.random.default_rng(1), cfg, num=300)
    far = [f for f in fs if f.branch == BRANCH_NOT_NEARBY]
    assert far
    f = far[0]
    assert f.perceived(sc) is sc
    mon = f.monitored(sc)
    assert mon.num_agents == 2
    np.testing.assert_array_equal(mon.agents[1], sc.agents[0])
    assert np.linalg.norm(f.monitor_xy - sc.agents[0, -1, :2]) > cfg.r_near


def test_branch_shares_follow_p_near(cfg):
    # One isolated agent: near-sampling lands within r_near with prob P(|N(0,1)^2| <= 2) = 1 - exp(-2).
    sc = road_scene([((40, 0, 0, 5), VEHICLE)])
    n = 4000
    fs = sample_failures(sc, np.random.default_rng(2), cfg, num=n)
    share3 = np.mean([f.branch == BRANCH_MISSED_AGENT for f in fs])
    expected = cfg.p_near * (1 - np.exp(-cfg.r_near ** 2 / (2 * cfg.sigma_near ** 2)))
    assert abs(share3 - expected) < 4 * np.sqrt(expected * (1 - expected) / n)


def test_no_agents_branch_places_a_plausible_vehicle_on_a_lane(cfg):
    sc = road_scene([])
    fs = sample_failures(sc, np.random.default_rng(3), cfg, num=50)
    assert all(f.branch == BRANCH_NO_AGENTS for f in fs)
    for f in fs:
        assert abs(f.state[1]) < 1e-9 or abs(f.state[1] - 3.5) < 1e-9  # on a centerline
        assert abs(f.state[2]) < 1e-9  # lane heading
        assert 0.5 * 15 - 1e-9 <= np.hypot(f.state[3], f.state[4]) <= 1.1 * 15 + 1e-9
        assert f.monitored(sc).num_agents == 1 and f.perceived(sc) is sc
        assert f.network_vector()[-1] == 1.0


def test_phantom_mode_moves_the_borrowed_state_to_the_monitor(cfg):
    c = FailureConfig.from_conf(load_conf("failure/paper", mode="phantom"))
    sc = road_scene([((20, 0, 0.2, 5), VEHICLE)])
    fs = [f for f in sample_failures(sc, np.random.default_rng(4), c, num=300) if f.branch == BRANCH_NOT_NEARBY]
    f = fs[0]
    np.testing.assert_allclose(f.state[:2], f.monitor_xy)
    assert f.monitored(sc).num_agents == 2


def test_same_seed_same_failures(cfg):
    sc = road_scene([((20, 0, 0, 5), VEHICLE), ((60, 3.5, 0, 8), VEHICLE)])
    a = sample_failures(sc, np.random.default_rng(7), cfg, num=25)
    b = sample_failures(sc, np.random.default_rng(7), cfg, num=25)
    assert len(a) == 25
    for x, y in zip(a, b):
        assert x.branch == y.branch and np.array_equal(x.state, y.state)


@pytest.mark.parametrize("key,value", [("p_near", 1.5), ("r_near", 0.0), ("mode", "bogus"), ("anchor_behind_weight", 2.0)])
def test_bad_config_names_the_key(key, value):
    with pytest.raises(ConfigError, match=key):
        FailureConfig.from_conf(load_conf("failure/paper", **{key: value}))


def test_anchor_weighting_prefers_agents_close_to_and_ahead_of_the_ego(cfg):
    sc = road_scene([((12, 0, 0, 5), VEHICLE), ((-12, 0, 0, 5), VEHICLE), ((70, 3.5, 0, 5), VEHICLE)])
    fs = [f for f in sample_failures(sc, np.random.default_rng(5), cfg, num=3000) if f.branch == BRANCH_MISSED_AGENT]
    counts = np.bincount([f.agent_index for f in fs], minlength=3)
    assert counts[0] > 10 * counts[1] and counts[0] > 10 * counts[2]
    uniform = FailureConfig.from_conf(load_conf("failure/paper", anchor_time_scale=None, anchor_behind_weight=1.0))
    fs = [f for f in sample_failures(sc, np.random.default_rng(5), uniform, num=3000) if f.branch == BRANCH_MISSED_AGENT]
    counts = np.bincount([f.agent_index for f in fs], minlength=3)
    assert counts.min() > 0.25 * counts.sum()


def test_failure_labels_follow_the_perceived_and_monitored_scenes(cfg):
    """``Failure.labels`` (the labeller's cheap edits) equals labelling the perceived scene and,
    for a missed agent, the monitored scene from scratch; stored labels reproduce themselves."""
    from sparq.config import load_conf as conf
    from sparq.planning.labeller import Labeller, label_plans
    from sparq.planning.reward import RewardConfig, classify, reward
    from sparq.planning.tree import TreeConfig, build_tree

    sc = road_scene([((20, 0, 0, 5), VEHICLE), ((45, 3.5, 0, 8), VEHICLE)]).to_ego_frame()
    plans = build_tree(sc, TreeConfig.from_conf(conf("planner/tree"))).as_plans()
    lab = Labeller(sc, plans)
    fs = sample_failures(sc, np.random.default_rng(1), cfg, num=60)
    assert {f.branch for f in fs} >= {BRANCH_MISSED_AGENT, BRANCH_NOT_NEARBY}
    rcfg = RewardConfig.from_conf(conf("planner/rules"))
    for f in fs[:12]:
        perceived, monitored = f.labels(lab)
        want = label_plans(f.perceived(sc), plans)
        np.testing.assert_array_equal(perceived.robustness, want.robustness)
        if f.branch == BRANCH_MISSED_AGENT:
            np.testing.assert_array_equal(monitored.robustness, label_plans(f.monitored(sc), plans).robustness)
        stored = lab.stored(monitored)
        assert stored.robustness.dtype == np.float32 and stored.reward.dtype == np.float32
        again = reward(stored.robustness.astype(np.float64), rcfg).astype(np.float32)
        np.testing.assert_array_equal(again, stored.reward)
        np.testing.assert_array_equal(classify(again.astype(np.float64), rcfg)[plans.mask], stored.cls[plans.mask])
        assert lab.stored(perceived).candidate == int(np.argmax(np.where(plans.mask, lab.stored(perceived).reward, -np.inf)))
        # the generator's one-step path (labels(stored=True)) gives exactly the stored labels
        for got, full in zip(f.labels(lab, stored=True), (perceived, monitored)):
            want = lab.stored(full)
            for k in ("robustness", "reward", "cls", "collision_per_agent"):
                np.testing.assert_array_equal(getattr(got, k), getattr(want, k))
                assert getattr(got, k).dtype == getattr(want, k).dtype

@pytest.mark.parametrize("stored", [False, True])
def test_all_failures_at_once_equal_one_by_one(cfg, stored):
    """``failure_labels`` (the generator's path: every failure of a scene in one step) gives
    exactly what ``Failure.labels`` gives failure by failure, on synthetic scenes with many
    agents and on one with none."""
    from sparq.config import load_conf as conf
    from sparq.failures import failure_labels
    from sparq.planning.labeller import Labeller
    from sparq.planning.tree import TreeConfig, build_tree
    from sparq.scenes.synthetic import SyntheticSource

    src = SyntheticSource.from_conf(conf("generator/synthetic"))
    scenes = [src.scene(seed).to_ego_frame() for seed in (3, 11, 29)] + [road_scene([]).to_ego_frame()]
    branches = set()
    for sc in scenes:
        plans = build_tree(sc, TreeConfig.from_conf(conf("planner/tree"))).as_plans()
        lab = Labeller(sc, plans)
        fs = sample_failures(sc, np.random.default_rng(7), cfg, num=25)
        branches |= {f.branch for f in fs}
        got = failure_labels(lab, fs, stored=stored)
        for k, f in enumerate(fs):
            perceived, monitored = f.labels(lab, stored=stored)
            for name in ("robustness", "reward", "cls"):
                np.testing.assert_array_equal(getattr(got, name)[k], getattr(monitored, name))
                assert getattr(got, name).dtype == getattr(monitored, name).dtype
            np.testing.assert_array_equal(got.reward_perceived[k], perceived.reward)
            assert got.candidate[k] == perceived.candidate
    assert branches == {BRANCH_NO_AGENTS, BRANCH_NOT_NEARBY, BRANCH_MISSED_AGENT}


def test_batched_edits_refuse_bad_input():
    from sparq.config import load_conf as conf
    from sparq.planning.labeller import Labeller
    from sparq.planning.tree import TreeConfig, build_tree

    sc = road_scene([((20, 0, 0, 5), VEHICLE)]).to_ego_frame()
    lab = Labeller(sc, build_tree(sc, TreeConfig.from_conf(conf("planner/tree"))).as_plans())
    with pytest.raises(IndexError, match="index 1 out of range for 1 agents"):
        lab.without_agents([0, 1])
    with pytest.raises(ValueError, match="with_columns: expected"):
        lab.with_columns(np.zeros((3, 2)))
    bad = np.array([[10.0, 0.0, 0.0, 1.0, 0.0, -4.0, 2.0]])  # negative length
    with pytest.raises(SceneValidationError, match="with_agents"):
        lab.with_agents(bad, np.array([VEHICLE]))


def test_anchor_weights_are_exactly_the_documented_formula(cfg):
    """On a straight route along +x from the ego (arc length = x, lateral offset = y):
    w_j ~ exp(-max(s_j, 0) / (v tau) - |d_j| / lambda), times the behind weight where s_j < 0."""
    from sparq.failures.injection import anchor_weights

    agents = [((30.0, 0.0, 0.0, 5.0), VEHICLE), ((60.0, 3.5, 0.0, 5.0), VEHICLE), ((-20.0, 0.0, 0.0, 5.0), VEHICLE),
              ((15.0, -1.0, 0.0, 0.0), VEHICLE), ((5.0, 3.5, 0.0, 5.0), VEHICLE)]
    for ego_speed in (10.0, 0.5):  # 0.5 m/s: below anchor_min_speed, which then sets the reach
        sc = make_scene(straight_road(2), (0.0, 0.0, 0.0, ego_speed), agents=agents)
        reach = max(ego_speed, cfg.anchor_min_speed) * cfg.anchor_time_scale
        raw = []
        for (x, y, _, _), _ in agents:
            w = np.exp(-max(x, 0.0) / reach - abs(y) / cfg.anchor_lateral_scale)
            raw.append(w * (cfg.anchor_behind_weight if x < 0 else 1.0))
        want = np.array(raw) / np.sum(raw)
        got = anchor_weights(sc, np.arange(len(agents)), cfg)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-15)
        # a subset of agents is weighted among itself
        np.testing.assert_allclose(anchor_weights(sc, np.array([0, 2]), cfg), want[[0, 2]] / want[[0, 2]].sum(),
                                   rtol=1e-9)
    uniform = FailureConfig.from_conf(load_conf("failure/paper", anchor_time_scale=None, anchor_behind_weight=1.0))
    assert anchor_weights(sc, np.arange(len(agents)), uniform) is None
    behind_only = FailureConfig.from_conf(load_conf("failure/paper", anchor_time_scale=None))
    w = anchor_weights(sc, np.arange(len(agents)), behind_only)
    np.testing.assert_allclose(w, np.array([1, 1, cfg.anchor_behind_weight, 1, 1]) / (4 + cfg.anchor_behind_weight))


def test_sampled_anchors_follow_the_weights(cfg):
    """With every monitor position on its anchor (tiny sigma_near, p_near = 1), the missed agents
    are drawn in proportion to the anchor weights (chi-square, 4 degrees of freedom, p = 0.001)."""
    from sparq.failures.injection import anchor_weights

    tight = FailureConfig.from_conf(load_conf("failure/paper", p_near=1.0, sigma_near=0.01, r_near=0.5))
    sc = road_scene([((12, 0, 0, 5), VEHICLE), ((30, 3.5, 0, 5), VEHICLE), ((-8, 0, 0, 5), VEHICLE),
                     ((20, 0, 0, 5), VEHICLE), ((45, 0, 0, 5), VEHICLE)])
    n = 6000
    fs = sample_failures(sc, np.random.default_rng(11), tight, num=n)
    assert all(f.branch == BRANCH_MISSED_AGENT for f in fs)
    counts = np.bincount([f.agent_index for f in fs], minlength=5)
    expected = n * anchor_weights(sc, np.arange(5), tight)
    assert np.sum((counts - expected) ** 2 / expected) < 18.47, (counts, expected)
