# @package _global_
# Shared by the debug options: one process, no workers, no wandb, a separate output folder.
defaults:
  - override /logger: csv

task_name: debug
data:
  num_workers: 0
trainer:
  max_epochs: 1
  accelerator: cpu
  devices: 1
  detect_anomaly: true
