"""Helper process for the DDS tests: subscribe to one topic or serve ResetEpisode, report as JSON.

    python tests/ros_echo.py sub TYPE TOPIC    print the first message received, then exit
    python tests/ros_echo.py serve SERVICE     answer ResetEpisode calls until killed
Floats are printed with float.hex so that the parent can check bit-exactness.
"""

from __future__ import annotations

import array
import importlib
import json
import sys

import rclpy
from rclpy.executors import ExternalShutdownException


def to_plain(value):
    """Message -> JSON-able structure; floats as hex strings (exact)."""
    if hasattr(value, "get_fields_and_field_types"):
        return {name: to_plain(getattr(value, name)) for name in value.get_fields_and_field_types()}
    if isinstance(value, float):
        return value.hex()
    if isinstance(value, (array.array, list, tuple)):
        return [to_plain(item) for item in value]
    if hasattr(value, "tolist"):
        return to_plain(value.tolist())
    return value


def message_class(type_name: str):
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def subscribe(type_name: str, topic: str) -> None:
    rclpy.init()
    node = rclpy.create_node("ros_echo_sub")
    received = []
    node.create_subscription(message_class(type_name), topic, received.append, 10)
    print("READY", flush=True)
    try:
        while not received:
            rclpy.spin_once(node, timeout_sec=0.1)
        print(json.dumps(to_plain(received[0])), flush=True)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def serve(service: str) -> None:
    from packcool_msgs.srv import ResetEpisode

    rclpy.init()
    node = rclpy.create_node("ros_echo_server")

    def handle(request, response):
        response.success = True
        response.message = f"seed {request.seed}"
        response.state.episode = 7
        response.state.u = [2.0 * c for c in request.coefficients]
        response.state.w = list(request.coefficients)[::-1]
        response.state.t = 0.1 + 0.2
        return response

    node.create_service(ResetEpisode, service, handle)
    print("READY", flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    if sys.argv[1] == "sub":
        subscribe(sys.argv[2], sys.argv[3])
    else:
        serve(sys.argv[2])
