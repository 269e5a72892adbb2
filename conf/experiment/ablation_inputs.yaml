# @package _global_
# The planner's score as an input and the heads that compose with it, one job each
# (conf/model/inputs: paper = scene, report and plan geometry only, the classification head;
# rules = + the planner's score of every plan; rules_effect / rules_collision = + the heads that
# compose with it). With a recipe, list it first:
#   python train.py "+experiment=[quickstart,ablation_inputs]" data.dir=...
#   python train.py "+experiment=[cpu_reference,ablation_inputs]"
# Measured figures: docs/benchmarks.md, "Inputs x heads" (benchmarks/ablation_inputs.py).
defaults:
  - override /hydra/launcher: joblib

task_name: ablation_inputs
tags: [ablation, inputs]

hydra:
  mode: MULTIRUN
  launcher:
    n_jobs: 1
  sweeper:
    params:
      +model/inputs: paper,rules,rules_effect,rules_collision
