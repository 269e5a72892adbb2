# One intra-op thread (a monitor sharing its core with the planner).
defaults:
  - default
  - _self_
threads: 1
