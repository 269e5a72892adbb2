# @package _global_
# A few batches of everything, two epochs: python train.py +debug=limit
defaults:
  - default
data:
  train_batches_per_epoch: 3
trainer:
  max_epochs: 2
  limit_val_batches: 2
  limit_test_batches: 2
