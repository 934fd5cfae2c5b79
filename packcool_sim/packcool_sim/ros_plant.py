"""The plant parameters as ROS parameters (``plant.<name>``): declared with ranges, validated together.

Used by every node that needs the plant description; the declaring itself is packcool_ros's.
"""

from __future__ import annotations

from packcool_ros.ros_common import NodeConfigError, ParameterSpec, declare
from packcool_sim.plant import PlantConfigError, PlantParameters

# name -> (description, range) of every plant parameter; the defaults are PlantParameters()'s (the paper's).
_PLANT_DESCRIPTORS: dict[str, tuple[str, tuple[float, float] | None]] = {
    "nx": ("grid nodes on [0, 1]", (3, 100001)),
    "dt": ("time step [s]; sigma dt / dx <= 1", (1e-9, 10.0)),
    "diffusion": ("D, thermal diffusion in the pack", (0.0, 1e6)),
    "resistance": ("R, thermal resistance pack <-> coolant", (1e-9, 1e9)),
    "inlet_temperature": ("U, coolant inlet temperature", (-1e6, 1e6)),
    "heat_generation": ("exp or linear", None),
    "heat_rate": ("k in h(u) = exp(k u) or k u", (0.0, 1e3)),
    "episode_steps": ("steps per episode", (1, 10**9)),
    "fourier_modes": ("cosine modes of the initial condition", (1, 100001)),
    "ic_amplitude": ("C_n ~ U(-a, a)", (0.0, 1e6)),
    "inlet": ("exact or reference", None),
    "newton_tolerance": ("Newton stopping tolerance", (1e-16, 1.0)),
    "newton_max_iterations": ("Newton iteration cap", (1, 1000)),
    "blowup_limit": ("|u| above this terminates the episode", (1e-6, 1e12)),
}


def plant_parameter_specs() -> list[ParameterSpec]:
    """The plant.* parameters with their defaults, descriptions and ranges (for --help and declaring)."""
    defaults = PlantParameters()
    return [ParameterSpec(f"plant.{name}", getattr(defaults, name), description, value_range)
            for name, (description, value_range) in _PLANT_DESCRIPTORS.items()]


# node_help() lists these wherever a node module calls declare_plant_parameters.
HELP_PARAMETERS = plant_parameter_specs


def declare_plant_parameters(node, stepper_limit: bool = True) -> PlantParameters:
    """Declare plant.* (defaults: the paper's) and validate them together; stepper_limit=False for a
    node that integrates nothing (the controller), so that sigma dt / dx > 1 is allowed."""
    values = {spec.name.removeprefix("plant."): declare(node, spec.name, spec.default, spec.description,
                                                        spec.value_range)
              for spec in plant_parameter_specs()}
    try:
        return PlantParameters.from_dict(values, stepper_limit=stepper_limit)
    except PlantConfigError as error:
        raise NodeConfigError(str(error)) from None
