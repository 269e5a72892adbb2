"""The procedural synthetic world (SPEC 3.1), the embedded default scene source.

``SyntheticSource(**cfg)`` builds scenes from a seed: a map of one of the families
(``straight``, ``curved``, ``intersection4``, ``intersection_t``, ``merge``), traffic placed on it,
a short IDM warm-up, then the last ``history`` steps. Modules: ``config`` (validated settings),
``maps`` (map families), ``traffic`` (placing bodies, simulating), ``idm`` (the vectorised
intelligent driver model), ``paths`` (path geometry), ``overlap`` (box overlap test),
``source`` (the scene source), ``stats`` (per-scene interaction statistics).
"""

from sparq.scenes.synthetic.config import FAMILIES, SyntheticConfig
from sparq.scenes.synthetic.source import SyntheticSource, derive_seed

__all__ = ["SyntheticSource", "SyntheticConfig", "FAMILIES", "derive_seed"]
