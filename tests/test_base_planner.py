"""The closed loop's base planner: an emergency-stop plan at the braking limit in the tree, and a
clearance margin in the choice of candidate (not in the labels)."""

from dataclasses import replace

import numpy as np
import pytest

from sparq.config import ConfigError, load_conf
from sparq.evaluation.closed_loop.episode import choose_with_margin
from sparq.planning.labeller import Labeller, LabellerConfig
from sparq.planning.plans import PACCEL, PSPEED, PX, PY
from sparq.planning.reward import CRITICAL, SAFE
from sparq.planning.rules import COLLISION
from sparq.planning.tree import KIND_EMERGENCY_STOP, TreeConfig, build_tree
from sparq.scene.model import VEHICLE
from sparq.scenes.handmade import make_scene, straight_road

TREE = TreeConfig.from_conf(load_conf("planner/tree", dt=0.1))
ESTOP = replace(TREE, emergency_deceleration=TREE.max_longitudinal_acceleration)
LCFG = LabellerConfig.from_conf(load_conf("planner/rules"), load_conf("planner/predictor"))


def _walled_stopped_car(x: float = 24.0):
    """The ego at 15 m/s in a one-lane road walled in by long parked trucks on both sides (no
    swerve gets past), a stopped car ahead whose rear is 19.4 m from the ego's front bumper."""
    walls = [((14.0, y, 0.0, 0.0, 24.0, 2.0), VEHICLE) for y in (3.0, -3.0)]
    return make_scene(straight_road(1), (0.0, 0.0, 0.0, 15.0), agents=[((x, 0.0, 0.0, 0.0), VEHICLE), *walls])


def test_the_emergency_stop_avoids_a_stopped_car_that_the_old_tree_hits():
    sc = _walled_stopped_car()
    old = build_tree(sc, TREE)
    lab_old = Labeller(sc, old, LCFG).labels()
    assert old.emergency_stop_plan == -1
    # the hardest braking of the datasets' tree (-5 m/s^2: 22.5 m) reaches the car
    assert (lab_old.robustness[old.mask, COLLISION] < 0).all() and lab_old.cls[lab_old.candidate] == CRITICAL
    new = build_tree(sc, ESTOP)
    lab = Labeller(sc, new, LCFG).labels()
    e = new.emergency_stop_plan
    assert e >= 0 and (new.kind[e] == KIND_EMERGENCY_STOP).all()
    # -6 m/s^2: 18.75 m, 0.65 m short of the car's rear
    assert lab.robustness[e, COLLISION] == pytest.approx(19.4 - 18.75, abs=0.01)
    assert lab.candidate == e and lab.cls[e] == SAFE
    # the other plans are the old tree's: the emergency stop takes a free row
    assert new.mask.sum() == old.mask.sum() + 1
    np.testing.assert_array_equal(new.traj[old.mask], old.traj[old.mask])


def test_the_emergency_stop_brakes_at_the_limit_along_the_comfortable_stop():
    sc = make_scene(straight_road(2), (0.0, 0.0, 0.0, 12.0))
    p = build_tree(sc, ESTOP)
    traj = p.traj[p.emergency_stop_plan]
    t = np.arange(traj.shape[0]) * 0.1
    a = ESTOP.emergency_deceleration
    stop = 12.0 / a
    tt = np.minimum(t, stop)
    np.testing.assert_allclose(traj[:, PX], 12.0 * tt - 0.5 * a * tt ** 2, atol=1e-9)
    np.testing.assert_allclose(traj[:, PY], p.traj[p.comfort_stop_plan, 0, PY], atol=1e-9)
    np.testing.assert_allclose(traj[:, PSPEED], np.maximum(12.0 - a * t, 0.0), atol=1e-9)
    assert (traj[t < stop, PACCEL] == -a).all() and (traj[t > stop, PACCEL] == 0).all()


def test_a_full_tree_gives_up_its_last_plan_for_the_emergency_stop():
    small = replace(ESTOP, max_children=4, max_plans=16)
    sc = make_scene(straight_road(2), (0.0, 0.0, 0.0, 12.0))
    full = build_tree(sc, replace(small, emergency_deceleration=0.0))
    assert full.mask.all()
    p = build_tree(sc, small)
    assert p.mask.all() and p.emergency_stop_plan == 15
    np.testing.assert_array_equal(p.traj[:15], full.traj[:15])


def test_an_emergency_deceleration_beyond_the_braking_limit_is_refused():
    with pytest.raises(ConfigError, match="emergency_deceleration"):
        TreeConfig.from_conf(load_conf("planner/tree", dt=0.1, emergency_deceleration=7.0))


def test_the_clearance_margin_prefers_the_plan_that_keeps_more_room():
    # plans alike but for their clearance and how well they keep to the route's centerline; one
    # leaves the road, one touches an agent
    rob = np.array([[0.2, 1.0, 10.0, 10.0, 5.0, 1.5, 0.2],
                    [0.8, 1.0, 10.0, 10.0, 5.0, 0.2, 0.2],
                    [2.0, -0.5, 10.0, 10.0, 5.0, 1.0, 0.2],
                    [-0.3, 1.0, 10.0, 10.0, 6.0, 1.0, 0.2]])
    mask = np.ones(4, bool)
    assert choose_with_margin(rob, mask, 0.0, LCFG) == 0  # the labels' best: closer to the centerline
    assert choose_with_margin(rob, mask, 0.5, LCFG) == 1  # 0.2 m is within the margin
    # never room for a lower rule (off-road), never a contact for a near miss
    only = np.array([True, False, True, True])
    assert choose_with_margin(rob, only, 0.5, LCFG) == 0
    assert choose_with_margin(rob, mask, 1.0, LCFG) == 0  # no plan alike keeps 1 m: the labels' best
