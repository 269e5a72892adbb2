"""Writing and reading shards: atomic, reproducible, and loud about corruption.

A shard is written by ``webdataset.ShardWriter`` under a hidden temporary name
(``.NAME.tar.partial``); its statistics go to ``NAME.json`` (atomically), and only then is the
tar renamed to ``NAME.tar``. A shard is complete when both files exist, so a run killed at any
moment never leaves a partial shard under a final name, and a restarted run regenerates exactly
the shards that are not complete. Tar members get a fixed mtime, owner and mode, so the same
samples give byte-identical shards.
"""

from __future__ import annotations

import json
import os
import tarfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import webdataset as wds

from sparq.dataset.schema import MEMBERS, SampleError, SceneGroup, decode_group

FIXED_MTIME = 0.0


class ShardError(RuntimeError):
    """A shard is unreadable, truncated or holds a malformed sample; the message names its path."""


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file and a rename."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def shard_complete(tar_path: Path) -> bool:
    return tar_path.is_file() and tar_path.with_suffix(".json").is_file()


def write_shard(tar_path: Path, samples: Iterable[dict[str, Any]],
                stats: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """Write encoded ``samples`` to ``tar_path`` atomically; ``stats()`` (called after the last
    sample) goes to the sidecar ``.json``. Returns the stats."""
    tar_path.parent.mkdir(parents=True, exist_ok=True)
    # Leftovers of a killed run for this shard (only this shard's job ever writes it).
    for stale in tar_path.parent.glob(f".{tar_path.stem}.*.tar.partial"):
        stale.unlink(missing_ok=True)
    partial = tar_path.with_name(f".{tar_path.stem}.%06d.tar.partial")
    done: list[str] = []
    writer = wds.ShardWriter(str(partial), maxcount=10**9, maxsize=1e15, start_shard=os.getpid() % 10**6,
                             verbose=0, post=done.append, mtime=FIXED_MTIME, user="sparq", group="sparq",
                             mode=0o444)
    try:
        for s in samples:
            writer.write(s)
    except BaseException:
        writer.close()
        for f in done:
            Path(f).unlink(missing_ok=True)
        raise
    writer.close()
    (written,) = done
    with open(written, "rb+") as f:
        os.fsync(f.fileno())
    info = stats()
    atomic_write_text(tar_path.with_suffix(".json"), json.dumps(info, indent=1, sort_keys=True))
    os.replace(written, tar_path)
    return info


def _check_tar(path: Path) -> None:
    try:
        with tarfile.open(path) as tf:
            for _ in tf:
                pass
    except (tarfile.TarError, OSError, EOFError) as e:
        raise ShardError(f"{path}: corrupt or truncated shard ({type(e).__name__}: {e})") from e


def iter_shard(path: str | Path, check: bool = True) -> Iterator[SceneGroup]:
    """Decode every scene group of one shard, raising :class:`ShardError` with the path on any
    corruption (a truncated tar, a missing member, a member that does not decode).

    The file is opened here and fed to webdataset's tar iterator and key grouper, so reading
    needs no node splitter (it works inside DDP ranks) and works with ``WDS_SECURE=1``."""
    from webdataset.tariterators import group_by_keys, tar_file_iterator

    path = Path(path)
    if check:
        _check_tar(path)
    try:
        with open(path, "rb") as f:
            files = ({**d, "__url__": str(path)} for d in tar_file_iterator(f))
            for raw in group_by_keys(files):
                extra = set(raw) - set(MEMBERS) - {"__key__", "__url__", "__local_path__"}
                if extra:
                    raise ShardError(f"{path}: sample {raw.get('__key__')} has unexpected members {sorted(extra)}")
                raw["__url__"] = str(path)
                try:
                    yield decode_group(raw)
                except SampleError as e:
                    raise ShardError(f"{path}: {e}") from e
    except ShardError:
        raise
    except Exception as e:  # noqa: BLE001 - name the shard on any reader failure
        raise ShardError(f"{path}: {type(e).__name__}: {e}") from e


def iter_dataset(paths: Iterable[str | Path]) -> Iterator[SceneGroup]:
    for p in paths:
        yield from iter_shard(p)
