# Data parallel on CPU processes (gloo): for testing DDP without GPUs. See ddp.yaml.
defaults:
  - default
accelerator: cpu
devices: 2
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  forward_sync_buffers: false
  find_unused_parameters: false
  process_group_backend: gloo
num_nodes: 1
