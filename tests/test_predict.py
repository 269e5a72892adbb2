"""Agent predictors (SPEC section 4): lane-keep for vehicles, constant velocity, static."""

from __future__ import annotations

import numpy as np
import pytest

from sparq.config import ConfigError, load_conf
from sparq.planning.lanegraph import lane_graph
from sparq.planning.predict import (
    PredictorConfig, predict_agent_state, predict_agents, predict_states, scene_states_at_t0,
)
from sparq.scene.geometry import LaneIndex
from sparq.scene.model import CYCLIST, PEDESTRIAN, STATIC, VEHICLE, MapData, wrap_angle
from sparq.scenes.handmade import make_scene, straight_road

CFG = PredictorConfig.from_conf(load_conf("planner/predictor"))
T = np.arange(1, 51) * 0.1


def arc(radius: float, start: float, sweep: float, centre=(0.0, 0.0), spacing: float = 0.5) -> np.ndarray:
    """Counter-clockwise arc (sweep > 0) or clockwise arc (sweep < 0) as a polyline."""
    n = int(np.ceil(abs(sweep) * radius / spacing)) + 1
    a = start + np.linspace(0.0, sweep, n)
    return np.stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)], axis=1)


def curved_map(radius: float = 60.0) -> MapData:
    """Straight lead-in along +x ending at (0, 0), then a left curve of ``radius`` (centre (0, R))."""
    lead = np.stack([np.linspace(-50, 0, 51), np.zeros(51)], axis=1)
    curve = arc(radius, -np.pi / 2, np.pi / 2, centre=(0.0, radius))
    return MapData.from_lists(lanes=[lead, curve], successors=[[1], []], lane_width=np.full(2, 3.5),
                              lane_speed_limit=np.full(2, 15.0))


def fork_map() -> MapData:
    """Lane 0 along +x to (0, 0); successors: lane 1 turns right (R = 15 m), lane 2 goes straight."""
    lead = np.stack([np.linspace(-40, 0, 41), np.zeros(41)], axis=1)
    right_turn = arc(15.0, np.pi / 2, -np.pi / 2, centre=(0.0, -15.0))
    straight = np.stack([np.linspace(0, 60, 61), np.zeros(61)], axis=1)
    return MapData.from_lists(lanes=[lead, right_turn, straight], successors=[[1, 2], [], []],
                              lane_width=np.full(3, 3.5), lane_speed_limit=np.full(3, 15.0))


def test_car_on_straight_lane_keeps_lane_at_its_speed():
    m = straight_road(3)
    scene = make_scene(m, (0.0, 0.0, 0.0, 10.0), agents=[((20.0, 3.5, 0.0, 12.0), VEHICLE)])
    pred = predict_agents(scene, CFG)
    assert pred.shape == (1, 50, 3)
    np.testing.assert_allclose(pred[0, :, 0], 20.0 + 12.0 * T, atol=1e-9)
    np.testing.assert_allclose(pred[0, :, 1], 3.5, atol=1e-9)
    np.testing.assert_allclose(pred[0, :, 2], 0.0, atol=1e-9)


def test_offset_car_on_curve_converges_to_centerline_and_follows_curve():
    R, v = 60.0, 10.0
    m = curved_map(R)
    # 1 m right of the curve's centerline (outside the left curve), heading along the tangent.
    theta0 = -np.pi / 2 + 10.0 / R
    x0, y0 = (R + 1.0) * np.cos(theta0), R + (R + 1.0) * np.sin(theta0)
    scene = make_scene(m, (-30.0, 0.0, 0.0, 5.0), agents=[((x0, y0, theta0 + np.pi / 2, v), VEHICLE)])
    pred = predict_agents(scene, CFG)[0]
    r = np.hypot(pred[:, 0], pred[:, 1] - R)
    lateral = r - R  # > 0: right of (outside) the centerline
    np.testing.assert_allclose(lateral[0], 1.0 * np.exp(-0.1), atol=0.02)
    np.testing.assert_allclose(lateral, np.exp(-T / CFG.offset_time_constant), atol=0.02)
    assert abs(lateral[-1]) < 0.02
    # Follows the curve at its speed: the angle swept on the centerline is v t / R.
    theta = np.arctan2(pred[:, 1] - R, pred[:, 0])
    np.testing.assert_allclose(theta, theta0 + v * T / R, atol=2e-3)
    np.testing.assert_allclose(wrap_angle(pred[:, 2] - (theta + np.pi / 2)), 0.0, atol=3e-3)


def test_vehicle_follows_the_straightest_successor_and_runs_straight_past_the_map():
    m = fork_map()
    scene = make_scene(m, (-35.0, 0.0, 0.0, 5.0), agents=[((-10.0, 0.0, 0.0, 15.0), VEHICLE)])
    pred = predict_agents(scene, CFG)[0]
    # 75 m travelled: 10 m on lane 0, 60 m on the straight successor, 5 m straight past its end.
    np.testing.assert_allclose(pred[:, 0], -10.0 + 15.0 * T, atol=1e-6)
    np.testing.assert_allclose(pred[:, 1], 0.0, atol=1e-6)
    assert lane_graph(m).straightest[0] == 2


def test_vehicle_follows_a_turning_successor_when_it_is_the_only_one():
    lead = np.stack([np.linspace(-40, 0, 41), np.zeros(41)], axis=1)
    right_turn = arc(15.0, np.pi / 2, -np.pi / 2, centre=(0.0, -15.0))
    m = MapData.from_lists(lanes=[lead, right_turn], successors=[[1], []], lane_width=np.full(2, 3.5),
                           lane_speed_limit=np.full(2, 15.0))
    scene = make_scene(m, (-35.0, 0.0, 0.0, 5.0), agents=[((-5.0, 0.0, 0.0, 5.0), VEHICLE)])
    pred = predict_agents(scene, CFG)[0]
    k = 19  # t = 2.0 s: 10 m travelled, 5 m into the turn
    np.testing.assert_allclose(np.hypot(pred[k, 0], pred[k, 1] + 15.0), 15.0, atol=0.01)
    np.testing.assert_allclose(pred[k, 2], -5.0 / 15.0, atol=0.01)


def test_pedestrian_and_cyclist_move_at_constant_velocity():
    m = straight_road(2)
    scene = make_scene(m, (0.0, 0.0, 0.0, 10.0), agents=[
        ((15.0, -4.0, np.pi / 2, 1.4, 0.5, 0.5), PEDESTRIAN),
        ((30.0, 3.5, 0.0, 5.0, 1.8, 0.7), CYCLIST)])  # the cyclist is on a lane: still CV
    pred = predict_agents(scene, CFG)
    np.testing.assert_allclose(pred[0, :, 0], 15.0, atol=1e-9)
    np.testing.assert_allclose(pred[0, :, 1], -4.0 + 1.4 * T, atol=1e-9)
    np.testing.assert_allclose(pred[0, :, 2], np.pi / 2)
    np.testing.assert_allclose(pred[1, :, 0], 30.0 + 5.0 * T, atol=1e-9)
    np.testing.assert_allclose(pred[1, :, 1], 3.5, atol=1e-9)


def test_static_object_stays_in_place_even_with_a_velocity():
    m = straight_road(2)
    scene = make_scene(m, (0.0, 0.0, 0.0, 10.0), agents=[((25.0, 0.5, 0.3, 2.0), STATIC)])
    pred = predict_agents(scene, CFG)[0]
    np.testing.assert_array_equal(pred, np.tile([25.0, 0.5, 0.3], (50, 1)))


@pytest.mark.parametrize("state", [
    (20.0, 0.0, np.pi / 2, 8.0),          # crossing the lane: heading error pi/2 > pi/4
    (20.0, 2.5 + 3.5, 0.0, 8.0),          # 2.5 m beside the outer lane's centerline
    (400.0, 0.0, 0.0, 8.0),               # beyond the end of the map's lanes
])
def test_vehicle_without_lane_match_moves_at_constant_velocity(state):
    m = straight_road(2)
    scene = make_scene(m, (0.0, 0.0, 0.0, 10.0), agents=[(state, VEHICLE)])
    pred = predict_agents(scene, CFG)[0]
    x, y, h, v = state
    np.testing.assert_allclose(pred[:, 0], x + v * np.cos(h) * T, atol=1e-9)
    np.testing.assert_allclose(pred[:, 1], y + v * np.sin(h) * T, atol=1e-9)
    np.testing.assert_allclose(pred[:, 2], h)


def test_parked_vehicle_beside_the_centerline_stays_put():
    m = straight_road(2)
    scene = make_scene(m, (0.0, 0.0, 0.0, 10.0), agents=[((30.0, -1.2, 0.0, 0.0), VEHICLE)])
    pred = predict_agents(scene, CFG)[0]
    np.testing.assert_allclose(pred[:, :2], np.tile([30.0, -1.2], (50, 1)))


def test_lane_match_minimises_offset_plus_weighted_heading_difference():
    # Lane 0 along +x; lane 1 crosses it at 0.4 rad. The agent is 0.5 m from lane 0 but heads
    # along lane 1, 1.5 m away: costs 0.5 + 5 * 0.4 = 2.5 (lane 0) vs 1.5 (lane 1).
    a = np.stack([np.linspace(-50, 100, 151), np.zeros(151)], axis=1)
    yb = 0.5 + 1.5 / np.cos(0.4)
    u = np.linspace(-40, 60, 101)
    b = np.stack([20.0 + u * np.cos(0.4), yb + u * np.sin(0.4)], axis=1)
    m = MapData.from_lists(lanes=[a, b], lane_width=np.full(2, 3.5), lane_speed_limit=np.full(2, 15.0))
    scene = make_scene(m, (-40.0, 0.0, 0.0, 5.0), route=[0], agents=[
        ((20.0, 0.5, 0.4, 10.0), VEHICLE),    # matched to lane 1
        ((20.0, 0.5, 0.0, 10.0), VEHICLE)])   # heading along lane 0: lane 0
    pred = predict_agents(scene, CFG)
    np.testing.assert_allclose(pred[0, :, 2], 0.4, atol=1e-6)
    np.testing.assert_allclose(pred[1, :, 2], 0.0, atol=1e-6)
    np.testing.assert_allclose(pred[1, -1, 1], 0.5 * np.exp(-5.0), atol=1e-6)


def test_lane_match_picks_the_nearer_of_parallel_lanes():
    m = straight_road(2)
    scene = make_scene(m, (0.0, 0.0, 0.0, 10.0), agents=[((20.0, 1.6, 0.0, 10.0), VEHICLE),
                                                         ((20.0, 1.9, 0.0, 10.0), VEHICLE)])
    pred = predict_agents(scene, CFG)
    np.testing.assert_allclose(pred[:, -1, 1], [1.6 * np.exp(-5.0), 3.5 - 1.6 * np.exp(-5.0)], atol=1e-6)


def _random_scene(seed: int, n: int = 40):
    rng = np.random.default_rng(seed)
    m = curved_map(50.0)
    agents = []
    for _ in range(n):
        typ = int(rng.choice([VEHICLE, VEHICLE, VEHICLE, PEDESTRIAN, CYCLIST, STATIC]))
        on_lane = rng.random() < 0.7
        if on_lane:
            i = rng.integers(0, len(m.lane_xy) - 2)
            p, q = m.lane_xy[i], m.lane_xy[i + 1]
            h = np.arctan2(*(q - p)[::-1]) + rng.normal(0, 0.2)
            xy = p + rng.normal(0, 1.0, 2)
        else:
            xy, h = rng.uniform(-60, 60, 2), rng.uniform(-np.pi, np.pi)
        agents.append(((xy[0], xy[1], h, rng.uniform(0, 15)), typ))
    return make_scene(m, (-40.0, 0.0, 0.0, 8.0), agents=agents)


def test_vectorised_prediction_equals_per_agent_prediction():
    for seed in range(3):
        scene = _random_scene(seed)
        pred = predict_agents(scene, CFG)
        states = scene_states_at_t0(scene)
        idx = LaneIndex(scene.map)
        loop = np.stack([predict_agent_state(scene, states[i], int(scene.agents_type[i]), CFG, idx)
                         for i in range(scene.num_agents)])
        np.testing.assert_allclose(pred, loop, rtol=0, atol=1e-12)
        assert np.isfinite(pred).all()
        # each_alone: exactly (to the bit) what predicting each agent alone gives
        alone = predict_states(states, scene.agents_type, lane_graph(scene.map, idx), CFG, each_alone=True)
        np.testing.assert_array_equal(alone, loop)


def test_predict_agent_state_matches_the_agent_added_to_the_scene():
    scene = _random_scene(7, n=5)
    state = np.array([-20.0, 0.5, 0.05, 9.0, 0.5, 4.5, 1.9])
    alone = predict_agent_state(scene, state, VEHICLE, CFG)
    added = predict_agents(scene.add_agent(state, VEHICLE), CFG)[-1]
    np.testing.assert_allclose(alone, added, atol=1e-12)
    # Lane-kept: on the straight lead-in (first 2 s) it converges to y = 0 instead of drifting.
    assert np.all(np.diff(np.abs(alone[:20, 1])) < 0) and abs(alone[19, 1]) < 0.1


def test_agent_invalid_at_t0_is_predicted_from_its_last_valid_state():
    m = straight_road(1)
    scene = make_scene(m, (0.0, 0.0, 0.0, 10.0), agents=[((20.0, 0.0, 0.0, 10.0), VEHICLE)])
    valid = scene.agents_valid.copy()
    valid[0, -3:] = False  # last valid step is t0 - 0.3 s, where the agent was at x = 17
    agents = scene.agents.copy()
    agents[0, -3:] = 0.0
    scene = scene.replace(agents=agents, agents_valid=valid)
    pred = predict_agents(scene, CFG)[0]
    np.testing.assert_allclose(pred[:, 0], 20.0 + 10.0 * T, atol=1e-9)


def test_empty_scene_gives_empty_prediction():
    scene = make_scene(straight_road(1), (0.0, 0.0, 0.0, 10.0))
    assert predict_agents(scene, CFG).shape == (0, 50, 3)
    assert predict_states(np.zeros((0, 7)), np.zeros(0), lane_graph(scene.map), CFG).shape == (0, 50, 3)


def test_horizon_and_step_come_from_the_config():
    cfg = PredictorConfig.from_conf(load_conf("planner/predictor", horizon_steps=20, dt=0.2))
    scene = make_scene(straight_road(1), (0.0, 0.0, 0.0, 10.0), agents=[((5.0, 0.0, 0.0, 10.0), VEHICLE)])
    pred = predict_agents(scene, cfg)[0]
    assert pred.shape == (20, 3)
    np.testing.assert_allclose(pred[-1, 0], 5.0 + 10.0 * 4.0)


@pytest.mark.parametrize("key,value", [("dt", 0.0), ("lane_max_offset", -1.0),
                                       ("offset_time_constant", 0.0), ("horizon_steps", 0),
                                       ("lane_max_heading_error", 4.0), ("successor_max_lanes", 0)])
def test_invalid_config_raises_naming_the_key(key, value):
    with pytest.raises(ConfigError, match=key):
        PredictorConfig.from_conf(load_conf("planner/predictor", **{key: value}))


def test_unknown_config_key_is_rejected():
    conf = dict(load_conf("planner/predictor"))
    conf["lane_max_ofset"] = 1.0
    with pytest.raises(ConfigError, match="lane_max_ofset"):
        PredictorConfig.from_conf(conf)


def test_lane_match_refuses_mismatched_or_non_finite_input():
    from sparq.planning.lanegraph import lane_graph
    m = straight_road(2)  # the graph holds its map weakly
    g = lane_graph(m)
    lane, s, d = g.match(np.array([[1.0, 0.0], [1.0, 3.5]]), np.zeros(2), 2.0, 0.78, 5.0)
    assert list(lane) == [0, 1]
    with pytest.raises(ValueError, match="headings: expected 2"):
        g.match(np.array([[1.0, 0.0], [1.0, 3.5]]), np.zeros(1), 2.0, 0.78, 5.0)
    with pytest.raises(ValueError, match="not finite"):
        g.match(np.array([[np.nan, 0.0]]), np.zeros(1), 2.0, 0.78, 5.0)


def test_compiled_lane_match_equals_the_lane_index_with_projections_only():
    """The predictor's compiled lane match is ``LaneIndex.lookup`` restricted to the point's
    projections (SPEC 4), point for point."""
    rng = np.random.default_rng(3)
    for m in (straight_road(3), curved_map(40.0), fork_map()):
        g = lane_graph(m)
        v = rng.integers(0, len(m.lane_xy), 600)
        pts = m.lane_xy[v] + rng.normal(0.0, 1.5, (600, 2))
        heading = rng.uniform(-np.pi, np.pi, 600)
        lane, s, d = g.match(pts, heading, CFG.lane_max_offset, CFG.lane_max_heading_error, CFG.lane_heading_weight)
        want = g.index.lookup(pts, heading, max_offset=CFG.lane_max_offset, max_heading_error=CFG.lane_max_heading_error,
                              heading_weight=CFG.lane_heading_weight, projections_only=True)
        np.testing.assert_array_equal(lane, want.lane)
        np.testing.assert_allclose(s, want.s, atol=1e-12)
        np.testing.assert_allclose(d, want.d, atol=1e-12)
        assert (lane >= 0).sum() > 100
