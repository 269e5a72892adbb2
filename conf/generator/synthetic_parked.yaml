# The synthetic world with the roadside of the real logs: many more parked vehicles and static
# objects beside the lanes (issue 17, sim-to-real step 2). On the five shared real logs a
# stationary vehicle is the nearest agent of 56 % of the truly Safe plans (11 % in the default
# world) and 29 % of the agents are static objects (0.3 %): the default world's model calls
# Safe plans past a parked car Critical (benchmarks/diagnose_real_errors.py).
#   python generate.py +dataset=quickstart generator=synthetic_parked out_dir=data/quickstart_parked
defaults:
  - synthetic
  - _self_

vehicles:
  curb_parked_per_100m: [3.0, 12.0]     # default [0, 3]
  double_parked_prob: 0.5               # default 0.25
  double_parked_lateral: [0.0, 1.0]     # default [0, 0.4]

static:
  prob: 0.6                             # default 0.15
  count: [2, 10]                        # default [1, 4]
  size: [0.4, 1.2]                      # default [0.4, 0.7]
  lane_intrusion: [0.0, 1.0]            # default [0, 0.6]
