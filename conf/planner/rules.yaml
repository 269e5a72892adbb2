# Rule hierarchy (SPEC section 6): robustness of the seven rules, the rank-preserving reward and
# the Safe / Risky / Critical classes. Units: m, s, m/s, rad.

# Every robustness is clipped to [-clip, +clip] in its own unit; the clip is part of the
# definition (the fast and the reference implementation agree on the clipped values).
clip: 10.0

collision:
  # A contact in which a following agent runs into the ego from behind does not count (nuPlan
  # at-fault style): at the first contact the agent's centre is behind the ego's rear edge in the
  # ego frame, the headings differ by less than rear_end_max_heading_diff and the agent is in the
  # ego's path (|lateral offset of its centre in the ego frame| <= rear_end_max_lateral_offset).
  # A cut-in (the ego moves sideways in front of a faster agent from behind) counts.
  ignore_rear_end: true
  rear_end_max_heading_diff: 0.7853981633974483  # rad (pi / 4)
  # m; about half a lane's slack around a car (3.5-3.7 m lane, ~1.9 m car): a follower in the
  # ego's lane is within it, an agent in the neighbouring lane (~3.5 m beside) is far outside.
  rear_end_max_lateral_offset: 1.0
  # Rounding guard of the fast path: a step is skipped only when its lower bound on the box
  # distance exceeds the best upper bound by more than this (it never changes the result).
  prune_slack: 1.0e-9        # m

offroad:
  raster_resolution: 0.25    # m per cell of the drivable-area signed-distance raster
  # m of raster around the plans' footprints (>= clip: every margin read is that of the whole
  # map; two cells for the bilinear look-up are added on top)
  raster_margin: 10.0
  # m; a cell is on the road when its centre lies in the union of lane strips and areas or
  # within raster_pad of it. Strips built from ~1 m chords of neighbouring (e.g. concentric) lane
  # boundaries, and real-log lanes digitised separately, leave slivers (sub-mm on synthetic
  # curves, up to ~2 cm in real logs) that would otherwise become whole off-road cells and fake
  # boundaries; 2 cm closes slivers up to 4 cm and moves the boundary by 2 cm (the raster's own
  # error is up to half a cell, 12.5 cm).
  raster_pad: 0.02

traffic_light:
  # Yellow is treated like green (not enforced) unless yellow_is_red; unknown is never enforced.
  yellow_is_red: false

speed_limit:
  tolerance: 0.5             # m/s allowed above the limit of the route lane under the ego

progression:
  factor: 0.25               # required distance = factor * speed limit (route lane at t0) * horizon
  # This rule's own clip bound (m; null: the global clip). With the global 10 m, progress beyond
  # the required distance + 10 m earned nothing, so the candidate (highest reward) crawled at
  # ~half the speed limit and a missed car ahead rarely mattered; 40 m keeps rewarding progress
  # up to about the speed limit (a 13.9 m/s lane: required 17 m + 40 m in 5 s = 11.5 m/s).
  clip: 40.0

route:
  centerline_tolerance: 1.0  # m of lateral distance to the route centerline allowed
  alignment_tolerance: 0.25  # rad of heading difference to the route centerline allowed
  alignment_min_speed: 1.0   # m/s; steps at or below this speed are not checked for alignment
  extension: 200.0           # m, the route polyline is extended straight beyond both ends
  extension_spacing: 1.0     # m between the extension's vertices
  # m, grid cell of the exact route projection (speed only; the result does not depend on it)
  projection_cell: 2.0

reward:
  # R = sum_i base^(8-i) 1[rho_i > 0] + (1/7) sum_i tanh(scale_i rho_i), i = 1..7.
  # base 2 gives weights 128 ... 2 and R in (-1, 255); the Veer et al. reference code uses 2.01.
  base: 2.0
  scales:                    # s_i, per unit of each rule's robustness
    collision: 1.0           # 1/m
    offroad: 1.0             # 1/m
    traffic_light: 0.5       # 1/m
    # speed_limit saturates within ~0.5 m/s under the limit and progression rewards progress over
    # its whole clip window (progression.clip = 40 m: tanh(0.05 * 40) = 0.96), so the candidate
    # (highest reward) drives on instead of crawling.
    speed_limit: 5.0         # s/m
    progression: 0.05        # 1/m
    route_centerline_distance: 1.0   # 1/m
    route_alignment: 4.0     # 1/rad

classes:
  safe_above: 225.0          # Safe: R > safe_above
  critical_below: 150.0      # Critical: R < critical_below; Risky in between (inclusive)
