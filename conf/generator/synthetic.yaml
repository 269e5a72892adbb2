# The procedural synthetic world (SPEC 3.1): the embedded default scene source.
# Every number of the generator lives here. Ranges are [min, max] (sampled uniformly unless
# the key says otherwise); size distributions are {mean, std, min, max} (clipped normal).
_target_: sparq.scenes.synthetic.SyntheticSource

dt: ${time.dt}                  # s, simulation and scene step
history: ${time.history}              # steps of history in a scene (t0 is the last)
horizon: ${time.horizon}              # plan steps after t0; light states are given for t0 and these steps
warmup_s: 2.5            # s simulated before the history window starts ...
warmup_dt: 0.5           # ... in steps of this length (s)
history_substeps: 2      # the history window is simulated in IDM steps of this many dt, the
                         # states in between follow exactly from the step's constant acceleration
agent_radius: 100.0      # m, agents farther than this from the ego at t0 are left out
spawn_margin: 30.0       # m; bodies are placed within agent_radius + this (+ the ego's expected
spawn_lookahead: 0.5     # travel times this) of a point this share of that travel ahead of the ego
path_extension: 300.0    # m; bodies that leave the map keep going straight this far
overlap_margin: 0.05     # m, footprints are inflated by this in the t0 overlap test
world_offset: 500.0      # m, the map is placed at a random offset within +-this and a random yaw
lane_spacing: 1.0        # m, largest distance between centerline points of road lanes
connector_spacing: 0.5   # m, the same for (tightly curved) intersection connectors
line_spacing: 2.0        # m, road-edge / lane-boundary sampling on curved roads

families:                # map family -> sampling weight (need not sum to 1)
  straight: 0.2
  curved: 0.15
  intersection4: 0.3
  intersection_t: 0.2
  merge: 0.15

road:
  lanes_per_direction: [1, 2, 3, 4]                     # lane counts per direction ...
  lanes_per_direction_weights: [0.3, 0.35, 0.25, 0.1]   # ... and their sampling weights
  lane_width: [3.0, 3.8]                # m
  oncoming_prob: 0.7                    # straight/curved/merge roads with opposite lanes
  oncoming_same_lanes_prob: 0.6         # else the opposite lane count is drawn independently
  urban_speed_limit: 17.0               # m/s; roads up to this get sidewalks, cyclists, parking
  sidewalk_offset: [3.2, 5.0]           # m beyond the road edge where pedestrians walk (beyond parked cars)

straight:
  speed_limit: [8.0, 30.0]              # m/s
  length: [400.0, 480.0]                # m
  crosswalk_prob: 0.5                   # signalised mid-block crosswalk (urban roads only)
  crosswalk_position: [0.3, 0.6]        # fraction of the length
  crosswalk_width: [3.0, 4.5]           # m
  stop_line_gap: 1.5                    # m between stop line and crosswalk

curved:
  speed_limit: [8.0, 30.0]              # m/s, capped at sqrt(max_lateral_acc * radius)
  radius: [40.0, 400.0]                 # m
  turn_angle_deg: [20.0, 120.0]
  left_prob: 0.5                        # the curve turns left (else right)
  max_arc_length: 260.0                 # m, the turn angle is reduced to keep the arc shorter
  lead_in: [40.0, 140.0]                # m of straight road before the arc
  lead_out: 220.0                       # m of straight road after the arc
  max_lateral_acc: 2.5                  # m/s^2, sets the curve's speed limit

intersection:
  speed_limit: [8.0, 17.0]              # m/s
  arm_length: [140.0, 180.0]            # m from the box edge
  box_margin: [1.0, 3.0]                # m added to the widest road half-width
  crosswalk_prob: 0.75                  # per arm
  crosswalk_width: [3.0, 4.0]           # m
  crosswalk_gap: 0.5                    # m between box edge and crosswalk
  stop_line_gap: 1.0                    # m between crosswalk (or box) and stop line
  turn_weights: {straight: 0.5, left: 0.25, right: 0.25}   # ego and traffic movement choice

merge:
  speed_limit: [15.0, 30.0]             # m/s
  length: [420.0, 500.0]                # m of main road
  merge_position: [170.0, 260.0]        # m along the main road where the ramp joins
  ramp_offset: [10.0, 25.0]             # m lateral distance of the ramp start from the main road
  ramp_length: [90.0, 140.0]            # m (along the main road) of the converging curve
  ramp_lead_in: 80.0                    # m of straight ramp before the curve
  ramp_ego_prob: 0.35                   # the ego starts on the ramp
  ego_merge_clearance: 10.0             # m; an ego on the main road starts this far before the merge
  ego_ramp_end_clearance: 40.0          # m; an ego on the ramp starts this far before its end

signals:
  green_s: [6.0, 12.0]                  # s, per approach
  yellow_s: 3.0
  all_red_s: 1.5
  pedestrian_phase_s: [8.0, 14.0]       # s, road red of a mid-block signalised crosswalk
  red_start_prob: 0.4                   # prob. the ego's approach is red at the start of the warm-up

vehicles:
  classes:                              # weight and size (m) of each vehicle class
    car:   {weight: 0.78, length: {mean: 4.6, std: 0.35, min: 3.6, max: 5.4}, width: {mean: 1.85, std: 0.08, min: 1.6, max: 2.05}, max_accel: [1.2, 2.2]}
    van:   {weight: 0.14, length: {mean: 5.6, std: 0.4, min: 4.8, max: 6.6}, width: {mean: 2.0, std: 0.07, min: 1.85, max: 2.2}, max_accel: [1.0, 1.8]}
    truck: {weight: 0.08, length: {mean: 9.5, std: 1.5, min: 7.0, max: 12.5}, width: {mean: 2.5, std: 0.05, min: 2.35, max: 2.6}, max_accel: [0.6, 1.2]}
  density_per_100m: [1.0, 4.5]          # vehicles per 100 m of lane (drawn per scene)
  spawn_gap: [1.5, 4.0]                 # m, smallest bumper gap between spawned vehicles
  spawn_end_margin: 3.0                 # m kept free before the end of a spawn lane
  speed_factor: {mean: 1.0, std: 0.08, min: 0.8, max: 1.15}   # desired speed / speed limit
  slow_prob: 0.08                       # a vehicle that drives well below the limit
  slow_factor: [0.35, 0.65]
  lane_change_prob: 0.08                # a moving vehicle on a multi-lane road changes lane
  lane_change_duration_s: [3.0, 5.0]
  lane_change_start: [0.0, 30.0]        # m after its start where the lane change begins
  lane_change_min_speed: 3.0            # m/s, slower vehicles do not change lanes
  lane_change_min_distance: 15.0        # m, shortest lane change
  lane_change_clearance: 10.0           # m; the target lane must be free this far around
  double_parked_prob: 0.25              # scene has a vehicle stopped in a travel lane
  double_parked_ego_lane_prob: 0.6      # ... of which it is in the ego's lane ahead
  double_parked_ahead: [25.0, 75.0]     # m ahead of the ego's start (ego-lane case)
  double_parked_position: [0.2, 0.8]    # share of a random lane's length (other case)
  double_parked_lateral: [0.0, 0.4]     # m to the right of the lane centre
  double_parked_end_clearance: 8.0      # m; not this close to the lane's end
  double_parked_gap: 1.0                # m, smallest bumper gap to bodies already placed
  curb_parked_per_100m: [0.0, 3.0]      # parked at the kerb (urban roads), per 100 m
  curb_gap: 0.3                         # m between kerb-parked vehicles and the road edge
  curb_parked_max_length: 6.0           # m, longer classes do not park at the kerb
  curb_parked_spacing: 1.0              # m, smallest gap between kerb-parked vehicles
  kerb_clearance: [5.0, 20.0]           # m kept free after a lane's start and before its end
  crossing_clearance: 10.0              # m kept free of kerb parking around a crossing

idm:
  comfort_decel: 2.0                    # m/s^2 (b)
  max_decel: 6.5                        # m/s^2, emergency braking limit
  min_gap: 2.0                          # m (s0)
  time_headway: [1.0, 1.8]              # s (T), per agent
  exponent: 4.0                         # delta
  yellow_decel: 3.0                     # m/s^2; stop at yellow if this deceleration suffices
  curve_lateral_acc: 2.5                # m/s^2, sets the desired speed in curves
  stop_buffer: 0.5                      # m kept before a stop line or occupied crossing
  stop_overshoot: 0.5                   # m; a body whose front is further past a stop ignores it
  initial_speed_passes: 6               # passes (front to back) limiting the start speeds

cyclists:
  prob: 0.3                             # urban scene has cyclists
  count: [1, 3]
  speed: [3.0, 7.0]                     # m/s
  edge_clearance: 0.4                   # m between the cyclist and the right lane edge
  end_clearance: 10.0                   # m; not placed this close to a lane's end
  spawn_gap: 3.0                        # m, smallest gap to bodies already in the lane
  max_accel: 1.0                        # m/s^2 (IDM a)
  time_headway: 1.0                     # s (IDM T)
  length: {mean: 1.8, std: 0.1, min: 1.5, max: 2.0}
  width: {mean: 0.65, std: 0.05, min: 0.5, max: 0.8}

pedestrians:
  sidewalk_per_100m: [0.5, 4.0]         # per side of the road (urban roads)
  speed: [0.8, 1.7]                     # m/s
  standing_prob: 0.2                    # a sidewalk pedestrian stands still
  crossing_prob: 0.6                    # a crosswalk has pedestrians crossing it
  crossing_count: [1, 3]
  waiting_prob: 0.4                     # a crosswalk has a pedestrian waiting at the kerb
  jaywalk_prob: 0.15                    # urban straight/curved road: someone crosses off-crosswalk
  crossing_progress: [-0.3, 0.8]        # where a crosser is at t0, fraction of the crossing
  yield_lateral: 1.5                    # m, vehicles yield when a crosser is this close to their lane
  yield_lookahead_s: 2.0                # s, ... or will be within this time
  forward_prob: 0.5                     # walks in the direction the sidewalk/crossing is drawn
  crossing_lateral: 0.6                 # share of the crosswalk half-width crossers spread over
  waiting_position: [0.0, 0.5]          # m from the crossing's sidewalk end where one waits
  jaywalk_position: [0.15, 0.6]         # share of the road's length where jaywalkers cross
  jaywalk_half_width: 0.5               # m, half-width of the strip vehicles keep clear
  corner_radius: 1.5                    # m, fillet of sidewalk corners at intersections
  length: {mean: 0.6, std: 0.08, min: 0.4, max: 0.8}
  width: {mean: 0.6, std: 0.08, min: 0.4, max: 0.8}

static:
  prob: 0.15                            # scene has static objects (cones/barrels) at the kerb
  count: [1, 4]
  size: [0.4, 0.7]                      # m, square footprint
  lane_intrusion: [0.0, 0.6]            # m that the object reaches into the rightmost lane
  spacing: 2.5                          # m between consecutive objects
  clearance: [10.0, 20.0]               # m kept free after a lane's start and before its end

ego:
  length: 4.6                           # m
  width: 1.9                            # m
  speed_factor: {mean: 1.0, std: 0.1, min: 0.7, max: 1.2}    # desired speed / speed limit
  leader_prob: 0.7                      # a vehicle is placed ahead in the ego's lane
  leader_gap: [4.0, 60.0]               # m, bumper gap to it at the start: clipped to this range ...
  leader_headway: [1.0, 3.0]            # s ... of the ego's desired speed times this time headway
  follower_prob: 0.5
  follower_gap: [4.0, 30.0]
  start_s: [10.0, 200.0]                # m along the first lane of a road (straight/curved/merge)
  intersection_distance: [40.0, 130.0]  # m from the ego's start to its stop line
  route_accel: 2.0                      # m/s^2; the route covers v*T + a*T^2/2 + margin
  route_margin: 20.0                    # m
  crawl_speed: 3.0                      # m/s; a scene whose ego is slower at t0 ...
  crawl_keep_prob: 0.35                 # ... is kept with this probability, else redrawn
  max_redraws: 3                        # redraws at most (then the last draw is kept)
