"""Simulator node: the plant behind ROS topics (a thin shell around packcool_sim.plant, or around
packcool_sim.lumped with ``plant_model: lumped``).

Publishes ``state`` (PackState), ``episode`` (EpisodeSummary), ``/clock`` and ``/diagnostics``;
subscribes ``cooling_command`` (CoolingCommand); serves ``reset`` (ResetEpisode).
Modes: ``lockstep`` steps once per valid command for the current step; ``realtime`` steps on a
timer at rate x real_time_factor with the latest valid command, one that answers a state of the
current episode at most ``max_command_lag`` steps old. In both, no valid command within
``command_timeout`` wall seconds applies ``fail_safe_sigma`` (default 1.0, full cooling) and
raises a WARN diagnostic until commands return. The first sender whose command is applied commands
the plant; another sender is refused while that one is live (see docs/plant-interface.md).
With ``namespaces`` one process runs several plants, a sim node each (a trainer's sims; docs/system.md).

    python -m packcool_sim.sim_node --ros-args -r __ns:=/pack --params-file config/plant.yaml --params-file config/sim.yaml
"""

from __future__ import annotations

import math
import sys
import time
from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from packcool_msgs.msg import CoolingCommand, EpisodeSummary, PackState
from packcool_msgs.srv import ResetEpisode
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from packcool_ros.ros_common import (
    CLOCK_QOS,
    COMMAND_SUBSCRIPTION_QOS,
    DIAGNOSTIC_OK,
    DIAGNOSTIC_WARN,
    DIAGNOSTICS_QOS,
    EPISODE_QOS,
    NODE_OPTIONS,
    STATE_QOS,
    AnswerWait,
    NodeConfigError,
    SharedAnswerWait,
    declare,
    diagnostic_array,
    drain,
    float_array,
    heard_by,
    node_names,
    relative_namespaces,
    run_node,
)
from packcool_ros.scheduling import declare_scheduler_slice
from packcool_ros.wire import Command, StateEncoder, WireError, decode_command
from packcool_sim.authenticity import RunKey, command_topic
from packcool_sim.cli import quiet_broken_pipe
from packcool_sim.lumped import LumpedPack, LumpedParameters
from packcool_sim.plant import Plant, Stepper, sample_coefficients
from packcool_sim.ros_plant import declare_plant_parameters

MODES = ("lockstep", "realtime")


PLANT_MODELS = ("pde", "lumped")
MAX_CATCH_UP = 10       # realtime: most steps one timer tick may do to catch up with wall time
LATENCY_WINDOW = 5000   # commands kept for the latency percentiles in /diagnostics
MALFORMED = Command(0, 0, math.nan, "", "", "")   # what a refusal names for bytes that are not a CoolingCommand


class SimNode(Node):
    """One simulated pack; several run side by side under different namespaces, in processes of their own or,
    with ``namespaces``, in one process (sim_nodes)."""

    def __init__(self, namespace: str | None = None) -> None:
        """``namespace``: this node's, in place of the process's (one of several plants of one process)."""
        local = {} if namespace is None else {"cli_args": ["--ros-args", "-r", f"__ns:={namespace}"]}
        super().__init__("sim", **NODE_OPTIONS, **local)
        plant_namespaces(self)                  # declared on each plant's node too: -p namespaces is no unknown name
        declare_scheduler_slice(self)
        self.params = declare_plant_parameters(self)
        self.mode = declare(self, "mode", "lockstep", "lockstep or realtime")
        if self.mode not in MODES:
            raise NodeConfigError(f"parameter mode must be one of {MODES}, got {self.mode!r}")
        self.rate = declare(self, "rate", 1.0 / self.params.dt, "realtime: steps per second at real_time_factor 1",
                            (1e-3, 1e6))
        self.real_time_factor = declare(self, "real_time_factor", 1.0, "realtime: speed-up over wall time", (1e-3, 1e4))
        self.configured_command_timeout = declare(self, "command_timeout", 0.5, "watchdog: wall seconds without a "
                                                  "valid command (a reset may ask for another, for its episode)",
                                                  (1e-3, 3600.0))
        self.command_timeout = self.configured_command_timeout     # this episode's
        self.start_next_episode = declare(self, "start_next_episode", True, "after an episode ends, start the next; "
                                          "false: wait for a reset (a trainer that resets every episode)")
        self.fail_safe_sigma = declare(self, "fail_safe_sigma", 1.0, "sigma applied when the watchdog trips", (0.0, 1.0))
        self.base_seed = declare(self, "seed", 0, "episode k draws its initial condition with seed + k", (0, 2**31 - 1))
        self.max_episodes = declare(self, "episodes", 0, "stop stepping after this many episodes (0 = never)", (0, 10**9))
        self.plant_name = declare(self, "plant_name", "", "name published in PackState.plant (default: plant_model)")
        self.clock_topic = declare(self, "clock_topic", "/clock", "where sim time is published")
        self.retransmit_interval = declare(self, "retransmit_interval", 0.1,
                                           "lockstep: republish the waiting state after this many wall seconds",
                                           (0.001, 3600.0))
        self.startup_grace = declare(self, "startup_grace", 30.0,
                                     "wall seconds the watchdog waits for the very first command", (0.0, 3600.0))
        self.max_command_lag = declare(self, "max_command_lag", 5,
                                       "realtime: steps a command's state may lag the current step", (0, 10**6))
        self.run_id = declare(self, "run_id", "", "copied into every EpisodeSummary (run_system.py sets one per run)")
        self.run_key = RunKey.from_environment()    # run_system.py's: sign what is published, apply only signed commands
        plant_model = declare(self, "plant_model", "pde", "pde (the PDE stepper) or lumped (N cells, scipy ODEs)")
        cells = declare(self, "cells", 8, "lumped plant: number of cells", (2, 1000))
        conductance = declare(self, "conductance", 0.5, "lumped plant: cell-to-cell conductance [1/s]", (0.0, 1e6))
        if plant_model not in PLANT_MODELS:
            raise NodeConfigError(f"parameter plant_model must be one of {PLANT_MODELS}, got {plant_model!r}")
        self.plant_name = self.plant_name or plant_model
        self.plant: Plant
        if plant_model == "lumped":
            self.plant = LumpedPack(self.params, LumpedParameters(cells=cells, conductance=conductance))
            x0, dx = float(self.plant.x[0]), self.plant.dx
        else:
            self.plant = Stepper(self.params)
            x0, dx = 0.0, self.params.dx
        # one throwaway step: loading the stepper's compiled kernel took 0.9 s at the first step, which a realtime
        # run then caught up on in a burst of 10 states whose answers came too late (rejected commands)
        self.plant.advance(*self.plant.initial_state(np.zeros(1)), np.zeros(1))
        parameter_names, parameter_values = self.params.report()
        self.signed_plant = (self.plant_name, parameter_names, parameter_values, ())   # what the state tag covers
        self.state_message = PackState(dt=self.params.dt, x0=x0, dx=dx, plant=self.plant_name,
                                       parameter_names=list(parameter_names), parameter_values=list(parameter_values))
        self.state_message.header.frame_id = self.plant_name
        self.state_encoder: StateEncoder | None = None   # the states published, as CDR bytes (packcool_ros.wire)
        self.state_publisher = self.create_publisher(PackState, "state", STATE_QOS)
        self.episode_publisher = self.create_publisher(EpisodeSummary, "episode", EPISODE_QOS)
        self.clock_publisher = self.create_publisher(Clock, self.clock_topic, CLOCK_QOS)
        self.diagnostics_publisher = self.create_publisher(DiagnosticArray, "/diagnostics", DIAGNOSTICS_QOS)
        self.command_subscription = self.create_subscription(CoolingCommand, command_topic(self.run_key),
                                                             self.on_commands,
                                                             COMMAND_SUBSCRIPTION_QOS, raw=True)
        self.answer_wait = AnswerWait(self, self.command_subscription) if self.mode == "lockstep" else None
        self.create_service(ResetEpisode, "reset", self.on_reset)
        self.episode = -1
        self.total_steps = 0
        self.rejected_total = 0
        self.fail_safe_total = 0
        self.fail_safe_active = False
        self.late_steps = 0      # realtime: steps done after their deadline (caught up)
        self.missed_steps = 0    # realtime: steps dropped, more than MAX_CATCH_UP behind
        self.finished = False
        self.last_command_wall = time.monotonic()
        self.state_published_wall = time.monotonic()
        self.last_retransmit_wall = time.monotonic()
        self.latest_sigma: float | None = None
        self.started_wall = time.monotonic()
        self.commands_seen = False
        self.latest_policy = ""
        self.latest_command_step = -1        # realtime: the step the applied command answered
        self.owner: str | None = None        # controller_id of the sender that commands the plant
        self.applied: tuple | None = None    # (episode, step, controller_id, sigma) of the last applied command
        self.duplicate_commands = 0          # the applied command again: its sender answered a retransmit
        self.last_reject_log = 0.0
        self.command_latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)   # lockstep: state -> command [s]
        self.wait_for_subscribers = declare(self, "wait_for_subscribers", 0,
                                            "publish the first state once this many state subscribers and a "
                                            "command publisher are matched (or after startup_grace)", (0, 1000))
        self.wait_for_nodes = node_names(declare(
            self, "wait_for_nodes", "", "publish the first state once these nodes (comma-separated names, e.g. "
            "recorder,controller) subscribe to it and every state subscription is matched (or after startup_grace); "
            "unlike a count, another process's subscriptions do not satisfy it"), self.get_namespace())
        self.step = 0
        self.start_timer = None
        if self.wait_for_subscribers or self.wait_for_nodes:
            self.finished = True                       # nothing steps before the first episode
            self.start_timer = self.create_timer(0.02, self._start_when_listened)
        else:
            self._start_episode(self.base_seed, None)
        self.create_timer(1.0, self.publish_diagnostics)
        if self.mode == "lockstep":
            period = min(self.configured_command_timeout / 4.0, self.retransmit_interval / 2.0, 0.05)
            self.create_timer(period, self.lockstep_watchdog)
        else:
            self.tick_period = 1.0 / (self.rate * self.real_time_factor)
            self.realtime_origin, self.realtime_steps = time.monotonic(), 0
            self.create_timer(self.tick_period, self.realtime_tick)
        self.get_logger().info(f"sim ready: plant {plant_model}, mode {self.mode}, nodes {self.plant.params.nx}, "
                               f"dt {self.params.dt}, "
                               f"inlet {self.params.inlet}, fail-safe sigma {self.fail_safe_sigma}")

    # ------------------------------------------------------------------ episodes
    def _start_when_listened(self) -> None:
        listening = (self.state_publisher.get_subscription_count() >= self.wait_for_subscribers
                     and heard_by(self, self.state_publisher, self.wait_for_nodes)
                     and self.command_subscription.get_publisher_count() >= 1)
        if listening or time.monotonic() - self.started_wall > self.startup_grace:
            self.destroy_timer(self.start_timer)
            self.start_timer = None
            self.finished = False
            self._start_episode(self.base_seed, None)

    def _start_episode(self, seed: int, coefficients: np.ndarray | None, command_timeout: float = 0.0) -> None:
        """Episode + 1 from ``seed`` or explicit ``coefficients``; its watchdog ``command_timeout`` (0: configured)."""
        self.episode += 1
        self.command_timeout = command_timeout or self.configured_command_timeout
        if coefficients is None:
            coefficients = sample_coefficients(np.random.default_rng(seed), self.params)
            self.seed = seed
        else:
            self.seed = -1
        self.coefficients = coefficients
        self.u, self.w = self.plant.initial_state(coefficients)
        self.step = 0
        self.cumulative_reward = 0.0
        self.u_min, self.u_max, self.u_sum = float(self.u.min()), float(self.u.max()), float(self.u.mean())
        self.sigma_sum = 0.0
        self.rejected_episode = 0
        self.fail_safe_episode = 0
        self.last_sigma, self.last_reward, self.terminated, self.truncated = 0.0, 0.0, False, False
        self.last_fail_safe = False
        self.episode_controllers: dict[str, None] = {}   # ordered set of "<controller_id> (<policy>)"
        self.latest_command_step = -1
        self.publish_state()

    def _stamp(self) -> tuple[int, int]:
        """(sec, nanosec) of the simulation time of the current state."""
        sim_time = self.total_steps * self.params.dt
        return int(sim_time), int(round((sim_time - int(sim_time)) * 1e9)) % 1_000_000_000

    def _state_message(self) -> PackState:
        """The current state as a PackState (the reset service's answer); one message object is reused."""
        message = self.state_message
        message.header.stamp.sec, message.header.stamp.nanosec = self._stamp()
        message.episode, message.step = self.episode, self.step
        message.t = self.step * self.params.dt
        message.u, message.w = float_array(self.u), float_array(self.w)
        message.sigma, message.reward = self.last_sigma, self.last_reward
        message.terminated, message.truncated, message.fail_safe = self.terminated, self.truncated, self.last_fail_safe
        if self.run_key is not None:
            message.authenticator = self.run_key.state_tag(
                message.episode, message.step, message.t, message.dt, message.x0, message.dx, self.u, self.w,
                message.sigma, message.reward, (message.terminated, message.truncated, message.fail_safe),
                self.signed_plant)
        return message

    def _state_bytes(self) -> bytes:
        """The current state as PackState CDR bytes: the fields _state_message writes, without a rosidl message
        (filling one and rclpy's serialisation cost ~20 us a step, the template's copy ~5)."""
        message, stamp, t = self.state_message, self._stamp(), self.step * self.params.dt
        flags = (self.terminated, self.truncated, self.last_fail_safe)
        tag = "" if self.run_key is None else self.run_key.state_tag(
            self.episode, self.step, t, message.dt, message.x0, message.dx, self.u, self.w, self.last_sigma,
            self.last_reward, flags, self.signed_plant)
        encoder = self.state_encoder
        if encoder is None or encoder.nx != len(self.u) or encoder.authenticator_length != len(tag):
            encoder = self.state_encoder = StateEncoder(self.plant_name, len(self.u), len(tag), (
                self.plant_name, list(message.parameter_names), np.asarray(message.parameter_values), np.zeros(0)))
        return encoder.encode(stamp, self.episode, self.step, (t, message.dt, message.x0, message.dx), self.u,
                              self.w, self.last_sigma, self.last_reward, flags, tag)

    def publish_state(self) -> None:
        self.state_publisher.publish(self._state_bytes())
        self.state_published_wall = time.monotonic()
        if self.clock_publisher.get_subscription_count():   # sim time for whoever uses it
            clock = Clock()
            clock.clock.sec, clock.clock.nanosec = self._stamp()
            self.clock_publisher.publish(clock)

    def advance(self, sigma: float, fail_safe: bool) -> None:
        """Step the plant with sigma; publish the state; end and restart episodes."""
        if self.finished:
            return
        result = self.plant.advance(self.u, self.w, np.array([sigma]))
        self.u, self.w = result.u[0], result.w[0]
        self.step += 1
        self.total_steps += 1
        self.last_sigma, self.last_reward, self.last_fail_safe = sigma, float(result.reward[0]), fail_safe
        self.cumulative_reward += self.last_reward
        self.terminated = bool(result.terminated[0])
        self.truncated = self.step >= self.params.episode_steps and not self.terminated
        self.publish_state()                    # the answer first (lockstep waits for it), the episode's statistics after
        self.u_min, self.u_max = min(self.u_min, float(self.u.min())), max(self.u_max, float(self.u.max()))
        self.u_sum += float(self.u.mean())
        self.sigma_sum += sigma
        if fail_safe:
            self.fail_safe_episode += 1
            self.fail_safe_total += 1
        if self.terminated or self.truncated:
            self.publish_summary()
            if self.max_episodes and self.episode + 1 >= self.max_episodes:
                self.finished = True
                self.get_logger().info(f"finished {self.max_episodes} episode(s)")
            elif not self.start_next_episode:
                self.finished = True          # until a reset starts the next
            else:
                self._start_episode(self.base_seed + self.episode + 1, None)

    def publish_summary(self) -> None:
        summary = EpisodeSummary()
        summary.header.stamp.sec, summary.header.stamp.nanosec = self._stamp()
        summary.episode, summary.seed = self.episode, self.seed
        summary.coefficients = float_array(self.coefficients)
        summary.steps, summary.cumulative_reward = self.step, self.cumulative_reward
        summary.u_min, summary.u_max, summary.u_mean = self.u_min, self.u_max, self.u_sum / (self.step + 1)
        summary.sigma_mean = self.sigma_sum / max(self.step, 1)
        summary.rejected_commands, summary.fail_safe_steps = self.rejected_episode, self.fail_safe_episode
        summary.terminated, summary.truncated, summary.policy = self.terminated, self.truncated, self.latest_policy
        summary.controllers, summary.run_id = list(self.episode_controllers), self.run_id
        if self.run_key is not None:
            summary.authenticator = self.run_key.summary_tag(summary)
        self.episode_publisher.publish(summary)
        self.get_logger().info(f"episode {self.episode} ended after {self.step} steps: "
                               f"cumulative reward {self.cumulative_reward:.3f}")

    # ------------------------------------------------------------------ commands
    def reject(self, reason: str, message: Command) -> None:
        """Count a refused command; log at most once a second (a flood must stay cheap to refuse)."""
        self.rejected_total += 1
        self.rejected_episode += 1
        now = time.monotonic()
        if now - self.last_reject_log >= 1.0:
            self.last_reject_log = now
            what = ("rejected bytes that are no command" if message is MALFORMED else
                    f"rejected command from {message.controller_id or 'an unnamed sender'} (episode {message.episode}, "
                    f"step {message.step}, sigma {message.sigma!r})")
            self.get_logger().warn(f"{what}: {reason}; {self.rejected_total} rejected so far")

    def on_commands(self, data: bytes) -> None:
        """This command and every one queued behind it (a flood must not delay the controller's); in lockstep, then
        the answers to the states this publishes, each as it comes (the hot path, AnswerWait), for a while."""
        self.on_command(data)
        drain(self.command_subscription, self.on_command)
        if self.answer_wait is not None and not self.finished:
            self.answer_wait.run(self._on_answer)

    def _on_answer(self, data: bytes) -> bool:
        self.on_command(data)         # a flood's commands come here one by one, as drain would take them
        return not self.finished

    def on_command(self, data: bytes) -> None:
        """Apply a valid command for the current state; refuse (and count) anything else.

        The subscription is raw: the checks read the fields from the bytes (packcool_ros.wire), so
        refusing a flood costs a few microseconds a message, not a rosidl message's construction."""
        try:
            message = decode_command(data)
        except WireError as error:
            return self.reject(f"malformed message ({error})", MALFORMED)
        sigma = message.sigma
        if (message.episode, message.step, message.controller_id, sigma) == self.applied:
            self.duplicate_commands += 1    # the state was re-sent while its answer was on the way: not an error
            return
        if not 0.0 <= sigma <= 1.0:                         # also false for NaN
            return self.reject("sigma is not finite" if not math.isfinite(sigma) else "sigma outside [0, 1]", message)
        if message.episode != self.episode:
            return self.reject(f"answers episode {message.episode}, current is {self.episode}", message)
        if self.mode == "lockstep":
            if message.step != self.step:
                return self.reject(f"answers step {message.step}, current is step {self.step}", message)
        elif not max(self.step - self.max_command_lag, self.latest_command_step) <= message.step <= self.step:
            return self.reject(f"answers step {message.step}, current is step {self.step} (realtime accepts steps "
                               f"{max(self.step - self.max_command_lag, self.latest_command_step)}..{self.step})",
                               message)
        if self.run_key is not None and not self.run_key.command_is_authentic(message):
            return self.reject("not signed with this run's key (another process on the domain)", message)
        now = time.monotonic()
        if message.controller_id != self.owner:
            if self.owner is not None and now - self.last_command_wall <= self.command_timeout:
                return self.reject(f"{self.owner or 'an unnamed sender'} commands this plant", message)
            if self.owner is not None:
                self.get_logger().warn(f"{message.controller_id or 'an unnamed sender'} takes over from "
                                       f"{self.owner or 'an unnamed sender'} (silent for {self.command_timeout} s)")
            self.owner = message.controller_id
        self.episode_controllers[f"{message.controller_id} ({message.policy})"] = None
        self.latest_policy = message.policy
        self.latest_sigma = sigma
        self.latest_command_step = message.step
        self.applied = (message.episode, message.step, message.controller_id, sigma)
        self.commands_seen = True
        self.last_command_wall = now
        if self.fail_safe_active:
            self.fail_safe_active = False
            self.get_logger().info("valid commands again: leaving fail-safe")
        if self.mode == "lockstep":
            self.command_latencies.append(now - self.state_published_wall)
            self.advance(sigma, fail_safe=False)

    def _trip_watchdog(self) -> None:
        if not self.fail_safe_active:
            self.fail_safe_active = True
            self.get_logger().warn(f"no valid command for {self.command_timeout} s: applying fail-safe sigma "
                                   f"{self.fail_safe_sigma}")
            self.publish_diagnostics()

    def _in_startup_grace(self) -> bool:
        """Before the first command ever, give controllers time to start (sim time does not pass)."""
        return not self.commands_seen and time.monotonic() - self.started_wall < self.startup_grace

    def lockstep_watchdog(self) -> None:
        """Republish a state nobody answered (a subscriber may have joined late); trip the fail-safe."""
        if self.finished:
            return
        now = time.monotonic()
        waited = now - self.state_published_wall
        if self._in_startup_grace() or waited <= self.command_timeout:
            if now - self.last_retransmit_wall > self.retransmit_interval and waited > self.retransmit_interval:
                self.last_retransmit_wall = now
                self.state_publisher.publish(self._state_bytes())
            return
        self._trip_watchdog()
        self.advance(self.fail_safe_sigma, fail_safe=True)

    def realtime_tick(self) -> None:
        """Do every step whose deadline has passed: sim time stays locked to wall time x factor.

        A late timer tick catches up (those steps count as ``late_steps``); more than
        MAX_CATCH_UP steps behind, the backlog is dropped (``missed_steps``) and the clock re-based.
        """
        now = time.monotonic()
        if self.finished:
            return
        if self._in_startup_grace():
            self.realtime_origin, self.realtime_steps = now, 0
            return
        due = round((now - self.realtime_origin) / self.tick_period) - self.realtime_steps   # jitter < half a tick
        if due > MAX_CATCH_UP:
            self.missed_steps += due - MAX_CATCH_UP
            self.realtime_steps += due - MAX_CATCH_UP
            due = MAX_CATCH_UP
        if due > 1:
            self.late_steps += due - 1
        for _ in range(due):
            self.realtime_steps += 1
            if self.latest_sigma is None or now - self.last_command_wall > self.command_timeout:
                self._trip_watchdog()
                self.advance(self.fail_safe_sigma, fail_safe=True)
            else:
                self.advance(self.latest_sigma, fail_safe=False)

    # ------------------------------------------------------------------ reset service
    def on_reset(self, request: ResetEpisode.Request, response: ResetEpisode.Response) -> ResetEpisode.Response:
        if self.start_timer is not None:           # an explicit reset replaces the automatic first episode,
            self.destroy_timer(self.start_timer)   # which would otherwise start later, mid-way through this one
            self.start_timer = None
        coefficients = np.asarray(request.coefficients, dtype=np.float64)
        timeout = float(request.command_timeout)
        if not (math.isfinite(timeout) and 0.0 <= timeout <= 3600.0):
            response.success = False
            response.message = f"command_timeout must lie in [0, 3600] s (0: the plant's own), got {timeout}"
            return response
        if coefficients.size:
            if coefficients.size > self.params.fourier_modes or not np.all(np.isfinite(coefficients)):
                response.success = False
                response.message = (f"coefficients must be finite and at most {self.params.fourier_modes} values, "
                                    f"got {coefficients.size}")
                return response
            self.finished = False
            self._start_episode(-1, coefficients, timeout)
        else:
            seed = request.seed if request.seed >= 0 else self.base_seed + self.episode + 1
            self.finished = False
            self._start_episode(int(seed), None, timeout)
        response.success, response.message = True, ""
        response.state = self._state_message()
        return response

    # ------------------------------------------------------------------ diagnostics
    def publish_diagnostics(self) -> None:
        level = DIAGNOSTIC_WARN if self.fail_safe_active else DIAGNOSTIC_OK
        text = f"fail-safe sigma {self.fail_safe_sigma} applied: no valid command" if self.fail_safe_active else "running"
        if self.finished:
            text = "finished" if self.max_episodes and self.episode + 1 >= self.max_episodes else "waiting for a reset"
        values = {"mode": self.mode, "episode": self.episode, "step": self.step, "total_steps": self.total_steps,
                  "commanded_by": self.owner if self.owner is not None else "-",
                  "rejected_commands": self.rejected_total, "duplicate_commands": self.duplicate_commands,
                  "fail_safe_steps": self.fail_safe_total,
                  "late_steps": self.late_steps, "missed_steps": self.missed_steps, "fail_safe_active": self.fail_safe_active}
        if self.command_latencies:
            latency_ms = 1e3 * np.asarray(self.command_latencies)
            values["command_latency_p50_ms"] = f"{np.percentile(latency_ms, 50):.3f}"
            values["command_latency_p99_ms"] = f"{np.percentile(latency_ms, 99):.3f}"
        self.diagnostics_publisher.publish(diagnostic_array(self, self.get_fully_qualified_name(), level, text, values))


def plant_namespaces(node: Node) -> list[str]:
    """The namespaces of the plants this process runs, relative to its own ("": one plant, in its namespace)."""
    return relative_namespaces("namespaces", declare(
        node, "namespaces", [""], "run one plant under each of these namespaces, relative to the process's (\"\": "
        "its own), each its own sim node with these parameters in this one process, e.g. [sim0, sim1, sim2, sim3] "
        "for a trainer's sims (seeds included: a trainer's resets give each plant its own episodes)"))


def sim_nodes() -> SimNode | list[SimNode]:
    """The process's sim node, or with ``namespaces`` one per plant: their commands are waited for together in
    lockstep (SharedAnswerWait), so that a trainer's commands to all of them are answered at one wake-up (4 sims
    in one process took half the CPU per step of 4 processes; docs/findings.md)."""
    probe = Node("sim", **NODE_OPTIONS)       # the sim's name and namespace: its parameters resolve as the sim's
    try:
        spaces, base = plant_namespaces(probe), probe.get_namespace().rstrip("/")
    finally:
        probe.destroy_node()
    if spaces == [""]:
        return SimNode()
    nodes: list[SimNode] = []
    try:
        for space in spaces:
            nodes.append(SimNode(f"{base}/{space}" if space else base or "/"))
    except Exception:
        for node in nodes:
            node.destroy_node()
        raise
    if nodes[0].mode == "lockstep":
        shared = SharedAnswerWait(nodes[0], [(node.command_subscription, node.on_command) for node in nodes])
        for node in nodes:
            node.answer_wait = shared
    return nodes


@quiet_broken_pipe
def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(sim_nodes, args))


if __name__ == "__main__":
    sys.exit(main())
