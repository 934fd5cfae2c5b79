"""Helpers for tests that start real node processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / "config"


def node_command(module: str, namespace: str, *extra: str, node_file: str | None = None) -> list[str]:
    command = [sys.executable, "-m", module, "--ros-args", "-r", f"__ns:={namespace}",
               "--params-file", str(CONFIG / "plant.yaml")]
    if node_file:
        command += ["--params-file", str(CONFIG / node_file)]
    for item in extra:
        command += ["-p", item]
    return command


class Processes:
    """Start node processes with logs in a folder; stop them all at the end."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.running: dict[str, subprocess.Popen] = {}

    def start(self, name: str, command: list[str]) -> subprocess.Popen:
        log = (self.folder / f"{name}.log").open("w")
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, cwd=REPO, env=dict(os.environ))
        self.running[name] = process
        return process

    def log(self, name: str) -> str:
        return (self.folder / f"{name}.log").read_text()

    def stop(self, name: str, sig: int = signal.SIGINT, timeout: float = 20.0) -> int:
        process = self.running[name]
        if process.poll() is None:
            process.send_signal(sig)
            try:
                process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        return process.returncode

    def stop_all(self) -> None:
        for name in list(self.running):
            self.stop(name)


def spin_until(node, condition, timeout: float, step: float = 0.05) -> bool:
    import rclpy

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        rclpy.spin_once(node, timeout_sec=step)
    return condition()
