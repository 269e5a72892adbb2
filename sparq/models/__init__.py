"""Stage 5: the SPARQ network, its inputs, heads, metrics and the training entry point."""

from sparq.models.features import FeatureCache, FeatureConfig, build_features, collate
from sparq.models.heads import ClassificationHead, RegressionHead, build_head
from sparq.models.network import NetConfig, SparqNet
from sparq.planning.reward import CLASS_NAMES

__all__ = ["FeatureCache", "FeatureConfig", "build_features", "collate", "CLASS_NAMES",
           "ClassificationHead", "RegressionHead", "build_head", "NetConfig", "SparqNet"]
