# Predictors of the other agents' futures (SPEC section 4).
horizon_steps: ${time.horizon}            # plan steps predicted after t0
dt: ${time.dt}                      # s per step
# Lane matching of vehicles: |lateral offset| and |heading difference| limits, and the weight of
# the heading difference in the matching cost |offset| + weight * |heading difference|.
lane_max_offset: 2.0         # m
lane_max_heading_error: 0.7853981633974483  # rad (pi / 4)
lane_heading_weight: 5.0     # m per rad
offset_time_constant: 1.0    # s, decay of the lateral offset to the centerline
lane_keep_min_speed: 0.5     # m/s, slower vehicles keep constant velocity (stay put)
successor_lookahead: 200.0   # m of straightest successors followed past the matched lane's end
successor_max_lanes: 12      # at most this many lanes in a successor chain (then straight on)
