"""Lightning callbacks of SPARQ (``conf/callbacks/``)."""

from callbacks.artifacts import WandbCheckpointArtifacts
from callbacks.export import ExportMonitorBundle
from callbacks.plots import PlotValidationScenes
from callbacks.throughput import DataThroughput

__all__ = ["PlotValidationScenes", "WandbCheckpointArtifacts", "DataThroughput", "ExportMonitorBundle"]
