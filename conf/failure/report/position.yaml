# A position estimate only: heading, speed and size unknown (their validity flags are 0).
defaults:
  - noisy
  - _self_
model: position
position_std: 1.0        # m, per axis
