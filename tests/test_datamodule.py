"""The shard DataModule: epoch lengths per rank, exactly-once evaluation, plan subsampling."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from model_data import write_dataset

from datamodules import SparqDataModule
from sparq.config import ConfigError, load_conf
from sparq.dataset.manifest import iter_dataset
from sparq.models.features import FeatureConfig
from sparq.dataset.manifest import shard_paths

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    # 5 val shards of 2 groups: more shards than workers, an uneven split over ranks
    return write_dataset(tmp_path_factory.mktemp("toy"), {"train": 8, "val": 10, "test": 4},
                         groups_per_shard=2, failures=3, num_plans=48)


def dm(dataset, **kw) -> SparqDataModule:
    args = dict(features=load_conf("model/features/default"), batch_size=4, num_workers=0,
                train_batches_per_epoch=5, plans_per_sample=16, shuffle_buffer=20)
    args.update(kw)
    return SparqDataModule(str(dataset), **args)


def all_keys(dataset, split):
    return Counter(f"{g.key}/{k}" for g in iter_dataset(shard_paths(dataset, split)) for k in range(g.num_failures))


def test_training_epoch_has_the_configured_number_of_batches(dataset):
    loader = dm(dataset).train_dataloader()
    assert len(loader) == 5
    for _ in range(2):  # every epoch, the stream being endless (resampled shards)
        batches = list(loader)
        assert len(batches) == 5
        assert all(b["plans"].shape[:2] == (4, 16) for b in batches)


def test_epoch_length_defaults_to_one_pass_shared_by_the_ranks(dataset):
    d = dm(dataset, train_batches_per_epoch=None)
    assert d.num_samples("train") == 24
    assert d.batches_per_epoch(world_size=1) == 6
    assert d.batches_per_epoch(world_size=2) == 3
    assert d.batches_per_epoch(world_size=5) == 2


def test_subsampled_plans_keep_the_candidate_with_its_label(dataset):
    groups = {g.key: g for g in iter_dataset(shard_paths(dataset, "train"))}
    for b in dm(dataset, train_batches_per_epoch=3).train_dataloader():
        assert (b["candidate"] == 0).all()
        for i, key in enumerate(b["key"]):
            gkey, k = key.split("/")
            g = groups[gkey]
            cand = int(g.labels["candidate"][int(k)])
            assert b["cls"][i, 0] == int(g.labels["cls"][int(k), cand])
            assert b["plans_mask"][i].sum() == min(16, g.plans.mask.sum())


def test_subsampled_plans_carry_their_own_labels(dataset):
    """Every kept plan (not only the candidate) is a distinct valid plan of the group, found by its
    features among all of the group's plans, with that plan's stored class and reward."""
    from sparq.models.features import build_features

    groups = {g.key: g for g in iter_dataset(shard_paths(dataset, "train"))}
    fcfg = FeatureConfig.from_conf(load_conf("model/features/default"))
    checked = 0
    for b in dm(dataset, train_batches_per_epoch=3).train_dataloader():
        for i, key in enumerate(b["key"]):
            gkey, k = key.split("/")
            g, k = groups[gkey], int(k)
            full = build_features(g.perceived_scene(k), g.labels["failure"][k], g.plans, fcfg)["plans"]
            valid = np.flatnonzero(g.plans.mask)
            rows = []
            for j in np.flatnonzero(b["plans_mask"][i].numpy()):
                hit = [n for n in valid if np.array_equal(full[n], b["plans"][i, j].numpy())]
                assert len(hit) == 1, (key, j)
                n = hit[0]
                rows.append(n)
                assert b["cls"][i, j] == int(g.labels["cls"][k, n])
                assert float(b["reward"][i, j]) == float(g.labels["reward"][k, n])
                checked += 1
            assert len(set(rows)) == len(rows) and rows[0] == int(g.labels["candidate"][k])
    assert checked > 3 * 4 * 10  # most of the kept plans are not the candidate


def test_agent_inputs_come_from_the_perceived_scene(dataset):
    """The missed agent (branch 3) is absent from the agent inputs; every other agent is there."""
    from sparq.failures import BRANCH_MISSED_AGENT

    groups = {g.key: g for g in iter_dataset(shard_paths(dataset, "val"))}
    fcfg = FeatureConfig.from_conf(load_conf("model/features/default"))
    missed = 0
    for b in dm(dataset).val_dataloader():
        for i, key in enumerate(b["key"]):
            gkey, k = key.split("/")
            g, k = groups[gkey], int(k)
            seen = b["agents_mask"][i, :, -1].numpy()
            xy = b["agents"][i, seen, -1, :2].numpy() * fcfg.position_scale  # ego frame = scene frame here
            expected = g.scene.agents[:, -1, :2]
            if int(g.labels["branch"][k]) == BRANCH_MISSED_AGENT:
                j = int(g.labels["failure_agent"][k])
                assert not np.any(np.all(np.abs(xy - expected[j]) < 1e-3, axis=1)), key
                expected = np.delete(expected, j, axis=0)
                missed += 1
            assert len(xy) == len(expected), key
            for p in expected:
                assert np.any(np.all(np.abs(xy - p) < 1e-3, axis=1)), key
    assert missed >= 5


def test_subsampling_pads_when_a_scene_has_few_plans(dataset):
    d = dm(dataset, plans_per_sample=60, train_batches_per_epoch=1)
    b = next(iter(d.train_dataloader()))
    assert b["plans"].shape[1] == 60
    assert (b["plans_mask"].sum(1) <= 48).all()
    assert not b["plans"][~b["plans_mask"]].any()


@pytest.mark.parametrize("workers", [0, 2])
def test_validation_reads_every_sample_exactly_once(dataset, workers):
    d = dm(dataset, num_workers=workers, eval_batch_size=4)
    for split, loader in (("val", d.val_dataloader()), ("test", d.test_dataloader())):
        got = Counter(k for b in loader for k in b["key"])
        assert got == all_keys(dataset, split)
        # every plan is evaluated (no subsampling), with its stored label
    b = next(iter(d.val_dataloader()))
    assert b["plans"].shape[1] == 48


def test_ranks_get_equal_training_epochs_and_disjoint_validation(dataset, monkeypatch):
    """Two ranks as webdataset sees them (RANK / WORLD_SIZE): the DDP contract without DDP."""
    expected = all_keys(dataset, "val")
    seen, per_rank = [], []
    for rank in (0, 1):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("WORLD_SIZE", "2")
        d = dm(dataset, train_batches_per_epoch=4)
        per_rank.append(len(list(d.train_dataloader())))
        seen.append(Counter(k for b in d.val_dataloader() for k in b["key"]))
    assert per_rank == [4, 4]
    assert sum(seen[0].values()) != sum(seen[1].values())  # 5 shards over 2 ranks: uneven, and fine
    assert not set(seen[0]) & set(seen[1])
    assert seen[0] + seen[1] == expected


def test_targets_follow_the_stored_labels(dataset):
    groups = {g.key: g for g in iter_dataset(shard_paths(dataset, "test"))}
    for b in dm(dataset).test_dataloader():
        for i, key in enumerate(b["key"]):
            gkey, k = key.split("/")
            g = groups[gkey]
            np.testing.assert_array_equal(b["cls"][i].numpy(), g.labels["cls"][int(k)])
            assert int(b["candidate"][i]) == int(g.labels["candidate"][int(k)])
            np.testing.assert_array_equal(b["plans_mask"][i].numpy(), g.plans.mask)


def test_reading_works_with_wds_secure(dataset):
    code = ("import webdataset.utils as u; assert u.enforce_security\n"
            "from datamodules import SparqDataModule\n"
            "from sparq.config import load_conf\n"
            f"d = SparqDataModule({str(dataset)!r}, load_conf('model/features/default'), batch_size=4,"
            " num_workers=0, train_batches_per_epoch=2)\n"
            "print(sum(len(b['key']) for b in d.val_dataloader()), len(list(d.train_dataloader())))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, env={"WDS_SECURE": "1", "PATH": "/usr/bin"},
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [str(sum(all_keys(dataset, "val").values())), "2"]


def test_train_shards_keeps_the_first_shards_and_refuses_more_than_there_are(dataset):
    d = dm(dataset, train_batches_per_epoch=None, train_shards=2)
    assert d.shards("train") == [str(p) for p in shard_paths(dataset, "train")[:2]]
    assert d.num_samples("train") == 2 * 2 * 3  # 2 shards x 2 groups x 3 failures
    seen = {k.split("/")[0] for b in d.train_dataloader() for k in b["key"]}
    assert seen <= {g.key for g in iter_dataset(shard_paths(dataset, "train")[:2])}
    assert d.num_samples("val") == dm(dataset).num_samples("val")  # validation untouched
    with pytest.raises(ConfigError, match="data.train_shards: 5 shards of each set asked.*only 4 of set 'toy'"):
        dm(dataset, train_shards=5).train_dataloader()


@pytest.fixture(scope="module")
def two_sets(tmp_path_factory):
    """Test shards of two sets, interleaved in the manifest (as multi and single are not)."""
    out = write_dataset(tmp_path_factory.mktemp("sets"), {"train": 4, "val": 2, "test": 8},
                        groups_per_shard=2, failures=3, num_plans=24)
    manifest = json.loads((out / "manifest.json").read_text())
    tests = [e for e in manifest["shards"] if e["split"] == "test"]
    for i, e in enumerate(tests):
        e["set"] = "multi" if i % 2 == 0 else "single"
    (out / "manifest.json").write_text(json.dumps(manifest))
    return out, [str(out / e["path"]) for e in tests]


def test_test_shards_keep_the_first_shards_of_each_set(two_sets):
    out, paths = two_sets
    d = dm(out, test_shards=1)
    assert d.shards("test") == [paths[0], paths[1]]  # the first multi and the first single shard
    keys = Counter(k for b in d.test_dataloader() for k in b["key"])
    first = {g.key for g in iter_dataset([Path(p) for p in paths[:2]])}
    assert keys == Counter({k: 1 for k in all_keys(out, "test") if k.split("/")[0] in first})
    assert len(first) == 4  # every group of the two shards, every failure once
    assert len(dm(out, test_shards=2).shards("test")) == 4
    with pytest.raises(ConfigError, match="data.test_shards: 3 shards of each set.*only 2 of set 'multi'"):
        dm(out, test_shards=3).test_dataloader()


def test_test_failures_per_scene_keeps_the_first_failures_of_every_scene(dataset):
    keys = Counter(k for b in dm(dataset, test_failures_per_scene=2).test_dataloader() for k in b["key"])
    assert keys == Counter({k: 1 for k in all_keys(dataset, "test") if int(k.rsplit("/", 1)[1]) < 2})
    assert max(keys.values()) == 1 and len(keys) == 2 * 4  # 4 test scenes, exactly once each
    val = Counter(k for b in dm(dataset, test_failures_per_scene=1).val_dataloader() for k in b["key"])
    assert val == all_keys(dataset, "val")  # validation untouched
    with pytest.raises(ConfigError, match="data.test_failures_per_scene"):
        dm(dataset, test_failures_per_scene=0)


def test_invalid_settings_name_the_key(dataset):
    with pytest.raises(ConfigError, match="data.batch_size"):
        dm(dataset, batch_size=0)
    with pytest.raises(ConfigError, match="data.plans_per_sample"):
        dm(dataset, plans_per_sample=0)
    with pytest.raises(ConfigError, match="data.shardshuffle"):
        dm(dataset, shardshuffle=True)
    with pytest.raises(FileNotFoundError, match="manifest"):
        SparqDataModule(str(dataset / "nowhere"), load_conf("model/features/default")).train_dataloader()



def test_each_epoch_reshuffles_with_its_own_seed(dataset):
    """The training stream is a pure function of (seed, epoch, position): the same epoch twice
    gives the same batches, the next epoch another order (not the first epoch's replayed)."""
    loader = dm(dataset).train_dataloader()

    def keys(epoch: int) -> list[str]:
        loader.position = lambda: (epoch, 0)
        return [str(k) for b in loader for k in b["key"]]

    first, again, second = keys(0), keys(0), keys(1)
    assert first == again
    assert first != second and len(first) == len(second) == 20


@pytest.fixture(scope="module")
def second(tmp_path_factory):
    """Another toy dataset whose train groups have their own keys (indices 40-47; data.dir's end at 21)."""
    return write_dataset(tmp_path_factory.mktemp("toy2"), {"val": 40, "train": 8}, groups_per_shard=2, failures=3,
                         num_plans=48, seed=1)


def _source_of(key: str) -> int:
    return int(int(key.split("/")[0].split("-")[1]) >= 40)


def test_extra_train_datasets_give_their_share_of_the_training_samples(dataset, second):
    """``data.extra_train``: a dataset with ``share`` s gives s of the training samples (every
    sample of one dataset as likely as any other); validation and test stay data.dir's."""
    d = dm(dataset, extra_train=[{"dir": str(second), "share": 0.25}], train_batches_per_epoch=150)
    w, entries = np.array(d.train_weights()), d.entries("train")
    n = np.array([e["num_samples"] for e in entries])
    src = np.array([e["source"] for e in entries])
    assert len(entries) == 8 and (w * n)[src == 1].sum() / (w * n).sum() == pytest.approx(0.25)
    keys = [k for b in d.train_dataloader() for k in b["key"]]
    share = np.mean([_source_of(k) for k in keys])
    assert 0.12 < share < 0.38, share  # 600 samples from ~100 shard draws of 6
    assert {_source_of(k) for b in d.val_dataloader() for k in b["key"]} == {0}
    # without a share: in proportion to the samples (24 and 24 here)
    even = dm(dataset, extra_train=[{"dir": str(second), "split": "train"}])
    assert np.array(even.train_weights()) == pytest.approx(np.full(8, 1 / 8))
    assert dm(dataset).train_weights() is None  # no extra dataset: the stream of before


def test_extra_train_refuses_what_it_cannot_mix(dataset, second, tmp_path):
    bad = [({"dir": str(second), "share": 1.0}, "data.extra_train[0].share"),
           ({"dir": str(second), "share": 0.0}, "data.extra_train[0].share"),
           ({"dir": str(second), "weight": 0.2}, "data.extra_train[0].weight"),
           ({"split": "train"}, "data.extra_train[0].dir"),
           ({"dir": str(second), "split": "everything"}, "data.extra_train[0].split")]
    for item, key in bad:
        with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
            dm(dataset, extra_train=[item])
    with pytest.raises(ConfigError, match=r"data.extra_train.*shares sum to 1"):
        dm(dataset, extra_train=[{"dir": str(second), "share": 0.5}, {"dir": str(second), "share": 0.5}])
    with pytest.raises(ConfigError, match=r"data.extra_train\[0\].share.*resampled"):
        dm(dataset, resampled=False, extra_train=[{"dir": str(second), "share": 0.5}])
    with pytest.raises(ConfigError, match=r"data.extra_train\[0\].dir.*no test shards"):
        dm(dataset, extra_train=[{"dir": str(second), "split": "test"}]).train_dataloader()
    with pytest.raises(ConfigError, match=r"data.extra_train\[0\].dir.*no manifest"):
        dm(dataset, extra_train=[{"dir": str(tmp_path / "nowhere")}]).train_dataloader()
    # samples labelled otherwise (here: other label futures) are refused naming the setting
    other = write_dataset(tmp_path / "other", {"train": 4}, groups_per_shard=2, failures=3, num_plans=48)
    m = json.loads((other / "manifest.json").read_text())
    m["config"] = {"labels": {"futures": "actual"}}
    (other / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ConfigError, match=r"data.extra_train\[0\].dir.*labels.futures = 'actual'"):
        dm(dataset, extra_train=[{"dir": str(other)}]).train_dataloader()
