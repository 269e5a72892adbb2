# python simulate.py [key=value ...]   (docs/closed_loop.md)
# Closed loop: episodes in which the ego drives with the receding-horizon planner (trajectory
# tree + rule hierarchy on the perceived scene), perception misses an agent that matters for a
# while, and each arm reacts (or not) to the perception monitor's report. Every arm runs on the
# same episodes and seeds; tables and figures land in the run directory.
defaults:
  - _self_
  - time: default
  - generator: synthetic
  - planner@planner.predictor: predictor
  - planner@planner.tree: tree
  - planner@planner.rules: rules
  - failure: paper          # the anchor weights that choose the missed agent (sparq.failures)
  - baseline: default       # reachability tables (conf/baseline)
  - paths: default
  - hydra: default

task_name: simulate         # run directory: outputs/simulate/runs/<time>
out_dir: ${paths.output_dir}
resume: false               # out_dir already holds a simulate run (its simulate_config.yaml): false refuses it;
                            # true goes on with that run there, if its recorded config equals this one (out_dir,
                            # workers and monitor.threads aside): the chunks it finished (out_dir/chunks) are
                            # kept, the other episodes run, then every output is written again
ckpt: null                  # SPARQ checkpoint (.ckpt) or exported bundle; needed by the sparq arm

episodes:
  source: synthetic         # synthetic (reactive IDM traffic) | scenarionet (non-reactive log replay)
  count: 100                # episodes per arm
  seed: 0                   # episode i uses the synthetic scene derive_seed(seed, i) (or log scene i)
  duration: 9.0             # s of driving per episode (8-10 s; a log may end earlier)
  replan_interval: 0.5      # s between replans; the ego follows the chosen plan in between
  visible_lateral: 2.0      # m; an ego farther than this beside its own path is no IDM leader
  max_redraws: 5            # scenes without an agent to miss are skipped (next seed), at most this often
  scenarionet_paths: ["${paths.root_dir}/../shared/data/scenarionet"]   # logs for source=scenarionet

perception_failure:         # the missed agent: when, how long, and what the monitor reports
  onset: 0.0                # s after the episode start when perception loses the agent
  duration: [1.0, 5.0]      # s it stays missed, drawn uniformly per episode
  matters_only: true        # draw (anchor weights) only among agents whose absence makes the planner's
                            # candidate truly not Safe (none such: among all); false: among all
                            # what the monitor reports: failure.report (failure/report=exact|noisy|position,
                            # the report models of the datasets; false reports are not simulated)

arms:                       # run in this order; perfect and no_monitor are needed by the metrics
  perfect: true             # perfect perception (the reference for progress and false interventions)
  no_monitor: true          # failure, the planner alone
  sparq: true               # failure + SPARQ's classes and the repair rule
  baselines: [frt3d, frt4d, game]   # failure + each reachability baseline, same repair rule
  brake_on_report: true     # failure + the comfortable-stop plan whenever a report arrives
  rule_check: true          # failure + the repair rule on the rule check on the (noisy) report:
                            # the perceived scene plus the reported agent, SPARQ's input
  mc_rule_check: true       # failure + the repair rule on the Monte-Carlo rule check (mc_rule_check below)
  oracle: true              # failure + the repair rule on the labels of the perceived scene plus the missed
                            # agent at its true state on its true future (no report needed: an upper bound)

base_planner:               # the planner every arm drives with (docs/closed_loop.md, "The base planner")
  emergency_deceleration: 6.0   # m/s^2: the tree gets an emergency-stop plan at the vehicle's braking limit
                                # (planner.tree.max_longitudinal_acceleration); 0: the datasets' tree, without it
  clearance_margin: 0.5     # m: the candidate is the best plan among those that keep this far from every agent
                            # and satisfy the same rules as the best (a margin in the choice, not in the labels); 0: the best

mc_rule_check:              # the Monte-Carlo rule check arm: draws agents from the report model given the report
  draws: 64                 # K
  quantile: null            # null: a plan's class is the worst over the draws
  seed: 0                   # draws seeded per episode and replan

monitor:
  backend: eager
  threads: 1                # per worker process

metrics:
  ttc_horizon: 3.0          # s; time to collision under constant velocities, looked ahead this far
  ttc_bound: 0.95           # s; nuPlan's time-to-collision bound
  jerk_bound: 4.13          # m/s^3; nuPlan's longitudinal jerk comfort bound
  making_progress: 0.2      # share of the perfect-perception progress below which an episode fails
  score_weights:            # nuPlan-style weighted sub-scores (docs/closed_loop.md)
    ttc: 5.0
    progress: 5.0
    speed_limit: 4.0
    comfort: 2.0
  replicates: 1000          # bootstrap resamples of the episodes for the 95 % intervals
  confidence: 0.95
  seed: 0

workers: 2                  # processes running episodes (1: in this process)
chunk: 4                    # episodes handed to a worker at a time

figures:
  filmstrip: true
  episode: null             # episode drawn, 0..episodes.count-1 (null: the first where SPARQ and no_monitor
                            # differ most)
  frames: 5
  out: ${out_dir}/filmstrip.png
