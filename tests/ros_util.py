"""Helpers for tests that start real node processes (the launcher's process helper, with test defaults)."""

from __future__ import annotations

import signal
import time
from pathlib import Path

from packcool_ros.processes import NodeProcesses
from packcool_ros.processes import node_command as shared_node_command

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / "config"


def node_command(module: str, namespace: str, *extra: str, node_file: str | None = None) -> list[str]:
    """The node in ``namespace`` with config/plant.yaml, config/node_file and ``name:=value`` overrides."""
    parameters = dict(item.split(":=", 1) for item in extra)
    return shared_node_command(module, namespace, CONFIG, node_file, parameters)


class Processes(NodeProcesses):
    """Node processes of one test, logs in its tmp folder, run from the repository root."""

    def __init__(self, folder: Path) -> None:
        super().__init__(folder, cwd=REPO)

    def stop(self, name: str, sig: int = signal.SIGINT, timeout: float = 20.0) -> int:
        """Signal one node and wait (SIGKILL after ``timeout``); its exit code."""
        return super().stop(name, sig, timeout)[0]


def spin_until(node, condition, timeout: float, step: float = 0.05) -> bool:
    """Spin ``node`` until ``condition()`` holds or ``timeout`` seconds pass; the final value of the condition."""
    import rclpy

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        rclpy.spin_once(node, timeout_sec=step)
    return condition()
