"""Stage 3: perception-failure injection (paper Algorithm 1) and the monitor's report of it."""

from sparq.failures.injection import (
    BRANCH_FALSE_REPORT, BRANCH_MISSED_AGENT, BRANCH_NAMES, BRANCH_NO_AGENTS, BRANCH_NOT_NEARBY, F_HEADING,
    F_LENGTH, F_SPEED, F_TYPE, F_VALID, F_WIDTH, F_X, F_Y, FAILURE_DIM, FAILURE_FEATURES, NO_FAILURE_VECTOR,
    Failure, FailureConfig, FailureLabels, failure_labels, perceived_scene, sample_failures,
)
from sparq.failures.report import (
    NO_REPORT, R_SIZE_VALID, R_VELOCITY_VALID, REPORT_DIM, REPORT_FEATURES, REPORT_GROUPS, REPORT_MODELS,
    MonteCarloConfig, ReportConfig, UnknownFieldsConfig, as_report, complete_report, draw_report, draw_reports, exact_report,
    monte_carlo_rule_check, report_state, report_states, rule_check_labels,
)

__all__ = ["BRANCH_FALSE_REPORT", "BRANCH_MISSED_AGENT", "BRANCH_NAMES", "BRANCH_NO_AGENTS", "BRANCH_NOT_NEARBY",
           "FAILURE_DIM", "FAILURE_FEATURES", "F_X", "F_Y", "F_HEADING", "F_SPEED", "F_LENGTH", "F_WIDTH", "F_TYPE",
           "F_VALID", "NO_FAILURE_VECTOR", "Failure", "FailureConfig", "FailureLabels", "failure_labels",
           "perceived_scene", "sample_failures",
           "NO_REPORT", "R_SIZE_VALID", "R_VELOCITY_VALID", "REPORT_DIM", "REPORT_FEATURES", "REPORT_GROUPS",
           "REPORT_MODELS", "MonteCarloConfig", "ReportConfig", "UnknownFieldsConfig", "as_report", "complete_report",
           "draw_report",
           "draw_reports", "exact_report", "monte_carlo_rule_check", "report_state", "report_states",
           "rule_check_labels"]
