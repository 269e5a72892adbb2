"""Lookup tables of the reachability baselines: solved with ``hj_reachability``, cached as npz.

Three kinds of table, each for one moving agent type (vehicle, cyclist, pedestrian):

- ``frt3d``: the forward reachable set of the unicycle at constant speed, ``(x, y, th)``
  relative to the reported pose, solved at unit speed. At speed ``v`` the same controls give
  positions exactly ``v`` times those at speed 1 (the headings do not depend on ``v``), so the
  set at speed ``v`` is the unit set scaled by ``v``: one table is the value function
  parameterised by ``v``, exact at every speed.
- ``frt4d``: the forward reachable set of ``(x, y, th, v)`` with bounded acceleration and turn
  rate, the speed kept in the type's range. One table per reported-speed interval of
  ``frt4d.speed_edges``; its initial set holds every speed of the interval, so its tube bounds
  the tube of any reported speed inside it.
- ``game``: the backward reachable tube of the two-player game in relative coordinates (the
  agent's position in the ego frame and the heading difference, hj_reachability's ``Air3d``
  dynamics), both players at constant speed, solved at unit total speed ``v_ego + v_agent``
  (positions scale with the speeds exactly as above) for each speed share
  ``v_agent / (v_ego + v_agent)`` of ``game.speed_shares``. The target is the origin
  (``l = |p|``): the value is the closest approach the players can force within the horizon,
  so the value at collision radius ``R`` is ``value - R`` for every ``R``.

A forward reachable set is the backward reachable set of the time-reversed dynamics with the
control reaching for the target. For the FRTs only what the query needs is stored: at every
plan step ``t_k`` the set of positions the agent can occupy at ``t_k`` (the 4D/3D value's
sub-zero set projected to ``(x, y)``), as a signed distance (m, negative inside) on the
``(x, y)`` grid, and its bounding box (the distance to the box bounds the signed distance from
below outside the grid).

Tables are built on first use (or all at once by ``python -m sparq.evaluation.baselines.build``)
with a progress bar and cached as npz without pickle, named by a hash of everything that
defines them (the table's settings, the file format, the hj_reachability version): a changed
config gives a new name, hence a rebuild. Files are written atomically.
"""

from __future__ import annotations

import fcntl
import functools
import hashlib
import json
import logging
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
import numpy as np
from scipy.ndimage import distance_transform_edt

from sparq.evaluation.baselines.config import MOVING_TYPES, BaselineConfig

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
KINDS = ("frt3d", "frt4d", "game")


class TableBuildError(RuntimeError):
    """A table cannot be built as configured (e.g. its reachable set reaches the grid's border)."""


# ---------------------------------------------------------------------------------------------
# tables as the query sees them
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class FrtTable:
    """Positions reachable at each plan step, as a signed distance on an (x, y) grid.

    ``sdf[k]`` is the signed distance (m, negative inside; unit-speed metres for ``frt3d``) to
    the set of positions reachable at ``t_k = k * dt``, in the frame of the reported pose
    (x ahead). ``bbox[k]`` = (xmin, xmax, ymin, ymax) of that set.
    """

    sdf: np.ndarray  # [K+1, nx, ny] float32
    lo: np.ndarray  # [2] grid origin (x, y)
    spacing: np.ndarray  # [2]
    bbox: np.ndarray  # [K+1, 4]
    speed_interval: np.ndarray  # [2] reported speeds the table covers (frt3d: [0, inf], scaled)
    path: Path | None = None

    @property
    def cell(self) -> float:
        """Largest grid spacing (one grid cell)."""
        return float(self.spacing.max())

    @property
    def nbytes(self) -> int:
        return int(self.sdf.nbytes + self.bbox.nbytes)


@dataclass(frozen=True, eq=False)
class GameTable:
    """Value (closest forced approach, unit total speed) of the relative state per speed share."""

    value: np.ndarray  # [S, nx, ny, npsi] float32
    lo: np.ndarray  # [3] grid origin (x, y, psi)
    spacing: np.ndarray  # [3]
    shares: np.ndarray  # [S] v_agent / (v_ego + v_agent)
    horizon: float
    path: Path | None = None

    @property
    def nbytes(self) -> int:
        return int(self.value.nbytes)


# ---------------------------------------------------------------------------------------------
# table specifications: every number that defines a table
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TableSpec:
    kind: str
    agent: str
    index: int  # speed interval (frt4d), 0 otherwise
    params: dict

    @property
    def key(self) -> str:
        from importlib.metadata import version
        blob = json.dumps({"format": FORMAT_VERSION, "hj_reachability": version("hj_reachability"),
                           **asdict(self)}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:20]

    @property
    def filename(self) -> str:
        return f"{self.kind}_{self.agent}_{self.index}_{self.key}.npz"

    @property
    def label(self) -> str:
        return f"{self.kind} {self.agent}" + (f" speeds {self.params['speed_interval']}" if self.kind == "frt4d" else "")


def _solver_params(cfg: BaselineConfig) -> dict:
    return {"accuracy": cfg.accuracy, "cfl": cfg.cfl, "initial_cells": cfg.initial_cells,
            "border_cells": cfg.border_cells}


def _axis(lo: float, hi: float, n: int, pad_cells: float) -> tuple[float, float]:
    """Extent [lo', hi'] of an n-node axis holding [lo, hi] with pad_cells cells on each side."""
    cell = (hi - lo) / (n - 1 - 2 * pad_cells)
    return lo - pad_cells * cell, hi + pad_cells * cell


def _frt_extent(reach: float, max_speed: float, turn: float, horizon: float, grid: tuple[int, ...],
                pad_cells: float) -> list:
    """Padded (x, y) box of the positions a unicycle reaches within ``horizon`` from the origin
    heading along x: at most ``reach`` from the origin, and since ``|th(s)| <= turn * s`` it
    moves backwards (``cos th < 0``) only after ``pi / (2 turn)`` and sideways at most
    ``max_speed * int_0^T min(1, sin(turn * s)) ds``."""
    quarter = math.pi / (2 * turn)
    x_lo = -max_speed * max(0.0, horizon - quarter)
    y_hi = min(reach, max_speed * ((1 - math.cos(turn * min(horizon, quarter))) / turn + max(0.0, horizon - quarter)))
    # square cells: the initial set and the margins are a number of cells in every direction
    cell = max((reach - x_lo) / (grid[0] - 1 - 2 * pad_cells), 2 * y_hi / (grid[1] - 1 - 2 * pad_cells))
    xc, hx, hy = 0.5 * (x_lo + reach), 0.5 * cell * (grid[0] - 1), 0.5 * cell * (grid[1] - 1)
    return [[xc - hx, xc + hx], [-hy, hy]]


def _pad_cells(cfg: BaselineConfig) -> float:
    return cfg.initial_cells + cfg.border_cells + 1.0


def frt3d_spec(cfg: BaselineConfig, agent: str) -> TableSpec:
    b = cfg.agents[agent]
    ext = _frt_extent(cfg.plan_horizon, 1.0, b.max_turn_rate, cfg.plan_horizon, cfg.frt3d.grid, _pad_cells(cfg))
    return TableSpec("frt3d", agent, 0, {
        "max_turn_rate": b.max_turn_rate, "steps": cfg.plan_steps, "dt": cfg.plan_dt,
        "grid": list(cfg.frt3d.grid), "extent": ext, "solver": _solver_params(cfg)})


def frt4d_specs(cfg: BaselineConfig, agent: str) -> list[TableSpec]:
    b = cfg.agents[agent]
    edges = cfg.frt4d.speed_edges[agent]
    T = cfg.plan_horizon
    out = []
    for i, (v_lo, v_hi) in enumerate(zip(edges, edges[1:])):
        # farthest distance in T: full throttle from v_hi up to the max speed
        t_sat = min(T, (b.speed[1] - v_hi) / b.accel[1]) if b.accel[1] > 0 else 0.0
        reach = v_hi * t_sat + 0.5 * b.accel[1] * t_sat ** 2 + b.speed[1] * (T - t_sat)
        # the 4D set spreads a few cells beyond its analytic bound (numerical dissipation over
        # 5 s on a coarse grid): border_cells more cells of room
        ext = _frt_extent(reach, b.speed[1], b.max_turn_rate, T, cfg.frt4d.grid, _pad_cells(cfg) + cfg.border_cells)
        out.append(TableSpec("frt4d", agent, i, {
            "max_turn_rate": b.max_turn_rate, "accel": list(b.accel), "speed": list(b.speed),
            "speed_interval": [v_lo, v_hi], "steps": cfg.plan_steps, "dt": cfg.plan_dt,
            "grid": list(cfg.frt4d.grid), "extent": ext, "solver": _solver_params(cfg)}))
    return out


def game_spec(cfg: BaselineConfig, agent: str, extent_factor: float) -> TableSpec:
    T = cfg.game.duration
    r = _axis(-extent_factor * T, extent_factor * T, cfg.game.grid[0], cfg.border_cells)
    return TableSpec("game", agent, 0, {
        "horizon": T, "ego_max_turn_rate": cfg.game.ego_max_turn_rate,
        "agent_max_turn_rate": cfg.agents[agent].max_turn_rate, "ego_mode": cfg.game.ego_mode,
        "agent_mode": cfg.game.agent_mode, "grid": list(cfg.game.grid), "extent": [list(r), list(r)],
        "shares": list(cfg.game.speed_shares), "solver": _solver_params(cfg)})


def all_specs(cfg: BaselineConfig, kinds: tuple[str, ...] = KINDS) -> list[TableSpec]:
    """Every table the baselines of ``kinds`` need, for every moving agent type."""
    out: list[TableSpec] = []
    for agent in MOVING_TYPES:
        if "frt3d" in kinds:
            out.append(frt3d_spec(cfg, agent))
        if "frt4d" in kinds:
            out.extend(frt4d_specs(cfg, agent))
        if "game" in kinds:
            out.append(game_spec(cfg, agent, cfg.game.extent))
    return out


# ---------------------------------------------------------------------------------------------
# dynamics (hj_reachability)
# ---------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def _dynamics():
    """The hj_reachability dynamics classes (jax is imported only when a table is built)."""
    import jax.numpy as jnp
    import hj_reachability as hj

    class ReversedUnicycle3D(hj.ControlAndDisturbanceAffineDynamics):
        """Time-reversed constant-speed unicycle ``(x, y, th)``: its backward reachable set with
        the control reaching for the target is the forward reachable set of the unicycle."""

        def __init__(self, speed: float, max_turn_rate: float):
            self.speed = speed
            self.params = ("3d", speed, max_turn_rate)
            super().__init__("min", "max", hj.sets.Box(jnp.array([-max_turn_rate]), jnp.array([max_turn_rate])),
                             hj.sets.Box(jnp.zeros(1), jnp.zeros(1)))

        def open_loop_dynamics(self, state, time):
            return jnp.array([-self.speed * jnp.cos(state[2]), -self.speed * jnp.sin(state[2]), 0.0])

        def control_jacobian(self, state, time):
            return jnp.array([[0.0], [0.0], [-1.0]])

        def disturbance_jacobian(self, state, time):
            return jnp.zeros((3, 1))

        # equal parameters, equal dynamics: jax compiles the solver step once for them
        __hash__ = lambda self: hash(self.params)  # noqa: E731
        __eq__ = lambda self, other: type(self) is type(other) and self.params == other.params  # noqa: E731

    class ReversedUnicycle4D(hj.ControlAndDisturbanceAffineDynamics):
        """Time-reversed unicycle ``(x, y, th, v)`` with controls ``(omega, a)``; the grid's speed
        axis spans the type's speed range, so only trajectories within it are reachable (the same
        set as a unicycle whose speed saturates, since a = 0 is admissible)."""

        def __init__(self, max_turn_rate: float, accel: tuple[float, float]):
            self.params = ("4d", max_turn_rate, tuple(accel))
            super().__init__("min", "max",
                             hj.sets.Box(jnp.array([-max_turn_rate, accel[0]]), jnp.array([max_turn_rate, accel[1]])),
                             hj.sets.Box(jnp.zeros(1), jnp.zeros(1)))

        def open_loop_dynamics(self, state, time):
            return jnp.array([-state[3] * jnp.cos(state[2]), -state[3] * jnp.sin(state[2]), 0.0, 0.0])

        def control_jacobian(self, state, time):
            return jnp.array([[0.0, 0.0], [0.0, 0.0], [-1.0, 0.0], [0.0, -1.0]])

        def disturbance_jacobian(self, state, time):
            return jnp.zeros((4, 1))

        __hash__ = lambda self: hash(self.params)  # noqa: E731
        __eq__ = lambda self, other: type(self) is type(other) and self.params == other.params  # noqa: E731

    return hj, ReversedUnicycle3D, ReversedUnicycle4D


def _grid(hj, extent: list, shape: tuple[int, ...], periodic: tuple[int, ...]):
    lo = np.array([e[0] for e in extent], dtype=np.float64)
    hi = np.array([e[1] for e in extent], dtype=np.float64)
    return hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(lo, hi), tuple(shape), periodic_dims=periodic)


def _settings(hj, params: dict, tube: bool):
    kw = {"CFL_number": params["cfl"]}
    if tube:
        kw["hamiltonian_postprocessor"] = hj.solver.backwards_reachable_tube
    return hj.SolverSettings.with_accuracy(params["accuracy"], **kw)


def _signed_distance(inside: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """Signed distance (negative inside) of a boolean (x, y) mask, the boundary half-way between
    inside and outside nodes."""
    h = 0.5 * float(spacing.min())
    if not inside.any():
        raise TableBuildError("a reachable set vanished on the grid (too coarse for the initial set)")
    out = distance_transform_edt(~inside, sampling=spacing) - h
    ins = distance_transform_edt(inside, sampling=spacing) - h
    return np.where(inside, -ins, out).astype(np.float32)


def _bbox(inside: np.ndarray, xs: np.ndarray, ys: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    ix = np.flatnonzero(inside.any(axis=1))
    iy = np.flatnonzero(inside.any(axis=0))
    return np.array([xs[ix[0]] - spacing[0], xs[ix[-1]] + spacing[0],
                     ys[iy[0]] - spacing[1], ys[iy[-1]] + spacing[1]])


def _check_border(inside: np.ndarray, spec: TableSpec, cells: int, step: int) -> None:
    b = cells
    if inside[:b].any() or inside[-b:].any() or inside[:, :b].any() or inside[:, -b:].any():
        raise TableBuildError(
            f"{spec.label}: the reachable set at step {step} comes within {cells} cells of the grid's "
            f"border {spec.params['extent']}; enlarge the grid (baseline.{spec.kind}.grid) or the border")


def _solve_frt(spec: TableSpec, bar) -> dict:
    hj, Rev3, Rev4 = _dynamics()
    import jax.numpy as jnp
    p = spec.params
    s = p["solver"]
    if spec.kind == "frt3d":
        extent = p["extent"] + [[-math.pi, math.pi]]
        dyn = Rev3(1.0, p["max_turn_rate"])
    else:
        extent = p["extent"] + [[-math.pi, math.pi], list(p["speed"])]
        dyn = Rev4(p["max_turn_rate"], tuple(p["accel"]))
    grid = _grid(hj, extent, tuple(p["grid"]), (2,))
    xs, ys = (np.asarray(c) for c in grid.coordinate_vectors[:2])
    spacing = np.array([float(grid.spacings[0]), float(grid.spacings[1])])
    st = grid.states
    r = s["initial_cells"] * float(spacing.max())
    r_th = s["initial_cells"] * float(grid.spacings[2])
    th = jnp.angle(jnp.exp(1j * st[..., 2]))
    terms = [jnp.hypot(st[..., 0], st[..., 1]) / r, jnp.abs(th) / r_th]
    if spec.kind == "frt4d":
        r_v = s["initial_cells"] * float(grid.spacings[3])
        v_lo, v_hi = p["speed_interval"]
        terms.append(jnp.maximum(jnp.maximum(v_lo - st[..., 3], st[..., 3] - v_hi), 0.0) / r_v)
    values = r * (jnp.max(jnp.stack(terms), axis=0) - 1.0)
    settings = _settings(hj, s, tube=True)
    axes = tuple(range(2, len(extent)))
    K, dt = p["steps"], p["dt"]
    sdf = np.empty((K + 1, len(xs), len(ys)), np.float32)
    bbox = np.empty((K + 1, 4))
    for k in range(K + 1):
        if k > 0:
            values = hj.step(settings, dyn, grid, -(k - 1) * dt, values, -k * dt, progress_bar=False)
        inside = np.asarray(jnp.min(values, axis=axes)) <= 0.0
        _check_border(inside, spec, s["border_cells"], k)
        sdf[k] = _signed_distance(inside, spacing)
        bbox[k] = _bbox(inside, xs, ys, spacing)
        bar.update(1)
    interval = [0.0, np.inf] if spec.kind == "frt3d" else p["speed_interval"]
    return {"sdf": sdf, "lo": np.array([xs[0], ys[0]]), "spacing": spacing, "bbox": bbox,
            "speed_interval": np.array(interval, dtype=np.float64)}


def _solve_game(spec: TableSpec, bar, chunks: int) -> dict:
    hj, _, _ = _dynamics()
    import jax.numpy as jnp
    p = spec.params
    grid = _grid(hj, p["extent"] + [[-math.pi, math.pi]], tuple(p["grid"]), (2,))
    settings = _settings(hj, p["solver"], tube=True)
    T = p["horizon"]
    out = []
    for share in p["shares"]:
        dyn = hj.systems.Air3d(evader_speed=1.0 - share, pursuer_speed=share,
                               evader_max_turn_rate=p["ego_max_turn_rate"],
                               pursuer_max_turn_rate=p["agent_max_turn_rate"],
                               control_mode=p["ego_mode"], disturbance_mode=p["agent_mode"])
        values = jnp.hypot(grid.states[..., 0], grid.states[..., 1])
        for c in range(chunks):
            values = hj.step(settings, dyn, grid, -T * c / chunks, values, -T * (c + 1) / chunks,
                             progress_bar=False)
            bar.update(1)
        out.append(np.asarray(values, dtype=np.float32))
    return {"value": np.stack(out), "lo": np.array([float(c[0]) for c in grid.coordinate_vectors]),
            "spacing": np.array([float(s) for s in grid.spacings]),
            "shares": np.array(p["shares"], dtype=np.float64), "horizon": np.float64(T)}


GAME_CHUNKS = 10  # progress-bar updates per game solve


def _work(spec: TableSpec) -> int:
    return spec.params["steps"] + 1 if spec.kind != "game" else GAME_CHUNKS * len(spec.params["shares"])


# ---------------------------------------------------------------------------------------------
# cache
# ---------------------------------------------------------------------------------------------
def _save(path: Path, arrays: dict, spec: TableSpec) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, spec=np.array(json.dumps(asdict(spec), sort_keys=True)), **arrays)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _load(path: Path, spec: TableSpec) -> dict | None:
    """The arrays of a cached table, or None when absent or unreadable (it is then rebuilt)."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["spec"]) != json.dumps(asdict(spec), sort_keys=True):
                log.warning("%s: stored settings differ from its name's; rebuilding", path)
                return None
            return {k: z[k] for k in z.files if k != "spec"}
    except (OSError, ValueError, KeyError) as e:
        log.warning("%s: unreadable table (%s); rebuilding", path, e)
        return None


def _as_table(spec: TableSpec, a: dict, path: Path):
    if spec.kind == "game":
        return GameTable(value=a["value"], lo=a["lo"], spacing=a["spacing"], shares=a["shares"],
                         horizon=float(a["horizon"]), path=path)
    return FrtTable(sdf=a["sdf"], lo=a["lo"], spacing=a["spacing"], bbox=a["bbox"],
                    speed_interval=a["speed_interval"], path=path)


def _progress(total: int, desc: str, enabled: bool):
    from tqdm.auto import tqdm
    return tqdm(total=total, desc=desc, unit="step", disable=not enabled)


def load_tables(specs: list[TableSpec], cache_dir: Path, build: bool = True,
                progress: bool = True) -> list:
    """The tables of ``specs`` from ``cache_dir``, building (with a progress bar) and caching those
    that are missing. ``build=False`` refuses a missing table instead."""
    cache_dir = Path(cache_dir)
    loaded = [_load(cache_dir / s.filename, s) for s in specs]
    todo = [i for i, a in enumerate(loaded) if a is None]
    if todo and not build:
        raise FileNotFoundError(f"baseline tables missing in {cache_dir}: {[specs[i].filename for i in todo]}; "
                                "build them with python -m sparq.evaluation.baselines.build")
    if todo:
        cache_dir.mkdir(parents=True, exist_ok=True)
        # One builder per cache folder at a time; whoever waited finds the others' tables.
        with open(cache_dir / ".build.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            loaded = [a if a is not None else _load(cache_dir / s.filename, s) for s, a in zip(specs, loaded)]
            todo = [i for i, a in enumerate(loaded) if a is None]
            with _progress(sum(_work(specs[i]) for i in todo), "reachability tables", progress and bool(todo)) as bar:
                for i in todo:
                    s = specs[i]
                    bar.set_postfix_str(s.label)
                    arrays = _solve_game(s, bar, GAME_CHUNKS) if s.kind == "game" else _solve_frt(s, bar)
                    _save(cache_dir / s.filename, arrays, s)
                    loaded[i] = arrays
    return [_as_table(s, a, cache_dir / s.filename) for s, a in zip(specs, loaded)]


__all__ = ["FrtTable", "GameTable", "TableSpec", "TableBuildError", "frt3d_spec", "frt4d_specs",
           "game_spec", "all_specs", "load_tables", "KINDS"]
