"""The synthetic world in closed loop: the traffic of one scene driven on from its t0 while the
ego is driven from outside (a planner under test), the IDM bodies reacting to it.

:meth:`SyntheticSource.world(seed, num_steps) <sparq.scenes.synthetic.SyntheticSource.world>`
builds a :class:`SyntheticWorld` whose first state is the scene of ``seed``; the closed-loop
simulation (:mod:`sparq.evaluation.closed_loop`) steps it with the ego's state.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from sparq.scene.model import MapData, Scene

if TYPE_CHECKING:  # only handed in
    from sparq.scenes.synthetic.maps import World
    from sparq.scenes.synthetic.traffic import LiveTraffic, SimResult


def frame_states(states: np.ndarray, rot: np.ndarray, shift: np.ndarray, yaw: float) -> np.ndarray:
    """States ``[..., 7]`` under ``p -> rot p + shift`` (headings turned by ``yaw``)."""
    st = np.array(states, dtype=np.float64, copy=True)
    st[..., 0:2] = states[..., 0:2] @ rot.T + shift
    st[..., 3:5] = states[..., 3:5] @ rot.T
    st[..., 2] = np.mod(states[..., 2] + yaw + np.pi, 2 * np.pi) - np.pi
    return st


class SyntheticWorld:
    """One synthetic scene's traffic from t0 on, in the scene's (world) frame.

    The bodies are every simulated body but the ego, except those the scene's t0 overlap test
    dropped (placement artefacts): ``body_ids`` are the scene's ``agents_id`` of each body.
    Non-reactive bodies (pedestrians, parked cars) keep their constant speeds.
    """

    def __init__(self, scene: Scene, traffic: LiveTraffic, result: SimResult, rot: np.ndarray,
                 shift: np.ndarray, yaw: float, world: World, visible_lateral: float) -> None:
        self.scene0 = scene
        self.traffic = traffic
        self.rot, self.shift, self.yaw = rot, shift, yaw
        self._signals, self._lane_signal = world.signals, np.asarray(world.lane_signal)
        self.visible_lateral = float(visible_lateral)
        self.dt = float(scene.dt)
        n = result.states.shape[0]
        t0 = result.states[:, -1]
        near = np.hypot(t0[:, 0] - t0[0, 0], t0[:, 1] - t0[0, 1]) <= traffic.cfg.agent_radius
        kept = np.zeros(n, bool)
        kept[scene.agents_id] = True
        bodies = np.flatnonzero(kept | ~near)
        self.body_rows = bodies[bodies != 0]
        self.body_ids = self.body_rows.astype(np.int64)
        self.body_types = result.kind[self.body_rows].astype(np.int8)
        self._history = frame_states(result.states[self.body_rows], rot, shift, yaw)

    @property
    def map(self) -> MapData:
        return self.scene0.map

    @property
    def route(self) -> np.ndarray:
        return self.scene0.route

    @property
    def ego_history(self) -> np.ndarray:
        return self.scene0.ego

    @property
    def num_steps(self) -> int:
        return len(self.traffic.times) - 1

    def history(self) -> tuple[np.ndarray, np.ndarray]:
        """Every body's history ``[M, H, 7]`` up to t0 and its validity ``[M, H]``."""
        return self._history.copy(), np.ones(self._history.shape[:2], bool)

    def step(self, ego_state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance by one step, the ego being at ``ego_state [7]`` (world frame) now; returns the
        bodies' states ``[M, 7]`` and validity ``[M]`` one step later."""
        xy = (np.asarray(ego_state[:2], np.float64) - self.shift) @ self.rot
        self.traffic.set_ego(xy, float(np.hypot(ego_state[3], ego_state[4])), self.visible_lateral)
        self.traffic.step()
        st = frame_states(self.traffic.states(self.body_rows), self.rot, self.shift, self.yaw)
        return st, np.ones(len(st), bool)

    def drive(self, ego: np.ndarray) -> np.ndarray:
        """:meth:`step` for each ego state of ``ego [T, 7]`` in turn: the bodies' states
        ``[M, T, 7]`` at the T steps after now (the poses computed once for all steps)."""
        ego = np.asarray(ego, np.float64)
        T, rows = len(ego), self.body_rows
        s, v = np.empty((len(rows), T)), np.empty((len(rows), T))
        for j in range(T):
            xy = (ego[j, :2] - self.shift) @ self.rot
            self.traffic.set_ego(xy, float(np.hypot(ego[j, 3], ego[j, 4])), self.visible_lateral)
            self.traffic.step()
            s[:, j], v[:, j] = self.traffic.arc_lengths()[rows], self.traffic.speeds()[rows]
        return frame_states(self.traffic.states_at(s, v, rows), self.rot, self.shift, self.yaw)

    def lights(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """Light lanes and their states over ``count`` steps from now (``[L, count]``)."""
        lanes = self.scene0.light_lane
        if len(lanes) == 0:
            return lanes, np.zeros((0, count), np.int8)
        times = self.traffic.time + np.arange(count) * self.dt
        return lanes, self._signals.states(times)[self._lane_signal[lanes]].astype(np.int8)

    @property
    def provenance(self) -> dict:
        s = self.scene0
        return {"source": s.source, "log_id": s.log_id, "seed": int(s.seed)}


class SyntheticRollout:
    """What the agents of a synthetic scene really do after t0 (:class:`sparq.scenes.Rollout`):
    its world driven on, the IDM bodies reacting to each other, to the lights and to the ego."""

    def __init__(self, world: SyntheticWorld) -> None:
        self.world, self.scene = world, world.scene0

    def drive(self, ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ego = np.asarray(ego, dtype=np.float64)
        A, T = self.scene.num_agents, len(ego)
        pos = {int(b): i for i, b in enumerate(self.world.body_ids)}
        rows = np.array([pos.get(int(a), -1) for a in self.scene.agents_id], np.int64)
        out = np.zeros((A, T, 7))
        out[rows >= 0] = self.world.drive(ego)[rows[rows >= 0]]
        return out, np.repeat((rows >= 0)[:, None], T, axis=1)
