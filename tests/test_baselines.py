"""Reachability baselines: soundness of the tubes (Monte Carlo), containment, growth, the game,
agreement with hj_reachability's air3d example, the compiled look-ups against the references,
the cache and the classification with SPARQ's output.

Tables use small grids, built once per test session into a shared temporary cache.
"""

import math

import numpy as np
import pytest

from sparq.config import ConfigError, load_conf
from sparq.evaluation.baselines import (
    FRT3D, FRT4D, BaselineConfig, Report, TwoPlayerGame, ego_circles, make_baseline, make_baselines,
)
from sparq.evaluation.baselines import query, tables
from sparq.failures.injection import Failure, BRANCH_MISSED_AGENT
from sparq.planning.labeller import label_plans
from sparq.planning.tree import TreeConfig, build_tree
from sparq.scene.model import STATIC, VEHICLE
from sparq.scenes.handmade import make_scene, straight_road

SMALL = {"frt3d.grid": [51, 51, 24], "frt4d.grid": [31, 31, 12, 9], "game.grid": [31, 31, 16],
         "frt4d.speed_edges.vehicle": [0.0, 8.0, 25.0], "game.speed_shares": [0.0, 0.5, 1.0]}
MC_TRAJECTORIES = 10_000


def small_cfg(cache_dir, **over) -> BaselineConfig:
    return BaselineConfig.from_conf(load_conf("baseline/default", cache_dir=str(cache_dir), **{**SMALL, **over}))


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    # shared by the xdist workers of one run (builds are serialised by a lock in the cache folder)
    d = tmp_path_factory.getbasetemp().parent / "baseline_tables"
    d.mkdir(exist_ok=True)
    return d


@pytest.fixture(scope="session")
def cfg(cache_dir) -> BaselineConfig:
    return small_cfg(cache_dir)


@pytest.fixture(scope="session")
def frt3d(cfg) -> FRT3D:
    return FRT3D(cfg, progress=False)


@pytest.fixture(scope="session")
def frt4d(cfg) -> FRT4D:
    return FRT4D(cfg, progress=False)


@pytest.fixture(scope="session")
def game(cache_dir) -> TwoPlayerGame:
    # first-order scheme: the game's properties tested here do not need more, and it compiles fast
    return TwoPlayerGame(small_cfg(cache_dir, accuracy="low"), progress=False)


# ---------------------------------------------------------------------------------------------
def simulate(rng, n, x0, v0, bounds, steps, dt, accel: bool, substeps=10, hold=0.5):
    """``[n, steps+1, 2]`` positions of unicycles from pose ``x0`` (x, y, th) and speeds ``v0 [n]``
    under random piecewise-constant controls within ``bounds`` (half of them at the extremes)."""
    h = dt / substeps
    seg = max(1, int(round(hold / h)))
    pos = np.zeros((n, steps + 1, 2))
    x, y, th = np.full(n, x0[0]), np.full(n, x0[1]), np.full(n, x0[2])
    v = np.asarray(v0, float).copy()
    pos[:, 0] = np.stack([x, y], -1)
    w_max = bounds.max_turn_rate
    for i in range(steps * substeps):
        if i % seg == 0:
            extreme = rng.random(n) < 0.5
            om = np.where(extreme, rng.choice([-w_max, w_max], n), rng.uniform(-w_max, w_max, n))
            a = np.where(rng.random(n) < 0.5, rng.choice(list(bounds.accel), n), rng.uniform(*bounds.accel, n)) \
                if accel else np.zeros(n)
        v_next = np.clip(v + a * h, *bounds.speed) if accel else v
        vm = 0.5 * (v + v_next)
        x = x + vm * np.cos(th + 0.5 * om * h) * h
        y = y + vm * np.sin(th + 0.5 * om * h) * h
        th = th + om * h
        v = v_next
        if (i + 1) % substeps == 0:
            pos[:, (i + 1) // substeps] = np.stack([x, y], -1)
    return pos


def point_distance(table, pos, pose, scale, inflation=0.0):
    """Signed distance ``[n, K]`` of positions ``[n, K+1, 2]`` to the tube at each step, the tube
    inflated by ``inflation`` m (the baseline's query-time margin)."""
    heading = np.zeros(pos.shape[:2])
    return query.frt_step_margins_reference(pos, heading, np.zeros(1), inflation, pose, scale, table)


def check_sound(d, cell):
    inside = d <= 0.0
    share = inside.all(axis=1).mean()
    assert share >= 0.999, f"only {share:.4%} of the trajectories stay in the tube at every step"
    assert d.max() <= cell, f"a miss {d.max():.3f} m outside the tube, beyond one grid cell ({cell:.3f} m)"


def check_frt3d_sound(frt3d, cfg, rng, pose):
    """10 000 constant-speed trajectories at 5 speeds from ``pose`` stay in FRT-3D's tube as queried."""
    table = frt3d.table("vehicle")
    speeds = rng.choice([0.5, 4.0, 9.0, 17.0, 25.0], MC_TRAJECTORIES)
    pos = simulate(rng, MC_TRAJECTORIES, pose, speeds, cfg.agents["vehicle"], cfg.plan_steps, cfg.plan_dt, accel=False)
    for v in np.unique(speeds):
        sel = speeds == v
        check_sound(point_distance(table, pos[sel], pose, v, frt3d.tube_inflation(table, v)), table.cell * v)


def check_frt4d_sound(frt4d, cfg, rng, pose):
    """10 000 trajectories per speed interval (bounded acceleration) stay in that FRT-4D tube."""
    edges = cfg.frt4d.speed_edges["vehicle"]
    for lo, hi in zip(edges, edges[1:]):
        v0 = rng.uniform(lo, hi, MC_TRAJECTORIES)
        table = frt4d.table("vehicle", 0.5 * (lo + hi))
        pos = simulate(rng, MC_TRAJECTORIES, pose, v0, cfg.agents["vehicle"], cfg.plan_steps, cfg.plan_dt, accel=True)
        check_sound(point_distance(table, pos, pose, 1.0, frt4d.tube_inflation(table, lo)), table.cell)


def test_frt3d_contains_monte_carlo_trajectories(frt3d, cfg):
    check_frt3d_sound(frt3d, cfg, np.random.default_rng(0), np.array([12.0, -4.0, 0.7]))


def test_frt4d_contains_monte_carlo_trajectories(frt4d, cfg):
    check_frt4d_sound(frt4d, cfg, np.random.default_rng(1), np.array([-3.0, 5.0, -2.0]))


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(4))
def test_default_tables_contain_monte_carlo_trajectories(seed):
    """The tables users get (conf/baseline/default.yaml grids and query inflation, built once into
    the user's cache), from a random reported pose per seed."""
    cfg = BaselineConfig.from_conf(load_conf("baseline/default"))
    rng = np.random.default_rng(1000 + seed)
    pose = rng.uniform([-20.0, -20.0, -np.pi], [20.0, 20.0, np.pi])
    check_frt3d_sound(FRT3D(cfg, progress=False), cfg, rng, pose)
    check_frt4d_sound(FRT4D(cfg, progress=False), cfg, rng, pose)


def test_frt4d_tube_contains_frt3d_tube(frt3d, frt4d):
    """The tubes as solved (before the query-time inflation)."""
    t3 = frt3d.table("vehicle")
    xs = np.linspace(-30, 140, 171)
    ys = np.linspace(-100, 100, 201)
    pts = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    pose = np.zeros(3)
    for v in (3.0, 8.0, 20.0):
        t4 = frt4d.table("vehicle", v)
        steps = np.broadcast_to(pts[:, None], (len(pts), t3.sdf.shape[0], 2))
        d3 = point_distance(t3, steps, pose, v)
        d4 = point_distance(t4, steps, pose, 1.0)
        in3 = d3 <= 0
        assert in3.any()
        assert (d4[in3] <= t4.cell).all(), f"speed {v}: FRT-3D positions outside FRT-4D's tube"
        assert (d4 <= 0).sum() > in3.sum()


@pytest.mark.parametrize("which", ["frt3d", "frt4d"])
def test_tube_grows_with_time(which, frt3d, frt4d):
    tabs = [frt3d.table("vehicle")] if which == "frt3d" else frt4d.tables("vehicle")
    for t in tabs:
        inside = t.sdf <= 0
        area = inside.sum(axis=(1, 2))
        assert (np.diff(area) >= 0).all() and area[-1] > 4 * area[1]
        assert (inside[:-1] <= inside[1:]).all(), "a position reachable by t_k is not by t_k+1"


# ---------------------------------------------------------------------------------------------
def straight_plan(x0, speed, steps=50, dt=0.1, heading=0.0, y0=0.0):
    t = np.arange(steps + 1) * dt
    tr = np.zeros((1, steps + 1, 4))
    tr[0, :, 0] = x0 + speed * t * math.cos(heading)
    tr[0, :, 1] = y0 + speed * t * math.sin(heading)
    tr[0, :, 2] = heading
    tr[0, :, 3] = speed
    return tr


def test_game_head_on_close_unsafe_far_safe(game, cfg):
    table = game.table("vehicle")
    ego = straight_plan(0.0, 10.0)
    t = np.arange(1, 51) * 0.1
    for gap, expect_unsafe in ((25.0, True), (45.0, True), (400.0, False)):
        agent = np.stack([gap - 10.0 * t, np.zeros_like(t), np.full_like(t, np.pi)], -1)
        m = query.game_margins(ego, agent, 10.0, 5.0, table)[0]
        assert (m < 0) == expect_unsafe, (gap, m)
    # side by side, same direction, 30 m apart laterally at 1 m/s each: cannot meet in 3 s
    ego = straight_plan(0.0, 1.0)
    agent = np.stack([t * 1.0, np.full_like(t, 30.0), np.zeros_like(t)], -1)
    assert query.game_margins(ego, agent, 1.0, 5.0, table)[0] > 10.0


@pytest.mark.parametrize("resolution", [
    pytest.param("coarse", id="coarse"),
    pytest.param("example", id="example", marks=pytest.mark.slow)])
def test_game_matches_hj_reachability_air3d_example(tmp_path, resolution):
    """hj_reachability's air3d example (speeds 5 and 5, turn rates 1, collision radius 5, 2.8 s,
    the evader avoiding; domain [-6, 20] x [-10, 10] m): the same values from our unit-speed
    table scaled back. ``coarse`` halves the example's resolution (fast suite)."""
    import hj_reachability as hj
    import jax.numpy as jnp

    T = 2.8
    # (our grid, the example's grid, scheme, share of signs that agree a cell away from the boundary)
    ours, theirs, accuracy, agree = (([61, 61, 36], (51, 40, 36), "medium", 0.995) if resolution == "example"
                                     else ([41, 41, 18], (27, 21, 18), "low", 0.98))
    over = {"game.duration": T, "game.ego_max_turn_rate": 1.0, "agents.pedestrian.max_turn_rate": 1.0,
            "game.ego_mode": "max", "game.agent_mode": "min", "game.grid": ours, "accuracy": accuracy}
    c = small_cfg(tmp_path, **over)
    spec = tables.game_spec(c, "pedestrian", c.game.extent)
    spec.params["shares"] = [0.4, 0.5]  # only equal speeds are compared (share 0.5)
    table = tables.load_tables([spec], c.cache_path, progress=False)[0]
    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(np.array([-6.0, -10.0, 0.0]), np.array([20.0, 10.0, 2 * np.pi])), theirs, periodic_dims=2)
    v0 = jnp.linalg.norm(grid.states[..., :2], axis=-1) - 5.0
    settings = hj.SolverSettings.with_accuracy(accuracy, hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
    ref = np.asarray(hj.step(settings, hj.systems.Air3d(), grid, 0.0, v0, -T, progress_bar=False))
    # compare on the example's interior nodes (3 cells from its border), as game values
    xs, ys, ps = (np.asarray(v) for v in grid.coordinate_vectors)
    nx, ny, npsi = theirs
    I, J, L = np.meshgrid(np.arange(3, nx - 3), np.arange(3, ny - 3), np.arange(npsi), indexing="ij")
    rel = np.stack([xs[I], ys[J], ps[L]], -1).reshape(-1, 3)
    ego = np.zeros((1, len(rel) + 1, 4))
    ego[..., 3] = 5.0
    mine = query.game_step_values_reference(ego, rel, 5.0, table)[0] - 5.0
    want = ref[I, J, L].reshape(-1)
    err = np.abs(mine - want)
    cell = 26.0 / (nx - 1)  # the example's grid spacing (m)
    assert np.median(err) < 0.5 * cell and np.quantile(err, 0.99) < 2 * cell, (np.median(err), err.max())
    away = np.abs(want) > cell  # inside / outside the example's tube, away from its boundary
    assert ((mine < 0) == (want < 0))[away].mean() > agree


# ---------------------------------------------------------------------------------------------
def random_plans(rng, n, steps=50):
    t = np.arange(steps + 1) * 0.1
    th = rng.uniform(-0.5, 0.5, n)[:, None] + rng.uniform(-0.1, 0.1, n)[:, None] * t
    v = rng.uniform(0, 15, n)[:, None] * np.ones_like(t)
    tr = np.zeros((n, steps + 1, 6))
    tr[..., 0] = np.cumsum(v * np.cos(th) * 0.1, axis=1) - 20
    tr[..., 1] = np.cumsum(v * np.sin(th) * 0.1, axis=1) + rng.uniform(-10, 10, n)[:, None]
    tr[..., 2] = th
    tr[..., 3] = v
    return tr


def test_compiled_lookups_equal_references(frt3d, frt4d, game):
    rng = np.random.default_rng(3)
    tr = random_plans(rng, 64)
    tr[1:12, :20] = tr[0, :20]  # plans sharing a prefix (as a tree's do) reuse its steps
    tr[30:34, :35] = tr[29, :35]
    offsets = np.array([-1.5, 0.0, 1.5])
    pose = np.array([10.0, 2.0, 2.5])
    for table, scale in ((frt3d.table("vehicle"), 7.0), (frt3d.table("vehicle"), 0.0), (frt4d.table("vehicle", 5.0), 1.0)):
        fast = query.frt_margins(tr[..., :2], tr[..., 2], offsets, 2.0, pose, scale, table)
        ref = query.frt_step_margins_reference(tr[..., :2], tr[..., 2], offsets, 2.0, pose, scale, table).min(axis=1)
        np.testing.assert_allclose(fast, ref, rtol=1e-9, atol=1e-9)
        capped = query.frt_margins(tr[..., :2], tr[..., 2], offsets, 2.0, pose, scale, table, cap=3.0)
        np.testing.assert_allclose(capped, np.minimum(ref, 3.0), rtol=1e-9, atol=1e-9)
    agent = np.stack([np.linspace(30, -10, 50), np.linspace(3, -3, 50), np.full(50, 3.0)], -1)
    for va in (0.0, 4.0, 12.0):
        fast = query.game_margins(tr[..., :4], agent, va, 4.0, game.table("vehicle"))
        ref = query.game_step_values_reference(tr[..., :4], agent, va, game.table("vehicle")).min(axis=1) - 4.0
        np.testing.assert_allclose(fast, ref, rtol=1e-9, atol=1e-9)
        capped = query.game_margins(tr[..., :4], agent, va, 4.0, game.table("vehicle"), cap=2.0)
        np.testing.assert_allclose(capped, np.minimum(ref, 2.0), rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene_and_plans():
    m = straight_road(2)
    sc = make_scene(m, (0.0, -1.75, 0.0, 10.0), agents=[((60.0, 1.75, np.pi, 8.0), VEHICLE)])
    return sc, build_tree(sc, TreeConfig.from_conf(load_conf("planner/tree")))


def test_classify_matches_perceived_labels_without_report(scene_and_plans, cfg):
    sc, plans = scene_and_plans
    want = label_plans(sc, plans)
    far = Report(np.array([900.0, 900.0, 0.0, 0.0, 0.0, 4.6, 1.9]), STATIC)
    for b in make_baselines(cfg, progress=False).values():
        for report in (None, np.zeros(8), far):
            rob, r, c = b.classify(sc, report, plans)
            np.testing.assert_array_equal(rob, want.robustness)
            np.testing.assert_array_equal(c, want.cls)
            np.testing.assert_array_equal(r, want.reward)


def test_classify_missed_oncoming_car_is_critical(scene_and_plans, cfg):
    sc, plans = scene_and_plans
    base = label_plans(sc, plans)
    # a car reported 30 m ahead in the ego's lane, oncoming at 8 m/s
    fail = Failure(BRANCH_MISSED_AGENT, np.zeros(2), np.array([30.0, -1.75, np.pi, -8.0, 0.0, 4.6, 1.9]), VEHICLE, 0)
    for b in make_baselines(cfg, progress=False).values():
        rob, r, c = b.classify(sc, fail, plans)
        np.testing.assert_array_equal(rob[:, 1:], base.robustness[:, 1:])  # other rules: perceived scene
        assert (rob[:, 0] <= base.robustness[:, 0]).all()
        moving = plans.mask & (plans.traj[:, 10, 3] > 3.0)
        assert (c[moving] == 2).all(), b.name
        assert (c[~plans.mask] == 2).all()
    # the network's failure vector gives the same labels
    vec = fail.network_vector()
    b = make_baseline("frt3d", cfg, progress=False)
    np.testing.assert_array_equal(b.classify(sc, vec, plans)[0], b.classify(sc, fail, plans)[0])


def test_frt3d_margin_equals_distance_for_standing_agent(frt3d, cfg):
    """At speed 0 the FRT-3D tube is the reported point (its initial set and margins scale with
    the speed): the margin is the circle-cover distance to it."""
    b = frt3d
    m = straight_road(2)
    sc = make_scene(m, (0.0, -1.75, 0.0, 10.0))
    tr = np.zeros((1, 51, 6))
    tr[0, :, 0] = np.linspace(0, 20, 51)
    tr[0, :, 1] = -1.75
    rep = Report(np.array([30.0, 3.0, 1.0, 0.0, 0.0, 4.0, 1.8]), VEHICLE)
    got = b.margin(sc, rep, tr)[0]
    offsets, r = ego_circles(4.6, 1.9, cfg.ego_circles)
    front = np.array([20.0 + offsets[-1], -1.75])
    want = np.hypot(*(front - [30.0, 3.0])) - r - rep.radius
    assert abs(got - want) < 1e-3


# ---------------------------------------------------------------------------------------------
def test_cache_reuses_rebuilds_and_refuses(tmp_path):
    tiny = {"frt3d.grid": [31, 31, 12], "plan_steps": 3, "accuracy": "low"}
    c = small_cfg(tmp_path, **tiny)
    spec = tables.frt3d_spec(c, "vehicle")
    with pytest.raises(FileNotFoundError, match="build them"):
        tables.load_tables([spec], tmp_path, build=False)
    t1 = tables.load_tables([spec], tmp_path, progress=False)[0]
    assert t1.path.is_file() and t1.path.suffix == ".npz" and spec.key in t1.path.name
    with np.load(t1.path, allow_pickle=False) as z:  # no pickle in the file
        assert set(z.files) >= {"sdf", "lo", "spacing", "bbox", "spec"}
    mtime = t1.path.stat().st_mtime_ns
    t2 = tables.load_tables([spec], tmp_path, build=False)[0]
    assert t2.path.stat().st_mtime_ns == mtime
    np.testing.assert_array_equal(t1.sdf, t2.sdf)
    # another turn rate: another hash, another file
    c2 = small_cfg(tmp_path, **tiny, **{"agents.vehicle.max_turn_rate": 0.5})
    spec2 = tables.frt3d_spec(c2, "vehicle")
    assert spec2.key != spec.key
    tables.load_tables([spec2], tmp_path, progress=False)
    assert len(list(tmp_path.glob("frt3d_vehicle_*.npz"))) == 2
    # a damaged file is rebuilt, atomically replaced
    t1.path.write_bytes(b"not a table")
    t3 = tables.load_tables([spec], tmp_path, progress=False)[0]
    np.testing.assert_array_equal(t3.sdf, t1.sdf)
    assert not list(tmp_path.glob(".*.tmp"))


def test_config_errors_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match="baseline.frt4d.speed_edges.vehicle"):
        small_cfg(tmp_path, **{"frt4d.speed_edges.vehicle": [0.0, 30.0]})
    with pytest.raises(ConfigError, match="baseline.agents.cyclist.accel"):
        small_cfg(tmp_path, **{"agents.cyclist.accel": [1.0, 2.0]})
    with pytest.raises(ConfigError, match="baseline.plan_steps"):
        FRT3D(small_cfg(tmp_path, plan_steps=40), progress=False)
    with pytest.raises(ValueError, match="unknown baseline"):
        make_baseline("frt5d", small_cfg(tmp_path))
    with pytest.raises(ValueError, match="8 failure features"):
        Report.from_any(np.zeros(5))


def test_too_small_grid_is_refused(tmp_path):
    tiny = {"frt3d.grid": [31, 31, 12], "plan_steps": 3, "accuracy": "low"}
    c = small_cfg(tmp_path, **tiny)
    spec = tables.frt3d_spec(c, "vehicle")
    spec.params["extent"] = [[-0.2, 0.2], [-0.2, 0.2]]  # far smaller than 5 steps of travel
    with pytest.raises(tables.TableBuildError, match="grid's border"):
        tables.load_tables([spec], tmp_path, progress=False)
