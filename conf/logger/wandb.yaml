# wandb in offline mode (no account, no network; upload later with `wandb sync DIR/wandb/offline-run-*`),
# plus the CSV logger. Each job (also each multirun job) is its own run in its own output folder.
defaults:
  - csv

wandb:
  _target_: lightning.pytorch.loggers.wandb.WandbLogger
  project: sparq
  save_dir: ${paths.output_dir}
  offline: true
  log_model: false     # with offline: true it is rejected; callbacks.checkpoint_artifacts logs them
  name: null
  group: ${task_name}
  tags: ${tags}
  job_type: train
  prefix: ""
