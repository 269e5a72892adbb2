# The monitor's report of the missed agent (SPEC 7.1, sparq.failures.report): the true state with
# Gaussian errors. Labels always come from the true state; every method reads this report.
model: noisy
position_std: 0.5        # m, per axis
heading_std: 0.1         # rad
speed_std: 0.5           # m/s
size_std: 0.1            # relative error of length and width
miss_prob: 0.1           # an agent was missed and the monitor says nothing
false_report_prob: 0.05  # the monitor reports an agent that is not there (labels: the perceived scene's)
unknown:                 # what the rule checks assume for fields a report leaves out (position model)
  lane_snap_distance: 3.0    # m: the heading of the nearest lane this close, else the ego's heading
  speed_factor: [0.0, 1.1]   # x that lane's speed limit (point check: the middle; Monte-Carlo: uniform)
  off_lane_speed: [0.0, 2.0] # m/s where no lane is near (a pedestrian, a parked car)
  length: [4.0, 5.2]         # m
  width: [1.7, 2.0]          # m
