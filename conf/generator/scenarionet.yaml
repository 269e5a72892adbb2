# Real driving logs in ScenarioNet format (SPEC 3.2): nuPlan, nuScenes, Waymo, Argoverse 2, ...
# converted with ScenarioNet's converters (docs/data.md). Every number of the loader lives here.
#   python generate.py generator=scenarionet generator.paths=[/data/nuplan_sn] dataset.name=nuplan
_target_: sparq.scenes.scenarionet.ScenarioNetSource

paths: []                  # files, directories (searched with file_pattern) or glob patterns
file_pattern: "**/sd_*.pkl"  # scenario files inside a directory (ScenarioNet names them sd_*.pkl)
maps: []                   # keep only logs whose metadata.map is listed (e.g. nuPlan's
                           # us-nv-las-vegas-strip); empty: every log
dt: ${time.dt}                    # s, scene step; logs at another rate are resampled to it
history: ${time.history}                # steps of history in a scene (t0 is the last)
horizon: ${time.horizon}                # plan steps after t0; light states and the logged future cover t0 + these
stride: 5                  # steps between the t0 of consecutive scenes cut from one log (0.5 s)
min_future: 20             # logged ego steps after t0 a scene needs (route derivation); scenes
                           # with fewer than `horizon` steps have a partial logged future (NaN tail)
min_route_length: 20.0     # m of route ahead of the ego at t0; shorter routes are extended along
                           # the straightest successors, scenes where that fails are skipped
shuffle: true              # scenes(seed) visits logs, and scenes within a log, in a seeded order
cache_logs: 8              # converted logs kept in memory (least recently used are dropped)
resample_tolerance: 0.002  # s; a log whose step differs from dt by more than this is resampled
logged_min_speed: 0.5      # m/s; below it the logged plan's curvature is 0 (a standing car's
                           # heading jitter is not steering)

agents:
  radius: 150.0            # m; agents farther than this from the ego (at their last valid
                           # history step) are left out of the scene
  max_speed: 60.0          # m/s; valid steps faster than this are tracking glitches -> invalid
  max_size: 25.0           # m; valid steps with a longer/wider box are glitches -> invalid
  repair_end_velocity: true  # a zero velocity on the last valid step of a moving track (an
                           # artefact of the nuScenes converter) is replaced by the previous one
  swap_wide_vehicles: true  # vehicle tracks wider than long have length and width swapped (the
                           # nuScenes converter stores its ego as 1.73 m long and 4.08 m wide)
  other_type: 3            # type of ScenarioNet object types not listed below (3 = static)
  types:                   # ScenarioNet object type -> 0 vehicle, 1 pedestrian, 2 cyclist, 3 static
    VEHICLE: 0
    PEDESTRIAN: 1
    CYCLIST: 2
    TRAFFIC_CONE: 3
    TRAFFIC_BARRIER: 3
    TRAFFIC_OBJECT: 3
    OTHER: 3

map:
  lane_spacing: 1.0        # m, largest distance between resampled centerline points (<= 1)
  line_spacing: 1.0        # m, road lines and edges resampled to this spacing (null: as logged, ~0.5 m):
                           # the synthetic maps' density, so that a road chunk covers the same length
  min_lane_length: 0.1     # m; shorter lanes are dropped (their links are bridged)
  lane_types: [LANE_SURFACE_STREET, LANE_SURFACE_UNSTRUCTURE, LANE_FREEWAY]  # bike lanes left out
  connector_types: [LANE_SURFACE_UNSTRUCTURE]  # lane types that are intersection connectors
  connector_if_interpolating: true  # Waymo: `interpolating` lanes are intersection connectors
  connector_if_no_polygon: true     # nuScenes: lanes without a polygon, in a log whose other
                                    # lanes have one, are lane connectors
  default_lane_width: 3.5  # m, lanes without width information (and no linked lane with one)
  min_lane_width: 2.5      # m, widths from the log are clipped to [min, max]
  max_lane_width: 5.0      # m
  width_probe: 6.0         # m, half-length of the lateral probes that measure polygon widths
  default_speed_limit: 13.89  # m/s (50 km/h) where the log gives none
  max_speed_limit: 40.0    # m/s; larger logged limits are treated as missing
  speed_limit_ignore_datasets: [nuscenes]  # the nuScenes converter writes a placeholder
                           # 100 km/h on lane connectors, not a limit from the map
  lane_polygons_as_areas: true  # lane polygons (nuScenes, nuPlan) join the drivable area
  area_types: [DRIVEWAY]   # polygon features that join the drivable area
  road_edge_id_prefixes: ["boundary_"]  # nuScenes/nuPlan converters store the drivable-area
                           # outline as white solid lines with these ids: they are road edges
  connectivity: auto       # successors/predecessors: log | infer | auto (log when any lane has
                           # entry/exit lanes, else inferred from geometry)
  connect_distance: 0.5    # m, end of A to start of B for "B succeeds A" (inferred)
  connect_heading: 0.7853981633974483  # rad, heading change at the joint (inferred)
  neighbours: auto         # left/right neighbours: log | infer | auto (as connectivity)
  neighbour_heading: 0.35  # rad, largest heading difference of neighbour lanes (inferred)
  neighbour_min_offset: 0.6  # x mean width of the two lanes: lateral offset range of a
  neighbour_max_offset: 1.5  # neighbour at the lane's midpoint (inferred)

lights:
  states:                  # ScenarioNet light state -> 0 unknown, 1 green, 2 yellow, 3 red
    LANE_STATE_UNKNOWN: 0
    LANE_STATE_ARROW_STOP: 3
    LANE_STATE_ARROW_CAUTION: 2
    LANE_STATE_ARROW_GO: 1
    LANE_STATE_STOP: 3
    LANE_STATE_CAUTION: 2
    LANE_STATE_GO: 1
    LANE_STATE_FLASHING_STOP: 0     # acts as a stop sign (stop, then go): not enforced
    LANE_STATE_FLASHING_CAUTION: 2
    TRAFFIC_LIGHT_UNKNOWN: 0
    TRAFFIC_LIGHT_GREEN: 1
    TRAFFIC_LIGHT_YELLOW: 2
    TRAFFIC_LIGHT_RED: 3

route:
  match_steps: 100         # logged ego steps after t0 map-matched to find the lanes it drove
                           # (beyond the horizon: a slow ego may not leave overlapping lanes in 5 s)
  match_max_offset: null   # m, lateral offset for map-matching the logged future (null: half
                           # the lane width)
  match_max_heading_error: 0.7853981633974483  # rad
  fallback_max_offset: 3.0 # m, second, looser matching pass when nothing matched
  max_gap_lanes: 2         # unmatched lanes a route may cross between two matched ones
  max_search_nodes: 5000   # lane chains examined per scene at most
  max_backfill_lanes: 3    # predecessors prepended so that the route starts behind the ego
  max_extend_lanes: 30     # successors appended to reach min_route_length
  max_ego_offset: 5.0      # m; scenes whose ego is farther from its route at t0 are skipped
