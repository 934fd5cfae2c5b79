"""Recorder node (the packcool-recorder command): writes the packcool topics and /diagnostics of one
namespace (or, with ``namespaces``, of several beneath it: one recorder for several sims) to a rosbag2
folder with MCAP storage.

Subscriptions are raw: the CDR bytes received are written unchanged (no re-serialisation), in
batches: woken by a message, it takes what is queued on every topic and writes, in the order of
reception and each at the middleware's time of reception, what arrived more than 50 ms ago, then
lets the next batch gather for ``batch_interval``. The open chunk is flushed to disk every
``flush_interval`` seconds (and whenever it passes 1 MiB), so a SIGKILL loses at most about that
much and 50 ms; SIGINT / SIGTERM write what had arrived, then finalise the bag (MCAP summary and
metadata.yaml with the offered QoS profiles).
``packcool-bag recover`` salvages a killed bag.
A bag_path that cannot be created is refused at start (one `error:` line, exit 2); a write that
fails later (a full disk) prints one `error:` line and ends the node with exit 1, keeping what
was flushed before it (recoverable).

    packcool-recorder --ros-args -r __ns:=/pack -p bag_path:=runs/x/bag

Start it before the plant, or give the plant a way to wait for it (docs/plant-interface.md,
"Start-up"): a volatile subscription gets nothing published before it matched.
"""

from __future__ import annotations

import bisect
import sys
import time
from datetime import datetime
from pathlib import Path
from typing import Callable

from diagnostic_msgs.msg import DiagnosticArray
from packcool_msgs.msg import CheckpointAnnouncement, CoolingCommand, EpisodeSummary, PackState, TrainingStats
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosgraph_msgs.msg import Clock

from packcool_bag.typestore import packcool_typestore
from packcool_ros.ros_common import (
    CHECKPOINT_QOS,
    CLOCK_QOS,
    COMMAND_QOS,
    DIAGNOSTICS_QOS,
    EPISODE_QOS,
    NODE_OPTIONS,
    RECORDING_QOS,
    STATE_QOS,
    TRAINING_STATS_QOS,
    NodeConfigError,
    declare,
    relative_namespaces,
    run_node,
    take,
)
from packcool_sim.authenticity import RunKey, command_topic
from packcool_sim.cli import quiet_broken_pipe

# relative topic name -> (message class, ROS type name, QoS the publishers offer)
TOPICS = {
    "state": (PackState, "packcool_msgs/msg/PackState", STATE_QOS),
    "cooling_command": (CoolingCommand, "packcool_msgs/msg/CoolingCommand", COMMAND_QOS),
    "episode": (EpisodeSummary, "packcool_msgs/msg/EpisodeSummary", EPISODE_QOS),
    "training_stats": (TrainingStats, "packcool_msgs/msg/TrainingStats", TRAINING_STATS_QOS),
    "checkpoint": (CheckpointAnnouncement, "packcool_msgs/msg/CheckpointAnnouncement", CHECKPOINT_QOS),
    "/diagnostics": (DiagnosticArray, "diagnostic_msgs/msg/DiagnosticArray", DIAGNOSTICS_QOS),
    "/clock": (Clock, "rosgraph_msgs/msg/Clock", CLOCK_QOS),
}


# /clock repeats the state stamps (sim time) once per step; recording it would cost the recorder a
# third more work at the step rate for no information. Add it with -p topics:=[..., /clock].
DEFAULT_TOPICS = [name for name in TOPICS if name != "/clock"]
# A message received within this window before a batch is taken waits for the next batch, so that one which
# reached its queue late (its listener thread preempted on a loaded machine) is still written in time order.
REORDER_WINDOW_NS = 50_000_000


def _received(info: dict) -> int:
    """A message's time of reception [ns since the epoch]: the middleware's, else now."""
    return info.get("received_timestamp") or time.time_ns()


def bag_qos(profile: QoSProfile) -> Qos:
    """rclpy QoS -> the rosbags description stored in metadata.yaml (offered_qos_profiles)."""
    zero = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=profile.depth,
               reliability=QosReliability.RELIABLE if profile.reliability == ReliabilityPolicy.RELIABLE
               else QosReliability.BEST_EFFORT,
               durability=QosDurability.TRANSIENT_LOCAL if profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
               else QosDurability.VOLATILE,
               deadline=zero, lifespan=zero, liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=zero,
               avoid_ros_namespace_conventions=False)


class RecorderNode(Node):
    """Raw subscriptions on the packcool topics, each message written to the bag as it arrives."""

    def __init__(self) -> None:
        super().__init__("recorder", **NODE_OPTIONS)
        default_path = Path("runs") / "bags" / datetime.now().strftime("%Y%m%d-%H%M%S")
        self.bag_path = Path(declare(self, "bag_path", str(default_path), "rosbag2 folder to create (must not exist)"))
        self.flush_interval = declare(self, "flush_interval", 0.25, "seconds between chunk flushes", (0.01, 60.0))
        names = declare(self, "topics", DEFAULT_TOPICS, "topics to record (relative names resolve in the namespace)")
        unknown = [name for name in names if name not in TOPICS]
        if unknown:
            raise NodeConfigError(f"parameter topics: unknown topic(s) {unknown}; known: {list(TOPICS)}")
        spaces = declare(self, "namespaces", [""], "record the relative topics under each of these namespaces, "
                         "relative to the recorder's (\"\": its own), e.g. [sim0, sim1]: one recorder for several sims")
        relative_namespaces("namespaces", spaces)
        if self.bag_path.exists():
            raise NodeConfigError(f"bag_path {self.bag_path} already exists; choose a new folder")
        self.closed = True                  # until the writer is open: nothing to finalise
        try:
            self.bag_path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = Writer(self.bag_path, version=9, storage_plugin=StoragePlugin.MCAP)
            self.writer.open()
        except OSError as error:
            raise NodeConfigError(f"bag_path {self.bag_path}: cannot create it: {error.strerror or error}") from None
        self.batch_interval = declare(self, "batch_interval", 0.02, "seconds the recorder lets messages gather "
                                      "after it woke for one, to write them together (0: wake for each)", (0.0, 1.0))
        typestore = packcool_typestore()
        self.counts: dict[str, int] = {}
        self.subscriptions_by_topic: dict[str, tuple[object, object]] = {}   # topic -> (subscription, connection)
        self.held: list[tuple[int, str, bytes]] = []       # taken, not written yet: (received [ns], topic, data)
        self.pending = False
        for base in names:
            message_class, type_name, qos = TOPICS[base]
            recording_qos = RECORDING_QOS[base]
            if base == "cooling_command":          # a run_system.py run's commands travel on the run's own topic
                base = command_topic(RunKey.from_environment())
            for space in [""] if base.startswith("/") else spaces:
                name = f"{space}/{base}" if space else base
                topic = self.resolve_topic_name(name)
                connection = self.writer.add_connection(topic, type_name, typestore=typestore,
                                                        offered_qos_profiles=[bag_qos(qos)])
                self.counts[topic] = 0
                subscription = self.create_subscription(message_class, name, self._receiver(topic), recording_qos,
                                                        raw=True)
                self.subscriptions_by_topic[topic] = (subscription, connection)
        self.create_timer(self.flush_interval, self.flush)
        self.closed = False
        self.write_failed = False
        self.get_logger().info(f"recording {len(self.counts)} topics to {self.bag_path}")

    def _receiver(self, topic: str) -> Callable[[bytes, dict], None]:
        def receive(data: bytes, info: dict) -> None:
            """One message woke the recorder: write what has arrived on every topic, then let the next batch
            gather for batch_interval. At the step rate (two topics, 2,000 messages/s and more) a wake-up per
            message kept a core busy with the executor's waits, on a machine whose other core runs the loop; each
            wake-up costs two executor waits, so 20 ms (at most 50 a second) cost half the CPU per step of 5 ms."""
            self.held.append((_received(info), topic, data))
            self.write_queued()
            if self.batch_interval:
                time.sleep(self.batch_interval)
        return receive

    def write_queued(self, final: bool = False, limit: int = 1000) -> None:
        """Take what is queued on every topic (up to ``limit`` messages each) and write, in the order of reception
        and each at its time of reception (the middleware's, as rosbag2 logs it), what arrived more than
        REORDER_WINDOW ago; the rest waits for the next batch (``final``: everything). The topics are taken one
        after another, so a message can reach its queue after that queue was taken while a later one on another
        topic is taken: held back, it is still written before that one, and times in the file never go back."""
        cutoff = time.time_ns() - REORDER_WINDOW_NS
        for topic, (subscription, _) in self.subscriptions_by_topic.items():
            for _ in range(limit):
                try:
                    message = take(subscription)
                except Exception:    # the subscription or the context is already gone (at close): nothing to take
                    break
                if message is None:
                    break
                self.held.append((_received(message[1]), topic, message[0]))   # kept at once: a stop loses none
        self.held.sort(key=lambda item: item[0])
        count = len(self.held) if final else bisect.bisect_right(self.held, cutoff, key=lambda item: item[0])
        ready, self.held = self.held[:count], self.held[count:]
        for received, topic, data in ready:
            if self.write_failed:
                return
            try:
                self.writer.write(self.subscriptions_by_topic[topic][1], received, data)
            except OSError as error:
                self._write_failed(error)
            self.counts[topic] += 1
        self.pending = self.pending or bool(ready)

    def flush(self) -> None:
        """Write what has waited out the reorder window, close the open chunk and push it to the OS, bounding what a
        SIGKILL can lose."""
        if not self.write_failed:
            self.write_queued()
        storage = self.writer.storage
        if self.pending and storage is not None and not self.write_failed:
            try:
                storage.close_chunk()
                storage.bio.flush()
            except OSError as error:
                self._write_failed(error)
            self.pending = False

    def _write_failed(self, error: OSError) -> None:
        """A full disk (or a vanished folder): one `error:` line, then end the node (exit 1); the bag keeps
        what was flushed before (``packcool-bag recover``)."""
        self.write_failed = True
        print(f"error: recorder: cannot write to {self.bag_path}: {error.strerror or error}; the messages flushed "
              f"before are kept (salvage them with `packcool-bag recover {self.bag_path} OUT`)",
              file=sys.stderr, flush=True)
        raise SystemExit(1)

    def close(self) -> None:
        """Finalise: MCAP summary, metadata.yaml. Called on SIGINT/SIGTERM by run_node."""
        if not self.closed:
            if not self.write_failed:
                self.write_queued(final=True, limit=100_000)   # what reached the recorder before the stop is not lost
            self.closed = True
            try:
                self.writer.close()
            except OSError as error:
                if not self.write_failed:
                    print(f"error: recorder: cannot finalise {self.bag_path}: {error.strerror or error}; salvage "
                          f"it with `packcool-bag recover {self.bag_path} OUT`", file=sys.stderr, flush=True)
                return
            total = sum(self.counts.values())
            print(f"recorder: wrote {total} messages to {self.bag_path}", file=sys.stderr, flush=True)


@quiet_broken_pipe
def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(RecorderNode, args))


if __name__ == "__main__":
    sys.exit(main())
