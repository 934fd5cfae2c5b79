"""Shared test set-up: ROS isolation (own domain, localhost discovery) and data paths."""

from __future__ import annotations

import os
import random
from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parent / "data"
REPO = Path(__file__).resolve().parent.parent

# Every test process (and the nodes it starts) gets its own DDS domain and stays on this host,
# so two test runs on one machine never see each other's messages.
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(110, 160)))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.pop("ROS_LOCALHOST_ONLY", None)


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return DATA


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
