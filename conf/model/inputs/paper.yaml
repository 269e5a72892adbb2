# @package _global_
# The paper's network: scene, report and plan geometry only; the classification head.
defaults:
  - override /model/head: classification
model:
  features:
    base_score: none
