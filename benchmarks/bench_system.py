"""ROS system benchmark (prints figures; not a test): closed-loop speed and timing across processes.

    python benchmarks/bench_system.py [--lockstep-steps 5000] [--realtime-seconds 10]

1. lockstep: sim + PI controller + recorder as separate processes; steps/s over the run and the
   state-to-command latency (state received -> its command received, both seen by this process).
2. realtime at 100 Hz and 1 kHz (rate x real-time factor): steps published against steps expected,
   and the sim's own missed-tick count from /diagnostics.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / "config"


def node(module: str, namespace: str, node_file: str | None, **parameters: object) -> list[str]:
    command = [sys.executable, "-m", module, "--ros-args", "-r", f"__ns:={namespace}",
               "--params-file", str(CONFIG / "plant.yaml")]
    if node_file:
        command += ["--params-file", str(CONFIG / node_file)]
    for name, value in parameters.items():
        command += ["-p", f"{name}:={value}"]
    return command


class Group:
    """Node processes of one benchmark case, stopped with SIGINT at the end."""

    def __init__(self, logs: Path) -> None:
        self.logs, self.processes = logs, []

    def start(self, name: str, command: list[str]) -> None:
        log = (self.logs / f"{name}.log").open("w")
        self.processes.append(subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, cwd=REPO))

    def stop(self) -> None:
        for process in self.processes:
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
        for process in self.processes:
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()


def spin_for(rclpy, ros_node, seconds: float, until=lambda: False) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and not until():
        rclpy.spin_once(ros_node, timeout_sec=0.01)


def lockstep(rclpy, ros_node, logs: Path, steps: int) -> dict[str, float]:
    from packcool_msgs.msg import CoolingCommand, PackState

    from packcool_sim.ros_common import COMMAND_QOS, STATE_QOS

    namespace = "/bench_lockstep"
    state_seen: dict[tuple[int, int], float] = {}
    latencies: list[float] = []

    def on_state(message: PackState) -> None:
        state_seen.setdefault((message.episode, message.step), time.perf_counter())

    def on_command(message: CoolingCommand) -> None:
        sent = state_seen.get((message.episode, message.step))
        if sent is not None:
            latencies.append(time.perf_counter() - sent)

    subscriptions = [ros_node.create_subscription(PackState, f"{namespace}/state", on_state, STATE_QOS),
                     ros_node.create_subscription(CoolingCommand, f"{namespace}/cooling_command", on_command, COMMAND_QOS)]
    group = Group(logs)
    episodes = max(1, int(np.ceil(steps / 1000)))
    group.start("recorder", node("packcool_bag.recorder_node", namespace, None, bag_path=str(logs / "bag")))
    group.start("controller", node("packcool_controller.controller_node", namespace, "controller.yaml", policy="pi"))
    time.sleep(1.5)
    group.start("sim", node("packcool_sim.sim_node", namespace, "sim.yaml", mode="lockstep", episodes=episodes))
    spin_for(rclpy, ros_node, 60, until=lambda: len(state_seen) > 0)
    spin_for(rclpy, ros_node, 600, until=lambda: len(state_seen) >= episodes * 1001)
    group.stop()
    for subscription in subscriptions:
        ros_node.destroy_subscription(subscription)
    times = np.sort(np.fromiter(state_seen.values(), dtype=float))
    latency = np.asarray(latencies) * 1e3
    return {"steps": len(times) - episodes, "seconds": times[-1] - times[0],
            "steps_per_s": (len(times) - episodes) / (times[-1] - times[0]),
            "latency_p50_ms": float(np.percentile(latency, 50)), "latency_p99_ms": float(np.percentile(latency, 99))}


def realtime(rclpy, ros_node, logs: Path, rate: float, seconds: float) -> dict[str, float]:
    from diagnostic_msgs.msg import DiagnosticArray
    from packcool_msgs.msg import PackState

    from packcool_sim.ros_common import DIAGNOSTICS_QOS, STATE_QOS

    namespace = f"/bench_rt{int(rate)}"
    steps: set[tuple[int, int]] = set()
    first: list[float] = []
    missed: list[int] = []

    def on_state(message: PackState) -> None:
        if not first:
            first.append(time.perf_counter())
        steps.add((message.episode, message.step))

    def on_diagnostics(message: DiagnosticArray) -> None:
        for status in message.status:
            if namespace in status.name or status.name.endswith("sim"):
                values = {kv.key: kv.value for kv in status.values}
                if "missed_ticks" in values and namespace.strip("/") in status.name:
                    missed.append(int(values["missed_ticks"]))

    subscriptions = [ros_node.create_subscription(PackState, f"{namespace}/state", on_state, STATE_QOS),
                     ros_node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, DIAGNOSTICS_QOS)]
    group = Group(logs)
    group.start("controller_rt", node("packcool_controller.controller_node", namespace, "controller.yaml", policy="pi"))
    time.sleep(1.5)
    episodes = int(np.ceil(rate * (seconds + 5) / 1000)) + 1
    group.start("sim_rt", node("packcool_sim.sim_node", namespace, "sim.yaml", mode="realtime", rate=float(rate),
                               episodes=episodes))
    spin_for(rclpy, ros_node, 60, until=lambda: bool(first))
    spin_for(rclpy, ros_node, 3.0)                        # settle past start-up
    start_steps, start = len(steps), time.perf_counter()
    start_missed = missed[-1] if missed else 0
    spin_for(rclpy, ros_node, seconds)
    elapsed, received = time.perf_counter() - start, len(steps) - start_steps
    spin_for(rclpy, ros_node, 1.2)                        # one more diagnostics message
    group.stop()
    for subscription in subscriptions:
        ros_node.destroy_subscription(subscription)
    expected = rate * elapsed
    return {"rate": rate, "expected": expected, "received": received,
            "missed_pct": 100.0 * max(0.0, expected - received) / expected,
            "sim_missed_ticks": (missed[-1] - start_missed) if missed else -1}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--lockstep-steps", type=int, default=5000)
    parser.add_argument("--realtime-seconds", type=float, default=10.0)
    args = parser.parse_args()
    os.environ.setdefault("ROS_DOMAIN_ID", "43")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy

    rclpy.init()
    ros_node = rclpy.create_node("bench_system")
    with tempfile.TemporaryDirectory() as folder:
        logs = Path(folder)
        result = lockstep(rclpy, ros_node, logs, args.lockstep_steps)
        print(f"lockstep, sim + PI controller + recorder: {result['steps']} steps in {result['seconds']:.2f} s = "
              f"{result['steps_per_s']:.0f} steps/s; state-to-command latency p50 {result['latency_p50_ms']:.2f} ms, "
              f"p99 {result['latency_p99_ms']:.2f} ms", flush=True)
        for rate in (100.0, 1000.0):
            result = realtime(rclpy, ros_node, logs, rate, args.realtime_seconds)
            print(f"realtime {rate:.0f} Hz: {result['received']} of {result['expected']:.0f} expected steps in "
                  f"{args.realtime_seconds:.0f} s, missed {result['missed_pct']:.2f}% "
                  f"(sim's missed-tick count {result['sim_missed_ticks']})", flush=True)
    ros_node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
