# @package _global_
# The planner's score of every plan as an input (features.base_score=rules), the classification head.
defaults:
  - override /model/head: classification
model:
  features:
    base_score: rules
