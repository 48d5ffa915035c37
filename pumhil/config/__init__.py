"""Configuration: every input file validated into typed objects once, at the edge.

``stage`` holds the stage config and experiment types and their loaders, ``schema`` the
dataclass validation, ``inputs`` the strict, bounded YAML reader, ``docgen`` the README's
reference tables. The names the rest of pumhil uses are re-exported here.
"""

from pumhil.config.stage import (
    DEFAULT_STAGE,
    EXPERIMENTS_DIR,
    PACKAGE_ROOT,
    REPO_CONFIGS,
    TRAJECTORY_KINDS,
    Axes,
    AxisConfig,
    BusConfig,
    ControllersConfig,
    Experiment,
    Limits,
    LoopConfig,
    SafetyConfig,
    SimulationConfig,
    StageConfig,
    experiment_path,
    list_experiments,
    load_experiment,
    load_stage,
)

__all__ = ["DEFAULT_STAGE", "EXPERIMENTS_DIR", "PACKAGE_ROOT", "REPO_CONFIGS", "TRAJECTORY_KINDS",
           "AxisConfig", "Axes", "BusConfig", "ControllersConfig", "Experiment", "Limits",
           "LoopConfig", "SafetyConfig", "SimulationConfig", "StageConfig", "experiment_path",
           "list_experiments", "load_experiment", "load_stage"]
