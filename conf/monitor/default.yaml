# The runtime monitor (sparq.monitor.SparqMonitor): which backend runs the network and how.
backend: eager          # eager (PyTorch), pt2 (torch.export program) or onnx (onnxruntime)
threads: 2              # intra-op threads of the backend (torch.set_num_threads / onnxruntime)
onnx_graph_optimization: all   # onnxruntime graph optimisation: disabled, basic, extended or all
verify_bundle: true     # check monitor.json's digest, the files' hashes and that the network reproduces
                        # the outputs recorded at export (reference.npz) at load
# Only used when loading a Lightning .ckpt directly (a bundle records these in monitor.json):
scene_dt: 0.1           # s: the time step of the scenes the model was trained on
# Physical bounds of a monitor report (x, y, heading, speed, length, width, type, valid): a report
# outside them is refused, naming the field and the bound, instead of being scored as if it meant
# something. valid must be exactly 0 (no report) or 1; type an integer agent type.
report:
  max_distance: 150.0   # m: reported position's distance from the ego at t0 (the model keeps agents
                        # within features.agent_radius, 100 m by default)
  max_speed: 80.0       # m/s: the scene model's bound on any agent's speed
  min_size: 0.1         # m: smallest length or width
  max_size: 30.0        # m: the scene model's bound on an agent's length or width
