"""Flooding process for the fault tests: CoolingCommands on a namespace as fast as asked, then a JSON report.

    python tests/ros_flood.py NAMESPACE RATE SECONDS MATCHES

Prints READY, waits for a line on stdin, creates its publisher and waits until it matches MATCHES
subscriptions (it joins a running system, as a stray process would), then publishes for SECONDS at
RATE per second, alternating stale-step commands with a valid sigma (episode 0 step 0) and invalid
sigma values (NaN, 7, -1) for episode 0. Keep-all and reliable, so
that every command sent reaches every subscriber; it waits for their acknowledgements and prints
{"sent": N, "seconds": S}.
"""

from __future__ import annotations

import json
import sys
import time

import rclpy
from packcool_msgs.msg import CoolingCommand
from rclpy.duration import Duration
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from packcool_ros.ros_common import NODE_OPTIONS

SIGMAS = (1.0, float("nan"), 1.0, 7.0, 1.0, -1.0)


def main(namespace: str, rate: float, seconds: float, matches: int) -> None:
    rclpy.init()
    node = rclpy.create_node("flooder", **NODE_OPTIONS)
    print("READY", flush=True)
    sys.stdin.readline()
    keep_all = QoSProfile(history=HistoryPolicy.KEEP_ALL, depth=1, reliability=ReliabilityPolicy.RELIABLE)
    publisher = node.create_publisher(CoolingCommand, f"{namespace}/cooling_command", keep_all)
    while publisher.get_subscription_count() < matches:
        rclpy.spin_once(node, timeout_sec=0.05)
    messages = [CoolingCommand(episode=0, step=0, sigma=sigma, policy="flood", controller_id="flooder")
                for sigma in SIGMAS]
    sent, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        while sent < elapsed * rate:           # catch up with the schedule in a burst
            publisher.publish(messages[sent % len(messages)])
            sent += 1
        time.sleep(0.001)
    seconds = time.perf_counter() - start
    acknowledged = publisher.wait_for_all_acked(Duration(seconds=60))
    print(json.dumps({"sent": sent, "seconds": seconds, "acknowledged": acknowledged}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]))
