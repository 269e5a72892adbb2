# @package _global_
# The planner's score as an input; the head predicts the reported agent's effect and composes it
# with the perceived class (never less severe).
defaults:
  - override /model/head: effect
model:
  features:
    base_score: rules
