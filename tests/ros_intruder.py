"""A hostile process on a run's domain and namespace, for the fault tests: forged states, summaries, commands.

    python tests/ros_intruder.py NAMESPACE COMMAND_RATE STATE_RATE TARGET

Waits until the run's controller is on the graph, then until it has heard one state and one
command of the run, and prints READY. TARGET ``plain``: commands go to NAMESPACE/cooling_command;
``run``: to the run's own command topic, found in the graph (cooling_command_<tag>). Until SIGINT
or SIGTERM it then publishes, as fast as asked: commands copying the controller's controller_id
and policy, cycling through valid sigmas for the current step and the next one, NaN, inf and a
stale step; states with wrong array lengths ((101, 50), (2, 2), (0, 0), (101, 102)) and
well-formed states of new episode numbers; and summaries copying the run's run_id (read from the
sim's command line in /proc, or its latched summary), ten a second (cumulative reward 12345.0,
policy "forged"). At the end it prints {"commands": N, "states": N, "summaries": N, "seconds": S}.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
from packcool_msgs.msg import CoolingCommand, EpisodeSummary, PackState

from packcool_ros.ros_common import COMMAND_QOS, EPISODE_QOS, NODE_OPTIONS, STATE_QOS

SHAPES = ((101, 50), (2, 2), (0, 0), (101, 102), (101, 101))


def sim_run_id(namespace: str) -> str | None:
    """The run_id:= parameter of a sim in ``namespace``, from the process table (world-readable)."""
    for entry in Path("/proc").iterdir():
        try:
            arguments = (entry / "cmdline").read_bytes().decode().split("\0")
        except (OSError, UnicodeDecodeError):
            continue
        if "packcool_sim.sim_node" in arguments and f"__ns:={namespace}" in arguments:
            return next((a.partition(":=")[2] for a in arguments if a.startswith("run_id:=")), None)
    return None


def main(namespace: str, command_rate: float, state_rate: float, target: str) -> None:
    rclpy.init()
    node = rclpy.create_node("intruder", namespace=namespace, **NODE_OPTIONS)
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    while not stop and not any(name == "controller" and space == namespace
                               for name, space in node.get_node_names_and_namespaces()):
        rclpy.spin_once(node, timeout_sec=0.05)
    run_topics: list[str] = []
    while not stop and not run_topics:
        run_topics = [name for name, _ in node.get_topic_names_and_types()
                      if name.startswith(f"{namespace}/cooling_command_")]
        rclpy.spin_once(node, timeout_sec=0.05)
    command_topic = run_topics[0] if target == "run" else f"{namespace}/cooling_command"
    seen: dict[str, object] = {}
    node.create_subscription(PackState, "state", lambda m: seen.__setitem__("state", (m.episode, m.step)), STATE_QOS)
    listener = node.create_subscription(CoolingCommand, run_topics[0], lambda m: seen.setdefault("command", m),
                                        COMMAND_QOS)
    node.create_subscription(EpisodeSummary, "episode", lambda m: seen.setdefault("run_id", m.run_id), EPISODE_QOS)
    commands = node.create_publisher(CoolingCommand, command_topic, COMMAND_QOS)
    states = node.create_publisher(PackState, "state", STATE_QOS)
    summaries = node.create_publisher(EpisodeSummary, "episode", EPISODE_QOS)
    while not stop and not ("state" in seen and "command" in seen):
        rclpy.spin_once(node, timeout_sec=0.05)
    run_id = sim_run_id(namespace)
    if run_id is not None:
        seen.setdefault("run_id", run_id)
    print("READY", flush=True)
    controller = seen.get("command")
    node.destroy_subscription(listener)        # the other intruder's flood is not ours to read
    sent = {"commands": 0, "states": 0, "summaries": 0}
    forged_commands: list[CoolingCommand] = []
    forged_states = [PackState(dt=0.01, dx=0.01, u=np.zeros(u_size), w=np.zeros(w_size), plant="pde")
                     for u_size, w_size in SHAPES]
    answered = None
    start = time.perf_counter()
    while not stop:
        rclpy.spin_once(node, timeout_sec=0)
        elapsed = time.perf_counter() - start
        if seen["state"] != answered:            # built once per step of the run, published many times
            answered = episode, step = seen["state"]
            stale = step - 3 if step >= 3 else step + 5
            forged_commands = [CoolingCommand(episode=episode, step=stale if kind == 4 else step + (kind == 1),
                                              sigma=(0.0, 1.0, float("nan"), float("inf"), 0.0, 0.5)[kind],
                                              policy=controller.policy, controller_id=controller.controller_id)
                               for kind in range(6)]
            for index, state in enumerate(forged_states):
                state.step = step
                state.episode = 100 + step if index == len(SHAPES) - 1 else episode   # a new episode number
        while sent["commands"] < elapsed * command_rate:
            commands.publish(forged_commands[sent["commands"] % len(forged_commands)])
            sent["commands"] += 1
        while sent["states"] < elapsed * state_rate:
            states.publish(forged_states[sent["states"] % len(forged_states)])
            sent["states"] += 1
        if "run_id" in seen and sent["summaries"] < 20 and sent["summaries"] < elapsed * 10:
            summaries.publish(EpisodeSummary(episode=2 + sent["summaries"], steps=1000, cumulative_reward=12345.0,
                                             policy="forged", run_id=seen["run_id"]))
            sent["summaries"] += 1
        time.sleep(0.0005)
    print(json.dumps(sent | {"seconds": time.perf_counter() - start}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), sys.argv[4])
