# @package _global_
# Overfit a few batches (the loss must go to ~0): python train.py +debug=overfit
defaults:
  - default
data:
  train_batches_per_epoch: 4
trainer:
  max_epochs: 30
  overfit_batches: 4
  detect_anomaly: false
callbacks:
  early_stopping: null
