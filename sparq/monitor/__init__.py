"""Stage 6: the runtime monitor -- score every plan of a scene under a monitor report, repair the
candidate plan, and the export of trained checkpoints to deployable bundles.

Imports only the stages before it (scene, planning, failures, models); never the dataset,
datamodules, callbacks, Lightning or Hydra.
"""

from sparq.monitor.bundle import BundleError, export_bundle, read_bundle_info, read_checkpoint
from sparq.monitor.monitor import PlanScores, SparqMonitor
from sparq.monitor.repair import REASONS, Repair, choose_repair

__all__ = ["SparqMonitor", "PlanScores", "Repair", "choose_repair", "REASONS", "export_bundle", "BundleError",
           "read_bundle_info", "read_checkpoint"]
