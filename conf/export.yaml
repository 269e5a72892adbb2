# python export.py ckpt_path=... out_dir=... [data_dir=...]: a Lightning checkpoint -> a monitor
# bundle (model.pt2, model.onnx, monitor.json); see sparq/monitor/bundle.py.
defaults:
  - _self_
  - paths: default
  - hydra: default

task_name: export
ckpt_path: ???             # a SparqModule checkpoint (.ckpt)
out_dir: ???               # the bundle folder: absent, empty or an earlier bundle (replaced atomically);
                           # any other folder, the project, its parents and the checkpoint's folder are refused
data_dir: null             # the training dataset: hashes its manifest, parity on its test split, its dt

export:
  parity_split: test       # split whose samples check pt2 and ONNX against eager (every plan)
  parity_samples: 200      # at most this many samples of it (one per scene first)
  parity_tolerance: 1.0e-4 # max |probability difference|; any class difference also refuses the export
  scene_dt: 0.1            # s; used when data_dir is not given (else the dataset's generator dt)
  opset: null              # ONNX opset (null: the exporter's default)
