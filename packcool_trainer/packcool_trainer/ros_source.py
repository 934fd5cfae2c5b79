"""Rollout source over ROS: one or more simulator nodes in lockstep behind the vector-env interface.

``reset(seed)`` calls each sim's reset service; ``step_sigma(sigma)`` sends one CoolingCommand
per sim for its current step and spins until every sim has published its next state. Same-step
autoreset as PackCoolingVectorEnv: a terminal state goes to ``info["final_obs"]`` and the sim's
next episode's first state is returned. Every state taken is logged as (sim, episode, step) so
that tests can prove nothing was duplicated or skipped.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from packcool_msgs.msg import CoolingCommand, PackState
from packcool_msgs.srv import ResetEpisode
from rclpy.node import Node

from packcool_ros.ros_common import COMMAND_QOS, STATE_QOS
from packcool_sim.authenticity import RunKey, command_topic
from packcool_sim.plant import PlantParameters


class RolloutError(RuntimeError):
    """A simulator did not answer in time, or did not apply the commanded sigma."""


class RosRolloutSource:
    def __init__(self, node: Node, namespaces: list[str], params: PlantParameters, timeout: float = 10.0,
                 policy_name: str = "trainer", startup_timeout: float = 120.0) -> None:
        self.node, self.namespaces, self.params, self.timeout = node, namespaces, params, timeout
        # the first reset waits for the simulators to start (a process loading its compiled kernels on a loaded
        # machine took more than 10 s to offer its reset service); every later wait is ``timeout``
        self.startup_timeout, self.started = max(startup_timeout, timeout), False
        self.num_envs = len(namespaces)
        self.policy_name = policy_name
        self.controller_id = f"{node.get_fully_qualified_name()} pid {os.getpid()}"   # who commands, in summaries
        self.run_key = RunKey.from_environment()     # run_system.py's: its sims' states only, commands signed
        self.inbox: list[dict[tuple[int, int], PackState]] = [{} for _ in namespaces]
        self.current: list[PackState | None] = [None] * self.num_envs
        self.log: list[tuple[int, int, int]] = []        # (sim index, episode, step) of every state taken
        self.publishers = []
        self.sent: list[CoolingCommand | None] = [None] * len(namespaces)   # the last command to each sim
        self.clients = []
        for index, namespace in enumerate(namespaces):
            node.create_subscription(PackState, f"{namespace}/state", self._receiver(index), STATE_QOS)
            self.publishers.append(node.create_publisher(CoolingCommand, f"{namespace}/{command_topic(self.run_key)}",
                                                         COMMAND_QOS))
            self.clients.append(node.create_client(ResetEpisode, f"{namespace}/reset"))

    def _receiver(self, index: int):
        def receive(message: PackState) -> None:
            if self.run_key is not None and not self.run_key.state_is_authentic(message):
                return                                 # another publisher on the domain
            sent = self.sent[index]
            if sent is not None and (message.episode, message.step) == (sent.episode, sent.step):
                self.publishers[index].publish(sent)   # a re-send: the sim did not hear the command, so again
                return
            self.inbox[index][(message.episode, message.step)] = message
        return receive

    @property
    def wait_limit(self) -> float:
        """How long a wait for the simulators may last now: the start-up timeout until the first episode began."""
        return self.timeout if self.started else self.startup_timeout

    def _spin_until(self, condition, what: str) -> None:
        limit = self.wait_limit
        deadline = time.monotonic() + limit
        while not condition():
            if time.monotonic() > deadline:
                raise RolloutError(f"no answer from the simulator(s) within {limit:g} s while waiting for {what}")
            rclpy.spin_once(self.node, timeout_sec=0.01)

    def _take(self, index: int, episode: int, step: int) -> PackState:
        key = (episode, step)
        self._spin_until(lambda: key in self.inbox[index], f"{self.namespaces[index]} episode {episode} step {step}")
        message = self.inbox[index].pop(key)
        for stale in [k for k in self.inbox[index] if k <= key]:
            del self.inbox[index][stale]          # retransmissions of states already taken
        self.log.append((index, episode, step))
        return message

    def get_state(self) -> dict[str, Any]:
        """Simulators over ROS cannot be checkpointed from here: a resumed run starts new episodes."""
        return {}

    def set_state(self, state: dict[str, Any]) -> bool:
        return False

    def save_log(self, path: Path) -> None:
        """The (sim, episode, step) of every state taken, for tests that check nothing was lost."""
        np.save(path, np.asarray(self.log, dtype=np.int64).reshape(-1, 3))

    @staticmethod
    def _observation(message: PackState) -> np.ndarray:
        return np.concatenate([np.frombuffer(message.u, dtype=np.float64), np.frombuffer(message.w, dtype=np.float64)])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        for index, client in enumerate(self.clients):
            if not client.wait_for_service(timeout_sec=self.wait_limit):
                raise RolloutError(f"reset service {self.namespaces[index]}/reset not available within "
                                   f"{self.wait_limit:g} s")
        futures = []
        for index, client in enumerate(self.clients):
            request = ResetEpisode.Request()
            request.seed = -1 if seed is None else int(seed) + index
            futures.append(client.call_async(request))
        self._spin_until(lambda: all(f.done() for f in futures), "reset responses")
        for index, future in enumerate(futures):
            response = future.result()
            if not response.success:
                raise RolloutError(f"{self.namespaces[index]} refused the reset: {response.message}")
            self.inbox[index].clear()
            self.current[index] = self._take(index, response.state.episode, 0)
        self.started = True
        return np.stack([self._observation(m) for m in self.current]), {}

    def step_sigma(self, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        for index, publisher in enumerate(self.publishers):
            state = self.current[index]
            command = CoolingCommand(controller_id=self.controller_id)
            command.episode, command.step = state.episode, state.step
            command.sigma, command.policy = float(sigma[index]), self.policy_name
            if self.run_key is not None:
                command.authenticator = self.run_key.command_tag(command.episode, command.step, command.sigma,
                                                                 command.policy, command.controller_id)
            publisher.publish(command)
            self.sent[index] = command
        results = [self._take(i, self.current[i].episode, self.current[i].step + 1) for i in range(self.num_envs)]
        for index, message in enumerate(results):
            if message.fail_safe or abs(message.sigma - float(sigma[index])) > 1e-12:
                raise RolloutError(f"{self.namespaces[index]} applied sigma {message.sigma} (fail-safe "
                                     f"{message.fail_safe}) instead of the commanded {float(sigma[index])}: its watchdog "
                                     f"tripped; raise its command_timeout for training")
        rewards = np.array([m.reward for m in results])
        terminated = np.array([m.terminated for m in results])
        truncated = np.array([m.truncated for m in results])
        observations = np.stack([self._observation(m) for m in results])
        info: dict[str, Any] = {"sigma": np.asarray(sigma)}
        done = terminated | truncated
        if np.any(done):
            info["final_obs"] = observations.copy()
            info["_final_obs"] = done.copy()
            for index in np.flatnonzero(done):
                results[index] = self._take(index, results[index].episode + 1, 0)
                observations[index] = self._observation(results[index])
        self.current = results
        return observations, rewards, terminated, truncated, info
