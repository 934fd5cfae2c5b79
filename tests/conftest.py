"""Shared test set-up: ROS isolation (own domain, localhost discovery), data paths and the markers.

Markers (registered here, selected with -m): ``ros`` for every test that starts ROS nodes or talks over
DDS (any test using the ros_node, processes, plant_node or ros_context fixture is marked by itself;
the others say so with @pytest.mark.ros), ``slow`` for ROS-free tests of more than about 10 s (none at
present: the heaviest, a 40k-step PPO training and the training CLI's Ctrl-C run, take 6-8 s on a busy
2-CPU machine).
``pytest -m "not ros"`` runs the numerical core's tests alone, ``pytest -m "not ros and not slow"``
the quick ones.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import os
import random
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parent / "data"
REPO = Path(__file__).resolve().parent.parent

# Every test process (and the nodes it starts) gets its own DDS domain and stays on this host,
# so two test runs on one machine never see each other's messages.
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(110, 160)))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.pop("ROS_LOCALHOST_ONLY", None)
# Matplotlib's font cache of this run only: the user's (~/.cache/matplotlib) is shared by every venv and clone,
# and one written while another clone's venv was being removed listed none of matplotlib's own fonts, so every
# plotting command warned "findfont: ... not found" on stderr (a test that asserts a quiet stderr failed).
if "MPLCONFIGDIR" not in os.environ:
    os.environ["MPLCONFIGDIR"] = tempfile.mkdtemp(prefix="packcool-tests-matplotlib-")
    atexit.register(shutil.rmtree, os.environ["MPLCONFIGDIR"], True)


ROS_FIXTURES = {"ros_node", "processes", "plant_node", "ros_context"}


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "ros: starts ROS 2 nodes or talks over DDS (real processes; minutes)")
    config.addinivalue_line("markers", "slow: a ROS-free test of more than about 10 s")


def pytest_collection_finish(session: pytest.Session) -> None:
    """One torch intra-op thread in the test process, as the trainer sets for itself (TrainConfig.threads), from
    the first test on rather than from the first training run: the networks here are 2 x 64 MLPs, and on a busy
    2-CPU machine two OpenMP threads make every small op wait for a descheduled one (the shipped HJBPPO actor's
    evaluation on ics_public measured 40x slower). Node and CLI processes that tests start keep their default."""
    torch = sys.modules.get("torch")          # imported by the collected modules (not imported here if none did)
    if torch is not None:
        torch.set_num_threads(1)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark ``ros`` every test that uses a ROS fixture."""
    for item in items:
        if ROS_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.ros)


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return DATA


class HelpOutputs:
    """``help_output(*command)``: (the CompletedProcess, its working folder) of ``command``, a --help or -h call.

    Each distinct command runs once per test session, as a real process (its exit code and stderr count), in
    an empty folder of its own (a --help writes nothing there): test_help, test_faults, test_options and
    test_train_config read the same few help texts, and each launch is a torch (and rclpy) import.
    ``prefetch(commands)`` starts a group of them two at a time for the tests about to read them (which halves
    their wall time where the second CPU is free); a call waits for its own.
    """

    def __init__(self, tmp_path_factory: pytest.TempPathFactory) -> None:
        self._folders = tmp_path_factory
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="help")
        self._runs: dict[tuple[str, ...], concurrent.futures.Future] = {}

    def _run(self, command: tuple[str, ...], folder: Path) -> tuple[subprocess.CompletedProcess, Path]:
        return subprocess.run(command, capture_output=True, text=True, timeout=120, cwd=folder), folder

    def prefetch(self, commands) -> None:
        for command in map(tuple, commands):
            if command not in self._runs:
                self._runs[command] = self._pool.submit(self._run, command, self._folders.mktemp("help"))

    def __call__(self, *command: str) -> tuple[subprocess.CompletedProcess, Path]:
        self.prefetch([command])
        return self._runs[command].result()

    def drain(self) -> None:
        """Wait for every launch started (a module that prefetched leaves none running beside later tests)."""
        concurrent.futures.wait(list(self._runs.values()))

    def close(self) -> None:
        self._pool.shutdown(wait=True)


@pytest.fixture(scope="session")
def help_output(tmp_path_factory):
    outputs = HelpOutputs(tmp_path_factory)
    yield outputs
    outputs.close()


@pytest.fixture(scope="module")
def ros_node():
    """One rclpy node per test module, for the tests' own publishers and listeners."""
    import rclpy

    rclpy.init()
    node = rclpy.create_node("packcool_test")
    yield node
    node.destroy_node()
    rclpy.try_shutdown()


@pytest.fixture
def processes(tmp_path):
    """Node processes of one test, logs in its tmp folder, all stopped at the end."""
    from ros_util import Processes

    group = Processes(tmp_path)
    yield group
    group.stop_all()
