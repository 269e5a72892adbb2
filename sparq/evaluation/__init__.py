"""Stage 8: evaluation: the paper's experiments (Table I, the general safety filter, plan repair),
calibration, figures, and the reachability baselines (``sparq.evaluation.baselines``)."""
