# @package _global_
# The model recommended for the runtime monitor (docs/benchmarks.md, "Runtime monitor"): the
# quickstart recipe with a narrower network (d_model 32, 2 heads: 0.074 M parameters, about 40 %
# of the quickstart model's forward time on a CPU) trained twice as long (12 epochs instead of
# 6; the narrow model needs them: val macro F1 0.78 after 9 epochs, 0.82 after 12), exported to
# a monitor bundle when fitting ends (<run dir>/bundle: model.pt2, model.onnx, monitor.json,
# parity checked on the test split). 39 minutes on one thread of a busy 2-core machine.
#   python train.py +experiment=runtime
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
