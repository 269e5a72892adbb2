"""Fault injection: damage a freshly generated dataset in every way we know of and check that
every reader refuses it, naming the damaged file or entry (no silent case).

    python benchmarks/fault_injection.py [--keep DIR]

Shards are damaged on disk (a flipped bit in a later tar header, a zeroed header, a cut at a
sample boundary, a cut inside a member, a flipped payload byte); the manifest is edited (a dropped,
duplicated or inflated entry, a relabelled or moved shard, paths out of the dataset, a
half-written file, no ``shards``); labels are rewritten with out-of-range values (re-recorded, as
a buggy writer would, so that only the decode check can catch them). Readers: ``iter_shard``,
the DataModule, the report, ``generate.py`` resuming and the merge command. Prints one line per
(case, reader) and exits 1 if any reader accepted a damaged dataset or failed without naming it.
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import sys
import tarfile
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SHARD = "train/main-000000.tar"  # the damaged shard (6 scene groups, 24 tar members; train has 2 shards)
OVERRIDES = ["dataset.num_scenes=18", "dataset.failures_per_scene=2", "dataset.scenes_per_shard=6",
             "dataset.splits.train=0.6", "dataset.splits.val=0.2", "dataset.splits.test=0.2", "dataset.progress=false"]


def make_cfg(out_dir: Path):
    from hydra import compose, initialize_config_dir

    from sparq.config import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("generate", overrides=[f"out_dir={out_dir}", *OVERRIDES])


def _members(tar: Path) -> list[tuple[int, int, int]]:
    with tarfile.open(tar) as tf:
        return [(m.offset, m.offset_data, m.size) for m in tf.getmembers()]


def _edit_bytes(fn: Callable[[bytearray, list], bytearray]) -> Callable[[Path], str]:
    def inject(d: Path) -> str:
        tar = d / SHARD
        tar.write_bytes(bytes(fn(bytearray(tar.read_bytes()), _members(tar))))
        return "main-000000.tar"
    return inject


def _flip_header(b, m):
    b[m[20][0] + 3] ^= 0x10
    return b


def _zero_header(b, m):
    b[m[8][0]:m[8][0] + 512] = bytes(512)
    return b


def _manifest(fn: Callable[[dict, Path], str]) -> Callable[[Path], str]:
    def inject(d: Path) -> str:
        m = json.loads((d / "manifest.json").read_text())
        name = fn(m, d)
        (d / "manifest.json").write_text(json.dumps(m))
        return name
    return inject


def _entry(m: dict) -> dict:
    return next(s for s in m["shards"] if s["path"] == SHARD)


def _drop(m, d):
    m["shards"] = [s for s in m["shards"] if s["path"] != SHARD]
    m["splits"]["train"] = {"shards": 0, "groups": 0, "samples": 0}
    return SHARD


def _dup(m, d):
    m["shards"].append(dict(_entry(m)))
    return "listed twice"


def _inflate(m, d):
    _entry(m)["num_samples"] = 100000
    return "num_samples"


def _relabel(m, d):
    _entry(m)["split"] = "test"
    return SHARD


def _move(m, d):
    """The hostile leak: file, record and entry all moved to test/; only meta.json knows."""
    e = _entry(m)
    for ext in (".tar", ".json"):
        (d / SHARD).with_suffix(ext).rename(d / "test" / f"moved{ext}")
    rec = json.loads((d / "test" / "moved.json").read_text())
    rec["split"] = "test"
    (d / "test" / "moved.json").write_text(json.dumps(rec))
    (d / "jobs" / "plan.json").unlink()
    e["path"], e["split"] = "test/moved.tar", "test"
    for key in ("shards", "groups", "samples"):
        n = 1 if key == "shards" else e["num_groups" if key == "groups" else "num_samples"]
        m["splits"]["train"][key] -= n
        m["splits"]["test"][key] += n
    return "moved.tar"


def _absolute(m, d):
    _entry(m)["path"] = str((d / SHARD).resolve())
    return "shards["


def _dotdot(m, d):
    _entry(m)["path"] = "../" + d.name + "/" + SHARD
    return "shards["


def _half(d: Path) -> str:
    text = (d / "manifest.json").read_text()
    (d / "manifest.json").write_text(text[: len(text) // 2])
    return "manifest.json"


def _no_shards(m, d):
    del m["shards"]
    return "'shards'"


def _killed_run(d: Path) -> str:
    (d / "manifest.json").unlink()
    for ext in (".tar", ".json"):
        (d / SHARD).with_suffix(ext).unlink()
    return SHARD


def _labels(key: str, value) -> Callable[[Path], str]:
    """Rewrite labels ``key`` of the shard's first group and re-record the shard (a writer bug)."""
    def inject(d: Path) -> str:
        from sparq.dataset.shards import file_sha256

        tar = d / SHARD
        with tarfile.open(tar) as tf:
            members = [(m, tf.extractfile(m).read()) for m in tf.getmembers()]
        with tarfile.open(tar, "w", format=tarfile.USTAR_FORMAT) as tf:
            first = next(i for i, (m, _) in enumerate(members) if m.name.endswith("labels.npz"))
            for i, (m, data) in enumerate(members):
                if i == first:
                    z = dict(np.load(io.BytesIO(data)))
                    z[key] = z[key].astype(np.float32) if isinstance(value, float) and key == "cls" else z[key]
                    z[key].flat[0] = value
                    buf = io.BytesIO()
                    np.savez(buf, **z)
                    data = buf.getvalue()
                    m.size = len(data)
                tf.addfile(m, io.BytesIO(data))
        rec = json.loads(tar.with_suffix(".json").read_text())
        rec.update(bytes=tar.stat().st_size, sha256=file_sha256(tar))
        tar.with_suffix(".json").write_text(json.dumps(rec))
        m = json.loads((d / "manifest.json").read_text())
        _entry(m).update(bytes=rec["bytes"], sha256=rec["sha256"])
        (d / "manifest.json").write_text(json.dumps(m))
        return key
    return inject


SHARD_READERS = ("iter_shard", "datamodule", "report", "generate")
MANIFEST_READERS = ("iter_shard", "datamodule", "report")
LABEL_READERS = ("iter_shard", "datamodule")  # the report reads statistics and hashes, not labels
CASES: list[tuple[str, Callable[[Path], str], tuple[str, ...]]] = [
    ("shard: flipped bit in member 20's header", _edit_bytes(_flip_header), SHARD_READERS),
    ("shard: zeroed header after the first group", _edit_bytes(_zero_header), SHARD_READERS),
    ("shard: cut at a sample boundary", _edit_bytes(lambda b, m: b[:m[8][0]]), SHARD_READERS),
    ("shard: cut inside a member", _edit_bytes(lambda b, m: b[:m[9][1] + 100]), SHARD_READERS),
    ("shard: flipped payload byte", _edit_bytes(lambda b, m: (b.__setitem__(m[6][1] + 7, b[m[6][1] + 7] ^ 1), b)[1]),
     SHARD_READERS),
    ("manifest: dropped shard entry", _manifest(_drop), MANIFEST_READERS),
    ("manifest: duplicated entry", _manifest(_dup), MANIFEST_READERS),
    ("manifest: num_samples = 100000", _manifest(_inflate), MANIFEST_READERS),
    ("manifest: train shard relabelled as test", _manifest(_relabel), MANIFEST_READERS),
    ("manifest: train shard moved to test/ (entry, record edited)", _manifest(_move), MANIFEST_READERS),
    ("manifest: absolute path", _manifest(_absolute), MANIFEST_READERS),
    ("manifest: ../ path", _manifest(_dotdot), MANIFEST_READERS),
    ("manifest: half-written", _half, MANIFEST_READERS),
    ("manifest: no 'shards'", _manifest(_no_shards), MANIFEST_READERS),
    ("merge: killed run (a shard missing)", _killed_run, ("merge",)),
    ("labels: cls = 5", _labels("cls", 5), LABEL_READERS),
    ("labels: float cls", _labels("cls", 1.0), LABEL_READERS),
    ("labels: branch = 7", _labels("branch", 7), LABEL_READERS),
    ("labels: candidate = 999", _labels("candidate", 999), LABEL_READERS),
    ("labels: failure_agent = 500", _labels("failure_agent", 500), LABEL_READERS),
    ("labels: NaN reward", _labels("reward", np.nan), LABEL_READERS),
    ("labels: NaN robustness", _labels("robustness", np.nan), LABEL_READERS),
]


def _read(reader: str, d: Path, pristine: Path) -> str | None:
    """Run ``reader`` on the dataset ``d``; returns a note when it accepted it (else raises)."""
    if reader == "iter_shard":
        from sparq.dataset.manifest import shard_paths
        from sparq.dataset.manifest import iter_shard

        for split in ("train", "val", "test"):
            for p in shard_paths(d, split):
                for _ in iter_shard(p):
                    pass
    elif reader == "datamodule":
        from datamodules import SparqDataModule
        from sparq.config import load_conf

        dm = SparqDataModule(str(d), load_conf("model/features/default"), batch_size=4, num_workers=0,
                             train_batches_per_epoch=1)
        for split in ("train", "val", "test"):  # every shard through the stage the training stream uses
            for _ in dm.eval_dataset(split):
                pass
    elif reader == "report":
        from sparq.dataset.report import write_report

        with tempfile.TemporaryDirectory() as tmp:
            write_report(d, samples=0, images_dir=Path(tmp))
    elif reader == "generate":
        from sparq.dataset.generate import generate

        summary = generate(make_cfg(d))
        same = (d / SHARD).read_bytes() == (pristine / SHARD).read_bytes()
        return f"regenerated ({summary['written']} shard written, {'identical to' if same else 'DIFFERENT from'} the original)"
    elif reader == "merge":
        from sparq.dataset.manifest import write_manifest

        write_manifest(d, None)
    return "SILENT: accepted"


def run(work: Path) -> list[tuple[str, str, str, bool]]:
    """Every (case, reader, outcome, ok) over a dataset generated under ``work``."""
    import logging

    from sparq.dataset.generate import generate

    logging.getLogger("sparq").setLevel(logging.ERROR)
    pristine = work / "pristine"
    generate(make_cfg(pristine))
    rows = []
    for case, inject, readers in CASES:
        for reader in readers:
            d = work / "case"
            shutil.rmtree(d, ignore_errors=True)
            shutil.copytree(pristine, d)
            name = inject(d)
            try:
                note = _read(reader, d, pristine)
            except Exception as e:  # noqa: BLE001 - every refusal is reported
                msg = str(e).replace(str(work) + "/", "").replace("\n", " ")
                ok = name in msg
                rows.append((case, reader, f"refused, naming {name!r}: {type(e).__name__}: {msg[:150]}" if ok else
                             f"REFUSED WITHOUT NAMING {name!r}: {type(e).__name__}: {msg[:150]}", ok))
                continue
            ok = note.startswith("regenerated") and "identical" in note
            rows.append((case, reader, note, ok))
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--keep", type=Path, default=None, help="work in DIR and keep it (default: a temporary folder)")
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = a.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        rows = run(work)
    width = max(len(c) for c, *_ in rows)
    for case, reader, outcome, _ in rows:
        print(f"{case:<{width}}  {reader:<10}  {outcome}")
    bad = [r for r in rows if not r[3]]
    print(f"\n{len(rows)} (case, reader) pairs: {len(rows) - len(bad)} refused naming the fault or repaired, "
          f"{len(bad)} not")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
