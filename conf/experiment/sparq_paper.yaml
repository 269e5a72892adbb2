# @package _global_
# The paper's recipe: Adam, lr 2e-5 with linear decay, 25 epochs, batches of 256 scenes.
#   python train.py +experiment=sparq_paper trainer=gpu data.dir=/path/to/dataset
task_name: sparq_paper
tags: [paper]

data:
  batch_size: 256
  eval_batch_size: 256
  num_workers: 8
  pin_memory: true

model:
  optimizer:
    _target_: torch.optim.Adam
    lr: 2.0e-5
    weight_decay: 0.0
  scheduler:
    _target_: torch.optim.lr_scheduler.LinearLR
    start_factor: 1.0
    end_factor: 0.0
    total_iters: null    # decay to 0 over all training steps

trainer:
  max_epochs: 25

callbacks:
  early_stopping: null   # the recipe runs all 25 epochs
