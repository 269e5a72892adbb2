# Multi-GPU data parallel; one process per GPU. Never inside a multirun (it relaunches the sweep).
defaults:
  - default
accelerator: gpu
devices: -1          # all visible GPUs
strategy: ddp
num_nodes: 1
precision: bf16-mixed
sync_batchnorm: false
