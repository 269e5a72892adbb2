"""Reading ScenarioNet "scenario description" pickles safely.

A ScenarioNet log is a pickled ``dict``. Unpickling runs code chosen by whoever wrote the file,
so :class:`RestrictedUnpickler` resolves only the globals ScenarioNet's converters actually write:
numpy's array/dtype/scalar rebuilders, builtin containers and scalars, and
``collections.defaultdict`` (ScenarioNet's Waymo converter stores its object-count summaries in
one, with ``int`` as the factory). Anything else -- even a harmless standard-library type such as
``collections.OrderedDict`` -- is refused, because its presence means the file did not come from a
ScenarioNet converter. :func:`read_scenario` then checks the keys the loader relies on, so a bad
file fails with one clear :class:`ScenarioFormatError` naming the file and the problem instead of
a ``KeyError`` deep inside the conversion.
"""

from __future__ import annotations

import _compat_pickle
import codecs
import collections
import pickle
from pathlib import Path
from typing import Any

import numpy as np

try:  # numpy >= 2
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray  # type: ignore[no-redef]
    from numpy.core import numeric as _numeric  # type: ignore[no-redef]


class ScenarioFormatError(ValueError):
    """A ScenarioNet file is unreadable or lacks what the loader needs; names the file."""


class UnsafePickleError(ScenarioFormatError, pickle.UnpicklingError):
    """A pickle references a global outside the allow-list (names ``module.class`` and file)."""


def _allowed_globals() -> dict[tuple[str, str], Any]:
    allowed: dict[tuple[str, str], Any] = {}
    # Arrays, dtypes and numpy scalars, under the module names numpy 1.x and 2.x pickle them with.
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[(mod, "_reconstruct")] = _multiarray._reconstruct
        allowed[(mod, "scalar")] = _multiarray.scalar
    for mod in ("numpy.core.numeric", "numpy._core.numeric"):
        allowed[(mod, "_frombuffer")] = _numeric._frombuffer
    allowed[("numpy", "ndarray")] = np.ndarray
    allowed[("numpy", "dtype")] = np.dtype
    # Protocol-2 pickles of bytes go through codecs.encode(str, "latin1").
    allowed[("_codecs", "encode")] = codecs.encode
    for t in (dict, list, tuple, set, frozenset, str, bytes, bytearray, int, float, complex, bool):
        allowed[("builtins", t.__name__)] = t
    allowed[("collections", "defaultdict")] = collections.defaultdict
    return allowed


_ALLOWED = _allowed_globals()


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only numpy array internals and builtin containers."""

    def __init__(self, file: Any, source: str = "<stream>") -> None:
        super().__init__(file)
        self.source = source

    def find_class(self, module: str, name: str) -> Any:
        # Protocol-2 pickles name builtins with their Python 2 module names (__builtin__.set).
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        elif module in _compat_pickle.IMPORT_MAPPING:
            module = _compat_pickle.IMPORT_MAPPING[module]
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"{self.source}: refusing to unpickle {module}.{name}: only numpy arrays and builtin "
                "containers are allowed in a ScenarioNet file") from None


def load_pickle(path: str | Path) -> Any:
    """Unpickle ``path`` with :class:`RestrictedUnpickler`; truncation and corruption raise
    :class:`ScenarioFormatError` naming the file."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return RestrictedUnpickler(fh, str(path)).load()
    except UnsafePickleError:
        raise
    except (EOFError, pickle.UnpicklingError, ValueError, TypeError, IndexError, KeyError,
            AttributeError, MemoryError, OverflowError) as e:
        raise ScenarioFormatError(f"{path}: not a readable pickle (truncated or corrupt?): "
                                  f"{type(e).__name__}: {e}") from e


_TRACK_STATE_KEYS = ("position", "heading", "velocity", "valid", "length", "width")


def _need(cond: bool, path: Path, problem: str) -> None:
    if not cond:
        raise ScenarioFormatError(f"{path}: {problem}")


def validate_scenario(d: Any, path: str | Path) -> dict:
    """Check the structure the loader relies on; returns ``d``.

    Required: ``tracks`` (id -> {type, state{position, heading, velocity, valid, length,
    width}}) with arrays of one common length, ``metadata.sdc_id`` naming one of the tracks,
    ``map_features`` (a dict), and a time base (``metadata.sample_rate`` or ``metadata.ts``).
    ``dynamic_map_states`` may be absent (no traffic lights).
    """
    path = Path(path)
    _need(isinstance(d, dict), path, f"top level must be a dict, got {type(d).__name__}")
    for key in ("tracks", "metadata", "map_features"):
        _need(key in d, path, f"missing key {key!r}")
        _need(isinstance(d[key], dict), path, f"{key!r} must be a dict, got {type(d[key]).__name__}")
    md = d["metadata"]
    _need("sdc_id" in md, path, "missing key 'metadata.sdc_id' (the ego's track id)")
    _need(md.get("sample_rate") is not None or md.get("ts") is not None, path,
          "missing time base: neither 'metadata.sample_rate' nor 'metadata.ts'")
    tracks = d["tracks"]
    _need(len(tracks) > 0, path, "'tracks' is empty")
    sdc = str(md["sdc_id"])
    _need(sdc in {str(k) for k in tracks}, path,
          f"ego id metadata.sdc_id={md['sdc_id']!r} is not among the {len(tracks)} tracks")
    length = None
    for tid, tr in tracks.items():
        where = f"tracks[{tid!r}]"
        _need(isinstance(tr, dict), path, f"{where} must be a dict")
        _need("type" in tr, path, f"missing key '{where}.type'")
        _need(isinstance(tr.get("state"), dict), path, f"missing key '{where}.state'")
        for k in _TRACK_STATE_KEYS:
            _need(k in tr["state"], path, f"missing key '{where}.state.{k}'")
            n = len(np.asarray(tr["state"][k]))
            length = n if length is None else length
            _need(n == length, path, f"'{where}.state.{k}' has {n} steps, other arrays {length}")
    ts = md.get("ts")
    if ts is not None:
        _need(len(np.asarray(ts)) == length, path,
              f"'metadata.ts' has {len(np.asarray(ts))} steps but the tracks have {length}")
    dyn = d.get("dynamic_map_states", {}) or {}
    _need(isinstance(dyn, dict), path, "'dynamic_map_states' must be a dict")
    for lid, light in dyn.items():
        _need(isinstance(light, dict) and isinstance(light.get("state"), dict)
              and "object_state" in light["state"], path,
              f"missing key 'dynamic_map_states[{lid!r}].state.object_state'")
    return d


def read_scenario(path: str | Path) -> dict:
    """Load and validate one ScenarioNet log (see :func:`validate_scenario`)."""
    return validate_scenario(load_pickle(path), path)
