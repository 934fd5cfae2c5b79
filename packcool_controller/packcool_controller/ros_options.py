"""The controller options as ROS parameters, generated from ControllerOptions' fields (help text and range)."""

from __future__ import annotations

from packcool_controller.options import ControllerOptions
from packcool_ros.ros_common import NodeConfigError, ParameterSpec, dataclass_specs, declare_dataclass


def controller_option_specs() -> list[ParameterSpec]:
    """One parameter per ControllerOptions field (constant_sigma, kp, ki, mpc_horizon, ...)."""
    return dataclass_specs(ControllerOptions)


# node_help() lists these wherever a node module calls declare_controller_options.
HELP_PARAMETERS = controller_option_specs


def declare_controller_options(node) -> ControllerOptions:
    """Declare the controller options and validate them together."""
    try:
        return ControllerOptions(**declare_dataclass(node, ControllerOptions))
    except ValueError as error:
        raise NodeConfigError(str(error)) from None
