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
