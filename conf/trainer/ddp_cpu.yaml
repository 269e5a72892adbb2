# Data parallel on CPU processes (gloo): for testing DDP without GPUs.
defaults:
  - default
accelerator: cpu
devices: 2
strategy: ddp
num_nodes: 1
