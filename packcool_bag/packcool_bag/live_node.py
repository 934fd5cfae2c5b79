"""Live-view node (the packcool-live command): a running plant, served to Foxglove over its WebSocket protocol.

Subscribes to ``state``, ``cooling_command`` and ``episode`` of its namespace and serves them with
the foxglove-sdk WebSocket server (subprotocol ``foxglove.sdk.v1``) as JSON channels of the same
names (``/pack/state`` for namespace /pack):

    <ns>/state             episode, step, t, sigma, reward, episode_reward, fail_safe, terminated,
                           truncated, plant, u_mean, u_min, u_max, w_mean, and the profiles x, u, w
    <ns>/cooling_command   episode, step, sigma, policy, controller_id
    <ns>/episode           every field of each EpisodeSummary (header aside)

States and commands are forwarded at most ``max_rate`` times a second (0: every one); the first
and the last state of each episode always. The subscriptions are best effort (a slow viewer never
holds the plant back), so ``episode_reward`` sums the states received. Open it in Foxglove: Open
connection -> Foxglove WebSocket -> ws://HOST:PORT, then Layout -> Import from file ->
config/foxglove_layout.json (its panels name /pack/...; another namespace needs its paths edited).

    packcool-live --ros-args -r __ns:=/pack -p port:=8765
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import foxglove
import numpy as np
from packcool_msgs.msg import CoolingCommand, EpisodeSummary, PackState
from rclpy.node import Node

from packcool_ros.ros_common import EPISODE_QOS, NODE_OPTIONS, VIEWER_QOS, NodeConfigError, declare, run_node
from packcool_sim.authenticity import RunKey, command_topic
from packcool_sim.cli import quiet_broken_pipe

LAYOUT = Path(__file__).resolve().parents[2] / "config" / "foxglove_layout.json"
NUMBER, INTEGER, BOOLEAN, STRING = ({"type": kind} for kind in ("number", "integer", "boolean", "string"))
NUMBERS = {"type": "array", "items": NUMBER}
STATE_FIELDS = {"episode": INTEGER, "step": INTEGER, "t": NUMBER, "sigma": NUMBER, "reward": NUMBER,
                "episode_reward": NUMBER, "fail_safe": BOOLEAN, "terminated": BOOLEAN, "truncated": BOOLEAN,
                "plant": STRING, "u_mean": NUMBER, "u_min": NUMBER, "u_max": NUMBER, "w_mean": NUMBER,
                "x": NUMBERS, "u": NUMBERS, "w": NUMBERS}
COMMAND_FIELDS = {"episode": INTEGER, "step": INTEGER, "sigma": NUMBER, "policy": STRING, "controller_id": STRING}


def json_schema(name: str, properties: dict[str, dict]) -> foxglove.Schema:
    return foxglove.Schema(name=name, encoding="jsonschema",
                           data=json.dumps({"type": "object", "properties": properties}).encode())


def message_fields(message: object) -> dict[str, object]:
    """A ROS message's fields as JSON values (header left out; number arrays as lists)."""
    result = {}
    for name in message.get_fields_and_field_types():
        if name == "header":
            continue
        value = getattr(message, name)
        result[name] = value.tolist() if hasattr(value, "tolist") else list(value) if isinstance(value, list) else value
    return result


def state_fields(message: PackState, episode_reward: float) -> dict[str, object]:
    """The state channel's message: the scalars, profile statistics and the profiles with their node positions."""
    u, w = np.asarray(message.u, dtype=np.float64), np.asarray(message.w, dtype=np.float64)
    return {"episode": message.episode, "step": message.step, "t": message.t, "sigma": message.sigma,
            "reward": message.reward, "episode_reward": episode_reward, "fail_safe": message.fail_safe,
            "terminated": message.terminated, "truncated": message.truncated, "plant": message.plant,
            "u_mean": float(u.mean()) if u.size else float("nan"), "u_min": float(u.min()) if u.size else float("nan"),
            "u_max": float(u.max()) if u.size else float("nan"), "w_mean": float(w.mean()) if w.size else float("nan"),
            "x": (message.x0 + message.dx * np.arange(u.size)).tolist(), "u": u.tolist(), "w": w.tolist()}


class RateLimit:
    """At most ``rate`` events a second (0: no limit); ``allow(force=True)`` always passes and counts."""

    def __init__(self, rate: float) -> None:
        self.interval = 1.0 / rate if rate > 0 else 0.0
        self.last = -float("inf")

    def allow(self, force: bool = False) -> bool:
        now = time.monotonic()
        if force or now - self.last >= self.interval:
            self.last = now
            return True
        return False


class LiveNode(Node):
    """Forwards the namespace's states, commands and episode summaries to Foxglove WebSocket clients."""

    def __init__(self) -> None:
        super().__init__("live", **NODE_OPTIONS)
        host = declare(self, "host", "127.0.0.1", "address the WebSocket server binds (0.0.0.0: every interface)")
        port = declare(self, "port", 8765, "WebSocket port (0: any free port, logged at start)", (0, 65535))
        max_rate = declare(self, "max_rate", 30.0, "states and commands forwarded per second at most (0: all)",
                           (0.0, 100000.0))
        try:
            self.server = foxglove.start_server(name=f"packcool {self.get_namespace()}", host=host, port=port)
        except Exception as error:  # the SDK raises its own error types (address in use, bad host)
            raise NodeConfigError(f"cannot serve on {host}:{port}: {str(error).splitlines()[0]}") from None
        prefix = self.get_namespace().rstrip("/")
        self.channels = {
            "state": foxglove.Channel(f"{prefix}/state", schema=json_schema("packcool.LiveState", STATE_FIELDS),
                                      message_encoding="json"),
            "cooling_command": foxglove.Channel(f"{prefix}/cooling_command", message_encoding="json",
                                                schema=json_schema("packcool.LiveCommand", COMMAND_FIELDS)),
            "episode": foxglove.Channel(f"{prefix}/episode", message_encoding="json",
                                        schema=json_schema("packcool.EpisodeSummary", {})),
        }
        self.state_limit, self.command_limit = RateLimit(max_rate), RateLimit(max_rate)
        self.episode_rewards: dict[int, float] = {}
        self.forwarded = 0
        # in a run_system.py run (its key in the environment): the run's own command topic, and only its signed states
        self.key = RunKey.from_environment()
        self.create_subscription(PackState, "state", self.on_state, VIEWER_QOS)
        self.create_subscription(CoolingCommand, command_topic(self.key), self.on_command, VIEWER_QOS)
        self.create_subscription(EpisodeSummary, "episode", self.on_summary, EPISODE_QOS)
        self.get_logger().info(f"serving the Foxglove WebSocket protocol on ws://{host}:{self.server.port} "
                               f"(channels {prefix}/state, {prefix}/cooling_command, {prefix}/episode; "
                               f"layout {LAYOUT})")

    def on_state(self, message: PackState) -> None:
        if self.key is not None and not self.key.state_is_authentic(message):
            return  # another publisher's state: not shown as the run's
        if message.step == 0:
            self.episode_rewards = {message.episode: 0.0}
        else:
            self.episode_rewards[message.episode] = self.episode_rewards.get(message.episode, 0.0) + message.reward
        ends = message.step == 0 or message.terminated or message.truncated
        if self.state_limit.allow(force=ends):
            self.channels["state"].log(state_fields(message, self.episode_rewards[message.episode]))
            self.forwarded += 1

    def on_command(self, message: CoolingCommand) -> None:
        if self.key is not None and not self.key.command_is_authentic(message):
            return
        if self.command_limit.allow():
            self.channels["cooling_command"].log(message_fields(message))

    def on_summary(self, message: EpisodeSummary) -> None:
        self.channels["episode"].log(message_fields(message))

    def close(self) -> None:
        """Stop the server (called by run_node on SIGINT/SIGTERM)."""
        self.server.stop()
        print(f"live: forwarded {self.forwarded} states", file=sys.stderr, flush=True)


@quiet_broken_pipe
def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(LiveNode, args))


if __name__ == "__main__":
    sys.exit(main())
