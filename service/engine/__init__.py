"""The pure detection engine: Algorithm 1 and its thresholds (numpy only, no I/O)."""

from .batch import prefetch, step_batch
from .detector import (
    BUDGET,
    TESTS,
    DetectorConfig,
    DetectorError,
    DetectorParams,
    Phase,
    Step,
    StepFailed,
    StreamDetector,
)
from .thresholds import ThresholdError, chi2_threshold, exact_threshold, threshold

__all__ = [
    "BUDGET",
    "TESTS",
    "DetectorParams",
    "DetectorConfig",
    "DetectorError",
    "Phase",
    "Step",
    "StepFailed",
    "StreamDetector",
    "ThresholdError",
    "chi2_threshold",
    "exact_threshold",
    "prefetch",
    "step_batch",
    "threshold",
]
