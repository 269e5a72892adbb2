# @package _global_
# Hyper-parameter search with Optuna (TPE), maximising val/f1_macro:
#   python train.py +experiment=quickstart +hparams_search=optuna
# The sweeper plugin (hydra-optuna-sweeper 1.3.0, optuna<3) comes with the dev extras (make setup)
# (with persistent storage also "sqlalchemy<2" and an older alembic).
defaults:
  - override /hydra/sweeper: optuna

optimized_metric: val/f1_macro

hydra:
  mode: MULTIRUN
  sweeper:
    storage: null          # e.g. sqlite:///optuna.db to resume a study (needs sqlalchemy<2)
    study_name: sparq
    n_jobs: 1
    direction: maximize
    n_trials: 20
    sampler:
      _target_: optuna.samplers.TPESampler
      seed: 1234
      n_startup_trials: 8
    params:
      model.optimizer.lr: tag(log, interval(1e-4, 3e-3))
      model.net.d_model: choice(32, 64, 128)
      model.backbone.plan_layers: choice(1, 2)
      data.plans_per_sample: choice(16, 32, 64)
      model.head.label_smoothing: interval(0.0, 0.1)
