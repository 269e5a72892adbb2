"""The rear-end waiver is decided at first contact, also when the contact began before t0: a
follower that ran into the ego and stays inside its box keeps its waiver while the overlap lasts."""

import numpy as np
import pytest
from handplans import make_plan, stack

from sparq.config import load_conf
from sparq.planning import reference
from sparq.planning.labeller import Labeller, LabellerConfig
from sparq.planning.reward import CRITICAL
from sparq.planning.rules import COLLISION, RuleConfig, overlaps_waived
from sparq.scene.model import VEHICLE, X
from sparq.scenes.handmade import make_scene, straight_road

LCFG = LabellerConfig.from_conf(load_conf("planner/rules"), load_conf("planner/predictor"))
STRICT = LabellerConfig.from_conf(load_conf("planner/rules", **{"collision.ignore_rear_end": False}),
                                  load_conf("planner/predictor"))


def _stopped_ego_with(agent):
    return make_scene(straight_road(2), (0.0, 0.0, 0.0, 0.0), agents=[(agent, VEHICLE)])


def _plans():
    # stay stopped, pull away gently, pull away hard
    return stack(make_plan(speed=0.0), make_plan(speed=0.0, accel=1.0), make_plan(speed=0.0, accel=3.0))


def test_follower_inside_the_ego_keeps_its_waiver():
    # a stopped follower 1.1 m inside the stopped ego's box over the whole history
    sc = _stopped_ego_with((-3.5, 0.0, 0.0, 0.0))
    assert overlaps_waived(sc.ego, sc.agents, sc.agents_valid, LCFG.rules).tolist() == [True]
    lab = Labeller(sc, _plans(), LCFG).labels()
    assert (lab.robustness[:3, COLLISION] > 0).all()  # no plan is a collision: the overlap is waived
    assert (lab.cls[:3] != CRITICAL).all()
    # without the rear-end rule every plan collides
    strict = Labeller(sc, _plans(), STRICT).labels()
    assert (strict.robustness[:3, COLLISION] < 0).all()


def test_overlap_that_began_in_the_history_is_judged_at_its_first_contact():
    # a follower at 6 m/s that touched the stopped ego 0.2 s before t0 (centre behind its rear edge)
    sc = _stopped_ego_with((-4.0, 0.0, 0.0, 6.0))
    d0 = sc.agents[0, :, X]
    assert d0[-1] > -4.6 and d0[0] < -4.6  # free early in the history, overlapping at t0
    assert overlaps_waived(sc.ego, sc.agents, sc.agents_valid, LCFG.rules).tolist() == [True]
    lab = Labeller(sc, _plans(), LCFG).labels()
    # the follower drives on through the ego at 6 m/s: the waiver lasts while the overlap does;
    # the plan that stays stopped overlaps it throughout (waived), the hard pull-away escapes
    assert lab.robustness[0, COLLISION] > 0


def test_car_beside_the_ego_is_no_rear_end():
    # a car overlapping the ego's side (1.6 m beside its axis) over the whole history
    sc = _stopped_ego_with((-1.0, 1.6, 0.0, 0.0))
    assert overlaps_waived(sc.ego, sc.agents, sc.agents_valid, LCFG.rules).tolist() == [False]
    lab = Labeller(sc, _plans(), LCFG).labels()
    assert (lab.robustness[:3, COLLISION] < 0).all() and (lab.cls[:3] == CRITICAL).all()


@pytest.mark.parametrize("agent", [(-3.5, 0.0, 0.0, 0.0), (-4.0, 0.0, 0.0, 6.0), (-3.0, 0.3, 0.1, 2.0),
                                   (-1.0, 1.6, 0.0, 0.0), (-20.0, 0.0, 0.0, 10.0)])
def test_fast_matches_reference(agent):
    sc = _stopped_ego_with(agent)
    plans = _plans()
    lab = Labeller(sc, plans, LCFG)
    assert overlaps_waived(sc.ego, sc.agents, sc.agents_valid, LCFG.rules).tolist() == \
        reference.waived_overlaps(sc, LCFG.rules).tolist()
    ref = reference.label_plans(sc, plans, lab.futures, LCFG.rules, LCFG.reward)
    np.testing.assert_allclose(lab.labels().robustness[:3, COLLISION], ref.robustness[:, COLLISION], atol=1e-6)


def test_waiver_follows_the_rules_switch():
    sc = _stopped_ego_with((-3.5, 0.0, 0.0, 0.0))
    assert overlaps_waived(sc.ego, sc.agents, sc.agents_valid, STRICT.rules).tolist() == [False]
    assert isinstance(LCFG.rules, RuleConfig)
