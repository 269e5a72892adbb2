"""Reachability baselines: tightness against analytic cases (tests/test_baselines.py checks
soundness, i.e. containment, only), and the table cache keyed by the solver's code.

- FRT-3D / FRT-4D tables: along the reported heading the tube reaches ``v t`` (3D) or the
  full-throttle distance ``int_0^t min(v_hi + a_max s, v_max) ds`` (4D), sideways the distance
  of a hard turn (``|th(s)| <= omega_max s``): ``int_0^t v(s) sin(min(omega_max s, pi / 2)) ds``,
  behind the start (3D) only after a half turn. A table's tube is that of its initial set, the
  reported state grown by ``initial_cells`` cells of each axis, so every extent (a sub-cell zero
  crossing of the signed distance) lies between the analytic tube of the reported state grown by
  the initial position radius ``r0`` and the analytic tube of the whole initial set (position,
  heading, speed), within ``TUBE_CELLS`` grid cells each way.
- 2P-Game table: head-on (heading difference pi, on the x axis), whatever the speed share, the
  players close in at the total speed, so the closest approach they can force within the
  horizon is ``max(0, |p| - T)`` at unit total speed (the collision radius ``R`` is reached
  ``(|p| - R) / (v_ego + v_agent)`` after t0): within ``GAME_CELLS`` cells.
- The query: plans at known distances from a reported agent's analytic tube (ego ahead on the
  agent's heading line; head-on for the game) get the margin that the analytic geometry of
  docs/baselines.md gives -- the tube grown by the agent's circumradius and the query-time
  inflation, the ego covered by its circles (FRTs) or its box's circumradius (game) -- within a
  cell or so, and are classified as colliding exactly when that margin is negative. Dropping a
  footprint or inflating a tube further fails them.
- The cache: a table's file name hashes the source of the code that computes it, so a changed
  solver builds a new table instead of reading the old one.

Grids are small (fast suite); the tables are cached in pytest's temporary folder shared with
tests/test_baselines.py (never the user's cache), built once per run.
"""

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest

from sparq.config import load_conf
from sparq.evaluation.baselines import FRT3D, FRT4D, BaselineConfig, Report, TwoPlayerGame, ego_circles, tables
from sparq.planning.labeller import default_config
from sparq.planning.plans import PHEADING, PSPEED, PX, PY, Plans
from sparq.planning.predict import predict_agent_state
from sparq.scene.model import PEDESTRIAN, VEHICLE
from sparq.scenes.handmade import make_scene, straight_road

# tests/test_baselines.py's small grids: its FRT-3D vehicle table is shared within a run
SMALL = {"frt3d.grid": [51, 51, 24], "frt4d.grid": [31, 31, 12, 9], "game.grid": [31, 31, 16],
         "frt4d.speed_edges.vehicle": [0.0, 8.0, 25.0], "game.speed_shares": [0.0, 0.5, 1.0]}
# FRT-4D: a pedestrian over 2 s (a 4D grid fine enough to resolve a metre costs seconds only
# for a small set); the reported-speed interval [0, 2] m/s reaches the top speed 3 m/s in 0.67 s.
FRT4D_STEPS = 20
FRT4D_OVER = {"plan_steps": FRT4D_STEPS, "frt4d.grid": [41, 41, 12, 8], "border_cells": 3,
              "frt4d.speed_edges.pedestrian": [0.0, 2.0, 3.0]}
# Game: the second-order scheme (the first-order one smooths the value's kink at |p| = T by 2-3
# cells) and a grid twice the horizon wide, so that the states where the head-on margin changes
# sign (|p| - T = R at a few m/s) lie on the grid.
GAME_OVER = {"accuracy": "medium", "game.grid": [41, 41, 16], "game.extent": 2.0}

# Tolerances in grid cells. The tables built so far: FRT extents within 0.8 cells of the
# analytic bounds; FRT margins within 0.7 cells (3D) and 1.2 cells (4D: its set spreads up to
# a cell beyond the analytic disc off the heading, which a point a few metres ahead sees); game
# values within 0.55 cells, game margins (away from the value's kink at |p| = T) within 0.1 cells.
TUBE_CELLS = 1.0
QUERY_CELLS = 1.5
GAME_CELLS = 1.0
GAME_QUERY_CELLS = 0.5

EGO_SIZE = (4.6, 1.9)  # make_scene's default ego box


def small_cfg(cache_dir, **over) -> BaselineConfig:
    return BaselineConfig.from_conf(load_conf("baseline/default", cache_dir=str(cache_dir), **{**SMALL, **over}))


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    # tests/test_baselines.py's folder: shared by the xdist workers of a run, locked builds
    d = tmp_path_factory.getbasetemp().parent / "baseline_tables"
    d.mkdir(exist_ok=True)
    return d


@pytest.fixture(scope="module")
def frt3d(cache_dir) -> FRT3D:
    return FRT3D(small_cfg(cache_dir), progress=False)


@pytest.fixture(scope="module")
def frt4d(cache_dir) -> FRT4D:
    lab = default_config()
    lab = dataclasses.replace(lab, predictor=dataclasses.replace(lab.predictor, horizon_steps=FRT4D_STEPS))
    return FRT4D(small_cfg(cache_dir, **FRT4D_OVER), lab, progress=False)


@pytest.fixture(scope="module")
def game(cache_dir) -> TwoPlayerGame:
    return TwoPlayerGame(small_cfg(cache_dir, **GAME_OVER), progress=False)


# ---------------------------------------------------------------------------------------------
# analytic tubes
# ---------------------------------------------------------------------------------------------
def analytic_extent(t, v0, accel, v_max, turn, heading=0.0, n=4001) -> dict:
    """How far a unicycle from the origin, heading within ``+-heading`` of the x axis, at speed
    ``v0`` with acceleration up to ``accel`` (speeds up to ``v_max``) and ``|omega| <= turn``,
    gets by time ``t`` (m): ``ahead`` along x (full throttle straight on), ``side`` (full
    throttle, turning at the limit up to a quarter turn: ``|th(s)| <= heading + turn s``) and,
    at constant speed (``accel = 0``), ``behind``: the least x of the tube (turning at the limit
    up to a half turn). Quadrature of 1D integrals."""
    s = np.linspace(0.0, t, n)
    v = np.minimum(v0 + accel * s, v_max)
    th = heading + turn * s
    back = np.concatenate([[0.0], np.cumsum(0.5 * np.diff(s) * (v[1:] * np.cos(np.minimum(th[1:], np.pi))
                                                                 + v[:-1] * np.cos(np.minimum(th[:-1], np.pi))))])
    return {"ahead": float(np.trapezoid(v, s)), "side": float(np.trapezoid(v * np.sin(np.minimum(th, 0.5 * np.pi)), s)),
            "behind": float(back.min())}


def initial_box(cfg, table, heading_cells: int, speed_cells: float = 0.0) -> tuple[float, float, float]:
    """The table's initial set around the reported state (``initial_cells`` cells of each axis):
    position radius (m), heading half-width (rad), speed half-width (m/s)."""
    n = cfg.initial_cells
    return n * table.cell, n * 2 * math.pi / heading_cells, n * speed_cells


def crossing_up(f, c):
    """The coordinate where ``f`` (sampled at ``c``, negative inside) last goes from inside to
    outside, linear between nodes; ``-inf`` without an inside node."""
    inside = np.flatnonzero(f < 0)
    if len(inside) == 0:
        return -np.inf
    i = inside[-1]
    if i == len(f) - 1:
        return c[-1]
    return c[i] + f[i] / (f[i] - f[i + 1]) * (c[i + 1] - c[i])


def measured_extent(table, k) -> dict:
    """Extents of the table's set at step k from its signed distance: ahead and behind along the
    x axis (the reported heading), and the largest |y| on either side (over every column)."""
    sdf = table.sdf[k].astype(np.float64)
    xs = table.lo[0] + table.spacing[0] * np.arange(sdf.shape[0])
    ys = table.lo[1] + table.spacing[1] * np.arange(sdf.shape[1])
    j0 = int(round(-table.lo[1] / table.spacing[1]))
    assert abs(ys[j0]) < 1e-6 * table.cell, "the grid has no node on the x axis"
    cols = [i for i in range(sdf.shape[0]) if (sdf[i] < 0).any()]
    return {"ahead": crossing_up(sdf[:, j0], xs), "behind": crossing_up(sdf[::-1, j0], -xs[::-1]),
            "left": max(crossing_up(sdf[i], ys) for i in cols),
            "right": max(crossing_up(sdf[i, ::-1], -ys[::-1]) for i in cols)}


def check_frt_extents(table, dt, v0, accel, v_max, turn, box, directions):
    """Every step's extents of a (unit-scale) table between two analytic tubes, ``TUBE_CELLS``
    cells each way: at least that of the reported state grown by the initial set's position
    radius, at most that of the whole initial set ``box`` (position, heading, speed)."""
    r0, r_th, r_v = box
    for k in range(1, table.sdf.shape[0]):
        t = k * dt
        exact = analytic_extent(t, v0, accel, v_max, turn)
        loose = analytic_extent(t, v0 + r_v, accel, v_max, turn, heading=r_th)
        got = measured_extent(table, k)
        for name in directions:
            key = name if name in ("ahead", "behind") else "side"
            sign = -1.0 if name == "behind" else 1.0  # behind: the extent is -x
            lo, hi = r0 + sign * exact[key], r0 + sign * loose[key]
            err = (got[name] - min(max(got[name], lo), hi)) / table.cell
            assert abs(err) <= TUBE_CELLS, (
                f"step {k} (t = {t:.1f} s): the tube extends {got[name]:.3f} m {name}, the analytic tubes "
                f"{lo:.3f} (reported state) to {hi:.3f} (initial set): {err:+.2f} cells beyond "
                f"(tolerance {TUBE_CELLS})")


def test_frt3d_table_matches_the_analytic_tube(frt3d):
    """Unit speed, turn rate 0.6 rad/s over 5 s: ahead t, sideways the hard turn's reach, and
    behind the initial set only once a half turn is done."""
    cfg = frt3d.cfg
    b = cfg.agents["vehicle"]
    table = frt3d.table("vehicle")
    check_frt_extents(table, cfg.plan_dt, 1.0, 0.0, 1.0, b.max_turn_rate, initial_box(cfg, table, cfg.frt3d.grid[2]),
                      ("ahead", "behind", "left", "right"))


def test_frt4d_table_matches_the_analytic_tube(frt4d):
    """Pedestrian, reported speeds [0, 2] m/s: the tube's reach is full throttle from 2 m/s
    (1.5 m/s^2, up to 3 m/s), straight on and turning at 3 rad/s."""
    cfg = frt4d.cfg
    b = cfg.agents["pedestrian"]
    table = frt4d.table("pedestrian", 1.0)
    assert list(table.speed_interval) == [0.0, 2.0]
    g = cfg.frt4d.grid
    box = initial_box(cfg, table, g[2], (b.speed[1] - b.speed[0]) / (g[3] - 1))
    check_frt_extents(table, cfg.plan_dt, 2.0, b.accel[1], b.speed[1], b.max_turn_rate, box, ("ahead", "left", "right"))


def test_game_table_head_on_closest_approach(game):
    """Head-on on the x axis at distance d (unit total speed): closest approach max(0, d - T),
    for every speed share; with radius R the players collide iff (d - R) / (v_ego + v_agent) < T."""
    table = game.table("vehicle")
    T = table.horizon
    nx = table.value.shape[1]
    xs = table.lo[0] + table.spacing[0] * np.arange(nx)
    j0 = int(round(-table.lo[1] / table.spacing[1]))
    l_pi = int(round((math.pi - table.lo[2]) / table.spacing[2])) % table.value.shape[3]
    assert abs(abs(table.lo[2] + l_pi * table.spacing[2]) - math.pi) < 1e-6, "no heading node at pi"
    border = game.cfg.border_cells
    on = (xs >= 0) & (np.arange(nx) <= nx - 1 - border)  # ahead of the ego, off the grid's border
    want = np.maximum(xs[on] - T, 0.0)
    cell = float(table.spacing[0])
    for s, share in enumerate(table.shares):
        got = table.value[s, on, j0, l_pi].astype(np.float64)
        err = (got - want) / cell
        worst = int(np.argmax(np.abs(err)))
        assert np.abs(err).max() <= GAME_CELLS, (
            f"share {share}: head-on at d = {xs[on][worst]:.2f} the closest approach is {got[worst]:.3f}, "
            f"analytic {want[worst]:.3f} ({err[worst]:+.2f} cells, tolerance {GAME_CELLS})")
        # and the collision time: inside the tube of radius R iff d - R < T
        for R in (0.5, 1.0, 2.0):
            clear = np.abs(xs[on] - T - R) > (GAME_CELLS + 0.5) * cell
            assert ((got < R) == (xs[on] - R < T))[clear].all(), (share, R)


# ---------------------------------------------------------------------------------------------
# the query: plans at known distances from the analytic tube
# ---------------------------------------------------------------------------------------------
def line_plans(pose, gaps, ego_speed, steps, dt):
    """``[N, steps+1, 6]`` plans on the reported agent's heading line, heading along it: at
    distance ``gaps[n]`` ahead of the reported position at t0, moving on at ``ego_speed``."""
    t = np.arange(steps + 1) * dt
    s = np.asarray(gaps, float)[:, None] + ego_speed * t[None, :]
    tr = np.zeros((len(gaps), steps + 1, 6))
    tr[..., PX] = pose[0] + s * math.cos(pose[2])
    tr[..., PY] = pose[1] + s * math.sin(pose[2])
    tr[..., PHEADING] = pose[2]
    tr[..., PSPEED] = ego_speed
    return tr


def check_margins(baseline, scene, report, traj, want, tol):
    """The baseline's margins equal the analytic ones within ``tol`` m, and a plan collides (its
    collision robustness is negative) exactly when the analytic margin says so."""
    got = baseline.margin(scene, report, traj)
    err = got - want
    bad = np.abs(err) > tol
    assert not bad.any(), (
        f"{baseline.name}: margins {np.round(got[bad], 3).tolist()} m, analytic {np.round(want[bad], 3).tolist()} m "
        f"(off by {np.round(err[bad], 3).tolist()} m, tolerance {tol:.3f} m)")
    column = baseline.collision_column(scene, report, Plans(traj, np.ones(len(traj), bool)))
    clear = np.abs(want) > tol
    assert ((column < 0) == (want < 0))[clear].all(), (
        f"{baseline.name}: collides {(column < 0)[clear].tolist()}, analytic {(want < 0)[clear].tolist()}")
    assert (want[clear] < 0).any() and (want[clear] > 0).any()


def frt_line_margins(traj, pose, offsets, radius, tip):
    """Analytic FRT margins of line plans: each circle's distance ahead of the tube's tip
    ``tip [K+1]`` (the tube lies in the disc of that radius and holds the tip), less ``radius
    [K+1]``; min over steps 1..K and circles. Every circle must be ahead of the tip."""
    along = ((traj[..., PX] - pose[0]) * math.cos(pose[2]) + (traj[..., PY] - pose[1]) * math.sin(pose[2]))
    centres = along[:, 1:, None] + offsets[None, None, :]  # [N, K, C]
    assert (centres > tip[None, 1:, None]).all(), "a circle inside the analytic tube"
    return (centres - tip[None, 1:, None] - radius[None, 1:, None]).min(axis=(1, 2))


@pytest.mark.parametrize("speed", [1.0, 4.0])
def test_frt3d_query_matches_the_analytic_geometry(frt3d, speed):
    """A vehicle reported at ``speed``; plans ahead on its heading line, moving away at half its
    speed: margin = distance of the nearest ego circle to the tube's tip ``v (t + r0)`` (the tube
    of the initial set lies in that disc and holds its tip), less the ego circles' radius, the
    agent's circumradius and the query-time inflation (margin_cells x t / horizon cells at speed
    v), within QUERY_CELLS cells."""
    cfg = frt3d.cfg
    table = frt3d.table("vehicle")
    K, dt = cfg.plan_steps, cfg.plan_dt
    scene = make_scene(straight_road(2), (0.0, -1.75, 0.0, 5.0))
    pose = np.array([-20.0, 3.0, 0.3])
    report = Report(np.array([*pose, speed * math.cos(pose[2]), speed * math.sin(pose[2]), 4.0, 1.8]), VEHICLE)
    offsets, r_ego = ego_circles(*EGO_SIZE, cfg.ego_circles)
    t = np.arange(K + 1) * dt
    tip = speed * (t + cfg.initial_cells * table.cell)
    inflation = cfg.frt3d.margin_cells * table.cell * speed * t / t[-1]
    radius = r_ego + 0.5 * math.hypot(4.0, 1.8) + inflation
    ego_speed = 0.5 * speed
    targets = np.array([-3.5, -2.0, -1.0, -0.4, 0.0, 0.4, 1.0, 2.0, 3.0])  # m, the last step the closest
    gaps = targets - ego_speed * t[-1] - offsets[0] + tip[-1] + radius[-1]
    traj = line_plans(pose, gaps, ego_speed, K, dt)
    want = frt_line_margins(traj, pose, offsets, radius, tip)
    np.testing.assert_allclose(want, targets, atol=1e-9)
    check_margins(frt3d, scene, report, traj, want, QUERY_CELLS * table.cell * speed)


def test_frt4d_query_matches_the_analytic_geometry(frt4d):
    """A pedestrian reported at 1.5 m/s (the [0, 2] m/s table): the tube's tip is full throttle
    from the initial set's top speed (2 m/s and initial_cells speed cells), ``r0`` ahead; the
    margin is the nearest ego circle's distance to it less both radii (frt4d.margin_cells = 0:
    no query-time inflation), within QUERY_CELLS cells."""
    cfg = frt4d.cfg
    b = cfg.agents["pedestrian"]
    assert cfg.frt4d.margin_cells == 0.0
    table = frt4d.table("pedestrian", 1.5)
    K, dt = cfg.plan_steps, cfg.plan_dt
    scene = make_scene(straight_road(2), (0.0, -1.75, 0.0, 5.0))
    pose = np.array([5.0, 5.25, -0.4])
    report = Report(np.array([*pose, 1.5 * math.cos(pose[2]), 1.5 * math.sin(pose[2]), 0.6, 0.5]), PEDESTRIAN)
    offsets, r_ego = ego_circles(*EGO_SIZE, cfg.ego_circles)
    g = cfg.frt4d.grid
    r0, _, r_v = initial_box(cfg, table, g[2], (b.speed[1] - b.speed[0]) / (g[3] - 1))
    t = np.arange(K + 1) * dt
    tip = r0 + np.array([analytic_extent(tk, 2.0 + r_v, b.accel[1], b.speed[1], b.max_turn_rate)["ahead"] for tk in t])
    radius = np.full(K + 1, r_ego + 0.5 * math.hypot(0.6, 0.5))
    ego_speed = 1.0
    targets = np.array([-1.5, -1.0, -0.5, -0.2, 0.0, 0.2, 0.5, 1.0, 2.0])
    gaps = targets - ego_speed * t[-1] - offsets[0] + tip[-1] + radius[-1]
    traj = line_plans(pose, gaps, ego_speed, K, dt)
    want = frt_line_margins(traj, pose, offsets, radius, tip)
    np.testing.assert_allclose(want, targets, atol=1e-9)
    check_margins(frt4d, scene, report, traj, want, QUERY_CELLS * table.cell)


def test_game_query_head_on_matches_the_analytic_geometry(game):
    """Ego at 1 m/s along its lane, a vehicle driving the wrong way towards it at 1 m/s (no lane
    matches its heading: the predictor moves it at constant velocity). At plan step k the gap is
    ``D - 2 t_k``, the closest approach they can force within T = 3 s ``max(0, gap - 2 T)``;
    the margin is its min over the steps less the collision radius, the sum of both boxes'
    circumradii, within half a game cell (0.4 m at 2 m/s)."""
    cfg = game.cfg
    table = game.table("vehicle")
    K, dt, T = cfg.plan_steps, cfg.plan_dt, table.horizon
    u = v = 1.0
    y = -1.75
    scene = make_scene(straight_road(2), (0.0, y, 0.0, u))
    R = 0.5 * math.hypot(*EGO_SIZE) + 0.5 * math.hypot(4.0, 1.8)
    t = np.arange(K + 1) * dt
    targets = np.array([-R, -3.0, -1.6, -0.4, 0.0, 0.4, 1.6, 3.0])
    dists = np.where(targets <= -R, (u + v) * t[-1] + 1.0, (u + v) * (t[-1] + T) + R + targets)
    traj = line_plans(np.array([0.0, y, 0.0]), np.zeros(len(dists)), u, K, dt)
    want, reports = [], []
    for D in dists:
        rep = Report(np.array([D, y, math.pi, -v, 0.0, 4.0, 1.8]), VEHICLE)
        future = predict_agent_state(scene, rep.state, VEHICLE, game.labeller_cfg.predictor)
        np.testing.assert_allclose(future[:, 0], D - v * t[1:], atol=1e-9)  # straight at constant speed
        np.testing.assert_allclose(future[:, 1], y, atol=1e-9)
        gap = D - (u + v) * t[1:]
        want.append(np.maximum(gap - (u + v) * T, 0.0).min() - R)
        reports.append(rep)
    want = np.array(want)
    np.testing.assert_allclose(want, targets, atol=1e-9)
    got = np.array([game.margin(scene, rep, traj[i:i + 1])[0] for i, rep in enumerate(reports)])
    tol = GAME_QUERY_CELLS * float(table.spacing[0]) * (u + v)
    err = got - want
    assert (np.abs(err) <= tol).all(), (
        f"game: margins {np.round(got, 3).tolist()} m, analytic {np.round(want, 3).tolist()} m "
        f"(off by {np.round(err, 3).tolist()} m, tolerance {tol:.3f} m)")
    clear = np.abs(want) > tol
    collides = np.array([game.collision_column(scene, rep, Plans(traj[i:i + 1], np.ones(1, bool)))[0] < 0
                         for i, rep in enumerate(reports)])
    assert (collides == (want < 0))[clear].all(), (collides.tolist(), want.tolist())


# ---------------------------------------------------------------------------------------------
# the cache is keyed by the solver's code
# ---------------------------------------------------------------------------------------------
TINY = {"frt3d.grid": [31, 31, 12], "plan_steps": 3, "accuracy": "low"}


@pytest.fixture
def swap():
    """A MonkeyPatch for the solver's functions, with the solver hash recomputed on both sides."""
    with pytest.MonkeyPatch.context() as mp:
        tables.solver_hash.cache_clear()
        yield mp
    tables.solver_hash.cache_clear()


def test_solver_hash_is_deterministic_across_processes():
    code = "from sparq.evaluation.baselines import tables; print(tables.solver_hash())"
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert other == tables.solver_hash()


@pytest.mark.parametrize("name", ["_solve_frt", "_solve_game", "_dynamics", "_signed_distance", "_bbox"])
def test_changed_solver_function_changes_the_file_names(tmp_path, swap, name):
    c = small_cfg(tmp_path, **TINY)
    specs = [tables.frt3d_spec(c, "vehicle"), tables.game_spec(c, "vehicle", c.game.extent)]
    before = [s.filename for s in specs]
    original = getattr(tables, name)

    def changed(*args, **kw):  # another source text: what a changed solver looks like to the key
        return original(*args, **kw)

    swap.setattr(tables, name, changed)
    tables.solver_hash.cache_clear()
    after = [s.filename for s in specs]
    assert all(a != b for a, b in zip(after, before)), f"{name} changed, file names kept: {after}"
    assert [a.split("_")[:3] for a in after] == [b.split("_")[:3] for b in before]
    swap.undo()
    tables.solver_hash.cache_clear()
    assert [s.filename for s in specs] == before  # the same code, the same names


def test_changed_solver_constant_changes_the_file_names(tmp_path, swap):
    c = small_cfg(tmp_path, **TINY)
    spec = tables.game_spec(c, "vehicle", c.game.extent)
    before = spec.filename
    swap.setattr(tables, "GAME_CHUNKS", tables.GAME_CHUNKS + 1)
    tables.solver_hash.cache_clear()
    assert spec.filename != before


def test_changed_solver_rebuilds_instead_of_reading_the_old_table(tmp_path, swap):
    """A table cached by the old solver is not what the changed one looks for: missing (refused
    with build=False), then built by the changed solver next to the old file."""
    c = small_cfg(tmp_path, **TINY)
    spec = tables.frt3d_spec(c, "vehicle")
    old = tables.load_tables([spec], tmp_path, progress=False)[0]
    solve, calls = tables._solve_frt, []

    def _solve_frt(spec, bar):  # the "new" solver: one cell more of initial set
        calls.append(spec.filename)
        return solve(dataclasses.replace(spec, params={**spec.params, "solver": {
            **spec.params["solver"], "initial_cells": spec.params["solver"]["initial_cells"] + 1.0}}), bar)

    swap.setattr(tables, "_solve_frt", _solve_frt)
    tables.solver_hash.cache_clear()
    with pytest.raises(FileNotFoundError, match="build them"):
        tables.load_tables([spec], tmp_path, build=False)
    new = tables.load_tables([spec], tmp_path, progress=False)[0]
    assert calls == [spec.filename] and new.path != old.path and old.path.is_file()
    assert (new.sdf < 0).sum() > (old.sdf < 0).sum()  # the changed solver's table, not the cached one
