"""Read packcool bags without a ROS graph: episodes as numpy arrays, for tools and notebooks.

    from packcool_bag.reader import read_episodes
    for episode in read_episodes("runs/<run>/bag"):
        print(episode.episode, episode.u.shape, episode.cumulative_reward)

Retransmitted states (lockstep re-sends an unanswered state) are dropped: an episode keeps the
first message of each step.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import ReaderError

from packcool_bag.typestore import packcool_typestore

STATE_TYPE = "packcool_msgs/msg/PackState"


class BagError(ValueError):
    """A path that is not a readable packcool bag; the message is one line."""


@dataclass
class Episode:
    """One episode of one plant: fields at steps 0..T, sigma and reward of steps 1..T."""

    topic: str
    episode: int
    t: np.ndarray          # (T + 1,) time in the episode [s]
    x: np.ndarray          # (nx,) grid
    u: np.ndarray          # (T + 1, nx) pack temperature
    w: np.ndarray          # (T + 1, nx) coolant temperature
    sigma: np.ndarray      # (T,) coolant speed applied in each step
    reward: np.ndarray     # (T,) recorded reward of each step
    fail_safe: np.ndarray  # (T,) the step ran on the watchdog's fail-safe sigma
    terminated: bool
    truncated: bool

    @property
    def steps(self) -> int:
        return len(self.sigma)

    @property
    def cumulative_reward(self) -> float:
        return float(self.reward.sum())

    @property
    def recomputed_reward(self) -> np.ndarray:
        """-dx sum u^2 of each state after a step, from the recorded fields."""
        dx = self.x[1] - self.x[0] if len(self.x) > 1 else 1.0
        return -dx * np.square(self.u[1:]).sum(axis=1)


def read_episodes(bag: str | Path, topic: str | None = None) -> Iterator[Episode]:
    """Episodes of every PackState topic in the bag (or of ``topic``), in the order they end."""
    path = Path(bag)
    if not path.exists():
        raise BagError(f"{path}: no such file or folder")
    try:
        reader = AnyReader([path], default_typestore=packcool_typestore())
        reader.open()
    except (ReaderError, OSError, ValueError, KeyError) as error:
        raise BagError(f"{path}: not a readable rosbag2 bag ({error})") from None
    try:
        connections = [c for c in reader.connections if c.msgtype == STATE_TYPE and (topic is None or c.topic == topic)]
        if not connections:
            raise BagError(f"{path}: no {STATE_TYPE} topic{'' if topic is None else ' ' + topic} in the bag")
        open_episodes: dict[tuple[str, int], dict[str, list]] = {}
        try:
            for connection, _, raw in reader.messages(connections=connections):
                message = reader.deserialize(raw, connection.msgtype)
                key = (connection.topic, int(message.episode))
                record = open_episodes.setdefault(key, {"messages": [], "x0": message.x0, "dx": message.dx})
                if message.step != len(record["messages"]):
                    continue                                    # a retransmission or a gap
                record["messages"].append(message)
                if message.terminated or message.truncated:
                    yield _episode(connection.topic, key[1], open_episodes.pop(key))
        except (ReaderError, AssertionError, IndexError, ValueError) as error:
            raise BagError(f"{path}: unreadable message data ({error}); try `packcool-bag recover`") from None
        for (name, number), record in open_episodes.items():       # episodes cut off by the end of the bag
            if len(record["messages"]) > 1:
                yield _episode(name, number, record)
    finally:
        reader.close()


def _episode(topic: str, number: int, record: dict) -> Episode:
    messages = record["messages"]
    u = np.stack([np.asarray(m.u, dtype=np.float64) for m in messages])
    w = np.stack([np.asarray(m.w, dtype=np.float64) for m in messages])
    nx = u.shape[1]
    return Episode(topic=topic, episode=number, t=np.array([m.t for m in messages]),
                   x=record["x0"] + record["dx"] * np.arange(nx), u=u, w=w,
                   sigma=np.array([m.sigma for m in messages[1:]]), reward=np.array([m.reward for m in messages[1:]]),
                   fail_safe=np.array([bool(m.fail_safe) for m in messages[1:]]),
                   terminated=bool(messages[-1].terminated), truncated=bool(messages[-1].truncated))
