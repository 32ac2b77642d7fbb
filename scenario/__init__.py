"""The scenario: one YAML file for every process (DESIGN 3.6), its schema and loader
(:mod:`scenario.schema`), the one YAML loader with line numbers that scenario and sweep
files share (:mod:`scenario.yamlfile`), the shipped scenarios and robots, and the one
construction of a robot's Pinocchio model from its URDF (:mod:`scenario.robot_model`,
imported on its own: this package itself stays light, without numpy or Pinocchio).

A leaf: it imports nothing of the project, so that the controller, the sim target, the
``hil`` CLI and the benchmarks all may import it."""
from scenario.schema import (  # noqa: F401
    COMPENSATIONS, ROBOT_DOF, SCENARIO_DIR, BusConfig, ControllerConfig, ControllerView, DriveConfig,
    ForceProfile, FrictionConfig, ImpedanceConfig, NominalConfig, NricConfig, Override, PlantConfig,
    RobotConfig, RunConfig, SafetyConfig, Scenario, SensorConfig, WorldConfig, controller_view,
    default_urdf, flatten, load_scenario, period_ns_of, scenario_names, scenario_path, scenario_yaml,
    split_key, to_plain,
)
from scenario.yamlfile import ConfigError, YamlDoc, load_yaml  # noqa: F401
