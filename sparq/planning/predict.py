"""Futures of the other agents over the plan horizon (SPEC section 4).

- Vehicles: *lane-keep*. The agent's state at t0 is matched to a lane (candidate lanes whose
  projection of the agent lies within the lane, ``|lateral offset| < lane_max_offset`` and
  ``|heading difference| < lane_max_heading_error``; the one minimising
  ``|offset| + lane_heading_weight * |heading difference|`` wins). The agent then advances along
  that lane's centerline and its straightest successors (smallest heading change at each joint,
  up to ``successor_lookahead`` m past the lane end, straight beyond) at its current speed, its
  lateral offset decays as ``d0 * exp(-t / offset_time_constant)``, and its heading is the
  centerline tangent at its arc length. A vehicle with no lane match, or slower than
  ``lane_keep_min_speed`` (a parked car must not slide onto the centerline), moves at constant
  velocity.
- Pedestrians and cyclists: constant velocity, heading held.
- Static objects: stay in place.

Agents not valid at t0 are predicted from their last valid history state, first carried to t0
at constant velocity. Arc length is advanced at the agent's speed along the centerline (the
small ``1 - curvature * offset`` correction of an offset path is ignored).

Everything is vectorised over agents and time; the only Python loop is over the distinct lanes
matched in a scene, to fetch their memoised successor chains (:mod:`sparq.planning.lanegraph`).
:func:`predict_agent_state` predicts one extra agent (the failure injector's) through the same
vectorised code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from omegaconf import DictConfig

from sparq.config import NonNegative, Positive, PositiveInt, read_config, setting
from sparq.planning.lanegraph import ChainBatch, LaneGraph, lane_graph
from sparq.scene.geometry import LaneIndex
from sparq.scene.model import (
    HEADING, NO_LANE, STATE_DIM, STATIC, VEHICLE, VX, VY, X, Y, Scene, last_valid_step,
)

# Prediction columns.
PRED_X, PRED_Y, PRED_HEADING = range(3)


@dataclass(frozen=True)
class PredictorConfig:
    """Settings of the predictors; defaults in ``conf/planner/predictor.yaml``."""

    horizon_steps: PositiveInt
    dt: Positive[float]  # s
    lane_max_offset: Positive[float]  # m
    lane_max_heading_error: float = setting(gt=0.0, le=np.pi)  # rad
    lane_heading_weight: NonNegative[float]  # m/rad
    offset_time_constant: Positive[float]  # s
    lane_keep_min_speed: NonNegative[float]  # m/s
    successor_lookahead: NonNegative[float]  # m
    successor_max_lanes: PositiveInt

    @classmethod
    def from_conf(cls, conf: DictConfig | dict) -> PredictorConfig:
        """Build from the YAML (``load_conf("planner/predictor")``); see :func:`read_config`."""
        return read_config(cls, conf, "planner.predictor")

    @property
    def times(self) -> np.ndarray:
        """``[T]`` prediction times after t0 (s): dt, 2 dt, ..., T dt."""
        return np.arange(1, int(self.horizon_steps) + 1) * self.dt


def predict_states(states: np.ndarray, types: np.ndarray, graph: LaneGraph,
                   cfg: PredictorConfig, each_alone: bool = False) -> np.ndarray:
    """Futures ``[A, T, 3]`` (x, y, heading) of agents with t0 ``states [A, 7]`` and ``types [A]``.

    The lane chains of all agents are laid end to end for one interpolation, which moves the
    last bits of the arc lengths of every chain but the first; ``each_alone`` interpolates each
    chain on its own instead, so that every agent gets exactly what predicting it alone gives."""
    states = np.asarray(states, dtype=np.float64).reshape(-1, STATE_DIM)
    types = np.asarray(types).reshape(-1)
    A = len(states)
    t = cfg.times  # [T]
    T = len(t)
    out = np.empty((A, T, 3))
    if A == 0:
        return out
    pos = states[:, [X, Y]]
    vel = states[:, [VX, VY]]
    heading = states[:, HEADING]
    speed = np.hypot(vel[:, 0], vel[:, 1])
    # Constant velocity for everybody first; static and lane-keeping agents are overwritten.
    out[..., :2] = pos[:, None, :] + t[None, :, None] * vel[:, None, :]
    out[..., 2] = heading[:, None]
    static = types == STATIC
    out[static, :, :2] = pos[static, None, :]
    vehicle = np.flatnonzero((types == VEHICLE) & (speed >= cfg.lane_keep_min_speed))
    if len(vehicle) == 0 or graph.map.num_lanes == 0:
        return out
    lane, s0, d0 = graph.match(pos[vehicle], heading[vehicle], cfg.lane_max_offset, cfg.lane_max_heading_error,
                               cfg.lane_heading_weight)  # LaneIndex.lookup, compiled
    on_lane = lane != NO_LANE
    if not on_lane.any():
        return out
    idx = vehicle[on_lane]
    lanes, chain_of = np.unique(lane[on_lane], return_inverse=True)
    chains = [graph.chain(int(ln), cfg.successor_lookahead, int(cfg.successor_max_lanes)) for ln in lanes]
    s = s0[on_lane][:, None] + speed[idx][:, None] * t[None, :]  # [M, T]
    d = d0[on_lane][:, None] * np.exp(-t / cfg.offset_time_constant)[None, :]
    if each_alone and len(chains) > 1:
        centre, tangent = np.empty(s.shape + (2,)), np.empty(s.shape)
        for j, chain in enumerate(chains):
            rows = chain_of == j
            centre[rows], tangent[rows] = ChainBatch([chain]).interpolate(np.zeros((1, 1), np.int64), s[rows])
    else:
        centre, tangent = ChainBatch(chains).interpolate(chain_of[:, None], s)
    normal = np.stack([-np.sin(tangent), np.cos(tangent)], axis=-1)
    out[idx, :, :2] = centre + d[..., None] * normal
    out[idx, :, 2] = tangent
    return out


def scene_states_at_t0(scene: Scene) -> np.ndarray:
    """``[A, 7]`` agent states at t0; an agent invalid at t0 is carried from its last valid
    history step to t0 at constant velocity (agents never valid keep their t0 row)."""
    ag = scene.agents
    A, H = ag.shape[:2]
    if A == 0:
        return np.zeros((0, STATE_DIM))
    last = last_valid_step(scene.agents_valid)  # H - 1 for agents never valid
    st = ag[np.arange(A), last].copy()
    gap = (H - 1 - last) * scene.dt
    st[:, X] += gap * st[:, VX]
    st[:, Y] += gap * st[:, VY]
    return st


def predict_agents(scene: Scene, cfg: PredictorConfig,
                   lane_index: LaneIndex | LaneGraph | None = None) -> np.ndarray:
    """Predicted futures ``[A, T, 3]`` (x, y, heading) of every agent of ``scene`` at the
    ``T`` plan steps after t0. ``lane_index`` (a ``LaneIndex`` or ``LaneGraph`` of
    ``scene.map``) is reused when given; otherwise the map's memoised graph is used."""
    return predict_states(scene_states_at_t0(scene), scene.agents_type, lane_graph(scene.map, lane_index), cfg)


def predict_agent_state(scene: Scene, state: np.ndarray, agent_type: int, cfg: PredictorConfig,
                        lane_index: LaneIndex | LaneGraph | None = None) -> np.ndarray:
    """Future ``[T, 3]`` of ONE agent with t0 ``state [7]`` that is not part of ``scene``
    (e.g. an injected perception failure), on ``scene``'s map."""
    st = np.asarray(state, dtype=np.float64).reshape(1, STATE_DIM)
    return predict_states(st, np.array([agent_type]), lane_graph(scene.map, lane_index), cfg)[0]


__all__ = [
    "PredictorConfig", "predict_agents", "predict_agent_state", "predict_states",
    "scene_states_at_t0", "PRED_X", "PRED_Y", "PRED_HEADING",
]
