"""Controller node: answers every PackState with a CoolingCommand from one policy.

Subscribes ``state``, publishes ``cooling_command`` and ``/diagnostics``; listens on ``checkpoint``
(CheckpointAnnouncement) to hot-reload a learned policy. The policy is built for the plant the
states describe (grid, dt and the parameters the plant reports by name) and rebuilt when that
changes; its own grid and parameters come from its checkpoint. The plant.* parameters
(plant.yaml, optional) supply only what states do not carry and are checked against the states;
a reported parameter this controller does not know is ignored with one warning. Malformed
states (bytes that are no PackState, wrong size, NaN, no dt) are rejected with a diagnostic and no
command. Each state gets one decision: a retransmit of the state just answered gets the same command again (the plant re-sends
because it did not hear it: at start-up, discovery matches the two directions at different times),
and a step counter that went back within its episode is not answered. States that queued up
(a realtime plant steps on its own clock) get one decision, for the newest: an older state that
a newer one of the run is queued behind is not answered (``superseded_states``), so the policy
always decides from the latest state. ``mpc_asynchronous`` (set by run_system.py --mode realtime)
makes mpc re-plan in a background thread and answer every state at once from its current plan.

    python -m packcool_controller.controller_node --ros-args -r __ns:=/pack -p policy:=hjbppo
"""

from __future__ import annotations

import os
import sys
import time
from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from packcool_msgs.msg import CheckpointAnnouncement, CoolingCommand, PackState
from rclpy.node import Node
from rclpy.subscription import Subscription

from packcool_controller.checkpoint import POLICY_ALGORITHMS, CheckpointError, load_for_policy
from packcool_controller.classical import Policy
from packcool_controller.names import POLICY_NAMES
from packcool_controller.policies import CALIBRATED, ReportedPlant, make_policy, mismatch_warning, unreported_inputs
from packcool_controller.ros_options import declare_controller_options
from packcool_ros.ros_common import (
    CHECKPOINT_QOS,
    COMMAND_QOS,
    DIAGNOSTIC_ERROR,
    DIAGNOSTIC_OK,
    DIAGNOSTIC_WARN,
    DIAGNOSTICS_QOS,
    NODE_OPTIONS,
    STATE_QOS,
    AnswerWait,
    NodeConfigError,
    all_finite,
    declare,
    diagnostic_array,
    drain,
    heard_by,
    node_names,
    run_node,
)
from packcool_ros.scheduling import declare_scheduler_slice
from packcool_ros.wire import State, WireError, decode_state, encode_command
from packcool_sim.authenticity import RunKey, command_topic
from packcool_sim.cli import quiet_broken_pipe
from packcool_sim.plant import PlantConfigError, PlantParameters
from packcool_sim.ros_plant import declare_plant_parameters

MATCH_SETTLE_SECONDS = 1.0     # after the command subscribers match, for their readers to match our writer


class ControllerNode(Node):
    """A thin shell: message in, policy call, message out."""

    def __init__(self) -> None:
        super().__init__("controller", **NODE_OPTIONS)
        declare_scheduler_slice(self)
        self.configured = declare_plant_parameters(self, stepper_limit=False)
        self.policy_name = declare(self, "policy", "hjbppo", f"one of {', '.join(POLICY_NAMES)}")
        self.checkpoint_path = declare(self, "checkpoint", "", "checkpoint file; empty = the shipped one")
        self.options = declare_controller_options(self)
        self.mpc_asynchronous = declare(
            self, "mpc_asynchronous", False, "mpc: re-plan in a background thread and answer each state at once "
            "from the current plan (a realtime plant; run_system.py --mode realtime sets it); false: re-plan before "
            "answering, exactly as evaluate does (lockstep)")
        if self.policy_name not in POLICY_NAMES:
            raise NodeConfigError(f"parameter policy must be one of {POLICY_NAMES}, got {self.policy_name!r}")
        self.loaded = None
        if self.checkpoint_path and self.policy_name not in POLICY_ALGORITHMS:
            raise NodeConfigError(f"parameter checkpoint is for the learned policies ({', '.join(POLICY_ALGORITHMS)}); "
                                  f"policy {self.policy_name} takes none")
        if self.policy_name in POLICY_ALGORITHMS:
            try:
                self.loaded = load_for_policy(self.checkpoint_path or None, self.policy_name)
            except CheckpointError as error:
                raise NodeConfigError(str(error)) from None
        try:   # built for the configured plant until the first state says which plant this is
            self.policy = self._build(self.configured, None)
        except ValueError as error:
            raise NodeConfigError(str(error)) from None
        self.plant: ReportedPlant | None = None
        self.deferred_episode = -1      # the episode in which reported parameters changed (adopted at the next)
        self.run_key = RunKey.from_environment()   # run_system.py's: answer only its sim's states, sign the commands
        self.command_publisher = self.create_publisher(CoolingCommand, command_topic(self.run_key), COMMAND_QOS)
        self.controller_id = f"{self.get_fully_qualified_name()} pid {os.getpid()}"
        self.command = b""           # the last command sent, as CDR bytes (packcool_ros.wire): a re-send sends it again
        self.unauthenticated = 0
        self.diagnostics_publisher = self.create_publisher(DiagnosticArray, "/diagnostics", DIAGNOSTICS_QOS)
        self.wait_for_command_subscribers = declare(
            self, "wait_for_command_subscribers", 0, "listen for states only once this many subscribers (the "
            "recorder and the sim: 2) are matched to the commands, so that none misses the first ones, also "
            "when this controller joins a running system", (0, 1000))
        self.wait_for_command_nodes = node_names(declare(
            self, "wait_for_command_nodes", "", "listen for states only once these nodes (comma-separated names, "
            "e.g. recorder,sim) subscribe to the commands and every command subscription is matched; unlike a "
            "count, another process's subscriptions do not satisfy it"), self.get_namespace())
        self.listen_timer, self.matched_since = None, None
        if self.wait_for_command_subscribers or self.wait_for_command_nodes:
            self.listen_timer = self.create_timer(0.02, self._listen_when_heard)
            state_topic = f"{self.get_namespace().rstrip('/')}/state (once its commands are heard)"
        else:
            state_topic = self._subscribe_states().topic_name
        self.create_subscription(CheckpointAnnouncement, "checkpoint", self.on_checkpoint, CHECKPOINT_QOS)
        self.latencies: deque[float] = deque(maxlen=2000)
        self.answered = 0
        self.rejected = 0
        self.rejected_reported = 0
        self.ignored = 0
        self.resent = 0
        self.superseded = 0
        self.reloads = 0
        self.reject_reason = ""       # the latest rejected state's reason
        self.order_problem = ""       # a step counter that went back, in this diagnostic period
        self.reload_problem = ""      # a failed hot reload, in this diagnostic period
        self.plant_note = "no state yet"
        self.last_answered: tuple[int, int] = (-1, -1)
        self.create_timer(1.0, self.publish_diagnostics)
        source = f" (checkpoint {self.loaded.path})" if self.loaded is not None and self.loaded.path else ""
        self.get_logger().info(f"controller ready: policy {self.policy_name}{source}, answering the states on "
                               f"{state_topic} with commands on {self.command_publisher.topic_name}")

    def _listen_when_heard(self) -> None:
        """Subscribe to states once the command subscribers are matched (the contract's start-up rule), and
        MATCH_SETTLE_SECONDS more: our writer counting a subscriber does not mean that subscriber's reader
        has matched our writer (discovery matches the two ends apart), and a volatile reader drops what
        comes first (a restarted controller's first command was once missing from the bag under load)."""
        if (self.command_publisher.get_subscription_count() < self.wait_for_command_subscribers
                or not heard_by(self, self.command_publisher, self.wait_for_command_nodes)):
            self.matched_since = None
            return
        now = time.monotonic()
        self.matched_since = self.matched_since or now
        if now - self.matched_since >= MATCH_SETTLE_SECONDS:
            self.destroy_timer(self.listen_timer)
            self.listen_timer = None
            self._subscribe_states()

    def _subscribe_states(self) -> Subscription:
        self.state_subscription = self.create_subscription(PackState, "state", self.on_states, STATE_QOS, raw=True)
        self.answer_wait = AnswerWait(self, self.state_subscription)
        return self.state_subscription

    def on_states(self, data: bytes) -> None:
        """The states queued now (``answer_states``), then each next state as it comes for a while (the lockstep hot
        path, AnswerWait: the plant's next state is the answer to the command just sent)."""
        self.answer_states(data)
        self.answer_wait.run(self._on_next_state)

    def _on_next_state(self, data: bytes) -> bool:
        self.answer_states(data)
        return True

    def answer_states(self, data: bytes) -> None:
        """This state and every one queued behind it: forged states from another process (500/s each from
        two intruders on a machine under load) cost an executor wait each otherwise, and the plant's
        states queued behind them until the answers came steps late (issue 26). Of the run's states taken
        together, only the newest gets a new decision (``superseded``): a realtime plant has moved on from
        the older ones, and answering each in turn (a re-plan each, for mpc) answered states of finished
        episodes while the current ones went unanswered. States are taken raw and read from their bytes
        (packcool_ros.wire: rclpy's deserialisation cost a third of the controller's time a step); bytes that
        are no PackState are rejected."""
        received = [data]
        drain(self.state_subscription, received.append)
        batch: list[State | WireError] = []
        for item in received:
            try:
                batch.append(decode_state(item))
            except WireError as error:
                batch.append(error)
        live = [not isinstance(state, WireError) and self._is_live(state) for state in batch]
        flags = superseded([(state.episode, state.step) if ok else None for state, ok in zip(batch, live)])
        for state, ok, is_superseded in zip(batch, live, flags):
            if isinstance(state, WireError):
                self._reject(f"malformed state ({state})")
            elif ok:
                self.on_state(state, is_superseded)

    def _is_live(self, message: State) -> bool:
        """A state of a running episode from the run's own plant (the others get no answer)."""
        if message.terminated or message.truncated:
            return False  # the episode is over: nothing to answer
        if self.run_key is not None and not self.run_key.state_is_authentic(message):
            self.unauthenticated += 1   # another publisher on the domain: no answer, no log line per message
            return False
        return True

    def _build(self, plant: PlantParameters, grid: np.ndarray | None) -> Policy:
        """A new policy for ``plant``, replacing the current one, whose background planner (mpc) stops first: two
        planners must not run numba's parallel kernels at once."""
        previous = getattr(self, "policy", None)
        if previous is not None and hasattr(previous, "close"):
            previous.close()
        policy = make_policy(self.policy_name, plant, self.loaded, grid=grid, options=self.options,
                             asynchronous=self.mpc_asynchronous)
        calibration = getattr(policy, "calibration", None)
        if calibration is not None and calibration is not getattr(previous, "calibration", None):
            self.get_logger().info(f"{self.policy_name}, plant-aware, on this plant's model: {calibration.note()}")
        elif previous is None and self.policy_name in CALIBRATED and not self.options.calibration_ics:
            self.get_logger().info(f"{self.policy_name}: calibration_ics 0: the checkpoint's own trigger "
                                   f"{policy.trigger if policy.trigger is not None else '(none)'}")
        return policy

    def _take(self, plant: ReportedPlant, new_episode: bool) -> str | None:
        """A plant description that differs from the one the policy was built for: adopted now at the start of
        an episode or when the grid or dt changed; parameters that change within an episode are adopted at the
        next one, so that the policy keeps its state (PI's integral, MPC's plan) and a plant whose reported
        values drift is not rebuilt every step. The reason if the description is invalid."""
        same_grid = self.plant is not None and (plant.nx, plant.x0, plant.dx, plant.dt) == (
            self.plant.nx, self.plant.x0, self.plant.dx, self.plant.dt)
        if new_episode or not same_grid:
            return self._adopt(plant)
        try:
            plant.parameters_for(self.configured)
        except (PlantConfigError, ValueError) as error:
            return f"plant description: {error}"
        if self.deferred_episode != self.last_answered[0]:
            self.deferred_episode = self.last_answered[0]
            self.get_logger().info(f"plant '{plant.name}' reports other parameters within episode "
                                   f"{self.deferred_episode}; the policy takes them at the next episode")
        return None

    def _adopt(self, plant: ReportedPlant) -> str | None:
        """Rebuild the policy for a plant seen for the first time; the reason if its description is invalid."""
        try:
            self.policy = self._build(plant.parameters_for(self.configured), plant.grid)
        except (PlantConfigError, ValueError) as error:
            return f"plant description: {error}"
        self.plant = plant
        self.get_logger().info(f"plant '{plant.name}': {plant.source_note()}")
        if plant.unknown_parameters:
            self.get_logger().warn(f"plant '{plant.name}' reports parameters this controller does not know, "
                                   f"ignored: {', '.join(plant.unknown_parameters)}")
        if unreported := unreported_inputs(self.policy, plant):
            self.get_logger().warn(f"plant '{plant.name}' does not report {', '.join(unreported)}, which the "
                                   f"plant-aware {self.policy_name} reads: it uses the plant.* values for them "
                                   "(plant.yaml or the defaults)")
        warning = mismatch_warning(self.policy, plant, self.configured)
        self.plant_note = "matches the checkpoint and plant.*" if warning is None else "differs (see the log)"
        if warning is not None:
            self.get_logger().warn(warning)
        return None

    def _reject(self, reason: str) -> None:
        self.rejected += 1
        self.reject_reason = reason
        self.get_logger().warn(f"rejected state: {reason}", throttle_duration_sec=1.0)

    def on_state(self, message: State, is_superseded: bool = False) -> None:
        """Answer one live state; ``is_superseded``: a newer state of the run is queued behind it, so it gets no new
        decision (a re-send of the state just answered still gets its command, a bad state its rejection)."""
        start = time.perf_counter()
        episode, step = self.last_answered
        if message.episode == episode and message.step == step:
            self.resent += 1        # the plant did not hear the answer: the same command again, no new decision
            self.command_publisher.publish(self.command)
            return
        if message.episode == episode and message.step < step:
            self.ignored += 1
            self.order_problem = f"episode {episode}: step {message.step} after step {step} was answered; ignored"
            return
        u, w = message.u, message.w
        if w.size != u.size:
            return self._reject(f"u has {u.size} and w {w.size} nodes: need the same number")
        if not all_finite(u, w):
            return self._reject("state contains NaN or inf")
        plant = ReportedPlant.of_state(message)
        if plant != self.plant and (problem := plant.problem()) is not None:
            return self._reject(problem)
        if is_superseded:
            self.superseded += 1
            return
        if plant != self.plant and (problem := self._take(plant, message.episode != episode)) is not None:
            return self._reject(problem)
        if message.episode != episode:
            self.policy.reset(1)
        if getattr(self.policy, "takes_step", False):     # mpc indexes its plan by the state's step
            sigma = float(np.asarray(self.policy(u[None], w[None], step=message.step)).reshape(-1)[0])
        else:
            sigma = float(np.asarray(self.policy(u[None], w[None])).reshape(-1)[0])
        if not np.isfinite(sigma):
            return self._reject("policy produced a non-finite sigma")
        sigma = min(max(sigma, 0.0), 1.0)
        tag = "" if self.run_key is None else self.run_key.command_tag(message.episode, message.step, sigma,
                                                                       self.policy_name, self.controller_id)
        self.command = encode_command(message.stamp, message.episode, message.step, sigma, self.policy_name,
                                      self.controller_id, tag)
        self.command_publisher.publish(self.command)
        self.answered += 1
        self.last_answered = (message.episode, message.step)
        self.latencies.append(time.perf_counter() - start)

    def on_checkpoint(self, message: CheckpointAnnouncement) -> None:
        accepted = POLICY_ALGORITHMS.get(self.policy_name)
        if accepted is None:
            return
        if message.algorithm not in accepted:
            self.get_logger().warn(f"ignoring the {message.algorithm} checkpoint {message.path}: policy "
                                   f"{self.policy_name} runs {' or '.join(accepted)} checkpoints only",
                                   throttle_duration_sec=60.0)
            return
        try:
            self.loaded = load_for_policy(message.path, self.policy_name)
            self.policy = self._build(self.configured, None)
        except (CheckpointError, ValueError) as error:
            self.reload_problem = f"reload failed: {error}"
            self.get_logger().error(f"keeping the current policy: {error}")
            return
        self.plant = None      # rebuilt for the plant (and warned about) at the next state
        self.reloads += 1
        self.get_logger().info(f"hot-reloaded {message.algorithm} checkpoint {message.path} "
                               f"({message.timesteps} steps)")

    def publish_diagnostics(self) -> None:
        """Level WARN while states are being rejected or arrive out of order, ERROR in the second of a failed reload."""
        latencies = np.asarray(self.latencies) * 1e3
        rejected_now = self.rejected - self.rejected_reported
        self.rejected_reported = self.rejected
        rejected = f"rejected {rejected_now} states in the last second: {self.reject_reason}" if rejected_now else ""
        problem = "; ".join(text for text in (self.reload_problem, rejected, self.order_problem) if text)
        level = DIAGNOSTIC_ERROR if self.reload_problem else DIAGNOSTIC_WARN if problem else DIAGNOSTIC_OK
        values = {"policy": self.policy_name, "answered": self.answered, "rejected_states": self.rejected,
                  "ignored_states": self.ignored, "superseded_states": self.superseded,
                  "unauthenticated_states": self.unauthenticated, "resent_commands": self.resent, "reloads": self.reloads,
                  "plant": self.plant_note,
                  "latency_p50_ms": f"{np.percentile(latencies, 50):.3f}" if latencies.size else "nan",
                  "latency_p99_ms": f"{np.percentile(latencies, 99):.3f}" if latencies.size else "nan",
                  "latency_max_ms": f"{latencies.max():.3f}" if latencies.size else "nan"}
        statistics = getattr(self.policy, "statistics", None)
        if statistics is not None:
            values |= {f"{self.policy_name}_{key}": value for key, value in statistics().items()}
        self.diagnostics_publisher.publish(diagnostic_array(self, self.get_fully_qualified_name(), level,
                                                            problem or "ok", values))
        self.order_problem = self.reload_problem = ""

    def close(self) -> None:
        """At shutdown (run_node, before the node is destroyed): stop the policy's background planner (mpc), waiting
        for a re-plan in flight (the thread never touches rclpy, whose context may be gone already), and print its
        re-plan statistics."""
        close = getattr(self.policy, "close", None)
        if close is None:
            return
        close()
        statistics = getattr(self.policy, "statistics", None)
        if statistics is not None:
            summary = ", ".join(f"{key} {value}" for key, value in statistics().items())
            # print, as the recorder does at shutdown: the logger's /rosout publisher is gone with the context
            print(f"controller: {self.policy_name} planner stopped: {summary}", file=sys.stderr, flush=True)


def superseded(keys: list[tuple[int, int] | None]) -> list[bool]:
    """For states taken together, in arrival order, each (episode, step) or None (not the run's): whether a later
    one of the run is newer, so that this one needs no decision of its own."""
    flags, newest = [False] * len(keys), None
    for index in range(len(keys) - 1, -1, -1):
        key = keys[index]
        if key is None:
            continue
        flags[index] = newest is not None and newest > key
        newest = key if newest is None else max(newest, key)
    return flags


@quiet_broken_pipe
def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(ControllerNode, args))


if __name__ == "__main__":
    sys.exit(main())
