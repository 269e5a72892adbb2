# Ablation: the scene blocks attend over all (element x time) tokens at once, and plans
# cross-attend to all of them.
name: full
scene_layers: 2
plan_layers: 2
decoder_layers: 1
