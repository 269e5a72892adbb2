"""Writing and reading shards: atomic, reproducible, and loud about corruption.

A shard is written through ``webdataset.TarWriter`` into a file opened here (so writing works
with ``WDS_SECURE=1``) under a hidden temporary name (``.NAME.tar.partial-PID``); its record
(statistics, group count, size and sha256 of the tar) goes to ``NAME.json`` atomically, and only
then is the tar renamed to ``NAME.tar``. A shard is *complete* when both files exist and *intact*
when the tar's size and sha256 equal its record. Tar members get a fixed mtime, owner and mode,
so the same samples give byte-identical shards.

Every reader checks a shard against its record (the manifest entry, else the sidecar): Python's
tarfile takes a zeroed or damaged header after the first member, or a cut at a sample boundary,
for the end of the archive, so only the count and the hash catch such a shard.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any, BinaryIO

import webdataset as wds

from sparq.dataset.schema import MEMBERS

FIXED_MTIME = 0.0
HASH_CHUNK = 1 << 20


class ShardError(RuntimeError):
    """A shard is unreadable, truncated, altered or holds a malformed sample; the message names its path."""


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file and a rename."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def shard_complete(tar_path: Path) -> bool:
    """Both the tar and its record exist (says nothing about their agreement: see :func:`verify_shard`)."""
    return tar_path.is_file() and tar_path.with_suffix(".json").is_file()


def read_record(tar_path: Path) -> dict[str, Any]:
    """The sidecar record ``NAME.json`` of a shard (raises :class:`ShardError` naming it)."""
    js = Path(tar_path).with_suffix(".json")
    try:
        rec = json.loads(js.read_text())
    except FileNotFoundError as e:
        raise ShardError(f"{tar_path}: no record {js.name} (the shard was not completed)") from e
    except (OSError, ValueError) as e:
        raise ShardError(f"{js}: unreadable shard record ({type(e).__name__}: {e})") from e
    if not isinstance(rec, dict):
        raise ShardError(f"{js}: a shard record must be a JSON object")
    return rec


def verify_shard(tar_path: Path, record: Mapping[str, Any] | None = None, full: bool = True) -> dict[str, Any]:
    """Check the tar against ``record`` (default: its sidecar): size and, with ``full``, sha256.
    Returns the record; raises :class:`ShardError` naming the shard and what differs."""
    tar_path = Path(tar_path)
    rec = dict(read_record(tar_path) if record is None else record)
    for key in ("bytes", "sha256", "num_groups"):
        if key not in rec:
            raise ShardError(f"{tar_path}: its record has no {key!r} (written by an older version? regenerate it)")
    try:
        size = tar_path.stat().st_size
    except OSError as e:
        raise ShardError(f"{tar_path}: missing or unreadable shard ({e})") from e
    if size != rec["bytes"]:
        raise ShardError(f"{tar_path}: {size} bytes, its record says {rec['bytes']} (truncated or altered shard)")
    if full:
        digest = file_sha256(tar_path)
        if digest != rec["sha256"]:
            raise ShardError(f"{tar_path}: sha256 {digest[:12]}... differs from its record's {str(rec['sha256'])[:12]}... "
                             "(altered or damaged shard)")
    return rec


def write_shard(tar_path: Path, samples: Iterable[dict[str, Any]],
                stats: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """Write encoded ``samples`` to ``tar_path`` atomically; ``stats()`` (called after the last
    sample) plus the group count, size and sha256 go to the sidecar ``.json``. Returns the record.

    One writer per shard at a time (generation holds a lock per shard)."""
    tar_path = Path(tar_path)
    tar_path.parent.mkdir(parents=True, exist_ok=True)
    for stale in tar_path.parent.glob(f".{tar_path.name}.partial*"):  # leftovers of a killed run
        stale.unlink(missing_ok=True)
    partial = tar_path.with_name(f".{tar_path.name}.partial-{os.getpid()}")
    count = 0
    try:
        with open(partial, "wb") as f:
            writer = wds.TarWriter(f, user="sparq", group="sparq", mode=0o444, mtime=FIXED_MTIME)
            try:
                for s in samples:
                    writer.write(s)
                    count += 1
            finally:
                writer.close()
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    info = dict(stats())
    if "num_groups" in info and int(info["num_groups"]) != count:
        partial.unlink(missing_ok=True)
        raise ShardError(f"{tar_path}: {count} groups written, the shard should hold {info['num_groups']}")
    info.update(num_groups=count, bytes=partial.stat().st_size, sha256=file_sha256(partial))
    atomic_write_text(tar_path.with_suffix(".json"), json.dumps(info, indent=1, sort_keys=True))
    os.replace(partial, tar_path)
    return info


class _HashingReader:
    """A read-only stream that hashes and counts every byte read through it."""

    def __init__(self, f: BinaryIO):
        self.f, self.h, self.n = f, hashlib.sha256(), 0

    def read(self, size: int = -1) -> bytes:
        data = self.f.read(size)
        self.h.update(data)
        self.n += len(data)
        return data

    def drain(self) -> None:
        while self.read(HASH_CHUNK):
            pass


def iter_raw_groups(path: str | Path, record: Mapping[str, Any] | None, stream: BinaryIO | None = None,
                    ) -> Iterator[dict[str, Any]]:
    """The raw (bytes) samples of one shard, checked against ``record`` while streaming: after
    the last sample the rest of the file is read, and its size, sha256 and group count must equal
    the record's, else :class:`ShardError` naming the shard. Samples whose ``meta.json`` split
    differs from ``record['split']`` are refused too (a relabelled shard would leak)."""
    from webdataset.tariterators import group_by_keys, tar_file_iterator

    path = Path(path)
    split = record.get("split") if record else None
    own = stream is None
    try:
        f = open(path, "rb") if own else stream
    except OSError as e:
        raise ShardError(f"{path}: cannot open shard ({e})") from e
    try:
        reader = _HashingReader(f)
        groups = 0
        try:
            files = ({**d, "__url__": str(path)} for d in tar_file_iterator(reader))
            for raw in group_by_keys(files):
                extra = set(raw) - set(MEMBERS) - {"__key__", "__url__", "__local_path__"}
                if extra:
                    raise ShardError(f"{path}: sample {raw.get('__key__')} has unexpected members {sorted(extra)}")
                if split is not None and "meta.json" in raw:
                    _check_split(path, raw, split)
                raw["__url__"] = str(path)
                groups += 1
                yield raw
            reader.drain()
        except (ShardError, GeneratorExit):
            raise
        except Exception as e:  # noqa: BLE001 - name the shard on any reader failure
            raise ShardError(f"{path}: corrupt or truncated shard ({type(e).__name__}: {e})") from e
        if record is not None:
            if reader.n != record["bytes"] or reader.h.hexdigest() != record["sha256"]:
                raise ShardError(f"{path}: content differs from its record ({reader.n} bytes read, "
                                 f"{record['bytes']} recorded; sha256 mismatch): altered or damaged shard")
            if groups != record["num_groups"]:
                raise ShardError(f"{path}: {groups} scene groups read, its record says {record['num_groups']}")
    finally:
        if own:
            f.close()


def _check_split(path: Path, raw: dict[str, Any], split: str) -> None:
    try:
        recorded = json.loads(raw["meta.json"]).get("split")
    except (ValueError, AttributeError) as e:
        raise ShardError(f"{path}: sample {raw.get('__key__')} meta.json: {e}") from e
    if recorded is not None and recorded != split:
        raise ShardError(f"{path}: sample {raw.get('__key__')} was generated for split {recorded!r} but is "
                         f"listed under {split!r} (a relabelled shard would leak between splits)")
