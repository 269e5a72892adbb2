model_checkpoint:          # the best checkpoint on the optimised metric (keep this one first)
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: epoch_{epoch:03d}
  monitor: ${optimized_metric}
  mode: max
  save_top_k: 1
  save_last: false
  auto_insert_metric_name: false

last_checkpoint:           # last.ckpt after every epoch, for resuming (ckpt_path=.../last.ckpt); Lightning's
  _target_: lightning.pytorch.callbacks.ModelCheckpoint   # save_last only refreshes it when the best improves
  dirpath: ${paths.output_dir}/checkpoints
  filename: last
  monitor: null
  save_top_k: 1
  every_n_epochs: 1
  enable_version_counter: false

early_stopping:
  _target_: lightning.pytorch.callbacks.EarlyStopping
  monitor: ${optimized_metric}
  mode: max
  patience: 5
  min_delta: 0.0

lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step

progress_bar:
  _target_: lightning.pytorch.callbacks.TQDMProgressBar
  refresh_rate: 10

plot_scenes:               # validation scenes, plans coloured by predicted | true class
  _target_: callbacks.PlotValidationScenes
  out_dir: ${paths.output_dir}/plots
  num_scenes: 4
  every_n_epochs: 1

checkpoint_artifacts:      # best + last checkpoint as a wandb artifact (works offline)
  _target_: callbacks.WandbCheckpointArtifacts

data_throughput:           # per-rank batches, samples/s and data-wait share per epoch
  _target_: callbacks.DataThroughput
  out_dir: ${paths.output_dir}

export_bundle:             # the best checkpoint -> a runtime monitor bundle at the end of fitting (off by default)
  _target_: callbacks.ExportMonitorBundle
  out_dir: ${paths.output_dir}/bundle
  enabled: false
  parity_split: test
  parity_samples: 200
  parity_tolerance: 1.0e-4
  scene_dt: ${time.dt}
