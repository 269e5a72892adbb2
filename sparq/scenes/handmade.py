"""Small hand-built scenes: a straight multi-lane road with optional signals and agents.

For tests, examples and notebooks that need an exactly known situation ("stopped car 30 m ahead
in the ego's lane", "red light 25 m ahead") rather than a sampled one.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sparq.scene.model import (
    LANE_BOUNDARY, LIGHT_RED, NO_LANE, ROAD_EDGE, STATE_DIM, VEHICLE, MapData, Scene,
)


def straight_road(num_lanes: int = 2, *, x_start: float = -100.0, x_end: float = 300.0,
                  lane_width: float = 3.5, speed_limit: float = 15.0,
                  breaks: Sequence[float] = (), spacing: float = 1.0) -> MapData:
    """A straight road along +x with ``num_lanes`` lanes in one direction.

    Lane chain ``k`` (0 = rightmost, centred at ``y = k * lane_width``) is cut into pieces at
    the x positions in ``breaks`` (where stop lines go). Lane index = ``piece * num_lanes + k``.
    """
    if num_lanes < 1:
        raise ValueError(f"num_lanes must be >= 1, got {num_lanes}")
    xs = [x_start, *sorted(breaks), x_end]
    lanes, succ, left, right = [], [], [], []
    npieces = len(xs) - 1
    for p in range(npieces):
        n = max(int(np.ceil((xs[p + 1] - xs[p]) / spacing)), 1) + 1
        x = np.linspace(xs[p], xs[p + 1], n)
        for k in range(num_lanes):
            lanes.append(np.stack([x, np.full_like(x, k * lane_width)], axis=1))
            idx = p * num_lanes + k
            succ.append([idx + num_lanes] if p + 1 < npieces else [])
            left.append(idx + 1 if k + 1 < num_lanes else NO_LANE)
            right.append(idx - 1 if k > 0 else NO_LANE)
    L = len(lanes)
    x = np.array([x_start, x_end])
    lines = [np.stack([x, np.full(2, -lane_width / 2)], 1),
             np.stack([x, np.full(2, (num_lanes - 0.5) * lane_width)], 1)]
    types = [ROAD_EDGE, ROAD_EDGE]
    for k in range(1, num_lanes):
        lines.append(np.stack([x, np.full(2, (k - 0.5) * lane_width)], 1))
        types.append(LANE_BOUNDARY)
    stop_lines, stop_lane = [], []
    for p, xb in enumerate(sorted(breaks)):
        for k in range(num_lanes):
            y = k * lane_width
            stop_lines.append([[xb, y - lane_width / 2], [xb, y + lane_width / 2]])
            stop_lane.append(p * num_lanes + k)
    return MapData.from_lists(
        lanes=lanes, successors=succ, lane_left=np.array(left), lane_right=np.array(right),
        lane_width=np.full(L, lane_width), lane_speed_limit=np.full(L, speed_limit),
        lines=lines, line_type=np.array(types, np.int8),
        stop_lines=np.array(stop_lines).reshape(-1, 2, 2), stop_line_lane=stop_lane)


def curved_road(radius: float = 100.0, num_lanes: int = 2, lane_width: float = 3.5,
                sweep: float = np.pi / 2, lead_in: float = 60.0, speed_limit: float = 15.0) -> MapData:
    """A left curve: a straight lead-in along +x ending at x = 0, then concentric arcs around
    (0, radius); lane k (0 = rightmost, outermost) is a separate lead-in lane + arc lane."""
    lanes, succ, left, right = [], [], [], []
    for k in range(num_lanes):
        off = k * lane_width
        n = int(lead_in) + 1
        lanes.append(np.stack([np.linspace(-lead_in, 0.0, n), np.full(n, off)], axis=1))
        r = radius - off
        m = int(np.ceil(sweep * r / 0.5)) + 1
        a = -np.pi / 2 + np.linspace(0.0, sweep, m)
        lanes.append(np.stack([r * np.cos(a), radius + r * np.sin(a)], axis=1))
    L = len(lanes)
    for i in range(L):
        k, is_arc = divmod(i, 2)
        succ.append([] if is_arc else [i + 1])
        left.append(i + 2 if k + 1 < num_lanes else -1)
        right.append(i - 2 if k > 0 else -1)
    return MapData.from_lists(lanes=lanes, successors=succ, lane_left=np.array(left),
                              lane_right=np.array(right), lane_width=np.full(L, lane_width),
                              lane_speed_limit=np.full(L, speed_limit))


def constant_velocity_history(x: float, y: float, heading: float, speed: float,
                              length: float = 4.6, width: float = 1.9, history: int = 11,
                              dt: float = 0.1) -> np.ndarray:
    """``[H, 7]`` history of a body that moved at constant velocity and ends at (x, y) at t0."""
    t = (np.arange(history) - (history - 1)) * dt
    vx, vy = speed * np.cos(heading), speed * np.sin(heading)
    h = np.zeros((history, STATE_DIM))
    h[:, 0], h[:, 1], h[:, 2] = x + vx * t, y + vy * t, heading
    h[:, 3], h[:, 4], h[:, 5], h[:, 6] = vx, vy, length, width
    return h


def make_scene(m: MapData, ego: tuple[float, float, float, float], *,
               agents: Sequence[tuple[tuple[float, ...], int]] = (),
               route: Sequence[int] | None = None, red_lanes: Sequence[int] = (),
               light_states: dict[int, int] | None = None, horizon: int = 50,
               history: int = 11, dt: float = 0.1, ego_size: tuple[float, float] = (4.6, 1.9)) -> Scene:
    """A scene on map ``m``.

    ``ego`` = (x, y, heading, speed); each agent = ((x, y, heading, speed[, length, width]), type),
    moving at constant velocity over the history. ``route`` defaults to the successor chain of
    the lane under the ego. ``red_lanes`` get a red light held over the horizon; ``light_states``
    maps other lanes to a constant state.
    """
    ego_hist = constant_velocity_history(*ego, *ego_size, history=history, dt=dt)
    A = len(agents)
    ag = np.zeros((A, history, STATE_DIM))
    types = np.zeros(A, np.int8)
    for i, (state, typ) in enumerate(agents):
        ag[i] = constant_velocity_history(*state, history=history, dt=dt)
        types[i] = typ
    if route is None:
        route = route_from(m, ego[0], ego[1])
    lights = dict(light_states or {})
    lights.update({lane: LIGHT_RED for lane in red_lanes})
    lanes = np.array(sorted(lights), np.int64)
    states = np.array([[lights[k]] * (horizon + 1) for k in lanes], np.int8).reshape(len(lanes), horizon + 1)
    return Scene(ego=ego_hist, route=np.asarray(route, np.int64), agents=ag,
                 agents_valid=np.ones((A, history), bool), agents_type=types,
                 agents_id=np.arange(A, dtype=np.int64), map=m, light_lane=lanes, light_state=states,
                 dt=dt, source="handmade")


def route_from(m: MapData, x: float, y: float) -> list[int]:
    """The lane nearest to (x, y) followed by its first successors until the map ends."""
    d = np.linalg.norm(m.lane_xy - np.array([x, y]), axis=1)
    lane = int(m.lane_index[int(np.argmin(d))])
    route = [lane]
    while len(m.successors(route[-1])) and len(route) < m.num_lanes:
        route.append(int(m.successors(route[-1])[0]))
    return route


__all__ = ["straight_road", "curved_road", "make_scene", "constant_velocity_history", "route_from", "VEHICLE"]
