# Predicts the reward R (SPEC 6.2); classes by SPEC 6.3 with the thresholds that labelled the data
# (conf/planner/rules.yaml): Safe R > safe_above, Critical R < critical_below, else Risky.
name: regression
safe_above: ${planner.rules.classes.safe_above}
critical_below: ${planner.rules.classes.critical_below}
reward_offset: 128.0     # the network predicts (R - reward_offset) / reward_scale
reward_scale: 128.0
huber_delta: 0.1         # in normalised units (0.1 = 12.8 reward points)
temperature: 5.0         # reward points; width of the soft class scores used for AUROC
class_weights: [1.0, 1.0, 1.0]   # per-plan loss weight by true class
