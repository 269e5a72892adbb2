# The time base of scenes, plans and model inputs, written once: every other config refers to it
# (${time.dt}, ${time.history}, ${time.horizon}).
dt: 0.1          # s per step of scenes, plans and predictions
history: 11      # steps of history in a scene, t0 the last (1.0 s)
horizon: 50      # plan steps after t0 (5 s; the tree's num_stages x stage_duration must cover it)
