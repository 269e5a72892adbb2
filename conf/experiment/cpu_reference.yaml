# @package _global_
# The reference recipe for one 2-core CPU: the quickstart-sized network (281 K parameters) on the
# paper-scale dataset, 4 800 steps of 16 scenes x 32 plans (1.6x the samples/s of 32 x 64 at the
# same fidelity per hour, docs/benchmarks.md), the learning rate decayed linearly to the end.
#   python generate.py +dataset=paper out_dir=data/paper     # 1.56 M samples, 65-95 min on 2 processes
#   python train.py +experiment=cpu_reference                # ~100 min on 2 threads (0.8 steps/s measured, data loading included), then the test
# Resume an interrupted run with ckpt_path=<run>/checkpoints/last.ckpt (the data stream continues
# exactly where it stopped). Measured figures: docs/benchmarks.md "The CPU reference recipe".
task_name: cpu_reference
tags: [cpu_reference]

data:
  dir: ${paths.data_dir}/paper
  batch_size: 16
  eval_batch_size: 32
  num_workers: 0                  # on 2 cores a worker process only competes with training
  plans_per_sample: 32
  train_batches_per_epoch: 800
  test_failures_per_scene: 2      # test: all 6 000 test scenes, their first 2 failures (9 000 samples, 10-15 min)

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
    class_weights: [1.0, 1.5, 3.5]     # Safe, Risky, Critical
  optimizer:
    lr: 2.0e-3

trainer:
  max_epochs: 6                   # 4 800 steps, 76 800 samples
  limit_val_batches: 12           # 384 validation scenes per epoch (every plan): the checkpoint choice

callbacks:
  early_stopping: null            # the linear decay runs to the end
  model_checkpoint:
    monitor: null                 # the test scores the final model: 384 validation scenes pick an epoch by noise
