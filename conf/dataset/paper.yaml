# @package dataset
# The paper's two sets: 60 000 scenes x 25 failures + 60 000 scenes x 1 failure = 1.56 M samples.
name: paper
scenes_per_shard: 100
sets:
  - {name: multi, num_scenes: 60000, failures_per_scene: 25}
  - {name: single, num_scenes: 60000, failures_per_scene: 1}
