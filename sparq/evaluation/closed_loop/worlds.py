"""Worlds the closed loop drives in: reactive synthetic traffic, or non-reactive replay.

A world holds the map, the ego's route and its history at the start, and the other bodies;
``step(ego_state)`` advances it by one time step (the reactive synthetic world uses the ego's
state, a replay ignores it). ``lights(count)`` gives the light states from the current step on.

- :class:`~sparq.scenes.synthetic.live.SyntheticWorld` (``SyntheticSource.world``): IDM traffic
  that reacts to the ego and to itself;
- :class:`ReplayWorld`: bodies on fixed tracks, from a ScenarioNet log (:func:`replay_log`,
  agents on their logged tracks) or from a scene whose agents keep their velocity
  (:func:`replay_scene`, e.g. a hand-made "stopped car ahead").
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from sparq.scene.model import Scene, MapData
from sparq.scenes.scenarionet import ScenarioNetSource


class World(Protocol):
    dt: float
    body_ids: np.ndarray
    body_types: np.ndarray

    @property
    def map(self) -> MapData: ...
    @property
    def route(self) -> np.ndarray: ...
    @property
    def ego_history(self) -> np.ndarray: ...
    @property
    def num_steps(self) -> int: ...
    @property
    def provenance(self) -> dict: ...
    def history(self) -> tuple[np.ndarray, np.ndarray]: ...
    def step(self, ego_state: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...
    def lights(self, count: int) -> tuple[np.ndarray, np.ndarray]: ...


class ReplayWorld:
    """Bodies on fixed tracks ``[M, T + 1, 7]`` (step 0 = the start), whatever the ego does."""

    def __init__(self, map: MapData, route: np.ndarray, ego_history: np.ndarray, history: np.ndarray,
                 history_valid: np.ndarray, tracks: np.ndarray, tracks_valid: np.ndarray, types: np.ndarray,
                 ids: np.ndarray, light_lane: np.ndarray, light_state: np.ndarray, dt: float,
                 provenance: dict) -> None:
        M = len(ids)
        if tracks.shape[:1] != (M,) or tracks.shape[2:] != (7,) or tracks_valid.shape != tracks.shape[:2]:
            raise ValueError(f"ReplayWorld: tracks {tracks.shape} / valid {tracks_valid.shape} do not fit {M} bodies")
        if history.shape[0] != M or history_valid.shape != history.shape[:2]:
            raise ValueError(f"ReplayWorld: history {history.shape} does not fit {M} bodies")
        self._map, self._route, self._ego_history = map, np.asarray(route, np.int64), np.asarray(ego_history)
        self._history, self._history_valid = np.asarray(history, np.float64), np.asarray(history_valid, bool)
        self.tracks, self.tracks_valid = np.asarray(tracks, np.float64), np.asarray(tracks_valid, bool)
        self.body_types, self.body_ids = np.asarray(types, np.int8), np.asarray(ids, np.int64)
        self.light_lane, self.light_state = np.asarray(light_lane, np.int64), np.asarray(light_state, np.int8)
        self.dt = float(dt)
        self._provenance = dict(provenance)
        self.k = 0

    map = property(lambda self: self._map)
    route = property(lambda self: self._route)
    ego_history = property(lambda self: self._ego_history)
    provenance = property(lambda self: self._provenance)

    @property
    def num_steps(self) -> int:
        return self.tracks.shape[1] - 1

    def history(self) -> tuple[np.ndarray, np.ndarray]:
        return self._history.copy(), self._history_valid.copy()

    def step(self, ego_state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.k >= self.num_steps:
            raise IndexError(f"ReplayWorld: the tracks end after {self.num_steps} steps")
        self.k += 1
        return self.tracks[:, self.k].copy(), self.tracks_valid[:, self.k].copy()

    def lights(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        L, T = self.light_state.shape
        cols = np.minimum(np.arange(self.k, self.k + count), max(T - 1, 0))
        return self.light_lane, (self.light_state[:, cols] if T else np.zeros((L, count), np.int8))


def replay_scene(scene: Scene, num_steps: int) -> ReplayWorld:
    """The scene's agents moving on at their t0 velocity for ``num_steps`` steps (the lights
    hold their last known state)."""
    t = np.arange(num_steps + 1) * float(scene.dt)
    last = scene.agents[:, -1]
    tracks = np.repeat(last[:, None], num_steps + 1, axis=1)
    tracks[..., 0] += last[:, None, 3] * t
    tracks[..., 1] += last[:, None, 4] * t
    valid = np.repeat(scene.agents_valid[:, -1:], num_steps + 1, axis=1)
    return ReplayWorld(scene.map, scene.route, scene.ego, scene.agents, scene.agents_valid, tracks, valid,
                       scene.agents_type, scene.agents_id, scene.light_lane, scene.light_state, scene.dt,
                       {"source": scene.source, "log_id": scene.log_id, "seed": int(scene.seed)})


def replay_log(source: ScenarioNetSource, index: int, num_steps: int) -> ReplayWorld:
    """Scene ``index`` of ``source`` and every other logged track from its t0 on, for at most
    ``num_steps`` steps (fewer where the log ends). Bodies are the log's tracks that are valid
    at some step of the history or of the replay; invalid steps stay invalid."""
    e = source.entry(index)
    log = source.log(e.file)
    tr = log.tracks
    H = source.cfg.history
    steps = int(min(num_steps, log.num_steps - 1 - e.t0))
    if steps < 1:
        raise ValueError(f"replay_log: scene {index} starts at the last step of its log")
    hist = slice(e.t0 - H + 1, e.t0 + 1)
    fut = slice(e.t0, e.t0 + steps + 1)
    seen = tr.valid[:, hist].any(axis=1) | tr.valid[:, fut].any(axis=1)
    seen[tr.ego] = False
    rows = np.flatnonzero(seen)
    hv, fv = tr.valid[rows][:, hist], tr.valid[rows][:, fut]
    history = tr.states[rows][:, hist] * hv[..., None]
    tracks = tr.states[rows][:, fut] * fv[..., None]
    lanes, states = source.light_series(index, steps + 1)
    return ReplayWorld(log.map.map, e.route, tr.states[tr.ego, hist], history, hv, tracks, fv, tr.types[rows],
                       tr.ids[rows], lanes, states, source.cfg.dt,
                       {"source": f"scenarionet/{log.dataset}", "log_id": log.scenario_id, "seed": int(index)})
