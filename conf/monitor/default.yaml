# The runtime monitor (sparq.monitor.SparqMonitor): which backend runs the network and how.
backend: eager          # eager (PyTorch), pt2 (torch.export program) or onnx (onnxruntime)
threads: 2              # intra-op threads of the backend (torch.set_num_threads / onnxruntime)
onnx_graph_optimization: all   # onnxruntime graph optimisation: disabled, basic, extended or all
verify_bundle: true     # check the bundle's file hashes and weights against monitor.json at load
# Only used when loading a Lightning .ckpt directly (a bundle records these in monitor.json):
scene_dt: 0.1           # s: the time step of the scenes the model was trained on
