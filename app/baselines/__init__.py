"""The comparison baselines (kiss-icp, KISS-SLAM, a small_gicp odometry), by name: see
:mod:`flockmap.baselines.registry` (``baseline_names``, ``installed_baselines``,
``parse_baselines``, ``run_baseline``). Importing this package loads none of them."""

from flockmap.baselines.registry import (
    BASELINES,
    DEFAULT_BASELINES,
    BaselineError,
    BaselineRun,
    baseline_names,
    installed_baselines,
    parse_baselines,
    run_baseline,
)

__all__ = ["BASELINES", "DEFAULT_BASELINES", "BaselineError", "BaselineRun", "baseline_names",
           "installed_baselines", "parse_baselines", "run_baseline"]
