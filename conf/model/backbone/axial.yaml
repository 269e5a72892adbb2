# Paper default: multi-axial attention (time steps, then elements) in the scene encoder; plans
# cross-attend to one token per scene element.
name: axial
scene_layers: 2
plan_layers: 2
decoder_layers: 1
