"""The seven rules on hand-built scenes (each shown satisfied and violated), the exact box
distance, the fast path against the loop-based reference, and the rules config."""

import numpy as np
import pytest
import shapely
from handplans import make_plan, stack

from sparq.config import ConfigError, load_conf
from sparq.planning import reference
from sparq.planning.predict import PredictorConfig, predict_agents
from sparq.planning.reference_predict import reference_predict
from sparq.planning.rules import (
    COLLISION, OFFROAD, PROGRESSION, ROUTE_ALIGNMENT, ROUTE_CENTERLINE_DISTANCE, RULE_NAMES,
    SPEED_LIMIT, TRAFFIC_LIGHT, EgoFootprints, RuleConfig, box_signed_distance, collision_per_agent,
    rule_robustness,
)
from sparq.scene.model import PEDESTRIAN, VEHICLE
from sparq.scenes.handmade import make_scene, straight_road

CONF = load_conf("planner/rules")
CFG = RuleConfig.from_conf(CONF)
PRED = PredictorConfig.from_conf(load_conf("planner/predictor"))


def rho(scene, plans, cfg=CFG):
    return rule_robustness(scene, plans, predict_agents(scene, PRED), cfg)


def test_rule_names_and_order():
    assert RULE_NAMES == ("collision", "offroad", "traffic_light", "speed_limit", "progression",
                          "route_centerline_distance", "route_alignment")


def test_free_road_cruise_satisfies_every_rule():
    sc = make_scene(straight_road(2), (0.0, 0.0, 0.0, 14.0))
    r = rho(sc, stack(make_plan(speed=14.0)))[0]
    assert np.all(r > 0), dict(zip(RULE_NAMES, r))
    assert r[COLLISION] == CFG.clip and r[TRAFFIC_LIGHT] == CFG.clip  # nothing to hit, no light
    assert r[SPEED_LIMIT] == pytest.approx(15.5 - 14.0)
    assert r[ROUTE_CENTERLINE_DISTANCE] == pytest.approx(1.0)
    assert r[OFFROAD] == pytest.approx(1.75 - 0.95, abs=0.05)  # lane half width - ego half width


def test_stopped_car_ahead_collision():
    sc = make_scene(straight_road(2), (0.0, 0.0, 0.0, 15.0), agents=[((30.0, 0.0, 0.0, 0.0), VEHICLE)])
    r = rho(sc, stack(make_plan(), make_plan(accel=-5.0)))
    assert r[0, COLLISION] < 0 < r[1, COLLISION]
    # stopping: 22.5 m of travel, front bumper at 24.8 m, the car's rear at 27.7 m
    assert r[1, COLLISION] == pytest.approx(27.7 - 24.8, abs=1e-6)


def test_red_light_ahead():
    m = straight_road(2, breaks=[25.0])
    sc = make_scene(m, (0.0, 0.0, 0.0, 15.0), red_lanes=[0, 1])
    r = rho(sc, stack(make_plan(), make_plan(accel=-6.0)))
    assert r[0, TRAFFIC_LIGHT] < 0 < r[1, TRAFFIC_LIGHT]
    assert r[1, TRAFFIC_LIGHT] == pytest.approx(25.0 - (15.0 ** 2 / 12.0 + 2.3), abs=1e-6)
    green = make_scene(m, (0.0, 0.0, 0.0, 15.0))
    assert rho(green, stack(make_plan()))[0, TRAFFIC_LIGHT] == CFG.clip
    # already past the stop line at t0: not enforced
    past = make_scene(m, (24.0, 0.0, 0.0, 15.0), red_lanes=[0, 1], route=[0, 2])
    assert rho(past, stack(make_plan(x0=24.0)))[0, TRAFFIC_LIGHT] == CFG.clip


def test_yellow_is_configurable():
    m = straight_road(2, breaks=[25.0])
    sc = make_scene(m, (0.0, 0.0, 0.0, 15.0), light_states={0: 2, 1: 2})
    plans = stack(make_plan())
    assert rho(sc, plans)[0, TRAFFIC_LIGHT] == CFG.clip
    strict = RuleConfig.from_conf(load_conf("planner/rules", **{"traffic_light.yellow_is_red": True}))
    assert rho(sc, plans, strict)[0, TRAFFIC_LIGHT] < 0


def test_leaving_the_road_is_offroad():
    sc = make_scene(straight_road(2), (0.0, 0.0, 0.0, 15.0))
    r = rho(sc, stack(make_plan(lateral=-5.0), make_plan()))
    assert r[0, OFFROAD] < 0 < r[1, OFFROAD]


def test_speeding():
    sc = make_scene(straight_road(2, speed_limit=15.0), (0.0, 0.0, 0.0, 20.5))
    r = rho(sc, stack(make_plan(speed=20.5), make_plan(speed=20.5, accel=-3.0)))
    assert r[0, SPEED_LIMIT] == pytest.approx(15.5 - 20.5)
    sc2 = make_scene(straight_road(2, speed_limit=15.0), (0.0, 0.0, 0.0, 15.0))
    assert rho(sc2, stack(make_plan(speed=15.0)))[0, SPEED_LIMIT] == pytest.approx(0.5)


def test_stopping_on_a_free_road_fails_progression():
    sc = make_scene(straight_road(2, speed_limit=15.0), (0.0, 0.0, 0.0, 10.0))
    r = rho(sc, stack(make_plan(speed=10.0, accel=-5.0), make_plan(speed=10.0)))
    assert r[0, PROGRESSION] == pytest.approx(10.0 - 0.25 * 15.0 * 5.0, abs=1e-6)
    assert r[0, PROGRESSION] < 0 < r[1, PROGRESSION]


def test_lane_change_off_route_and_heading_deviation():
    sc = make_scene(straight_road(2), (0.0, 0.0, 0.0, 15.0))
    slow_change = make_plan(lateral=3.5, lateral_time=4.0)
    swerve = make_plan(lateral=2.5, lateral_time=0.8)  # heading peaks at atan(4.9 / 15) = 0.32 rad
    r = rho(sc, stack(slow_change, swerve, make_plan()))
    assert r[0, ROUTE_CENTERLINE_DISTANCE] == pytest.approx(1.0 - 3.5, abs=1e-6)
    assert r[0, ROUTE_ALIGNMENT] > 0  # a gentle lane change stays aligned
    assert r[1, ROUTE_ALIGNMENT] < 0 < r[2, ROUTE_ALIGNMENT]
    assert r[2, ROUTE_CENTERLINE_DISTANCE] > 0


def test_alignment_ignores_slow_steps():
    sc = make_scene(straight_road(2), (0.0, 0.0, 0.0, 0.5))
    plan = make_plan(speed=0.5)
    plan[:, 2] = 1.0  # facing sideways, but never faster than 1 m/s
    assert rho(sc, plan[None])[0, ROUTE_ALIGNMENT] == CFG.clip


def test_rear_end_contact_is_ignored_by_default():
    sc = make_scene(straight_road(2), (0.0, 0.0, 0.0, 10.0), agents=[((-8.0, 0.0, 0.0, 15.0), VEHICLE)])
    brake = stack(make_plan(speed=10.0, accel=-5.0))
    fut = predict_agents(sc, PRED)
    with_rule = rule_robustness(sc, brake, fut, CFG)[0, COLLISION]
    strict = RuleConfig.from_conf(load_conf("planner/rules", **{"collision.ignore_rear_end": False}))
    without = rule_robustness(sc, brake, fut, strict)[0, COLLISION]
    assert without < 0 < with_rule
    # a car driving into the ego's side is not a rear-end contact
    side = make_scene(straight_road(2), (0.0, 0.0, 0.0, 10.0),
                      agents=[((12.0, 8.0, -np.pi / 2, 8.0), PEDESTRIAN)])
    assert rho(side, stack(make_plan(speed=10.0)))[0, COLLISION] < 0



def test_cut_in_in_front_of_a_faster_car_is_a_collision():
    # The ego slows a little and moves one lane left in 1.5 s in front of a faster car coming from
    # behind in that lane: at first contact (step 8) the car's centre is 2.8 m behind and 2.1 m
    # beside the ego's, headings 0.28 rad apart -- from behind, but not in the ego's path. The
    # ego caused the contact: it counts (SPEC 6.1).
    sc = make_scene(straight_road(2), (0.0, 0.0, 0.0, 13.0), agents=[((-10.0, 3.5, 0.0, 20.0), VEHICLE)])
    cut_in = stack(make_plan(speed=13.0, accel=-1.0, lateral=3.5, lateral_time=1.5))
    fut = predict_agents(sc, PRED)
    fast = rule_robustness(sc, cut_in, fut, CFG)[0, COLLISION]
    assert fast < -0.5
    ref_fut = reference_predict(sc, PRED)
    assert reference.rule_robustness(sc, cut_in, ref_fut, CFG)[0, COLLISION] == pytest.approx(fast, abs=1e-9)
    # the first contact is behind the rear edge, within the heading bound, beyond the lateral bound
    t = next(t for t in range(50) if reference.box_signed_distance(
        (*cut_in[0, t + 1, :3], 4.6, 1.9), (*fut[0, t], 4.6, 1.9)) <= 0)
    e, c, s = cut_in[0, t + 1], np.cos(cut_in[0, t + 1, 2]), np.sin(cut_in[0, t + 1, 2])
    dx, dy = fut[0, t, 0] - e[0], fut[0, t, 1] - e[1]
    assert c * dx + s * dy < -2.3 and abs(fut[0, t, 2] - e[2]) < np.pi / 4
    assert abs(c * dy - s * dx) > CFG.rear_end_max_lateral_offset == 1.0
    # with a lateral bound wider than the offset it would be waived (the old behaviour)
    wide = RuleConfig.from_conf(load_conf("planner/rules", **{"collision.rear_end_max_lateral_offset": 3.0}))
    assert rule_robustness(sc, cut_in, fut, wide)[0, COLLISION] > 0
    assert reference.rule_robustness(sc, cut_in, ref_fut, wide)[0, COLLISION] > 0
    # a genuine follower in the ego's lane (starting 0.6 m off its axis) running into the braking
    # ego:
    # still waived, by both implementations
    follow = make_scene(straight_road(2), (0.0, 0.0, 0.0, 10.0), agents=[((-8.0, 0.6, 0.0, 15.0), VEHICLE)])
    brake = stack(make_plan(speed=10.0, accel=-5.0))
    fut = predict_agents(follow, PRED)
    strict = RuleConfig.from_conf(load_conf("planner/rules", **{"collision.ignore_rear_end": False}))
    assert rule_robustness(follow, brake, fut, strict)[0, COLLISION] < 0
    assert rule_robustness(follow, brake, fut, CFG)[0, COLLISION] > 0
    assert reference.rule_robustness(follow, brake, reference_predict(follow, PRED), CFG)[0, COLLISION] > 0


def _random_box(rng):
    # a third of the boxes axis-aligned (exact ties in the corner choice), the rest at any heading
    heading = rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2]) if rng.random() < 0.33 else rng.uniform(-np.pi, np.pi)
    return (rng.uniform(-6, 6), rng.uniform(-6, 6), heading, rng.uniform(0.4, 8.0), rng.uniform(0.4, 3.0))


def _box_arrays(boxes):
    b = np.array(boxes)
    return b[:, :2], np.cos(b[:, 2]), np.sin(b[:, 2]), b[:, 3] / 2, b[:, 4] / 2


def test_box_distance_matches_shapely_and_reference():
    rng = np.random.default_rng(0)
    A = [_random_box(rng) for _ in range(2000)]
    B = [_random_box(rng) for _ in range(2000)]
    pa, ca, sa, la, wa = _box_arrays(A)
    pb, cb, sb, lb, wb = _box_arrays(B)
    fast = box_signed_distance(pa, ca, sa, la, wa, pb, cb, sb, lb, wb)
    ref = np.array([reference.box_signed_distance(a, b) for a, b in zip(A, B)])
    np.testing.assert_allclose(fast, ref, atol=1e-9)
    shp = np.array([shapely.Polygon(reference.box_corners(*a)).distance(shapely.Polygon(reference.box_corners(*b)))
                    for a, b in zip(A, B)])
    apart = ref > 0
    assert apart.sum() > 300 and (~apart).sum() > 300
    np.testing.assert_allclose(fast[apart], shp[apart], atol=1e-9)
    assert np.all(shp[~apart] < 1e-9)
    # symmetric, and penetration of concentric equal boxes is their half width
    np.testing.assert_allclose(box_signed_distance(pb, cb, sb, lb, wb, pa, ca, sa, la, wa), fast, atol=1e-9)
    z = np.zeros((1, 2))
    assert box_signed_distance(z, np.ones(1), np.zeros(1), 2.3, 0.95, z, np.ones(1), np.zeros(1), 2.3, 0.95)[0] \
        == pytest.approx(-1.9)


def _traffic_scene(seed, agents=12):
    rng = np.random.default_rng(seed)
    m = straight_road(3, breaks=[60.0], speed_limit=14.0)
    ag = []
    while len(ag) < agents:
        x, lane = rng.uniform(-40, 120), int(rng.integers(0, 3))
        if abs(x) < 7 and lane == 0:
            continue
        typ = VEHICLE if rng.random() < 0.8 else PEDESTRIAN
        speed = rng.uniform(0, 16) if typ == VEHICLE else rng.uniform(0, 2)
        heading = rng.normal(0, 0.05) if typ == VEHICLE else rng.uniform(-np.pi, np.pi)
        size = (rng.uniform(3.8, 5.5), rng.uniform(1.7, 2.1)) if typ == VEHICLE else (0.6, 0.6)
        ag.append(((x, lane * 3.5 + rng.normal(0, 0.3), heading, speed, *size), typ))
    return make_scene(m, (0.0, 0.0, 0.0, 12.0), agents=ag, red_lanes=[0, 1, 2] if seed % 2 else [])


def _hand_plans(rng, n=24):
    plans = [make_plan(speed=12.0, accel=rng.uniform(-6, 2), lateral=rng.uniform(-5, 8),
                       lateral_time=rng.uniform(1.0, 5.0)) for _ in range(n)]
    return stack(*plans)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("ignore_rear_end", [True, False])
def test_fast_matches_reference_on_hand_built_traffic(seed, ignore_rear_end):
    cfg = RuleConfig.from_conf(load_conf("planner/rules", **{"collision.ignore_rear_end": ignore_rear_end}))
    sc = _traffic_scene(seed)
    plans = _hand_plans(np.random.default_rng(seed))
    fut = predict_agents(sc, PRED)
    fast = rule_robustness(sc, plans, fut, cfg)
    ref = reference.rule_robustness(sc, plans, reference_predict(sc, PRED), cfg)
    np.testing.assert_allclose(fast, ref, atol=1e-4)
    assert (fast[:, COLLISION] < 0).any() and (fast[:, COLLISION] > 0).any()


def test_per_agent_columns():
    sc = _traffic_scene(3)
    plans = _hand_plans(np.random.default_rng(3))
    fut = predict_agents(sc, PRED)
    ego = EgoFootprints.from_traj(plans, 4.6, 1.9)
    sizes = sc.agents[:, -1, 5:7]
    cols = collision_per_agent(ego, fut, sizes, CFG)
    assert cols.shape == (len(plans), sc.num_agents)
    np.testing.assert_allclose(cols.min(axis=1), rule_robustness(sc, plans, fut, CFG)[:, COLLISION])
    # one column = the rule against that agent alone
    for i in (0, 5):
        alone = collision_per_agent(ego, fut[i:i + 1], sizes[i:i + 1], CFG)[:, 0]
        np.testing.assert_array_equal(alone, cols[:, i])
    inactive = collision_per_agent(ego, fut, sizes, CFG, active=np.zeros(sc.num_agents, bool))
    assert np.all(inactive == CFG.clip)


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="^(planner.rules.)?clip: "):
        RuleConfig.from_conf(load_conf("planner/rules", clip=0.0))
    with pytest.raises(ConfigError, match="offroad.raster_margin"):
        RuleConfig.from_conf(load_conf("planner/rules", **{"offroad.raster_margin": 5.0}))
    with pytest.raises(ConfigError, match="route.alignment_tolerance"):
        RuleConfig.from_conf(load_conf("planner/rules", **{"route.alignment_tolerance": -1.0}))
    with pytest.raises(ConfigError, match="collision.ignore_rear"):
        RuleConfig.from_conf(load_conf("planner/rules", **{"collision.ignore_rear": True}))
    with pytest.raises(ConfigError, match="collision.rear_end_max_lateral_offset"):
        RuleConfig.from_conf(load_conf("planner/rules", **{"collision.rear_end_max_lateral_offset": -0.1}))
    with pytest.raises(ConfigError, match="offroad.raster_pad"):
        RuleConfig.from_conf(load_conf("planner/rules", **{"offroad.raster_pad": 0.2}))
    with pytest.raises(ValueError, match="futures"):
        sc = make_scene(straight_road(2), (0.0, 0.0, 0.0, 10.0), agents=[((20.0, 0.0, 0.0, 0.0), VEHICLE)])
        rule_robustness(sc, stack(make_plan()), np.zeros((1, 40, 3)), CFG)


def _tree_like_plans():
    """Plans in two groups that share their first 25 steps, as the tree's do."""
    plans = []
    for accel in (0.0, -2.0):
        base = make_plan(speed=12.0, accel=accel)
        for lateral in (-4.0, -1.0, 0.0, 2.5, 6.0):
            p = base.copy()
            ramp = np.clip((np.arange(51) - 25) / 20.0, 0.0, 1.0)
            p[:, 1] += lateral * ramp
            p[:, 2] += np.arctan(lateral / 24.0) * (ramp > 0) * (ramp < 1)
            plans.append(p)
    return stack(*plans)


def test_distinct_states_and_shared_prefixes_change_nothing():
    from sparq.planning.rules import distinct_states
    plans = _tree_like_plans()
    new, index = distinct_states(plans)
    np.testing.assert_array_equal(plans[new][index][..., :4], plans[..., :4])
    assert new.sum() == 1 + 2 * 25 + 10 * 25  # t0, two shared prefixes of steps 1..25, then each plan
    assert distinct_states(plans[[0, 5]])[0][:, 1:].all()  # only t0 shared
    sc = _traffic_scene(1)
    fut = predict_agents(sc, PRED)
    base = rule_robustness(sc, plans, fut, CFG)
    perm = np.random.default_rng(0).permutation(len(plans))  # breaks most of the sharing
    np.testing.assert_allclose(rule_robustness(sc, plans[perm], fut, CFG), base[perm], atol=1e-12)
    np.testing.assert_allclose(reference.rule_robustness(sc, plans, reference_predict(sc, PRED), CFG), base, atol=1e-4)


def test_route_projection_is_exact_whatever_the_grid_cell():
    from sparq.planning.rules import route_frame
    from sparq.scene import MapData
    a = np.linspace(0.0, 3.0, 80)
    bend = np.stack([30.0 * np.sin(a), 30.0 * (1 - np.cos(a))], 1)  # a U-turn: near folds
    m = MapData.from_lists(lanes=[bend], lane_width=np.array([3.5]), lane_speed_limit=np.array([10.0]))
    sc = make_scene(m, (0.0, 0.0, 0.0, 5.0))
    rng = np.random.default_rng(4)
    pts = np.concatenate([bend[rng.integers(0, 80, 3000)] + rng.uniform(-8.0, 8.0, (3000, 2)),
                          rng.uniform(-400.0, 400.0, (200, 2))])  # some far outside the route
    ref = np.stack(reference.RouteLine.build(m, sc.route, CFG.route_extension).project(pts), 1)  # shapely
    for cell in (0.3, 2.0, 50.0):
        rf = route_frame(sc, RuleConfig.from_conf(load_conf("planner/rules", **{"route.projection_cell": cell})))
        np.testing.assert_allclose(np.stack(rf.project(pts), 1), ref, atol=1e-9)
    with pytest.raises(ConfigError, match="route.projection_cell"):
        RuleConfig.from_conf(load_conf("planner/rules", **{"route.projection_cell": 0.0}))


def _branching_plans(speed=12.0):
    """A two-stage tree by hand: 3 first stages x 4 second stages, the children of a first stage
    sharing its 25 steps exactly (positions need not be continuous for the rules)."""
    plans = []
    for a1 in (0.0, -3.0, -6.0):
        base = make_plan(speed=speed, accel=a1)
        v25 = base[25, 3]
        for a2, lat in ((2.0, 0.0), (0.0, 3.5), (-4.0, 0.0), (1.0, -1.5)):
            tail = make_plan(x0=base[25, 0], speed=v25, accel=a2, lateral=lat, lateral_time=2.0, steps=25)
            p = base.copy()
            p[26:] = tail[1:]
            plans.append(p)
    return stack(*plans)


@pytest.mark.parametrize("ignore_rear_end", [True, False])
def test_contacts_in_the_shared_prefix_and_in_the_suffixes_match_reference(ignore_rear_end):
    cfg = RuleConfig.from_conf(load_conf("planner/rules", **{"collision.ignore_rear_end": ignore_rear_end}))
    plans = _branching_plans()
    ego = EgoFootprints.from_traj(plans, 4.6, 1.9)
    assert ego.split == 25 and len(ego.reps) == 3
    # stopped car ahead (hit in some prefixes, in some suffixes), a faster car from behind
    # (rear-end contacts), a car in the left lane, a pedestrian crossing
    sc = make_scene(straight_road(2), (0.0, 0.0, 0.0, 12.0),
                    agents=[((28.0, 0.0, 0.0, 0.0), VEHICLE), ((-9.0, 0.0, 0.0, 17.0), VEHICLE),
                            ((25.0, 3.5, 0.0, 9.0), VEHICLE), ((50.0, -6.0, np.pi / 2, 1.4), PEDESTRIAN)])
    fut = predict_agents(sc, PRED)
    fast = rule_robustness(sc, plans, fut, cfg)
    ref = reference.rule_robustness(sc, plans, reference_predict(sc, PRED), cfg)
    np.testing.assert_allclose(fast, ref, atol=1e-9)
    sizes = sc.agents[:, -1, 5:7]
    cols = collision_per_agent(ego, fut, sizes, cfg)
    assert (cols[:, 0] < 0).any() and (cols[:, 0] > 0).any()  # some plans hit the stopped car
    # the car from behind touches braking plans, in the prefix and in suffixes: ignored or not
    strict = RuleConfig.from_conf(load_conf("planner/rules", **{"collision.ignore_rear_end": False}))
    touched = collision_per_agent(ego, fut, sizes, strict)[:, 1] < 0
    assert touched.sum() >= 4
    assert np.all((cols[touched, 1] > 0) == ignore_rear_end)
    # the same plans without the shared structure (each plan alone) give the same columns
    alone = np.concatenate([collision_per_agent(EgoFootprints.from_traj(p[None], 4.6, 1.9),
                                                fut, sizes, cfg) for p in plans])
    np.testing.assert_array_equal(cols, alone)
