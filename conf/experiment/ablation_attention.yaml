# @package _global_
# Axial (paper) vs full attention, one job each (a multirun; no -m needed):
#   python train.py +experiment=ablation_attention [data.dir=...]
# Jobs run through the joblib launcher (n_jobs processes); each job has its own output folder
# and wandb run under outputs/ablation_attention/multiruns/<time>/<job>.
defaults:
  - override /hydra/launcher: joblib

task_name: ablation_attention
tags: [ablation, attention]

hydra:
  mode: MULTIRUN
  launcher:
    n_jobs: 1            # parallel jobs; each uses torch's default threads
  sweeper:
    params:
      model/backbone: axial,full
