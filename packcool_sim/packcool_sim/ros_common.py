"""Shared pieces of the ROS shells: QoS profiles, plant parameters, diagnostics, the node main loop.

Only the nodes import this module; the numerical core never imports rclpy.
"""

from __future__ import annotations

import array
import sys
from typing import Callable, Iterable

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from packcool_sim.plant import PlantConfigError, PlantParameters

# Lockstep control must not lose a state or a command, and the recorder must not lose either when
# it falls behind on a loaded machine: reliable, with 2000 messages (2 s at 1 kHz) of history. At
# depth 50 a starved recorder lost 30% of a run's states under full CPU load.
STATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2000, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
COMMAND_QOS = STATE_QOS
# Episode summaries and checkpoint announcements are rare and matter to late joiners (recorder, CLI).
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# /clock: only the newest value matters (the rosbag2 / ros2 convention).
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                       durability=DurabilityPolicy.VOLATILE)
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)

# (name, default, description, range) of every plant parameter, declared as plant.<name>.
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


# Parameters come from the YAML files and the command line at start-up; the nodes do not support
# changing them at run time, so the parameter and type-description services stay off. Each service
# is one more entity in every executor wait, and the lockstep loop waits twice per step.
NODE_OPTIONS = {"start_parameter_services": False,
                "parameter_overrides": [Parameter("start_type_description_service", value=False)]}


class NodeConfigError(ValueError):
    """A node parameter is invalid: the node logs it and exits with code 2."""


def descriptor(description: str, value_range: tuple[float, float] | None, default: object) -> ParameterDescriptor:
    """A ParameterDescriptor with an enforced integer or floating-point range."""
    result = ParameterDescriptor(description=description)
    if value_range is not None and isinstance(default, bool):
        return result
    if value_range is not None and isinstance(default, int):
        result.integer_range = [IntegerRange(from_value=int(value_range[0]), to_value=int(value_range[1]), step=1)]
    elif value_range is not None and isinstance(default, float):
        result.floating_point_range = [FloatingPointRange(from_value=float(value_range[0]),
                                                          to_value=float(value_range[1]), step=0.0)]
    return result


def declare(node: Node, name: str, default: object, description: str,
            value_range: tuple[float, float] | None = None) -> object:
    """Declare one parameter (range enforced by rclpy) and return its value; errors -> NodeConfigError."""
    try:
        return node.declare_parameter(name, default, descriptor(description, value_range, default)).value
    except Exception as error:  # rclpy raises several exception types for bad overrides
        raise NodeConfigError(f"parameter {name}: {error}".splitlines()[0]) from None


def declare_plant_parameters(node: Node, stepper_limit: bool = True) -> PlantParameters:
    """Declare plant.* (defaults: the paper's) and validate them together; stepper_limit=False for a
    node that integrates nothing (the controller), so that sigma dt / dx > 1 is allowed."""
    defaults = PlantParameters()
    values = {}
    for name, (description, value_range) in _PLANT_DESCRIPTORS.items():
        values[name] = declare(node, f"plant.{name}", getattr(defaults, name), description, value_range)
    try:
        return PlantParameters.from_dict(values, stepper_limit=stepper_limit)
    except PlantConfigError as error:
        raise NodeConfigError(str(error)) from None


def float_array(values: np.ndarray) -> array.array:
    """numpy float64 -> array('d') in one copy (what rosidl float64[] fields hold)."""
    result = array.array("d")
    result.frombytes(np.ascontiguousarray(values, dtype=np.float64).tobytes())
    return result


def diagnostic_array(node: Node, name: str, level: int, message: str, values: dict[str, object]) -> DiagnosticArray:
    status = DiagnosticStatus(level=bytes([level]), name=name, message=message, hardware_id=node.get_fully_qualified_name(),
                              values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()])
    result = DiagnosticArray(status=[status])
    result.header.stamp = node.get_clock().now().to_msg()
    return result


DIAGNOSTIC_OK, DIAGNOSTIC_WARN, DIAGNOSTIC_ERROR = 0, 1, 2


def run_node(factory: Callable[[], Node], args: Iterable[str] | None = None) -> int:
    """Init, build, spin until SIGINT/SIGTERM, shut down cleanly. Exit 2 on a configuration error."""
    rclpy.init(args=list(args) if args is not None else sys.argv)
    node = None
    code = 0
    try:
        node = factory()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except NodeConfigError as error:
        print(f"configuration error: {error}", file=sys.stderr, flush=True)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code
