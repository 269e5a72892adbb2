"""Shards: a shard written is a shard read back; corruption is reported with the path."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from sparq.dataset.schema import LABEL_ARRAYS, SampleError, decode_group, encode_group
from sparq.dataset.shards import ShardError, iter_shard, shard_complete, write_shard
from sparq.planning.plans import Plans
from sparq.scene import VEHICLE
from sparq.scenes.handmade import make_scene, straight_road


def fake_group(i: int, K: int = 3, N: int = 8):
    rng = np.random.default_rng(i)
    scene = make_scene(straight_road(2), (0, 0, 0, 10), agents=[((20 + i, 0, 0, 5), VEHICLE)]).to_ego_frame()
    traj = np.zeros((N, 51, 6))
    traj[:, :, 0] = np.linspace(0, 50, 51)
    plans = Plans(traj=traj, mask=np.arange(N) < N - 2)
    labels = {k: np.zeros((K, *[N if s == "N" else s for s in suf]), dtype=dt) for k, (dt, suf) in LABEL_ARRAYS.items()}
    labels["branch"][:] = 3
    labels["cls"][:] = rng.integers(0, 3, (K, N))
    labels["reward"][:] = rng.uniform(-1, 255, (K, N))
    return f"main-{i:07d}", scene, plans, labels, {"scene_index": i}


def write(path, n=4):
    groups = [fake_group(i) for i in range(n)]
    write_shard(path, (encode_group(*g) for g in groups), lambda: {"num_groups": n})
    return groups


def test_written_shard_reads_back_exactly(tmp_path):
    path = tmp_path / "train" / "main-000000.tar"
    groups = write(path)
    assert shard_complete(path)
    assert json.loads(path.with_suffix(".json").read_text()) == {"num_groups": 4}
    back = list(iter_shard(path))
    assert [g.key for g in back] == [g[0] for g in groups]
    for g, (key, scene, plans, labels, meta) in zip(back, groups):
        assert g.scene.equals(scene)
        np.testing.assert_array_equal(g.plans.traj, plans.traj.astype(np.float32))
        np.testing.assert_array_equal(g.plans.mask, plans.mask)
        for k in LABEL_ARRAYS:
            np.testing.assert_array_equal(g.labels[k], labels[k].astype(LABEL_ARRAYS[k][0]))
        assert g.meta["scene_index"] == meta["scene_index"]
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")]


def test_same_samples_give_identical_bytes(tmp_path):
    a, b = tmp_path / "a" / "x.tar", tmp_path / "b" / "x.tar"
    write(a)
    write(b)
    assert a.read_bytes() == b.read_bytes()


def test_secure_mode_decodes_every_member(tmp_path):
    path = tmp_path / "s.tar"
    write(path, n=2)
    code = (
        "import sys, webdataset as wds\n"
        "from sparq.dataset.schema import decode_group\n"
        f"ds = wds.WebDataset({str(path)!r}, shardshuffle=False).decode()\n"
        "n = sum(1 for s in ds if decode_group(s))\n"
        "print(n)\n")
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "WDS_SECURE": "1"},
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "2"


def test_truncated_shard_is_reported_with_its_path(tmp_path):
    path = tmp_path / "t.tar"
    write(path)
    data = path.read_bytes()
    bad = tmp_path / "truncated.tar"
    bad.write_bytes(data[: len(data) // 2 + 100])
    with pytest.raises(ShardError, match="truncated.tar"):
        list(iter_shard(bad))


def test_corrupt_member_is_reported_with_its_path(tmp_path):
    import io
    import tarfile
    path = tmp_path / "c.tar"
    write(path, n=1)
    with tarfile.open(path) as tf:
        members = [(m, tf.extractfile(m).read()) for m in tf.getmembers()]
    bad = tmp_path / "corrupt.tar"
    with tarfile.open(bad, "w") as tf:
        for m, data in members:
            if m.name.endswith("labels.npz"):
                data = b"not an npz" + data[10:]
            tf.addfile(m, io.BytesIO(data))
    with pytest.raises(ShardError, match="corrupt.tar"):
        list(iter_shard(bad))


def test_interrupted_write_leaves_no_final_shard(tmp_path):
    path = tmp_path / "i.tar"

    def samples():
        yield encode_group(*fake_group(0))
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_shard(path, samples(), lambda: {})
    assert not path.exists() and not shard_complete(path)
    assert list(tmp_path.iterdir()) == []


def test_label_shape_mismatch_is_named():
    key, scene, plans, labels, meta = fake_group(0)
    labels["cls"] = labels["cls"][:, :3]
    with pytest.raises(SampleError, match="cls"):
        encode_group(key, scene, plans, labels, meta)
    sample = encode_group(*fake_group(1))
    del sample["plans.npz"]
    with pytest.raises(SampleError, match="plans.npz"):
        decode_group(sample)


def test_reader_works_inside_ddp_ranks_and_secure_mode(tmp_path):
    path = tmp_path / "r.tar"
    write(path, n=2)
    code = (
        "from sparq.dataset.shards import iter_shard\n"
        f"print(len(list(iter_shard({str(path)!r}))))\n")
    env = {**os.environ, "WDS_SECURE": "1", "RANK": "1", "WORLD_SIZE": "2", "LOCAL_RANK": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "2"
