# @package _global_
# The model recommended for the runtime monitor (docs/benchmarks.md, "Runtime monitor"): the
# quickstart model's sizes and training, exported to a monitor bundle when fitting ends
# (<run dir>/bundle: model.pt2, model.onnx, monitor.json, parity checked on the test split).
#   python train.py +experiment=runtime
defaults:
  - quickstart
  - _self_

task_name: runtime
tags: [runtime]

callbacks:
  export_bundle:
    enabled: true
