"""Shared test set-up: ROS isolation (own domain, localhost discovery), data paths and the markers.

Markers (registered here, selected with -m): ``ros`` for every test that starts ROS nodes or talks over
DDS (any test using the ros_node, processes, plant_node or ros_context fixture is marked by itself;
the others say so with @pytest.mark.ros), ``slow`` for ROS-free tests of more than about 10 s.
``pytest -m "not ros"`` runs the numerical core's tests alone, ``pytest -m "not ros and not slow"``
the quick ones.
"""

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


ROS_FIXTURES = {"ros_node", "processes", "plant_node", "ros_context"}


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "ros: starts ROS 2 nodes or talks over DDS (real processes; minutes)")
    config.addinivalue_line("markers", "slow: a ROS-free test of more than about 10 s")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark ``ros`` every test that uses a ROS fixture."""
    for item in items:
        if ROS_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.ros)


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
