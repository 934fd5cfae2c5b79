"""What the lockstep loop's messages cost to read and write: rclpy's messages vs the raw bytes (packcool_ros.wire).

    .venv/bin/python benchmarks/bench_wire.py [--rate 20000] [--seconds 5]

Prints (1) the in-process cost of one decode of a CoolingCommand (the sim) and of a 101-node
PackState (the controller, the trainer), rclpy.serialization vs packcool_ros.wire, and of one
encode of each (a rosidl message filled and serialised vs the wire's encoders: what publishing a
message costs before DDS); (2) for a second process publishing commands at --rate, the CPU this
process spends per command taken (DDS threads included) and the rate it keeps up with, taking
deserialised messages vs raw bytes.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", "97")

import numpy as np  # noqa: E402
import rclpy  # noqa: E402
from packcool_msgs.msg import CoolingCommand, PackState  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402

from packcool_ros.ros_common import COMMAND_QOS, COMMAND_SUBSCRIPTION_QOS, NODE_OPTIONS, float_array  # noqa: E402
from packcool_ros.wire import StateEncoder, decode_command, decode_state, encode_command  # noqa: E402
from packcool_sim.cli import quiet_broken_pipe
from packcool_sim.plant import PlantParameters  # noqa: E402

COMMAND = CoolingCommand(episode=0, step=5, sigma=0.5, policy="pi", controller_id="/pack/controller pid 4242",
                         authenticator="ab" * 32)


def cost_us(work, repeats: int = 20_000) -> float:
    start = time.perf_counter()
    for _ in range(repeats):
        work()
    return (time.perf_counter() - start) / repeats * 1e6


def message_costs() -> dict[str, tuple[float, float]]:
    """(rclpy us, wire us) of each way a lockstep step reads or writes a message."""
    names, values = PlantParameters().report()
    u, w = np.linspace(0.0, 1.0, 101), np.linspace(-1.0, 0.0, 101)
    state = PackState(dt=0.01, dx=0.01, plant="pde", parameter_names=list(names), parameter_values=list(values))
    state.header.frame_id = "pde"
    encoder = StateEncoder("pde", 101, 0, ("pde", list(names), np.asarray(values), np.zeros(0)))

    def fill_and_serialise() -> bytes:
        state.episode, state.step, state.t, state.sigma, state.reward = 0, 5, 0.05, 0.5, -1.0
        state.u, state.w = float_array(u), float_array(w)
        return serialize_message(state)

    data, command = fill_and_serialise(), serialize_message(COMMAND)
    return {
        "decode a CoolingCommand": (cost_us(lambda: deserialize_message(command, CoolingCommand)),
                                    cost_us(lambda: decode_command(command))),
        "decode a PackState": (cost_us(lambda: deserialize_message(data, PackState)), cost_us(lambda: decode_state(data))),
        "encode a PackState": (cost_us(fill_and_serialise), cost_us(lambda: encoder.encode(
            (0, 0), 0, 5, (0.05, 0.01, 0.0, 0.01), u, w, 0.5, -1.0, (False, False, False)))),
        "encode a CoolingCommand": (cost_us(lambda: serialize_message(COMMAND)), cost_us(lambda: encode_command(
            (0, 0), 0, 5, 0.5, COMMAND.policy, COMMAND.controller_id, COMMAND.authenticator))),
    }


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


@quiet_broken_pipe
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rate", type=float, default=20_000.0, help="commands/s the other process publishes")
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--publish", action="store_true", help=argparse.SUPPRESS)
    options = parser.parse_args()
    if options.publish:
        return publish(options.rate, options.seconds)
    for what, (message_us, wire_us) in message_costs().items():
        print(f"{what}: rclpy {message_us:.1f} us, wire {wire_us:.1f} us")
    rclpy.init()
    for raw in (False, True):
        cpu_us, rate = take_cost(raw, options.rate, options.seconds)
        print(f"take {'raw + wire.decode_command' if raw else 'as rclpy messages'}: {cpu_us:.1f} us of CPU a command, "
              f"{rate:.0f} commands/s taken (offered {options.rate:.0f}/s)")
    rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
