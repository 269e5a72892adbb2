# @package _global_
# The model recommended for the runtime monitor (docs/benchmarks.md, "Runtime on a scene stream"):
# the quickstart recipe with a narrower network (d_model 32, 2 heads: 0.070 M parameters), the
# planner's score of every plan as an input (model/inputs: rules) and 5 plan tokens (plan_stride
# 10), trained up to 12 epochs (early stopping), exported to a monitor bundle when fitting ends
# (<run dir>/bundle: model.pt2, model.onnx, monitor.json, parity checked on the test split).
# 61 Hz end to end on a stream of different scenes with onnx on 2 threads (1.23x the paper-input
# runtime model of before); test macro F1 0.977 on the quickstart split. ~15 minutes on 2 cores.
#   python train.py +experiment=runtime
# The runtime model of before (the paper's inputs): model/inputs=paper model.features.plan_stride=5
defaults:
  - quickstart
  - /model/inputs: rules    # the planner's score of every plan as an input (docs/benchmarks.md, "Inputs x heads")
  - _self_

task_name: runtime
tags: [runtime]

model:
  net:
    d_model: 32
    num_heads: 2
  features:
    plan_stride: 10        # 5 plan tokens of 1 s: the forward pass ~0.75x (docs/benchmarks.md, "Runtime on a scene stream")

trainer:
  max_epochs: 12

callbacks:
  export_bundle:
    enabled: true
