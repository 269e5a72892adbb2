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
defines them (the table's settings, the file format, the hj_reachability version, the source
code of the solver: ``SOLVER_CODE``): a changed config or solver gives a new name, hence a
rebuild. Files are written atomically. On load each file is checked against its spec
(``validate_table``); a damaged one (unreadable, truncated, empty, or with arrays no such table
could hold) is rebuilt with a warning naming it and the problem, or
refused by a ``TableCacheError`` saying the same when tables must not be built.
"""

from __future__ import annotations

import fcntl
import functools
import hashlib
import inspect
import json
import logging
import marshal
import math
import os
import zipfile
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NoReturn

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
# the solver's code is part of a table's identity
# ---------------------------------------------------------------------------------------------
# What computes a table's arrays from its spec: the functions (their source text) and the module
# constants they use. Their hash is part of every table's cache key, so that a changed solver
# gives new file names, hence a rebuild, instead of the tables an older solver cached.
SOLVER_CODE = ("_dynamics", "_grid", "_settings", "_signed_distance", "_bbox", "_solve_frt", "_solve_game",
               "GAME_CHUNKS")


def _code_text(name: str) -> str:
    """Source text of the module-level function ``name`` (its bytecode where the source is not
    installed), or ``name = repr(value)`` for a constant."""
    obj = globals()[name]
    if not callable(obj):
        return f"{name} = {obj!r}"
    try:
        return inspect.getsource(obj)  # unwraps functools.lru_cache
    except (OSError, TypeError):
        return marshal.dumps(inspect.unwrap(obj).__code__).hex()


@functools.lru_cache(maxsize=None)
def solver_hash() -> str:
    """Hash of the code of ``SOLVER_CODE`` (computed once per process; tests that swap a
    solver function call ``solver_hash.cache_clear()``)."""
    text = "\n".join(f"# {name}\n{_code_text(name)}" for name in SOLVER_CODE)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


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
                           "solver_code": solver_hash(), **asdict(self)}, sort_keys=True)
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
class TableCacheError(ValueError):
    """A cached table file is unreadable, or its arrays are not what its spec implies."""

    def __init__(self, path: Path | str, problem: str):
        super().__init__(path, problem)  # both in args: the error pickles (worker processes)
        self.path, self.problem = Path(path), problem

    def __str__(self) -> str:
        return f"{self.path}: {self.problem}"


def _layout(spec: TableSpec) -> dict[str, tuple[tuple[int, ...], type | None]]:
    """Shape and dtype (None: any float) of every array a table of ``spec`` stores, as
    ``_solve_frt`` / ``_solve_game`` make them."""
    g = tuple(spec.params["grid"])
    if spec.kind == "game":
        S = len(spec.params["shares"])
        return {"value": ((S, *g), np.float32), "lo": ((3,), None), "spacing": ((3,), None),
                "shares": ((S,), None), "horizon": ((), None)}
    K1 = spec.params["steps"] + 1
    return {"sdf": ((K1, g[0], g[1]), np.float32), "lo": ((2,), None), "spacing": ((2,), None),
            "bbox": ((K1, 4), None), "speed_interval": ((2,), None)}


def _lattice(spec: TableSpec) -> tuple[np.ndarray, np.ndarray]:
    """Origin and spacing of the grid axes a table stores (x, y; and the periodic heading
    difference for the game), as hj_reachability lays them out from the spec's extent."""
    ext = [list(e) for e in spec.params["extent"]]
    n = list(spec.params["grid"][:2])
    lo = [e[0] for e in ext]
    spacing = [(e[1] - e[0]) / (k - 1) for e, k in zip(ext, n)]
    if spec.kind == "game":  # periodic: no node at +pi
        lo.append(-math.pi)
        spacing.append(2 * math.pi / spec.params["grid"][2])
    return np.array(lo), np.array(spacing)


def _first(mask: np.ndarray) -> tuple[int, ...]:
    """Index of the first True of ``mask``."""
    return tuple(int(i) for i in np.unravel_index(int(np.argmax(mask)), mask.shape))


def validate_table(spec: TableSpec, arrays: dict, path: Path | str) -> None:
    """Check that ``arrays`` (read from ``path``) are a table ``spec`` could have produced:
    every array present with its dtype and exact shape, finite values, the grid of the spec, and
    the bounds that hold by construction. Raises TableCacheError naming the file, the array and
    the problem, so that a damaged file is rebuilt (or refused) instead of being queried."""
    def fail(name: str, problem: str) -> NoReturn:
        raise TableCacheError(path, f"array {name!r} {problem}")

    along = (f"{len(spec.params['shares'])} speed shares" if spec.kind == "game"
             else f"{spec.params['steps']} plan steps")
    for name, (shape, dtype) in _layout(spec).items():
        if name not in arrays:
            raise TableCacheError(path, f"array {name!r} missing (the file holds {sorted(arrays)})")
        a = arrays[name]
        if (a.dtype != dtype) if dtype is not None else (a.dtype.kind != "f"):
            fail(name, f"has dtype {a.dtype}, expected {np.dtype(dtype) if dtype else 'a float dtype'}")
        if a.shape != shape:
            fail(name, f"has shape {a.shape}, expected {shape} from the spec's grid {spec.params['grid']} "
                       f"and its {along}")
        bad = ~np.isfinite(a)
        if spec.kind == "frt3d" and name == "speed_interval":
            bad[1] = False  # [0, inf]: the unit-speed table scales to every speed
        if bad.any():
            at = _first(bad)
            fail(name, f"has {int(bad.sum())} non-finite values ({a[at]} at index {at})")

    lo, spacing = _lattice(spec)
    cell = float(spacing[:2].max())
    for name, want in (("lo", lo), ("spacing", spacing)):
        if not np.allclose(arrays[name], want, rtol=1e-6, atol=1e-3 * cell):
            fail(name, f"is {arrays[name].tolist()}, the spec's grid implies {want.tolist()}")

    if spec.kind == "game":
        p = spec.params
        for name, want in (("shares", np.array(p["shares"], float)), ("horizon", np.float64(p["horizon"]))):
            if not np.array_equal(arrays[name], want):
                fail(name, f"is {np.asarray(arrays[name]).tolist()}, the spec says {want.tolist()}")
        # The value is the closest approach within the horizon at unit total speed: between
        # max(0, |p| - T) and |p| (the distance now); numerical dissipation moves it a little
        # (under a cell in the tables built so far), border_cells cells are allowed.
        v = arrays["value"]
        xs, ys = (arrays["lo"][i] + arrays["spacing"][i] * np.arange(v.shape[i + 1]) for i in (0, 1))
        dist = np.hypot(xs[:, None], ys[None, :])[None, :, :, None]
        tol = p["solver"]["border_cells"] * cell
        out = np.maximum(v - (dist + tol), np.maximum(dist - p["horizon"], 0.0) - tol - v)
        if (out > 0).any():
            at = _first(out == out.max())
            fail("value", f"has {int((out > 0).sum())} values outside [max(0, |p| - T), |p|] +- {tol:.3g} m "
                          f"(closest approach at unit speed, T = {p['horizon']}): {v[at]} at index {at}, "
                          f"|p| = {float(dist[(0, *at[1:3], 0)]):.3g} m")
        return

    interval = [0.0, np.inf] if spec.kind == "frt3d" else spec.params["speed_interval"]
    if not np.array_equal(arrays["speed_interval"], np.array(interval, float)):
        fail("speed_interval", f"is {arrays['speed_interval'].tolist()}, the spec says {interval}")
    sdf, bbox = arrays["sdf"], arrays["bbox"]
    # a signed distance on the grid is at most the grid's diagonal
    ext = np.array(spec.params["extent"], float)
    diag = float(np.hypot(*(ext[:, 1] - ext[:, 0])))
    if np.abs(sdf).max() > diag:
        at = _first(np.abs(sdf) == np.abs(sdf).max())
        fail("sdf", f"has {sdf[at]} at index {at}, beyond the grid's diagonal {diag:.4g} m")
    # every step's set holds the reported position (the tube holds its start)
    i, j = (int(np.clip(round(-arrays["lo"][d] / arrays["spacing"][d]), 0, sdf.shape[d + 1] - 1)) for d in (0, 1))
    if (sdf[:, i, j] >= 0).any():
        k = int(np.argmax(sdf[:, i, j] >= 0))
        fail("sdf", f"at step {k} does not hold the reported position (sdf {sdf[k, i, j]} at node {(i, j)})")
    unordered = (bbox[:, 0] > bbox[:, 1]) | (bbox[:, 2] > bbox[:, 3])
    if unordered.any():
        k = int(np.argmax(unordered))
        fail("bbox", f"at step {k} is not ordered (xmin, xmax, ymin, ymax): {bbox[k].tolist()}")
    # the box is that of the sdf's inside nodes, a cell wider on each side (as _bbox makes it)
    inside = sdf < 0
    xs, ys = (arrays["lo"][d] + arrays["spacing"][d] * np.arange(sdf.shape[d + 1]) for d in (0, 1))
    want = np.empty_like(bbox)
    for d, (coords, ax) in enumerate(((xs, 2), (ys, 1))):
        occ = inside.any(axis=ax)  # [K+1, n]
        first, last = np.argmax(occ, axis=1), occ.shape[1] - 1 - np.argmax(occ[:, ::-1], axis=1)
        want[:, 2 * d] = coords[first] - arrays["spacing"][d]
        want[:, 2 * d + 1] = coords[last] + arrays["spacing"][d]
    off = np.abs(bbox - want).max(axis=1) > 1e-3 * cell
    if off.any():
        k = int(np.argmax(off))
        fail("bbox", f"at step {k} is {bbox[k].tolist()}, the sdf's set spans {want[k].tolist()}")


def _save(path: Path, arrays: dict, spec: TableSpec) -> None:
    """Write atomically: a temporary file in the same folder, flushed to disk, then renamed over
    ``path``, so that readers see the old file or the whole new one, never a part."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, spec=np.array(json.dumps(asdict(spec), sort_keys=True)), **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


_ZIP_MAGIC = b"PK\x03\x04"
_READ_ERRORS = (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile, zlib.error)


def _read(path: Path, spec: TableSpec) -> dict:
    """The validated arrays of the cached table at ``path``. FileNotFoundError when there is
    none; TableCacheError (naming the file and the problem) when it is damaged."""
    if not path.is_file():
        raise FileNotFoundError(path)
    try:
        with open(path, "rb") as f:
            head = f.read(len(_ZIP_MAGIC))
    except FileNotFoundError:
        raise
    except OSError as e:
        raise TableCacheError(path, f"unreadable ({e})") from e
    if not head:
        raise TableCacheError(path, "empty file (0 bytes)")
    if head != _ZIP_MAGIC:
        raise TableCacheError(path, f"not an npz archive (starts with {head!r})")
    try:
        with np.load(path, allow_pickle=False) as z:
            stored = str(z["spec"]) if "spec" in z.files else None
            arrays = {k: z[k] for k in z.files if k != "spec"}
    except _READ_ERRORS as e:
        raise TableCacheError(path, f"unreadable npz, truncated or corrupt ({type(e).__name__}: {e})") from e
    if stored is None:
        raise TableCacheError(path, "array 'spec' missing (the table's settings)")
    if stored != json.dumps(asdict(spec), sort_keys=True):
        raise TableCacheError(path, "stored settings differ from those its name's hash stands for")
    validate_table(spec, arrays, path)
    return arrays


def _load(path: Path, spec: TableSpec) -> tuple[dict | None, TableCacheError | None]:
    """``(arrays, None)`` of a sound cached table, ``(None, None)`` when absent,
    ``(None, error)`` when damaged."""
    try:
        return _read(path, spec), None
    except FileNotFoundError:
        return None, None
    except TableCacheError as e:
        return None, e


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
    that are missing or damaged (with a warning naming the file and the problem).
    ``build=False`` refuses a missing table (FileNotFoundError) or a damaged one
    (TableCacheError) instead."""
    cache_dir = Path(cache_dir)
    paths = [cache_dir / s.filename for s in specs]
    loaded, damaged = [], {}
    for i, (s, p) in enumerate(zip(specs, paths)):
        arrays, err = _load(p, s)
        loaded.append(arrays)
        if err is not None:
            damaged[i] = err
    if damaged and not build:
        first, *rest = damaged.values()
        raise TableCacheError(first.path, "; ".join([first.problem, *map(str, rest)])
                              + "; rebuild with python -m sparq.evaluation.baselines.build")
    todo = [i for i, a in enumerate(loaded) if a is None]
    if todo and not build:
        raise FileNotFoundError(f"baseline tables missing in {cache_dir}: {[specs[i].filename for i in todo]}; "
                                "build them with python -m sparq.evaluation.baselines.build")
    for e in damaged.values():
        log.warning("%s; rebuilding it", e)
    if todo:
        cache_dir.mkdir(parents=True, exist_ok=True)
        # One builder per cache folder at a time; whoever waited finds the others' tables.
        with open(cache_dir / ".build.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            for i in todo:
                loaded[i], err = _load(paths[i], specs[i])
                if err is not None and i not in damaged:  # damaged while we waited
                    log.warning("%s; rebuilding it", err)
            todo = [i for i, a in enumerate(loaded) if a is None]
            with _progress(sum(_work(specs[i]) for i in todo), "reachability tables", progress and bool(todo)) as bar:
                for i in todo:
                    s = specs[i]
                    bar.set_postfix_str(s.label)
                    arrays = _solve_game(s, bar, GAME_CHUNKS) if s.kind == "game" else _solve_frt(s, bar)
                    try:  # what is saved must load: a table failing its own checks would be rebuilt at every use
                        validate_table(s, arrays, paths[i])
                    except TableCacheError as e:
                        raise TableBuildError(f"{s.label}: the table just built fails the cache's checks "
                                              f"({e.problem}); not saved") from e
                    _save(paths[i], arrays, s)
                    loaded[i] = arrays
    return [_as_table(s, a, p) for s, a, p in zip(specs, loaded, paths)]


__all__ = ["FrtTable", "GameTable", "TableSpec", "TableBuildError", "TableCacheError", "frt3d_spec", "frt4d_specs",
           "game_spec", "all_specs", "load_tables", "validate_table", "solver_hash", "KINDS"]
