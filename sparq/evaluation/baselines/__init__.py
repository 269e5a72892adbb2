"""Hamilton-Jacobi reachability baselines of SPARQ (paper Table I): FRT-3D, FRT-4D, 2P-Game.

Each baseline classifies every plan of a scene like SPARQ's labels: the rule hierarchy on the
*perceived* scene, with the collision term against the missed agent replaced by the baseline's
verdict (signed margin in m to the agent's tube, clipped like the collision rule), then the same
reward and Safe / Risky / Critical thresholds.

Public API::

    from sparq.evaluation.baselines import make_baselines, make_baseline, BaselineConfig

    baselines = make_baselines()              # {"frt3d": FRT3D, "frt4d": FRT4D, "game": TwoPlayerGame}
    rob, reward, cls = baselines["frt3d"].classify(perceived_scene, report, plans)
    #  rob [N, 7] (RULE_NAMES order), reward [N], cls [N] int8 (0 Safe, 1 Risky, 2 Critical)

- ``report``: a :class:`~sparq.failures.injection.Failure`, the failure vector ``[8]``
  (``FAILURE_FEATURES``: x, y, heading, speed, length, width, type, valid; valid = 0 or ``None``
  means no report: the labels of the perceived scene), or a :class:`Report`.
- ``plans``: :class:`~sparq.planning.plans.Plans` (or ``[N, 51, 6]``); padded plans are Critical.
- ``classify(..., labeller=Labeller(perceived_scene, plans))`` shares the agent-independent rule
  work between baselines; ``labels(...)`` returns the full :class:`PlanLabels`;
  ``margin(scene, report, traj)`` the raw margins ``[N]`` (m); ``collision_column`` the clipped ones.
- :class:`BaselineConfig` ``.from_conf(conf)`` reads ``conf/baseline/default.yaml`` (control bounds
  per agent type, grids, horizons, cache folder). ``make_baseline(name, cfg, labeller_cfg,
  build=True, progress=True)``; ``.prepare()`` loads every table now.

Tables are built on first use, or all at once with ``python -m sparq.evaluation.baselines.build``,
and cached as npz under a hash of their settings (:mod:`sparq.evaluation.baselines.tables`).
The baselines, their assumptions and the rebuild are described in ``docs/baselines.md``.
"""

from sparq.evaluation.baselines.config import AgentBounds, BaselineConfig, default_cache_dir
from sparq.evaluation.baselines.reachability import (
    BASELINES, DISPLAY_NAMES, FRT3D, FRT4D, ReachabilityBaseline, Report, TwoPlayerGame, ego_circles,
    make_baseline, make_baselines,
)
from sparq.evaluation.baselines.tables import FrtTable, GameTable, TableBuildError, load_tables

__all__ = ["AgentBounds", "BaselineConfig", "default_cache_dir", "BASELINES", "DISPLAY_NAMES", "FRT3D",
           "FRT4D", "ReachabilityBaseline", "Report", "TwoPlayerGame", "ego_circles", "make_baseline",
           "make_baselines", "FrtTable", "GameTable", "TableBuildError", "load_tables"]
