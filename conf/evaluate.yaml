# python evaluate.py ckpt=PATH data.dir=DIR [key=value ...]   (docs/evaluation.md)
# Table I, the general safety filter, plan repair, the conformal Critical threshold and the
# figures for one SPARQ checkpoint on one dataset split; everything lands in the run directory.
defaults:
  - _self_
  - time: default
  - baseline: default      # reachability tables: bounds, grids, horizons, cache (conf/baseline)
  - paths: default
  - hydra: default

task_name: evaluate        # run directory: outputs/evaluate/runs/<time>
ckpt: ???                  # SPARQ checkpoint (train.py writes outputs/<task>/runs/<time>/checkpoints/*.ckpt)
out_dir: ${paths.output_dir}

data:
  dir: ${paths.data_dir}/quickstart   # a dataset written by generate.py (has manifest.json)
  split: test                         # the split every method is scored on
  calibration_split: calib            # the conformal threshold is calibrated here (null: skip): scenes used
                                      # neither for training nor for choosing the checkpoint (generate.py
                                      # dataset.splits.calib); must differ from split and from selection_split:
                                      # the guarantee needs calibration scenes exchangeable with the test scenes
  selection_split: val                # the split of this dataset that chose the checkpoint (train.py keeps the
                                      # best epoch on val); null when the checkpoint was trained on another dataset
  allow_calibration_on_evaluated_split: false  # true: calibrate on split anyway (logged, and stated in
                                      # metrics.json and table1.md); for debugging only
  allow_calibration_on_selection_split: false  # true: calibrate on selection_split anyway (the same way stated)
  max_scenes: null                    # only the first N >= 1 scene groups of the split (null: all)
  max_calibration_scenes: null        # the same for the calibration split
  failures_per_scene: null            # only the first K >= 1 failures of each scene (null: all)

sparq:
  scorer: monitor          # monitor: through sparq.monitor.SparqMonitor (what is deployed); checkpoint: the
                           # Lightning checkpoint scored sample by sample (same features and network)
  folds: null              # leave-one-log-out: a JSON file {"by_log": {log_id: checkpoint}}; each sample is scored
                           # by the checkpoint trained without its log (ckpt is then not used; docs/data.md,
                           # "Real logs mixed into training")

methods:                   # Table I rows, in this order
  sparq: true              # SPARQ through the runtime scorer
  baselines: [frt3d, frt4d, game]  # reachability baselines by name: frt3d, frt4d, game (sparq.evaluation.baselines)
  rule_check: true         # the rule hierarchy on the perceived scene plus the reported agent (SPEC 11)
  monte_carlo:             # the rule check on K agents drawn from the dataset's report model given the report
    draws: [4, 16]         # one row per K ([]: none); benchmarks/bench_rule_check.py times K = 1, 4, 16, 64
    quantile: null         # null: a plan's class is the worst over the draws; q in [0, 1]: that quantile
    seed: 0                # draws seeded per sample key: a rerun gives the same classes
  ignore_monitor: true     # the labels of the perceived scene (no monitor)
  always_critical: true    # every plan Critical

runtime:
  threads: 2               # torch threads (the runtime target is 2 CPU threads)
  warmup: 3                # first calls per method left out of the runtime (compilation, caches)

metrics:
  replicates: 1000         # bootstrap resamples for the intervals
  auroc_replicates: 200    # resamples for the AUROC interval (each costs a pass over the plans)
  confidence: 0.95
  seed: 0
  cluster: scene           # bootstrap unit: scene, or log (real logs: the scenes of a log overlap in time)

conformal:
  alpha: 0.05              # target: Critical plans missed in at most alpha of the scenes
  mode: all_critical       # all_critical (every Critical plan of a scene) or scene_recall (mean per-scene miss rate)
  draws: 1                 # > 1: also split the calibration scenes into this many disjoint draws, calibrate on
                           # each and report the test coverage's mean, spread and range over the draws

calibration:
  bins: 10                 # reliability-diagram bins of P(Critical)

figures:
  enabled: true
  repair_examples: 2       # plan-repair figures (paper Fig. 6a-d)
  repair_pool: 200         # candidate samples kept in memory to choose them from
  heatmap:                 # P(Critical) of the candidate over report positions (Fig. 6e)
    half_width: 40.0       # m around the ego
    step: 2.5              # m
