"""Node processes for the launcher, the benchmark and the tests: one way to start, watch and stop them.

Each node gets its own process group (a terminal's Ctrl-C reaches only the launcher, which stops
the nodes in order) and ``PACKCOOL_PARENT_PID``, with which the node runner arms a parent-death
signal: a node never outlives the process that started it, even after a SIGKILL. No rclpy here.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

PARENT_PID_ENV = "PACKCOOL_PARENT_PID"
ERROR_PREFIXES = ("error:",)


def node_command(module: str, namespace: str, config: Path, node_file: str | None = None,
                 parameters: dict[str, object] | None = None) -> list[str]:
    """``python -m module --ros-args`` in ``namespace`` with config/plant.yaml, config/node_file and -p overrides."""
    command = [sys.executable, "-m", module, "--ros-args", "-r", f"__ns:={namespace}",
               "--params-file", str(config / "plant.yaml")]
    if node_file and (config / node_file).exists():
        command += ["--params-file", str(config / node_file)]
    for name, value in (parameters or {}).items():
        command += ["-p", f"{name}:={value if isinstance(value, str) else json.dumps(value)}"]
    return command


class NodeProcesses:
    """Named node processes with a log file each in ``folder``; stopped with SIGINT, in order, at the end."""

    def __init__(self, folder: Path, cwd: Path | None = None) -> None:
        self.folder, self.cwd = folder, cwd
        self.running: dict[str, subprocess.Popen] = {}

    def start(self, name: str, command: list[str]) -> subprocess.Popen:
        environment = dict(os.environ, **{PARENT_PID_ENV: str(os.getpid())})
        with (self.folder / f"{name}.log").open("w") as log:
            process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, cwd=self.cwd, env=environment,
                                       process_group=0)
        self.running[name] = process
        return process

    def log(self, name: str) -> str:
        return (self.folder / f"{name}.log").read_text()

    def error_line(self, name: str) -> str | None:
        """The last `error:` line the node printed, if any."""
        lines = [line.strip() for line in self.log(name).splitlines() if line.startswith(ERROR_PREFIXES)]
        return lines[-1] if lines else None

    def failed(self) -> str | None:
        """The name of a node that has exited, if any."""
        return next((name for name, process in self.running.items() if process.poll() is not None), None)

    def stop(self, name: str, sig: int = signal.SIGINT, timeout: float = 20.0) -> tuple[int, bool]:
        """Signal one node and wait; SIGKILL it after ``timeout``. (exit code, whether it had to be killed)."""
        process = self.running[name]
        killed = False
        if process.poll() is None:
            process.send_signal(sig)
            try:
                process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
                killed = True
        return process.returncode, killed

    def stop_all(self, order: list[str] | None = None) -> dict[str, tuple[int, bool]]:
        """Stop every node, those named in ``order`` first and in that order."""
        names = [n for n in order or [] if n in self.running] + [n for n in self.running if n not in (order or [])]
        return {name: self.stop(name) for name in names}
