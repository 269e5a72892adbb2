# @package _global_
# The model recommended for the runtime monitor (docs/benchmarks.md, "Runtime monitor"): the
# quickstart recipe with a narrower network (d_model 48, 3 heads: about half the forward time of
# the quickstart model on a CPU) trained longer (8 epochs instead of 6), exported to a monitor
# bundle when fitting ends (<run dir>/bundle: model.pt2, model.onnx, monitor.json, parity
# checked on the test split).
#   python train.py +experiment=runtime
defaults:
  - quickstart
  - _self_

task_name: runtime
tags: [runtime]

model:
  net:
    d_model: 48
    num_heads: 3

trainer:
  max_epochs: 8

callbacks:
  export_bundle:
    enabled: true
