"""Helpers for tests that start real node processes (the launcher's process helper, with test defaults)."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import yaml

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


def load_per_core() -> float:
    """Runnable processes per usable core over the last minute (the 1-minute load average)."""
    return os.getloadavg()[0] / len(os.sched_getaffinity(0))


def config_with_scaled_watchdog(folder: Path) -> tuple[Path, float]:
    """A copy of config/ whose sim watchdog (``command_timeout``) grows with the machine's load: twice the
    load per core times the default, never below the default. A lockstep run's 0 fail-safe steps need the
    controller's answer within the watchdog, which is CPU time; on an idle machine the default holds."""
    folder.mkdir(parents=True, exist_ok=True)
    for source in CONFIG.glob("*.yaml"):
        (folder / source.name).write_text(source.read_text())
    sim = yaml.safe_load((CONFIG / "sim.yaml").read_text())
    parameters = sim["/**"]["ros__parameters"]
    parameters["command_timeout"] = round(parameters["command_timeout"] * max(1.0, 2.0 * load_per_core()), 3)
    (folder / "sim.yaml").write_text(yaml.safe_dump(sim))
    return folder, parameters["command_timeout"]
