"""The rosbags typestore for packcool bags: ROS 2 Jazzy types plus packcool_msgs (from its .msg files)."""

from __future__ import annotations

import sys
from functools import lru_cache
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

PACKCOOL_TYPES = ("PackState", "CoolingCommand", "EpisodeSummary", "TrainingStats", "CheckpointAnnouncement")


def message_directory() -> Path:
    """Where the packcool .msg files are: the installed share folder, else the source tree."""
    for candidate in (Path(sys.prefix) / "share" / "packcool_msgs" / "msg",
                      Path(__file__).resolve().parents[2] / "packcool_msgs" / "msg"):
        if (candidate / "PackState.msg").exists():
            return candidate
    raise FileNotFoundError("packcool_msgs .msg files not found (is packcool_msgs built?)")


@lru_cache(maxsize=1)
def packcool_typestore() -> Typestore:
    store = get_typestore(Stores.ROS2_JAZZY)
    directory = message_directory()
    types = {}
    for name in PACKCOOL_TYPES:
        types.update(get_types_from_msg((directory / f"{name}.msg").read_text(), f"packcool_msgs/msg/{name}"))
    store.register(types)
    return store
