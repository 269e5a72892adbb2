# python train.py [+experiment=NAME] [+debug=NAME] [+hparams_search=NAME] [key=value ...]
# experiment, debug and hparams_search are optional groups, NOT in the defaults list: select
# them with a leading "+" (later entries override earlier ones).
defaults:
  - _self_
  - time: default
  - planner@planner.rules: rules   # the class thresholds the regression head uses
  - data: default
  - model: default
  - trainer: cpu
  - logger: wandb          # wandb (offline) + csv; logger=csv for csv only
  - callbacks: default
  - paths: default
  - hydra: default

task_name: train           # names the output folder outputs/<task_name>/...
tags: [dev]
seed: 0
train: true
test: true                 # test the best checkpoint after fitting
ckpt_path: null            # resume from a checkpoint (e.g. .../checkpoints/last.ckpt)
compile: false             # torch.compile the model before fitting (GPU; on this CPU it compiles for minutes and is no faster)
optimized_metric: val/f1_macro   # returned by train() for sweepers; also the checkpoint monitor
