"""Writing ``.npz`` members fast: the shard members are plain deflate-compressed ``.npz`` files
(what ``np.savez_compressed`` writes; ``np.load`` and webdataset's decoder read them), written
without the per-array overhead of ``zipfile`` and deflated with ISA-L when it is installed.

Dataset generation encodes ~45 arrays per scene group; through ``zipfile`` + zlib that was about a
sixth of a generation job's time (docs/benchmarks.md). ISA-L's deflate at its level 2 is ~4x
faster than zlib at level 1 and compresses as well; its output is an ordinary deflate stream, so
readers need nothing new. :func:`npz_bytes_reference` is the plain ``zipfile`` writer that the
tests hold the fast one against (the same arrays come back from both).
"""

from __future__ import annotations

import io
import struct
import zipfile
import zlib
from collections.abc import Mapping

import numpy as np

try:  # ISA-L: the same deflate format, ~4x faster at the same ratio
    from isal import isal_zlib as _deflate

    DEFLATE_LEVEL = 2
except ImportError:  # pragma: no cover - zlib writes the same format, slower
    _deflate = zlib
    DEFLATE_LEVEL = 1

ZLIB_LEVEL = 1  # the reference writer's zlib level (~4x faster than numpy's default, ~10 % larger)

_DOS_DATE = (0 << 9) | (1 << 5) | 1  # 1980-01-01, zipfile's default date: reproducible bytes
_MAX32 = 0xFFFFFFFF
_MAGIC = b"\x93NUMPY\x01\x00"


def npy_header(arr: np.ndarray) -> bytes:
    """The ``.npy`` format 1.0 header of ``arr`` (C order), padded like numpy pads it."""
    d = f"{{'descr': {np.lib.format.dtype_to_descr(arr.dtype)!r}, 'fortran_order': False, 'shape': {arr.shape!r}, }}"
    pad = -(len(_MAGIC) + 2 + len(d) + 1) % 64
    text = (d + " " * pad + "\n").encode("latin1")
    return _MAGIC + struct.pack("<H", len(text)) + text


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """A deflate-compressed ``.npz`` of ``arrays`` (member ``NAME.npy`` per array, in order)."""
    local, central, offset = [], [], 0
    for name, arr in arrays.items():
        a = np.asanyarray(arr)
        if a.dtype.hasobject:
            raise ValueError(f"npz member {name!r}: object arrays are not stored (no pickle)")
        raw = npy_header(a) + a.tobytes()
        comp = _deflate.compress(raw, DEFLATE_LEVEL, -15)  # raw deflate, as zip stores it
        if len(raw) >= _MAX32 or len(comp) >= _MAX32 or offset >= _MAX32:  # pragma: no cover - zip64
            return npz_bytes_reference(arrays)
        crc = zlib.crc32(raw)
        fname = f"{name}.npy".encode()
        head = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, _DOS_DATE, crc, len(comp), len(raw), len(fname), 0)
        central.append(struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, 0, _DOS_DATE, crc, len(comp),
                                   len(raw), len(fname), 0, 0, 0, 0, 0o600 << 16, offset) + fname)
        local += [head, fname, comp]
        offset += len(head) + len(fname) + len(comp)
    cd = b"".join(central)
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(central), len(central), len(cd), offset, 0)
    return b"".join(local) + cd + end


def npz_bytes_reference(arrays: Mapping[str, np.ndarray]) -> bytes:
    """The same ``.npz`` through ``zipfile`` and zlib (what ``np.savez_compressed`` does)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=ZLIB_LEVEL) as zf:
        for name, arr in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)
    return buf.getvalue()


__all__ = ["npz_bytes", "npz_bytes_reference", "npy_header"]
