"""Rollout source over ROS: one or more plant nodes in lockstep behind the vector-env interface.

``discover(seed)`` resets each plant and learns from its first state what is trained on: the grid,
dt and the parameters it reports (the rest from ``plant.*``, e.g. an identified plant file).
``reset(seed)`` and every episode end call each plant's reset service, the latter with initial
conditions drawn as PackCoolingVectorEnv draws them (plant i seeded with seed + i), so that one seed
gives the same episodes over ROS as locally; each reset asks for the watchdog ``command_timeout``
that the trainer's pauses need. ``step_sigma(sigma)`` sends one CoolingCommand per plant for its
current step (as CDR bytes, packcool_ros.wire) and spins until every plant has published its next state (taken
raw and read from the bytes: bytes that are no PackState are counted and ignored). Same-step autoreset as
PackCoolingVectorEnv: a terminal state goes to ``info["final_obs"]``, the new episode's first state is
returned. Every state taken is logged as (sim, episode, step), so that tests can prove nothing was
duplicated or skipped.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import rclpy
from gymnasium.utils import seeding
from packcool_msgs.msg import CoolingCommand, PackState
from packcool_msgs.srv import ResetEpisode
from rclpy.node import Node

from packcool_controller.grids import GridMap
from packcool_controller.policies import ReportedPlant
from packcool_ros.ros_common import COMMAND_QOS, STATE_QOS, AnswerWait, all_finite, drain
from packcool_ros.wire import State, WireError, decode_state, encode_command
from packcool_sim.authenticity import RunKey, command_topic
from packcool_sim.plant import PlantConfigError, PlantParameters, sample_coefficients

RESET_RESEND = 2.0     # [s] a reset request unanswered this long is sent again, then after 4 s, 8 s, ... (_reset)


class RolloutError(RuntimeError):
    """A simulator did not answer in time, or did not apply the commanded sigma."""


class RosRolloutSource:
    def __init__(self, node: Node, namespaces: list[str], params: PlantParameters, timeout: float = 10.0,
                 policy_name: str = "trainer", startup_timeout: float = 120.0, command_timeout: float = 300.0) -> None:
        """``params``: the configured plant (``plant.*``), for what the plants' states do not say."""
        self.node, self.namespaces, self.configured, self.timeout = node, namespaces, params, timeout
        self.command_timeout = command_timeout       # the watchdog each reset asks of a plant
        self.params: PlantParameters | None = None    # the plant trained on, set by discover()
        self.plant: ReportedPlant | None = None       # as its first state described it
        self.resample: GridMap | None = None          # plant nodes -> the training grid, where they differ
        self.rngs: list[np.random.Generator] = []     # initial conditions of the following episodes, per plant
        self.discovered: tuple[int, np.ndarray] | None = None   # (seed, observations) of discover()'s reset
        # the first reset waits for the simulators to start (a process loading its compiled kernels on a loaded
        # machine took more than 10 s to offer its reset service); every later wait is ``timeout``
        self.startup_timeout, self.started = max(startup_timeout, timeout), False
        self.num_envs = len(namespaces)
        self.policy_name = policy_name
        self.controller_id = f"{node.get_fully_qualified_name()} pid {os.getpid()}"   # who commands, in summaries
        self.run_key = RunKey.from_environment()     # run_system.py's: its sims' states only, commands signed
        self.inbox: list[dict[tuple[int, int], State]] = [{} for _ in namespaces]
        self.current: list[State | None] = [None] * self.num_envs
        self.malformed = 0                               # bytes on a state topic that were no PackState
        self.resent_resets = 0                           # reset requests sent again (a lost response)
        self.log: list[tuple[int, int, int]] = []        # (sim index, episode, step) of every state taken
        self.publishers = []
        self.sent: list[tuple[int, int, bytes] | None] = [None] * len(namespaces)   # the last command to each sim
        self.clients = []
        self.state_subscriptions = []
        for index, namespace in enumerate(namespaces):
            self.state_subscriptions.append(node.create_subscription(PackState, f"{namespace}/state",
                                                                     self._receiver(index), STATE_QOS, raw=True))
            self.publishers.append(node.create_publisher(CoolingCommand, f"{namespace}/{command_topic(self.run_key)}",
                                                         COMMAND_QOS))
            self.clients.append(node.create_client(ResetEpisode, f"{namespace}/reset"))
        self.state_wait = AnswerWait(node, *self.state_subscriptions)

    def _receiver(self, index: int):
        def receive(data: bytes) -> None:
            try:
                message = decode_state(data)
            except WireError as error:
                self.malformed += 1
                self.node.get_logger().warn(f"{self.namespaces[index]}/state: ignored bytes that are no PackState "
                                            f"({error}; {self.malformed} so far)", throttle_duration_sec=5.0)
                return
            if self.run_key is not None and not self.run_key.state_is_authentic(message):
                return                                 # another publisher on the domain
            sent = self.sent[index]
            if sent is not None and (message.episode, message.step) == sent[:2]:
                self.publishers[index].publish(sent[2])   # a re-send: the sim did not hear the command, so again
                return
            self.inbox[index][(message.episode, message.step)] = message
        return receive

    @property
    def wait_limit(self) -> float:
        """How long a wait for the simulators may last now: the start-up timeout until the first episode began."""
        return self.timeout if self.started else self.startup_timeout

    def _spin_until(self, condition, what: Callable[[], str], states_only: bool = False) -> None:
        """Spin until ``condition()``; ``what()`` names it in the error when it does not come in time;
        ``states_only``: wait on the state subscriptions alone, outside the executor (the lockstep hot path,
        AnswerWait: the executor's wait cost more than a plant's step)."""
        limit = self.wait_limit
        deadline = time.monotonic() + limit
        while not condition():
            if time.monotonic() > deadline:
                raise RolloutError(f"no answer from the simulator(s) within {limit:g} s while waiting for {what()}")
            if states_only:
                for subscription in self.state_wait.wait(0.01):
                    drain(subscription, subscription.callback)
            else:
                rclpy.spin_once(self.node, timeout_sec=0.01)

    def _take(self, index: int, episode: int, step: int) -> State:
        key = (episode, step)
        self._spin_until(lambda: key in self.inbox[index], lambda: f"{self.namespaces[index]} episode {episode} step "
                         f"{step}", states_only=True)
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

    def _observation(self, index: int, message: State) -> np.ndarray:
        """u and w on the training grid; a state whose grid or dt differs from the first one's is refused."""
        u, w = message.u, message.w
        plant = self.plant
        if plant is not None and (u.size != plant.nx or w.size != plant.nx or message.dt != plant.dt
                                  or message.x0 != plant.x0 or message.dx != plant.dx):
            raise RolloutError(f"{self.namespaces[index]} episode {message.episode} step {message.step}: u {u.size} "
                               f"and w {w.size} nodes, x0 {message.x0:g}, dx {message.dx:g}, dt {message.dt:g}; its "
                               f"first state had {plant.nx} nodes, x0 {plant.x0:g}, dx {plant.dx:g}, dt "
                               f"{plant.dt:g}: a plant's grid and dt must not change during training")
        if not (all_finite(u, w) and math.isfinite(message.reward)):
            raise RolloutError(f"{self.namespaces[index]} episode {message.episode} step {message.step}: the state "
                               f"holds NaN or inf (u, w or reward); training needs a plant that stays finite")
        if self.resample is not None:
            u, w = self.resample.states(u, w, self.params.inlet_temperature)
        return np.concatenate([u, w])

    def discover(self, seed: int) -> tuple[PlantParameters, str]:
        """Reset every plant (seed + i) and take the plant trained on from the first states: their grid (the
        plant's nodes where they span [0, 1], else ``plant.nx`` nodes the states are resampled onto), their dt
        and the parameters they report, the rest as configured. Returns it and one line on where it comes from."""
        messages = self._reset_all(seed)
        plants = [ReportedPlant.of_state(message) for message in messages]
        for namespace, plant in zip(self.namespaces, plants):
            if (problem := plant.problem()) is not None:
                raise RolloutError(f"{namespace}: its first state cannot be trained on: {problem}")
        if any(plant != plants[0] for plant in plants):
            raise RolloutError("the simulators report different plants (grid, dt or parameters): "
                               + "; ".join(f"{ns} {p.nx} nodes dt {p.dt:g}" for ns, p in zip(self.namespaces, plants)))
        plant = self.plant = plants[0]
        try:
            params = plant.parameters_for(self.configured)
        except PlantConfigError as error:
            raise RolloutError(f"{self.namespaces[0]}: its reported parameters: {error}") from None
        grid = f"its {plant.nx} nodes"
        if abs(plant.x0) > 1e-9 or abs(plant.x0 + (plant.nx - 1) * plant.dx - 1.0) > 1e-9:
            params = params.from_dict(params.to_dict() | {"nx": self.configured.nx,
                                                          "fourier_modes": self.configured.fourier_modes},
                                      stepper_limit=False)
            self.resample = GridMap.between(plant.grid, params.x)
            grid = f"its {plant.nx} nodes on [{plant.x0:g}, {plant.grid[-1]:g}] resampled onto {params.nx} on [0, 1]"
        self.params = params
        for rng in self.rngs:            # the draw the plant made from seed + i (PackCoolingVectorEnv's first)
            sample_coefficients(rng, params)
        self.current = messages
        self.discovered = (seed, np.stack([self._observation(i, m) for i, m in enumerate(messages)]))
        note = (f"training on plant '{plant.name}' ({grid}, dt {plant.dt:g}); {plant.source_note()}")
        return params, note

    def validation_label(self) -> str:
        """What validation scores on over ROS: packcool's model of the plant, not the plant itself."""
        plant = self.plant
        reports = plant is not None and any(name not in plant.unknown_parameters for name in plant.named[0])
        return (f"model of plant '{plant.name if plant else '?'}' (packcool's PDE with "
                + ("the parameters it reports)" if reports else "the plant.* parameters: it reports none)"))

    def _reset_all(self, seed: int | None) -> list[State]:
        """Reset every plant with seed + i (None: each plant's own next seed); their first states."""
        for index, client in enumerate(self.clients):
            if not client.wait_for_service(timeout_sec=self.wait_limit):
                raise RolloutError(f"reset service {self.namespaces[index]}/reset not available within "
                                   f"{self.wait_limit:g} s (the trainer resets every episode: docs/plant-interface.md)")
        self.rngs = [seeding.np_random(None if seed is None else int(seed) + i)[0] for i in range(self.num_envs)]
        messages = self._reset(list(range(self.num_envs)), [ResetEpisode.Request(
            seed=-1 if seed is None else int(seed) + index) for index in range(self.num_envs)])
        self.started = True
        return messages

    def _reset(self, indices: list[int], requests: list[ResetEpisode.Request]) -> list[State]:
        """Send the reset requests (with this trainer's command timeout) and take each new episode's first state.

        A request unanswered after RESET_RESEND seconds is sent again, then after twice as long, and so on:
        wait_for_service sees a service's request reader, and its response writer can match this client's reader
        later, so the first response can be lost (seen once in a clean-clone test run). Only the latest request's
        response is taken: a plant answers its requests in order, so that response names the episode the plant is
        in (the same seed or coefficients: the same episode); a slow plant that answers all of them has started
        an empty episode for each earlier one (in its bag as episodes of 0 steps). The backoff keeps a plant whose
        every reset outlasts RESET_RESEND from being asked faster than it answers."""
        for request in requests:
            request.command_timeout = float(self.command_timeout)
        futures = [self.clients[index].call_async(request) for index, request in zip(indices, requests)]
        interval = RESET_RESEND
        resend_at = time.monotonic() + interval

        def answered() -> bool:
            nonlocal interval, resend_at
            if all(future.done() for future in futures):
                return True
            if time.monotonic() > resend_at:
                for position, (index, request) in enumerate(zip(indices, requests)):
                    if not futures[position].done():
                        self.clients[index].remove_pending_request(futures[position])
                        futures[position] = self.clients[index].call_async(request)
                        self.resent_resets += 1
                interval *= 2.0
                resend_at = time.monotonic() + interval
            return False

        self._spin_until(answered, lambda: "reset responses")
        states = []
        for index, future in zip(indices, futures):
            response = future.result()
            if not response.success:
                raise RolloutError(f"{self.namespaces[index]} refused the reset: {response.message}")
            self.inbox[index] = {key: m for key, m in self.inbox[index].items() if key[0] > response.state.episode
                                 or key == (response.state.episode, 0)}
            states.append(self._take(index, response.state.episode, 0))
        return states

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        if self.params is None:
            raise RolloutError("discover() the plant before resetting")
        if self.discovered is not None and self.discovered[0] == seed:     # discover() just did this reset
            observations, self.discovered = self.discovered[1], None
            return observations, {}
        self.discovered = None
        messages = self._reset_all(seed)
        for rng in self.rngs:
            sample_coefficients(rng, self.params)
        self.current = messages
        return np.stack([self._observation(i, m) for i, m in enumerate(messages)]), {}

    def step_sigma(self, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        for index, publisher in enumerate(self.publishers):
            episode, step, value = self.current[index].episode, self.current[index].step, float(sigma[index])
            tag = "" if self.run_key is None else self.run_key.command_tag(episode, step, value, self.policy_name,
                                                                           self.controller_id)
            command = encode_command((0, 0), episode, step, value, self.policy_name, self.controller_id, tag)
            publisher.publish(command)
            self.sent[index] = (episode, step, command)
        results = [self._take(i, self.current[i].episode, self.current[i].step + 1) for i in range(self.num_envs)]
        for index, message in enumerate(results):
            if message.fail_safe or abs(message.sigma - float(sigma[index])) > 1e-12:
                raise RolloutError(f"{self.namespaces[index]} applied sigma {message.sigma} (fail-safe "
                                     f"{message.fail_safe}) instead of the commanded {float(sigma[index])}: its watchdog "
                                     f"tripped; raise its command_timeout for training")
        rewards = np.array([m.reward for m in results])
        terminated = np.array([m.terminated for m in results])
        truncated = np.array([m.truncated for m in results])
        observations = np.stack([self._observation(i, m) for i, m in enumerate(results)])
        info: dict[str, Any] = {"sigma": np.asarray(sigma)}
        done = terminated | truncated
        if np.any(done):
            info["final_obs"] = observations.copy()
            info["_final_obs"] = done.copy()
            ended = [int(index) for index in np.flatnonzero(done)]
            requests = [ResetEpisode.Request(seed=-1, coefficients=sample_coefficients(self.rngs[index],
                                                                                     self.params).tolist())
                        for index in ended]
            for index, message in zip(ended, self._reset(ended, requests)):
                results[index] = message
                observations[index] = self._observation(index, message)
        self.current = results
        return observations, rewards, terminated, truncated, info
