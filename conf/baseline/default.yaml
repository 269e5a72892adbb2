# Hamilton-Jacobi reachability baselines (SPEC section 11, paper "Baseline: Hamilton Jacobi
# Reachability"): FRT-3D, FRT-4D and the two-player game, precomputed on grids with
# hj_reachability into lookup tables. Units: m, s, rad, m/s, m/s^2.

# Where the tables are cached (npz, named by a hash of their config). null: the user's cache
# folder ($XDG_CACHE_HOME or ~/.cache, then sparq/baselines).
cache_dir: null

# Plan time grid the FRT slices are stored on: the time base (conf/time).
plan_steps: ${time.horizon}
plan_dt: ${time.dt}

# Control bounds of the missed agent's unicycle [v cos th, v sin th, omega, a], per agent type.
# static agents do not move (their tube is their footprint).
agents:
  vehicle:
    max_turn_rate: 0.6         # rad/s
    accel: [-8.0, 4.0]         # m/s^2, [braking, throttle]
    speed: [0.0, 25.0]         # m/s
  cyclist:
    max_turn_rate: 1.2
    accel: [-4.0, 2.0]
    speed: [0.0, 12.0]
  pedestrian:
    max_turn_rate: 3.0
    accel: [-3.0, 1.5]
    speed: [0.0, 3.0]

# Footprints: the ego box is covered by ego_circles equal circles along its length; the agent's
# heading in the tube is free, so it is inflated by its circumradius (half its diagonal).
ego_circles: 3

# Level-set solver (hj_reachability.SolverSettings.with_accuracy: low, medium, high, very_high)
accuracy: high
cfl: 0.75
# The reported state is a point; the initial set is a box of this many grid cells around it
# in every dimension (the solver needs a set a few cells wide).
initial_cells: 1.5
# Cells kept free between a reachable set and the grid's border (a set that comes closer means
# the grid is too small; the build refuses it).
border_cells: 5

frt3d:
  # FRT-3D: (x, y, th) at constant speed, relative to the reported pose. One table per agent type
  # solved at unit speed: at speed v the reachable positions are exactly v times those at speed 1
  # (same headings), so the table is the value function parameterised by v, exact at every v.
  grid: [61, 61, 36]           # cells in x, y, th (th periodic); a unit-speed cell is 0.18 m
  # The numerical tube lags the true one where its boundary curls (the agent turning at its limit
  # for seconds): thin in th there, the set falls between th nodes. The lag grows with time:
  # Monte Carlo (80 000 random-control trajectories, 8 seeds) found no miss before ~2.8 s and
  # misses up to 2.25 cells by the horizon on this grid (a finer 101x101x36 grid, less
  # dissipative, missed by up to 10.4 of its 0.095 m cells). The query inflates the tube by
  # margin_cells x t / horizon cells of its (x, y) grid at plan time t (scaled with the speed).
  margin_cells: 3.0

frt4d:
  # FRT-4D: (x, y, th, v) with bounded acceleration and turn rate. One table per agent type and
  # reported-speed interval: the initial set holds every speed of the interval, so the tube
  # bounds that of any reported speed in it.
  grid: [51, 51, 16, 11]       # cells in x, y, th, v (th periodic; v spans the type's speed range)
  # The 4D tube from a speed interval is wide and dissipative: Monte Carlo found no miss (the
  # deepest miss was 0.7 cells inside), so it is not inflated.
  margin_cells: 0.0
  speed_edges:
    vehicle: [0.0, 5.0, 12.0, 25.0]
    cyclist: [0.0, 6.0, 12.0]
    pedestrian: [0.0, 3.0]

game:
  # 2P-Game: backward reachable tube of the relative state (agent in the ego frame: x, y and
  # the heading difference), both unicycles at constant speed, both steering to collide
  # (hj_reachability's air3d relative dynamics). Solved at unit total speed v_ego + v_agent:
  # the value scales exactly with it; one table per agent type and speed share
  # v_agent / (v_ego + v_agent), linear in between.
  duration: 3.0                # s: the backward reachable tube's horizon (not the plan time base)
  ego_max_turn_rate: 0.6       # rad/s
  ego_mode: min                # min: the ego steers to collide (the paper's game); max: to avoid
  agent_mode: min              # min: the agent steers to collide
  grid: [61, 61, 24]           # cells in x, y, heading difference (periodic)
  speed_shares: [0.0, 0.25, 0.5, 0.75, 1.0]
  # Half-width of the (x, y) grid in horizons of unit-speed travel (> 1: every state from which
  # the players can meet lies inside; beyond it the value is bounded by |p| - (v_ego + v_agent) T).
  extent: 1.3
  # Nominal agent future that each plan step is compared with: the planner's predictor of the
  # reported agent (planner/predictor.yaml).
