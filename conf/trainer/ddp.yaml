# Multi-GPU data parallel; one process per GPU. Never inside a multirun (it relaunches the sweep).
# Validation/test shards are split across ranks unevenly (exactly-once reading), so no
# collective may run per evaluation step: buffers (constants here) are not broadcast.
defaults:
  - default
accelerator: gpu
devices: -1          # all visible GPUs
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  forward_sync_buffers: false
  find_unused_parameters: false
num_nodes: 1
precision: bf16-mixed
sync_batchnorm: false
