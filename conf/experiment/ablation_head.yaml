# @package _global_
# Classification vs reward-regression head, one job each:
#   python train.py +experiment=ablation_head [data.dir=...]
defaults:
  - override /hydra/launcher: joblib

task_name: ablation_head
tags: [ablation, head]

hydra:
  mode: MULTIRUN
  launcher:
    n_jobs: 1
  sweeper:
    params:
      model/head: classification,regression
