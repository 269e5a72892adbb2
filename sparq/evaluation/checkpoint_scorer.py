"""Stand-in for the runtime monitor's scorer: a Lightning checkpoint scored one sample at a time.

It has the runtime monitor's interface, ``score(scene, report, plans) -> PlanScores`` with
``probs [N, 3]`` and ``classes [N]``, through the same ``build_features`` and network as training.
Once ``sparq.monitor.SparqMonitor`` is available, the evaluation scores SPARQ through it instead
(``evaluation.sparq_scorer``) and this module goes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sparq.models.features import build_features, collate
from sparq.planning.labeller import Labeller
from sparq.models.module import SparqModule
from sparq.planning.plans import Plans
from sparq.scene.model import Scene


@dataclass(frozen=True)
class PlanScores:
    probs: np.ndarray    # [N, 3] class probabilities
    classes: np.ndarray  # [N] 0 Safe, 1 Risky, 2 Critical


class CheckpointScorer:
    """A trained ``SparqModule`` in eval mode on the CPU."""

    def __init__(self, module: SparqModule):
        self.module = module.eval()
        self.features = module.feature_config
        self.labeller_config = None  # the planner's rules for base_score inputs (None: the shipped ones)

    @classmethod
    def load(cls, path: str | Path) -> CheckpointScorer:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint {path} does not exist")
        return cls(SparqModule.load_from_checkpoint(str(path), map_location="cpu"))

    @torch.inference_mode()
    def score(self, scene: Scene, report: np.ndarray | None, plans: Plans) -> PlanScores:
        n = len(plans.mask)
        if n == 0:
            return PlanScores(np.zeros((0, 3)), np.zeros(0, np.int64))
        base = (Labeller(scene, plans, self.labeller_config).labels() if self.features.base_score == "rules"
                else None)
        batch = collate([build_features(scene, report, plans, self.features, planner_labels=base)])
        classes, probs = self.module.predict_plans(batch)
        return PlanScores(probs=probs[0].numpy().astype(np.float64), classes=classes[0].numpy().astype(np.int64))
