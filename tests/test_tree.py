"""The ego trajectory tree (SPEC section 5): Hermite edges, terminals, selection, feasibility."""

from __future__ import annotations


import numpy as np
import pytest

from sparq.config import ConfigError, load_conf
from sparq.planning.plans import PACCEL, PCURVATURE, PHEADING, PSPEED, PX, PY, Plans
from sparq.planning.tree import (
    KIND_COMFORT_STOP, KIND_CONSTANT_SPEED, KIND_LANE, KIND_PADDING, SLOT_CURRENT, SLOT_LEFT,
    SLOT_RIGHT, TreeConfig, TreePlans, build_tree, hermite_edges, longitudinal_targets,
)
from sparq.scene.model import PEDESTRIAN, VEHICLE, wrap_angle
from sparq.scenes.handmade import curved_road, make_scene, straight_road

CFG = TreeConfig.from_conf(load_conf("planner/tree"))
DT = CFG.dt


def check_dynamics(plans: Plans, cfg: TreeConfig = CFG) -> None:
    """Limits at every step of every valid plan, and stored columns consistent with the
    positions (finite differences)."""
    tr = plans.valid
    x, y, h, v, a, k = (tr[..., c] for c in (PX, PY, PHEADING, PSPEED, PACCEL, PCURVATURE))
    assert np.all(np.isfinite(tr))
    assert np.all(v >= cfg.min_speed - 1e-9)
    assert np.all(np.abs(a) <= cfg.max_longitudinal_acceleration + 1e-9)
    assert np.all(np.abs(k) <= cfg.max_curvature + 1e-9)
    assert np.all(np.abs(k * v * v) <= cfg.max_lateral_acceleration + 1e-6)
    # Velocity: the displacement of each step equals the mean of the end velocities.
    vx, vy = v * np.cos(h), v * np.sin(h)
    disp = np.stack([np.diff(x, axis=1), np.diff(y, axis=1)], axis=-1) / DT
    mean_v = np.stack([vx[:, 1:] + vx[:, :-1], vy[:, 1:] + vy[:, :-1]], axis=-1) / 2
    np.testing.assert_array_less(np.linalg.norm(disp - mean_v, axis=-1), 0.1)
    # Acceleration and curvature: away from the stage joint (C1 only) and standstill.
    K = cfg.steps_per_stage
    smooth = np.ones(tr.shape[1] - 1, bool)
    smooth[K - 1:K + 1] = False
    moving = (v[:, 1:] > 1.0) & (v[:, :-1] > 1.0)
    sel = moving & smooth[None, :]
    dv = np.diff(v, axis=1) / DT
    np.testing.assert_array_less(np.abs(dv - (a[:, 1:] + a[:, :-1]) / 2)[sel], 0.05)
    ds = np.hypot(np.diff(x, axis=1), np.diff(y, axis=1))
    dh = wrap_angle(np.diff(h, axis=1))
    kappa_fd = dh / np.maximum(ds, 1e-9)
    # (finite-difference error grows with the rate of change of curvature: 0.03 1/m covers it)
    np.testing.assert_array_less(np.abs(kappa_fd - (k[:, 1:] + k[:, :-1]) / 2)[sel], 0.03)


def ego_state(plans: Plans) -> np.ndarray:
    return plans.traj[:, 0, :4]


# ---- basic contract --------------------------------------------------------------------------


@pytest.mark.parametrize("speed", [0.0, 4.0, 12.0, 28.0])
def test_plans_shape_padding_and_exact_start(speed):
    scene = make_scene(straight_road(3), (5.0, 3.3, 0.05, speed))
    plans = build_tree(scene, CFG)
    assert isinstance(plans, Plans) and isinstance(plans, TreePlans)
    assert plans.traj.shape == (256, 51, 6) and plans.mask.shape == (256,)
    assert 1 <= plans.num_valid <= 256
    assert np.all(plans.mask[:plans.num_valid]) and not np.any(plans.mask[plans.num_valid:])
    ego = np.array([5.0, 3.3, 0.05, speed])
    # Every plan (valid or padded) starts exactly at the ego state.
    assert np.array_equal(ego_state(plans), np.broadcast_to(ego, (256, 4)))
    pad = plans.traj[~plans.mask]
    assert np.all(pad[:, :, :4] == ego) and np.all(pad[:, :, 4:] == 0.0)
    assert np.all(plans.kind[~plans.mask] == KIND_PADDING)
    check_dynamics(plans)


def test_start_uses_the_ego_velocity_magnitude_and_heading():
    scene = make_scene(straight_road(2), (0.0, 0.0, 0.0, 10.0))
    ego = scene.ego.copy()
    ego[:, 3], ego[:, 4] = 6.0, 8.0  # |v| = 10 while heading stays 0
    plans = build_tree(scene.replace(ego=ego), CFG)
    assert np.all(plans.traj[plans.mask, 0, PSPEED] == 10.0)
    assert np.all(plans.traj[plans.mask, 0, PHEADING] == 0.0)


@pytest.mark.parametrize("speed", [8.0, 15.0, 25.0])
def test_at_least_64_feasible_plans_on_a_straight_three_lane_road(speed):
    plans = build_tree(make_scene(straight_road(3), (0.0, 3.5, 0.0, speed)), CFG)
    assert plans.num_valid >= 64
    check_dynamics(plans)


@pytest.mark.parametrize("radius,speed", [(60.0, 8.0), (100.0, 12.0), (300.0, 20.0)])
def test_at_least_64_feasible_plans_on_a_curved_road(radius, speed):
    m = curved_road(radius)
    scene = make_scene(m, (-10.0, 0.0, 0.0, speed), route=[0, 1])
    plans = build_tree(scene, CFG)
    assert plans.num_valid >= 64
    check_dynamics(plans)
    # The centerline plans follow the curve: the lane-keeping plans end close to radius R.
    keep = plans.mask & np.all(plans.terminal_offset == 0.0, axis=1) \
        & np.all(plans.terminal_lane_slot == SLOT_CURRENT, axis=1)
    end = plans.traj[keep, -1, :2]
    beyond = end[:, 0] > 5.0  # on the arc
    assert beyond.any()
    r = np.hypot(end[beyond, 0], end[beyond, 1] - radius)
    np.testing.assert_allclose(r, radius, atol=0.15)


def test_tree_near_the_end_of_a_lane_follows_the_route_successors():
    m = straight_road(2, breaks=(30.0,))  # lanes 0, 1 end at x = 30; 2, 3 continue
    plans = build_tree(make_scene(m, (20.0, 0.0, 0.0, 15.0)), CFG)
    assert plans.num_valid >= 64
    lanes = set(np.unique(plans.terminal_lane[plans.mask]).tolist())
    assert {2, 3} <= lanes  # terminals on the successor lanes
    keep = plans.mask & np.all(plans.terminal_offset == 0.0, axis=1) \
        & np.all(plans.terminal_lane_slot == SLOT_CURRENT, axis=1)
    np.testing.assert_allclose(plans.traj[keep, -1, PY], 0.0, atol=1e-6)


# ---- terminals and primitives ----------------------------------------------------------------


def test_lane_change_plans_exist_only_towards_existing_lanes():
    m = straight_road(2)  # lane 0 (y = 0) has a left neighbour (y = 3.5), no right one
    plans = build_tree(make_scene(m, (0.0, 0.0, 0.0, 12.0)), CFG)
    slots = plans.terminal_lane_slot[plans.mask, 0]
    assert np.any(slots == SLOT_LEFT)
    assert not np.any(slots == SLOT_RIGHT)  # from lane 0 there is no lane to the right
    lane_kind = plans.mask[:, None] & (plans.kind == KIND_LANE)
    assert set(np.unique(plans.terminal_lane[lane_kind]).tolist()) == {0, 1}
    # From a stage-1 node in the left lane, going right means back to lane 0.
    back = lane_kind[:, 1] & (plans.terminal_lane_slot[:, 1] == SLOT_RIGHT)
    assert back.any() and np.all(plans.terminal_lane[back, 1] == 0)
    left = plans.mask & (plans.terminal_lane_slot[:, 0] == SLOT_LEFT) & (plans.terminal_offset[:, 0] == 0.0)
    assert left.any()
    np.testing.assert_allclose(plans.traj[left, 25, PY], 3.5, atol=1e-6)  # on the left centerline
    assert np.all(plans.terminal_lane[plans.terminal_lane_slot == SLOT_LEFT] == 1)
    # Nothing ends right of the road edge by more than the largest offset.
    assert plans.traj[plans.mask, :, PY].min() >= -3.0 - 1e-6


def test_constant_speed_and_stopping_plans_exist():
    v = 8.0
    plans = build_tree(make_scene(straight_road(3), (0.0, 3.5, 0.0, v)), CFG)
    cs = plans.constant_speed_plan
    assert cs >= 0
    t = np.arange(51) * DT
    np.testing.assert_allclose(plans.traj[cs, :, PX], v * t, atol=1e-9)
    np.testing.assert_allclose(plans.traj[cs, :, PY], 3.5, atol=1e-9)
    np.testing.assert_allclose(plans.traj[cs, :, PSPEED], v, atol=1e-9)
    stop = plans.comfort_stop_plan
    assert stop >= 0
    np.testing.assert_allclose(plans.traj[stop, :, PACCEL][1:40], -CFG.comfortable_deceleration, atol=1e-6)
    # 8 m/s at 2 m/s^2: standstill after 4 s, 16 m ahead, on the lane.
    np.testing.assert_allclose(plans.traj[stop, 40:, PSPEED], 0.0, atol=1e-9)
    np.testing.assert_allclose(plans.traj[stop, -1, :2], [16.0, 3.5], atol=1e-6)
    assert plans.stopping()[stop]
    # Harder stops exist too (e.g. -5 m/s^2 then standing still).
    assert plans.stopping().sum() >= 3
    assert np.all(plans.kind[cs] == KIND_CONSTANT_SPEED) and np.all(plans.kind[stop] == KIND_COMFORT_STOP)


def test_stopped_ego_can_stay_and_pull_away():
    plans = build_tree(make_scene(straight_road(2), (0.0, 0.0, 0.0, 0.0)), CFG)
    check_dynamics(plans)
    final_speed = plans.traj[plans.mask, -1, PSPEED]
    assert np.any(final_speed == 0.0) and np.any(final_speed > 5.0)
    # No sideways start from standstill: the heading stays along the lane at first.
    assert np.all(np.abs(plans.traj[plans.mask, :6, PHEADING]) < 0.1)


def test_accelerations_and_offsets_of_the_terminals():
    v = 12.0
    plans = build_tree(make_scene(straight_road(3), (0.0, 3.5, 0.0, v)), CFG)
    lane = plans.mask & (plans.kind[:, 0] == KIND_LANE) & (plans.terminal_lane_slot[:, 0] == SLOT_CURRENT)
    tau = CFG.stage_duration
    for i in np.flatnonzero(lane)[:40]:
        a, d = plans.terminal_accel[i, 0], plans.terminal_offset[i, 0]
        ds, v_end, _ = longitudinal_targets(v, a, tau, CFG.v_max)
        np.testing.assert_allclose(plans.traj[i, 25, [PX, PY]], [ds, 3.5 + d], atol=1e-6)
        np.testing.assert_allclose(plans.traj[i, 25, PSPEED], v_end, atol=1e-6)
    assert set(np.unique(plans.terminal_accel[lane, 0])) <= set(CFG.accelerations)
    assert set(np.unique(plans.terminal_offset[lane, 0])) <= set(CFG.lateral_offsets)


def test_tree_never_depends_on_agents():
    m = straight_road(3)
    empty = make_scene(m, (0.0, 3.5, 0.0, 10.0))
    busy = make_scene(m, (0.0, 3.5, 0.0, 10.0), agents=[((20.0, 3.5, 0.0, 5.0), VEHICLE),
                                                         ((10.0, 7.0, 0.0, 12.0), VEHICLE),
                                                         ((30.0, -3.0, 1.5, 1.4), PEDESTRIAN)])
    a, b = build_tree(empty, CFG), build_tree(busy, CFG)
    assert np.array_equal(a.traj, b.traj) and np.array_equal(a.mask, b.mask)


def test_tree_is_deterministic_and_seeded():
    scene = make_scene(straight_road(3), (0.0, 3.5, 0.0, 14.0))
    a, b = build_tree(scene, CFG), build_tree(scene, CFG)
    for name in ("traj", "mask", "kind", "terminal_lane", "terminal_accel", "stage1_index"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True)
    other = build_tree(scene, TreeConfig.from_conf(load_conf("planner/tree", seed=7)))
    assert not np.array_equal(a.traj, other.traj)  # the stratified choice moved
    check_dynamics(other)
    reseeded = build_tree(scene.replace(seed=123), CFG)
    assert not np.array_equal(a.traj, reseeded.traj)


# ---- selection -------------------------------------------------------------------------------


def test_primitives_and_centerline_terminals_are_kept_first():
    # Accelerations that make every centerline terminal (lane changes included) feasible and
    # none a duplicate of the comfortable stop (-2 m/s^2).
    cfg = TreeConfig.from_conf(load_conf("planner/tree", max_children=8, max_plans=64,
                                         accelerations=[-4.0, -3.0, -1.0, 0.0, 1.0, 2.0]))
    # Heading slightly off the lane so that no lane terminal duplicates the constant-speed one.
    plans = build_tree(make_scene(straight_road(3), (0.0, 3.5, 0.02, 15.0)), cfg)
    assert plans.num_valid == 64
    first = np.unique(plans.stage1_index[plans.mask])
    assert len(first) == 8
    rows = [np.flatnonzero(plans.stage1_index == j)[0] for j in first]
    kinds = plans.kind[rows, 0]
    assert (kinds == KIND_CONSTANT_SPEED).sum() == 1 and (kinds == KIND_COMFORT_STOP).sum() == 1
    lane_rows = [r for r in rows if plans.kind[r, 0] == KIND_LANE]
    assert np.all(plans.terminal_offset[lane_rows, 0] == 0.0)
    # Stratified: the 6 centerline terminals spread over the 3 lanes and 6 accelerations.
    slots = plans.terminal_lane_slot[lane_rows, 0]
    assert sorted(np.bincount(slots, minlength=3).tolist()) == [2, 2, 2]
    assert len(np.unique(plans.terminal_accel[lane_rows, 0])) == 6


def test_off_centre_offsets_appear_when_there_is_room():
    # One lane: 6 centerline terminals + 2 primitives leave 8 children for the +-1.5 / +-3 m offsets.
    plans = build_tree(make_scene(straight_road(1), (0.0, 0.0, 0.0, 12.0)), CFG)
    offsets = plans.terminal_offset[plans.mask & (plans.kind[:, 0] == KIND_LANE), 0]
    assert np.any(offsets != 0.0)
    assert np.any(np.abs(offsets) == 3.0)  # some plans leave the road, by design


def test_at_most_max_children_per_node():
    plans = build_tree(make_scene(straight_road(3), (0.0, 3.5, 0.0, 12.0)), CFG)
    counts = np.bincount(plans.stage1_index[plans.mask])
    assert counts.max() <= CFG.max_children and len(counts) <= CFG.max_children


# ---- edges -----------------------------------------------------------------------------------


def test_hermite_edges_match_end_positions_and_velocities():
    rng = np.random.default_rng(0)
    E = 50
    h0 = rng.uniform(-np.pi, np.pi, E)
    sp0 = rng.uniform(1.0, 20.0, E)
    v0 = sp0[:, None] * np.stack([np.cos(h0), np.sin(h0)], axis=1)
    p0 = rng.normal(0, 50, (E, 2))
    h1 = h0 + rng.normal(0, 0.3, E)
    sp1 = rng.uniform(1.0, 20.0, E)
    v1 = sp1[:, None] * np.stack([np.cos(h1), np.sin(h1)], axis=1)
    p1 = p0 + 2.5 * (v0 + v1) / 2 + rng.normal(0, 1.0, (E, 2))
    e = hermite_edges(p0, v0, p1, v1, np.full(E, 2.5), h0, CFG)
    s = e.samples
    np.testing.assert_allclose(s[:, 0, :2], p0, atol=1e-9)
    np.testing.assert_allclose(s[:, -1, :2], p1, atol=1e-9)
    for k, v, sp in ((0, v0, sp0), (-1, v1, sp1)):
        np.testing.assert_allclose(s[:, k, PSPEED], sp, atol=1e-9)
        vel = s[:, k, PSPEED, None] * np.stack([np.cos(s[:, k, PHEADING]), np.sin(s[:, k, PHEADING])], axis=1)
        np.testing.assert_allclose(vel, v, atol=1e-9)
    # Against the polynomial itself at an interior time.
    tau, t = 2.5, 1.3
    c = (3 * (p1 - p0) / tau - 2 * v0 - v1) / tau
    d = (2 * (p0 - p1) / tau + v0 + v1) / tau ** 2
    np.testing.assert_allclose(s[:, 13, :2], p0 + v0 * t + c * t ** 2 + d * t ** 3, atol=1e-9)


def reference_edge(p0, v0, p1, v1, duration, start_heading, cfg: TreeConfig = CFG):
    """Plain per-sample reference of one Hermite edge: ``(samples [K+1, 6], feasible)``."""
    p0, v0, p1, v1 = (np.asarray(a, float) for a in (p0, v0, p1, v1))
    T = max(float(duration), 1e-9)
    c = (3 * (p1 - p0) / T - 2 * v0 - v1) / T
    d = (2 * (p0 - p1) / T + v0 + v1) / T ** 2
    ref = np.array([np.cos(start_heading), np.sin(start_heading)])
    last_dir, last_head, last_pos, sign = ref, ref, p0, 1.0
    rows, ok = [], True
    for k in range(cfg.steps_per_stage + 1):
        t = k * cfg.dt
        if t > T + 1e-9:
            pos, vel, acc = p1, v1, np.zeros(2)
        else:
            pos = p0 + v0 * t + c * t ** 2 + d * t ** 3
            vel = v0 + 2 * c * t + 3 * d * t ** 2
            acc = 2 * c + 6 * d * t
        sp = float(np.hypot(*vel))
        direction = vel / sp if sp > 1e-9 else last_dir
        if direction @ last_dir < 0:
            sign = -sign
        last_dir = direction
        head = sign * direction
        a_lon = float(acc @ head)
        a_lat = float(head[0] * acc[1] - head[1] * acc[0])
        kappa = a_lat / max(sp * sp, 1e-24)
        slow = sp < cfg.curvature_min_speed
        ok &= sign * sp >= cfg.min_speed
        ok &= abs(a_lon) <= cfg.max_longitudinal_acceleration
        ok &= abs(a_lat) <= cfg.max_lateral_acceleration
        if slow or (k > 0 and rows[-1][6]):
            turn = np.arctan2(abs(last_head[0] * head[1] - last_head[1] * head[0]), last_head @ head)
            ok &= turn <= cfg.max_curvature * np.hypot(*(pos - last_pos)) + cfg.heading_step_tolerance
        if slow:
            kappa = float(np.clip(kappa, -cfg.max_curvature, cfg.max_curvature))
        else:
            ok &= abs(kappa) <= cfg.max_curvature
        rows.append((pos[0], pos[1], np.arctan2(head[1], head[0]), sign * sp, a_lon, kappa, slow))
        last_head, last_pos = head, pos
    return np.array([r[:6] for r in rows]), bool(ok)


def _random_edges(rng, E):
    """Edges of every kind: cruising, braking, lane changes, stops before the stage end,
    starts from rest (some sideways), overshooting targets that make the edge reverse."""
    tau = 2.5
    h0 = rng.uniform(-np.pi, np.pi, E)
    u0 = np.stack([np.cos(h0), np.sin(h0)], axis=1)
    n0 = np.stack([-u0[:, 1], u0[:, 0]], axis=1)
    sp0 = np.where(rng.random(E) < 0.2, 0.0, rng.uniform(0.0, 20.0, E))
    acc = rng.uniform(-5.0, 3.0, E)
    sp1_raw = sp0 + acc * tau
    stop = sp1_raw < 0
    dur = np.where(stop, sp0 / np.maximum(-acc, 1e-9), tau)
    sp1 = np.maximum(sp1_raw, 0.0)
    ahead = np.where(stop, sp0 * dur / 2, (sp0 + sp1) / 2 * tau) * rng.uniform(0.9, 1.1, E)
    ahead[rng.random(E) < 0.05] *= -0.5  # targets behind: reversing edges
    lateral = rng.normal(0.0, 1.0, E) * (rng.random(E) < 0.6)
    p0 = rng.normal(0, 30, (E, 2))
    p1 = p0 + ahead[:, None] * u0 + lateral[:, None] * n0
    h1 = h0 + rng.normal(0, 0.05, E)
    v1 = sp1[:, None] * np.stack([np.cos(h1), np.sin(h1)], axis=1)
    return p0, sp0[:, None] * u0, p1, v1, dur, h0


def test_vectorised_edges_equal_the_plain_reference():
    rng = np.random.default_rng(3)
    E = 400
    p0, v0, p1, v1, dur, h0 = _random_edges(rng, E)
    e = hermite_edges(p0, v0, p1, v1, dur, h0, CFG)
    ref = [reference_edge(p0[i], v0[i], p1[i], v1[i], dur[i], h0[i]) for i in range(E)]
    feasible = np.array([r[1] for r in ref])
    assert 0.1 < feasible.mean() < 0.9  # the sample exercises both outcomes
    np.testing.assert_array_equal(e.feasible, feasible)
    for i in np.flatnonzero(feasible):
        np.testing.assert_allclose(e.samples[i], ref[i][0], atol=1e-7, rtol=1e-9)


def test_each_acceleration_limit_decides_edges_as_the_plain_reference_does():
    """Lane changes at speed (lateral acceleration the binding limit: curvature stays far below
    its limit above 10 m/s) and hard speed changes in a straight line (longitudinal), each
    straddling its limit: the compiled edges are feasible exactly where the plain reference is."""
    rng = np.random.default_rng(11)
    E = 300
    h0 = rng.uniform(-np.pi, np.pi, E)
    u = np.stack([np.cos(h0), np.sin(h0)], axis=1)
    n = np.stack([-u[:, 1], u[:, 0]], axis=1)
    speed = rng.uniform(10.0, 25.0, E)
    tau = CFG.stage_duration
    lateral = np.where(np.arange(E) < E // 2, rng.uniform(2.0, 9.0, E), 0.0)  # peak 6 d / tau^2
    dv = np.where(np.arange(E) < E // 2, 0.0, rng.uniform(-20.0, 20.0, E))  # peak |dv| / tau * 1.5
    p0 = rng.normal(0.0, 30.0, (E, 2))
    v0 = speed[:, None] * u
    v1 = np.maximum(speed + dv, 0.5)[:, None] * u
    p1 = p0 + ((speed + np.maximum(speed + dv, 0.5)) / 2 * tau)[:, None] * u + lateral[:, None] * n
    e = hermite_edges(p0, v0, p1, v1, np.full(E, tau), h0, CFG)
    ref = np.array([reference_edge(p0[i], v0[i], p1[i], v1[i], tau, h0[i])[1] for i in range(E)])
    np.testing.assert_array_equal(e.feasible, ref)
    for part in (slice(0, E // 2), slice(E // 2, E)):
        assert 0.2 < ref[part].mean() < 0.8  # each half straddles its limit


def test_stopping_edge_brakes_at_constant_deceleration_then_stands_still():
    v0, a = 6.0, -3.0
    ds, v_end, arrival = longitudinal_targets(v0, a, 2.5, CFG.v_max)
    assert v_end == 0.0 and arrival == pytest.approx(2.0) and ds == pytest.approx(6.0)
    e = hermite_edges([[0.0, 0.0]], [[v0, 0.0]], [[ds, 0.0]], [[0.0, 0.0]], [arrival], [0.0], CFG)
    s = e.samples[0]
    assert e.feasible[0]
    t = np.arange(26) * DT
    np.testing.assert_allclose(s[:, PX], np.where(t < 2.0, v0 * t + a * t ** 2 / 2, 6.0), atol=1e-9)
    np.testing.assert_allclose(s[:20, PACCEL], a, atol=1e-9)
    np.testing.assert_allclose(s[21:, [PSPEED, PACCEL]], 0.0, atol=1e-12)


def test_infeasible_edges_are_rejected():
    def edge(p1, v1, v0=(10.0, 0.0), dur=2.5):
        return hermite_edges([[0.0, 0.0]], [v0], [p1], [v1], [dur], [0.0], CFG).feasible[0]
    assert edge((25.0, 0.0), (10.0, 0.0))  # straight, constant speed
    assert not edge((25.0, 8.0), (10.0, 0.0))  # 8 m sideways in 2.5 s: 7.7 m/s^2 lateral
    assert not edge((5.0, 0.0), (0.0, 0.0))  # would have to reverse: speed < 0
    assert not edge((45.0, 0.0), (22.0, 0.0))  # +4.8 m/s^2 then more: |a| > 6 at the end
    assert not edge((3.0, 1.5), (2.0, 0.0), v0=(0.0, 0.0))  # sideways start from standstill


def test_longitudinal_targets_clip_speed_to_zero_and_v_max():
    ds, v, t = longitudinal_targets(np.array([10.0, 10.0, 34.0, 40.0]), np.array([-1.0, -5.0, 2.0, 0.0]), 2.5, 35.0)
    np.testing.assert_allclose(v, [7.5, 0.0, 35.0, 35.0])
    np.testing.assert_allclose(t, [2.5, 2.0, 2.5, 2.5])
    np.testing.assert_allclose(ds, [10 * 2.5 - 0.5 * 6.25, 10.0, 34 * 0.5 + 0.5 * 2 * 0.25 + 35 * 2.0, 37.5 * 2.5])


# ---- compiled kernels = the vectorised numpy definitions (bit for bit) -----------------------
# The tree runs compiled loops (sparq.planning._tree_kernels); these are the numpy array
# programs they replaced, kept here as the definitions the loops must reproduce exactly.


def _numpy_hermite_edges(p0, v0, p1, v1, duration, start_heading, cfg: TreeConfig = CFG):
    """``(samples, feasible)`` of :func:`hermite_edges` as whole-array numpy operations."""
    p0, v0, p1, v1 = (np.asarray(a, np.float64).reshape(-1, 2) for a in (p0, v0, p1, v1))
    E, K = len(p0), cfg.steps_per_stage
    t = np.arange(K + 1) * cfg.dt
    dur_raw = np.asarray(duration, np.float64).reshape(-1)
    dur = np.maximum(dur_raw, 1e-9)[:, None]
    inv = 1.0 / dur
    dp = p1 - p0
    c = (3.0 * dp * inv - 2.0 * v0 - v1) * inv
    d = (-2.0 * dp * inv + v0 + v1) * (inv * inv)
    coef = np.empty((2 * E, 4))
    for j, a in enumerate((p0, v0, c, d)):
        coef[:E, j], coef[E:, j] = a[:, 0], a[:, 1]
    one = np.ones_like(t)
    pos = coef @ np.stack([one, t, t * t, t * t * t])
    vel = coef[:, 1:] @ np.stack([one, 2.0 * t, 3.0 * t * t])
    acc = coef[:, 2:] @ np.stack([2.0 * one, 6.0 * t])
    px, py, vx, vy, ax, ay = pos[:E], pos[E:], vel[:E], vel[E:], acc[:E], acc[E:]
    stops = np.flatnonzero(dur_raw < t[-1] - 1e-9)
    after = t[None, :] > dur[stops] + 1e-9
    for arr, value in ((px, p1[stops, :1]), (py, p1[stops, 1:]), (vx, v1[stops, :1]),
                       (vy, v1[stops, 1:]), (ax, 0.0), (ay, 0.0)):
        arr[stops] = np.where(after, value, arr[stops])
    speed_abs = np.sqrt(vx * vx + vy * vy)
    inv_speed = 1.0 / np.maximum(speed_abs, 1e-12)
    ux, uy = vx * inv_speed, vy * inv_speed
    slow = speed_abs < cfg.curvature_min_speed
    sr = np.flatnonzero(slow.any(axis=1))
    h0 = np.asarray(start_heading, np.float64).reshape(-1)
    R = len(sr)
    rx, ry = np.cos(h0[sr])[:, None], np.sin(h0[sr])[:, None]
    fx, fy = np.concatenate([rx, ux[sr]], axis=1), np.concatenate([ry, uy[sr]], axis=1)
    moving = np.concatenate([np.ones((R, 1), bool), speed_abs[sr] > 1e-9], axis=1)
    src = np.maximum.accumulate(np.where(moving, np.arange(K + 2)[None, :], 0), axis=1)
    src += (np.arange(R) * (K + 2))[:, None]
    fx, fy = fx.ravel()[src], fy.ravel()[src]
    sign = 1.0 - 2.0 * (np.cumsum(fx[:, 1:] * fx[:, :-1] + fy[:, 1:] * fy[:, :-1] < 0.0, axis=1) & 1)
    sx, sy = fx[:, 1:] * sign, fy[:, 1:] * sign
    ux[sr], uy[sr] = sx, sy
    speed = speed_abs.copy()
    speed[sr] = speed_abs[sr] * sign
    a_lon = ax * ux
    a_lon += ay * uy
    a_lat = ux * ay
    a_lat -= uy * ax
    curvature = a_lat * (inv_speed * inv_speed)
    kmax = cfg.max_curvature
    abs_k = np.abs(curvature)
    feasible = ((np.abs(a_lon).max(axis=1) <= cfg.max_longitudinal_acceleration)
                & (np.abs(a_lat).max(axis=1) <= cfg.max_lateral_acceleration))
    ok_k = abs_k.max(axis=1) <= kmax
    sl = slow[sr]
    ok_k[sr] = np.where(sl, 0.0, abs_k[sr]).max(axis=1) <= kmax
    curvature[sr] = np.minimum(np.maximum(curvature[sr], -kmax), kmax)
    hx_prev, hy_prev = np.concatenate([rx, sx[:, :-1]], axis=1), np.concatenate([ry, sy[:, :-1]], axis=1)
    dheading = np.arctan2(np.abs(hx_prev * sy - hy_prev * sx), hx_prev * sx + hy_prev * sy)
    qx, qy = px[sr], py[sr]
    step = np.hypot(qx - np.concatenate([p0[sr, :1], qx[:, :-1]], axis=1),
                    qy - np.concatenate([p0[sr, 1:], qy[:, :-1]], axis=1))
    touches = sl.copy()
    touches[:, 1:] |= sl[:, :-1]
    feasible[sr] &= (~touches | (dheading <= kmax * step + cfg.heading_step_tolerance)).all(axis=1)
    feasible[sr] &= speed[sr].min(axis=1) >= cfg.min_speed
    feasible &= ok_k
    samples = np.stack([px, py, np.arctan2(uy, ux), speed, a_lon, curvature], axis=-1)
    return samples, feasible


def test_compiled_edges_equal_the_numpy_definition():
    rng = np.random.default_rng(5)
    for E in (1, 7, 400):
        args = _random_edges(rng, E)
        e = hermite_edges(*args, CFG)
        samples, feasible = _numpy_hermite_edges(*args)
        np.testing.assert_array_equal(e.feasible, feasible)
        np.testing.assert_array_equal(e.samples, samples)


def test_compiled_longitudinal_targets_equal_the_numpy_definition():
    from sparq.planning import _tree_kernels
    rng = np.random.default_rng(6)
    speed = np.concatenate([[0.0, 35.0, 40.0, 34.9], rng.uniform(0.0, 45.0, 60)])
    accel = np.array([-5.0, -3.0, -1.5, 0.0, 1.0, 2.0, -2.0, 1e-14])
    for got, want in zip(_tree_kernels.longitudinal(speed, accel, 2.5, 35.0),
                         longitudinal_targets(speed[:, None], accel, 2.5, 35.0)):
        np.testing.assert_array_equal(got, want)


def _numpy_lane_keys(lane_ok, na, offsets, u):
    """Ranking keys ``[n, 3, Na, No]`` of the lane terminals from the random numbers ``u``."""
    n = lane_ok.shape[0]
    centre = offsets == 0.0
    others = max(int((~centre).sum()), 1)
    pos_of_accel = np.argsort(np.argsort(u[:, :na], axis=1), axis=1)
    lane_rank = np.argsort(np.argsort(np.where(lane_ok, u[:, na:na + 3], 2.0), axis=1), axis=1)
    m = np.maximum(lane_ok.sum(axis=1), 1)[:, None]
    step = np.maximum(1, na // m)
    j = ((pos_of_accel[:, None, :] - (lane_rank * step)[:, :, None]) % na) * m[:, :, None] + lane_rank[:, :, None]
    rotation = (u[:, na + 3:] * others).astype(np.int64).reshape(n, 3, na, 1)
    rounds = np.where(centre, 0, (np.cumsum(~centre) - 1 + rotation) % others)
    return np.where(centre, 1, 2) * 1e6 + rounds * 1e3 + j[..., None]


def _random_ranking(rng: np.random.Generator, n: int, offsets: tuple, lane_prob: float, current_prob: float | None,
                    levels: int):
    """Random candidates of ``n`` nodes (coarse terminals: many duplicates) and their compiled
    ranking: ``C, u, lane_ok, ok, p1, v1, dur, rank, kept``."""
    from sparq.planning import _tree_kernels
    from sparq.planning.tree import _HASH, _QUANTUM, _candidate_layout
    layout = _candidate_layout(CFG.accelerations, tuple(offsets))
    na, C = len(CFG.accelerations), 2 + len(layout.slot_of)
    lane_ok = rng.random((n, 3)) < lane_prob
    if current_prob is not None:
        lane_ok[:, 0] |= rng.random(n) < current_prob
    ok = rng.random((n, C)) < 0.8
    ok[:, 2:] &= lane_ok[:, layout.slot_of]  # lane terminals exist only on existing lanes
    p1 = rng.integers(0, levels, (n, C, 2)) * 0.5
    v1 = rng.integers(0, 2, (n, C, 2)) * 0.25
    dur = np.where(rng.random((n, C)) < 0.8, 2.5, 1.5)
    u = rng.random((n, na + 3 + 3 * na))
    rank, kept = _tree_kernels.rank_candidates(u, lane_ok, ok, p1, v1, dur, layout, 1.0 / _QUANTUM, _HASH)
    return C, u, lane_ok, ok, p1, v1, dur, rank, kept


@pytest.mark.parametrize("offsets", [CFG.lateral_offsets, (2.0, -2.0), (0.0,)])
def test_compiled_ranking_equals_the_numpy_definition(offsets):
    """Keys, duplicates (same rounded terminal and arrival: the smallest key stays) and the
    stable order of the kept candidates."""
    from sparq.planning.tree import _HASH, _QUANTUM
    rng = np.random.default_rng(7)
    n, na, off = 12, len(CFG.accelerations), np.asarray(offsets)
    C, u, lane_ok, ok, p1, v1, dur, rank, kept = _random_ranking(rng, n, offsets, 0.7, 0.8, 3)
    key = np.empty((n, C))
    key[:, 0], key[:, 1] = 0.0, 1.0
    key[:, 2:] = _numpy_lane_keys(lane_ok, na, off, u).reshape(n, -1)
    key[~ok] = np.inf
    ni, ci = np.nonzero(key < np.inf)
    q = np.concatenate([p1[ni, ci], v1[ni, ci], dur[ni, ci, None]], axis=1)
    hsh = np.rint(q * (1.0 / _QUANTUM)).astype(np.int64) @ _HASH
    order = np.lexsort((key[ni, ci], hsh, ni))
    hs, ns = hsh[order], ni[order]
    dup = order[1:][(ns[1:] == ns[:-1]) & (hs[1:] == hs[:-1])]
    key[ni[dup], ci[dup]] = np.inf
    want = np.argsort(key, axis=1, kind="stable")
    np.testing.assert_array_equal(kept, (key < np.inf).sum(axis=1))
    assert 0 < kept.min() and kept.max() < ok.sum(axis=1).max()  # duplicates were dropped
    for i in range(n):
        np.testing.assert_array_equal(rank[i, :kept[i]], want[i, :kept[i]])
        assert sorted(rank[i]) == list(range(C))


def _numpy_end_samples_feasible(pos, speed, u_node, p1, v1, dur, cfg: TreeConfig = CFG):
    tau = cfg.stage_duration
    d_ = np.maximum(dur, 1e-9)[..., None]
    v0 = (speed[:, None] * u_node)[:, None, :]
    dp = p1 - pos[:, None, :]
    c2 = 2.0 * (3.0 * dp / d_ - 2.0 * v0 - v1) / d_
    u = u_node[:, None, :]
    lon0 = c2[..., 0] * u[..., 0] + c2[..., 1] * u[..., 1]
    lat0 = u[..., 0] * c2[..., 1] - u[..., 1] * c2[..., 0]
    A, B, kmax = cfg.max_longitudinal_acceleration, cfg.max_lateral_acceleration, cfg.max_curvature
    v0sq = (speed * speed)[:, None]
    ok = (np.abs(lon0) <= A) & (np.abs(lat0) <= B)
    ok &= (v0sq < cfg.curvature_min_speed ** 2) | (np.abs(lat0) <= kmax * v0sq)
    acc1 = c2 + 6.0 * (-2.0 * dp / d_ + v0 + v1) / (d_ * d_) * d_
    v1sq = v1[..., 0] ** 2 + v1[..., 1] ** 2
    dot = v1[..., 0] * acc1[..., 0] + v1[..., 1] * acc1[..., 1]
    cr = v1[..., 0] * acc1[..., 1] - v1[..., 1] * acc1[..., 0]
    full = (dur >= tau - 1e-9) & (v1sq > 1e-18)
    ok_end = ((dot * dot <= A * A * v1sq) & (cr * cr <= B * B * v1sq)
              & ((v1sq < cfg.curvature_min_speed ** 2) | (cr * cr <= kmax * kmax * v1sq ** 3)))
    return ok & (~full | ok_end)


def _random_terminals(rng: np.random.Generator, n: int, C: int, min_duration: float):
    """``n`` random nodes (some nearly standing) and ``C`` candidate terminals each, roughly
    ahead of the node: ``pos, heading, u_node, speed, p1, v1, dur``; most candidates run the whole
    stage, the others ``min_duration`` to a stage."""
    pos = rng.normal(0.0, 50.0, (n, 2))
    heading = rng.uniform(-np.pi, np.pi, n)
    u_node = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    speed = np.where(rng.random(n) < 0.2, rng.uniform(0.0, 0.6, n), rng.uniform(0.0, 30.0, n))
    tau = CFG.stage_duration
    dur = np.where(rng.random((n, C)) < 0.7, tau, rng.uniform(min_duration, tau, (n, C)))
    ahead = speed[:, None] * dur * rng.uniform(0.8, 1.2, (n, C))
    side = rng.normal(0.0, 1.0, (n, C))
    normal = np.stack([-u_node[:, 1], u_node[:, 0]], axis=-1)
    p1 = pos[:, None] + ahead[..., None] * u_node[:, None] + side[..., None] * normal[:, None]
    turn = heading[:, None] + rng.normal(0.0, 0.1, (n, C))
    v1 = (speed[:, None] * rng.uniform(0.7, 1.3, (n, C)))[..., None] * np.stack([np.cos(turn), np.sin(turn)], axis=-1)
    return pos, heading, u_node, speed, p1, v1, dur


def test_compiled_end_sample_checks_equal_the_numpy_definition():
    from sparq.planning.tree import _end_samples_feasible
    rng = np.random.default_rng(8)
    n, C = 20, 92
    pos, heading, u_node, speed, p1, v1, dur = _random_terminals(rng, n, C, 0.1)
    valid = rng.random((n, C)) < 0.9
    got = _end_samples_feasible(pos, speed, u_node, p1, v1, dur, valid, CFG)
    want = valid & _numpy_end_samples_feasible(pos, speed, u_node, p1, v1, dur)
    assert 0.1 < want.mean() < 0.9
    np.testing.assert_array_equal(got, want)


def test_end_sample_checks_agree_with_the_plain_edge_reference():
    """Independent of the numpy program above: a candidate the end-sample check rules out is
    infeasible by the plain per-sample reference (:func:`reference_edge`), and one it keeps passes
    the limits at the reference's first sample and, for whole-stage edges, its last one."""
    from sparq.planning.tree import _end_samples_feasible
    rng = np.random.default_rng(9)
    n, C = 12, 40
    pos, heading, u_node, speed, p1, v1, dur = _random_terminals(rng, n, C, 0.3)
    got = _end_samples_feasible(pos, speed, u_node, p1, v1, dur, np.ones((n, C), bool), CFG)
    assert 0.1 < got.mean() < 0.9
    A, B, kmax = CFG.max_longitudinal_acceleration, CFG.max_lateral_acceleration, CFG.max_curvature
    for i in range(n):
        for c in range(C):
            samples, feasible = reference_edge(pos[i], speed[i] * u_node[i], p1[i, c], v1[i, c], dur[i, c], heading[i])
            if not got[i, c]:
                assert not feasible, (i, c)
                continue
            ends = [0] + ([CFG.steps_per_stage] if dur[i, c] >= CFG.stage_duration - 1e-9 else [])
            for k in ends:
                sp, a_lon, kappa = abs(samples[k, PSPEED]), samples[k, PACCEL], samples[k, PCURVATURE]
                assert abs(a_lon) <= A + 1e-9, (i, c, k)
                if sp >= CFG.curvature_min_speed:
                    assert abs(kappa) <= kmax + 1e-9 and abs(kappa) * sp * sp <= B + 1e-9, (i, c, k)


def test_ranking_keeps_one_of_each_distinct_terminal_primitives_and_centre_lane_first():
    """Properties of the compiled ranking that do not depend on how its keys are drawn: every
    feasible candidate with a terminal (position, velocity, arrival rounded to the quantum) not
    seen before is kept exactly once; the two primitives come first; lane terminals on the lane's
    centre (offset 0) come before the offset ones."""
    from sparq.planning.tree import _QUANTUM, _candidate_layout
    rng = np.random.default_rng(17)
    n = 10
    C, u, lane_ok, ok, p1, v1, dur, rank, kept = _random_ranking(rng, n, CFG.lateral_offsets, 0.8, None, 4)
    layout = _candidate_layout(CFG.accelerations, CFG.lateral_offsets)
    centre = np.concatenate([[True, True], layout.offsets[layout.offset_of] == 0.0])
    for i in range(n):
        terminal = {c: tuple(np.rint(np.r_[p1[i, c], v1[i, c], dur[i, c]] / _QUANTUM).astype(int))
                    for c in np.flatnonzero(ok[i])}
        order = list(rank[i, :kept[i]])
        assert kept[i] == len(set(terminal.values())) < ok[i].sum()  # duplicates were dropped
        assert sorted({terminal[c] for c in order}) == sorted(set(terminal.values()))
        assert all(ok[i, c] for c in order)
        prims = [c for c in (0, 1) if ok[i, c]]
        assert order[:len(prims)] == prims
        tiers = [0 if c < 2 else (1 if centre[c] else 2) for c in order]
        assert tiers == sorted(tiers)
        assert sorted(rank[i]) == list(range(C))


def _chain_maps():
    return [straight_road(3, breaks=(40.0, 90.0)), curved_road(60.0, 2), curved_road(300.0, 3)]


def test_lane_chains_equal_the_numpy_definition():
    """Chain polylines (duplicate joints dropped), arc lengths and the cached directions."""
    from sparq.planning.lanegraph import Chain, LaneGraph
    for m in _chain_maps():
        graph = LaneGraph(m)
        for lane in range(m.num_lanes):
            ch = graph.chain(lane, CFG.chain_lookahead, CFG.chain_max_lanes)
            parts = []
            for ln in ch.lanes:
                p = m.lane(ln)
                if parts and np.linalg.norm(parts[-1][-1] - p[0]) < 1e-6:
                    p = p[1:]
                parts.append(p)
            xy = np.concatenate(parts, axis=0)
            xy = xy[np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-9])]
            cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
            plain = Chain(xy=xy, cum=cum, lanes=ch.lanes, lane_start=ch.lane_start)  # properties in numpy
            for name in ("xy", "cum", "seg_dir", "vertex_tangent"):
                np.testing.assert_array_equal(getattr(ch, name), getattr(plain, name))


def test_compiled_chain_look_ups_equal_the_chain_batch():
    from sparq.planning import _tree_kernels as K
    from sparq.planning.lanegraph import ChainBatch, LaneGraph
    rng = np.random.default_rng(9)
    for m in _chain_maps():
        graph = LaneGraph(m)
        b = ChainBatch([graph.chain(ln, CFG.chain_lookahead, CFG.chain_max_lanes) for ln in range(m.num_lanes)])
        k = rng.integers(0, len(b.chains), 500)
        s = rng.uniform(-30.0, 1.1 * b.length.max(), 500)
        s[:5] = [0.0, b.length[k[1]], -1e-12, b.length[k[3]] + 1e-9, 1.0]
        xy, tan = K.chain_interpolate_tangent(b.arrays(), k, s)
        want_xy, want_tan = b.interpolate_tangent(k, s)
        np.testing.assert_array_equal(xy, want_xy)
        np.testing.assert_array_equal(tan, want_tan)
        pts = xy + rng.normal(0.0, 3.0, xy.shape)
        for got, want in zip(K.chain_project(b.arrays(), k, pts), b.project(k, pts)):
            np.testing.assert_array_equal(got, want)


def test_compiled_lane_lookup_equals_the_lane_index():
    """The node lanes: ``LaneIndex.lookup`` with the node headings, then its fallback."""
    from sparq.planning.lanegraph import LaneGraph
    from sparq.planning.tree import _node_lanes
    rng = np.random.default_rng(10)
    for m in _chain_maps():
        graph = LaneGraph(m)
        v = rng.integers(0, len(m.lane_xy), 400)
        pts = m.lane_xy[v] + rng.normal(0.0, 3.0, (400, 2))
        pts[:20] = m.lane_xy[v[:20]]  # on the vertices (lane joints included)
        heading = graph.segment_heading[v] + rng.normal(0.0, 0.6, 400)
        heading[20:40] += np.pi  # against the lane
        lane, s, d = _node_lanes(graph, pts, heading, CFG)
        err = CFG.lane_max_heading_error
        want = graph.index.lookup(pts, heading, max_heading_error=err)
        miss = want.lane < 0
        wide = graph.index.lookup(pts[miss], heading[miss], max_offset=CFG.lane_fallback_max_offset,
                                  max_heading_error=err)
        for got, w, f in ((lane, want.lane, wide.lane), (s, want.s, wide.s), (d, want.d, wide.d)):
            w = w.copy()
            w[miss] = f
            np.testing.assert_array_equal(got, w)
        assert 0 < miss.mean() and (lane >= 0).mean() > 0.5


# ---- configuration ---------------------------------------------------------------------------


@pytest.mark.parametrize("key,value", [
    ("stage_duration", 2.55), ("max_children", 1), ("max_plans", 100), ("v_max", 0.0),
    ("max_curvature", -0.1), ("min_speed", 0.5), ("accelerations", []), ("lateral_offsets", [0.0, 0.0]),
])
def test_invalid_config_raises_naming_the_key(key, value):
    with pytest.raises(ConfigError, match=key):
        TreeConfig.from_conf(load_conf("planner/tree", **{key: value}))


def test_unknown_config_key_is_rejected():
    with pytest.raises(ConfigError, match="max_chlidren"):
        TreeConfig.from_conf(load_conf("planner/tree", max_chlidren=3))


def test_config_changes_the_tree():
    cfg = TreeConfig.from_conf(load_conf("planner/tree", accelerations=[0.0], lateral_offsets=[0.0],
                                         max_children=4, max_plans=16))
    plans = build_tree(make_scene(straight_road(3), (0.0, 3.5, 0.0, 10.0)), cfg)
    assert plans.traj.shape == (16, 51, 6)
    lane = plans.mask & (plans.kind == KIND_LANE).all(axis=1)
    assert np.all(plans.terminal_accel[lane] == 0.0) and np.all(plans.terminal_offset[lane] == 0.0)


# ---- synthetic scenes ------------------------------------------------------------------------


def _synthetic_source():
    from hydra.utils import instantiate
    return instantiate(load_conf("generator/synthetic"))  # a failure to build it is a failure


# From (near) standstill the cubic edges cannot move sideways within the curvature limit (the
# lateral acceleration of a cubic peaks at the start, where the speed is lowest), so a crawling
# ego gets mostly longitudinal children (about 26-62 plans). The synthetic world keeps such
# scenes rare (conf/generator/synthetic.yaml: ego.crawl_*), and the criterion holds over all scenes.
MIN_PLANS_ANY_SCENE = 16


def _synthetic_counts(seeds: range) -> np.ndarray:
    src = _synthetic_source()
    counts = []
    for seed in seeds:
        plans = build_tree(src.scene(seed), CFG)
        check_dynamics(plans)
        counts.append(plans.num_valid)
    return np.asarray(counts)


def test_synthetic_scenes_have_enough_plans_fast():
    counts = _synthetic_counts(range(60))
    assert counts.min() >= MIN_PLANS_ANY_SCENE
    assert np.mean(counts >= 64) >= 0.9


@pytest.mark.slow
def test_synthetic_scenes_have_enough_plans():
    """At least 64 feasible plans on at least 95 % of synthetic scenes (seeds 0..999)."""
    counts = _synthetic_counts(range(1000))
    assert counts.min() >= MIN_PLANS_ANY_SCENE
    assert np.mean(counts >= 64) >= 0.95
