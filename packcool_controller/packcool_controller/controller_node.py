"""Controller node: answers every PackState with a CoolingCommand from one policy.

Subscribes ``state``, publishes ``cooling_command`` and ``/diagnostics``; listens on ``checkpoint``
(CheckpointAnnouncement) to hot-reload a learned policy. Malformed states (wrong size, NaN) are
rejected with a diagnostic and no command; a plant whose grid or parameters differ from the
checkpoint's is warned about once.

    python -m packcool_controller.controller_node --ros-args -r __ns:=/pack -p policy:=hjbppo
"""

from __future__ import annotations

import sys
import time
from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from packcool_msgs.msg import CheckpointAnnouncement, CoolingCommand, PackState
from rclpy.node import Node

from packcool_controller.checkpoint import CheckpointError
from packcool_controller.policies import POLICY_NAMES, make_policy, resampling_matrix
from packcool_sim.ros_common import (COMMAND_QOS, DIAGNOSTIC_ERROR, DIAGNOSTIC_OK, DIAGNOSTIC_WARN, DIAGNOSTICS_QOS,
                                     LATCHED_QOS, NODE_OPTIONS, STATE_QOS, NodeConfigError, declare, declare_plant_parameters,
                                     diagnostic_array, run_node)


class ControllerNode(Node):
    """A thin shell: message in, policy call, message out."""

    def __init__(self) -> None:
        super().__init__("controller", **NODE_OPTIONS)
        self.params = declare_plant_parameters(self)
        self.policy_name = declare(self, "policy", "hjbppo", f"one of {', '.join(POLICY_NAMES)}")
        self.checkpoint = declare(self, "checkpoint", "", "checkpoint file; empty = the shipped one")
        self.constant_sigma = declare(self, "constant_sigma", 0.18, "sigma of the constant policy", (0.0, 1.0))
        self.kp = declare(self, "kp", 1.0, "PI proportional gain", (-1e6, 1e6))
        self.ki = declare(self, "ki", 10.0, "PI integral gain", (-1e6, 1e6))
        self.mpc_options = {"horizon": declare(self, "mpc_horizon", 200, "mpc: steps planned ahead", (1, 100000)),
                            "replan_interval": declare(self, "mpc_replan_interval", 10, "mpc: steps between re-plans",
                                                       (1, 100000)),
                            "iterations": declare(self, "mpc_iterations", 30, "mpc: L-BFGS-B iterations per re-plan",
                                                  (1, 100000))}
        if self.policy_name not in POLICY_NAMES:
            raise NodeConfigError(f"parameter policy must be one of {POLICY_NAMES}, got {self.policy_name!r}")
        self.policy = self._load(self.checkpoint or None)
        self.command_publisher = self.create_publisher(CoolingCommand, "cooling_command", COMMAND_QOS)
        self.command = CoolingCommand()   # reused for every answer (fields overwritten)
        self.resampled_grid: tuple | None = None
        self.resampling = np.eye(self.params.nx)
        self.diagnostics_publisher = self.create_publisher(DiagnosticArray, "/diagnostics", DIAGNOSTICS_QOS)
        self.create_subscription(PackState, "state", self.on_state, STATE_QOS)
        self.create_subscription(CheckpointAnnouncement, "checkpoint", self.on_checkpoint, LATCHED_QOS)
        self.latencies: deque[float] = deque(maxlen=2000)
        self.answered = 0
        self.rejected = 0
        self.reloads = 0
        self.last_problem = ""
        self.mismatch_warned = False
        self.current_episode = -1
        self.last_answered: tuple[int, int] = (-1, -1)
        self.create_timer(1.0, self.publish_diagnostics)
        self.get_logger().info(f"controller ready: policy {self.policy_name}")

    def _load(self, checkpoint: str | None):
        try:
            return make_policy(self.policy_name, self.params, checkpoint, constant_sigma=self.constant_sigma,
                               kp=self.kp, ki=self.ki, mpc_options=self.mpc_options)
        except (CheckpointError, ValueError) as error:
            raise NodeConfigError(str(error)) from None

    def _check_plant(self, message: PackState) -> None:
        """Warn once if the plant differs from the one the checkpoint was trained on."""
        checkpoint = getattr(self.policy, "checkpoint", None)
        if checkpoint is None or self.mismatch_warned:
            return
        trained = checkpoint.plant
        seen = np.asarray(message.plant_parameters)
        expected = np.array([trained.diffusion, trained.resistance, trained.inlet_temperature, trained.heat_rate])
        problems = []
        if len(message.u) != trained.nx or abs(message.dx - trained.dx) > 1e-12:
            problems.append(f"grid nx={len(message.u)} dx={message.dx:g} vs trained nx={trained.nx} dx={trained.dx:g}")
        if abs(message.dt - trained.dt) > 1e-12:
            problems.append(f"dt {message.dt:g} vs trained {trained.dt:g}")
        if seen.shape == expected.shape and not np.allclose(seen, expected, rtol=1e-9, atol=1e-12):
            problems.append(f"[D, R, U, k] = {seen.tolist()} vs trained {expected.tolist()}")
        if problems:
            self.mismatch_warned = True
            self.get_logger().warn("plant differs from the checkpoint's: " + "; ".join(problems))

    def _reject(self, reason: str) -> None:
        self.rejected += 1
        self.last_problem = reason
        self.get_logger().warn(f"rejected state: {reason}", throttle_duration_sec=1.0)

    def on_state(self, message: PackState) -> None:
        start = time.perf_counter()
        if message.terminated or message.truncated:
            return  # the episode is over: nothing to answer
        if (message.episode, message.step) == self.last_answered:
            return  # a retransmitted state we already answered
        u = np.frombuffer(message.u, dtype=np.float64) if len(message.u) else np.zeros(0)
        w = np.frombuffer(message.w, dtype=np.float64) if len(message.w) else np.zeros(0)
        if u.size < 2 or w.size != u.size:
            return self._reject(f"u has {u.size} and w {w.size} nodes: need the same number, at least 2")
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(w)) and np.isfinite(message.x0)
                and np.isfinite(message.dx) and message.dx > 0):
            return self._reject("state contains NaN or inf, or a grid spacing that is not > 0")
        grid = (u.size, message.x0, message.dx)
        if grid != (self.params.nx, 0.0, self.params.dx):
            if grid != self.resampled_grid:
                self.resampled_grid = grid
                self.resampling = resampling_matrix(message.x0 + message.dx * np.arange(u.size), self.params.x)
                self.get_logger().warn(f"plant grid has {u.size} nodes from x0={message.x0:g} with dx={message.dx:g}; "
                                       f"resampling to the policy's {self.params.nx} nodes by linear interpolation")
            u, w = self.resampling @ u, self.resampling @ w
        self._check_plant(message)
        if message.step == 0 or message.episode != self.current_episode:
            self.policy.reset(1)
            self.current_episode = message.episode
        sigma = float(np.asarray(self.policy(u[None], w[None])).reshape(-1)[0])
        if not np.isfinite(sigma):
            return self._reject("policy produced a non-finite sigma")
        command = self.command
        command.header.stamp = message.header.stamp
        command.episode, command.step = message.episode, message.step
        command.sigma = min(max(sigma, 0.0), 1.0)
        command.policy = self.policy_name
        self.command_publisher.publish(command)
        self.answered += 1
        self.last_answered = (message.episode, message.step)
        self.latencies.append(time.perf_counter() - start)

    def on_checkpoint(self, message: CheckpointAnnouncement) -> None:
        if self.policy_name in ("constant", "pi", "bang-bang", "mpc"):
            return
        try:
            self.policy = make_policy(self.policy_name, self.params, message.path)
        except (CheckpointError, ValueError) as error:
            self.last_problem = f"reload failed: {error}"
            self.get_logger().error(f"keeping the current policy: {error}")
            return
        self.reloads += 1
        self.mismatch_warned = False
        self.get_logger().info(f"hot-reloaded {message.algorithm} checkpoint {message.path} ({message.timesteps} steps)")

    def publish_diagnostics(self) -> None:
        latencies = np.asarray(self.latencies) * 1e3
        level = DIAGNOSTIC_OK if not self.last_problem else DIAGNOSTIC_WARN
        if self.last_problem.startswith("reload failed"):
            level = DIAGNOSTIC_ERROR
        values = {"policy": self.policy_name, "answered": self.answered, "rejected_states": self.rejected,
                  "reloads": self.reloads,
                  "latency_p50_ms": f"{np.percentile(latencies, 50):.3f}" if latencies.size else "nan",
                  "latency_p99_ms": f"{np.percentile(latencies, 99):.3f}" if latencies.size else "nan"}
        self.diagnostics_publisher.publish(diagnostic_array(self, self.get_fully_qualified_name(), level,
                                                            self.last_problem or "ok", values))
        self.last_problem = ""


def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(ControllerNode, args))


if __name__ == "__main__":
    main()
