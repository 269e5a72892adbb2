"""The ``scenarionet`` scene source: real driving logs in ScenarioNet format (SPEC 3.2).

ScenarioNet's converters turn nuPlan, nuScenes, Waymo Open Motion, Argoverse 2 and other
datasets into one "scenario description" format (a pickled dict per log). This source reads such
files safely (:mod:`~sparq.scenes.scenarionet.reader`), converts map, tracks and lights into the
scene model (:mod:`~sparq.scenes.scenarionet.mapconv`, :mod:`~sparq.scenes.scenarionet.tracks`),
derives the ego route from the logged future (:mod:`~sparq.scenes.scenarionet.route`) and cuts
many scenes from each log (:class:`ScenarioNetSource`). See docs/data.md.
"""

from sparq.scenes.scenarionet.config import ScenarioNetConfig
from sparq.scenes.scenarionet.reader import (
    RestrictedUnpickler, ScenarioFormatError, UnsafePickleError, load_pickle, read_scenario,
)
from sparq.scenes.scenarionet.source import LogData, SceneEntry, ScenarioNetSource, load_log

__all__ = [
    "LogData", "RestrictedUnpickler", "ScenarioFormatError", "ScenarioNetConfig", "ScenarioNetSource",
    "SceneEntry", "UnsafePickleError", "load_log", "load_pickle", "read_scenario",
]
