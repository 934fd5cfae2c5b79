"""Publish a bag's messages back on their topics (raw CDR, recorded timing x rate), with /clock.

Lets a controller node run against recorded plant data: `packcool-bag play BAG --rate 2`.
The QoS of each topic is the one packcool's nodes offer for it (from the recorder's table).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import ReaderError

from packcool_bag.reader import BagError
from packcool_bag.typestore import packcool_typestore


def play(path: Path, rate: float = 1.0, loop: bool = False, start: float = 0.0, wait: float = 2.0) -> int:
    """Publish every message at its recorded time / rate, starting ``start`` seconds into the bag.

    Waits up to ``wait`` seconds for a subscriber to match first, so a listener started with the
    player does not miss the opening messages to discovery.
    """
    if rate <= 0:
        raise BagError(f"--rate must be > 0, got {rate}")
    os.environ.setdefault("ROS_DOMAIN_ID", "42")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from rosgraph_msgs.msg import Clock

    from packcool_bag.recorder_node import TOPICS
    from packcool_ros.ros_common import CLOCK_QOS, NODE_OPTIONS

    try:
        reader = AnyReader([path], default_typestore=packcool_typestore())
        reader.open()
    except (ReaderError, OSError, ValueError, KeyError) as error:
        raise BagError(f"{path}: not a readable rosbag2 bag ({error})") from None
    classes = {type_name: (message_class, qos) for message_class, type_name, qos in TOPICS.values()}
    connections = [c for c in reader.connections if c.msgtype in classes and c.topic != "/clock"]
    if not connections:
        raise BagError(f"{path}: no packcool topics to play")
    rclpy.init()
    node = rclpy.create_node("bag_player", **NODE_OPTIONS)
    publishers = {c.id: node.create_publisher(classes[c.msgtype][0], c.topic, classes[c.msgtype][1])
                  for c in connections}
    clock_publisher = node.create_publisher(Clock, "/clock", CLOCK_QOS)
    deadline = time.monotonic() + wait
    while time.monotonic() < deadline and not any(p.get_subscription_count() for p in publishers.values()):
        time.sleep(0.02)
    begin = reader.start_time + int(start * 1e9)
    published = 0
    try:
        while True:
            wall_start = time.monotonic()
            for connection, stamp, raw in reader.messages(connections=connections, start=begin):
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
    except KeyboardInterrupt:
        pass
    finally:
        print(f"played {published} messages from {path}")
        reader.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
