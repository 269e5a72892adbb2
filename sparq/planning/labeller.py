"""The one labelling API of SPARQ: rule robustness, reward and class of every plan of a scene.

The dataset generator and the runtime both call it:

- :func:`label_plans` ``(scene, plans) -> PlanLabels``: predicts the scene's agents
  (:mod:`sparq.planning.predict`), evaluates the seven rules (:mod:`sparq.planning.rules`) and
  the reward and classes (:mod:`sparq.planning.reward`).
- :func:`choose_candidate`: the plan the ego would execute, the highest reward among the valid
  plans (ties: lowest index).
- :class:`Labeller`: the same for one (scene, plans) with everything that does not depend on the
  agents computed once -- the map rules, the ego footprints -- and the collision robustness kept
  per agent, so that the failure injector's edits are cheap: :meth:`Labeller.without_agent`
  drops one column, :meth:`Labeller.with_agent` predicts and evaluates only the new agent
  (:meth:`Labeller.with_column` adds a collision column computed elsewhere); the batched
  :meth:`Labeller.without_agents` / :meth:`Labeller.with_agents` do K such edits at once, with the
  map rules' reward terms shared by all of them.
  :meth:`Labeller.stored` gives labels as a dataset stores them: robustness rounded to float32
  and reward, class (and so the candidate) computed from the rounded values, so that stored
  robustness reproduces the stored reward and class exactly. Which scene a failure makes the
  perceived and which the monitored one is :meth:`sparq.failures.Failure.labels`.

Padded plans (``mask == False``) are not evaluated; they get robustness ``-clip`` on every rule
(and ``-clip`` in every collision column), the reward of that vector (just above -1) and class
Critical, so that they can never look safe or be chosen.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
from omegaconf import DictConfig

from sparq.config import load_conf
from sparq.planning.plans import Plans
from sparq.planning.lanegraph import lane_graph
from sparq.planning.predict import PredictorConfig, predict_agent_state, predict_agents, predict_states
from sparq.planning.reward import CRITICAL, RewardConfig, classify, reward_from_terms, tanh_terms
from sparq.planning.rules import (
    COLLISION, NUM_RULES, EgoFootprints, MapRules, RuleConfig, agent_sizes, collision_after_overlap,
    collision_per_agent, overlaps_waived,
)
from sparq.scene.model import LENGTH, STATE_DIM, WIDTH, Scene, validate_agent


@dataclass(frozen=True)
class LabellerConfig:
    """Rules, reward and predictor settings (``conf/planner/rules.yaml`` and ``predictor.yaml``)."""

    rules: RuleConfig
    reward: RewardConfig
    predictor: PredictorConfig

    @classmethod
    def from_conf(cls, rules: DictConfig | dict | None = None,
                  predictor: DictConfig | dict | None = None) -> LabellerConfig:
        """From the two YAML configs; a missing one is loaded from the shipped defaults."""
        rules = load_conf("planner/rules") if rules is None else rules
        predictor = load_conf("planner/predictor") if predictor is None else predictor
        return cls(rules=RuleConfig.from_conf(rules), reward=RewardConfig.from_conf(rules),
                   predictor=PredictorConfig.from_conf(predictor))


_DEFAULT: LabellerConfig | None = None


def default_config() -> LabellerConfig:
    """The shipped defaults (loaded once)."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = LabellerConfig.from_conf()
    return _DEFAULT


@dataclass(frozen=True, eq=False)
class PlanLabels:
    """Labels of ``N`` plans (padded rows included, see the module doc)."""

    robustness: np.ndarray  # [N, 7] RULE_NAMES order, clipped
    reward: np.ndarray  # [N]
    cls: np.ndarray  # [N] int8: 0 Safe, 1 Risky, 2 Critical
    collision_per_agent: np.ndarray  # [N, A] collision robustness against each agent
    mask: np.ndarray  # [N] bool, the valid plans

    @property
    def candidate(self) -> int:
        """Index of the highest-reward valid plan (ties: lowest index)."""
        if not self.mask.any():
            raise ValueError("no valid plan to choose from")
        return int(np.argmax(np.where(self.mask, self.reward, -np.inf)))


def _as_plans(plans: Plans | np.ndarray) -> Plans:
    if isinstance(plans, Plans):
        return plans
    traj = np.asarray(plans, dtype=np.float64)
    return Plans(traj=traj, mask=np.ones(traj.shape[0], bool))


def _rows(a: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``a[rows]``; a view when ``rows`` are ``0..k-1`` (the tree pads its plans at the end)."""
    if len(rows) and rows[-1] == len(rows) - 1:
        return a[:len(rows)]
    return a[rows]


@dataclass(frozen=True, eq=False)
class LabelBatch:
    """Labels of the same ``N`` plans under ``K`` edits of one scene (e.g. the failures of a
    scene group), stacked; what :class:`PlanLabels` holds but the per-agent columns."""

    robustness: np.ndarray  # [K, N, 7]
    reward: np.ndarray  # [K, N]
    cls: np.ndarray  # [K, N] int8
    mask: np.ndarray  # [N] bool, the valid plans

    def __len__(self) -> int:
        return self.reward.shape[0]

    def row(self, k: int) -> PlanLabels:
        """The labels of edit ``k`` (without per-agent columns)."""
        return PlanLabels(robustness=self.robustness[k], reward=self.reward[k], cls=self.cls[k],
                          collision_per_agent=np.zeros((self.reward.shape[1], 0)), mask=self.mask)


def _rewarded(rob: np.ndarray, mask: np.ndarray, cfg: RewardConfig, stored: bool,
              shared_terms: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(robustness, reward, class) of robustness ``rob [..., N, 7]`` (padded plans Critical); with
    ``stored``, from the float32-rounded robustness, in float32 (what a dataset stores).

    ``shared_terms [N, 7]``: the reward terms (:func:`tanh_terms`, of the robustness as rounded)
    of every rule but the collision rule, where those rules are the same in every edit of
    ``rob`` (a scene's failures change only the collisions); only the collision term is then
    computed per edit. The values are the same bit for bit."""
    if stored:
        rob = rob.astype(np.float32)
    rho = rob.astype(np.float64) if stored else rob
    if shared_terms is None:
        terms = tanh_terms(rho, cfg)
    else:
        terms = np.empty(rho.shape)
        terms[:] = shared_terms
        terms[..., COLLISION] = np.tanh(rho[..., COLLISION] * cfg.scale_array[COLLISION])
    r = reward_from_terms(rho, terms, cfg)
    if stored:
        r = r.astype(np.float32)
    cls = classify(r, cfg)
    cls[..., ~mask] = CRITICAL
    return rob, r, cls


def _finish(rob: np.ndarray, col: np.ndarray, mask: np.ndarray, cfg: RewardConfig, stored: bool) -> PlanLabels:
    """:class:`PlanLabels` of robustness ``rob [N, 7]`` and collision columns ``col`` (see :func:`_rewarded`)."""
    rob, r, cls = _rewarded(rob, mask, cfg, stored)
    return PlanLabels(robustness=rob, reward=r, cls=cls, collision_per_agent=col, mask=mask)


class Labeller:
    """Labels of one set of plans on one scene, with the agent-independent parts cached.

    ``futures`` (``[A, T, 3]``) may be given to skip the prediction of the scene's agents;
    ``waived`` (``[A]``) marks agents known to be in a rear-end overlap with the ego at t0 (the
    first contact was seen), beyond those the history shows (:func:`~sparq.planning.rules.overlaps_waived`).
    """

    def __init__(self, scene: Scene, plans: Plans | np.ndarray, cfg: LabellerConfig | None = None,
                 *, futures: np.ndarray | None = None, waived: np.ndarray | None = None) -> None:
        self.cfg = default_config() if cfg is None else cfg
        self.scene = scene
        self.plans = _as_plans(plans)
        self.valid = np.flatnonzero(self.plans.mask)
        T = self.plans.traj.shape[1] - 1
        if abs(float(scene.dt) - float(self.cfg.predictor.dt)) > 1e-9:
            raise ValueError(f"scene.dt = {scene.dt} s but predictor.dt = {self.cfg.predictor.dt} s")
        if scene.light_state.shape[1] < T + 1:
            raise ValueError(f"scene.light_state: {scene.light_state.shape[1]} steps, the plans need {T + 1} "
                             "(t0 and every plan step)")
        traj = _rows(self.plans.traj, self.valid)
        self.ego = EgoFootprints.from_traj(traj, scene.ego[-1, LENGTH], scene.ego[-1, WIDTH])
        self.map_rules = MapRules.compute(scene, traj, self.cfg.rules)
        if int(self.cfg.predictor.horizon_steps) != T:
            raise ValueError(f"predictor.horizon_steps = {self.cfg.predictor.horizon_steps} but the "
                             f"plans have {T} steps after t0")
        self.futures = predict_agents(scene, self.cfg.predictor) if futures is None else np.asarray(futures)
        self._traj = traj
        # agents overlapping the ego at t0 in an overlap that began as a rear-end (waived while it lasts):
        # judged from the history, or known from the first contact (``waived [A]``, e.g. by a simulator
        # that saw it: a follower that drove on into the ego may have its centre ahead of the ego's by now)
        self.waived = overlaps_waived(scene.ego, scene.agents, scene.agents_valid, self.cfg.rules)
        if waived is not None:
            waived = np.asarray(waived, bool).reshape(-1)
            if waived.shape != self.waived.shape:
                raise ValueError(f"waived: expected {len(self.waived)} flags (the scene's agents), got {waived.shape}")
            self.waived = self.waived | (waived & bool(self.cfg.rules.ignore_rear_end))
        self.columns = self._columns(self.futures)  # [Nv, A]
        self._scene_labels: PlanLabels | None = None
        self._stored_scene_labels: PlanLabels | None = None
        self._map_terms_cache: dict[bool, tuple[np.ndarray, np.ndarray]] = {}

    def with_futures(self, futures: np.ndarray) -> Labeller:
        """A labeller of the same scene and plans whose agents follow ``futures [A, T, 3]``
        instead (their actual futures, ``labels.futures: actual``): the map rules and ego
        footprints are shared, only the collision columns are computed again."""
        futures = np.asarray(futures, dtype=np.float64)
        if futures.shape != self.futures.shape:
            raise ValueError(f"with_futures: expected futures of shape {self.futures.shape} (agents, plan steps, "
                             f"x/y/heading), got {futures.shape}")
        other = copy.copy(self)
        other.futures = futures
        other.columns = self._columns(futures)
        other._scene_labels = other._stored_scene_labels = None
        other._map_terms_cache = self._map_terms_cache  # map rules only: shared
        return other

    def _columns(self, futures: np.ndarray) -> np.ndarray:
        """Collision robustness ``[N_valid, A]`` of the valid plans against the scene's agents
        following ``futures``; an agent in a waived rear-end overlap at t0 (:attr:`waived`) is
        judged after that overlap (:func:`~sparq.planning.rules.collision_after_overlap`)."""
        sizes, active = agent_sizes(self.scene)
        columns = collision_per_agent(self.ego, futures, sizes, self.cfg.rules, active)
        ego = self.scene.ego[-1]
        for a in np.flatnonzero(self.waived & active):
            columns[:, a] = collision_after_overlap(self._traj, (float(ego[LENGTH]), float(ego[WIDTH])), futures[a],
                                                    sizes[a], self.cfg.rules)
        return columns

    # ---- building labels ------------------------------------------------------------------
    def _labels(self, columns: np.ndarray, stored: bool = False) -> PlanLabels:
        """Labels from the collision columns; with ``stored``, as :meth:`stored` gives them
        (computed once, not in float64 and again from the rounded robustness)."""
        clip = self.cfg.rules.clip
        N = self.plans.traj.shape[0]
        rob = np.full((N, NUM_RULES), -clip)
        rob[self.valid, COLLISION] = columns.min(axis=1, initial=clip)
        rob[self.valid, 1:] = self.map_rules.robustness
        col = np.full((N, columns.shape[1]), -clip)
        col[self.valid] = columns
        return _finish(rob, col, self.plans.mask, self.cfg.reward, stored)

    def labels(self, stored: bool = False) -> PlanLabels:
        """Labels of the plans on this labeller's scene (computed once; ``stored``: see :meth:`stored`)."""
        cached = self._stored_scene_labels if stored else self._scene_labels
        if cached is None:
            cached = self._labels(self.columns, stored=stored)
            for a in (cached.robustness, cached.reward, cached.cls, cached.collision_per_agent):
                a.flags.writeable = False  # shared by every caller
            if stored:
                self._stored_scene_labels = cached
            else:
                self._scene_labels = cached
        return cached

    def stored(self, labels: PlanLabels) -> PlanLabels:
        """``labels`` as a dataset stores them: float32 robustness, and the float32 reward and
        int8 class computed from it (the candidate follows that reward)."""
        return _finish(labels.robustness, labels.collision_per_agent, labels.mask, self.cfg.reward, stored=True)

    def without_agent(self, i: int, stored: bool = False) -> PlanLabels:
        """Labels on the scene without agent ``i`` (``scene.remove_agent(i)``)."""
        A = self.columns.shape[1]
        if not -A <= i < A:
            raise IndexError(f"without_agent: index {i} out of range for {A} agents")
        return self._labels(np.delete(self.columns, i, axis=1), stored=stored)

    def _map_terms(self, stored: bool) -> tuple[np.ndarray, np.ndarray]:
        """``([N, 7], [N, 7])``: the robustness of every plan with the map rules filled in (the
        collision column and padded plans ``-clip``; with ``stored`` rounded to float32 and back)
        and its reward terms; computed once per labeller, shared by every batch of edits."""
        cache = self._map_terms_cache
        if stored not in cache:
            rob = np.full((self.plans.traj.shape[0], NUM_RULES), -self.cfg.rules.clip)
            rob[self.valid, 1:] = self.map_rules.robustness
            if stored:
                rob = rob.astype(np.float32).astype(np.float64)
            cache[stored] = (rob, tanh_terms(rob, self.cfg.reward))
        return cache[stored]

    def _batch(self, collision: np.ndarray, stored: bool) -> LabelBatch:
        """Labels of ``K`` edits given each one's collision robustness ``[N_valid, K]`` (the map
        rules are the scene's, their reward terms shared: :meth:`_map_terms`)."""
        N, K = self.plans.traj.shape[0], collision.shape[1]
        base, base_terms = self._map_terms(stored)
        rob = np.empty((K, N, NUM_RULES))
        rob[:] = base
        rob[:, self.valid, COLLISION] = collision.T
        rob, r, cls = _rewarded(rob, self.plans.mask, self.cfg.reward, stored, shared_terms=base_terms)
        return LabelBatch(robustness=rob, reward=r, cls=cls, mask=self.plans.mask)

    def without_agents(self, indices: np.ndarray, stored: bool = False) -> LabelBatch:
        """:meth:`without_agent` of each of ``indices [K]`` at once: the collision rule of edit
        ``k`` is the min over every agent but ``indices[k]`` (prefix and suffix minima)."""
        A = self.columns.shape[1]
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        bad = (idx < -A) | (idx >= A)
        if bad.any():
            raise IndexError(f"without_agents: index {int(idx[bad][0])} out of range for {A} agents")
        idx = idx % max(A, 1)
        clip = self.cfg.rules.clip
        edge = np.full((self.columns.shape[0], 1), clip)
        before = np.minimum.accumulate(np.concatenate([edge, self.columns], axis=1), axis=1)  # [:, i]: agents < i
        after = np.minimum.accumulate(np.concatenate([self.columns, edge], axis=1)[:, ::-1], axis=1)[:, ::-1]
        return self._batch(np.minimum(before[:, idx], after[:, idx + 1]), stored)

    def with_columns(self, columns: np.ndarray, stored: bool = False) -> LabelBatch:
        """:meth:`with_column` of each column of ``columns [N_valid, K]`` at once (each edit adds
        one column to the scene's agents)."""
        cols = np.asarray(columns, dtype=np.float64)
        if cols.ndim != 2 or cols.shape[0] != len(self.valid):
            raise ValueError(f"with_columns: expected [{len(self.valid)}, K] values (the valid plans x edits), "
                             f"got {cols.shape}")
        scene_min = self.columns.min(axis=1, initial=self.cfg.rules.clip)
        return self._batch(np.minimum(scene_min[:, None], cols), stored)

    def agent_columns(self, states: np.ndarray, agent_types: np.ndarray) -> np.ndarray:
        """Collision robustness ``[N_valid, K]`` of the valid plans against each of ``K`` extra
        agents (``states [K, 7]``, ``agent_types [K]``), each alone; one collision evaluation for
        all of them, the same values as :meth:`agent_column` (the agents are predicted together
        but each on its own lane chain, ``predict_states(each_alone=True)``)."""
        states = np.asarray(states, dtype=np.float64).reshape(-1, STATE_DIM)
        agent_types = np.asarray(agent_types).reshape(-1)
        if len(agent_types) != len(states):
            raise ValueError(f"agent_columns: {len(states)} states but {len(agent_types)} agent types")
        for state, agent_type in zip(states, agent_types):
            validate_agent(state, agent_type, "with_agents")
        futures = predict_states(states, agent_types, lane_graph(self.scene.map), self.cfg.predictor, each_alone=True)
        return collision_per_agent(self.ego, futures, states[:, [LENGTH, WIDTH]], self.cfg.rules)

    def with_agents(self, states: np.ndarray, agent_types: np.ndarray, stored: bool = False) -> LabelBatch:
        """:meth:`with_agent` of each of ``K`` extra agents at once (each edit adds one of them)."""
        return self.with_columns(self.agent_columns(states, agent_types), stored=stored)

    def agent_column(self, state: np.ndarray, agent_type: int) -> np.ndarray:
        """Collision robustness ``[N_valid]`` of the valid plans against one extra agent."""
        validate_agent(state, agent_type, "with_agent")
        state = np.asarray(state, dtype=np.float64).reshape(STATE_DIM)
        future = predict_agent_state(self.scene, state, int(agent_type), self.cfg.predictor)
        return collision_per_agent(self.ego, future[None], state[None, [LENGTH, WIDTH]], self.cfg.rules)[:, 0]

    def future_column(self, future: np.ndarray, size: np.ndarray) -> np.ndarray:
        """Collision robustness ``[N_valid]`` of the valid plans against one extra body on a
        given future ``[T, 3]`` (x, y, heading at the plan steps; e.g. its actual one) of
        ``size [2]`` (length, width)."""
        future = np.asarray(future, dtype=np.float64)
        T = self.plans.traj.shape[1] - 1
        if future.shape != (T, 3):
            raise ValueError(f"future_column: expected a future of shape [{T}, 3] (plan steps, x/y/heading), "
                             f"got {future.shape}")
        size = np.asarray(size, dtype=np.float64).reshape(1, 2)
        return collision_per_agent(self.ego, future[None], size, self.cfg.rules)[:, 0]

    def with_agent(self, state: np.ndarray, agent_type: int, stored: bool = False) -> PlanLabels:
        """Labels on the scene with one more agent (``scene.add_agent(state, agent_type)``),
        predicting only that agent."""
        return self.with_column(self.agent_column(state, agent_type), stored=stored)

    def with_column(self, column: np.ndarray, stored: bool = False) -> PlanLabels:
        """Labels with one more collision column ``[N_valid]`` (clipped robustness of the valid
        plans against something that is not an agent of the scene, e.g. a reachable tube)."""
        col = np.asarray(column, dtype=np.float64).reshape(-1)
        if col.shape != (len(self.valid),):
            raise ValueError(f"with_column: expected {len(self.valid)} values (the valid plans), got {col.shape}")
        return self._labels(np.concatenate([self.columns, col[:, None]], axis=1), stored=stored)


def label_plans(scene: Scene, plans: Plans | np.ndarray, cfg: LabellerConfig | None = None) -> PlanLabels:
    """Robustness, reward and class of every plan of ``plans`` on ``scene``."""
    return Labeller(scene, plans, cfg).labels()


def choose_candidate(scene: Scene, plans: Plans | np.ndarray, labels: PlanLabels | None = None,
                     cfg: LabellerConfig | None = None) -> int:
    """Index of the plan with the highest reward among the valid plans (ties: lowest index);
    ``labels`` from :func:`label_plans` are reused when given."""
    if labels is None:
        labels = label_plans(scene, plans, cfg)
    return labels.candidate


__all__ = ["LabellerConfig", "PlanLabels", "LabelBatch", "Labeller", "label_plans", "choose_candidate", "default_config"]
