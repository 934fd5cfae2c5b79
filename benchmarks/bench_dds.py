"""The DDS floor under the lockstep loop (prints figures; not a test): what two bare processes that do
nothing but answer each other reach on this machine, with the loop's own messages, QoS and waits.

    python benchmarks/bench_dds.py [--round-trips 5000]

A "plant" process publishes a PackState (101 + 101 nodes, CDR bytes) and waits for the answer, a
"controller" process answers each with a CoolingCommand (bytes), both waiting as the nodes do
(packcool_ros.ros_common.AnswerWait); with --listeners 1 a third process subscribes to both topics
as the recorder does. Printed: round trips/s and the plant's publish cost (p50), for 0 and 1 listeners.
The lockstep loop (benchmarks/bench_system.py) cannot beat this; the gap between the two is the
nodes' own work (decode, checks, the plant's step, the controller's decision, the recorder's writes).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from packcool_ros.processes import PARENT_PID_ENV
from packcool_sim.cli import quiet_broken_pipe

NX = 101


def role(name: str, round_trips: int, listeners: int) -> None:
    import rclpy
    from packcool_msgs.msg import CoolingCommand, PackState
    from rclpy._rclpy_pybind11 import RCLError
    from rclpy.executors import ExternalShutdownException

    from packcool_ros.ros_common import COMMAND_QOS, NODE_OPTIONS, RECORDING_QOS, STATE_QOS, AnswerWait, die_with_parent
    from packcool_ros.wire import StateEncoder, encode_command

    die_with_parent()                  # a killed benchmark leaves no role spinning
    rclpy.init()
    node = rclpy.create_node(f"dds_floor_{name}", **NODE_OPTIONS)
    if name == "listener":
        node.create_subscription(PackState, "/dds_floor/state", lambda data: None, RECORDING_QOS["state"], raw=True)
        node.create_subscription(CoolingCommand, "/dds_floor/command", lambda data: None,
                                 RECORDING_QOS["cooling_command"], raw=True)
        try:
            rclpy.spin(node)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        return
    if name == "controller":
        publisher = node.create_publisher(CoolingCommand, "/dds_floor/command", COMMAND_QOS)
        subscription = node.create_subscription(PackState, "/dds_floor/state", lambda data: None, STATE_QOS, raw=True)
        wait, command = AnswerWait(node, subscription), encode_command((0, 0), 0, 0, 0.5, "floor", "controller")
        try:
            while rclpy.ok():              # rclpy's SIGINT / SIGTERM handler shuts the context down, raising nothing here
                if wait.next(1.0) is not None:
                    publisher.publish(command)
        except (KeyboardInterrupt, ExternalShutdownException, RCLError):
            pass                           # stopped by measure() (SIGINT) or by its death (SIGTERM)
        return
    publisher = node.create_publisher(PackState, "/dds_floor/state", STATE_QOS)
    subscription = node.create_subscription(CoolingCommand, "/dds_floor/command", lambda data: None, COMMAND_QOS,
                                            raw=True)
    wait = AnswerWait(node, subscription)
    encoder = StateEncoder("floor", NX, 0, ("floor", [], np.zeros(0), np.zeros(0)))
    u, w = np.linspace(0.0, 1.0, NX), np.zeros(NX)
    deadline = time.monotonic() + 60.0
    while publisher.get_subscription_count() < 1 + listeners or subscription.get_publisher_count() < 1:
        rclpy.spin_once(node, timeout_sec=0.05)
        if time.monotonic() > deadline:
            raise SystemExit("the other processes did not match within 60 s")
    time.sleep(1.0)
    loops, publishes = [], []
    for step in range(round_trips):
        data = encoder.encode((0, 0), 0, step, (0.0, 0.01, 0.0, 0.01), u, w, 0.5, -0.1, (False, False, False))
        start = time.perf_counter()
        publisher.publish(data)
        published = time.perf_counter()
        while wait.next(1.0) is None:
            publisher.publish(data)          # a lost sample cannot happen on reliable QoS; this keeps the loop alive
        loops.append(time.perf_counter() - start)
        publishes.append(published - start)
    measured = slice(round_trips // 10, None)
    loop, publish = np.array(loops[measured]), np.array(publishes[measured])
    print(f"DDS floor, {listeners} listener(s): {1.0 / loop.mean():.0f} round trips/s, p50 {1e3 * np.median(loop):.2f} "
          f"ms, p99 {1e3 * np.percentile(loop, 99):.2f} ms; a state's publish p50 {1e6 * np.median(publish):.0f} us",
          flush=True)


def measure(round_trips: int, listeners: int) -> None:
    """The three roles as processes; the plant's line printed."""
    command = [sys.executable, str(Path(__file__).resolve()), "--role"]
    environment = dict(os.environ, **{PARENT_PID_ENV: str(os.getpid())})
    others = [subprocess.Popen(command + ["controller"], env=environment)]
    others += [subprocess.Popen(command + ["listener"], env=environment) for _ in range(listeners)]
    try:
        subprocess.run(command + ["plant", "--round-trips", str(round_trips), "--listeners", str(listeners)],
                       check=True, timeout=300, env=environment)
    finally:
        for process in others:
            process.send_signal(signal.SIGINT)
        for process in others:
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:          # a role that did not stop: not the measurement's concern
                process.kill()
                process.wait()


@quiet_broken_pipe
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--round-trips", type=int, default=5000)
    parser.add_argument("--listeners", type=int, default=1)
    parser.add_argument("--role", choices=("plant", "controller", "listener"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.round_trips < 10 or args.listeners < 0:
        parser.error("--round-trips must be >= 10 and --listeners >= 0")
    os.environ.setdefault("ROS_DOMAIN_ID", "44")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    try:
        if args.role:
            role(args.role, args.round_trips, args.listeners)
            return
        for listeners in range(args.listeners + 1):
            measure(args.round_trips, listeners)
    except KeyboardInterrupt:
        raise SystemExit(130) from None


if __name__ == "__main__":
    sys.exit(main())
