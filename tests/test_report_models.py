"""The monitor's report is an estimate (SPEC 7.1): report models, stored beside the true failure,
read by every method through one function and one config."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from sparq.config import CONF_DIR, load_conf
from sparq.dataset.generate import generate
from sparq.dataset.schema import decode_group, encode_group
from sparq.evaluation.samples import dataset_report_config, read_groups
from sparq.failures import (
    BRANCH_FALSE_REPORT, BRANCH_MISSED_AGENT, F_HEADING, F_LENGTH, F_SPEED, F_VALID, F_X, F_Y, NO_FAILURE_VECTOR,
    R_SIZE_VALID, R_VELOCITY_VALID, REPORT_DIM, Failure, MonteCarloConfig, ReportConfig, as_report, draw_report,
    exact_report, monte_carlo_rule_check, report_state, rule_check_labels,
)
from sparq.planning.labeller import Labeller
from sparq.planning.reward import CRITICAL, classify
from sparq.scene.model import VEHICLE

SCENES = 24


def report_config(model: str, **changes) -> ReportConfig:
    cfg = load_conf(f"failure/report/{model}")
    for k, v in changes.items():
        cfg[k] = v
    return ReportConfig.from_conf(cfg)


def _generate(out: Path, model: str) -> Path:
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("generate", overrides=[f"out_dir={out}", f"failure/report={model}", "dataset.progress=false",
                                             f"dataset.num_scenes={SCENES}", "dataset.failures_per_scene=4",
                                             "dataset.scenes_per_shard=12", "dataset.splits.train=0.0",
                                             "dataset.splits.val=0.0", "dataset.splits.test=1.0"]
                      + ([] if model == "exact" else ["failure.report.false_report_prob=0.2"]))
    generate(cfg)
    return out


@pytest.fixture(scope="module")
def datasets(tmp_path_factory) -> dict[str, list]:
    root = tmp_path_factory.mktemp("reports")
    out = {}
    for model in ("exact", "noisy", "position"):
        d = _generate(root / model, model)
        out[model] = (d, list(read_groups(d, "test")))
    return out


STATE = np.array([12.0, -3.0, 0.4, 6.0 * np.cos(0.4), 6.0 * np.sin(0.4), 4.6, 1.9])


def test_noisy_reports_have_the_configured_errors_and_misses():
    cfg = report_config("noisy")
    rng = np.random.default_rng(0)
    r = np.stack([draw_report(STATE, VEHICLE, cfg, rng) for _ in range(4000)])
    seen = r[:, F_VALID] == 1.0
    assert abs((~seen).mean() - cfg.miss_prob) < 0.02
    assert (r[~seen] == 0).all()  # a miss is "no report", nothing else
    err = r[seen][:, [F_X, F_Y]] - STATE[:2]
    np.testing.assert_allclose(err.std(axis=0), cfg.position_std, rtol=0.08)
    np.testing.assert_allclose(np.abs(err.mean(axis=0)), 0.0, atol=0.05)
    np.testing.assert_allclose((r[seen][:, F_HEADING] - STATE[2]).std(), cfg.heading_std, rtol=0.08)
    np.testing.assert_allclose((r[seen][:, F_SPEED] - 6.0).std(), cfg.speed_std, rtol=0.08)
    np.testing.assert_allclose((r[seen][:, F_LENGTH] / 4.6 - 1).std(), cfg.size_std, rtol=0.08)
    assert (r[seen][:, [R_VELOCITY_VALID, R_SIZE_VALID]] == 1).all()


def test_position_reports_leave_velocity_and_size_unknown():
    cfg = report_config("position", miss_prob=0.0)
    r = draw_report(STATE, VEHICLE, cfg, np.random.default_rng(1))
    assert r.shape == (REPORT_DIM,) and r[F_VALID] == 1.0
    assert r[R_VELOCITY_VALID] == 0.0 and r[R_SIZE_VALID] == 0.0
    assert (r[[F_HEADING, F_SPEED, F_LENGTH]] == 0.0).all()
    assert np.hypot(*(r[[F_X, F_Y]] - STATE[:2])) < 6 * cfg.position_std
    with pytest.raises(ValueError, match="needs the scene"):
        report_state(r)  # an unknown speed is not silently zero


def test_exact_reports_are_the_true_state_and_a_bare_vector_is_a_full_report():
    cfg = report_config("exact")
    r = draw_report(STATE, VEHICLE, cfg, np.random.default_rng(2))
    np.testing.assert_allclose(report_state(r), STATE, atol=1e-12)
    f = Failure(BRANCH_MISSED_AGENT, np.zeros(2), STATE, VEHICLE, 0).network_vector()
    np.testing.assert_array_equal(as_report(f), exact_report(STATE, VEHICLE))
    with pytest.raises(ValueError, match="expected 10 values"):
        as_report(np.zeros(9))


def test_every_sample_stores_the_true_failure_the_report_and_the_report_model(datasets):
    for model, (d, groups) in datasets.items():
        assert dataset_report_config(d).model == model
        for g in groups:
            lab = g.labels
            assert g.report_model["model"] == model and lab["report"].shape == (g.num_failures, REPORT_DIM)
            false = lab["branch"] == BRANCH_FALSE_REPORT
            assert (lab["failure"][false] == NO_FAILURE_VECTOR).all()  # nothing was missed
            assert (lab["report"][false, F_VALID] == 1).all()  # ... but the monitor says something
            if model == "exact":
                assert not false.any()
                np.testing.assert_array_equal(lab["report"], np.stack([as_report(f) for f in lab["failure"]]))
            if model == "position":
                shown = lab["report"][:, F_VALID] == 1
                assert (lab["report"][shown][:, [R_VELOCITY_VALID, R_SIZE_VALID]] == 0).all()
    branches = np.concatenate([g.labels["branch"] for g in datasets["noisy"][1]])
    assert (branches == BRANCH_FALSE_REPORT).any() and (branches == BRANCH_MISSED_AGENT).any()


def test_report_models_share_scenes_failures_and_labels(datasets):
    """The reports come from a stream of their own: the scenes, failures and (where a failure did
    not become a false report) the labels are those of the exact dataset, bit for bit."""
    exact = {g.key: g for g in datasets["exact"][1]}
    for model in ("noisy", "position"):
        for g in datasets[model][1]:
            e = exact[g.key]
            np.testing.assert_array_equal(g.plans.traj, e.plans.traj)
            kept = g.labels["branch"] != BRANCH_FALSE_REPORT
            assert kept.sum() > 0
            for k in ("branch", "failure", "cls", "reward", "candidate", "failure_agent"):
                np.testing.assert_array_equal(g.labels[k][kept], e.labels[k][kept], err_msg=k)


def test_a_false_report_is_labelled_as_the_perceived_scene(datasets):
    from sparq.evaluation.samples import dataset_reward_config

    d, groups = datasets["noisy"]
    rcfg = dataset_reward_config(d)
    n = 0
    for g in groups:
        for k in np.flatnonzero(g.labels["branch"] == BRANCH_FALSE_REPORT):
            np.testing.assert_array_equal(g.labels["cls"][k], classify(g.labels["reward_perceived"][k].astype(np.float64), rcfg))
            assert g.perceived_scene(k).num_agents == g.scene.num_agents
            n += 1
    assert n > 0


def test_a_schema_one_sample_reads_with_its_exact_report(datasets):
    import io
    import json

    g = datasets["exact"][1][0]
    raw = encode_group(g.key, g.scene, g.plans, g.labels, {k: v for k, v in g.meta.items() if k != "schema_version"})
    z = np.load(io.BytesIO(raw["labels.npz"]))
    old = {k: z[k] for k in z.files if k != "report"}
    from sparq.dataset.npz import npz_bytes
    raw["labels.npz"] = npz_bytes(old)
    meta = json.loads(raw["meta.json"])
    meta["schema_version"] = 1
    del meta["report_model"]
    raw["meta.json"] = json.dumps(meta).encode()
    back = decode_group(raw)
    assert back.report_model == {"model": "exact"}
    np.testing.assert_array_equal(back.labels["report"], g.labels["report"])


def test_the_network_reads_the_validity_flags(datasets):
    from sparq.models.features import MONITOR_FEATURES, FeatureConfig, build_features

    fc = FeatureConfig.from_conf(load_conf("model/features/default"))
    g = datasets["position"][1][0]
    k = int(np.flatnonzero((g.labels["report"][:, F_VALID] == 1) & (g.labels["branch"] == BRANCH_MISSED_AGENT))[0])
    x = build_features(g.perceived_scene(k), g.labels["report"][k], g.plans, fc)["monitor"]
    named = dict(zip(MONITOR_FEATURES, x))
    assert named["valid"] == 1 and named["velocity_valid"] == 0 and named["size_valid"] == 0
    assert named["speed"] == 0 and named["length"] == 0
    full = build_features(g.perceived_scene(k), as_report(g.labels["failure"][k]), g.plans, fc)["monitor"]
    assert dict(zip(MONITOR_FEATURES, full))["velocity_valid"] == 1
    bad = np.array(g.labels["report"][k])
    bad[R_SIZE_VALID] = 0.5
    with pytest.raises(ValueError, match="size_valid"):
        build_features(g.perceived_scene(k), bad, g.plans, fc)


def test_rule_checks_on_a_position_report_assume_the_lane_and_draw_the_unknowns(datasets):
    """A position-only report on a lane: the point rule check takes the lane's heading and the
    middle of the speed and size ranges; the Monte-Carlo check draws them, and its worst class is
    never less severe than any single draw's."""
    cfg = report_config("position")
    d, groups = datasets["position"]
    from sparq.evaluation.samples import dataset_labeller_config

    lcfg = dataset_labeller_config(d)
    checked = 0
    for g in groups:
        for k in np.flatnonzero(g.labels["branch"] == BRANCH_MISSED_AGENT):
            r = g.labels["report"][k]
            if r[F_VALID] != 1:
                continue
            scene = g.perceived_scene(k)
            s = report_state(r, scene, cfg.unknown)
            assert np.isclose(s[5], np.mean(cfg.unknown.length)) and np.isclose(s[6], np.mean(cfg.unknown.width))
            lab = Labeller(scene, g.plans, lcfg)
            point = rule_check_labels(lab, r, cfg.unknown)
            worst, reward, share = monte_carlo_rule_check(lab, r, cfg, MonteCarloConfig(draws=8),
                                                          np.random.default_rng(k))
            m = g.plans.mask
            assert (worst[m] >= lab.labels().cls[m]).all()  # an extra agent never makes a plan safer
            assert ((share[m] > 0) == (worst[m] == CRITICAL)).all()
            assert point.cls.shape == worst.shape == reward.shape
            checked += 1
            if checked >= 6:
                return
    assert checked > 0


def test_the_closed_loop_reads_the_report_model_from_the_failure_group():
    from sparq.evaluation.closed_loop.run import make_context

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("simulate", overrides=["failure/report=position", "arms.sparq=false",
                                             "paths.output_dir=.", "paths.root_dir=."])
        gen = compose("generate", overrides=["failure/report=position"])
    ctx = make_context(cfg, with_methods=False)
    assert ctx.report == ReportConfig.from_conf(gen.failure.report)
    assert ctx.report.model == "position"


def test_a_bad_report_model_is_refused_naming_the_key():
    from sparq.config import ConfigError
    from sparq.evaluation.closed_loop.run import make_context

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("simulate", overrides=["failure.report.miss_prob=1.5", "arms.sparq=false",
                                             "paths.output_dir=.", "paths.root_dir=."])
    with pytest.raises(ConfigError, match=r"failure\.report\.miss_prob"):
        make_context(cfg, with_methods=False)
    with pytest.raises(ConfigError, match=r"failure\.report\.model"):
        ReportConfig.from_conf({**load_conf("failure/report/noisy"), "model": "lidar"})
