"""The scene, labeller and feature APIs refuse nonsense, naming the field (no silent acceptance,
no obscure numpy error)."""

from __future__ import annotations

import numpy as np
import pytest
from handplans import make_plan, stack

from sparq.config import load_conf
from sparq.models.features import FeatureConfig, build_features
from sparq.planning.labeller import Labeller, default_config
from sparq.planning.plans import Plans
from sparq.scene.model import VEHICLE, SceneValidationError
from sparq.scenes.handmade import make_scene, straight_road


def scene(**kw):
    return make_scene(straight_road(2, breaks=(60.0,)), (0.0, 0.0, 0.0, 10.0),
                      agents=[((30.0, 0.0, 0.0, 0.0), VEHICLE)], **kw)


def test_route_must_be_a_connected_chain_near_the_ego():
    sc = scene()
    m = sc.map
    far = [i for i in range(m.num_lanes) if int(i) not in m.successors(int(sc.route[0]))
           and i not in (m.lane_left[sc.route[0]], m.lane_right[sc.route[0]]) and i != sc.route[0]]
    with pytest.raises(SceneValidationError, match=r"route: lane .* not a connected lane chain"):
        sc.replace(route=np.array([sc.route[0], far[-1], far[-1]]))
    ego = sc.ego.copy()
    ego[:, 0] += 5000.0  # 5 km off the map
    with pytest.raises(SceneValidationError, match="route: passes .* from the ego"):
        sc.replace(ego=ego)


def test_a_map_without_lanes_is_refused_naming_it():
    from sparq.scene.model import MapData

    empty = MapData.from_lists(lanes=[], lane_width=[], lane_speed_limit=[])
    with pytest.raises(SceneValidationError, match="map"):
        scene().replace(map=empty, route=np.zeros(0, np.int64), light_lane=np.zeros(0, np.int64),
                        light_state=np.zeros((0, 51), np.int8))


def test_labeller_checks_dt_and_light_horizon():
    plans = stack(make_plan(), make_plan(accel=-3.0))
    with pytest.raises(ValueError, match="scene.dt = 0.2 s but predictor.dt = 0.1"):
        Labeller(scene().replace(dt=0.2), plans)
    short = scene(red_lanes=[0], horizon=20)
    with pytest.raises(ValueError, match="scene.light_state: 21 steps, the plans need 51"):
        Labeller(short, plans)


@pytest.mark.parametrize("state,typ,match", [
    ([40.0, 0.0, 0.0, np.nan, 0.0, 4.6, 1.9], 0, "with_agent.state: non-finite"),
    ([40.0, 0.0, 0.0, 5.0, 0.0, 4.6, 1.9], 9, "with_agent.agent_type"),
    ([40.0, 0.0, 0.0, 5.0, 0.0, 0.0, 1.9], 0, "with_agent.state: length and width"),
    ([40.0, 0.0, 0.0, 500.0, 0.0, 4.6, 1.9], 0, "with_agent.state: speed 500.0"),
])
def test_with_agent_refuses_unphysical_agents(state, typ, match):
    lab = Labeller(scene(), stack(make_plan(), make_plan(accel=-3.0)))
    with pytest.raises(SceneValidationError, match=match):
        lab.with_agent(np.array(state), typ)
    lab.with_agent(np.array([40.0, 0.0, 0.0, 5.0, 0.0, 4.6, 1.9]), 0)  # a real one still works


@pytest.mark.parametrize("col,value,match", [(3, 1e6, "speed beyond"), (0, 1e7, "position beyond")])
def test_plans_beyond_physical_bounds_are_refused(col, value, match):
    traj = stack(make_plan(), make_plan()).copy()
    traj[1, 10, col] = value
    with pytest.raises(ValueError, match=rf"plans.traj: {match} .* plan\(s\) \[1\]"):
        Plans(traj=traj, mask=np.ones(2, bool))


@pytest.mark.parametrize("index,value,match", [(6, 7.0, "report.type"), (0, np.nan, "report: non-finite"),
                                               (7, 0.5, "report.valid"), (4, 0.0, "report.length/width")])
def test_build_features_validates_the_failure_vector(index, value, match):
    cfg = FeatureConfig.from_conf(load_conf("model/features/default"))
    f = np.array([20.0, 0.0, 0.0, 5.0, 4.6, 1.9, 0.0, 1.0])
    plans = Plans(traj=stack(make_plan(), make_plan(accel=-3.0)), mask=np.ones(2, bool))
    build_features(scene(), f, plans, cfg)
    f[index] = value
    with pytest.raises(ValueError, match=match):
        build_features(scene(), f, plans, cfg)


def test_tree_refuses_a_scene_dt_other_than_its_own():
    from sparq.planning.tree import TreeConfig, build_tree

    with pytest.raises(ValueError, match="scene.dt = 0.2 s but planner.tree.dt"):
        build_tree(scene().replace(dt=0.2), TreeConfig.from_conf(load_conf("planner/tree")))
