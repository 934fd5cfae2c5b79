"""What a CoolingCommand costs the sim to take and check: rclpy's message vs the raw bytes (packcool_ros.wire).

    .venv/bin/python benchmarks/bench_wire.py [--rate 20000] [--seconds 5]

Prints (1) the in-process cost of one decode, rclpy.serialization vs wire.decode_command, and (2)
for a second process publishing at --rate, the CPU this process spends per command taken (DDS
threads included) and the rate it keeps up with, taking deserialised messages vs raw bytes.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", "97")

import rclpy  # noqa: E402
from packcool_msgs.msg import CoolingCommand  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402

from packcool_ros.ros_common import COMMAND_QOS, COMMAND_SUBSCRIPTION_QOS, NODE_OPTIONS  # noqa: E402
from packcool_ros.wire import decode_command  # noqa: E402

COMMAND = CoolingCommand(episode=0, step=5, sigma=0.5, policy="pi", controller_id="/pack/controller pid 4242",
                         authenticator="ab" * 32)


def decode_costs(repeats: int = 50_000) -> tuple[float, float]:
    data = serialize_message(COMMAND)
    costs = []
    for decode in (lambda: deserialize_message(data, CoolingCommand), lambda: decode_command(data)):
        start = time.perf_counter()
        for _ in range(repeats):
            decode()
        costs.append((time.perf_counter() - start) / repeats * 1e6)
    return costs[0], costs[1]


def publish(rate: float, seconds: float) -> None:
    """The other process: COMMAND at ``rate`` per second for ``seconds``, once the subscription matched."""
    rclpy.init()
    node = rclpy.create_node("bench_wire_publisher", **NODE_OPTIONS)
    publisher = node.create_publisher(CoolingCommand, "bench_wire", COMMAND_QOS)
    while publisher.get_subscription_count() < 1:
        rclpy.spin_once(node, timeout_sec=0.05)
    time.sleep(0.5)
    sent, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        while sent < elapsed * rate:
            publisher.publish(COMMAND)
            sent += 1
        time.sleep(0.0005)
    rclpy.try_shutdown()


def take_cost(raw: bool, rate: float, seconds: float) -> tuple[float, float]:
    """(CPU us per command taken, commands taken per second) while the other process publishes."""
    node = rclpy.create_node(f"bench_wire_{'raw' if raw else 'message'}", **NODE_OPTIONS)
    subscription = node.create_subscription(CoolingCommand, "bench_wire", lambda _: None, COMMAND_SUBSCRIPTION_QOS,
                                            raw=raw)
    publisher = subprocess.Popen([sys.executable, __file__, "--publish", "--rate", str(rate),
                                  "--seconds", str(seconds)])
    taken, started = 0, None
    while True:
        with subscription.handle:
            result = subscription.handle.take_message(subscription.msg_type, raw)
        if result is None:
            if publisher.poll() is not None and started is not None:
                break
            time.sleep(0.0002)
            continue
        if raw:
            decode_command(result[0])
        if started is None:
            started, cpu = time.perf_counter(), time.process_time()
        taken += 1
    wall, cpu = time.perf_counter() - started, time.process_time() - cpu
    node.destroy_node()
    return cpu / taken * 1e6, taken / wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rate", type=float, default=20_000.0, help="commands/s the other process publishes")
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--publish", action="store_true", help=argparse.SUPPRESS)
    options = parser.parse_args()
    if options.publish:
        return publish(options.rate, options.seconds)
    message_us, wire_us = decode_costs()
    print(f"decode one CoolingCommand: rclpy {message_us:.1f} us, wire {wire_us:.1f} us")
    rclpy.init()
    for raw in (False, True):
        cpu_us, rate = take_cost(raw, options.rate, options.seconds)
        print(f"take {'raw + wire.decode_command' if raw else 'as rclpy messages'}: {cpu_us:.1f} us of CPU a command, "
              f"{rate:.0f} commands/s taken (offered {options.rate:.0f}/s)")
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
