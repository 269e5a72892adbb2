# One number: the collision robustness (m) of the plan against the reported agent. The reward is
# composed exactly from it and the planner's robustness of the seven rules on the perceived scene
# (collision robustness min(perceived, predicted)); classes by the thresholds that labelled the
# data. Needs the planner's score as an input (model.features.base_score=rules).
name: collision
safe_above: ${planner.rules.classes.safe_above}
critical_below: ${planner.rules.classes.critical_below}
reward_base: ${planner.rules.reward.base}
collision_scale: ${planner.rules.reward.scales.collision}
robustness_clip: ${planner.rules.clip}
robustness_scale: 2.0      # m: the loss is on robustness errors in these units
huber_delta: 0.5           # m
margin_temperature: 0.25   # m: width of the soft collision step of the class scores (AUROC)
temperature: 5.0           # reward points: width of the soft class thresholds
class_weights: [1.0, 1.0, 1.0]
