"""Tracks and traffic-light time series of a ScenarioNet log, on the scene time grid.

:func:`convert_tracks` stacks every track into ``[N, T, 7]`` states (``x, y, heading, vx, vy,
length, width``, world frame) with a validity mask, maps object types to SPARQ's four agent types
and resamples to ``dt`` when the log's step (``metadata.ts`` or ``metadata.sample_rate``)
differs. Without resampling, step ``k`` of the result *is* step ``k`` of the log (values copied
exactly). Resampling interpolates positions, velocities and sizes linearly and headings along
the shorter arc; a resampled step is valid only when both log steps around it are.
"""

from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sparq.scene.model import HEADING, LENGTH, STATE_DIM, VEHICLE, VX, VY, WIDTH, X, Y, wrap_angle
from sparq.scenes.scenarionet.config import ScenarioNetConfig
from sparq.scenes.scenarionet.reader import ScenarioFormatError

_EXACT = 1e-9


@dataclass(frozen=True)
class TimeGrid:
    """Where the scene grid's steps fall in the log: step ``k`` lies between log steps
    ``lo[k]`` and ``lo[k] + 1`` at fraction ``frac[k]`` (``frac == 0`` exactly on a log step)."""

    lo: np.ndarray  # [T] int64
    frac: np.ndarray  # [T] float64
    resampled: bool
    log_step: float  # s, the log's own step

    @property
    def num_steps(self) -> int:
        return len(self.lo)

    def interp(self, a: np.ndarray, angle: bool = False) -> np.ndarray:
        """``a [..., T_log, ...]`` (time on axis 1 when 2-D+, else axis 0) on the grid."""
        if not self.resampled:
            return a
        ax = 1 if a.ndim >= 2 else 0
        a0 = np.take(a, self.lo, axis=ax)
        a1 = np.take(a, np.minimum(self.lo + 1, a.shape[ax] - 1), axis=ax)
        shape = [1] * a.ndim
        shape[ax] = len(self.frac)
        f = self.frac.reshape(shape)
        if angle:
            return wrap_angle(a0 + f * wrap_angle(a1 - a0))
        return a0 + f * (a1 - a0)

    def interp_valid(self, v: np.ndarray) -> np.ndarray:
        if not self.resampled:
            return v
        v0 = v[:, self.lo]
        v1 = v[:, np.minimum(self.lo + 1, v.shape[1] - 1)]
        on_step = self.frac < _EXACT
        return np.where(on_step[None], v0, v0 & v1)

    def hold(self, a: np.ndarray) -> np.ndarray:
        """Zero-order hold (the log value at or before each grid step), time on axis 1."""
        if not self.resampled:
            return a
        idx = np.where(self.frac > 1 - _EXACT, self.lo + 1, self.lo)
        return a[:, np.minimum(idx, a.shape[1] - 1)]


def time_grid(meta: dict, num_log_steps: int, cfg: ScenarioNetConfig, path: Path) -> TimeGrid:
    """The scene grid (step ``cfg.dt``) over the log's time span."""
    if meta.get("ts") is not None:
        ts = np.asarray(meta["ts"], dtype=np.float64).reshape(-1)
    else:
        ts = np.arange(num_log_steps) * float(meta["sample_rate"])
    if num_log_steps < 2:
        raise ScenarioFormatError(f"{path}: the log has {num_log_steps} step(s); need at least 2")
    step = np.diff(ts)
    if not np.all(np.isfinite(ts)) or np.any(step <= 0):
        raise ScenarioFormatError(f"{path}: 'metadata.ts' must be finite and strictly increasing")
    log_step = float(np.median(step))
    if abs(log_step - cfg.dt) <= cfg.resample_tolerance:
        k = np.arange(num_log_steps)
        return TimeGrid(lo=k, frac=np.zeros(num_log_steps), resampled=False, log_step=log_step)
    n = int(np.floor((ts[-1] - ts[0]) / cfg.dt + 1e-6)) + 1
    t = ts[0] + np.arange(n) * cfg.dt
    lo = np.clip(np.searchsorted(ts, t + _EXACT, side="right") - 1, 0, num_log_steps - 2)
    frac = np.clip((t - ts[lo]) / (ts[lo + 1] - ts[lo]), 0.0, 1.0)
    frac = np.where(frac < 1e-6, 0.0, frac)
    return TimeGrid(lo=lo.astype(np.int64), frac=frac, resampled=True, log_step=log_step)


def stable_ids(raw_ids: list[str], path: Path) -> np.ndarray:
    """``int64`` ids: the number itself for numeric ids (Waymo), else a stable hash (tokens)."""
    if all(r.isdigit() and len(r) < 18 for r in raw_ids):
        ids = np.array([int(r) for r in raw_ids], dtype=np.int64)
    else:
        ids = np.array([int.from_bytes(hashlib.blake2b(r.encode(), digest_size=7).digest(), "little")
                        for r in raw_ids], dtype=np.int64)
    if len(np.unique(ids)) != len(ids):
        raise ScenarioFormatError(f"{path}: track ids collide after conversion to integers")
    return ids


@dataclass(frozen=True)
class LogTracks:
    """All tracks of one log on the scene grid."""

    raw_ids: tuple[str, ...]
    ids: np.ndarray  # [N] int64
    types: np.ndarray  # [N] int8
    states: np.ndarray  # [N, T, 7] float64, world frame
    valid: np.ndarray  # [N, T] bool
    ego: int  # row of the ego (metadata.sdc_id)
    grid: TimeGrid


def _column(state: dict, key: str, T: int, width: int, path: Path, tid: str) -> np.ndarray:
    try:
        a = np.asarray(state[key], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ScenarioFormatError(f"{path}: tracks[{tid!r}].state.{key} is not numeric: {e}") from e
    a = a.reshape(T, -1)
    if a.shape[1] < width:
        raise ScenarioFormatError(f"{path}: tracks[{tid!r}].state.{key} has {a.shape[1]} columns, "
                                  f"need {width}")
    return a[:, :width]


def convert_tracks(d: dict, cfg: ScenarioNetConfig, path: Path, grid: TimeGrid) -> LogTracks:
    """Stack, clean and (if needed) resample the tracks of log ``d``."""
    raw_ids = sorted(str(k) for k in d["tracks"])
    by_id = {str(k): v for k, v in d["tracks"].items()}
    N = len(raw_ids)
    T = len(np.asarray(by_id[raw_ids[0]]["state"]["valid"]))
    states = np.zeros((N, T, STATE_DIM))
    valid = np.zeros((N, T), bool)
    types = np.zeros(N, np.int8)
    ac = cfg.agents
    for i, tid in enumerate(raw_ids):
        st = by_id[tid]["state"]
        states[i, :, X:Y + 1] = _column(st, "position", T, 2, path, tid)
        states[i, :, HEADING] = _column(st, "heading", T, 1, path, tid)[:, 0]
        states[i, :, VX:VY + 1] = _column(st, "velocity", T, 2, path, tid)
        states[i, :, LENGTH] = _column(st, "length", T, 1, path, tid)[:, 0]
        states[i, :, WIDTH] = _column(st, "width", T, 1, path, tid)[:, 0]
        valid[i] = _column(st, "valid", T, 1, path, tid)[:, 0] > 0.5
        types[i] = ac.types.get(str(by_id[tid].get("type")), ac.other_type)
    finite = np.all(np.isfinite(states), axis=2)
    valid &= finite
    states[~finite] = 0.0
    states[..., HEADING] = wrap_angle(states[..., HEADING])
    if ac.repair_end_velocity:
        _repair_end_velocity(states, valid)
    if ac.swap_wide_vehicles:
        _swap_wide_vehicles(states, valid, types)
    if grid.resampled:
        heading = grid.interp(states[..., HEADING], angle=True)
        states = grid.interp(states)
        states[..., HEADING] = heading
        valid = grid.interp_valid(valid)
    speed = np.hypot(states[..., VX], states[..., VY])
    sane = ((speed <= ac.max_speed) & (states[..., LENGTH] > 0) & (states[..., WIDTH] > 0)
            & (states[..., LENGTH] < ac.max_size) & (states[..., WIDTH] < ac.max_size))
    valid &= sane
    ego = raw_ids.index(str(d["metadata"]["sdc_id"]))
    return LogTracks(raw_ids=tuple(raw_ids), ids=stable_ids(raw_ids, path), types=types,
                     states=states, valid=valid, ego=ego, grid=grid)


def _swap_wide_vehicles(states: np.ndarray, valid: np.ndarray, types: np.ndarray) -> None:
    """In place: a vehicle track whose box is wider than long (median over valid steps) has
    length and width swapped (the nuScenes converter stores its ego as 1.73 m long, 4.08 m
    wide); vehicles are longer than wide along their heading."""
    masked = np.where(valid[..., None], states[..., LENGTH:WIDTH + 1], np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: never-valid tracks
        med = np.nanmedian(masked, axis=1)  # [N, 2]
    swap = (types == VEHICLE) & (med[:, 1] > med[:, 0])
    states[swap, :, LENGTH], states[swap, :, WIDTH] = states[swap, :, WIDTH].copy(), states[swap, :, LENGTH].copy()


def _repair_end_velocity(states: np.ndarray, valid: np.ndarray) -> None:
    """In place: a velocity of exactly zero on the last valid step of a track segment whose
    previous step moved is a converter artefact (nuScenes); hold the previous velocity."""
    nxt_invalid = np.ones_like(valid)
    nxt_invalid[:, :-1] = ~valid[:, 1:]
    prev_valid = np.zeros_like(valid)
    prev_valid[:, 1:] = valid[:, :-1]
    v = states[..., VX:VY + 1]
    zero = np.all(v == 0.0, axis=-1)
    prev_v = np.zeros_like(v)
    prev_v[:, 1:] = v[:, :-1]
    moving = np.any(prev_v != 0.0, axis=-1)
    fix = valid & nxt_invalid & prev_valid & zero & moving
    v[fix] = prev_v[fix]


def convert_light_series(d: dict, cfg: ScenarioNetConfig, path: Path, grid: TimeGrid,
                         num_log_steps: int) -> tuple[list[str], np.ndarray]:
    """Raw ids of the lanes each light controls and their states ``[G, T]`` (int8 codes).

    Missing entries (``None``) are unknown (0); a series shorter than the log holds its last
    entry. An unlisted state name raises :class:`ScenarioFormatError`.
    """
    dyn = d.get("dynamic_map_states") or {}
    lanes: list[str] = []
    series = []
    for key in sorted(dyn, key=str):
        light = dyn[key]
        lane = light.get("lane")
        if lane is None:
            continue
        raw = list(light["state"]["object_state"])
        codes = np.zeros(num_log_steps, np.int8)
        for k in range(num_log_steps):
            s = raw[min(k, len(raw) - 1)] if raw else None
            if s is None:
                continue
            if str(s) not in cfg.light_states:
                raise ScenarioFormatError(
                    f"{path}: unknown traffic-light state {s!r} in dynamic_map_states[{key!r}]; "
                    "add it to generator.lights.states")
            codes[k] = cfg.light_states[str(s)]
        lanes.append(str(lane))
        series.append(codes)
    arr = np.array(series, np.int8).reshape(len(series), num_log_steps)
    return lanes, grid.hold(arr) if len(series) else np.zeros((0, grid.num_steps), np.int8)
