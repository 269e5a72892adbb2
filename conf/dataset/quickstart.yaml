# @package dataset
# A small dataset for the quickstart experiment and the demo.
name: quickstart
num_scenes: 400
failures_per_scene: 25
scenes_per_shard: 20
