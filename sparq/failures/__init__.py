"""Stage 3: perception-failure injection (paper Algorithm 1)."""

from sparq.failures.injection import (
    BRANCH_MISSED_AGENT, BRANCH_NAMES, BRANCH_NO_AGENTS, BRANCH_NOT_NEARBY, F_HEADING, F_LENGTH,
    F_SPEED, F_TYPE, F_VALID, F_WIDTH, F_X, F_Y, FAILURE_DIM, FAILURE_FEATURES, NO_FAILURE_VECTOR, Failure, FailureConfig, FailureLabels, failure_labels, perceived_scene,
    report_state, rule_check_labels, sample_failures,
)

__all__ = ["BRANCH_MISSED_AGENT", "BRANCH_NAMES", "BRANCH_NO_AGENTS", "BRANCH_NOT_NEARBY",
           "FAILURE_DIM", "FAILURE_FEATURES", "F_X", "F_Y", "F_HEADING", "F_SPEED", "F_LENGTH", "F_WIDTH", "F_TYPE",
           "F_VALID", "NO_FAILURE_VECTOR", "Failure", "FailureConfig", "FailureLabels", "failure_labels", "perceived_scene", "report_state",
           "rule_check_labels", "sample_failures"]
