"""The dataset manifest: config, seed, code version, shards with counts and hashes, label statistics.

:func:`load_manifest` validates what it reads (schema, paths inside the dataset, no duplicates,
counts and hashes equal to the shards' records, totals equal to the shards', every recorded
shard listed); :func:`write_manifest` merges one from the shards' records, refusing a damaged
shard, and an incomplete dataset unless asked to.
"""

from __future__ import annotations

import json
import os
import re
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from collections.abc import Iterable, Iterator, Mapping
from typing import Any

from omegaconf import DictConfig

from sparq.config import ConfigError
from sparq.dataset.provenance import code_version, config_for_manifest
from sparq.dataset.schema import SampleError, SceneGroup, decode_group
from sparq.dataset.shards import ShardError, atomic_write_text, iter_raw_groups, read_record, verify_shard
from sparq.dataset.stats import merge_stats, shares
from sparq.planning.labeller import LabellerConfig
from sparq.planning.reward import CLASS_TITLES

MANIFEST = "manifest.json"
PLAN = "plan.json"  # under jobs/: every shard the dataset's config plans (written by generate)
#: the splits of a dataset: ``calib`` holds scenes used neither for training nor for choosing the
#: checkpoint (the conformal threshold is calibrated there); a dataset may leave it empty
SPLITS = ("train", "val", "calib", "test")
ENTRY_KEYS = ("path", "split", "num_groups", "num_samples", "bytes", "sha256")
_SHA256 = re.compile(r"[0-9a-f]{64}")


class ManifestError(ValueError):
    """A manifest is unreadable, malformed or disagrees with the shards; the message names the
    file and the entry."""


def _on_disk(out_dir: Path) -> list[Path]:
    """Every shard under ``out_dir`` that has a record (``SPLIT/NAME.tar`` + ``SPLIT/NAME.json``)."""
    return [js.with_suffix(".tar") for split in SPLITS for js in sorted((out_dir / split).glob("*.json"))
            if js.with_suffix(".tar").is_file()]


def planned_shards(out_dir: Path) -> list[str] | None:
    """Relative paths of every shard the dataset's config plans (None where no plan is recorded)."""
    path = Path(out_dir) / "jobs" / PLAN
    if not path.is_file():
        return None
    try:
        return list(json.loads(path.read_text())["shards"])
    except (ValueError, KeyError, TypeError) as e:
        raise ManifestError(f"{path}: unreadable shard plan ({type(e).__name__}: {e})") from e


def read_shard_infos(out_dir: Path, verify: bool = True, workers: int | None = None) -> list[dict[str, Any]]:
    """Records of every complete shard under ``out_dir``, in a fixed order; with ``verify``
    each tar is checked against its record (size and sha256), raising :class:`ShardError` for
    the first damaged shard in that order.

    The shards are hashed by ``workers`` threads (default: one per CPU): reading and hashing
    release the GIL, and a paper-scale merge re-reads ~20 GB."""
    tars = _on_disk(out_dir)
    check = verify_shard if verify else read_record
    n = int(workers) if workers is not None else (os.cpu_count() or 1)
    if n < 1:
        raise ValueError(f"read_shard_infos: workers must be >= 1, got {workers!r}")
    if n == 1 or len(tars) < 2:
        records = [check(tar) for tar in tars]
    else:
        pool = ThreadPoolExecutor(max_workers=n)
        try:
            records = list(pool.map(check, tars))  # in order; re-raises the first failure
        finally:
            pool.shutdown(wait=True, cancel_futures=True)  # a damaged shard: hash no further
    for tar, info in zip(tars, records):
        info["path"] = str(tar.relative_to(out_dir))
    return records


def missing_shards(out_dir: Path) -> list[str]:
    """Planned shards that are not complete (empty where no plan is recorded)."""
    plan = planned_shards(out_dir)
    present = {str(p.relative_to(out_dir)) for p in _on_disk(out_dir)}
    return [p for p in (plan or []) if p not in present]


def build_manifest(out_dir: Path, cfg: DictConfig | None, allow_incomplete: bool = False) -> dict[str, Any]:
    out_dir = Path(out_dir)
    missing = missing_shards(out_dir)
    if missing and not allow_incomplete:
        shown = ", ".join(missing[:8]) + (f" (and {len(missing) - 8} more)" if len(missing) > 8 else "")
        raise ManifestError(f"{out_dir}: incomplete dataset, {len(missing)} of {len(planned_shards(out_dir))} planned "
                            f"shards missing: {shown}; run the missing jobs (generate.py with the same config "
                            "resumes), or merge anyway with --allow-incomplete")
    infos = read_shard_infos(out_dir)
    splits: dict[str, Any] = {}
    for split in SPLITS:
        mine = [i for i in infos if i["split"] == split]
        st = merge_stats([i["stats"] for i in mine])
        splits[split] = {"shards": len(mine), "groups": st["groups"], "samples": st["samples"],
                         "bytes": sum(i["bytes"] for i in mine)}
    st = merge_stats([i["stats"] for i in infos])
    jobs = [json.loads(p.read_text()) for p in sorted((out_dir / "jobs").glob("job-*.json"))]
    seconds = sum(i["seconds"] for i in infos)
    return {
        "config": config_for_manifest(cfg) if cfg is not None else None,
        "seed": int(cfg.dataset.seed) if cfg is not None else None,
        "code_version": code_version(),
        "complete": not missing,
        "missing_shards": missing,
        "splits": splits,
        "shards": [{k: i[k] for k in ("path", "set", "split", "num_groups", "num_samples", "bytes", "sha256", "scenes")}
                   for i in infos],
        "class_names": list(CLASS_TITLES),
        "class_shares": shares(st["class_counts"]),
        "candidate_class_shares": shares(st["candidate_class_counts"]),
        "stats": st,
        "throughput": {"shard_seconds_total": round(seconds, 3),
                       "samples_per_s_per_process": round(st["samples"] / seconds, 2) if seconds else None,
                       "jobs": jobs},
        "bytes_total": sum(i["bytes"] for i in infos),
        "bytes_per_sample": (sum(i["bytes"] for i in infos) / st["samples"]) if st["samples"] else None,
    }


def write_manifest(out_dir: Path, cfg: DictConfig | None, allow_incomplete: bool = False) -> Path:
    """Merge every job's shards into ``out_dir/manifest.json`` (atomically)."""
    m = build_manifest(Path(out_dir), cfg, allow_incomplete)
    path = Path(out_dir) / MANIFEST
    atomic_write_text(path, json.dumps(m, indent=1))
    return path


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def validate_manifest(m: Any, out_dir: Path, where: str) -> dict[str, Any]:
    """Raise :class:`ManifestError` (naming ``where`` and the entry) unless ``m`` is a sound
    manifest of the dataset in ``out_dir``; returns it."""
    if not isinstance(m, dict):
        raise ManifestError(f"{where}: expected a JSON object, got {type(m).__name__}")
    if not isinstance(m.get("shards"), list):
        raise ManifestError(f"{where}: key 'shards' must be a list of shard entries, got "
                            f"{'nothing' if 'shards' not in m else type(m['shards']).__name__}")
    root = os.path.realpath(out_dir)
    seen: dict[str, int] = {}
    for i, s in enumerate(m["shards"]):
        name = f"{where}: shards[{i}]"
        if not isinstance(s, dict):
            raise ManifestError(f"{name}: expected an object, got {type(s).__name__}")
        name = f"{name} ({s.get('path')!r})"
        missing = [k for k in ENTRY_KEYS if k not in s]
        if missing:
            raise ManifestError(f"{name}: missing keys {missing}")
        p = s["path"]
        if not isinstance(p, str) or not p or os.path.isabs(p) or ".." in Path(p).parts:
            raise ManifestError(f"{name}: 'path' must be relative to the dataset and stay inside it")
        real = os.path.realpath(os.path.join(out_dir, p))
        if os.path.commonpath([root, real]) != root:
            raise ManifestError(f"{name}: 'path' leads out of the dataset ({real})")
        norm = os.path.normpath(p)
        if norm in seen:
            raise ManifestError(f"{name}: listed twice (also shards[{seen[norm]}])")
        seen[norm] = i
        if s["split"] not in SPLITS:
            raise ManifestError(f"{name}: 'split' must be one of {list(SPLITS)}, got {s['split']!r}")
        if Path(norm).parts[0] != s["split"]:
            raise ManifestError(f"{name}: 'split' is {s['split']!r} but the shard lies in {Path(norm).parts[0]}/")
        for k in ("num_groups", "num_samples", "bytes"):
            if not _is_int(s[k]) or s[k] < 0:
                raise ManifestError(f"{name}: {k!r} must be a non-negative integer, got {s[k]!r}")
        if not isinstance(s["sha256"], str) or not _SHA256.fullmatch(s["sha256"]):
            raise ManifestError(f"{name}: 'sha256' must be 64 hex digits, got {s['sha256']!r}")
        tar = Path(out_dir) / norm
        if not tar.is_file():
            raise ManifestError(f"{name}: the shard file does not exist")
        js = tar.with_suffix(".json")
        if js.is_file():
            try:
                rec = read_record(tar)
            except ShardError as e:
                raise ManifestError(f"{name}: {e}") from e
            diff = [k for k in ("num_groups", "num_samples", "bytes", "sha256", "split")
                    if k in rec and rec[k] != s[k]]
            if diff:
                raise ManifestError(f"{name}: {', '.join(f'{k} {s[k]!r} (its record {js.name}: {rec[k]!r})' for k in diff)}")
    listed = set(seen)
    unlisted = [str(t.relative_to(out_dir)) for t in _on_disk(Path(out_dir)) if str(t.relative_to(out_dir)) not in listed]
    if unlisted:
        raise ManifestError(f"{where}: shards on disk not listed in 'shards': {unlisted[:8]} (a dropped entry?); "
                            "rerun the merge step")
    plan = planned_shards(Path(out_dir))
    if plan is not None and m.get("complete", True) is not False:
        absent = [q for q in plan if os.path.normpath(q) not in listed]
        if absent:
            raise ManifestError(f"{where}: {len(absent)} planned shards are not listed: {absent[:8]} (a dropped "
                                "entry, or an incomplete dataset: rerun the merge step)")
    splits = m.get("splits")
    if splits is not None:
        if not isinstance(splits, dict):
            raise ManifestError(f"{where}: 'splits' must be an object")
        for split, tot in splits.items():
            mine = [s for s in m["shards"] if s["split"] == split]
            for key, got in (("groups", sum(s["num_groups"] for s in mine)), ("samples", sum(s["num_samples"] for s in mine)),
                             ("shards", len(mine))):
                if isinstance(tot, dict) and key in tot and tot[key] != got:
                    raise ManifestError(f"{where}: splits.{split}.{key} is {tot[key]!r} but its shards hold {got}")
    return m


def load_manifest(out_dir: Path | str) -> dict[str, Any]:
    """Read and validate ``out_dir/manifest.json`` (raises :class:`ManifestError` naming the file)."""
    out_dir = Path(out_dir)
    path = out_dir / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no manifest (is the dataset complete? run the merge step: "
                                f"python -m sparq.dataset.manifest {out_dir})")
    try:
        m = json.loads(path.read_text())
    except ValueError as e:
        raise ManifestError(f"{path}: not valid JSON ({e}); a damaged or half-written manifest: rerun the merge step "
                            f"(python -m sparq.dataset.manifest {out_dir})") from e
    return validate_manifest(m, out_dir, str(path))


def dataset_labeller_config(data_dir: str | Path) -> LabellerConfig:
    """The rules, reward and predictor the dataset was labelled with (from its manifest; a
    manifest without a predictor config gets the shipped one)."""
    cfg = load_manifest(data_dir).get("config") or {}
    planner = cfg.get("planner") or {}
    if planner.get("rules") is None:
        raise ValueError(f"{Path(data_dir) / MANIFEST}: no planner.rules config recorded")
    return LabellerConfig.from_conf(planner["rules"], planner.get("predictor"))


#: what two datasets must agree on to be trained on together: the planner (tree, rules,
#: predictor: the plans and the planner's score), the label futures, the report model (what the
#: monitor's report means) and the scene timing
COMPATIBLE_KEYS = (("planner",), ("labels",), ("failure", "report"), ("generator", "dt"),
                   ("generator", "history"), ("generator", "horizon"))


_ABSENT = "<absent>"


def _differences(a: Any, b: Any, path: str) -> list[str]:
    """The dotted keys under which ``a`` and ``b`` differ, with both values (a key one side
    lacks reads ``<absent>``)."""
    if isinstance(a, Mapping) or isinstance(b, Mapping):
        if isinstance(a, Mapping) == isinstance(b, Mapping) or _ABSENT in (a, b):
            a, b = (a if isinstance(a, Mapping) else {}), (b if isinstance(b, Mapping) else {})
            return [d for k in sorted(set(a) | set(b), key=str)
                    for d in _differences(a.get(k, _ABSENT), b.get(k, _ABSENT), f"{path}.{k}")]
    return [] if a == b else [f"{path} = {b!r} (against {a!r})"]


def check_compatible(base_dir: str | Path, other_dir: str | Path, key: str) -> None:
    """Refuse (naming ``key``, both datasets and the first differing settings) to mix ``other_dir``
    into ``base_dir``: their samples must mean the same (:data:`COMPATIBLE_KEYS`)."""
    a = load_manifest(base_dir).get("config") or {}
    b = load_manifest(other_dir).get("config") or {}
    diffs: list[str] = []
    for path in COMPATIBLE_KEYS:
        va, vb = a, b
        for part in path:
            va = va.get(part, _ABSENT) if isinstance(va, Mapping) else _ABSENT
            vb = vb.get(part, _ABSENT) if isinstance(vb, Mapping) else _ABSENT
        diffs += _differences(va, vb, ".".join(path))
    if diffs:
        more = f" (and {len(diffs) - 3} more)" if len(diffs) > 3 else ""
        raise ConfigError(f"{Path(other_dir) / MANIFEST} was generated with other settings than {Path(base_dir) / MANIFEST}: "
                          f"{'; '.join(diffs[:3])}{more}; generate it with the same planner, labels, report model "
                          f"and timing", key=key)


def shard_entries(out_dir: Path | str, split: str) -> list[dict[str, Any]]:
    """The validated manifest entries of ``split`` (``path`` made absolute)."""
    return [{**s, "path": str(Path(out_dir) / s["path"])} for s in load_manifest(out_dir)["shards"] if s["split"] == split]


def shard_paths(out_dir: Path, split: str) -> list[Path]:
    """The shards of ``split`` listed in the (validated) manifest."""
    return [Path(s["path"]) for s in shard_entries(out_dir, split)]


def main() -> None:
    """``python -m sparq.dataset.manifest DIR``: merge the manifest of a dataset by hand (e.g.
    after a cluster run); the config is taken from the dataset's recorded config when present.
    An incomplete dataset is refused, listing the missing shards, unless ``--allow-incomplete``."""
    import argparse
    import sys

    from omegaconf import OmegaConf

    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("out_dir", type=Path)
    p.add_argument("--allow-incomplete", action="store_true",
                   help="merge the shards present although some planned shards are missing")
    a = p.parse_args()
    cfg_path = a.out_dir / "jobs" / "config.yaml"
    cfg = OmegaConf.load(cfg_path) if cfg_path.is_file() else None
    if planned_shards(a.out_dir) is None:
        print(f"warning: {a.out_dir / 'jobs' / PLAN} is missing: cannot check that the dataset is complete",
              file=sys.stderr)
    try:
        path = write_manifest(a.out_dir, cfg, a.allow_incomplete)
    except (ManifestError, ShardError) as e:
        sys.exit(f"error: {e}")
    missing = missing_shards(a.out_dir)
    if missing:
        print(f"warning: merged an INCOMPLETE dataset: {len(missing)} planned shards missing", file=sys.stderr)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()


def _manifest_record(path: Path) -> dict[str, Any] | None:
    """The manifest entry of ``path`` when it lies in a dataset with a manifest that lists it."""
    root = path.parent.parent
    if not (root / MANIFEST).is_file():
        return None
    rel = os.path.relpath(path.resolve(), root.resolve())
    for s in load_manifest(root)["shards"]:
        if os.path.normpath(s["path"]) == rel:
            return s
    return None


def iter_shard(path: str | Path, check: bool = True, record: Mapping[str, Any] | None = None) -> Iterator[SceneGroup]:
    """Decode every scene group of one shard, raising :class:`ShardError` with the path on any
    corruption: a tar that differs from its record (size, sha256, group count), a missing
    member, a member that does not decode, a label out of range.

    The record is ``record``, else the shard's manifest entry, else its sidecar ``.json``; with
    ``check`` the whole file is hashed before the first group is yielded (a consumer that stops
    early still never sees a group of a damaged shard). ``check=False`` reads an unrecorded tar.

    The file is opened here and fed to webdataset's tar iterator and key grouper, so reading
    needs no node splitter (it works inside DDP ranks) and works with ``WDS_SECURE=1``."""
    path = Path(path)
    if check:
        if record is None:
            record = _manifest_record(path)
        record = verify_shard(path, record)
    else:
        record = None
    for raw in iter_raw_groups(path, record):
        try:
            yield decode_group(raw)
        except SampleError as e:
            raise ShardError(f"{path}: {e}") from e


def iter_dataset(paths: Iterable[str | Path]) -> Iterator[SceneGroup]:
    for p in paths:
        yield from iter_shard(p)
