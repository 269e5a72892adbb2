"""The project's YAML defaults (``conf/``) and the one way settings become typed objects.

Every default number lives in ``conf/``; library functions take their settings as arguments
(dataclasses or ``DictConfig``), and :func:`load_conf` gives the shipped defaults to code that
is not started through Hydra (tests, notebooks, benchmarks). :func:`read_config` turns a config
mapping into a frozen dataclass whose fields carry their types and bounds (the bounded types
below, or :func:`setting`), refusing unknown, missing and ill-typed keys with their full key path.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields
import subprocess
from pathlib import Path
from typing import Annotated, Any, TypeVar

from omegaconf import DictConfig, OmegaConf

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"

# Configs that others refer to by interpolation, under the key the entry points compose them at:
# the time base (``${time.dt}``) and the rules (the regression head's class thresholds).
SHARED_CONFIGS = {"time": "time/default", "planner.rules": "planner/rules"}
_REFERENCE = re.compile(r"^\$\{([\w.]+)\}$")


def load_conf(name: str, **overrides: Any) -> DictConfig:
    """Load ``conf/<name>.yaml`` (e.g. ``"planner/rules"``) and apply dotted ``overrides``.

    References to the shared configs (``${time.horizon}``) are replaced by their shipped values,
    as Hydra's composition would; other interpolations are left as they are."""
    cfg = OmegaConf.create(_with_shared_values(OmegaConf.to_container(_compose_group_config(name), resolve=False)))
    for key, value in overrides.items():
        OmegaConf.update(cfg, key, value, merge=False)
    return cfg


def _compose_group_config(name: str) -> DictConfig:
    """``conf/<name>.yaml`` with its own defaults list applied as Hydra would for a config of a
    group: ``- other`` (a config of the same group) and ``- sub: option`` (the config group
    ``<group>/sub`` at key ``sub``), merged in list order around ``_self_``."""
    path = CONF_DIR / f"{name}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"no config {name!r}: {path} does not exist")
    own = OmegaConf.load(path)
    defaults = own.pop("defaults", None) or []
    group = name.rpartition("/")[0]
    if not group:  # a primary config: its defaults are composed by Hydra (the entry points), not here
        return own
    parts, self_seen = [], False
    for entry in defaults:
        if entry == "_self_":
            parts.append(own)
            self_seen = True
        elif isinstance(entry, str):
            parts.append(_compose_group_config(f"{group}/{entry}" if group else entry))
        else:
            (sub, option), = dict(entry).items()
            if "@" in str(sub):  # a package override: only Hydra composes those
                continue
            parts.append(OmegaConf.create({sub: _compose_group_config(f"{group}/{sub}/{option}" if group else
                                                                      f"{sub}/{option}")}))
    if not self_seen:
        parts.append(own)
    return OmegaConf.merge(*parts) if parts else own


def _with_shared_values(node: Any) -> Any:
    if isinstance(node, dict):
        return {k: _with_shared_values(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_with_shared_values(v) for v in node]
    m = _REFERENCE.match(node) if isinstance(node, str) else None
    if m:
        for key, name in SHARED_CONFIGS.items():
            if m.group(1).startswith(key + "."):
                value = OmegaConf.select(OmegaConf.load(CONF_DIR / f"{name}.yaml"), m.group(1)[len(key) + 1:],
                                         throw_on_missing=True)
                if value is None:
                    raise KeyError(f"{node}: no such key in conf/{name}.yaml")
                return value
    return node


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the key (``key: problem``)."""

    def __init__(self, problem: str, key: str | None = None) -> None:
        self.key, self.problem = key, problem
        super().__init__(f"{key}: {problem}" if key else problem)


def require(cond: bool, key: str, problem: str) -> None:
    """Raise :class:`ConfigError` naming ``key`` unless ``cond`` holds."""
    if not cond:
        raise ConfigError(problem, key=key)


def require_int(value: Any, key: str, minimum: int | None = None, allow_none: bool = False) -> int | None:
    """``value`` as an int, refusing (naming ``key``) text, fractions and values below ``minimum``:
    ``2.7`` scenes must not silently become 2. Integral floats (``3.0``) are accepted."""
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (isinstance(value, float) and not value.is_integer()):
        raise ConfigError(f"must be a whole number{' or null' if allow_none else ''}, got {value!r}", key=key)
    out = int(value)
    if minimum is not None and out < minimum:
        raise ConfigError(f"must be >= {minimum}, got {out}", key=key)
    return out


# ---- the declarative reader -----------------------------------------------------------------
@dataclass(frozen=True)
class Bounds:
    """Limits of a number (or of every number of a list / range) read by :func:`read_config`."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None

    def check(self, v: float, key: str) -> None:
        require(self.ge is None or v >= self.ge, key, f"must be >= {self.ge}, got {v}")
        require(self.gt is None or v > self.gt, key, f"must be > {self.gt}, got {v}")
        require(self.le is None or v <= self.le, key, f"must be <= {self.le}, got {v}")
        require(self.lt is None or v < self.lt, key, f"must be < {self.lt}, got {v}")


def setting(default: Any = MISSING, *, ge: float | None = None, gt: float | None = None,
            le: float | None = None, lt: float | None = None, key: str | None = None) -> Any:
    """A dataclass field for :func:`read_config`: its bounds, its YAML ``key`` when that differs
    from the field's name, and an optional default (a key with a default may be left out)."""
    meta = {"bounds": Bounds(ge, gt, le, lt), "key": key}
    if default is MISSING:
        return field(metadata=meta)
    if isinstance(default, (list, dict, set)):
        raise TypeError("mutable default: use a tuple")
    return field(default=default, metadata=meta)


N = TypeVar("N")
# Bounded field types for read_config; on a list, range or mapping the bound holds for every number.
NonNegative = Annotated[N, Bounds(ge=0.0)]
Positive = Annotated[N, Bounds(gt=0.0)]
Probability = Annotated[float, Bounds(ge=0.0, le=1.0)]
NonNegativeInt = Annotated[int, Bounds(ge=0)]
PositiveInt = Annotated[int, Bounds(ge=1)]

T = TypeVar("T")


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def read_config(cls: type[T], data: Any, path: str = "", *, ignore: tuple[str, ...] = ("_target_",)) -> T:
    """Build the frozen dataclass ``cls`` from a mapping (plain or OmegaConf, resolved here).

    Each field is read by its annotated type: ``bool``, ``int`` (an integer, never a fraction),
    ``float`` (a finite number), ``str``, ``Literal[...]``, ``X | None``, tuples (``tuple[X, ...]``
    or fixed length), ``dict[str, X]``, nested dataclasses (a mapping), and classes with a
    ``from_config(value, path, bounds)`` hook (e.g. a ``[min, max]`` range). Bounds come from the
    field's type (``Positive[float]``) or from :func:`setting`. Unknown and missing keys are refused. Every error is a
    :class:`ConfigError` that names the full key path (``path.key.sub``). Cross-field checks
    belong in the dataclass's ``__post_init__`` (a ``ConfigError`` it raises is re-raised with
    the path prepended when it names a relative key).
    """
    if OmegaConf.is_config(data):
        data = OmegaConf.to_container(data, resolve=True)
    require(isinstance(data, Mapping), path or "config", f"expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls, include_extras=True)
    fs = [f for f in fields(cls) if f.init]
    keys = {(f.metadata.get("key") or f.name): f for f in fs}
    unknown = sorted(str(k) for k in data if k not in keys and k not in ignore)
    require(not unknown, _join(path, unknown[0]) if unknown else path,
            f"unknown key (known: {', '.join(sorted(keys))})")
    values: dict[str, Any] = {}
    for key, f in keys.items():
        if key not in data:
            require(f.default is not MISSING or f.default_factory is not MISSING, _join(path, key), "missing")
            continue
        values[f.name] = read_value(hints[f.name], data[key], _join(path, key), f.metadata.get("bounds") or Bounds())
    try:
        return cls(**values)
    except ConfigError as e:
        if path and e.key is not None and not e.key.startswith(path + "."):
            raise ConfigError(e.problem, key=_join(path, e.key)) from None
        raise


def read_value(tp: Any, v: Any, key: str, bounds: Bounds = Bounds()) -> Any:
    """One value of type ``tp`` at ``key`` (see :func:`read_config`)."""
    if OmegaConf.is_config(v):  # e.g. a list in the keyword arguments Hydra passes
        v = OmegaConf.to_container(v, resolve=True)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Annotated:
        return read_value(args[0], v, key, next((b for b in args[1:] if isinstance(b, Bounds)), bounds))
    if origin in (typing.Union, types.UnionType):
        if v is None and type(None) in args:
            return None
        rest = [a for a in args if a is not type(None)]
        require(v is not None, key, "must not be null")
        return read_value(rest[0] if len(rest) == 1 else typing.Union[tuple(rest)], v, key, bounds)
    if origin is typing.Literal:
        require(v in args, key, f"must be one of {', '.join(repr(a) for a in args)}, got {v!r}")
        return v
    if tp is Any:
        return v
    if tp is bool:
        require(isinstance(v, bool), key, f"expected true or false, got {v!r}")
        return v
    if tp is int:
        require(isinstance(v, int) and not isinstance(v, bool), key, f"expected an integer, got {v!r}")
        bounds.check(v, key)
        return int(v)
    if tp is float:
        require(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v), key,
                f"expected a finite number, got {v!r}")
        bounds.check(v, key)
        return float(v)
    if tp is str:
        require(isinstance(v, str), key, f"expected a string, got {v!r}")
        return v
    if origin is tuple:
        require(isinstance(v, (list, tuple)), key, f"expected a list, got {v!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(read_value(args[0], x, f"{key}[{i}]", bounds) for i, x in enumerate(v))
        require(len(v) == len(args), key, f"expected {len(args)} values, got {v!r}")
        return tuple(read_value(a, x, f"{key}[{i}]", bounds) for i, (a, x) in enumerate(zip(args, v)))
    if origin in (dict, Mapping):
        require(isinstance(v, Mapping), key, f"expected a mapping, got {v!r}")
        return {str(k): read_value(args[1], x, _join(key, str(k)), bounds) for k, x in v.items()}
    if hasattr(tp, "from_config"):
        return tp.from_config(v, key, bounds)
    if dataclasses.is_dataclass(tp):
        return read_config(tp, v, key)
    raise TypeError(f"{key}: read_config cannot read type {tp!r}")


def flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    """A nested mapping as ``{"a.b.c": value}`` (what two recorded configs are compared by)."""
    if isinstance(d, Mapping):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def describe_differences(old: Mapping[str, Any], new: Mapping[str, Any], shown: int = 6) -> str:
    """``"key: old -> new, ..."`` for the keys of two flat configs that differ ("" when none)."""
    diff = sorted(k for k in old.keys() | new.keys() if old.get(k, "<absent>") != new.get(k, "<absent>"))
    text = ", ".join(f"{k}: {old.get(k, '<absent>')!r} -> {new.get(k, '<absent>')!r}" for k in diff[:shown])
    return text + (f" (and {len(diff) - shown} more)" if len(diff) > shown else "")


def code_version() -> str:
    """The git commit of the code (``unknown`` outside a checkout)."""
    try:
        root = Path(__file__).resolve().parents[1]
        return subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"
