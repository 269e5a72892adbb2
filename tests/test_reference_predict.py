"""The plain reference predictor (``sparq.planning.reference_predict``): on closed-form cases by
itself, then against the fast predictor on hand-made maps, on every synthetic map family and on
the real sample logs, every agent and every step.

Tolerance: 1e-6 m in position and 1e-6 rad in heading, floating-point noise only. Both follow the
same definitions; they differ in how they get there (brute force over every lane segment and
per-lane arc-length loops here; a KD-tree over the vertices, the map's global cumulative arc
length and vectorised chain interpolation there), which moves values in the 1e-10 m range on
real maps a few kilometres across (measured: 1.9e-10 m, 1.3e-11 rad on 40 synthetic scenes and
29 real-log scenes). Speeds (step displacement / dt) follow from the positions: 2 x 1e-6 / dt.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_predict import _random_scene, arc, curved_map, fork_map

from sparq.config import load_conf
from sparq.planning.predict import PredictorConfig, predict_agents, scene_states_at_t0
from sparq.planning.reference_predict import reference_predict
from sparq.scene.model import CYCLIST, PEDESTRIAN, STATIC, VEHICLE, X, Y, MapData, Scene
from sparq.scenes.handmade import make_scene, straight_road

CFG = PredictorConfig.from_conf(load_conf("planner/predictor"))
T = np.arange(1, CFG.horizon_steps + 1) * CFG.dt
POS_TOL = 1e-6  # m
HEADING_TOL = 1e-6  # rad
SPEED_TOL = 2 * POS_TOL / CFG.dt  # m/s


def speeds(scene: Scene, pred: np.ndarray) -> np.ndarray:
    """``[A, T]`` speed over each step: displacement from the previous step (t0 first) / dt."""
    start = scene_states_at_t0(scene)[:, [X, Y]]
    xy = np.concatenate([start[:, None, :], pred[..., :2]], axis=1)
    return np.hypot(*np.diff(xy, axis=1).transpose(2, 0, 1)) / CFG.dt


def differences(scene: Scene) -> tuple[float, float, float]:
    """Largest position (m), heading (rad) and speed (m/s) difference, fast vs reference, over
    every agent and step of ``scene``."""
    fast, ref = predict_agents(scene, CFG), reference_predict(scene, CFG)
    assert fast.shape == ref.shape == (scene.num_agents, CFG.horizon_steps, 3)
    assert np.isfinite(ref).all()
    if scene.num_agents == 0:
        return 0.0, 0.0, 0.0
    pos = np.hypot(*(fast[..., :2] - ref[..., :2]).transpose(2, 0, 1)).max()
    head = np.abs((fast[..., 2] - ref[..., 2] + np.pi) % (2 * np.pi) - np.pi).max()
    speed = np.abs(speeds(scene, fast) - speeds(scene, ref)).max()
    return float(pos), float(head), float(speed)


def assert_agree(scenes: list[Scene]) -> int:
    """Fast and reference agree on every agent and step of ``scenes``; the number of agents."""
    agents = 0
    for sc in scenes:
        pos, head, speed = differences(sc)
        where = f"{sc.source} {sc.log_id} seed {sc.seed} t {sc.time_index}"
        assert pos <= POS_TOL, f"{where}: position differs by {pos:.3g} m"
        assert head <= HEADING_TOL, f"{where}: heading differs by {head:.3g} rad"
        assert speed <= SPEED_TOL, f"{where}: speed differs by {speed:.3g} m/s"
        agents += sc.num_agents
    return agents


# ---- the reference by itself, on closed-form cases ----------------------------------------
def test_reference_lane_keeps_on_a_straight_lane_and_moves_the_rest_plainly():
    scene = make_scene(straight_road(2), (0.0, 0.0, 0.0, 10.0), agents=[
        ((20.0, 3.5 + 0.8, 0.0, 12.0), VEHICLE),    # 0.8 m left of lane 1: decays to it
        ((15.0, -4.0, np.pi / 2, 1.4, 0.5, 0.5), PEDESTRIAN),
        ((30.0, 3.5, 0.1, 5.0, 1.8, 0.7), CYCLIST),
        ((25.0, 0.5, 0.3, 2.0), STATIC),
        ((40.0, -1.2, 0.0, 0.3), VEHICLE)])          # slower than lane_keep_min_speed: constant velocity
    ref = reference_predict(scene, CFG)
    np.testing.assert_allclose(ref[0, :, 0], 20.0 + 12.0 * T, atol=1e-9)
    np.testing.assert_allclose(ref[0, :, 1], 3.5 + 0.8 * np.exp(-T / CFG.offset_time_constant), atol=1e-9)
    np.testing.assert_allclose(ref[0, :, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(ref[1], np.stack([np.full(50, 15.0), -4.0 + 1.4 * T, np.full(50, np.pi / 2)], 1),
                               atol=1e-9)
    np.testing.assert_allclose(ref[2, :, :2], np.stack([30.0 + 5.0 * np.cos(0.1) * T, 3.5 + 5.0 * np.sin(0.1) * T],
                                                        1), atol=1e-9)
    np.testing.assert_array_equal(ref[3], np.tile([25.0, 0.5, 0.3], (50, 1)))
    np.testing.assert_allclose(ref[4, :, 0], 40.0 + 0.3 * T, atol=1e-9)


def test_reference_follows_a_curve_at_the_agents_speed():
    R, v = 60.0, 10.0
    theta0 = -np.pi / 2 + 10.0 / R  # on the curve's centerline, 10 m into it
    state = (R * np.cos(theta0), R + R * np.sin(theta0), theta0 + np.pi / 2, v)
    ref = reference_predict(make_scene(curved_map(R), (-30.0, 0.0, 0.0, 5.0), agents=[(state, VEHICLE)]), CFG)[0]
    theta = np.arctan2(ref[:, 1] - R, ref[:, 0])
    # chords of 0.5 m on a 60 m circle: arc length and radius within the chord sag (0.5 mm)
    np.testing.assert_allclose(theta, theta0 + v * T / R, atol=1e-5)
    np.testing.assert_allclose(np.hypot(ref[:, 0], ref[:, 1] - R), R, atol=1e-3)
    np.testing.assert_allclose((ref[:, 2] - theta - np.pi / 2 + np.pi) % (2 * np.pi) - np.pi, 0.0, atol=1e-2)


def test_reference_takes_the_straightest_successor_and_runs_straight_past_the_map():
    ref = reference_predict(make_scene(fork_map(), (-35.0, 0.0, 0.0, 5.0),
                                       agents=[((-10.0, 0.0, 0.0, 15.0), VEHICLE)]), CFG)[0]
    np.testing.assert_allclose(ref[:, 0], -10.0 + 15.0 * T, atol=1e-9)
    np.testing.assert_allclose(ref[:, 1:], 0.0, atol=1e-9)


def dead_end_scene() -> Scene:
    """A single lane along +x from 0 to 100 m (1 m spacing), no successor; one vehicle 0.6 m past
    its end and one 0.6 m before its start, both on its line and heading along it."""
    lane = np.stack([np.linspace(0.0, 100.0, 101), np.zeros(101)], axis=1)
    m = MapData.from_lists(lanes=[lane], lane_width=np.full(1, 3.5), lane_speed_limit=np.full(1, 15.0))
    return make_scene(m, (50.0, 0.0, 0.0, 5.0), agents=[((100.6, 0.0, 0.0, 8.0), VEHICLE),
                                                        ((-0.6, 0.0, 0.0, 8.0), VEHICLE)])


@pytest.mark.parametrize("predict", [predict_agents, reference_predict], ids=["fast", "reference"])
def test_a_vehicle_beyond_a_lane_end_has_no_match_and_moves_at_constant_velocity(predict):
    # Its projection on the lane is the end vertex, outside the lane: no lane match (SPEC 4).
    # The fast path once matched the foot clamped to the vertex next to the end, 1.6 m away,
    # and took that distance along the lane for a lateral offset: a 1.6 m sideways jump.
    pred = predict(dead_end_scene(), CFG)
    np.testing.assert_allclose(pred[0, :, 0], 100.6 + 8.0 * T, atol=1e-9)
    np.testing.assert_allclose(pred[1, :, 0], -0.6 + 8.0 * T, atol=1e-9)
    np.testing.assert_allclose(pred[:, :, 1], 0.0, atol=1e-9)


@pytest.mark.parametrize("predict", [predict_agents, reference_predict], ids=["fast", "reference"])
def test_a_vehicle_is_matched_at_its_projection_not_at_a_clamped_vertex(predict):
    # A right-angle-ish corner: lane along +x to (10, 0), then turning left by 0.5 rad. The agent
    # at (9.4, -1.0) heads along the second segment: its projection is the foot (9.4, 0) on the
    # first segment (offset 1.0 m right, heading difference 0.5 rad: cost 3.5). The second
    # segment's foot is clamped to the corner (10, 0) (1.17 m away; cost 1.17), which is not the
    # agent's projection: matching it would put the agent 0.6 m ahead of where it is.
    turn = 0.5
    lead = np.stack([np.linspace(0.0, 10.0, 11), np.zeros(11)], axis=1)
    tail = lead[-1] + np.arange(1, 21)[:, None] * np.array([np.cos(turn), np.sin(turn)])
    m = MapData.from_lists(lanes=[np.concatenate([lead, tail])], lane_width=np.full(1, 3.5),
                           lane_speed_limit=np.full(1, 15.0))
    scene = make_scene(m, (2.0, 0.0, 0.0, 5.0), agents=[((9.4, -1.0, turn, 5.0), VEHICLE)])
    pred = predict(scene, CFG)[0]
    # 0.1 s later: 0.5 m further along the lane, at (9.9, 0) on the first segment, 1.0 m x
    # exp(-0.1) to the right of it; the heading there is the tangent interpolated 90 % of the
    # way from the vertex tangent at (9, 0) (along +x) to the one at the corner (turn / 2).
    tangent = np.array([1.0, 0.0]) + 0.9 * (np.array([np.cos(turn / 2), np.sin(turn / 2)]) - [1.0, 0.0])
    h = np.arctan2(tangent[1], tangent[0])
    d = -np.exp(-0.1)
    np.testing.assert_allclose(pred[0], [9.9 - d * np.sin(h), d * np.cos(h), h], atol=1e-9)


# ---- fast vs reference ------------------------------------------------------------------------
def crossing_map() -> MapData:
    """Lane 0 along +x and lane 1 crossing it at 0.4 rad (test_predict's matching case)."""
    a = np.stack([np.linspace(-50, 100, 151), np.zeros(151)], axis=1)
    u = np.linspace(-40, 60, 101)
    b = np.stack([20.0 + u * np.cos(0.4), 0.5 + 1.5 / np.cos(0.4) + u * np.sin(0.4)], axis=1)
    return MapData.from_lists(lanes=[a, b], lane_width=np.full(2, 3.5), lane_speed_limit=np.full(2, 15.0))


def scattered_agents(m: MapData, seed: int, n: int = 60) -> list:
    """Agents of every type, most near a lane vertex with a heading near the lane's, some anywhere."""
    rng = np.random.default_rng(seed)
    lo, hi = m.lane_xy.min(axis=0) - 10.0, m.lane_xy.max(axis=0) + 10.0
    out = []
    for _ in range(n):
        typ = int(rng.choice([VEHICLE, VEHICLE, VEHICLE, VEHICLE, PEDESTRIAN, CYCLIST, STATIC]))
        if rng.random() < 0.8:
            i = int(rng.integers(0, len(m.lane_xy) - 1))
            j = i + 1 if m.lane_index[i + 1] == m.lane_index[i] else i - 1
            p, q = m.lane_xy[min(i, j)], m.lane_xy[max(i, j)]
            h = np.arctan2(*(q - p)[::-1]) + rng.normal(0.0, 0.3)
            xy = p + rng.normal(0.0, 1.2, 2)
        else:
            xy, h = rng.uniform(lo, hi), rng.uniform(-np.pi, np.pi)
        out.append(((xy[0], xy[1], h, rng.uniform(0.0, 15.0)), typ))
    return out


def right_turn_map() -> MapData:
    lead = np.stack([np.linspace(-40, 0, 41), np.zeros(41)], axis=1)
    return MapData.from_lists(lanes=[lead, arc(15.0, np.pi / 2, -np.pi / 2, centre=(0.0, -15.0))], successors=[[1], []],
                              lane_width=np.full(2, 3.5), lane_speed_limit=np.full(2, 15.0))


@pytest.mark.parametrize("make_map", [lambda: straight_road(3), curved_map, fork_map, right_turn_map, crossing_map],
                         ids=["straight", "curved", "fork", "right_turn", "crossing"])
def test_fast_matches_reference_on_hand_made_maps(make_map):
    m = make_map()
    ego = (float(m.lane_xy[2, 0]), float(m.lane_xy[2, 1]), 0.0, 5.0)
    scenes = [make_scene(m, ego, route=[0], agents=scattered_agents(m, seed)) for seed in range(3)]
    scenes += [dead_end_scene(), _random_scene(0)]
    assert assert_agree(scenes) > 150


@pytest.fixture(scope="module")
def synthetic():
    from sparq.scenes.synthetic import SyntheticSource
    return SyntheticSource.from_conf(load_conf("generator/synthetic"))


@pytest.mark.parametrize("families", [{"straight"}, {"curved"}, {"intersection4", "intersection_t"}, {"merge"}])
def test_fast_matches_reference_on_synthetic_map_families(synthetic, families):
    scenes, seed = [], 0
    while len(scenes) < 6:
        sc = synthetic.scene(seed)
        if sc.log_id in families:
            scenes.append(sc.to_ego_frame())
        seed += 1
    assert assert_agree(scenes) > 60


def test_fast_matches_reference_on_the_real_logs(scenarionet_dir):
    from sparq.scenes.scenarionet import ScenarioNetSource
    src = ScenarioNetSource.from_conf(load_conf("generator/scenarionet", paths=[str(scenarionet_dir)]))
    scenes = [src.scene(i) for i in range(0, len(src), 2)]  # world frame: coordinates of kilometres
    assert {sc.source for sc in scenes} == {"scenarionet/nuscenes", "scenarionet/waymo"}
    assert assert_agree(scenes) > 4000


# ---- independence -------------------------------------------------------------------------------
FAST_GEOMETRY = {"sparq.planning.predict", "sparq.planning.lanegraph", "sparq.planning._tree_kernels",
                 "sparq.planning.tree", "sparq.planning.collision_kernel", "sparq.planning.map_rules_kernel",
                 "sparq.planning.labeller", "sparq.scene.geometry", "sparq.scene.kernels"}


@pytest.mark.parametrize("module", ["reference", "reference_predict"])
def test_the_reference_shares_only_the_scene_and_the_configs_with_the_fast_path(module):
    """The reference modules import from the project nothing but the scene model, settings
    classes and named constants (column indices, rule and class numbers): no function or
    structure of the fast path, so a fast-path mistake cannot cancel out in the comparison."""
    import ast
    from pathlib import Path

    import sparq.planning
    path = Path(sparq.planning.__file__).parent / f"{module}.py"
    shared = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            assert not any(a.name.startswith("sparq") for a in node.names), ast.unparse(node)
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("sparq"):
            assert node.module not in FAST_GEOMETRY, ast.unparse(node)
            for alias in node.names:
                name = alias.name
                assert name.isupper() or name.endswith("Config") or name in ("Scene", "MapData") or (
                    node.module == "sparq.planning.reference_predict"), f"{module}: {ast.unparse(node)}"
                shared.append(name)
    assert "Scene" in shared
