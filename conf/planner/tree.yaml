# Ego trajectory tree (SPEC section 5). Lengths in m, times in s, speeds in m/s.
dt: ${time.dt}                       # s between plan samples
stage_duration: 2.5           # s per tree stage (a whole number of dt)
num_stages: 2                 # 2 x 2.5 s = the 5 s plan horizon
# Longitudinal targets: constant accelerations (m/s^2) over a stage, speed clipped to [0, v_max].
accelerations: [-5.0, -3.0, -1.5, 0.0, 1.0, 2.0]
# Lateral targets: offsets (m, left positive) from the centerline of the current/left/right lane.
lateral_offsets: [-3.0, -1.5, 0.0, 1.5, 3.0]
max_children: 16              # children kept per node (primitives, centerline, then stratified)
max_plans: 256                # plans padded to this many rows (>= max_children ** num_stages)
v_max: 35.0                   # m/s, the vehicle's top speed
comfortable_deceleration: 2.0 # m/s^2 of the comfortable-stop primitive
# Feasibility limits, checked at every sample of every edge.
min_speed: -0.1               # m/s (signed speed; below means reversing)
max_longitudinal_acceleration: 6.0   # m/s^2
max_lateral_acceleration: 5.0        # m/s^2
max_curvature: 0.2            # 1/m (about a 5 m turning radius)
curvature_min_speed: 0.5      # m/s, curvature is checked at and above this speed ...
heading_step_tolerance: 0.02  # rad ... and everywhere |dheading| <= max_curvature * ds + this
# Lane under a node: best match within half the lane width and this heading error, else
# within lane_fallback_max_offset (m) of a centerline.
lane_max_heading_error: 0.7853981633974483   # rad (pi / 4)
lane_fallback_max_offset: 6.0
chain_lookahead: 200.0        # m of successor lanes joined past a lane's end (straight beyond)
chain_max_lanes: 12           # at most this many lanes in a successor chain
seed: 0                       # selection seed (combined with the scene seed)
emergency_deceleration: 0.0   # m/s^2 of an emergency-stop plan (the braking limit); 0: none, as in the datasets
                              # (the closed loop's base planner sets it: conf/simulate.yaml base_planner)
