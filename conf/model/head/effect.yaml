# 3 logits of the class of the reported agent's effect, composed with the planner's perceived
# class as max(perceived, effect): never less severe than the perceived one. Needs the planner's
# score as an input (model.features.base_score=rules).
name: effect
class_weights: [1.0, 1.0, 1.0]   # Safe, Risky, Critical
label_smoothing: 0.0
floor: 1.0e-6            # probability of a class the composition rules out (the loss stays finite)
