# @package _global_
# The planner's score as an input; the head predicts the collision robustness against the
# reported agent and composes the reward of the rule hierarchy exactly.
defaults:
  - override /model/head: collision
model:
  features:
    base_score: rules
