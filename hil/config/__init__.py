"""Scenario schema and loader: a leaf module (imports nothing else of the project), so the
controller and the sim target may both import it (DESIGN 3.6)."""
from hil.config.schema import (  # noqa: F401
    ConfigError, Scenario, RobotConfig, BusConfig, RunConfig, ControllerConfig,
    ImpedanceConfig, NricConfig, NominalConfig, SafetyConfig, PlantConfig, DriveConfig,
    FrictionConfig, WorldConfig, ForceProfile, SensorConfig, ControllerView,
    load_scenario, Override, split_key, scenario_yaml, to_plain, scenario_names, scenario_path, controller_view, flatten, period_ns_of, ROBOT_DOF, COMPENSATIONS,
)
