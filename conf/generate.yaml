# python generate.py generator=synthetic dataset.num_scenes=N dataset.failures_per_scene=K out_dir=DIR
defaults:
  - _self_
  - time: default
  - generator: synthetic
  - planner@planner.predictor: predictor
  - planner@planner.tree: tree
  - planner@planner.rules: rules
  - failure: paper

out_dir: data/synthetic   # relative paths are relative to where you start the command

labels:                     # what the labels see (SPEC 7.2); the planner's own view is always predicted
  futures: predicted        # predicted: every agent's future from the predictors (the paper's Evaluate);
                            # actual: what the agents really did (the synthetic world rolled on with the
                            # ego on the true scene's candidate; real logs: the logged tracks)
  visible_lateral: 2.0      # m; actual, synthetic: an ego farther than this beside an IDM body's path is
                            # not its leader (as the closed loop's episodes.visible_lateral)

dataset:
  name: synthetic
  seed: 0
  num_scenes: 2000          # scenes of the default single set
  failures_per_scene: 25    # K
  set_name: main
  sets: null                # a list of {name, num_scenes, failures_per_scene} replaces the two keys above
  scenes_per_shard: 20
  splits: {train: 0.9, val: 0.05, calib: 0.0, test: 0.05}   # calib: scenes for the conformal threshold only
                            # (never trained on, never used to choose a checkpoint; evaluate.py calibrates there)
  job: 0                    # this job's number ...
  num_jobs: 1               # ... out of this many (shards are dealt round robin)
  progress: true

hydra:
  job:
    chdir: false
  run:
    dir: outputs/generate/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/generate-multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: job${dataset.job}
