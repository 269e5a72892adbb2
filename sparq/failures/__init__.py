"""Stage 3: perception-failure injection (paper Algorithm 1)."""

from sparq.failures.injection import (
    BRANCH_MISSED_AGENT, BRANCH_NAMES, BRANCH_NO_AGENTS, BRANCH_NOT_NEARBY, FAILURE_FEATURES,
    NO_FAILURE_VECTOR, Failure, FailureConfig, sample_failures,
)

__all__ = ["BRANCH_MISSED_AGENT", "BRANCH_NAMES", "BRANCH_NO_AGENTS", "BRANCH_NOT_NEARBY",
           "FAILURE_FEATURES", "NO_FAILURE_VECTOR", "Failure", "FailureConfig", "sample_failures"]
