# The SPARQ network (sparq/models/network.py) and its training (sparq/models/module.py).
# Built with _recursive_: false, so every sub-config reaches SparqModule as a plain mapping
# and is saved in the checkpoint.
defaults:
  - features: default
  - backbone: axial
  - head: classification
  - _self_

_target_: sparq.models.module.SparqModule
_recursive_: false

net:
  d_model: 128          # token width
  num_heads: 4
  mlp_ratio: 4          # MLP hidden width = mlp_ratio * d_model
  dropout: 0.0
  fourier_bands: 6      # octaves of the (x, y) spatial encoding (positions are in position_scale units)

optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: 3.0e-4
  weight_decay: 0.01

scheduler:               # linear decay over the whole run (total_iters: null = all training steps)
  _target_: torch.optim.lr_scheduler.LinearLR
  _partial_: true
  start_factor: 1.0
  end_factor: 0.05
  total_iters: null

metrics:
  auroc_thresholds: 200  # binned AUROC (constant memory); null = exact (stores every score)
  interval_replicates: 1000   # test: bootstrap resamples of the test scenes for the 95 % intervals
  interval_confidence: 0.95
  interval_seed: 0
