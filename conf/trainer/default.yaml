# lightning.pytorch.Trainer arguments shared by every trainer option.
_target_: lightning.pytorch.Trainer
default_root_dir: ${paths.output_dir}
max_epochs: 10
min_epochs: 1
accelerator: cpu
devices: 1
precision: 32-true
check_val_every_n_epoch: 1   # ints only: a float val_check_interval is rejected for streamed data
log_every_n_steps: 10
gradient_clip_val: 1.0
num_sanity_val_steps: 1
deterministic: false
