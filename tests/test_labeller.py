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
from sparq.planning.reference_predict import reference_predict
from sparq.planning.reward import CRITICAL, SAFE
from sparq.planning.rules import COLLISION, rule_robustness
from sparq.planning.tree import TreeConfig, build_tree
from sparq.scene.model import VEHICLE
from sparq.scenes.handmade import make_scene, straight_road
from sparq.scenes.synthetic import SyntheticSource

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
    # the cached labeller against the one-shot fast rules and the reference
    np.testing.assert_allclose(lab.labels().robustness, rule_robustness(sc, plans, lab.futures, CFG.rules),
                               atol=1e-12)
    ref = reference.rule_robustness(sc, plans, reference_predict(sc, CFG.predictor), CFG.rules)
    err = np.abs(lab.labels().robustness - ref)
    assert (err <= reference.fast_path_tolerance(CFG.rules)).all(), err.max(axis=0)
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
    with pytest.raises(IndexError):
        lab.without_agent(sc.num_agents)


def test_tree_plans_stopped_car_and_free_left_lane():
    tcfg = TreeConfig.from_conf(load_conf("planner/tree"))
    sc = stopped_car_scene()
    plans = build_tree(sc, tcfg)
    lab = label_plans(sc, plans)
    cs = plans.constant_speed_plan
    assert cs >= 0 and lab.cls[cs] == CRITICAL
    stopping = plans.stopping(0.1)
    assert stopping.any() and lab.reward[stopping].max() >= 150.0  # the best stopping plan is not Critical
    lane_change = plans.mask & (np.abs(plans.traj[:, -1, 1] - 3.5) < 1.0)
    assert lane_change.any() and (lab.cls[lane_change] != CRITICAL).any()
    assert lab.cls[choose_candidate(sc, plans, lab)] != CRITICAL


def _synthetic_cases(seeds):
    src = SyntheticSource.from_conf(load_conf("generator/synthetic"))
    tcfg = TreeConfig.from_conf(load_conf("planner/tree"))
    for seed in seeds:
        sc = src.scene(seed)
        yield sc, build_tree(sc, tcfg)


PLANS_PER_SCENE = 32  # the reference is slow: a random subset of each tree (and its candidate)


def assert_labels_match_reference(sc, plans, lab, rng, num_plans=PLANS_PER_SCENE):
    """The labeller's labels ``lab`` of ``plans`` on ``sc`` against the reference's (its own
    predictor, route and exact drivable area: nothing shared with the fast path but the scene and
    the configs), on every agent and a random subset of the plans (with the candidate): each rule within
    :func:`reference.fast_path_tolerance`, every per-agent collision column, and the reward and
    class wherever the tolerance cannot change them."""
    valid = np.flatnonzero(plans.mask)
    pick = np.union1d(rng.choice(valid, min(num_plans, len(valid)), replace=False), [lab.candidate])
    ref = reference.label_plans(sc, plans.traj[pick], reference_predict(sc, CFG.predictor), CFG.rules, CFG.reward)
    tol = reference.fast_path_tolerance(CFG.rules)
    err = np.abs(lab.robustness[pick] - ref.robustness)
    assert (err <= tol).all(), f"seed {sc.seed}: worst |fast - reference| per rule {err.max(axis=0)}"
    np.testing.assert_allclose(lab.collision_per_agent[pick], ref.collision_per_agent, atol=tol[COLLISION], rtol=0)
    # With every rule's sign settled (|rho| > tol), the reward can move by at most sum(scale * tol) / 7.
    settled = (np.abs(ref.robustness) > tol).all(axis=1)
    slack = float(np.dot(CFG.reward.scales, tol)) / len(tol)
    assert np.all(np.abs(lab.reward[pick] - ref.reward)[settled] <= slack + 1e-9)
    away = settled & (np.abs(ref.reward - CFG.reward.safe_above) > slack) & (
        np.abs(ref.reward - CFG.reward.critical_below) > slack)
    np.testing.assert_array_equal(lab.cls[pick][away], ref.cls[away])
    # the labeller's candidate (the best of all plans) is the best of the subset, up to the slack
    c = int(np.searchsorted(pick, lab.candidate))
    assert ref.reward[c] >= ref.reward.max() - 2 * slack
    return settled.mean(), away.mean()


def _check_scenes(seeds, num_plans=PLANS_PER_SCENE):
    shares = []
    for sc, plans in _synthetic_cases(seeds):
        lab = Labeller(sc, plans, CFG, futures=predict_agents(sc, CFG.predictor)).labels()  # the generator's path
        shares.append(assert_labels_match_reference(sc, plans, lab, np.random.default_rng(sc.seed), num_plans))
    settled, away = np.mean(shares, axis=0)
    assert settled > 0.8 and away > 0.8  # the classes were compared on most plans


@pytest.mark.parametrize("seeds", [range(0, 20), range(20, 40)])
def test_fast_matches_reference_on_40_synthetic_scenes_all_agents(seeds):
    _check_scenes(seeds)


@pytest.mark.slow
@pytest.mark.parametrize("chunk", range(10))
def test_fast_matches_reference_on_500_synthetic_scenes(chunk):
    _check_scenes(range(1000 + 50 * chunk, 1000 + 50 * (chunk + 1)), num_plans=64)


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
