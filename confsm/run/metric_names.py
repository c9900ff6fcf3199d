"""One display name per metric, for every place a metric is shown: the epoch line on the terminal, the summary
a run ends with, the report and `confsm compare` (tests/test_metric_names.py checks them all).

Coverages say which cells they count: "grid" = every cell of the task's confidence grid, "reachable" = the
grid's cells that hold a held-out state. "coverage" = share of those cells with a training sample;
"confidence coverage" = share of them with control C > 0.5. An S-space share says which steps it counts.
"""

from __future__ import annotations

NAMES = {
    "heldout_reach_error": "held-out reaching error",
    "workspace_reach_error": "workspace reaching error",
    "workspace_reach_error_noise_free": "workspace reaching error, observed without noise",
    "heldout_reach_success": "reaching success rate",
    "heldout_prediction_error": "held-out prediction error",
    "heldout_coverage": "reachable coverage",
    "heldout_confidence_coverage": "reachable confidence coverage",
    "visited_coverage": "grid coverage",
    "confidence_coverage": "grid confidence coverage",
    "control_confidence": "mean control confidence",
    "prediction_confidence": "mean prediction confidence",
    "control_confidence_global": "global control confidence",
    "s_space_share": "S-space share of the epoch",
    "s_space_share_run": "S-space share of the run",
    "activeness": "activeness rate",
}
