"""Dataset generation end to end: contents, determinism, resume after SIGKILL, multi-job runs."""

import collections
import hashlib
import json
import os
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from sparq.config import CONF_DIR, ConfigError, load_conf
from sparq.dataset.generate import generate, plan_shards
from sparq.dataset.manifest import shard_paths
from sparq.dataset.manifest import iter_shard
from sparq.failures import BRANCH_MISSED_AGENT, BRANCH_NOT_NEARBY
from sparq.planning import reference
from sparq.planning.labeller import LabellerConfig
from sparq.planning.reward import classify, reward

REPO = Path(__file__).resolve().parents[1]


def make_cfg(out_dir, *overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("generate", overrides=[f"out_dir={out_dir}", "dataset.progress=false", *overrides])


SMALL = ("dataset.num_scenes=12", "dataset.failures_per_scene=3", "dataset.scenes_per_shard=2")


def digests(out_dir: Path) -> dict[str, str]:
    """sha256 of every tar member of every shard, keyed by split/shard/member."""
    out = {}
    for tar in sorted(out_dir.glob("*/*.tar")):
        with tarfile.open(tar) as tf:
            for m in tf.getmembers():
                out[f"{tar.parent.name}/{tar.name}/{m.name}"] = hashlib.sha256(tf.extractfile(m).read()).hexdigest()
    return out


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    generate(make_cfg(out, *SMALL))
    return out


def test_dataset_contents_are_consistent(small_dataset):
    out = small_dataset
    m = json.loads((out / "manifest.json").read_text())
    assert m["splits"]["train"]["groups"] + m["splits"]["val"]["groups"] + m["splits"]["test"]["groups"] == 12
    assert m["stats"]["samples"] == 36
    rcfg = LabellerConfig.from_conf().reward
    seen: dict[str, str] = {}
    for split in ("train", "val", "test"):
        for path in shard_paths(out, split):
            for g in iter_shard(path):
                assert g.key not in seen, f"scene {g.key} in {seen.get(g.key)} and {split}"
                seen[g.key] = split
                lab = g.labels
                # reward from stored robustness, class from stored reward, by the plain reference
                # (loops over the rules and thresholds), exactly what is stored
                np.testing.assert_array_equal(
                    reference.reward(lab["robustness"].astype(np.float64), rcfg).astype(np.float32), lab["reward"])
                np.testing.assert_array_equal(reference.classify(lab["reward"].astype(np.float64), rcfg), lab["cls"])
                for k in range(g.num_failures):
                    rp = np.where(g.plans.mask, lab["reward_perceived"][k], -np.inf)
                    assert lab["candidate"][k] == int(np.argmax(rp))
                    if lab["branch"][k] == BRANCH_NOT_NEARBY:
                        # the monitor flags an already perceived agent: labels equal those without failure
                        np.testing.assert_array_equal(lab["reward"][k], lab["reward_perceived"][k])
                    if lab["branch"][k] == BRANCH_MISSED_AGENT:
                        assert g.perceived_scene(k).num_agents == g.scene.num_agents - 1
                assert g.plans.traj.shape == (256, 51, 6) and g.plans.mask.sum() >= 1
    assert len(seen) == 12


def test_stored_samples_relabel_from_their_seed(small_dataset):
    """Every stored group rebuilt from its provenance: the scene from its seed, the tree, the
    failure (the removed agent is ``failure_agent``, its state is the stored ``failure``), and the
    labels on the monitored scene recomputed -- by the one-shot labeller (the generator relabels
    incrementally) and by the reference on a subset of plans -- against the stored robustness,
    reward, class and candidate."""
    from hydra.utils import instantiate

    from sparq.failures import BRANCH_NO_AGENTS
    from sparq.planning.labeller import label_plans
    from sparq.planning.reference_predict import reference_predict
    from sparq.planning.tree import TreeConfig, build_tree

    cfg = make_cfg(small_dataset, *SMALL)
    source = instantiate(cfg.generator)
    lcfg = LabellerConfig.from_conf(cfg.planner.rules, cfg.planner.predictor)
    tcfg = TreeConfig.from_conf(cfg.planner.tree)
    tol = reference.fast_path_tolerance(lcfg.rules) + 1e-4  # + float32 storage
    branches = set()
    for split in ("train", "val", "test"):
        for path in shard_paths(small_dataset, split):
            for g in iter_shard(path):
                scene = source.scene(int(g.meta["seed"])).to_ego_frame()
                assert scene.equals(g.scene), g.key
                plans = build_tree(scene, tcfg).as_plans()
                np.testing.assert_array_equal(plans.traj.astype(np.float32), g.plans.traj)
                np.testing.assert_array_equal(plans.mask, g.plans.mask)
                lab = g.labels
                for k in range(g.num_failures):
                    branch, j, f = int(lab["branch"][k]), int(lab["failure_agent"][k]), lab["failure"][k]
                    branches.add(branch)
                    if branch == BRANCH_NO_AGENTS:
                        assert scene.num_agents == 0 and j == -1 and f[7] == 1.0
                    else:
                        st = scene.agents[j, -1]
                        want = [st[0], st[1], st[2], np.hypot(st[3], st[4]), st[5], st[6], scene.agents_type[j], 1.0]
                        np.testing.assert_array_equal(f, np.float32(want))
                    if branch == BRANCH_MISSED_AGENT:
                        perceived, monitored = scene.remove_agent(j), scene
                        assert scene.agents_valid[j, -1]
                        np.testing.assert_array_equal(np.delete(scene.agents_id, j), perceived.agents_id)
                    else:
                        perceived = scene
                        if branch == BRANCH_NO_AGENTS:  # a random plausible vehicle, moving along its heading
                            x, y, h, v, length, width = (float(a) for a in f[:6])
                            added = np.array([x, y, h, v * np.cos(h), v * np.sin(h), length, width])
                            monitored = scene.add_agent(added, int(f[6]))
                        else:
                            monitored = scene.add_agent(scene.agents[j], int(scene.agents_type[j]))
                    full = label_plans(monitored, plans, lcfg)
                    np.testing.assert_allclose(full.robustness, lab["robustness"][k], atol=1e-5, rtol=0)
                    np.testing.assert_array_equal(full.cls, lab["cls"][k])
                    np.testing.assert_allclose(full.reward, lab["reward"][k], atol=1e-3, rtol=0)
                    seen = label_plans(perceived, plans, lcfg)
                    assert seen.candidate == int(lab["candidate"][k])
                    np.testing.assert_allclose(seen.reward, lab["reward_perceived"][k], atol=1e-3, rtol=0)
                    # the reference on the candidate and a few other valid plans
                    rng = np.random.default_rng(k)
                    pick = np.union1d(rng.choice(np.flatnonzero(plans.mask), 8), [int(lab["candidate"][k])])
                    ref = reference.label_plans(monitored, plans.traj[pick],
                                                reference_predict(monitored, lcfg.predictor), lcfg.rules, lcfg.reward)
                    assert (np.abs(ref.robustness - lab["robustness"][k][pick]) <= tol).all(), g.key
    assert {BRANCH_MISSED_AGENT, BRANCH_NOT_NEARBY} <= branches


def test_same_config_and_seed_give_identical_shards(small_dataset, tmp_path):
    generate(make_cfg(tmp_path, *SMALL))
    assert digests(tmp_path) == digests(small_dataset)
    # Resuming a complete dataset writes nothing.
    summary = generate(make_cfg(tmp_path, *SMALL))
    assert summary["written"] == 0 and summary["skipped"] == len(plan_shards(make_cfg(tmp_path, *SMALL).dataset))


def test_two_jobs_give_the_same_dataset_as_one(small_dataset, tmp_path):
    for job in (1, 0):
        generate(make_cfg(tmp_path, *SMALL, f"dataset.job={job}", "dataset.num_jobs=2"))
    assert digests(tmp_path) == digests(small_dataset)
    a = json.loads((tmp_path / "manifest.json").read_text())
    b = json.loads((small_dataset / "manifest.json").read_text())
    assert a["shards"] == b["shards"] and a["stats"] == b["stats"]


def test_joblib_multirun_two_jobs(small_dataset, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    subprocess.run([sys.executable, str(REPO / "generate.py"), "-m", "dataset.job=0,1", "dataset.num_jobs=2",
                    "hydra/launcher=joblib", f"out_dir={tmp_path / 'ds'}", "dataset.progress=false",
                    f"hydra.sweep.dir={tmp_path / 'sweep'}", *SMALL],
                   check=True, env=env, cwd=tmp_path, capture_output=True, timeout=300)
    assert digests(tmp_path / "ds") == digests(small_dataset)
    assert (tmp_path / "ds" / "manifest.json").is_file()


def test_sigkill_mid_run_then_resume_gives_the_uninterrupted_dataset(small_dataset, tmp_path):
    out = tmp_path / "ds"
    cmd = [sys.executable, str(REPO / "generate.py"), f"out_dir={out}", "dataset.progress=false",
           f"hydra.run.dir={tmp_path / 'run'}", *SMALL]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(list(out.glob("*/*.tar"))) < 2:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finals = list(out.glob("*/*.tar"))
    assert 0 < len(finals) < len(list(small_dataset.glob("*/*.tar"))), "kill landed outside the run"
    for tar in finals:  # every shard under a final name is complete and readable
        assert tar.with_suffix(".json").is_file()
        list(iter_shard(tar))
    subprocess.run(cmd, cwd=tmp_path, check=True, capture_output=True, timeout=300)
    assert digests(out) == digests(small_dataset)
    assert not [p for p in out.glob("*/.*") if p.name.endswith(".partial")]  # leftovers cleaned


def test_resuming_with_another_config_is_refused_and_leaves_the_shards(small_dataset, tmp_path):
    import shutil
    out = tmp_path / "ds"
    shutil.copytree(small_dataset, out)
    before = digests(out)
    with pytest.raises(ConfigError, match=r"planner\.rules\.progression\.clip: 40\.0 -> 20\.0"):
        generate(make_cfg(out, *SMALL, "planner.rules.progression.clip=20.0"))
    assert digests(out) == before
    generate(make_cfg(out, *SMALL))  # the same config resumes (nothing left to do)
    assert digests(out) == before
    (out / "jobs" / "config.yaml").write_text("dataset: [unclosed\n")
    with pytest.raises(ConfigError, match="cannot read the recorded dataset config"):
        generate(make_cfg(out, *SMALL))
    assert digests(out) == before


@pytest.mark.parametrize("override,key", [("dataset.num_scenes=0", "num_scenes"),
                                          ("dataset.failures_per_scene=0", "failures_per_scene"),
                                          ("dataset.job=2", "dataset.job"),
                                          ("dataset.splits.train=0.5", "dataset.splits")])
def test_bad_dataset_config_names_the_key(tmp_path, override, key):
    with pytest.raises(ConfigError, match=key):
        generate(make_cfg(tmp_path, *SMALL, override))


def test_paper_dataset_config_composes(tmp_path):
    cfg = make_cfg(tmp_path, "+dataset=paper")
    sets = {s.name: (s.num_scenes, s.failures_per_scene) for s in
            __import__("sparq.dataset.generate", fromlist=["set_specs"]).set_specs(cfg.dataset)}
    assert sets == {"multi": (60000, 25), "single": (60000, 1)}
    total = sum(n * k for n, k in sets.values())
    assert total == 1_560_000


def check_label_signal(out: Path, min_missed_not_safe: float) -> dict:
    m = json.loads((out / "manifest.json").read_text())
    st = m["stats"]
    shares = np.array(st["class_counts"]) / sum(st["class_counts"])
    assert shares.min() >= 0.05, shares
    b = st["branch_candidate_class_counts"]
    not_safe = {k: 1 - v[0] / sum(v) for k, v in b.items() if sum(v)}
    assert not_safe["missed_agent"] >= min_missed_not_safe, not_safe
    assert not_safe["missed_agent"] > not_safe["not_nearby"], not_safe
    # branch shares: p_near of samples anchor on an agent; branch 3 needs an agent within r_near
    n = st["branch_samples"]
    assert n["missed_agent"] + n["not_nearby"] + n["no_agents"] + n.get("false_report", 0) == st["samples"]
    return {"class_shares": shares.tolist(), "candidate_not_safe": not_safe}


def test_labels_carry_signal_small(tmp_path):
    generate(make_cfg(tmp_path, "dataset.num_scenes=120", "dataset.failures_per_scene=25",
                      "dataset.scenes_per_shard=30"))
    check_label_signal(tmp_path, 0.03)


@pytest.fixture(scope="module")
def dataset_2000(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds2000")
    generate(make_cfg(out, "dataset.num_scenes=2000", "dataset.failures_per_scene=25", "dataset.scenes_per_shard=50"))
    return out


@pytest.mark.slow
def test_dataset_2000_scenes_reads_back_consistently(dataset_2000):
    """The issue's check: 2 000 scenes x 25 failures, read back in full."""
    rcfg = LabellerConfig.from_conf().reward
    seen = {}
    branches = []
    for split in ("train", "val", "test"):
        for path in shard_paths(dataset_2000, split):
            for g in iter_shard(path):
                assert g.key not in seen
                seen[g.key] = split
                lab = g.labels
                np.testing.assert_array_equal(reward(lab["robustness"].astype(np.float64), rcfg).astype(np.float32),
                                              lab["reward"])
                np.testing.assert_array_equal(classify(lab["reward"].astype(np.float64), rcfg), lab["cls"])
                rp = np.where(g.plans.mask[None], lab["reward_perceived"], -np.inf)
                np.testing.assert_array_equal(lab["candidate"], np.argmax(rp, axis=1))
                branches.extend(lab["branch"].tolist())
    assert len(seen) == 2000
    check_label_signal(dataset_2000, 0.03)
    # p_near of the monitor positions anchor on an agent; the rest (far) rarely hit one.
    share3 = np.mean(np.array(branches) == BRANCH_MISSED_AGENT)
    fc = load_conf("failure/paper")  # p_near x P(the anchor within r_near); far hits add a little
    expected = fc.p_near * (1 - np.exp(-fc.r_near ** 2 / (2 * fc.sigma_near ** 2)))
    assert expected - 0.01 < share3 < expected + 0.05, share3


@pytest.mark.slow
def test_dataset_2000_missed_agents_compromise_the_candidate_often(dataset_2000):
    check_label_signal(dataset_2000, 0.10)


def test_real_logs_are_a_finite_scene_source(scenarionet_dir):
    from sparq.scenes import FiniteSceneSource
    from sparq.scenes.scenarionet import ScenarioNetSource

    real = ScenarioNetSource.from_conf(load_conf("generator/scenarionet", paths=[str(scenarionet_dir)]))
    assert isinstance(real, FiniteSceneSource) and len(real.split_groups()) == len(real)


def test_scene_sources_follow_the_protocols_and_finite_ones_give_split_groups():
    from sparq.dataset.generate import fit_to_source
    from sparq.scenes import FiniteSceneSource, SceneSource
    from sparq.scenes.synthetic import SyntheticSource

    synthetic = SyntheticSource.from_conf(load_conf("generator/synthetic"))
    assert isinstance(synthetic, SceneSource) and not isinstance(synthetic, FiniteSceneSource)

    class Logs:  # a finite source of five scenes cut from two logs
        def scene(self, seed):
            raise NotImplementedError

        def scenes(self, seed):
            raise NotImplementedError

        def __len__(self):
            return 5

        def split_groups(self):
            return np.array([0, 0, 0, 1, 1])

    cfg = load_conf("generate")
    cfg.dataset.num_scenes = None
    fitted, groups = fit_to_source(cfg, Logs())
    assert fitted.dataset.num_scenes == 5 and groups.tolist() == [0, 0, 0, 1, 1]
    assert fit_to_source(cfg, synthetic) == (cfg, None)

def _groups(out: Path) -> dict[str, list]:
    return {split: [g for p in shard_paths(out, split) for g in iter_shard(p)] for split in ("train", "val", "test")}


def test_scenarionet_generation_uses_every_scene_once_split_by_log(scenarionet_dir, tmp_path):
    """Real logs end to end: ``num_scenes: null`` takes every scene of the source, scene ``i`` is
    built from seed ``i``, and all scenes cut from one log land in one split."""
    from hydra.utils import instantiate

    over = ("generator=scenarionet", f"generator.paths=[{scenarionet_dir}]", "generator.stride=40",
            "dataset.num_scenes=null", "dataset.failures_per_scene=1", "dataset.scenes_per_shard=4",
            "dataset.splits={train: 0.6, val: 0.2, test: 0.2}")
    cfg = make_cfg(tmp_path, *over)
    source = instantiate(cfg.generator)
    n, logs = len(source), source.split_groups()
    assert n == 25 and len(set(logs.tolist())) == 5
    generate(cfg)
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert sum(m["splits"][s]["groups"] for s in ("train", "val", "test")) == n
    groups = _groups(tmp_path)
    split_of_log: dict[int, str] = {}
    indices = []
    for split, gs in groups.items():
        for g in gs:
            i = int(g.meta["scene_index"])
            indices.append(i)
            assert int(g.meta["seed"]) == i  # a finite source is indexed directly
            assert g.scene.equals(source.scene(i).to_ego_frame()), g.key
            assert g.meta["log_id"] == g.scene.log_id
            assert split_of_log.setdefault(int(logs[i]), split) == split, f"log {logs[i]} in two splits"
    assert sorted(indices) == list(range(n))
    assert sorted(collections.Counter(split_of_log.values()).values()) == [1, 1, 3]  # 3 / 1 / 1 logs
    with pytest.raises(ConfigError, match="dataset.num_scenes: 26 requested but the source has only 25"):
        generate(make_cfg(tmp_path / "more", *over[:-4], "dataset.num_scenes=26"))
    with pytest.raises(ConfigError, match="dataset.sets"):
        generate(make_cfg(tmp_path / "sets", *over, "dataset.sets=[{name: a, num_scenes: 2, failures_per_scene: 1}]"))


def test_several_sets_are_generated_each_with_its_scenes_failures_and_seeds(tmp_path):
    from sparq.dataset.generate import scene_seed, set_specs

    sets = "dataset.sets=[{name: multi, num_scenes: 4, failures_per_scene: 3}, {name: single, num_scenes: 5, failures_per_scene: 1}]"
    cfg = make_cfg(tmp_path, sets, "dataset.scenes_per_shard=2", "dataset.splits={train: 0.6, val: 0.2, test: 0.2}")
    generate(cfg)
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert m["stats"]["samples"] == 4 * 3 + 5 * 1
    found: dict[str, list] = {"multi": [], "single": []}
    for gs in _groups(tmp_path).values():
        for g in gs:
            found[g.meta["set"]].append(g)
            assert g.key == f"{g.meta['set']}-{int(g.meta['scene_index']):07d}"
    spec = {s.name: s for s in set_specs(cfg.dataset)}
    for name, n, k in (("multi", 4, 3), ("single", 5, 1)):
        assert sorted(int(g.meta["scene_index"]) for g in found[name]) == list(range(n))
        assert all(g.num_failures == k for g in found[name])
        for g in found[name]:  # each set draws its own scenes: seeds depend on the set's name
            assert int(g.meta["seed"]) == scene_seed(cfg.dataset, spec[name], int(g.meta["scene_index"]))
    seeds = {name: {int(g.meta["seed"]) for g in gs} for name, gs in found.items()}
    assert not seeds["multi"] & seeds["single"]
    assert {tar.name.split("-")[0] for tar in tmp_path.glob("*/*.tar")} == {"multi", "single"}


def test_dataset_report_command_recounts_the_shards(small_dataset, tmp_path):
    """``python -m sparq.dataset.report DIR``: the JSON's shares equal counts taken from the shards
    themselves, and the figures are written as readable images."""
    from PIL import Image

    r = subprocess.run([sys.executable, "-m", "sparq.dataset.report", str(small_dataset), "--samples", "2",
                        "--images-dir", str(tmp_path)], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    data = json.loads((tmp_path / "report.json").read_text())
    cls_all, cls_cand, violations, plans, samples = np.zeros(3), np.zeros(3), np.zeros(7), 0, 0
    branch = collections.Counter()
    for split in ("train", "val", "test"):
        for path in shard_paths(small_dataset, split):
            for g in iter_shard(path):
                lab, mask = g.labels, g.plans.mask
                for k in range(g.num_failures):
                    cls_all += np.bincount(lab["cls"][k][mask], minlength=3)
                    cls_cand[lab["cls"][k][lab["candidate"][k]]] += 1
                    violations += (lab["robustness"][k][mask] <= 0).sum(axis=0)
                    plans += int(mask.sum())
                    samples += 1
                    branch[int(lab["branch"][k])] += 1
    names = ("Safe", "Risky", "Critical")
    assert data["samples"] == samples == 36 and data["plans"] == plans
    for i, c in enumerate(names):
        assert data["class_shares"][c] == pytest.approx(cls_all[i] / plans)
        assert data["candidate_class_shares"][c] == pytest.approx(cls_cand[i] / samples)
    assert data["rule_violation_rates"]["collision"] == pytest.approx(violations[0] / plans)
    assert data["rule_violation_rates"]["progression"] == pytest.approx(violations[4] / plans)
    assert data["branch_samples"]["missed_agent"] == branch[BRANCH_MISSED_AGENT]
    for name, size in (("report.png", (1000, 300)), ("samples.png", (600, 300))):
        with Image.open(tmp_path / name) as im:
            im.verify()
        with Image.open(tmp_path / name) as im:
            assert im.size[0] >= size[0] and im.size[1] >= size[1], (name, im.size)
            assert len(set(im.convert("L").getdata())) > 20  # something was drawn
    assert f"json: {tmp_path / 'report.json'}" in r.stdout


def test_a_calib_split_is_carved_out_without_moving_the_other_splits(tmp_path):
    """``dataset.splits.calib`` (scenes used neither for training nor for choosing the
    checkpoint): disjoint from the others; left out or 0, the splits are those of a config
    without it; a dataset with one lists it in its manifest."""
    from sparq.dataset.generate import SetSpec, split_scenes

    base = make_cfg(tmp_path, "dataset.num_scenes=200")
    s = SetSpec(name="main", num_scenes=200, failures_per_scene=1)
    plain = split_scenes(base.dataset, s)
    old = make_cfg(tmp_path, "dataset.num_scenes=200").dataset  # a config from before the calib split
    from omegaconf import open_dict
    with open_dict(old):
        del old.splits["calib"]
    zero = split_scenes(old, s)
    assert all(np.array_equal(plain[k], zero[k]) for k in plain) and len(plain["calib"]) == 0
    cal = split_scenes(make_cfg(tmp_path, "dataset.num_scenes=200",
                                "dataset.splits={train: 0.6, val: 0.1, calib: 0.2, test: 0.1}").dataset, s)
    assert {k: len(v) for k, v in cal.items()} == {"train": 120, "val": 20, "calib": 40, "test": 20}
    every = np.concatenate(list(cal.values()))
    assert len(np.unique(every)) == 200
    out = tmp_path / "ds"
    generate(make_cfg(out, "dataset.num_scenes=10", "dataset.failures_per_scene=1", "dataset.scenes_per_shard=2",
                      "dataset.splits={train: 0.4, val: 0.2, calib: 0.2, test: 0.2}"))
    m = json.loads((out / "manifest.json").read_text())
    assert m["splits"]["calib"]["groups"] == 2 and len(_groups_of(out, "calib")) == 2


def _groups_of(out: Path, split: str) -> list:
    return [g for p in shard_paths(out, split) for g in iter_shard(p)]


def test_a_dataset_recorded_before_the_calib_split_still_resumes(tmp_path):
    """A recorded config without ``dataset.splits.calib`` (datasets made before it existed) is
    the same dataset as one with ``calib: 0``; any other calib fraction is refused."""
    from omegaconf import OmegaConf, open_dict

    from sparq.dataset.generate import claim_out_dir
    from sparq.dataset.provenance import without_job_keys

    cfg = make_cfg(tmp_path, "dataset.num_scenes=10")
    old = without_job_keys(cfg)
    with open_dict(old):
        del old.dataset.splits["calib"]
    (tmp_path / "jobs").mkdir()
    (tmp_path / "jobs" / "config.yaml").write_text(OmegaConf.to_yaml(old))
    claim_out_dir(tmp_path, cfg)  # the same dataset
    with pytest.raises(ConfigError, match=r"dataset\.splits\.calib: 0\.0 -> 0\.2"):
        claim_out_dir(tmp_path, make_cfg(tmp_path, "dataset.num_scenes=10", "dataset.splits.train=0.7",
                                         "dataset.splits.calib=0.2"))
