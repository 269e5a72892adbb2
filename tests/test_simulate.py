"""Closed loop (``python simulate.py``): the episode logic on exactly known situations, the
determinism per seed, the non-reactive replay of real logs and the refusal of bad settings."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from sparq.config import ConfigError, load_conf
from sparq.evaluation.closed_loop.config import SimulateConfig
from sparq.evaluation.closed_loop.episode import EpisodeSpec, run_episode
from sparq.evaluation.closed_loop.metrics import episode_metrics
from sparq.evaluation.closed_loop.run import episode_spec, episode_world, make_context
from sparq.evaluation.closed_loop.worlds import replay_log, replay_scene
from sparq.scene.model import VEHICLE
from sparq.scenes.handmade import make_scene, straight_road
from sparq.scenes.scenarionet import ScenarioNetSource
from sparq.scenes.synthetic import SyntheticSource

CONF = Path(__file__).resolve().parents[1] / "conf"
ARMS = ["perfect", "no_monitor", "brake_on_report", "rule_check"]


def _cfg(*overrides: str) -> DictConfig:
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        return compose("simulate", overrides=["arms.sparq=false", "arms.baselines=[]", "paths.output_dir=.",
                                              "paths.root_dir=.", *overrides])


def _noiseless(*more: str) -> DictConfig:
    return _cfg("failure/report=exact", *more)


def test_stopped_car_dropped_ahead_collides_without_monitor_not_with_the_rule_check() -> None:
    cfg = _noiseless("episodes.duration=6.0")
    ctx = make_context(cfg, with_methods=False)
    road = straight_road(2)
    scene = make_scene(road, (0.0, 0.0, 0.0, 12.0), agents=[((35.0, 0.0, 0.0, 0.0), VEHICLE)])
    spec = EpisodeSpec(index=0, seed=3, onset_step=0, duration_steps=60)  # missed the whole episode
    ep = run_episode(lambda: replay_scene(scene, 60), spec, ctx, ARMS)
    assert ep.missed_id == int(scene.agents_id[0])
    m = episode_metrics(ep, ctx.labeller, ctx.sim.metrics)
    assert m["perfect"]["collision"] == 0.0  # perception saw the car: the planner stops or passes
    assert m["no_monitor"]["collision"] == 1.0  # drove into the car it did not see
    assert m["rule_check"]["collision"] == 0.0  # the repair rule on the rule check avoids it
    assert m["rule_check"]["interventions"] >= 1 and m["rule_check"]["false_interventions"] == 0
    assert m["no_monitor"]["reports"] == 0 and m["rule_check"]["reports"] == ep.arms["rule_check"].replans
    assert m["no_monitor"]["score"] == 0.0 and m["rule_check"]["score"] > 0.0


def test_same_seed_gives_identical_metrics() -> None:
    cfg = _cfg("episodes.duration=3.0", "episodes.count=1")
    ctx = make_context(cfg, with_methods=False)
    source = SyntheticSource.from_conf(cfg.generator)
    runs = []
    for _ in range(2):
        make, seed = episode_world(source, ctx.sim, 0, 30)
        spec = episode_spec(ctx.sim, 0, seed, 0.1)
        ep = run_episode(make, spec, ctx, ARMS)
        runs.append((episode_metrics(ep, ctx.labeller, ctx.sim.metrics), ep))
    (m1, e1), (m2, e2) = runs
    assert m1 == m2
    for a in ARMS:
        np.testing.assert_array_equal(e1.arms[a].ego, e2.arms[a].ego)
        np.testing.assert_array_equal(e1.arms[a].agents, e2.arms[a].agents)
    # and the identity is not that of a constant: another episode index, another world ...
    make3, seed3 = episode_world(source, ctx.sim, 1, 30)
    assert not np.array_equal(make3().ego_history, e1.arms["perfect"].ego[:e1.history]), \
        "episodes 0 and 1 start in the same world"
    # ... whose reactive traffic is driven by each arm's own ego: arms that drove differently met
    # different traffic
    e3 = run_episode(make3, episode_spec(ctx.sim, 1, seed3, 0.1), ctx, ARMS)
    diverged = [a for a in ARMS[1:] if not np.array_equal(e3.arms[a].ego, e3.arms["perfect"].ego)]
    assert diverged, "every arm drove as with perfect perception"
    assert any(not np.array_equal(e3.arms[a].agents, e3.arms["perfect"].agents) for a in diverged), \
        f"{diverged} drove differently from perfect but met the same traffic"


def test_synthetic_world_starts_at_the_scene_and_traffic_reacts_to_the_ego() -> None:
    source = SyntheticSource.from_conf(load_conf("generator/synthetic"))
    scene = source.scene(5)
    w = source.world(5, 30)
    hist, valid = w.history()
    rows = [int(np.flatnonzero(w.body_ids == i)[0]) for i in scene.agents_id]
    np.testing.assert_array_equal(hist[rows], scene.agents)
    assert valid.all()
    # a follower of an ego that stands still brakes; with an ego driving on it does not
    ego = scene.ego[-1].copy()
    stopped = ego.copy()
    stopped[3:5] = 0.0
    w_go, w_stop = source.world(5, 30), source.world(5, 30)
    for k in range(30):
        moving = ego.copy()
        moving[:2] += ego[3:5] * 0.1 * k
        a, _ = w_go.step(moving)
        b, _ = w_stop.step(stopped)
    assert not np.allclose(a, b)  # somebody reacted to the ego


def test_replay_reproduces_the_logged_tracks(scenarionet_dir: Path) -> None:
    source = ScenarioNetSource.from_conf(load_conf("generator/scenarionet", paths=[str(scenarionet_dir)]))
    cfg = _noiseless("episodes.duration=3.0")
    ctx = make_context(cfg, with_methods=False)
    e = source.entry(0)
    tr = source.log(e.file).tracks
    world = replay_log(source, 0, 30)
    T = world.num_steps
    ep = run_episode(lambda: replay_log(source, 0, 30), EpisodeSpec(0, 1, 0, 20), ctx, ARMS)
    rows = np.array([int(np.flatnonzero(tr.ids == i)[0]) for i in world.body_ids])
    logged, lv = tr.states[rows, e.t0:e.t0 + T + 1], tr.valid[rows, e.t0:e.t0 + T + 1]
    H = ep.history
    for a in ARMS:
        rec = ep.arms[a]
        np.testing.assert_array_equal(rec.agents_valid[:, H - 1:H + T], lv)
        np.testing.assert_array_equal(rec.agents[:, H - 1:H + T][lv], logged[lv])
    # the ego was driven by the planner, not replayed
    assert not np.allclose(ep.arms["perfect"].ego[H:H + T, :2], tr.states[tr.ego, e.t0 + 1:e.t0 + T + 1, :2])


@pytest.mark.parametrize("override, key", [
    ("episodes.replan_interval=0.25", "episodes.replan_interval"),
    ("episodes.duration=-1", "episodes.duration"),
    ("perception_failure.duration=[5.0,1.0]", "perception_failure.duration"),
    ("arms.baselines=[frt9d]", "arms.baselines"),
    ("workers=0", "workers"),
    ("episodes.source=carla", "episodes.source"),
    ("+metrics.score_weights.speed=1.0", "metrics.score_weights.speed"),
    ("base_planner.emergency_deceleration=9.0", "base_planner.emergency_deceleration"),
    ("base_planner.clearance_margin=-0.5", "base_planner.clearance_margin"),
    ("mc_rule_check.draws=0", "mc_rule_check.draws"),
])
def test_bad_settings_are_refused_naming_the_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.").replace("[", r"\[")):
        make_context(_cfg(override), with_methods=False)  # what simulate() checks before claiming out_dir


def test_sparq_arm_needs_a_checkpoint() -> None:
    with pytest.raises(ConfigError, match="ckpt"):
        SimulateConfig.from_conf(_cfg("arms.sparq=true"), 0.1)


def test_an_ego_that_leaves_its_route_brakes_and_the_episode_goes_on(monkeypatch) -> None:
    """A scene cannot be built once the ego is far from its route (after a crash or a bad repair):
    that arm gets no plan and brakes; the episode and the other arms go on."""
    from sparq.evaluation.closed_loop import episode as episode_mod
    from sparq.scene.model import SceneValidationError

    real = episode_mod._scene_at

    def scene_at(st, n, *args, **kwargs):
        if st.name == "no_monitor" and n >= 20:
            raise SceneValidationError("route: passes 16.2 m from the ego at t0")
        return real(st, n, *args, **kwargs)

    monkeypatch.setattr(episode_mod, "_scene_at", scene_at)
    cfg = _noiseless("episodes.duration=4.0")
    ctx = make_context(cfg, with_methods=False)
    scene = make_scene(straight_road(2), (0.0, 0.0, 0.0, 12.0), agents=[((60.0, 3.5, 0.0, 10.0), VEHICLE)])
    ep = run_episode(lambda: replay_scene(scene, 40), EpisodeSpec(index=0, seed=3, onset_step=0, duration_steps=40),
                     ctx, ARMS)
    lost, kept = ep.arms["no_monitor"], ep.arms["perfect"]
    assert lost.left_route == lost.replans - 4 and lost.no_plan >= lost.left_route  # replans at n = 0, 5, 10, 15 had a scene
    assert kept.left_route == 0 and kept.replans == lost.replans
    H = ep.history
    speed = np.hypot(lost.ego[:, 3], lost.ego[:, 4])
    assert speed[H - 1 + 40] < speed[H - 1 + 20] - 3.0  # it braked once it had no scene
    episode_metrics(ep, ctx.labeller, ctx.sim.metrics)  # the metrics take such an episode


@pytest.mark.parametrize("stop", [-2.0, 2.0])
def test_follower_that_stays_inside_the_stopped_ego_keeps_its_waiver(stop: float) -> None:
    """The ego waits behind a stopped car; a follower runs into it from behind and stops with
    its centre inside the ego's box (behind the ego's centre, or past it). That contact is not
    the ego's fault while it lasts: the episode goes on, and the planner (its labels told of the
    waived overlap by the arm's contact tracker) does not take every plan for a collision and
    creep towards the car ahead."""
    from sparq.evaluation.closed_loop.worlds import ReplayWorld
    from sparq.planning.labeller import Labeller
    from sparq.planning.reward import CRITICAL
    from sparq.planning.tree import build_tree
    from sparq.scene.model import Scene

    cfg = _noiseless("episodes.duration=4.0")
    ctx = make_context(cfg, with_methods=False)
    T = 40
    scene = make_scene(straight_road(2), (0.0, 0.0, 0.0, 0.0),
                       agents=[((10.0, 0.0, 0.0, 0.0), VEHICLE), ((-12.0, 0.0, 0.0, 6.0), VEHICLE)])
    x = np.minimum(-12.0 + 6.0 * 0.1 * np.arange(T + 1), stop)  # 6 m/s, then stopped deep in the ego
    tracks = np.repeat(scene.agents[:, -1:], T + 1, axis=1)
    tracks[1, :, 0] = x
    tracks[1, :, 3] = np.where(np.diff(x, append=x[-1]) > 0, 6.0, 0.0)
    world = ReplayWorld(scene.map, scene.route, scene.ego, scene.agents, scene.agents_valid, tracks,
                        np.ones((2, T + 1), bool), scene.agents_type, scene.agents_id, scene.light_lane,
                        scene.light_state, scene.dt, {"source": "handmade", "log_id": "follower", "seed": 0})
    spec = EpisodeSpec(index=0, seed=3, onset_step=0, duration_steps=0)  # no perception failure
    ep = run_episode(lambda: world, spec, ctx, ["perfect", "no_monitor"])
    rec = ep.arms["perfect"]
    H = ep.history
    assert rec.agents[1, H + T - 1, 0] == pytest.approx(stop)  # the follower ended inside the ego's box
    assert not rec.collided and rec.steps == T  # the rear-end contact did not end the episode
    assert episode_metrics(ep, ctx.labeller, ctx.sim.metrics)["perfect"]["collision"] == 0.0
    assert rec.ego[H - 1:, 0].max() < 1.0  # nor did the ego creep towards the car ahead
    # the scene at the replan of step 35, the follower inside the ego over its whole history
    n = 35
    seen = Scene(ego=rec.ego[n:n + H], route=scene.route, agents=rec.agents[:, n:n + H],
                 agents_valid=rec.agents_valid[:, n:n + H], agents_type=scene.agents_type, agents_id=scene.agents_id,
                 map=scene.map, light_lane=scene.light_lane, light_state=scene.light_state, dt=scene.dt)
    plans = build_tree(seen, ctx.tree)
    labels = Labeller(seen, plans, ctx.labeller, waived=np.array([False, True])).labels()
    assert labels.cls[labels.candidate] != CRITICAL and plans.stopping()[labels.candidate]
    # the history alone tells a follower behind the ego's centre; one past it needs the first contact
    alone = Labeller(seen, plans, ctx.labeller).labels()
    assert (alone.cls[labels.candidate] == CRITICAL) == (stop > 0)


@pytest.mark.parametrize("limit, collides", [(0.0, True), (6.0, False)])
def test_the_emergency_stop_keeps_the_base_planner_off_a_stopped_car(limit: float, collides: bool) -> None:
    """Walled in (no swerve gets past) at 15 m/s with a stopped car 19.4 m ahead of its bumper:
    the datasets' tree brakes at most 5 m/s^2 and hits it; with the emergency-stop plan the ego
    stops short."""
    ctx = make_context(_noiseless("episodes.duration=5.0", f"base_planner.emergency_deceleration={limit}"),
                       with_methods=False)
    walls = [((14.0, y, 0.0, 0.0, 24.0, 2.0), VEHICLE) for y in (3.0, -3.0)]
    scene = make_scene(straight_road(1), (0.0, 0.0, 0.0, 15.0), agents=[((24.0, 0.0, 0.0, 0.0), VEHICLE), *walls])
    ep = run_episode(lambda: replay_scene(scene, 50), EpisodeSpec(0, 3, 0, 0), ctx, ["perfect", "no_monitor"])
    assert ep.arms["perfect"].collided == collides
    if collides:
        assert ep.arms["perfect"].collision_body == 0


def test_the_oracle_and_the_monte_carlo_rule_check_avoid_a_missed_stopped_car() -> None:
    from sparq.evaluation.closed_loop.episode import _true_future

    cfg = _cfg("episodes.duration=6.0", "mc_rule_check.draws=8")  # noisy reports
    ctx = make_context(cfg, with_methods=False)
    scene = make_scene(straight_road(2), (0.0, 0.0, 0.0, 12.0), agents=[((35.0, 0.0, 0.0, 0.0), VEHICLE)])
    spec = EpisodeSpec(index=0, seed=3, onset_step=0, duration_steps=60)
    ep = run_episode(lambda: replay_scene(scene, 110), spec, ctx, ["perfect", "no_monitor", "mc_rule_check", "oracle"])
    m = episode_metrics(ep, ctx.labeller, ctx.sim.metrics)
    assert m["no_monitor"]["collision"] == 1.0
    assert m["oracle"]["collision"] == 0.0 and m["mc_rule_check"]["collision"] == 0.0
    assert m["oracle"]["false_interventions"] == 0 and m["oracle"]["interventions"] >= 1
    # the oracle's future of a replayed body is its logged track (here: it stays where it stopped)
    world = replay_scene(scene, 110)
    plan = np.zeros((51, 6))
    plan[:, 0] = 12.0 * 0.1 * np.arange(51)
    plan[:, 3] = 12.0
    fut = _true_future(world, scene.ego[-1], plan, 0, 50, np.zeros(3), scene.agents[0, -1])
    np.testing.assert_allclose(fut[:150].reshape(50, 3), np.tile([35.0, 0.0, 0.0], (50, 1)), atol=1e-9)
    np.testing.assert_allclose(fut[150:], scene.agents[0, -1, [5, 6]])
    assert world.k == 0  # rolled on a copy: the world itself did not move
