"""The planner's own safety score as a network input (``model.features.base_score: rules``) and
the heads that compose with it (``effect``, ``collision``): the score is the planner's view of each
failure, the compositions are exact where the rule hierarchy is, and training, the monitor and an
exported bundle all read the same inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf, open_dict

from datamodules.shards import SparqDataModule
from sparq.config import CONF_DIR, ConfigError, load_conf
from sparq.dataset.generate import generate
from sparq.dataset.manifest import dataset_labeller_config, iter_shard, shard_paths
from sparq.failures import BRANCH_MISSED_AGENT
from sparq.models.features import BASE_CLASS, BASE_DIM, FeatureConfig, base_score_features, build_features
from sparq.models.heads import CollisionHead, build_head
from sparq.models.module import SparqModule
from sparq.models.train import train
from sparq.monitor import SparqMonitor
from sparq.monitor.bundle import MONITOR_JSON
from sparq.planning.labeller import Labeller
from sparq.planning.reward import RewardConfig, classify
from sparq.planning.rules import RULE_NAMES

REPO = Path(__file__).resolve().parents[1]
COLLISION = RULE_NAMES.index("collision")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("base_score")
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("generate", overrides=[f"out_dir={out}", "dataset.progress=false", "dataset.num_scenes=24",
                                             "dataset.failures_per_scene=4", "dataset.scenes_per_shard=4",
                                             "dataset.splits={train: 0.5, val: 0.17, calib: 0.0, test: 0.33}"])
    generate(cfg)
    return out


@pytest.fixture(scope="module")
def groups(dataset) -> list:
    return [g for split in ("train", "test") for p in shard_paths(dataset, split) for g in iter_shard(p)]


def rules_features() -> FeatureConfig:
    return FeatureConfig.from_conf({**load_conf("model/features/default"), "base_score": "rules"})


def test_planner_labels_are_the_planners_view_of_each_failure(dataset, groups):
    """The score a ``rules`` model reads is the planner's on the perceived scene: the stored
    perceived reward and the candidate the planner chose, for every failure (missed agents too)."""
    cfg = dataset_labeller_config(dataset)
    missed = 0
    for g in groups:
        for k, lab in enumerate(g.planner_labels(cfg)):
            m = g.plans.mask
            np.testing.assert_allclose(lab.reward[m], g.labels["reward_perceived"][k][m], atol=1e-3, rtol=0)
            # the planner's choice (ties within the float32 rounding of the stored labels aside)
            assert lab.reward[int(g.labels["candidate"][k])] >= lab.reward[m].max() - 1e-3
            missed += int(g.labels["branch"][k] == BRANCH_MISSED_AGENT)
    assert missed >= 5


def test_base_score_columns_carry_the_planners_labels(groups):
    fcfg = rules_features()
    g = groups[0]
    lab = Labeller(g.perceived_scene(0), g.plans).labels()
    x = build_features(g.perceived_scene(0), g.labels["report"][0], g.plans, fcfg, planner_labels=lab)
    base = x["plans"][..., -BASE_DIM:]
    assert x["plans"].shape[-1] == fcfg.dims["plans"] == 16 + BASE_DIM
    assert (base == base[:, :1]).all()  # the same for every step of a plan
    m = x["plans_mask"]
    np.testing.assert_allclose(base[m, 0, :7] * fcfg.base_robustness_scale, lab.robustness[m], atol=1e-5)
    assert (base[m, 0, BASE_CLASS].argmax(-1) == lab.cls[m]).all()
    assert (base[~m] == 0).all()
    with pytest.raises(ValueError, match="planner_labels"):
        build_features(g.perceived_scene(0), g.labels["report"][0], g.plans, fcfg)
    short = type(lab)(robustness=lab.robustness[:3], reward=lab.reward, cls=lab.cls,
                      collision_per_agent=lab.collision_per_agent, mask=lab.mask)
    with pytest.raises(ValueError, match="planner_labels.robustness"):
        base_score_features(short, len(lab.reward), fcfg)
    # the paper's inputs ignore it
    plain = FeatureConfig.from_conf(load_conf("model/features/default"))
    assert build_features(g.perceived_scene(0), None, g.plans, plain)["plans"].shape[-1] == 16


def test_effect_head_is_never_less_severe_than_the_perceived_class():
    head = build_head(head_conf("effect"))
    g = torch.Generator().manual_seed(0)
    raw = torch.randn(500, 3, generator=g) * 4
    perceived = torch.randint(0, 3, (500,), generator=g)
    base = torch.zeros(500, BASE_DIM)
    base[torch.arange(500), BASE_CLASS.start + perceived] = 1.0
    out = head.compose(raw, base)
    p = head.probs(out)
    torch.testing.assert_close(p.sum(-1), torch.ones(500))
    assert (head.classes(out) >= perceived).all()
    below = torch.arange(3)[None] < perceived[:, None]
    assert float(p[below].max()) < 1e-5
    # an effect that is surely Safe leaves the perceived class; a sure Critical makes it Critical
    safe = torch.tensor([[20.0, -20.0, -20.0]]).expand(500, 3)
    assert (head.classes(head.compose(safe, base)) == perceived).all()
    crit = torch.tensor([[-20.0, -20.0, 20.0]]).expand(500, 3)
    assert (head.classes(head.compose(crit, base)) == 2).all()
    # a true class below the perceived one costs a constant, no gradient
    raw = raw.clone().requires_grad_(True)
    cls = torch.zeros(500, dtype=torch.long)
    rows = perceived > 0
    head.loss(head.compose(raw, base)[rows], cls[rows], torch.zeros(int(rows.sum()))).backward()
    assert float(raw.grad.abs().max()) < 1e-4


def head_conf(name: str) -> dict:
    """``conf/model/head/<name>.yaml`` with its ``${planner.rules...}`` resolved against the shipped rules."""
    root = OmegaConf.create({"planner": {"rules": load_conf("planner/rules")}, "head": load_conf(f"model/head/{name}")})
    return OmegaConf.to_container(root.head, resolve=True)


def _collision_head() -> CollisionHead:
    head = build_head(head_conf("collision"))
    assert isinstance(head, CollisionHead) and head.weight == 128.0 and head.clip == 10.0
    return head


def test_collision_head_composes_the_rule_hierarchy_exactly(groups):
    """Given the true collision robustness against an agent, the head's reward and classes are the
    labeller's on the scene with that agent; an agent out of reach leaves the planner's labels."""
    head = _collision_head()
    fcfg = rules_features()
    rcfg = RewardConfig.from_conf(load_conf("planner/rules"))
    checked = 0
    for g in groups:
        if g.scene.num_agents == 0:
            continue
        full = Labeller(g.scene, g.plans).labels()
        for i in range(min(g.scene.num_agents, 3)):
            perceived = Labeller(g.scene, g.plans).without_agent(i)
            base = torch.from_numpy(base_score_features(perceived, len(g.plans.mask), fcfg).astype(np.float64))
            base[:, :7] *= fcfg.base_robustness_scale
            base[:, 14] = base[:, 14] * fcfg.base_reward_scale + fcfg.base_reward_offset
            m = g.plans.mask
            a = np.clip(full.collision_per_agent[:, i], -head.clip + 1e-6, head.clip - 1e-6)
            raw = torch.from_numpy(head.clip * np.arctanh(a / head.clip))[:, None]
            out = head.compose(raw, base)
            np.testing.assert_allclose(head.reward(out).numpy()[m], full.reward[m], atol=1e-4, rtol=0)
            assert (head.classes(out).numpy()[m] == classify(full.reward, rcfg)[m]).all()
            far = head.compose(torch.full_like(raw, 1e3), base)
            np.testing.assert_allclose(head.reward(far).numpy()[m], perceived.reward[m], atol=1e-4, rtol=0)
            checked += int(m.sum())
    assert checked > 500


def test_composing_heads_refuse_inputs_without_the_planners_score():
    m = load_conf("model/default")
    for name in ("effect", "collision"):
        with pytest.raises(ConfigError, match="model.features.base_score"):
            SparqModule(net=m.net, backbone=load_conf("model/backbone/axial"), head=load_conf(f"model/head/{name}"),
                        features=load_conf("model/features/default"), optimizer=m.optimizer)


TINY = ["data.batch_size=4", "data.eval_batch_size=8", "data.num_workers=0", "data.plans_per_sample=16",
        "model.net.d_model=16", "model.net.num_heads=2", "model.net.mlp_ratio=2", "model.backbone.scene_layers=1",
        "model.backbone.plan_layers=1", "model.backbone.decoder_layers=1", "trainer.max_epochs=1",
        "data.train_batches_per_epoch=3", "trainer.num_sanity_val_steps=0", "logger=none",
        "callbacks.checkpoint_artifacts=null", "callbacks.data_throughput=null",
        "callbacks.lr_monitor=null", "callbacks.early_stopping=null", "callbacks.progress_bar=null", "test=false"]


def _train(dataset: Path, out: Path, variant: str, export: bool) -> Path:
    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=str(REPO / "conf")):
        cfg = compose("train", overrides=[f"data.dir={dataset}", *TINY, f"+model/inputs={variant}",
                                          f"callbacks.export_bundle.enabled={str(export).lower()}",
                                          "callbacks.export_bundle.parity_samples=8",
                                          "callbacks.plot_scenes.num_scenes=1"], return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    with open_dict(cfg):
        cfg.paths.root_dir, cfg.paths.output_dir = str(REPO), str(out)
    torch.manual_seed(0)
    train(cfg)
    return next((out / "checkpoints").glob("epoch_*.ckpt"))


@pytest.mark.parametrize("variant", ["rules_collision", "rules_effect"])
def test_the_monitor_reads_the_planners_score_as_training_did(dataset, tmp_path, variant):
    """Trained on the planner's score, the monitor (computing it, or given it) and an exported
    bundle give the probabilities of the Lightning test loop."""
    import lightning as L

    export = variant == "rules_collision"
    ckpt = _train(dataset, tmp_path / "run", variant, export)
    module = SparqModule.load_from_checkpoint(ckpt, map_location="cpu")
    assert module.feature_config.base_score == "rules"
    dm = SparqDataModule(str(dataset), module.hparams.features, batch_size=4, eval_batch_size=8,
                         num_workers=0, eval_plans_per_sample=None)
    seen: dict[str, np.ndarray] = {}

    class Capture(L.Callback):
        def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0):
            _, probs = pl_module.predict_plans(batch)
            for i, key in enumerate(batch["key"]):
                seen[key] = probs[i][batch["plans_mask"][i]].numpy()

    L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False,
              callbacks=[Capture()]).test(module, datamodule=dm, verbose=False)
    monitors = [SparqMonitor.load(ckpt)]
    if export:
        bundle = tmp_path / "run" / "bundle"
        info = json.loads((bundle / MONITOR_JSON).read_text())
        assert info["base_score"]["variant"] == "rules" and len(info["base_score"]["features"]) == BASE_DIM
        monitors += [SparqMonitor.load(bundle, backend="onnx"), SparqMonitor.load(bundle, backend="pt2")]
        # the bundle computes the planner's labels with the rules the training data was labelled with
        assert info["base_score"]["planner"]["rules"]["classes"] == json.loads(
            (dataset / "manifest.json").read_text())["config"]["planner"]["rules"]["classes"]
        assert monitors[1].labeller_config == dataset_labeller_config(dataset)
    groups = [g for p in shard_paths(dataset, "test") for g in iter_shard(p)]
    assert len(seen) == sum(g.num_failures for g in groups)
    for g in groups:
        for k in range(g.num_failures):
            scene, report = g.perceived_scene(k), g.labels["report"][k]
            given = Labeller(scene, g.plans).labels()
            for mon in monitors:
                s = mon.score(scene, report, g.plans)
                np.testing.assert_allclose(s.probs[s.mask], seen[f"{g.key}/{k}"], atol=1e-4, rtol=0)
                s2 = mon.score(scene, report, g.plans, planner_labels=given)
                np.testing.assert_array_equal(s.probs, s2.probs)
            if variant == "rules_effect":  # never less severe than the planner's class
                s = monitors[0].score(scene, report, g.plans)
                assert (s.classes[s.mask] >= given.cls[s.mask]).all()
    if variant == "rules_effect":  # evaluate.py scores it through the monitor with the data's planner
        from sparq.evaluation.run import evaluate

        GlobalHydra.instance().clear()
        with initialize_config_dir(version_base="1.3", config_dir=str(REPO / "conf")):
            ecfg = compose("evaluate", overrides=[f"ckpt={ckpt}", f"data.dir={dataset}", "data.calibration_split=null",
                                                  "methods.baselines=[]", "methods.monte_carlo.draws=[]",
                                                  "figures.enabled=false", "metrics.replicates=20",
                                                  "metrics.auroc_replicates=5", f"out_dir={tmp_path / 'eval'}"],
                           return_hydra_config=True)
        HydraConfig.instance().set_config(ecfg)
        m = evaluate(ecfg)
        assert m["methods"]["SPARQ"]["all_plans"]["f1_macro"]["value"] >= 0.0
        # the monitor's classes, sample by sample, are what the evaluation scored
        rows = m["methods"]["SPARQ"]["all_plans"]["confusion"]
        assert sum(map(sum, rows)) == sum(int(g.plans.mask.sum()) * g.num_failures for g in groups)


@pytest.mark.parametrize("head", ["classification", "effect", "collision"])
def test_every_parameter_gets_a_gradient_with_the_planners_score(dataset, head):
    """DDP (find_unused_parameters=False) requires that the loss uses every parameter."""
    m = load_conf("model/default")
    features = {**load_conf("model/features/default"), "base_score": "rules"}
    torch.manual_seed(0)
    mod = SparqModule(net={**m.net, "d_model": 32, "num_heads": 4}, backbone=load_conf("model/backbone/axial"),
                      head=head_conf(head), features=features,
                      optimizer=m.optimizer, metrics={"auroc_thresholds": None})
    dm = SparqDataModule(str(dataset), features, batch_size=4, eval_batch_size=4, num_workers=0)
    b = next(iter(dm.val_dataloader()))
    mask = b["plans_mask"]
    loss = mod.head.loss(mod(b)[mask], b["cls"].long()[mask], b["reward"][mask], collision=b["collision"][mask])
    assert torch.isfinite(loss)
    loss.backward()
    assert [n for n, p in mod.named_parameters() if p.grad is None] == []
