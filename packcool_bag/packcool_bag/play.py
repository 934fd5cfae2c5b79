"""Publish a bag's messages back on their topics (raw CDR, recorded timing x rate), with /clock.

Lets a controller node run against recorded plant data: `packcool-bag play BAG --rate 2`.
The QoS of each topic is the one packcool's nodes offer for it (from the recorder's table). Before
it exits, the player waits until every matched reliable subscriber has acknowledged every message.
"""

from __future__ import annotations

import itertools
import os
import sys
import time
from pathlib import Path

from packcool_bag.reader import BagError, open_bag


def play(path: Path, rate: float = 1.0, loop: bool = False, start: float = 0.0, wait: float = 2.0) -> int:
    """Publish every message at its recorded time / rate, starting ``start`` seconds into the bag.

    Waits up to ``wait`` seconds for a subscriber to match first, so a listener started with the
    player does not miss the opening messages to discovery, and up to ``wait`` seconds at the end
    for the acknowledgements (exit 1 if some never came).
    """
    if not rate > 0:
        raise BagError(f"--rate must be > 0, got {rate}")
    if not start >= 0 or not wait >= 0:
        raise BagError(f"--start and --wait must be >= 0, got {start} and {wait}")
    os.environ.setdefault("ROS_DOMAIN_ID", "42")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from packcool_bag.recorder_node import TOPICS

    classes = {type_name: (message_class, qos) for message_class, type_name, qos in TOPICS.values()}
    with open_bag(path) as reader:
        connections = [c for c in reader.connections if c.msgtype in classes and c.topic != "/clock"]
        if not connections:
            raise BagError(f"{path}: no packcool topics to play")
        records = reader.messages(connections=connections, start=reader.start_time + int(start * 1e9))
        first = next(records, None)          # a damaged file fails here, before anything is published
        return _publish(path, reader, connections, classes, first, records, rate, loop, start, wait)


def states_first(connections, publishers: dict) -> list:
    """The publishers whose subscribers play waits for: those of the state topics (what a listener of a
    plant wants; a recorder elsewhere on /diagnostics must not start the playback), else every one."""
    states = [publishers[c.id] for c in connections if c.msgtype == "packcool_msgs/msg/PackState"]
    return states or list(publishers.values())


def _publish(path: Path, reader, connections, classes, first, records, rate: float, loop: bool, start: float,
             wait: float) -> int:
    """The ROS part of play: publishers, the wait for subscribers, the timed loop, the wait for acknowledgements."""
    import rclpy
    from rclpy.duration import Duration
    from rosgraph_msgs.msg import Clock

    from packcool_ros.ros_common import CLOCK_QOS, NODE_OPTIONS

    rclpy.init()
    node = rclpy.create_node("bag_player", **NODE_OPTIONS)
    publishers = {c.id: node.create_publisher(classes[c.msgtype][0], c.topic, classes[c.msgtype][1])
                  for c in connections}
    clock_publisher = node.create_publisher(Clock, "/clock", CLOCK_QOS)
    listened = states_first(connections, publishers)
    deadline = time.monotonic() + wait
    while time.monotonic() < deadline and not all(p.get_subscription_count() for p in listened):
        time.sleep(0.02)            # polling the match count; nothing is published before a match or the deadline
    begin = reader.start_time + int(start * 1e9)
    published, code = 0, 0
    try:
        while True:
            wall_start = time.monotonic()
            for connection, stamp, raw in itertools.chain([first] if first else [], records):
                delay = (stamp - begin) * 1e-9 / rate - (time.monotonic() - wall_start)
                if delay > 0:
                    time.sleep(delay)
                publishers[connection.id].publish(bytes(raw))
                clock = Clock()
                clock.clock.sec, clock.clock.nanosec = divmod(stamp - reader.start_time, 1_000_000_000)
                clock_publisher.publish(clock)
                published += 1
            if not loop:
                break
            records = reader.messages(connections=connections, start=begin)
            first = None
        unacknowledged = [p.topic_name for p in publishers.values()
                          if not p.wait_for_all_acked(Duration(seconds=max(wait, 0.1)))]
        if unacknowledged:
            print(f"error: not every subscriber acknowledged the messages on {', '.join(unacknowledged)} "
                  f"within {wait} s", file=sys.stderr, flush=True)
            code = 1
    except KeyboardInterrupt:
        pass
    finally:
        print(f"played {published} messages from {path}")
        node.destroy_node()
        rclpy.try_shutdown()
    return code
