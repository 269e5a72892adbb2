# Perception-failure injection, paper Algorithm 1 (SPEC section 7), and the monitor's report of it
# (failure/report=exact|noisy|position, SPEC 7.1).
defaults:
  - report: noisy
  - _self_

mode: paper            # paper | phantom (phantom: a borrowed state placed at the monitor position)
p_near: 0.7            # probability of sampling the monitor position near an existing agent
sigma_near: 1.0        # m, std of the offset from that agent
sigma_far: 20.0        # m, std of the position around the ego otherwise
r_near: 2.0            # m, agents within this radius of the monitor position count as nearby
# Near-agent anchor weights (sparq.failures.anchor_weights): an agent s m ahead along the ego's
# route and d m beside it weighs exp(-s / (v * anchor_time_scale) - |d| / anchor_lateral_scale),
# v = ego speed (at least anchor_min_speed); null time scale and behind weight 1: uniform.
anchor_time_scale: 3.0       # s
anchor_lateral_scale: 2.0    # m
anchor_min_speed: 2.0        # m/s
anchor_behind_weight: 0.05   # relative weight of anchor agents behind the ego (1: no preference)
# Branch 1 (scene without agents): a random plausible agent on a lane.
plausible:
  max_distance: 60.0   # m from the ego along the map
  speed_factor: [0.5, 1.1]   # x lane speed limit
  vehicle_length: [4.0, 5.2] # m
  vehicle_width: [1.7, 2.0]  # m
# Phantom mode: snap the heading to the lane when the position is this close to a lane.
phantom_snap_distance: 2.0
