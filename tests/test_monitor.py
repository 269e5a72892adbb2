"""The runtime monitor: scores, repair rule, export parity, bad input, bundles in a fresh process.

One tiny model is trained for a few steps on a toy shard set (50 test scenes) and exported at
the end of fitting by the ``export_bundle`` callback; every test below uses that checkpoint and
bundle.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from model_data import fan_of_plans, write_dataset
from omegaconf import open_dict

from datamodules.shards import SparqDataModule
from sparq.dataset.manifest import iter_shard, shard_paths
from sparq.models.features import build_features, collate
from sparq.models.train import train
from sparq.monitor import BundleError, SparqMonitor, choose_repair
from sparq.monitor.bundle import MONITOR_JSON, ONNX_FILE, info_digest, parity, parity_cases, sha256
from sparq.monitor.net import NET_INPUTS
from sparq.scene.model import VEHICLE
from sparq.scenes.handmade import make_scene, straight_road

REPO = Path(__file__).resolve().parents[1]
TEST_SCENES = 50
TINY = ["data.batch_size=4", "data.eval_batch_size=8", "data.num_workers=0", "data.plans_per_sample=16",
        "model.net.d_model=16", "model.net.num_heads=2", "model.net.mlp_ratio=2", "model.backbone.scene_layers=1",
        "model.backbone.plan_layers=1", "model.backbone.decoder_layers=1", "trainer.max_epochs=1",
        "data.train_batches_per_epoch=3", "trainer.num_sanity_val_steps=0", "logger=none",
        "callbacks.plot_scenes=null", "callbacks.checkpoint_artifacts=null", "callbacks.data_throughput=null",
        "callbacks.lr_monitor=null", "callbacks.early_stopping=null", "callbacks.progress_bar=null",
        "callbacks.export_bundle.enabled=true", f"callbacks.export_bundle.parity_samples={TEST_SCENES}", "test=false"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict:
    """A tiny model fitted for 3 steps, its best checkpoint and its bundle (exported at fit end)."""
    root = tmp_path_factory.mktemp("monitor")
    data = write_dataset(root / "data", {"train": 8, "val": 2, "test": TEST_SCENES}, groups_per_shard=10,
                         failures=1, num_plans=40)
    out = root / "run"
    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=str(REPO / "conf")):
        cfg = compose("train", overrides=[f"data.dir={data}", *TINY], return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    with open_dict(cfg):
        cfg.paths.root_dir, cfg.paths.output_dir = str(REPO), str(out)
    torch.manual_seed(0)
    train(cfg)
    ckpt = next((out / "checkpoints").glob("epoch_*.ckpt"))
    return {"data": data, "ckpt": ckpt, "bundle": out / "bundle", "cfg": cfg}


def load_test_samples(data: Path) -> list:
    """(key, perceived scene, report, plans, group) of failure 0 of every test scene group."""
    groups = [g for path in shard_paths(data, "test") for g in iter_shard(path)]
    return [(g.key + "/0", g.perceived_scene(0), g.labels["failure"][0], g.plans, g) for g in groups]


# ---- repair rule --------------------------------------------------------------------------
def test_choose_repair_follows_the_rule_in_order():
    reward = np.array([250.0, 240.0, 230.0, 245.0, 100.0])
    pc = np.array([0.9, 0.1, 0.05, 0.2, 0.95])
    assert choose_repair([0, 2, 2, 2, 2], pc, reward, 0).reason == "candidate_safe"
    r = choose_repair([2, 0, 0, 1, 2], pc, reward, 0)  # two Safe: the planner's favourite wins
    assert (r.index, r.cls, r.reason, r.repaired) == (1, 0, "safe_alternative", True)
    r = choose_repair([2, 1, 2, 1, 2], pc, reward, 0)  # no Safe: the best-ranked Risky
    assert (r.index, r.cls, r.reason) == (3, 1, "risky_alternative")
    r = choose_repair([2, 2, 2, 2, 2], pc, reward, 0)  # all Critical: the least Critical
    assert (r.index, r.cls, r.reason) == (2, 2, "least_critical")
    r = choose_repair([2, 0, 0, 1, 2], pc, reward, 0, valid=[True, False, True, True, True])
    assert r.index == 2  # padding is never chosen
    tie = choose_repair([2, 0, 0], [0.5, 0.3, 0.1], [1.0, 5.0, 5.0], 0)
    assert tie.index == 2  # equal rank: the lower Critical probability
    with pytest.raises(ValueError, match="candidate 7"):
        choose_repair([0, 1], [0, 0], [0, 0], 7)
    with pytest.raises(ValueError, match="planner_reward"):
        choose_repair([0, 1], [0, 0], [0, np.nan], 1)
    with pytest.raises(ValueError, match="p_critical must have shape"):
        choose_repair([0, 1], [0], [0, 0], 1)


# ---- export parity ------------------------------------------------------------------------
def test_bundle_records_what_it_was_exported_from(trained):
    info = json.loads((trained["bundle"] / MONITOR_JSON).read_text())
    assert info["checkpoint"]["sha256"] == sha256(trained["ckpt"])
    assert info["dataset_manifest_sha256"] == sha256(trained["data"] / "manifest.json")
    assert info["scene"]["dt"] == pytest.approx(0.1) and info["parity"]["tolerance"] == pytest.approx(1e-4)
    from sparq.monitor.net import count_parameters
    assert info["parameters"] == count_parameters(SparqMonitor.load(trained["ckpt"]).model)


def test_export_gate_refuses_a_backend_beyond_the_tolerance(trained, tmp_path, monkeypatch):
    """An ONNX backend that is off by 2e-4 in probability: the export is refused naming the
    tolerance, and nothing is written."""
    import sparq.monitor.bundle as bundle

    real = bundle.OnnxBackend.__call__

    def off(self, inputs):
        probs, out = real(self, inputs)
        return probs + np.float32(2e-4), out
    monkeypatch.setattr(bundle.OnnxBackend, "__call__", off)
    out = tmp_path / "bundle"
    with pytest.raises(BundleError, match=r"onnx differs from eager on the synthetic inputs \(max \|dprob\| 2\.0\de-04 > 0\.0001"):
        bundle.export_bundle(trained["ckpt"], out, scene_dt=0.1)
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.fixture(scope="module")
def monitors(trained) -> dict[str, SparqMonitor]:
    return {b: SparqMonitor.load(trained["bundle"], backend=b) for b in ("eager", "pt2", "onnx")}


def test_exported_backends_match_eager_on_every_plan(trained, monitors):
    eager = monitors["eager"]
    samples = load_test_samples(trained["data"])
    assert len({key.split("/")[0] for key, *_ in samples}) >= TEST_SCENES
    worst = {b: 0.0 for b in ("pt2", "onnx")}
    for _, scene, report, plans, _ in samples:
        x, _ = eager.inputs(scene, report, plans)  # every valid plan of the scene
        p0, o0 = eager.backend(x)
        for b in worst:
            p1, o1 = monitors[b].backend(x)
            worst[b] = max(worst[b], float(np.abs(p0 - p1).max()))
            np.testing.assert_array_equal(eager.head.classes(torch.from_numpy(o0)), eager.head.classes(torch.from_numpy(o1)))
    assert max(worst.values()) <= 1e-4, worst
    # the parity monitor.json records is the parity of these samples (every valid plan of them)
    info = json.loads((trained["bundle"] / MONITOR_JSON).read_text())
    plans_total = sum(int(pl.mask.sum()) for *_, pl, _ in samples)
    for b in worst:
        r = info["parity"][b]["test_samples"]
        assert (r["samples"], r["plans"], r["class_mismatches"]) == (len(samples), plans_total, 0), (b, r)
        assert abs(r["max_abs_dprob"] - worst[b]) <= 1e-6, (b, r["max_abs_dprob"], worst[b])
    _, scene, report, plans, _ = samples[0]
    one = type(plans)(traj=plans.traj[:1], mask=plans.mask[:1])
    empty = scene.replace(agents=scene.agents[:0], agents_valid=scene.agents_valid[:0],
                          agents_type=scene.agents_type[:0], agents_id=scene.agents_id[:0])
    for b in worst:
        # the edges of the dynamic sizes: 1 plan, no agents, the most agents and polylines, batch of 3
        for name, x in parity_cases(eager.features):
            r = parity(eager.backend, monitors[b].backend, eager.head, [(x, np.ones(x[7].shape[:2], bool))])
            assert r["max_abs_dprob"] <= 1e-4 and r["class_mismatches"] == 0, (b, name)
        # and through the monitor: one plan of a real scene, a scene without agents
        for sc, pl in ((scene, one), (empty, plans)):
            a, c = eager.score(sc, report, pl), monitors[b].score(sc, report, pl)
            assert np.abs(a.probs - c.probs).max() <= 1e-4 and (a.classes == c.classes).all()


def test_score_gives_the_probabilities_of_the_lightning_test_loop(trained):
    """The monitor and the Lightning test loop give the same probabilities (<= 1e-5) on every
    plan; every input group matters to this network (zeroing one moves the probabilities by at
    least 10x the 1e-5 allowed), so a DataModule or monitor that dropped one would be seen."""
    import lightning as L

    from sparq.models.module import SparqModule

    module = SparqModule.load_from_checkpoint(trained["ckpt"], map_location="cpu")
    dm = SparqDataModule(str(trained["data"]), module.hparams.features, batch_size=4, eval_batch_size=8,
                         num_workers=0, eval_plans_per_sample=None)
    seen: dict[str, np.ndarray] = {}

    class Capture(L.Callback):
        def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0):
            with torch.no_grad():
                _, probs = pl_module.predict_plans(batch)
            for i, key in enumerate(batch["key"]):
                seen[key] = probs[i][batch["plans_mask"][i]].numpy()

    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False, callbacks=[Capture()])
    trainer.test(module, datamodule=dm, verbose=False)
    monitor = SparqMonitor.load(trained["ckpt"])
    samples = load_test_samples(trained["data"])
    assert len(seen) == len(samples) >= TEST_SCENES
    for key, scene, report, plans, _ in samples:
        s = monitor.score(scene, report, plans)
        np.testing.assert_allclose(s.probs[s.mask], seen[key], atol=1e-5, rtol=0, err_msg=key)
    moved = {}
    for name in NET_INPUTS:
        if name.endswith("_mask"):
            continue
        worst = 0.0
        for key, scene, report, plans, _ in samples[:10]:
            x = list(monitor.inputs(scene, report, plans)[0])
            p0, _ = monitor.backend(x)
            x[NET_INPUTS.index(name)] = np.zeros_like(x[NET_INPUTS.index(name)])
            p1, _ = monitor.backend(x)
            worst = max(worst, float(np.abs(p1 - p0).max()))
        moved[name] = worst
    assert min(moved.values()) > 1e-4, moved  # >= 10x the 1e-5 the comparison allows


# ---- inputs -------------------------------------------------------------------------------
def road_scene(num_agents: int = 3, history: int = 11, dt: float = 0.1):
    rng = np.random.default_rng(1)
    agents = [((float(rng.uniform(-60, 90)), 3.5 * int(rng.integers(0, 2)), 0.0, float(rng.uniform(0, 10))), VEHICLE)
              for _ in range(num_agents)]
    scene = make_scene(straight_road(2), (0.0, 0.0, 0.0, 8.0), agents=agents)
    if history != scene.history or dt != scene.dt:
        scene = scene.replace(ego=scene.ego[-history:], agents=scene.agents[:, -history:],
                              agents_valid=scene.agents_valid[:, -history:], dt=dt)
    return scene


REPORT = np.array([20.0, 0.0, 0.0, 5.0, 4.6, 1.9, 0.0, 1.0])


def test_bad_input_is_refused_naming_the_field(monitors):
    m = monitors["eager"]
    scene, plans = road_scene(), fan_of_plans(8.0, 40)
    for i, field in enumerate(("x", "y", "heading", "speed")):
        bad = REPORT.copy()
        bad[i] = np.nan if i % 2 else np.inf
        with pytest.raises(ValueError, match=f"report: non-finite value in field.*'{field}'"):
            m.score(scene, bad, plans)
    with pytest.raises(ValueError, match="report: expected 10 numbers"):
        m.score(scene, REPORT[:7], plans)
    traj = plans.traj.copy()
    traj[5, 10, 1] = np.nan
    with pytest.raises(ValueError, match=r"plans.traj: non-finite .* plan\(s\) \[5\]"):
        m.score(scene, REPORT, traj)
    with pytest.raises(ValueError, match="scene.ego: 5 history steps.*trained on 11"):
        m.score(road_scene(history=5), REPORT, plans)
    with pytest.raises(ValueError, match="scene.dt: 0.2 s.*dt = 0.1 s"):
        m.score(road_scene(dt=0.2), REPORT, plans)
    lane_xy = scene.map.lane_xy.copy()
    lane_xy[3, 0] = np.inf
    import dataclasses
    with pytest.raises(ValueError, match="lane_xy: contains NaN or inf"):  # the map refuses it already
        dataclasses.replace(scene.map, lane_xy=lane_xy)


def test_edge_inputs_work(monitors):
    m = monitors["onnx"]
    scene, plans = road_scene(), fan_of_plans(8.0, 40, num_valid=36)
    s = m.score(scene, REPORT, plans)
    assert s.probs.shape == (40, 3) and s.classes.shape == (40,) and np.allclose(s.probs.sum(1), 1, atol=1e-5)
    assert (s.classes[36:] == 2).all() and not s.mask[36:].any()  # padded plans: Critical, never chosen
    none, invalid = m.score(scene, None, plans), m.score(scene, np.r_[REPORT[:7], 0.0], plans)
    np.testing.assert_array_equal(none.probs, invalid.probs)  # valid = 0 is "no report"
    zero = type(plans)(traj=plans.traj[:0], mask=plans.mask[:0])
    z = m.score(scene, REPORT, zero)
    assert z.probs.shape == (0, 3) and z.classes.shape == (0,)
    empty = road_scene(num_agents=0)
    assert m.score(empty, REPORT, plans).classes.shape == (40,)
    crowd = road_scene(num_agents=45)  # more agents than the model takes: the nearest 32
    x, _ = m.inputs(crowd, REPORT, plans)
    agents = x[NET_INPUTS.index("agents")][0]
    assert agents.shape[0] == m.features.max_agents
    dist = np.hypot(crowd.agents[:, -1, 0], crowd.agents[:, -1, 1])
    kept = np.sort(np.hypot(agents[:, -1, 0], agents[:, -1, 1]) * m.features.position_scale)
    np.testing.assert_allclose(kept, np.sort(dist)[:m.features.max_agents], rtol=1e-5)
    ref = collate([build_features(crowd, REPORT, plans, m.features)])  # what training sends
    np.testing.assert_array_equal(x[NET_INPUTS.index("road")], ref["road"].numpy())
    r = m.repair(crowd, REPORT, plans, candidate=0)
    sc = m.score(crowd, REPORT, plans)
    want = choose_repair(sc.classes, sc.p_critical, m.planner_reward(crowd, plans), 0, sc.mask)
    assert (r.index, r.cls, r.reason) == (want.index, want.cls, want.reason) and r.index < 36
    with pytest.raises(ValueError, match=r"candidate: plan 38 is padding"):
        m.repair(crowd, REPORT, plans, candidate=38)


def test_a_bundle_that_does_not_match_its_weights_is_refused(trained, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(trained["bundle"], bad)
    info = json.loads((bad / MONITOR_JSON).read_text())
    info["hparams"]["net"]["d_model"] = 24
    (bad / MONITOR_JSON).write_text(json.dumps(info))
    with pytest.raises(BundleError, match="does not match its digest"):
        SparqMonitor.load(bad, backend="eager")
    info["digest"] = info_digest(info)  # digest recomputed: the weights still refuse it
    (bad / MONITOR_JSON).write_text(json.dumps(info))
    with pytest.raises(BundleError, match="does not describe the weights"):
        SparqMonitor.load(bad, backend="eager")
    shutil.copy(trained["bundle"] / MONITOR_JSON, bad / MONITOR_JSON)
    with open(bad / ONNX_FILE, "ab") as f:
        f.write(b"\0")
    with pytest.raises(BundleError, match="model.onnx does not match monitor.json"):
        SparqMonitor.load(bad, backend="onnx")
    with pytest.raises(BundleError, match="needs an exported bundle"):
        SparqMonitor.load(trained["ckpt"], backend="pt2")


def test_bundle_loads_and_scores_in_a_fresh_process(trained, monitors, tmp_path):
    scene, plans = road_scene(), fan_of_plans(8.0, 40)
    scene.save(tmp_path / "scene.npz")
    np.save(tmp_path / "traj.npy", plans.traj)
    script = f"""
import sys, numpy as np
from sparq.monitor import SparqMonitor
from sparq.scene.model import Scene
m = SparqMonitor.load({str(trained['bundle'])!r}, backend=sys.argv[1], threads=1)
s = m.score(Scene.load('scene.npz'), {REPORT.tolist()!r}, np.load('traj.npy'))
assert not any(k.split('.')[0] in ('lightning', 'hydra', 'webdataset') for k in sys.modules), 'training imports'
np.save('probs.npy', s.probs)
"""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    here = monitors["eager"].score(scene, REPORT, plans)
    for backend in ("pt2", "onnx"):
        subprocess.run([sys.executable, "-c", script, backend], cwd=tmp_path, env=env, check=True, timeout=300)
        np.testing.assert_allclose(np.load(tmp_path / "probs.npy"), here.probs, atol=1e-4)


def test_export_entry_point_config_composes():
    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=str(REPO / "conf")):
        cfg = compose("export", overrides=["ckpt_path=a.ckpt", "out_dir=b"])
    assert cfg.export.parity_tolerance == pytest.approx(1e-4) and cfg.data_dir is None


def test_a_mistyped_monitor_key_is_refused_with_its_full_path(monkeypatch):
    """In conf/monitor/default.yaml or given to load: an unknown key is refused, named."""
    from omegaconf import OmegaConf

    import sparq.monitor.monitor as mm
    from sparq.config import ConfigError, load_conf

    with pytest.raises(ConfigError, match=r"^monitor.threadz: unknown key"):
        mm.monitor_config(threadz=2)
    shipped = load_conf("monitor/default")
    monkeypatch.setattr(mm, "load_conf", lambda name: OmegaConf.merge(shipped, {"backendx": "onnx"}))
    with pytest.raises(ConfigError, match=r"^monitor.backendx: unknown key"):
        mm.monitor_config()


def test_repair_without_planner_reward_ranks_by_the_planners_labels(monitors):
    """Two plans predicted Safe, the candidate not: without ``planner_reward`` the monitor must
    take the planner's own ranking (the rule-hierarchy reward on the perceived scene), here
    against the lower Critical probability, which would pick the other plan."""
    from sparq.monitor.monitor import PlanScores
    from sparq.planning.labeller import Labeller

    m = monitors["eager"]
    scene, plans = road_scene(), fan_of_plans(8.0, 40)
    reward = Labeller(scene, plans).labels().reward
    hi, lo = int(np.argmax(reward)), int(np.argmin(reward))
    cand = next(i for i in range(40) if i not in (hi, lo))
    assert reward[hi] > reward[lo] + 1e-6
    classes = np.full(40, 2)
    classes[[hi, lo]] = 0
    pc = np.full(40, 0.9, np.float32)
    pc[hi], pc[lo] = 0.4, 0.1  # the least Critical-looking Safe plan is the planner's worst
    probs = np.stack([1 - pc, np.zeros_like(pc), pc], axis=1)
    scores = PlanScores(probs=probs, classes=classes, mask=np.ones(40, bool))
    r = m.repair(scene, REPORT, plans, cand, scores=scores)
    assert (r.index, r.reason) == (hi, "safe_alternative")
    r = m.repair(scene, REPORT, plans, cand, planner_reward=-reward, scores=scores)  # a caller's own ranking wins
    assert r.index == lo
