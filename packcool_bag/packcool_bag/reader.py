"""Read packcool bags without a ROS graph: episodes as numpy arrays, for tools and notebooks.

    from packcool_bag.reader import read_episodes
    for episode in read_episodes("runs/<run>/bag"):
        print(episode.episode, episode.u.shape, episode.cumulative_reward)

Retransmitted states (lockstep re-sends an unanswered state) are dropped: an episode keeps the
first message of each step. An episode whose first or last steps, or some in between, are not in
the bag (a recorder started late or stopped early) is kept and marked ``partial``.

What cannot be used is skipped and counted, never fatal: a message that does not deserialise, a
state whose u and w differ in length or whose grid is not that of most of its episode's states
(another publisher's forgery), and, in a run_system.py bag (its ``run_key`` beside the bag), a
state not signed with the run's key. ``SkipCounts`` says how many of each.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
from rosbags.highlevel import AnyReader

from packcool_bag.typestore import packcool_typestore
from packcool_sim.authenticity import RunKey, key_for_bag

STATE_TYPE = "packcool_msgs/msg/PackState"
COMMAND_TYPE = "packcool_msgs/msg/CoolingCommand"
SUMMARY_TYPE = "packcool_msgs/msg/EpisodeSummary"
RECOVER_HINT = "a bag whose recording was killed or cut can be salvaged with `packcool-bag recover BAG OUT`"


class BagError(ValueError):
    """A path that is not a readable packcool bag; the message is one line."""


def _reason(error: Exception) -> str:
    text = str(error).splitlines()[0] if str(error) else ""
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


@contextmanager
def open_bag(path: str | Path) -> Iterator[AnyReader]:
    """An open AnyReader on a bag folder or .mcap file; anything unreadable, then or while reading -> BagError."""
    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such file or folder")
    try:
        reader = AnyReader([path], default_typestore=packcool_typestore())
        reader.open()
    except Exception as error:  # rosbags and mcap raise many types on damaged files (AnyReaderError, struct, EOF)
        raise BagError(f"{path}: not a readable rosbag2 bag ({_reason(error)}); {RECOVER_HINT}") from None
    try:
        yield reader
    except (BagError, BrokenPipeError):      # the caller's own failures (a reader of stdout gone), not the bag's
        raise
    except Exception as error:  # a file cut after its index was written: the data ends early
        raise BagError(f"{path}: unreadable message data ({_reason(error)}); {RECOVER_HINT}") from None
    finally:
        try:
            reader.close()
        except Exception:  # closing a damaged file must not hide the first error
            pass


@dataclass
class Episode:
    """One episode of one plant: the recorded states in step order; sigma and reward of each after the first.

    A complete episode holds steps 0..T; a partial one (``partial``) starts later, ends without a
    terminal state, or misses steps in between (``missing_steps``).
    """

    topic: str
    episode: int
    step: np.ndarray       # (T + 1,) step number of each recorded state
    t: np.ndarray          # (T + 1,) time in the episode [s]
    x: np.ndarray          # (nx,) grid
    u: np.ndarray          # (T + 1, nx) pack temperature
    w: np.ndarray          # (T + 1, nx) coolant temperature
    sigma: np.ndarray      # (T,) coolant speed applied in each step
    reward: np.ndarray     # (T,) recorded reward of each step
    fail_safe: np.ndarray  # (T,) the step ran on the watchdog's fail-safe sigma
    terminated: bool
    truncated: bool
    log_time: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (T + 1,) bag time [ns]
    stamp: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))     # (T + 1,) header stamp [ns]
    messages: list = field(default_factory=list, repr=False)   # (T + 1,) the PackState messages themselves

    @property
    def steps(self) -> int:
        """Steps (transitions) recorded after the first state."""
        return len(self.sigma)

    @property
    def missing_steps(self) -> int:
        """Steps between the first and last recorded state that are not in the bag."""
        return int(self.step[-1] - self.step[0] + 1 - len(self.step))

    @property
    def partial(self) -> bool:
        """Not the whole episode: a late start, a gap, or no terminal state."""
        return bool(self.step[0] != 0 or self.missing_steps or not (self.terminated or self.truncated))

    @property
    def cumulative_reward(self) -> float:
        return float(self.reward.sum())

    @property
    def recomputed_reward(self) -> np.ndarray:
        """-dx sum u^2 of each state after a step, from the recorded fields."""
        dx = self.x[1] - self.x[0] if len(self.x) > 1 else 1.0
        return -dx * np.square(self.u[1:]).sum(axis=1)


@dataclass
class SkipCounts:
    """Messages a reader could not use: what it skipped, by reason."""

    malformed: int = 0           # not deserialisable, u and w of different lengths, or another grid
    unauthenticated: int = 0     # not signed with the run's key: another publisher on the domain
    notes: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        """One line per reason with a non-zero count, e.g. "12 malformed messages skipped"."""
        lines = [f"{self.malformed} malformed messages skipped"] if self.malformed else []
        if self.unauthenticated:
            lines.append(f"{self.unauthenticated} states not signed with the run's key skipped (another publisher)")
        return lines


def report_skipped(path: Path, skipped: SkipCounts) -> None:
    """The skip counts on stderr, one line each (the bag tools' note; not an error)."""
    for line in skipped.lines():
        print(f"note: {path}: {line}", file=sys.stderr, flush=True)


def read_episodes(bag: str | Path, topic: str | None = None, skipped: SkipCounts | None = None,
                  key: RunKey | None = None) -> Iterator[Episode]:
    """Episodes of every PackState topic in the bag (or of ``topic``), in the order they end; partial ones last.

    ``key``: the run's key (default: ``run_key`` beside the bag, if there); states not signed with it
    are skipped. Skipped messages are counted in ``skipped``, or, without one, reported on stderr at the end.
    """
    path = Path(bag)
    counts = skipped if skipped is not None else SkipCounts()
    key = key or key_for_bag(path)
    with open_bag(path) as reader:
        connections = [c for c in reader.connections if c.msgtype == STATE_TYPE and (topic is None or c.topic == topic)]
        if not connections:
            raise BagError(f"{path}: no {STATE_TYPE} topic{'' if topic is None else ' ' + topic} in the bag")
        open_episodes: dict[tuple[str, int], dict[int, dict[int, tuple]]] = {}   # -> nodes -> step -> (log time, state)
        for connection, log_time, raw in reader.messages(connections=connections):
            message = _usable_state(reader, raw, connection.msgtype, key, counts)
            if message is None:
                continue
            number = (connection.topic, int(message.episode))
            states = open_episodes.setdefault(number, {}).setdefault(len(message.u), {})
            states.setdefault(int(message.step), (log_time, message))   # a retransmission keeps the first
            if message.terminated or message.truncated:
                yield _episode(connection.topic, number[1], _main_grid(open_episodes.pop(number), counts))
        for (name, number), grids in open_episodes.items():       # cut off by the end of the bag
            yield _episode(name, number, _main_grid(grids, counts))
    if skipped is None:
        report_skipped(path, counts)


def _usable_state(reader: AnyReader, raw: bytes, msgtype: str, key: RunKey | None, counts: SkipCounts):
    """The deserialised state, or None (counted) for one that cannot be used."""
    try:
        message = reader.deserialize(raw, msgtype)
    except Exception:  # rosbags raises several types on bytes that are not this message's CDR
        counts.malformed += 1
        return None
    if len(message.u) != len(message.w) or len(message.u) == 0:
        counts.malformed += 1
        return None
    if key is not None and not key.state_is_authentic(message):
        counts.unauthenticated += 1
        return None
    return message


def _main_grid(grids: dict[int, dict[int, tuple]], counts: SkipCounts) -> dict[int, tuple]:
    """An episode's states on the grid most of them have; the others are counted as malformed."""
    main = max(grids, key=lambda nodes: len(grids[nodes]))
    counts.malformed += sum(len(states) for nodes, states in grids.items() if nodes != main)
    return grids[main]


def _episode(topic: str, number: int, states: dict[int, tuple[int, object]]) -> Episode:
    log_times = np.array([states[step][0] for step in sorted(states)], dtype=np.int64)
    messages = [states[step][1] for step in sorted(states)]
    u = np.stack([np.asarray(m.u, dtype=np.float64) for m in messages])
    w = np.stack([np.asarray(m.w, dtype=np.float64) for m in messages])
    first = messages[0]
    return Episode(topic=topic, episode=number, step=np.array([m.step for m in messages]),
                   t=np.array([m.t for m in messages]), x=first.x0 + first.dx * np.arange(u.shape[1]), u=u, w=w,
                   sigma=np.array([m.sigma for m in messages[1:]]), reward=np.array([m.reward for m in messages[1:]]),
                   fail_safe=np.array([bool(m.fail_safe) for m in messages[1:]], dtype=bool),
                   terminated=bool(messages[-1].terminated), truncated=bool(messages[-1].truncated),
                   log_time=log_times, messages=messages,
                   stamp=np.array([m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in messages],
                                  dtype=np.int64))


@dataclass
class Commands:
    """The CoolingCommand and EpisodeSummary messages of a bag, per (namespace, episode)."""

    commands: dict[tuple[str, int], list]   # in bag order
    summaries: dict[tuple[str, int], object]


def authentic_message(reader: AnyReader, raw: bytes, msgtype: str, key: RunKey | None):
    """A summary or command, deserialised; None for one that does not deserialise or, with the run's key,
    is not signed with it (another publisher's forgery)."""
    try:
        message = reader.deserialize(raw, msgtype)
    except Exception:  # not this type's CDR: skipped, as read_episodes skips such states
        return None
    if key is not None and not (key.summary_is_authentic(message) if msgtype == SUMMARY_TYPE
                                else key.command_is_authentic(message)):
        return None
    return message


def read_commands(bag: str | Path) -> Commands:
    """Every command and every episode summary in the bag (the last summary of an episode wins); with the
    run's key beside the bag, only those signed with it."""
    result = Commands({}, {})
    run_key = key_for_bag(Path(bag))
    with open_bag(bag) as reader:
        wanted = [c for c in reader.connections if c.msgtype in (SUMMARY_TYPE, COMMAND_TYPE)]
        for connection, _, raw in reader.messages(connections=wanted) if wanted else ():   # [] means all
            message = authentic_message(reader, raw, connection.msgtype, run_key)
            if message is None:
                continue
            key = (connection.topic.rpartition("/")[0], int(message.episode))
            if connection.msgtype == SUMMARY_TYPE:
                result.summaries[key] = message
            else:
                result.commands.setdefault(key, []).append(message)
    return result
