"""The labelling API: label_plans, choose_candidate, incremental relabelling, masked plans, and
the fast rules against the reference on synthetic scenes with the tree's plans."""

import numpy as np
import pytest
from handplans import make_plan, stack

from sparq.config import load_conf
from sparq.planning import reference
from sparq.planning.labeller import Labeller, PlanLabels, choose_candidate, default_config, label_plans
from sparq.planning.plans import Plans
from sparq.planning.predict import predict_agents, scene_states_at_t0
from sparq.planning.reward import CRITICAL, SAFE
from sparq.planning.rules import COLLISION, rule_robustness
from sparq.scene.model import VEHICLE
from sparq.scenes.handmade import make_scene, straight_road

CFG = default_config()


def stopped_car_scene():
    return make_scene(straight_road(2), (0.0, 0.0, 0.0, 15.0), agents=[((30.0, 0.0, 0.0, 0.0), VEHICLE)])


def test_label_plans_shapes_and_classes():
    sc = stopped_car_scene()
    plans = stack(make_plan(), make_plan(accel=-5.0), make_plan(lateral=3.5, lateral_time=1.6))
    lab = label_plans(sc, plans)
    assert isinstance(lab, PlanLabels)
    assert lab.robustness.shape == (3, 7) and lab.reward.shape == (3,) and lab.cls.dtype == np.int8
    assert lab.collision_per_agent.shape == (3, 1)
    assert lab.cls[0] == CRITICAL  # constant speed into the stopped car
    assert lab.cls[1] != CRITICAL  # braking stops short of it
    assert lab.cls[2] != CRITICAL  # the free left lane
    assert choose_candidate(sc, plans) in (1, 2)


def test_masked_plans_are_never_chosen_and_critical():
    sc = make_scene(straight_road(2), (0.0, 0.0, 0.0, 14.0))
    traj = stack(make_plan(speed=14.0), make_plan(speed=14.0), make_plan(speed=14.0, accel=-5.0))
    plans = Plans(traj=traj, mask=np.array([False, True, True]))
    lab = label_plans(sc, plans)
    assert np.all(lab.robustness[0] == -CFG.rules.clip) and lab.cls[0] == CRITICAL
    assert lab.cls[1] == SAFE
    assert choose_candidate(sc, plans, lab) == 1
    # ties go to the lowest index
    same = Plans(traj=stack(*[make_plan(speed=14.0)] * 3), mask=np.ones(3, bool))
    assert choose_candidate(sc, same) == 0
    with pytest.raises(ValueError, match="no valid plan"):
        choose_candidate(sc, Plans(traj=traj, mask=np.zeros(3, bool)))


def _traffic(seed=0, n=10):
    rng = np.random.default_rng(seed)
    ag = [((rng.uniform(-30, 90), 3.5 * rng.integers(0, 2), 0.0, rng.uniform(0, 15)), VEHICLE) for _ in range(n)]
    ag = [a for a in ag if not (abs(a[0][0]) < 8 and a[0][1] == 0)]
    sc = make_scene(straight_road(2), (0.0, 0.0, 0.0, 12.0), agents=ag)
    plans = stack(*[make_plan(speed=12.0, accel=a, lateral=d, lateral_time=2.5)
                    for a in (-5, -2, 0, 1.5) for d in (-2, 0, 3.5)])
    return sc, plans


def test_incremental_relabelling_equals_full_relabelling():
    sc, plans = _traffic()
    lab = Labeller(sc, plans)
    np.testing.assert_array_equal(lab.labels().robustness, label_plans(sc, plans).robustness)
    for i in (0, sc.num_agents - 1):
        inc = lab.without_agent(i)
        full = label_plans(sc.remove_agent(i), plans)
        np.testing.assert_allclose(inc.robustness, full.robustness, atol=1e-12)
        np.testing.assert_array_equal(inc.cls, full.cls)
    state = scene_states_at_t0(sc)[0].copy()
    state[0] += 25.0
    inc = lab.with_agent(state, VEHICLE)
    full = label_plans(sc.add_agent(state, VEHICLE), plans)
    np.testing.assert_allclose(inc.robustness, full.robustness, atol=1e-12)
    np.testing.assert_allclose(inc.collision_per_agent, full.collision_per_agent, atol=1e-12)
    # another agent set on the same map and plans reuses the map rules
    other = lab.for_scene(sc.remove_agent(1))
    assert other.map_rules is lab.map_rules
    np.testing.assert_allclose(other.labels().robustness, lab.without_agent(1).robustness, atol=1e-12)
    with pytest.raises(ValueError, match="more than its agents"):
        lab.for_scene(make_scene(straight_road(2), (1.0, 0.0, 0.0, 12.0)))
    with pytest.raises(IndexError):
        lab.without_agent(sc.num_agents)


def test_tree_plans_stopped_car_and_free_left_lane():
    tree = pytest.importorskip("sparq.planning.tree")
    tcfg = tree.TreeConfig.from_conf(load_conf("planner/tree"))
    sc = stopped_car_scene()
    plans = tree.build_tree(sc, tcfg)
    lab = label_plans(sc, plans)
    cs = plans.constant_speed_plan
    assert cs >= 0 and lab.cls[cs] == CRITICAL
    stopping = plans.stopping(0.1) if hasattr(plans, "stopping") else plans.mask
    assert stopping.any() and lab.reward[stopping].max() >= 150.0  # the best stopping plan is not Critical
    lane_change = plans.mask & (np.abs(plans.traj[:, -1, 1] - 3.5) < 1.0)
    assert lane_change.any() and (lab.cls[lane_change] != CRITICAL).any()
    assert lab.cls[choose_candidate(sc, plans, lab)] != CRITICAL


def _synthetic_cases(seeds):
    synthetic = pytest.importorskip("sparq.scenes.synthetic")
    tree = pytest.importorskip("sparq.planning.tree")
    if not hasattr(synthetic, "SyntheticSource"):
        pytest.skip("synthetic source not available")
    src = synthetic.SyntheticSource.from_conf(load_conf("generator/synthetic"))
    tcfg = tree.TreeConfig.from_conf(load_conf("planner/tree"))
    for seed in seeds:
        sc = src.scene(seed)
        yield sc, tree.build_tree(sc, tcfg)


def _check_against_reference(sc, plans, max_agents=2):
    """Fast vs reference on all plans; the collision rule on the (at most) ``max_agents`` agents
    that come closest to any plan (both implementations get the same agents)."""
    traj = plans.traj[plans.mask]
    fut = predict_agents(sc, CFG.predictor)
    lab = Labeller(sc, plans, CFG, futures=fut)
    closest = np.argsort(lab.columns.min(axis=0, initial=np.inf))[:max_agents] if sc.num_agents else np.zeros(0, int)
    keep = np.zeros(sc.num_agents, bool)
    keep[closest] = True
    sub = sc.replace(agents=sc.agents[keep], agents_valid=sc.agents_valid[keep],
                     agents_type=sc.agents_type[keep], agents_id=sc.agents_id[keep])
    fast = rule_robustness(sub, traj, fut[keep], CFG.rules)
    ref = reference.rule_robustness(sub, traj, fut[keep], CFG.rules)
    np.testing.assert_allclose(fast, ref, atol=1e-4)
    np.testing.assert_array_equal(reference.classify(reference.reward(ref, CFG.reward), CFG.reward),
                                  lab.for_scene(sub, futures=fut[keep]).labels().cls[plans.mask])
    # the full labeller's collision column of a kept agent equals the subset's
    if keep.any():
        np.testing.assert_allclose(lab.columns[:, keep].min(axis=1), fast[:, COLLISION], atol=1e-12)


def test_fast_matches_reference_on_synthetic_scenes():
    for sc, plans in _synthetic_cases(range(12)):
        _check_against_reference(sc, plans)


@pytest.mark.slow
@pytest.mark.parametrize("chunk", range(10))
def test_fast_matches_reference_on_500_synthetic_scenes(chunk):
    for sc, plans in _synthetic_cases(range(1000 + 50 * chunk, 1000 + 50 * (chunk + 1))):
        _check_against_reference(sc, plans)


def test_planning_and_labelling_do_not_keep_maps_alive():
    """Lane graphs, route frames and rasters are memoised per map; a generator that labels
    thousands of scenes must not keep their maps (and all that) in memory."""
    import gc
    import weakref

    from sparq.planning.tree import TreeConfig, build_tree
    sc = make_scene(straight_road(2), (0.0, 0.0, 0.0, 10.0), agents=[((30.0, 0.0, 0.0, 5.0), VEHICLE)])
    lab = Labeller(sc, build_tree(sc, TreeConfig.from_conf(load_conf("planner/tree"))), CFG)
    lab.labels()
    lab.with_agent(np.array([20.0, 3.5, 0.0, 5.0, 0.0, 4.5, 1.9]), VEHICLE)
    ref = weakref.ref(sc.map)
    del sc, lab
    gc.collect()
    assert ref() is None


def test_non_finite_plans_are_refused_naming_the_plan():
    sc = make_scene(straight_road(2), (0.0, 0.0, 0.0, 10.0))
    plans = stack(make_plan(), make_plan())
    plans[1, 7, 0] = np.nan
    with pytest.raises(ValueError, match=r"plan\(s\) \[1\]"):
        label_plans(sc, plans, CFG)
    with pytest.raises(ValueError, match=r"plan\(s\) \[1\]"):
        rule_robustness(sc, plans, np.zeros((0, plans.shape[1] - 1, 3)), CFG.rules)
