"""The map rules on a curve and through an intersection turn against values computed from circle
geometry alone (no code of the rules): stop-line distance, progression, centerline offset,
alignment, the speed limit of the lane under the ego, and the offroad margin.

The maps are sampled polylines (0.5 m chords on the arcs), so the expectations hold up to the
chords' error: the sagitta ``c^2 / 8 r`` for offsets, half a chord's turn at a straight-to-arc
joint for headings, and the raster's bound (:func:`reference.raster_error_bound`) for offroad.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from sparq.config import load_conf
from sparq.planning import reference
from sparq.planning.predict import PredictorConfig, predict_agents
from sparq.planning.rules import (
    OFFROAD, PROGRESSION, ROUTE_ALIGNMENT, ROUTE_CENTERLINE_DISTANCE, SPEED_LIMIT, TRAFFIC_LIGHT, RuleConfig,
    rule_robustness,
)
from sparq.scene import MapData
from sparq.scenes.handmade import curved_road, make_scene

CFG = RuleConfig.from_conf(load_conf("planner/rules"))
PRED = PredictorConfig.from_conf(load_conf("planner/predictor"))
T, DT, L_EGO, W_EGO = 50, 0.1, 4.6, 1.9
CHORD = 0.5  # m between the arcs' vertices (curved_road and the turn below)


def rho(scene, plans):
    return rule_robustness(scene, plans, predict_agents(scene, PRED), CFG)


def plan_along(path, u0: float, v0: float, accel: float = 0.0, offset: float = 0.0,
               heading_error: float = 0.0) -> np.ndarray:
    """``[T+1, 6]`` plan whose centre is ``offset`` m left of the path at path arc length
    ``u(t) = u0 + v0 t + accel t^2 / 2``, heading the path's + ``heading_error``; its speed
    column is ``du/dt`` (the rules read the columns as given)."""
    t = np.arange(T + 1) * DT
    u = u0 + v0 * t + 0.5 * accel * t * t
    xy, h = path(u)
    normal = np.stack([-np.sin(h), np.cos(h)], axis=1)
    plan = np.zeros((T + 1, 6))
    plan[:, :2] = xy + offset * normal
    plan[:, 2] = h + heading_error
    plan[:, 3] = v0 + accel * t
    plan[:, 4] = accel
    return plan


# ---- a left curve: straight lead-in along +x to x = 0, then an arc of radius R about (0, R) -----
R, LEAD, W = 40.0, 60.0, 3.5
LIMITS = (15.0, 10.0)  # lead-in, arc


def curve_scene(ego_u: float, red_arc: bool = False, sweep: float = np.pi / 2):
    m = curved_road(radius=R, num_lanes=1, lane_width=W, sweep=sweep, lead_in=LEAD)
    m = dataclasses.replace(m, lane_speed_limit=np.array(LIMITS))
    xy, h = curve_path(np.array([ego_u]))
    return make_scene(m, (xy[0, 0], xy[0, 1], h[0], 10.0), route=[0, 1], red_lanes=[1] if red_arc else [])


def curve_path(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centreline point and heading at arc length ``u`` from the start of the lead-in."""
    phi = np.maximum(u - LEAD, 0.0) / R
    straight = u < LEAD
    x = np.where(straight, u - LEAD, R * np.sin(phi))
    y = np.where(straight, 0.0, R - R * np.cos(phi))
    return np.stack([x, y], axis=1), np.where(straight, 0.0, phi)


def test_route_rules_on_a_curve_follow_the_arc():
    u0, v0, a, delta, eps = LEAD + 8.0, 11.0, -1.2, -0.6, 0.12  # on the arc, 0.6 m outside, heading off
    plan = plan_along(curve_path, u0, v0, a, offset=delta, heading_error=eps)
    got = rho(curve_scene(u0), plan[None])[0]
    sagitta = CHORD ** 2 / (8 * (R - abs(delta)))
    u_t = u0 + v0 * 5.0 + 0.5 * a * 25.0
    assert abs(got[ROUTE_CENTERLINE_DISTANCE] - (CFG.centerline_tolerance - abs(delta))) <= sagitta + 1e-6
    assert abs(got[ROUTE_ALIGNMENT] - (CFG.alignment_tolerance - eps)) <= 1e-4  # interior of the arc
    # arc length along the route, not the chord between the end points (that is 0.9 m shorter);
    # an offset point's foot on a chord lies up to |delta| / R of half a chord off its angle's
    want = (u_t - u0) - CFG.progression_factor * LIMITS[1] * 5.0
    assert abs(got[PROGRESSION] - want) <= abs(delta) / R * CHORD + 1e-3
    chord = 2 * R * np.sin((u_t - u0) / (2 * R)) - CFG.progression_factor * LIMITS[1] * 5.0
    assert abs(got[PROGRESSION] - chord) > 0.5
    assert abs(got[SPEED_LIMIT] - (LIMITS[1] + CFG.speed_tolerance - (v0 + a * DT))) <= 1e-9  # fastest at step 1
    # offroad: the corners' radial distance from the lane's circle, inside a 3.5 m strip
    t = np.arange(1, T + 1) * DT
    phi = (u0 + v0 * t + 0.5 * a * t * t - LEAD) / R
    r, h = R - delta, phi + eps
    centre = np.stack([r * np.sin(phi), R - r * np.cos(phi)], axis=1)
    corners = [centre + sx * 0.5 * L_EGO * np.stack([np.cos(h), np.sin(h)], 1)
               + sy * 0.5 * W_EGO * np.stack([-np.sin(h), np.cos(h)], 1) for sx in (1, -1) for sy in (1, -1)]
    radial = np.array([np.hypot(c[:, 0], c[:, 1] - R) for c in corners])
    want_offroad = (W / 2 - np.abs(radial - R)).min()
    assert abs(got[OFFROAD] - want_offroad) <= reference.raster_error_bound(CFG.raster_resolution)
    assert want_offroad < 0.7  # the outer corners come close to the edge: a real test of the margin


def test_speed_limit_is_that_of_the_lane_under_the_ego_across_the_joint():
    # Braking from the 15 m/s lead-in into the 10 m/s arc: the worst step is the first one whose
    # centre is on the arc (the route lane there), 0.2 m past the joint.
    v0, a = 13.0, -1.0
    t = np.arange(T + 1) * DT
    u0 = LEAD + 0.2 - (v0 * 2.1 + 0.5 * a * 2.1 ** 2)
    u = u0 + v0 * t + 0.5 * a * t * t
    assert u[20] < LEAD < u[21] < LEAD + 0.25
    plan = plan_along(curve_path, u0, v0, a)
    got = rho(curve_scene(u0), plan[None])[0]
    v = v0 + a * t
    limit = np.where(u >= LEAD, LIMITS[1], LIMITS[0])
    assert abs(got[SPEED_LIMIT] - (limit + CFG.speed_tolerance - v)[1:].min()) <= 1e-9
    assert abs(got[SPEED_LIMIT] - (LIMITS[1] + CFG.speed_tolerance - v[21])) <= 1e-9
    # progression uses the limit of the lane under the ego at t0 (the lead-in)
    want = (u[-1] - u[0]) - CFG.progression_factor * LIMITS[0] * 5.0
    assert abs(got[PROGRESSION] - want) <= 1e-3


def test_stop_line_at_the_end_of_a_curved_lane():
    sweep = np.pi / 4
    s_stop = LEAD + R * sweep  # the red arc lane ends at its stop line
    for v0, a in ((9.0, -1.8), (6.0, 0.0)):  # stops 5.2 m short of it / its front crosses it
        u0 = s_stop - 30.0
        plan = plan_along(curve_path, u0, v0, a, heading_error=0.05)
        got = rho(curve_scene(u0, red_arc=True, sweep=sweep), plan[None])[0]
        t = np.arange(1, T + 1) * DT
        front = u0 + v0 * t + 0.5 * a * t * t + 0.5 * L_EGO * np.cos(0.05)
        want = np.clip((s_stop - front).min(), -CFG.clip, CFG.clip)
        assert abs(got[TRAFFIC_LIGHT] - want) <= 1e-3, (v0, a)


# ---- an intersection: approach along +x to the stop line at x = 0, a left-turn connector of
# radius RC to (RC, RC), then the exit lane north ----------------------------------------------
RC, APPROACH = 15.0, 80.0
TURN_LIMITS = (13.9, 8.0, 13.9)


def turn_path(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    arc = np.pi / 2 * RC
    phi = np.clip(u - APPROACH, 0.0, arc) / RC
    x = np.where(u < APPROACH, u - APPROACH, np.where(u < APPROACH + arc, RC * np.sin(phi), RC))
    y = np.where(u < APPROACH, 0.0, np.where(u < APPROACH + arc, RC - RC * np.cos(phi), RC + u - APPROACH - arc))
    return np.stack([x, y], axis=1), np.where(u < APPROACH, 0.0, phi)


def turn_scene(ego_u: float, red: bool) -> object:
    approach = np.stack([np.linspace(-APPROACH, 0.0, 81), np.zeros(81)], axis=1)
    n = int(np.ceil(np.pi / 2 * RC / CHORD)) + 1
    phi = np.linspace(0.0, np.pi / 2, n)
    connector = np.stack([RC * np.sin(phi), RC - RC * np.cos(phi)], axis=1)
    exit_lane = np.stack([np.full(86, RC), np.linspace(RC, RC + 85.0, 86)], axis=1)
    m = MapData.from_lists(lanes=[approach, connector, exit_lane], successors=[[1], [2], []],
                           lane_width=np.full(3, 3.5), lane_speed_limit=np.array(TURN_LIMITS),
                           lane_is_connector=np.array([False, True, False]))
    xy, h = turn_path(np.array([ego_u]))
    return make_scene(m, (xy[0, 0], xy[0, 1], h[0], 8.0), route=[0, 1, 2], red_lanes=[0] if red else [])


def test_stop_line_distance_before_an_intersection():
    for u0, v0, a in ((50.0, 10.0, -2.0), (68.0, 3.0, 0.0)):  # stops 2.7 m short / crosses into the turn
        plan = plan_along(turn_path, u0, v0, a)
        got = rho(turn_scene(u0, red=True), plan[None])[0]
        t = np.arange(1, T + 1) * DT
        front = u0 + v0 * t + 0.5 * a * t * t + 0.5 * L_EGO
        want = np.clip((APPROACH - front).min(), -CFG.clip, CFG.clip)
        assert abs(got[TRAFFIC_LIGHT] - want) <= 1e-3, (u0, v0, a, got[TRAFFIC_LIGHT], want)
    assert rho(turn_scene(50.0, red=False), plan_along(turn_path, 50.0, 10.0)[None])[0, TRAFFIC_LIGHT] == CFG.clip


def test_progression_offset_and_alignment_through_a_turn():
    u0, v0, delta, eps = 70.0, 8.0, 0.5, -0.1  # 10 m before the stop line, 0.5 m left, heading off
    plan = plan_along(turn_path, u0, v0, offset=delta, heading_error=eps)
    got = rho(turn_scene(u0, red=False), plan[None])[0]
    # 40 m of route: through the 23.6 m turn onto the exit lane
    assert abs(got[PROGRESSION] - (40.0 - CFG.progression_factor * TURN_LIMITS[0] * 5.0)) <= 2e-3
    assert abs(got[ROUTE_CENTERLINE_DISTANCE] - (CFG.centerline_tolerance - delta)) <= CHORD ** 2 / (8 * (RC - delta)) + 1e-6
    half_chord_turn = np.arcsin(CHORD / (2 * RC))  # the route heading at a straight-to-arc joint
    assert abs(got[ROUTE_ALIGNMENT] - (CFG.alignment_tolerance - abs(eps))) <= half_chord_turn
    # the connector's 8 m/s limit applies while the ego is in the turn
    assert abs(got[SPEED_LIMIT] - (TURN_LIMITS[1] + CFG.speed_tolerance - v0)) <= 1e-9
