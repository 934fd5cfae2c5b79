"""The plant parameters as ROS parameters (``plant.<name>``), generated from PlantParameters' fields (their
help text and range), declared with ranges and validated together.

Used by every node that needs the plant description; the declaring itself is packcool_ros's.
"""

from __future__ import annotations

from packcool_ros.ros_common import NodeConfigError, ParameterSpec, dataclass_specs, declare_dataclass
from packcool_sim.plant import PlantConfigError, PlantParameters


def plant_parameter_specs() -> list[ParameterSpec]:
    """The plant.* parameters with their defaults, descriptions and ranges (for --help and declaring)."""
    return dataclass_specs(PlantParameters, "plant.")


# node_help() lists these wherever a node module calls declare_plant_parameters.
HELP_PARAMETERS = plant_parameter_specs


def declare_plant_parameters(node, stepper_limit: bool = True) -> PlantParameters:
    """Declare plant.* (defaults: the paper's) and validate them together; stepper_limit=False for a
    node that integrates nothing (the controller), so that v sigma dt / dx > 1 is allowed."""
    values = declare_dataclass(node, PlantParameters, "plant.")
    try:
        return PlantParameters.from_dict(values, stepper_limit=stepper_limit)
    except PlantConfigError as error:
        raise NodeConfigError(str(error)) from None
