# @package _global_
# The paper's recipe on one GPU: Adam, lr 2e-5 with linear decay, 25 epochs, batches of 256
# scenes; bf16-mixed precision, torch.compile, 8 loader workers with pinned memory.
#   python generate.py +dataset=paper out_dir=data/paper     # 1.56 M samples, ~1 h on 2 processes
#   python train.py +experiment=sparq_paper
# These GPU settings were not run here (no GPU was lent to the project); on a CPU add
# trainer=cpu compile=false (bf16 autocast is 6x slower on a CPU without bf16 units).
defaults:
  - override /trainer: gpu
  - _self_

task_name: sparq_paper
tags: [paper]
compile: true

data:
  dir: ${paths.data_dir}/paper
  batch_size: 256
  eval_batch_size: 256
  num_workers: 8
  prefetch_factor: 4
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
