"""The rule check on the report (SPEC 11) is the dataset's label function when reports are exact
(``failure/report=exact``) and futures predicted: on every plan of a generated dataset of 200
scenes it gives the stored classes, and it runs as a method of the evaluation like every other
(its Monte-Carlo form too, which on exact reports draws the reported agent K times)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from sparq.config import CONF_DIR
from sparq.dataset.generate import generate
from sparq.evaluation.methods import RuleCheck
from sparq.evaluation.samples import dataset_labeller_config, read_groups, samples_of
from sparq.failures import BRANCH_MISSED_AGENT, F_VALID, report_state

SCENES = 200


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rule_check")
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("generate", overrides=[f"out_dir={out}", "failure/report=exact", "dataset.progress=false", f"dataset.num_scenes={SCENES}",
                                             "dataset.failures_per_scene=2", "dataset.scenes_per_shard=50",
                                             "dataset.splits.train=0.0", "dataset.splits.val=0.0",
                                             "dataset.splits.test=1.0"])
    generate(cfg)
    return out


def test_rule_check_reproduces_the_stored_labels_on_every_plan(dataset):
    method = RuleCheck(dataset_labeller_config(dataset))
    scenes, plans, missed, cls_mismatch, worst = set(), 0, 0, 0, 0.0
    for group in read_groups(dataset, "test"):
        for s in samples_of(group):
            out = method.classify(s)
            m = s.plans.mask
            cls_mismatch += int((out.classes[m] != s.cls[m]).sum())
            worst = max(worst, float(np.abs(-out.critical_score[m] - s.reward[m]).max()))
            scenes.add(s.scene_key)
            plans += int(m.sum())
            missed += s.branch == BRANCH_MISSED_AGENT
    assert len(scenes) == SCENES and plans > 100 * SCENES and missed > SCENES // 4
    assert cls_mismatch == 0, f"{cls_mismatch} of {plans} plans differ from the stored classes"
    assert worst <= 1e-3, worst  # the stored reward is float32


def test_report_state_inverts_the_network_vector():
    from sparq.failures import Failure
    from sparq.scene.model import VEHICLE

    state = np.array([3.0, -2.0, 0.7, 4.0 * np.cos(0.7), 4.0 * np.sin(0.7), 4.5, 1.8])
    v = Failure(branch=BRANCH_MISSED_AGENT, monitor_xy=np.zeros(2), state=state, agent_type=VEHICLE,
                agent_index=0).network_vector()
    assert v[F_VALID] == 1.0
    np.testing.assert_allclose(report_state(v), state, atol=1e-12)


def test_rule_check_is_a_timed_row_of_table_one(dataset, tmp_path):
    """In the evaluation, the rule check on exact reports scores 1.0 everywhere (it is the label
    function), and it has a runtime like every timed method."""
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import open_dict

    from sparq.evaluation.run import evaluate

    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        cfg = compose("evaluate", overrides=[f"data.dir={dataset}", "methods.sparq=false", "methods.baselines=[]",
                                             "data.calibration_split=null", "figures.enabled=false",
                                             "metrics.replicates=50", "metrics.auroc_replicates=10", "data.max_scenes=40",
                                             "methods.monte_carlo.draws=[2]"],
                      return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    with open_dict(cfg):
        cfg.out_dir = str(tmp_path)
    metrics = evaluate(cfg)
    m = metrics["methods"]
    mc = "MC rule check (K=2, worst)"
    assert list(m) == ["Rule check on the report", mc, "Ignore monitor", "Always Critical"]
    # changed plans: the valid plans whose true class differs from their class on the perceived scene
    from sparq.evaluation.samples import dataset_reward_config
    from sparq.planning.reward import classify
    rcfg = dataset_reward_config(dataset)
    changed = sum(int(((s.cls != classify(s.reward_perceived.astype(np.float64), rcfg)) & s.plans.mask).sum())
                  for g in read_groups(dataset, "test", 40) for s in samples_of(g))
    assert metrics["populations"]["changed_plans"]["plans"] == changed > 0
    ig = m["Ignore monitor"]["changed_plans"]["confusion"]
    assert np.trace(np.asarray(ig)) == 0  # the planner's own view gets every changed plan wrong, by definition
    for name in ("Rule check on the report", mc):
        rc = m[name]
        for pop in ("all_plans", "changed_plans", "candidates"):
            assert rc[pop]["balanced_accuracy"]["value"] == 1.0, (name, pop)
            assert np.trace(np.asarray(rc[pop]["confusion"])) == np.asarray(rc[pop]["confusion"]).sum()
        assert rc["runtime"]["hz"] > 0 and rc["runtime"]["calls"] > 0
    assert m["Ignore monitor"]["all_plans"]["balanced_accuracy"]["value"] < 1.0  # the missed agents matter
    assert (tmp_path / "table1.md").read_text().count("Rule check on the report") >= 2
