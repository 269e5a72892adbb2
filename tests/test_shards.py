"""Shards: a shard written is a shard read back; corruption is reported with the path."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from sparq.dataset.schema import LABEL_ARRAYS, SampleError, decode_group, encode_group
from sparq.dataset.manifest import iter_shard
from sparq.dataset.shards import (ShardError, file_sha256, iter_raw_groups, shard_complete,
                                  verify_shard, write_shard)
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
    rec = json.loads(path.with_suffix(".json").read_text())
    assert rec == {"num_groups": 4, "bytes": path.stat().st_size, "sha256": file_sha256(path)}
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
    path.write_bytes(data[: len(data) // 2 + 100])
    with pytest.raises(ShardError, match="t.tar"):
        list(iter_shard(path))
    with pytest.raises(ShardError, match="t.tar"):  # also without any record (structure only)
        list(iter_shard(path, check=False))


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
        list(iter_shard(bad, check=False))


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
        "from sparq.dataset.manifest import iter_shard\n"
        f"print(len(list(iter_shard({str(path)!r}))))\n")
    env = {**os.environ, "WDS_SECURE": "1", "RANK": "1", "WORLD_SIZE": "2", "LOCAL_RANK": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "2"


# ---- the five ways a damaged shard used to lose samples silently ---------------------------------

def _offsets(path):
    import tarfile
    with tarfile.open(path) as tf:
        return [(m.offset, m.offset_data, m.size) for m in tf.getmembers()]


def _damage(path, how):
    data = bytearray(path.read_bytes())
    offs = _offsets(path)
    if how == "flipped bit in member 20's header":
        data[offs[20][0] + 3] ^= 0x10
    elif how == "zeroed header after the first member":
        h = offs[20][0]
        data[h:h + 512] = bytes(512)
    elif how == "cut at a sample boundary":
        data = data[:offs[8][0]]  # groups of 4 members: member 8 starts group 2
    elif how == "cut inside a member":
        data = data[:offs[9][1] + 100]
    elif how == "flipped payload byte":
        data[offs[6][1] + 7] ^= 0x01
    path.write_bytes(bytes(data))


DAMAGE = ["flipped bit in member 20's header", "zeroed header after the first member", "cut at a sample boundary",
          "cut inside a member", "flipped payload byte"]


@pytest.mark.parametrize("how", DAMAGE)
def test_damaged_shard_is_refused_naming_it(tmp_path, how):
    path = tmp_path / "train" / "main-000000.tar"
    write(path, n=16)
    _damage(path, how)
    with pytest.raises(ShardError, match="main-000000.tar"):
        verify_shard(path)
    with pytest.raises(ShardError, match="main-000000.tar"):
        list(iter_shard(path))
    # the streaming check (what the DataModule uses) catches it too, after the last group
    rec = json.loads(path.with_suffix(".json").read_text())
    with pytest.raises(ShardError, match="main-000000.tar"):
        list(iter_raw_groups(path, rec))
    if how in DAMAGE[:3]:  # tarfile's blind spot: read without the record, groups vanish silently
        assert len(list(iter_shard(path, check=False))) < 16


def test_stream_check_counts_groups(tmp_path):
    path = tmp_path / "train" / "main-000000.tar"
    rec = dict(write_shard(path, (encode_group(*fake_group(i)) for i in range(3)), lambda: {}))
    assert len(list(iter_raw_groups(path, rec))) == 3
    rec["num_groups"] = 4
    with pytest.raises(ShardError, match="3 scene groups read, its record says 4"):
        list(iter_raw_groups(path, rec))


def _with_labels(sample: dict, **changes) -> dict:
    """``sample`` with its labels.npz re-encoded after ``changes`` (bypassing the writer's check)."""
    import io
    z = dict(np.load(io.BytesIO(sample["labels.npz"])))
    for k, v in changes.items():
        z[k] = v(z[k])
    buf = io.BytesIO()
    np.savez(buf, **z)
    return {**sample, "labels.npz": buf.getvalue()}


def _set(v, dtype=None):
    def f(a):
        a = a.astype(dtype) if dtype else a.copy()
        a.flat[0] = v
        return a
    return f


@pytest.mark.parametrize("key,change,match", [
    ("cls", _set(5), "cls must be in 0..2"),
    ("cls", _set(1.0, np.float32), "cls must hold integers"),
    ("branch", _set(7), "branch must be one of"),
    ("candidate", _set(999), "candidate must index one of the 8 plans"),
    ("candidate", _set(7), "candidate 7 is a padding"),
    ("failure_agent", _set(500), "failure_agent must be -1 or index one of the scene's 1 agents"),
    ("failure_agent", _set(-1), "failure_agent is -1 for a missed-agent failure"),
    ("reward", _set(np.nan), "reward holds 1 non-finite"),
    ("robustness", _set(np.inf), "robustness holds 1 non-finite"),
    ("reward_perceived", _set(np.nan), "reward_perceived holds"),
])
def test_label_values_are_validated_on_decode_naming_shard_and_key(key, change, match):
    sample = {**encode_group(*fake_group(0)), "__url__": "train/main-000042.tar"}
    with pytest.raises(SampleError, match=match) as e:
        decode_group(_with_labels(sample, **{key: change}))
    assert "main-000042.tar" in str(e.value) and "labels.npz" in str(e.value)


def test_fast_npz_writer_reads_back_like_the_zipfile_one():
    """The shards' .npz writer (hand-made zip, ISA-L deflate) gives files that np.load and
    zipfile read, with the same arrays (values, dtypes, shapes, order) as the zipfile writer."""
    import io
    import zipfile

    from sparq.dataset.npz import npz_bytes, npz_bytes_reference

    sc = make_scene(straight_road(2), (0, 0, 0, 10), agents=[((20.0, 0.0, 0.0, 5.0), VEHICLE)])
    arrays = {**sc.to_arrays(), "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
              "strided": np.arange(10, dtype=np.int16)[::3], "big_endian": np.ones((2, 2), ">f4"),
              "empty": np.zeros((0, 51, 6), np.float32)}
    fast, ref = npz_bytes(arrays), npz_bytes_reference(arrays)
    assert zipfile.ZipFile(io.BytesIO(fast)).testzip() is None
    with np.load(io.BytesIO(fast), allow_pickle=False) as a, np.load(io.BytesIO(ref), allow_pickle=False) as b:
        assert a.files == b.files == list(arrays)
        for k in arrays:
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
            np.testing.assert_array_equal(a[k], b[k])
    assert npz_bytes(arrays) == fast  # reproducible bytes
    with pytest.raises(ValueError, match="object"):
        npz_bytes({"bad": np.array([None])})


def test_threaded_shard_check_keeps_order_and_names_the_first_damaged(tmp_path):
    from sparq.dataset.manifest import read_shard_infos

    paths = [tmp_path / split / f"main-{i:06d}.tar" for split in ("train", "val") for i in range(3)]
    for p in paths:
        write(p, n=2)
    one, many = read_shard_infos(tmp_path, workers=1), read_shard_infos(tmp_path, workers=4)
    assert one == many and [i["path"] for i in many] == [str(p.relative_to(tmp_path)) for p in paths]
    for victim in (paths[4], paths[1]):  # two damaged shards: the first in order is named
        _damage(victim, "flipped payload byte")
    for workers in (1, 4):
        with pytest.raises(ShardError, match="train/main-000001.tar"):
            read_shard_infos(tmp_path, workers=workers)
    with pytest.raises(ValueError, match="workers must be >= 1"):
        read_shard_infos(tmp_path, workers=0)
