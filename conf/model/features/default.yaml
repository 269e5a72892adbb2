# Network inputs (SPEC 9), built by sparq.models.features.build_features for training and for
# the runtime monitor alike. Units: m, m/s, m/s^2, 1/m; "scale" keys divide the raw quantity.
history: ${time.history}              # H: ego/agent history steps (1.0 s at dt = 0.1 s, t0 last)
max_agents: 32           # A: nearest agents kept (by last observed position)
agent_radius: 100.0      # m: agents farther than this from the ego are dropped
max_polylines: 256       # R: road-graph polylines kept (nearest first)
points_per_polyline: 20  # P: points per polyline chunk (lane centerlines are cut into chunks)
point_spacing: 1.0       # m: longer segments (road edges, stop lines, crosswalks) are densified
map_radius: 80.0         # m: polylines with no point this close to the ego are dropped
plan_horizon: ${time.horizon}         # plan steps after t0 in the data (5 s)
plan_stride: 5           # keep every 5th step -> T_p = 10 tokens per plan
position_scale: 50.0     # m
speed_scale: 10.0        # m/s (also divides lane speed limits)
size_scale: 5.0          # m (agent length and width)
accel_scale: 3.0         # m/s^2
curvature_scale: 0.2     # 1/m
lateral_scale: 2.0       # m (plan offset from the route centerline)
drivable_margin: true    # plan points carry their margin to the drivable-area boundary
margin_resolution: 1.0   # m per raster cell of that margin (cost ~4 ms per scene)
margin_clip: 5.0         # m; margins are clipped to +-margin_clip (and divided by it)
agent_gaps: true         # plan points carry their clearance to perceived / reported agents (constant velocity)
gap_clip: 10.0           # m; clearances are clipped to +-gap_clip (and divided by it)
# The planner's own safety score of every plan as an input (sparq.models.features.BASE_FEATURES):
# none = the paper's network (scene, report and plan geometry only); rules = the perceived
# scene's rule robustness [7], satisfied flags [7], reward and class of the plan, as the planner
# computed them before the monitor runs (docs/design.md, "The planner's score as an input").
base_score: none
base_robustness_scale: 10.0    # m (and rad, s/m): divides each rule's robustness (clip 10, progression 40)
base_reward_offset: 128.0      # the reward enters as (R - offset) / scale
base_reward_scale: 128.0
