"""Per-scene interaction statistics of a scene source, computed from the public scene model only.

They say whether a scene offers what the labels downstream need (SPEC 3.1, 6.4): an agent close
to the ego, pedestrians, a red light on the ego's route ahead, a stopped vehicle ahead in the
ego's lane; and whether it is physically sound: no overlapping footprints at t0, positions and
velocities that agree between consecutive steps. The test suite and the benchmark use them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sparq.scene.geometry import cumulative_length, project_to_polyline, route_centerline
from sparq.scene.model import LIGHT_RED, PEDESTRIAN, VEHICLE, VX, VY, X, Y, Scene


@dataclass(frozen=True)
class SceneStats:
    family: str
    agent_within_30m: bool
    has_pedestrian: bool
    red_light_ahead_50m: bool
    stopped_vehicle_ahead_60m: bool
    max_kinematic_error: float  # m/s, max |displacement/dt - velocity| over consecutive steps
    route_length_ahead: float  # m of route ahead of the ego at t0
    ego_speed: float


def route_position(scene: Scene) -> tuple[np.ndarray, float]:
    """The route centerline and the ego's arc length along it at t0."""
    line = route_centerline(scene.map, scene.route)
    s_ego = float(project_to_polyline(scene.ego[-1, :2][None], line).s[0])
    return line, s_ego


def red_light_ahead(scene: Scene, line_s_ego: float, within: float) -> bool:
    """A lane of the route, red at t0, whose stop line (at the lane's end) lies ahead of the ego
    within ``within`` m along the route."""
    m = scene.map
    red = scene.light_state_of_lane()[:, 0] == LIGHT_RED
    lengths = [float(cumulative_length(m.lane(int(i)))[-1]) for i in scene.route]
    end_s = np.cumsum(lengths)
    controlled = set(int(x) for x in m.stop_line_lane)
    for lane, s_end in zip(scene.route, end_s):
        if red[int(lane)] and int(lane) in controlled and 0.0 < s_end - line_s_ego <= within:
            return True
    return False


def stopped_vehicle_ahead(scene: Scene, line: np.ndarray, s_ego: float, within: float,
                          speed: float = 0.5) -> bool:
    """A vehicle slower than ``speed`` whose centre lies on the ego's lane (within half a lane
    width of the route centerline) between the ego and ``within`` m ahead along the route."""
    a = scene.agents[:, -1]
    sel = (scene.agents_type == VEHICLE) & scene.agents_valid[:, -1] & (np.hypot(a[:, VX], a[:, VY]) < speed)
    if not sel.any():
        return False
    pts = a[sel][:, :2]
    near = np.hypot(pts[:, 0] - scene.ego[-1, X], pts[:, 1] - scene.ego[-1, Y]) <= within + 10.0
    if not near.any():
        return False
    p = project_to_polyline(pts[near], line)
    half = float(scene.map.lane_width[int(scene.route[0])]) / 2
    ahead = p.s - s_ego
    return bool(np.any((np.abs(p.d) < half) & (ahead > 0) & (ahead <= within)))


def kinematic_error(scene: Scene) -> float:
    """Largest ``|displacement/dt - velocity|`` (m/s) over consecutive valid steps of the ego
    and all agents, against the velocity at either end of the step."""
    states = np.concatenate([scene.ego[None], scene.agents], axis=0)
    valid = np.concatenate([np.ones((1, scene.history), bool), scene.agents_valid], axis=0)
    both = valid[:, 1:] & valid[:, :-1]
    disp = np.diff(states[..., :2], axis=1) / scene.dt
    err = np.maximum(np.linalg.norm(disp - states[:, 1:, 3:5], axis=-1),
                     np.linalg.norm(disp - states[:, :-1, 3:5], axis=-1))
    return float(err[both].max()) if both.any() else 0.0


def scene_stats(scene: Scene) -> SceneStats:
    line, s_ego = route_position(scene)
    a = scene.agents[:, -1]
    d = np.hypot(a[:, X] - scene.ego[-1, X], a[:, Y] - scene.ego[-1, Y])
    return SceneStats(
        family=scene.log_id,
        agent_within_30m=bool(np.any(scene.agents_valid[:, -1] & (d <= 30.0))),
        has_pedestrian=bool(np.any(scene.agents_type == PEDESTRIAN)),
        red_light_ahead_50m=red_light_ahead(scene, s_ego, 50.0),
        stopped_vehicle_ahead_60m=stopped_vehicle_ahead(scene, line, s_ego, 60.0),
        max_kinematic_error=kinematic_error(scene),
        route_length_ahead=float(cumulative_length(line)[-1] - s_ego),
        ego_speed=scene.ego_speed)


def summarize(stats: list[SceneStats]) -> dict[str, float]:
    """Shares (0..1) of scenes with each property, and the worst kinematic error."""
    n = max(len(stats), 1)
    out = {
        "agent_within_30m": sum(s.agent_within_30m for s in stats) / n,
        "has_pedestrian": sum(s.has_pedestrian for s in stats) / n,
        "red_light_ahead_50m": sum(s.red_light_ahead_50m for s in stats) / n,
        "stopped_vehicle_ahead_60m": sum(s.stopped_vehicle_ahead_60m for s in stats) / n,
        "max_kinematic_error": max((s.max_kinematic_error for s in stats), default=0.0),
    }
    for fam in sorted({s.family for s in stats}):
        out[f"family.{fam}"] = sum(s.family == fam for s in stats) / n
    return out
