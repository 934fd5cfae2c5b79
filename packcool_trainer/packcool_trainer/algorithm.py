"""What PPO, HJB value iteration and HJBPPO share: networks on flat parameters, Adam, the
learning-rate schedule, optimiser state, the compiled collection step and the update's epoch orders (as
SB3's base classes).

Collection is one compiled call per step, here: ``act`` (``act_kernel``), or ``act_and_step`` where the plants
are packcool's own (``collect_step_kernel``: the act and the plants' step); an algorithm sets its
``greedy_probability`` and writes ``critic_epochs`` and ``actor_epochs`` (all of an update's minibatch steps of
one network in one compiled call: packcool_trainer.ppo, packcool_trainer.hjb); the epoch orders, the
optimisers and their checkpointed state live here once.
Gradients come from the closed-form passes of ``packcool_trainer.mlp_kernels``; Adam and gradient clipping act
on one flat tensor per network (``adam_step``: the arithmetic of torch.optim.Adam and nn.utils.clip_grad_norm_
in one compiled loop).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
import torch

from packcool_controller.mlp_math import FlatMLP
from packcool_controller.networks import Actor, Critic
from packcool_sim.env import action_to_sigma
from packcool_sim.plant import PlantParameters, Transition, step_batch_serial
from packcool_trainer.config import TrainConfig
from packcool_trainer.critic_worker import CriticWorker, usable_cpus
from packcool_trainer.mlp_kernels import forward, layer_views
from packcool_trainer.rollout import RolloutBuffer, RolloutSamples


class Actions(NamedTuple):
    """What ``act`` returns for a batch of observations (numpy, one entry per plant)."""

    actions: np.ndarray      # raw actions a (the env maps sigma = (a + 1)/2, clipped)
    log_probs: np.ndarray    # log N(a; mu, s) at collection time (0 where there is no actor)
    greedy: np.ndarray       # the action came from the HJB-greedy law
    values: np.ndarray       # critic V(s), for GAE


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc"})
def squared_norm(values: np.ndarray) -> float:
    """sum(values^2): squares in the values' dtype, summed in float64 in the order the compiler vectorises it (as
    torch's own norm is): 1 us for 17k parameters against 13 us for a sequential sum, whose every addition waits
    for the last. The order depends on the CPU's vector width: the last bits of the norm can differ between
    machines (as BLAS products do), which moves a clipped gradient's float32 scale rarely, by one ulp."""
    total = 0.0
    for i in range(values.shape[0]):
        total += values[i] * values[i]
    return total


@numba.njit(cache=True, nogil=True, error_model="numpy")
def adam_step(parameters: np.ndarray, grad: np.ndarray, exp_avg: np.ndarray, exp_avg_sq: np.ndarray,
              step: np.ndarray, lr: float, beta1: float, beta2: float, eps: float, max_grad_norm: float) -> None:
    """Clip ``grad`` to norm <= max_grad_norm, then one Adam step on ``parameters``, all in place.

    The clip is nn.utils.clip_grad_norm_'s rule (factor max_norm / (norm + 1e-6), applied only when
    below 1); the step is torch.optim.Adam's arithmetic without weight decay (m, v, the bias
    corrections of step count ``step[0]`` after its increment); tests/test_mlp_math.py pins both.
    One compiled loop (4.5 us for a 2 x 64 critic, torch's fused kernel 11-20 us), callable inside the HJB
    critic's compiled epochs; error_model="numpy" lets it vectorise (numba's default checks every division).
    """
    factor = max_grad_norm / (np.sqrt(squared_norm(grad)) + 1e-6)
    scale = factor if factor < 1.0 else 1.0
    step[0] += 1.0
    # the loop's constants in the parameters' dtype (read back from an array of it), so that a float32
    # network's step runs in float32 vector instructions
    constants = np.array((scale, 1.0 - beta1, beta2, 1.0 - beta2, lr / (1.0 - beta1 ** step[0]),
                          1.0 / np.sqrt(1.0 - beta2 ** step[0]), eps)).astype(parameters.dtype)
    scale, weight1, beta2, weight2, step_size, correction2, eps = constants
    for i in range(parameters.shape[0]):
        g = grad[i] * scale
        grad[i] = g
        exp_avg[i] += weight1 * (g - exp_avg[i])
        exp_avg_sq[i] = beta2 * exp_avg_sq[i] + weight2 * g * g
        parameters[i] -= step_size * exp_avg[i] / (np.sqrt(exp_avg_sq[i]) * correction2 + eps)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def critic_pass(critic_flat: np.ndarray, critic_sizes: np.ndarray, centre: np.ndarray, scale: np.ndarray,
                observation: np.ndarray, with_switch: bool, speed: float, inlet: float, step: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """(inputs (2 B, D), critic outputs) at a batch of observations (B, 2 nx) as collection passes them: the rows
    normalised, and ``with_switch`` the tangent rows (0, B W) after them, B W the upwind v w_x with the inlet U
    (as packcool_controller.greedy); the outputs are V (B,) then, with the tangents, grad_W V . B W (B,). The
    constants come in the networks' dtype."""
    rows, nx = observation.shape[0], observation.shape[1] // 2
    inputs = np.empty((2 * rows, observation.shape[1]), centre.dtype)
    for c in range(rows):
        for j in range(observation.shape[1]):
            inputs[c, j] = (observation[c, j] - centre[j]) / scale[j]
    if with_switch:
        for c in range(rows):
            upstream = inlet
            for j in range(nx):
                inputs[rows + c, j] = 0.0
                slope = speed * (observation[c, nx + j] - upstream) / step
                inputs[rows + c, nx + j] = slope / scale[nx + j]
                upstream = observation[c, nx + j]
    weights, biases = layer_views(critic_flat, critic_sizes)
    return inputs, forward(weights, biases, inputs if with_switch else inputs[:rows], 2 if with_switch else 1)[0]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def act_kernel(actor_flat: np.ndarray, actor_sizes: np.ndarray, critic_flat: np.ndarray, critic_sizes: np.ndarray,
               centre: np.ndarray, scale: np.ndarray, observation: np.ndarray, noise: np.ndarray, uniform: np.ndarray,
               std: float, greedy_probability: float, coolant_speed: float, inlet_temperature: float, dx: float,
               actions: np.ndarray, log_probs: np.ndarray, greedy: np.ndarray, values: np.ndarray) -> None:
    """One collection step for a batch of observations (B, 2 nx), in one compiled call: the actor's mean mu, the
    critic's value V and, where a greedy action can be taken, its switching function grad_W V . B W (the critic's
    derivative along (0, B W), ``critic_pass``), then Algorithm 3's choice a = -sign(grad_W V . B W) where
    uniform < greedy_probability, else a = mu + std noise, and log N(a; mu, std). No actor (``actor_flat``
    empty): every action greedy, log-probability 0. The arithmetic is that of the torch passes (mlp_math,
    greedy.switching_function, ppo.gaussian_log_prob) in the arrays' dtype."""
    rows = observation.shape[0]
    wants_switch = greedy_probability > 0.0 or actor_flat.shape[0] == 0     # (no actor: every action greedy)
    # the constants in the networks' dtype (read back from an array of it), as the torch passes' arithmetic
    constants = np.array((coolant_speed, inlet_temperature, dx, std, -np.log(std) - 0.5 * np.log(2.0 * np.pi)
                          )).astype(centre.dtype)
    speed, inlet, step, spread, log_normaliser = constants
    inputs, critic_out = critic_pass(critic_flat, critic_sizes, centre, scale, observation, wants_switch, speed, inlet,
                                     step)
    values[:] = critic_out[:rows]
    if actor_flat.shape[0] == 0:
        for c in range(rows):
            greedy[c] = True
            actions[c] = 1.0 if critic_out[rows + c] < 0.0 else -1.0
            log_probs[c] = 0.0
        return
    weights, biases = layer_views(actor_flat, actor_sizes)
    mean = forward(weights, biases, inputs[:rows], 1)[0]
    for c in range(rows):
        greedy[c] = wants_switch and c < uniform.shape[0] and uniform[c] < greedy_probability   # (none drawn: none)
        if greedy[c]:
            actions[c] = 1.0 if critic_out[rows + c] < 0.0 else -1.0
        else:
            actions[c] = mean[c] + spread * noise[c]
        z = (actions[c] - mean[c]) / spread
        log_probs[c] = -0.5 * z * z + log_normaliser


@numba.njit(cache=True, nogil=True, error_model="numpy")
def collect_step_kernel(actor_flat, actor_sizes, critic_flat, critic_sizes, centre, scale, observation, noise, uniform,
                        std, greedy_probability, coolant_speed, inlet_temperature, dx, actions, log_probs, greedy, values,
                        u, w, record, sigma, u_out, w_out, iterations, rewards, terminated) -> bool:
    """One collection step in one call: ``act_kernel``, sigma = clip((a + 1) / 2, 0, 1) (the env's action_to_sigma,
    in float64), then the plants' step (``plant.step_batch_serial`` with the stepper's record). False, with nothing
    stepped, where an action is not finite (the caller raises action_to_sigma's error)."""
    act_kernel(actor_flat, actor_sizes, critic_flat, critic_sizes, centre, scale, observation, noise, uniform, std,
               greedy_probability, coolant_speed, inlet_temperature, dx, actions, log_probs, greedy, values)
    for c in range(actions.shape[0]):
        action = np.float64(actions[c])
        if not np.isfinite(action):
            return False
        sigma[c] = min(max((action + 1.0) / 2.0, 0.0), 1.0)
    step_batch_serial(u, w, sigma, u_out, w_out, iterations, rewards, terminated, record)
    return True


@numba.njit(cache=True, nogil=True, error_model="numpy")
def values_kernel(critic_flat: np.ndarray, critic_sizes: np.ndarray, centre: np.ndarray, scale: np.ndarray,
                  observations: np.ndarray, with_switch: bool, coolant_speed: float, inlet_temperature: float, dx: float,
                  values: np.ndarray) -> None:
    """values[t] = V(observations[t]) for a horizon (n_steps, n_envs, D), each step's rows passed as ``act_kernel``
    passes them (``critic_pass``, with the tangent rows where it has them): the same numbers."""
    constants = np.array((coolant_speed, inlet_temperature, dx)).astype(centre.dtype)
    speed, inlet, step = constants
    rows = observations.shape[1]
    for t in range(observations.shape[0]):
        values[t] = critic_pass(critic_flat, critic_sizes, centre, scale, observations[t], with_switch, speed, inlet,
                                step)[1][:rows]


class FlatAdam:
    """Adam (no weight decay, no amsgrad) with gradient clipping on one flat parameter tensor, in place
    (``adam_step``); the HJB critic's compiled epochs call the same kernel on the same state."""

    def __init__(self, parameters: torch.Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.lr, self.betas, self.eps = float(lr), betas, eps
        self.attach(parameters, torch.zeros_like(parameters), torch.zeros_like(parameters),
                    torch.zeros(1, dtype=torch.float64))

    @property
    def steps(self) -> int:
        return int(self._step)

    def step(self, grad: torch.Tensor, max_grad_norm: float = float("inf")) -> None:
        """Clip ``grad`` (in place) to norm <= max_grad_norm and take one Adam step."""
        parameters, exp_avg, exp_avg_sq, step = self.arrays
        adam_step(parameters, grad.numpy(), exp_avg, exp_avg_sq, step, self.lr, self.betas[0], self.betas[1], self.eps,
                  max_grad_norm)

    def shared_state(self) -> tuple[torch.Tensor, ...]:
        """(parameters, first and second moments, step count), moved to shared memory in place, for ``attach``
        in the critic process; the parameters' torch views (the network's layers) stay valid, the numpy views of
        ``arrays`` are made anew (they pointed at the old memory, freed by the move)."""
        shared = tuple(tensor.share_memory_() for tensor in (self.parameters, self.exp_avg, self.exp_avg_sq, self._step))
        self.attach(*shared)
        return shared

    def attach(self, parameters: torch.Tensor, exp_avg: torch.Tensor, exp_avg_sq: torch.Tensor,
               step: torch.Tensor) -> None:
        """Step these tensors (as they are, not copied: another optimiser's ``shared_state``)."""
        self.parameters, self.exp_avg, self.exp_avg_sq, self._step = parameters, exp_avg, exp_avg_sq, step
        self.arrays = tuple(tensor.numpy() for tensor in (parameters, exp_avg, exp_avg_sq, step))

    def state_dict(self) -> dict:
        return {"exp_avg": self.exp_avg.clone(), "exp_avg_sq": self.exp_avg_sq.clone(), "steps": self.steps,
                "lr": self.lr}

    def load_state_dict(self, state: dict) -> None:
        if state["exp_avg"].shape != self.exp_avg.shape:
            raise ValueError(f"optimiser state for {state['exp_avg'].numel()} parameters, "
                             f"the network has {self.exp_avg.numel()}")
        self.exp_avg.copy_(state["exp_avg"])
        self.exp_avg_sq.copy_(state["exp_avg_sq"])
        self._step.fill_(int(state["steps"]))
        self.lr = float(state["lr"])


class Algorithm:
    """Base: a critic (always), an actor (if the algorithm has one), one Adam each, the update loop."""

    name = ""
    needs_physics = False       # the update uses the plant drift and B W (the HJB losses)
    greedy_probability = 0.0    # P(the HJB-greedy action) at collection (Algorithm 3's mixture; HJBPPO schedules it)

    def __init__(self, params: PlantParameters, config: TrainConfig, actor: Actor | None, critic: Critic,
                 generator: torch.Generator) -> None:
        self.params, self.config, self.actor, self.critic, self.generator = params, config, actor, critic, generator
        self.dtype = config.torch_dtype
        self.critic_net = FlatMLP(critic, self.dtype)
        self.actor_net = FlatMLP(actor, self.dtype) if actor is not None else None
        if actor is not None and not (torch.equal(actor.centre, critic.centre) and torch.equal(actor.scale, critic.scale)):
            raise ValueError("actor and critic must share one observation normalisation (a horizon is normalised once)")
        self.optimizers: dict[str, FlatAdam] = {"critic": FlatAdam(self.critic_net.flat, config.critic_lr)}
        if self.actor_net is not None:
            self.optimizers["actor"] = FlatAdam(self.actor_net.flat, config.actor_lr)
        self.base_rates = {"critic": config.critic_lr, "actor": config.actor_lr}
        self._worker: CriticWorker | None = None
        self._critic_update: CriticWorker | dict[str, float] | None = None   # begun, not yet finished (its stats)
        # ``overlap_collection``: the next horizon is collected while the critic's update finishes, so collection
        # reads a copy of the critic taken as each critic update begins (the live one is being stepped meanwhile);
        # None (the live critic) until the first update
        self.overlaps = config.overlap_collection and self.actor_net is not None
        self.collection_critic: torch.Tensor | None = None

    def act(self, observation: np.ndarray, std: float) -> Actions:
        """The actions for a batch of observations (B, 2 nx) at exploration std ``std`` (one ``act_kernel`` call):
        the greedy law's where a U(0, 1) draw is below ``greedy_probability``, else a ~ N(mu(s), std)."""
        inputs, outputs = self._act_arguments(observation, std)
        act_kernel(*inputs, *outputs)
        return Actions(*outputs)

    def act_and_step(self, observation: np.ndarray, u: np.ndarray, w: np.ndarray, std: float, record: np.ndarray
                     ) -> tuple[Actions, np.ndarray, Transition]:
        """``act`` at ``observation`` = concat(u, w), then the plants' step from (u, w) at sigma = the env's map of
        the actions (``action_to_sigma``), in one compiled call (``collect_step_kernel``); ``record`` is the
        stepper's (``PackCoolingVectorEnv.compiled_record``). The same numbers as ``act`` then ``step_sigma``."""
        rows = observation.shape[0]
        inputs, outputs = self._act_arguments(observation, std)
        sigma, u_out, w_out = np.empty(rows), np.empty_like(u), np.empty_like(w)
        iterations, rewards, terminated = np.empty(rows, np.int64), np.empty(rows), np.empty(rows, np.bool_)
        if not collect_step_kernel(*inputs, *outputs, u, w, record, sigma, u_out, w_out, iterations, rewards,
                                   terminated):
            action_to_sigma(outputs[0])                   # raises its error for the non-finite action
        return Actions(*outputs), sigma, Transition(u_out, w_out, rewards, terminated, iterations)

    def _act_arguments(self, observation: np.ndarray, std: float) -> tuple[tuple, tuple[np.ndarray, ...]]:
        """``act_kernel``'s (inputs, outputs) on the training networks (the critic: ``collection_critic`` where
        collection overlaps the critic's update), in the training dtype. The noise comes from
        the algorithm's generator as in the torch passes it replaced (N(0, 1) per plant for an actor, then U(0, 1)
        where a greedy action can be taken, one draw per plant and step), so a seed gives the same run; the
        outputs are (actions, log-probabilities, greedy, values)."""
        dtype, rows = self.dtype, observation.shape[0]
        noise = uniform = torch.empty(0, dtype=dtype)
        if self.actor_net is not None:
            noise = torch.randn(rows, generator=self.generator, dtype=dtype)
            if self.needs_physics:
                uniform = torch.rand(rows, generator=self.generator, dtype=dtype)
        critic, actor = self.critic_net, self.actor_net
        numpy_dtype = critic.flat.numpy().dtype
        critic_flat = (self.collection_critic if self.collection_critic is not None else critic.flat).numpy()
        inputs = (actor.flat.numpy() if actor is not None else np.empty(0, numpy_dtype),
                  actor.layer_sizes if actor is not None else critic.layer_sizes, critic_flat,
                  critic.layer_sizes, critic.centre.numpy(), critic.scale.numpy(),
                  np.ascontiguousarray(observation, dtype=numpy_dtype), noise.numpy(), uniform.numpy(), std,
                  self.greedy_probability, self.params.coolant_speed, self.params.inlet_temperature, self.params.dx)
        outputs = (np.empty(rows, numpy_dtype), np.empty(rows, numpy_dtype), np.empty(rows, np.bool_),
                   np.empty(rows, numpy_dtype))
        return inputs, outputs

    def critic_epochs(self, samples: RolloutSamples, orders: torch.Tensor) -> dict[str, float]:
        """The critic's steps over the minibatches of every epoch's order (one compiled call); mean diagnostics."""
        raise NotImplementedError

    def actor_epochs(self, samples: RolloutSamples, orders: torch.Tensor, std: float) -> dict[str, float]:
        """The actor's steps over the minibatches of every epoch's order (algorithms with an actor; one compiled
        call); mean diagnostics."""
        raise NotImplementedError

    def update(self, buffer: RolloutBuffer, std: float) -> dict[str, float]:
        """One whole update (``begin_update``, then ``finish_update``); the actor's and the critic's mean diagnostics."""
        actor_stats = self.begin_update(buffer, std)
        return {**actor_stats, **self.finish_update()}

    def begin_update(self, buffer: RolloutBuffer, std: float) -> dict[str, float]:
        """``epochs`` passes over the horizon in shuffled minibatches: the critic's begun, the actor's run; the
        actor's mean diagnostics (``finish_update`` gives the critic's).

        One permutation per epoch, drawn from the algorithm's generator, orders the minibatches of
        both networks. The actor's and the critic's steps each read their own network only (the
        advantages were fixed at collection), so the critic's run in the critic process where there
        is one (``critic_worker``), beside the actor's, with the same results as one after the other;
        where collection overlaps (``overlaps``) they go on through the next horizon's collection, which reads
        the critic as it was when they began (``collection_critic``). Minibatches arrive in network input units
        (the horizon is normalised once).
        """
        if self._critic_update is not None:
            raise RuntimeError("the previous update's critic is not finished (finish_update)")
        samples = buffer.samples(self.dtype, normalise=self.critic_net.normalise, anchor=self.minibatch_anchor())
        orders = torch.stack([torch.randperm(samples.actions.shape[0], generator=self.generator)
                              for _ in range(self.config.epochs)])
        critic_samples = samples._replace(actions=None, log_probs=None, advantages=None, greedy=None)
        if samples.critic_inputs is not None:     # the critic's observations are row 0 of its stacked inputs
            critic_samples = critic_samples._replace(observations=None)
        if self.actor_net is None:
            self._critic_update = self.critic_epochs(critic_samples, orders)
            return {}
        if self.overlaps:
            self.collection_critic = self.critic_net.flat.clone()
        worker = self.critic_worker()
        if worker is not None and not worker.ready(critic_samples, orders):   # until it is up, the critic steps here
            worker = None
        if worker is not None:
            worker.start(critic_samples, orders, self.optimizers["critic"].lr)
            self._critic_update = worker
        else:
            self._critic_update = self.critic_epochs(critic_samples, orders)
        actor_samples = samples._replace(rewards=None, returns=None, critic_inputs=None)
        return self.actor_epochs(actor_samples, orders, std)

    def finish_update(self) -> dict[str, float]:
        """The critic's mean diagnostics of the update ``begin_update`` began, once its steps are done (waits for
        the critic process); {} where none is in flight."""
        critic_update, self._critic_update = self._critic_update, None
        if isinstance(critic_update, CriticWorker):
            return critic_update.result()
        return critic_update or {}

    def critic_values(self, observations: np.ndarray) -> np.ndarray:
        """V of the training critic at a horizon's observations (n_steps, n_envs, 2 nx), a step's plants at a time
        as ``act_kernel`` passes them at collection (the same numbers, tests/test_training.py)."""
        critic = self.critic_net
        flat = critic.flat.numpy()
        values = np.empty(observations.shape[:2], flat.dtype)
        with_switch = self.greedy_probability > 0.0 or self.actor_net is None
        values_kernel(flat, critic.layer_sizes, critic.centre.numpy(), critic.scale.numpy(),
                      np.ascontiguousarray(observations, dtype=flat.dtype), with_switch, self.params.coolant_speed,
                      self.params.inlet_temperature, self.params.dx, values)
        return values

    def critic_worker(self) -> CriticWorker | None:
        """The critic process (started by ``train`` or the trainer's first iteration), or None: no actor,
        ``critic_process`` off, or one CPU."""
        if self._worker is None and self.actor_net is not None and self.config.critic_process and usable_cpus() > 1:
            self._worker = CriticWorker(type(self), self.params, self.config, self.actor, self.critic,
                                        self.optimizers["critic"].shared_state())
        return self._worker

    def close(self) -> None:
        """Stop the critic process, if one was started (it also stops when this object is collected)."""
        if self._worker is not None:
            self._worker.close()
            self._worker = None

    def minibatch_anchor(self) -> torch.Tensor | None:
        """An observation (input units) in the last column of the horizon's stacked critic inputs, part of every
        minibatch (the HJB anchor; only algorithms with physics tangents stack them)."""
        return None

    def networks(self) -> list[FlatMLP]:
        return [net for net in (self.critic_net, self.actor_net) if net is not None]

    def write_back(self) -> None:
        """The float64 modules <- the training parameters (before a checkpoint is written); a frozen
        network (learning rate 0) keeps its module's weights bit for bit (no float32 round trip)."""
        for name, net in (("critic", self.critic_net), ("actor", self.actor_net)):
            if net is not None and self.base_rates[name] > 0.0:
                net.write_back()

    def read_from_modules(self) -> None:
        """The training parameters <- the modules (after a checkpoint was loaded into them)."""
        for net in self.networks():
            net.read_from_module()

    def set_progress(self, progress: float) -> None:
        """Schedules after ``progress`` (0..1) of the run: lr = (1 - progress) x the configured rate if annealed."""
        fraction = self.config.learning_rate_fraction(progress)
        for name, optimizer in self.optimizers.items():
            optimizer.lr = fraction * self.base_rates[name]

    def learning_rate(self, network: str) -> float:
        return self.optimizers[network].lr

    def optimizer_state(self) -> dict:
        return {name: optimizer.state_dict() for name, optimizer in self.optimizers.items()}

    def load_optimizer_state(self, state: dict) -> None:
        if set(state) != set(self.optimizers) or any("exp_avg" not in value for value in state.values()):
            raise ValueError("the checkpoint's optimiser state is not this version's (retrain, or resume with "
                             "the packcool version that wrote it)")
        for name, optimizer in self.optimizers.items():
            optimizer.load_state_dict(state[name])
