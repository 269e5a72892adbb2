"""The dataset manifest: config, seed, code version, shards with counts, label statistics."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from sparq.dataset.shards import atomic_write_text
from sparq.dataset.stats import merge_stats, shares

MANIFEST = "manifest.json"


def read_shard_infos(out_dir: Path) -> list[dict[str, Any]]:
    """Sidecar statistics of every complete shard under ``out_dir``, in a fixed order."""
    infos = []
    for split in ("train", "val", "test"):
        for js in sorted((out_dir / split).glob("*.json")):
            tar = js.with_suffix(".tar")
            if tar.is_file():
                info = json.loads(js.read_text())
                info["path"] = str(tar.relative_to(out_dir))
                info["bytes"] = tar.stat().st_size
                infos.append(info)
    return infos


def build_manifest(out_dir: Path, cfg: DictConfig | None) -> dict[str, Any]:
    from sparq.config import code_version
    from sparq.dataset.generate import config_for_manifest

    infos = read_shard_infos(out_dir)
    splits: dict[str, Any] = {}
    for split in ("train", "val", "test"):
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
        "splits": splits,
        "shards": [{k: i[k] for k in ("path", "set", "split", "num_groups", "num_samples", "bytes", "scenes")}
                   for i in infos],
        "class_names": ["Safe", "Risky", "Critical"],
        "class_shares": shares(st["class_counts"]),
        "candidate_class_shares": shares(st["candidate_class_counts"]),
        "stats": st,
        "throughput": {"shard_seconds_total": round(seconds, 3),
                       "samples_per_s_per_process": round(st["samples"] / seconds, 2) if seconds else None,
                       "jobs": jobs},
        "bytes_total": sum(i["bytes"] for i in infos),
        "bytes_per_sample": (sum(i["bytes"] for i in infos) / st["samples"]) if st["samples"] else None,
    }


def write_manifest(out_dir: Path, cfg: DictConfig | None) -> Path:
    """Merge every job's shards into ``out_dir/manifest.json`` (atomically)."""
    m = build_manifest(Path(out_dir), cfg)
    path = Path(out_dir) / MANIFEST
    atomic_write_text(path, json.dumps(m, indent=1))
    return path


def shard_paths(out_dir: Path, split: str) -> list[Path]:
    """The complete shards of ``split`` listed in the manifest (raises if there is none)."""
    path = Path(out_dir) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no manifest (is the dataset complete? run the merge step)")
    m = json.loads(path.read_text())
    return [Path(out_dir) / s["path"] for s in m["shards"] if s["split"] == split]


def main() -> None:
    """``python -m sparq.dataset.manifest DIR``: merge the manifest of a dataset by hand (e.g.
    after a cluster run); the config is taken from the first job's saved config when present."""
    import argparse

    from omegaconf import OmegaConf

    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("out_dir", type=Path)
    a = p.parse_args()
    cfg_path = a.out_dir / "jobs" / "config.yaml"
    cfg = OmegaConf.load(cfg_path) if cfg_path.is_file() else None
    print(f"wrote {write_manifest(a.out_dir, cfg)}")


if __name__ == "__main__":
    main()
