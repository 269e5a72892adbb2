"""Labels from what the agents really did (``labels.futures: actual``, SPEC 7.2): the synthetic
world rolled on from t0 with the ego on the true scene's candidate, or a log's tracks; the
planner's own view (perceived rewards, candidate) stays predicted."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate

from sparq.evaluation.samples import dataset_reward_config
from sparq.config import CONF_DIR, ConfigError, load_conf
from sparq.dataset.generate import actual_labeller, generate
from sparq.evaluation.samples import read_groups
from sparq.planning.labeller import Labeller, LabellerConfig
from sparq.planning.reward import CRITICAL, SAFE
from sparq.planning.tree import TreeConfig, build_tree
from sparq.scene.model import VEHICLE
from sparq.scenes.handmade import make_scene, straight_road


@pytest.fixture(scope="module")
def source():
    return instantiate(load_conf("generator/synthetic"))


def test_the_synthetic_world_steps_on_from_t0(source):
    """After one step every body of the world is one step on from the scene's t0 (it was one
    step behind, the IDM bodies starting from t0 - dt)."""
    for seed in (5, 7, 11):
        w = source.world(seed, 5)
        s0 = w.scene0
        rows = [list(w.body_ids).index(a) for a in s0.agents_id]
        st, _ = w.step(s0.ego[-1])
        expected = s0.agents[:, -1, :2] + s0.dt * s0.agents[:, -1, 3:5]
        assert np.abs(st[rows, :2] - expected).max() < 0.1, seed


def test_driving_the_world_in_one_pass_equals_stepping_it(source):
    """``SyntheticWorld.drive`` (poses of every step in one pass) is ``step`` called T times."""
    a_world, b_world = source.world(7, 30), source.world(7, 30)
    ego = np.repeat(a_world.scene0.ego[-1:], 30, axis=0)
    ego[:, 0] += np.arange(30) * 0.9  # the ego drives on: followers react to it
    stepped = np.stack([a_world.step(e)[0] for e in ego], axis=1)
    np.testing.assert_array_equal(b_world.drive(ego), stepped)


def test_a_rollout_starts_from_the_scene_of_its_seed(source):
    r = source.rollout(3, 50)
    a, b = source.scene(3).to_arrays(), r.scene.to_arrays()
    assert all(np.array_equal(a[k], b[k]) for k in a)
    states, valid = r.drive(np.repeat(r.scene.ego[-1:], 50, axis=0))
    assert states.shape == (r.scene.num_agents, 50, 7) and valid.all()


def test_a_real_log_rollout_gives_the_logged_tracks(scenarionet_dir):
    """Real logs: the agents' logged states after t0, one step on from the scene's t0, marked
    invalid past the end of the log."""
    from sparq.scenes.scenarionet import ScenarioNetSource

    files = sorted(p for p in Path(scenarionet_dir).rglob("*.pkl") if not p.name.startswith("dataset"))
    src = ScenarioNetSource.from_conf(load_conf("generator/scenarionet", paths=[str(p) for p in files]))
    r = src.rollout(0, 50)
    a, b = src.scene(0).to_arrays(), r.scene.to_arrays()
    assert all(np.array_equal(a[k], b[k]) for k in a)
    states, valid = r.drive(np.zeros((50, 7)))
    seen = valid[:, 0] & r.scene.agents_valid[:, -1]
    assert seen.any()
    step = np.hypot(*(states[seen, 0, :2] - r.scene.agents[seen, -1, :2]).T)
    speed = np.hypot(*r.scene.agents[seen, -1, 3:5].T)
    assert np.all(step <= speed * r.scene.dt + 0.5)  # one step on, not a jump
    last = src.rollout(len(src) - 1, 50)
    assert last.drive(np.zeros((50, 7)))[1].shape == (last.scene.num_agents, 50)


class FixedRollout:
    """Tracks given in advance (a log replay); ``until``: the last step each track is logged."""

    def __init__(self, scene, tracks: np.ndarray, until: int | None = None):
        self.scene, self.tracks, self.until = scene, tracks, until

    def drive(self, ego):
        valid = np.ones(self.tracks.shape[:2], bool)
        if self.until is not None:
            valid[:, self.until + 1:] = False
        return self.tracks[:, :len(ego)].copy(), valid[:, :len(ego)]


def _labeller(scene):
    lc = LabellerConfig.from_conf(load_conf("planner/rules"), load_conf("planner/predictor"))
    plans = build_tree(scene, TreeConfig.from_conf(load_conf("planner/tree"))).as_plans()
    return Labeller(scene, plans, lc)


def _tracks(scene, speed_of_step):
    """A lead car on the ego's lane whose speed at each step is ``speed_of_step(t)``."""
    a = scene.agents[0, -1]
    T = 50
    v = np.array([speed_of_step(t) for t in range(1, T + 1)])
    x = a[0] + np.cumsum(v) * scene.dt
    out = np.zeros((1, T, 7))
    out[0, :, 0], out[0, :, 1], out[0, :, 3] = x, a[1], v
    out[0, :, 5:7] = a[5:7]
    return out


def test_a_lead_that_keeps_its_speed_gives_the_predicted_labels():
    scene = make_scene(straight_road(2), (0.0, 0.0, 0.0, 10.0), agents=[((30.0, 0.0, 0.0, 10.0), VEHICLE)])
    lab = _labeller(scene)
    truth, held = actual_labeller(lab, scene, FixedRollout(scene, _tracks(scene, lambda t: 10.0)))
    assert held == 0
    np.testing.assert_allclose(truth.futures[..., :2], lab.futures[..., :2], atol=0.05)
    np.testing.assert_array_equal(truth.labels().cls, lab.labels().cls)


def test_a_lead_that_brakes_makes_the_planned_candidate_critical():
    """The planner predicts the lead at constant speed and picks a Safe plan at speed; the lead
    really brakes to a stop: with actual futures that candidate is Critical."""
    scene = make_scene(straight_road(2), (0.0, 0.0, 0.0, 10.0), agents=[((25.0, 0.0, 0.0, 10.0), VEHICLE)])
    lab = _labeller(scene)
    c = lab.labels().candidate
    assert lab.labels().cls[c] == SAFE
    truth, _ = actual_labeller(lab, scene, FixedRollout(scene, _tracks(scene, lambda t: max(0.0, 10.0 - 0.8 * t))))
    assert truth.labels().cls[c] == CRITICAL
    # the map rules are shared, only the collision rule moved
    np.testing.assert_array_equal(truth.labels().robustness[:, 1:], lab.labels().robustness[:, 1:])


def test_a_track_that_ends_early_holds_its_last_state():
    scene = make_scene(straight_road(2), (0.0, 0.0, 0.0, 10.0), agents=[((30.0, 0.0, 0.0, 10.0), VEHICLE)])
    lab = _labeller(scene)
    tracks = _tracks(scene, lambda t: 10.0)
    truth, held = actual_labeller(lab, scene, FixedRollout(scene, tracks, until=9))
    assert held == 1
    np.testing.assert_allclose(truth.futures[0, 10:, :2], np.repeat(tracks[0, 9:10, :2], 40, axis=0))


def _generate(out: Path, *overrides: str) -> Path:
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("generate", overrides=[f"out_dir={out}", "dataset.progress=false", "dataset.num_scenes=12",
                                             "dataset.failures_per_scene=3", "dataset.scenes_per_shard=6",
                                             "dataset.splits.train=0.0", "dataset.splits.val=0.0",
                                             "dataset.splits.test=1.0", *overrides])
    generate(cfg)
    return out


def test_an_actual_futures_dataset_keeps_the_planners_view_and_says_what_it_is(tmp_path):
    pred = {g.key: g for g in read_groups(_generate(tmp_path / "p", "failure/report=exact"), "test")}
    act = {g.key: g for g in read_groups(_generate(tmp_path / "a", "failure/report=exact", "labels.futures=actual"),
                                          "test")}
    assert pred.keys() == act.keys()
    differs = 0
    for k, g in act.items():
        p = pred[k]
        assert g.meta["label_futures"] == "actual" and p.meta["label_futures"] == "predicted"
        for key in ("branch", "failure", "report", "candidate", "reward_perceived"):
            np.testing.assert_array_equal(g.labels[key], p.labels[key], err_msg=key)
        differs += int((g.labels["cls"] != p.labels["cls"]).sum())
    assert differs > 0  # the agents did not all do what the predictor said
    # the evaluation's "plans the missed agent changes": the class with the missed agent and every
    # agent predicted, i.e. the predicted-futures label of the same scene and failure
    from sparq.evaluation.methods import IgnoreMonitor
    from sparq.evaluation.run import _collect, populations

    col = _collect(str(tmp_path / "a"), "test", [IgnoreMonitor(dataset_reward_config(tmp_path / "a"))], None, None)
    by_agent = 0
    for r in col.records:
        g, k = pred[r.scene_key], int(r.key.split("/")[1])
        np.testing.assert_array_equal(r.cls_agent[r.mask], g.labels["cls"][k][r.mask], err_msg=r.key)
        by_agent += int(((r.cls_agent != r.cls_perceived) & r.mask).sum())
    pops = populations(col.records, "scene")
    assert len(pops["agent_changed_plans"]["index"]) == by_agent > 0
    assert "agent_changed_plans" not in populations(_collect(str(tmp_path / "p"), "test", col.methods, None, None).records,
                                                    "scene")  # predicted futures: the changed plans themselves
    with pytest.raises(ConfigError, match="labels.futures"):  # resuming with the other futures: refused
        _generate(tmp_path / "a", "failure/report=exact")


def test_actual_futures_need_a_source_that_knows_them(tmp_path):
    from sparq.dataset.generate import build_pipeline

    class SceneOnly:
        def scene(self, seed):
            raise AssertionError("not reached")

        def scenes(self, seed):
            raise AssertionError("not reached")

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("generate", overrides=["labels.futures=actual"])
    with pytest.raises(ConfigError, match="labels.futures: actual futures need a source"):
        build_pipeline(cfg, source=SceneOnly())
