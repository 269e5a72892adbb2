# @package _global_
# A small model on the quickstart dataset, ~10 minutes on 2 CPU cores:
#   python generate.py +dataset=quickstart out_dir=data/quickstart
#   python train.py +experiment=quickstart
task_name: quickstart
tags: [quickstart]

data:
  dir: ${paths.data_dir}/quickstart
  batch_size: 32
  eval_batch_size: 32
  num_workers: 0                  # on 2 cores a worker process only competes with training (features are ~1 ms)
  plans_per_sample: 64
  train_batches_per_epoch: 80

model:
  net:
    d_model: 64
    num_heads: 4
    mlp_ratio: 2
    dropout: 0.1
  backbone:
    scene_layers: 1
    plan_layers: 1
    decoder_layers: 1
  head:
    class_weights: [1.0, 1.5, 3.5]     # Safe, Risky, Critical: Critical recall matters most (2.5: 0.84)
  optimizer:
    lr: 2.0e-3

trainer:
  max_epochs: 6

callbacks:
  early_stopping:
    patience: 4
