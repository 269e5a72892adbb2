# Checkpoints (best and last) and progress only.
defaults:
  - default
  - _self_
early_stopping: null
lr_monitor: null
plot_scenes: null
checkpoint_artifacts: null
data_throughput: null
export_bundle: null
