"""An HJB critic whose greedy law is a good controller: DAgger on the switching function.

    python -m packcool_trainer.greedy_dagger --out runs/greedy-dagger --rounds 10
    python -m packcool_controller.evaluate --policy hjb-greedy --checkpoint runs/greedy-dagger/best.pt --ics FILE

The greedy law reads one number of the critic, the switching function S = grad_W V . B W (sigma = 1
where S < 0). A critic fitted to values or costates alone gets the sign of S wrong exactly where
its data are thin: hot packs with warm coolant in the pipe, the states a greedy law that fails to
cool drives itself into. Each round here therefore (1) rolls the batched plant over whole 1000-step
episodes under the current critic's greedy law (part of it with random flips), PI, sigma = 0 for a
random stretch of up to the whole episode followed by the greedy law (hot states and the way back),
and random coolant pulses; (2) labels every 4th visited state with the decision of a value-free
model search (the best of "hold a for k steps, then the other action, then sigma = 0" for a = 0 and
1: a cheap batched labeller that scores better than PI by itself) and with the gap between the
two branches' discounted costs; (3) takes the discounted cost to go of the greedy law's own
episodes (gamma 0.99, reward_scale 0.01: the trainer's critic units) as the value target; (4)
fits the project's Critic on all rounds' data: normalised value error plus a margin (logistic)
loss on the sign of -S against the label, weighted by the branch gap (a wrong sign costs what the
gap says); (5) scores the greedy law on the validation ICs (seed 999) and keeps the best critic.
Everything a round produces is cached under --out: a run resumes where it stopped.

Plant-aware (``--plants N``): each round draws N plants of the family around the --config plant
(packcool_sim.plant.family_member: D, R, U, k, C, v at 0.5-1.5 x, a, h's kind, nx, dt) and runs the
behaviours and the labeller on each; the critic reads the state resampled onto the --config plant's
grid and the plant's parameters (networks.PLANT_INPUTS). The labeller's horizon and holds are times
(steps of the --config plant's dt), and costs to go count each step's cost in units of that dt and
discount by gamma per that dt, so that one value scale serves every plant. Validation is then the
mean over validation plants (the --config plant and plants drawn with the validation seed) of the
greedy law's reward relative to PI's on the same plant (-1: PI's; -0.9: 10% better).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from packcool_controller.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from packcool_controller.classical import PIPolicy, Policy, closed_loop
from packcool_controller.evaluate import evaluate_policy
from packcool_controller.greedy import greedy_sigma
from packcool_controller.grids import GridMap
from packcool_controller.initial_conditions import VALIDATION_SEED, load_initial_conditions, validation_coefficients
from packcool_controller.mlp_math import FlatMLP
from packcool_controller.networks import PLANT_INPUTS, Critic, default_normalisation, plant_features
from packcool_controller.policies import HJBGreedyPolicy
from packcool_sim.cli import quiet_broken_pipe
from packcool_sim.config import load_plant
from packcool_sim.plant import (
    PlantParameters,
    Stepper,
    coolant_gradient,
    family_member,
    initial_state,
    rollout,
    sample_coefficients,
)
from packcool_trainer.config import TrainConfig, changed_options, describe_changes, option

GAMMA = TrainConfig.gamma                # the trainer's discount per step: a critic made here serves HJBPPO
REWARD_SCALE = TrainConfig.reward_scale  # the trainer's critic units
BEHAVIOURS = ("greedy", "noisy-greedy", "pi", "zero-then-greedy", "pulses", "search")
MEASURED_ROWS = 100_000                # the fit's value error and sign agreement are measured on at most this many rows
CHOICES = {"family": ("switch", "pulse"), "tail_policy": ("zero", "pi")}


@dataclass
class Options:
    """What a run does (written to out/options.json); the labeller part is also stored with each round's data."""

    rounds: int = option(10, "DAgger rounds (each: collect, label, fit, score)")
    episodes: int = option(32, "behaviour episodes per round (1000 steps each), the first five behaviours")
    search_episodes: int = option(32, "episodes of the labeller itself per round (its path; its cost to go)")
    search_weight: float = option(1.0, "fit: weight of the sign loss on the labeller's own path against the rest")
    stride: int = option(4, "label every stride-th visited state")
    horizon: int = option(30, "labeller: search horizon in steps")
    switches: tuple[int, ...] = option((1, 3, 10, 30), "labeller: steps the first action is held")
    family: str = option("switch", "labeller: 'switch' (a for k steps, then 1 - a) or 'pulse' (0: wait j, flush k)")
    tail: int = option(0, "labeller: steps appended to every candidate (long-term cost)")
    tail_policy: str = option("zero", "labeller: what runs in the tail, sigma = 0 ('zero') or PI ('pi')")
    label_gamma: float = option(0.99, "labeller: discount per step of the candidates' costs")
    value_steps: int = option(400, "steps run past the episode for complete costs to go (gamma^400 = 0.02)")
    fit_steps: int = option(2000, "Adam steps per round (warm-started from the previous round's critic)")
    batch_size: int = option(512, "fit: states per Adam step")
    lr: float = option(1e-3, "fit: Adam learning rate (cosine-annealed over each round)")
    value_weight: float = option(1.0, "fit: weight of the normalised value error")
    sign_weight: float = option(1.0, "fit: weight of the gap-weighted logistic loss on the sign of the switching function")
    seed: int = option(0, "seed of the behaviour ICs, the exploration and the fit")
    plants: int = option(0, "plants of the family per round (a plant-aware critic; episodes are then per plant); "
                            "0: the --config plant alone")
    hidden: tuple[int, ...] = option((64, 64), "the critic's hidden layer widths")
    validation_plants: int = option(8, "plant-aware: validation plants (the --config plant and family members)")
    validation_ics: int = option(5, "plant-aware: validation ICs per validation plant")

    def validate(self) -> None:
        """A ValueError naming the first option no run can use."""
        at_least = {"rounds": 1, "episodes": 1, "search_episodes": 0, "stride": 1, "horizon": 1, "tail": 0,
                    "value_steps": 0, "fit_steps": 1, "batch_size": 1, "plants": 0, "validation_plants": 1,
                    "validation_ics": 1}
        for name, lowest in at_least.items():
            if getattr(self, name) < lowest:
                raise ValueError(f"{name} must be >= {lowest}, got {getattr(self, name)}")
        for name in ("search_weight", "value_weight", "sign_weight", "lr"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        if not (self.lr > 0.0 and 0.0 < self.label_gamma <= 1.0):
            raise ValueError(f"lr must be > 0 and label_gamma in (0, 1], got {self.lr} and {self.label_gamma}")
        if max(self.switches) > self.horizon or min(self.switches) < 1:
            raise ValueError(f"switches must lie in [1, horizon = {self.horizon}], got {self.switches}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must be one or more widths >= 1, got {self.hidden}")


def in_steps_of(options: Options, plant: PlantParameters, base: PlantParameters) -> Options:
    """The labeller's options for ``plant``: its horizon, holds and tail are times in steps of base.dt, here
    counted in the plant's own steps, and its discount is per base.dt (the same options where dt is base's)."""
    if plant.dt == base.dt:
        return options
    ratio = base.dt / plant.dt
    horizon = max(1, round(options.horizon * ratio))
    switches = tuple(sorted({min(horizon, max(1, round(hold * ratio))) for hold in options.switches}))
    return dataclasses.replace(options, horizon=horizon, switches=switches, tail=round(options.tail * ratio),
                               label_gamma=options.label_gamma ** (1.0 / ratio))


@dataclass(frozen=True)
class CriticInputs:
    """How a plant's states reach the critic: resampled onto the critic's grid, the plant's features after them."""

    grid_map: GridMap | None              # plant nodes -> the critic's grid (None: the same nodes)
    features: torch.Tensor | None         # the plant inputs (None: a critic of one plant)
    inlet_temperature: float = 0.0        # the plant's U (where the grid map anchors w at x = 0)

    @classmethod
    def of(cls, plant: PlantParameters, base: PlantParameters, plant_inputs: tuple[str, ...]) -> "CriticInputs":
        return cls(GridMap.between(plant.x, base.x), plant_features(plant, plant_inputs) if plant_inputs else None,
                   plant.inlet_temperature)

    def observation(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """concat(mapped u, mapped w, features) per row: the critic's input."""
        if self.grid_map is not None:
            u, w = self.grid_map.states(u, w, self.inlet_temperature)
        parts = [u, w] + ([np.broadcast_to(self.features.numpy(), (len(u), len(self.features)))]
                          if self.features is not None else [])
        return np.concatenate(parts, axis=1)

    def direction(self, w: np.ndarray, plant: PlantParameters) -> np.ndarray:
        """M B W: the plant's coolant gradient on the critic's grid (the switching function's w part)."""
        slope = coolant_gradient(w, plant)
        return self.grid_map.w_direction(slope) if self.grid_map is not None else slope


def schedules(options: Options) -> tuple[np.ndarray, int]:
    """The labeller's candidate schedules and how many start with sigma = 0 (those come first).

    switch: a for k steps, then 1 - a, for a in {0, 1} and k in ``switches``. pulse: starting with 1,
    flush for k steps then wait; starting with 0, wait for the whole horizon or wait j steps, flush for
    k, then wait (j, k in ``switches``): the shape of the optimum, sigma = 0 with flushes.
    A zero tail is part of the schedule; a PI tail is run after it (``label``).
    """
    length = options.horizon + (options.tail if options.tail_policy == "zero" else 0)
    zero_first, one_first = [], []
    for hold in options.switches:
        if options.family == "switch":
            row = np.zeros(length)
            row[:options.horizon] = 1.0
            row[:hold] = 0.0
            zero_first.append(row)
        else:
            for flush in options.switches:
                if hold + flush <= options.horizon:
                    row = np.zeros(length)
                    row[hold:hold + flush] = 1.0
                    zero_first.append(row)
        row = np.zeros(length)
        row[:hold] = 1.0
        if options.family == "switch":
            row[hold:options.horizon] = 0.0
        one_first.append(row)
    if options.family == "pulse":
        zero_first.append(np.zeros(length))
    return np.array(zero_first + one_first), len(zero_first)


def pi_tail_cost(u: np.ndarray, w: np.ndarray, params: PlantParameters, options: Options) -> np.ndarray:
    """Discounted cost (label_gamma, counted from the tail's start) of PI run for ``tail`` steps from (u, w);
    inf from a state that is not finite (a branch that blew up)."""
    cost = np.full(len(u), np.inf)
    finite = np.isfinite(u).all(axis=1) & np.isfinite(w).all(axis=1)
    if finite.any():
        controller = PIPolicy(params.dt)
        controller.reset(int(finite.sum()))
        cost[finite] = closed_loop(controller, Stepper(params), u[finite], w[finite], options.tail,
                                   options.label_gamma)[3]
    return cost


def label(u: np.ndarray, w: np.ndarray, params: PlantParameters, options: Options,
          chunk: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """(decision in {0, 1}, cost of the best 0-branch minus the best 1-branch) of the search per state; the gap
    is NaN where a candidate's cost is not finite (the plant blew up in it: no label there)."""
    candidates, half = schedules(options)
    count = len(candidates)
    decisions, gaps = np.empty(len(u)), np.empty(len(u))
    for start in range(0, len(u), chunk):
        rows = slice(start, min(start + chunk, len(u)))
        batch = rows.stop - rows.start
        sigma = np.tile(candidates, (batch, 1))
        branch = rollout(np.repeat(u[rows], count, axis=0), np.repeat(w[rows], count, axis=0), sigma, params,
                         options.label_gamma, gradient=False)
        cost = branch.cost
        if options.tail_policy == "pi" and options.tail > 0:
            cost = cost + options.label_gamma ** sigma.shape[1] * pi_tail_cost(branch.u[:, -1], branch.w[:, -1],
                                                                                 params, options)
        cost = cost.reshape(batch, count)
        gaps[rows] = np.where(np.isfinite(cost).all(axis=1), cost[:, :half].min(axis=1) - cost[:, half:].min(axis=1),
                              np.nan)
        decisions[rows] = (gaps[rows] > 0.0).astype(np.float64)
    return decisions, gaps


class SearchPolicy:
    """The labeller as a controller (evaluate's interface): each step, the first action of the best schedule."""

    name = "search"

    def __init__(self, params: PlantParameters, options: Options) -> None:
        self.params, self.options = params, options

    def reset(self, batch_size: int) -> None:
        pass

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        return label(np.atleast_2d(u), np.atleast_2d(w), self.params, self.options)[0]


def collect(critic: Critic | None, params: PlantParameters, options: Options, rng: np.random.Generator,
            inputs: CriticInputs = CriticInputs(None, None), cost_weight: float = 1.0) -> dict[str, np.ndarray]:
    """Episodes of the behaviour mix from random ICs: every stride-th state of the first episode_steps, its
    behaviour index and, where the behaviour is the greedy law (PI before there is one) or the labeller, its
    discounted cost to go in critic units (NaN elsewhere, and in an episode that blew up: its states are kept up
    to the blow-up). Episodes run value_steps past the end so that every kept state's cost to go is complete to
    gamma^value_steps. ``cost_weight``: each step's cost in units of
    the critic's step (its dt / the critic plant's dt); the discount per step is gamma^cost_weight."""
    steps = params.episode_steps
    law = FlatMLP(critic) if critic is not None else None    # the behaviour critic's passes, built once
    kinds = np.concatenate([rng.integers(0 if critic is not None else 2, 5, options.episodes),
                            np.full(options.search_episodes, 5)])
    episodes = len(kinds)
    searching = kinds == 5
    stepper = Stepper(params)
    u, w = initial_state(sample_coefficients(rng, params, episodes), params)
    pi = PIPolicy(params.dt)
    pi.reset(episodes)
    zero_until = rng.integers(0, steps + 1, episodes)
    pulse = np.zeros(episodes)
    pulse_left = np.zeros(episodes, dtype=int)
    kept_u, kept_w, kept_alive = [], [], []
    alive = np.ones(episodes, dtype=bool)
    costs = np.zeros((episodes, steps + options.value_steps))
    for step in range(steps + options.value_steps):
        if step < steps and step % options.stride == 0:
            kept_u.append(u.copy())
            kept_w.append(w.copy())
            kept_alive.append(alive.copy())
        pi_sigma = pi(u, w)
        if critic is not None:
            observation = torch.from_numpy(np.concatenate([u, w], axis=1))
            greedy = greedy_sigma(law, observation, params, inputs.grid_map, inputs.features).detach().numpy()
        else:
            greedy = pi_sigma
        renew = pulse_left <= 0
        pulse = np.where(renew, (rng.random(episodes) < 0.3).astype(np.float64), pulse)
        pulse_left = np.where(renew, rng.integers(5, 100, episodes), pulse_left) - 1
        flipped = np.where(rng.random(episodes) < 0.1, 1.0 - greedy, greedy)
        search = np.zeros(episodes)
        if searching.any():
            search[searching] = label(u[searching], w[searching], params, options)[0]
        sigma = np.select([kinds == 0, kinds == 1, kinds == 2, kinds == 3, kinds == 5],
                          [greedy, flipped, pi_sigma, np.where(step < zero_until, 0.0, greedy), search], pulse)
        transition = stepper.advance(u, w, sigma)
        u, w = transition.u, transition.w
        alive &= ~transition.terminated
        costs[:, step] = cost_weight * params.dx * np.sum(u ** 2, axis=1)
    to_go = value_targets(costs, cost_weight)
    on_policy = ((kinds == (0 if critic is not None else 2)) | searching) & alive
    value = np.where(on_policy[None], to_go[:, :steps:options.stride].T, np.nan)
    kept = np.concatenate(kept_alive)
    return {"u": np.concatenate(kept_u)[kept], "w": np.concatenate(kept_w)[kept],
            "kind": np.tile(kinds, len(kept_u))[kept], "value": value.reshape(-1)[kept]}


def value_targets(costs: np.ndarray, cost_weight: float = 1.0) -> np.ndarray:
    """The critic's value target at every step of (episodes, steps) per-step costs (each already in units of the
    critic plant's step): minus the cost to go discounted by GAMMA per critic step, times REWARD_SCALE."""
    to_go = np.zeros_like(costs)
    discount, later = GAMMA ** cost_weight, np.zeros(len(costs))
    for step in range(costs.shape[1] - 1, -1, -1):
        later = costs[:, step] + discount * later
        to_go[:, step] = later
    return -REWARD_SCALE * to_go


def labeller_key(options: Options) -> str:
    """The labeller's options as one string: a round file labelled with other options is relabelled."""
    return json.dumps([options.family, options.horizon, list(options.switches), options.tail, options.tail_policy,
                       options.label_gamma])


def write_round(path: Path, data: dict[str, np.ndarray]) -> None:
    """Atomically (temp + rename), so that an interrupted run never leaves half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(".tmp.npz")
    np.savez(temporary, **data)
    temporary.replace(path)


def round_plants(index: int, params: PlantParameters, options: Options) -> list[PlantParameters]:
    """The plants a round runs on: the --config plant, or ``plants`` family members drawn for this round."""
    if options.plants == 0:
        return [params]
    rng = np.random.default_rng([options.seed, index, 1])
    return [family_member(rng, params) for _ in range(options.plants)]


def validation_plants(params: PlantParameters, options: Options) -> list[PlantParameters]:
    """What selects the best round: the --config plant, and for a plant-aware critic family members drawn with
    the validation seed (never trained on: rounds draw theirs from the run's seed)."""
    if options.plants == 0:
        return [params]
    rng = np.random.default_rng([VALIDATION_SEED, 1])
    return [params] + [family_member(rng, params) for _ in range(options.validation_plants - 1)]


def run_round(index: int, critic: Critic | None, params: PlantParameters, options: Options, out: Path,
              plant_inputs: tuple[str, ...] = (), plants: list[PlantParameters] | None = None) -> Path:
    """Collect and label one round's data (cached: an existing file is reused, relabelled if the labeller
    changed; a plant-aware round, whose states are kept on the critic's grid only, is collected again).
    ``plants``: the plants to run on instead of round_plants' (fine_tune: one plant, not the critic's)."""
    path = out / "data" / f"round-{index:02d}.npz"
    if path.is_file():
        with np.load(path) as sample:
            data = dict(sample)
        if str(data.get("labeller", "")) == labeller_key(options):
            return path
        if options.plants == 0:
            nx = params.nx
            data["decision"], data["gap"] = label(data["observation"][:, :nx], data["observation"][:, nx:2 * nx],
                                                  params, options)
            data["labeller"] = np.array(labeller_key(options))
            write_round(path, data)
            return path
        print(f"note: {path} was labelled with other labeller options: collecting the round again", file=sys.stderr)
    parts: dict[str, list[np.ndarray]] = {}
    for number, plant in enumerate(round_plants(index, params, options) if plants is None else plants):
        rng = np.random.default_rng([options.seed, index] if options.plants == 0 else [options.seed, index, 2, number])
        inputs = CriticInputs.of(plant, params, plant_inputs)
        plant_options = in_steps_of(options, plant, params)
        visited = collect(critic, plant, options, rng, inputs, cost_weight=plant.dt / params.dt)
        decision, gap = label(visited["u"], visited["w"], plant, plant_options)
        labelled = np.isfinite(gap)                        # a state from which the plant blows up has no label
        visited = {key: value[labelled] for key, value in visited.items()}
        decision, gap = decision[labelled], gap[labelled]
        for key, value in (("observation", inputs.observation(visited["u"], visited["w"])),
                           ("direction", inputs.direction(visited["w"], plant)), ("decision", decision),
                           ("gap", gap), ("value", visited["value"]), ("kind", visited["kind"]),
                           ("plant", np.full(len(gap), number))):
            parts.setdefault(key, []).append(value)
    data = {key: np.concatenate(value) for key, value in parts.items()}
    write_round(path, data | {"labeller": np.array(labeller_key(options))})
    return path


def load_rounds(out: Path, count: int, params: PlantParameters) -> dict[str, torch.Tensor]:
    """The first ``count`` rounds' data, stacked (DAgger aggregates). Files from before the switching function's
    direction was stored get it from their states (one plant: the critic's own nodes)."""
    parts: dict[str, list[np.ndarray]] = {}
    for index in range(count):
        with np.load(out / "data" / f"round-{index:02d}.npz") as sample:
            for key in ("observation", "decision", "gap", "value", "kind"):
                parts.setdefault(key, []).append(sample[key])
            direction = (sample["direction"] if "direction" in sample else
                         coolant_gradient(sample["observation"][:, params.nx:2 * params.nx], params))
            parts.setdefault("direction", []).append(direction)
    return {key: torch.from_numpy(np.concatenate(value)) for key, value in parts.items()}


def fit(critic: Critic, data: dict[str, torch.Tensor], params: PlantParameters, options: Options,
        generator: torch.Generator) -> dict[str, float]:
    """Value error on the rows with a value target + gap-weighted logistic loss on sign(-S) against the decision,
    S = grad_W V . M B W with the direction stored per row (each row's own plant). Returns the fit's measures
    (value error, sign agreement) on at most MEASURED_ROWS of the rows (a fixed sample; the fit is the same)."""
    # One intra-op thread, set here: a launch of the batched stepper's parallel kernel (numba's OpenMP, the
    # search) sets OpenMP's thread count, torch's with it, so a fit after a search ran on every core and a
    # resumed run's fit (its data cached: no search before it) on one, with other sums (session 20).
    torch.set_num_threads(1)
    nx = params.nx
    has_value = torch.isfinite(data["value"])
    value_rows = torch.nonzero(has_value).squeeze(-1)
    value_scale = data["value"][has_value].var()
    weight = data["gap"].abs()
    weight = (weight / weight.mean()).clamp(max=10.0)
    weight = torch.where(data["kind"] == BEHAVIOURS.index("search"), options.search_weight * weight, weight)
    target = 2.0 * data["decision"] - 1.0                     # +1: cool (want S < 0)
    # the temperature of the logistic loss: the size of the gap as a rate, in the critic's units per second
    temperature = float(torch.median(data["gap"].abs())) * REWARD_SCALE / (options.horizon * params.dt)
    optimizer = torch.optim.Adam(critic.parameters(), lr=options.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, options.fit_steps)
    count = len(data["decision"])
    critic.train()
    for _ in range(options.fit_steps):
        batch = torch.randint(count, (options.batch_size,), generator=generator)
        value_batch = value_rows[torch.randint(len(value_rows), (options.batch_size,), generator=generator)]
        observation = data["observation"][batch].clone().requires_grad_(True)
        value = critic(observation)
        (gradient,) = torch.autograd.grad(value.sum(), observation, create_graph=True)
        switch = (gradient[:, nx:2 * nx] * data["direction"][batch]).sum(dim=-1)
        sign_loss = (weight[batch] * torch.nn.functional.softplus(target[batch] * switch / temperature)).mean()
        value_loss = (critic(data["observation"][value_batch]) - data["value"][value_batch]).square().mean()
        loss = options.sign_weight * sign_loss + options.value_weight * value_loss / value_scale
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
    critic.eval()
    rows = torch.arange(count)
    if count > MEASURED_ROWS:    # the fit's measures on a fixed sample: on every row they took a third of a round
        rows = torch.randperm(count, generator=torch.Generator().manual_seed(0))[:MEASURED_ROWS]
    observation = data["observation"][rows].clone().requires_grad_(True)
    value = critic(observation)
    (gradient,) = torch.autograd.grad(value.sum(), observation)
    value, has_value, weight = value.detach(), has_value[rows], weight[rows]
    switch = (gradient[:, nx:2 * nx] * data["direction"][rows]).sum(dim=-1)
    agree = ((switch < 0.0).double() == data["decision"][rows]).double()
    return {"states": count, "value_nmse": float((value[has_value] - data["value"][rows][has_value]).square().mean()
                                                 / value_scale),
            "sign_agreement": float(agree.mean()),
            "weighted_sign_agreement": float((agree * weight).sum() / weight.sum())}


def as_checkpoint(critic: Critic, params: PlantParameters, plant_inputs: tuple[str, ...] = ()) -> Checkpoint:
    """The critic as a loaded hjb-greedy checkpoint (what the controllers run)."""
    return Checkpoint(algorithm="hjb-greedy", plant=params, critic=critic, actor=None, hidden=list(critic.hidden),
                      steps=0, seed=0, action_std=0.0, reward_scale=REWARD_SCALE, plant_inputs=plant_inputs)


def score(critic: Critic, params: PlantParameters, coefficients: np.ndarray, plant: PlantParameters | None = None,
          plant_inputs: tuple[str, ...] = ()) -> tuple[float, np.ndarray]:
    """Mean cumulative reward of the greedy law on ``coefficients`` on ``plant`` (default: params, the critic's)
    and its sigma(t) (for the hot-IC check)."""
    plant = params if plant is None else plant
    policy = HJBGreedyPolicy(as_checkpoint(critic, params, plant_inputs), plant=plant)
    result = evaluate_policy(policy, coefficients, plant, keep_sigma=True)
    return result.mean, result.sigma


class Validation:
    """Scores a critic on the validation plants: the --config plant's mean reward (one plant), or the mean over
    plants of the reward relative to PI's on that plant (plant-aware; PI scored once here)."""

    def __init__(self, params: PlantParameters, options: Options) -> None:
        self.params, self.plants = params, validation_plants(params, options)
        if options.plants == 0:
            self.coefficients = [validation_coefficients(params)]
            self.pi = None
        else:
            self.coefficients = [validation_coefficients(plant, options.validation_ics) for plant in self.plants]
            self.pi = np.array([abs(evaluate_policy(PIPolicy(plant.dt), ics, plant).mean)
                                for plant, ics in zip(self.plants, self.coefficients)])

    def __call__(self, critic: Critic, plant_inputs: tuple[str, ...]) -> float:
        """The greedy law on ``critic``."""
        return self.score(lambda plant: HJBGreedyPolicy(as_checkpoint(critic, self.params, plant_inputs), plant=plant))

    def score(self, policy_for: Callable[[PlantParameters], Policy]) -> float:
        """Any controller, built per plant by ``policy_for``."""
        means = np.array([evaluate_policy(policy_for(plant), ics, plant).mean
                          for plant, ics in zip(self.plants, self.coefficients)])
        return float(means[0] if self.pi is None else np.mean(means / self.pi))


def save(path: Path, critic: Critic, params: PlantParameters, options: Options, report: dict,
         plant_inputs: tuple[str, ...] = ()) -> None:
    """The critic alone in the one checkpoint format (algorithm hjb-greedy, no actor, no optimiser state)."""
    save_checkpoint(path, algorithm="hjb-greedy", plant=params, critic=critic, actor=None, steps=0, seed=options.seed,
                    action_std=0.0, reward_scale=REWARD_SCALE, extra={"greedy_dagger": report},
                    plant_inputs=plant_inputs)


def note_changed_options(path: Path, options: Options, rounds_done: int) -> None:
    """Write ``options`` to ``path``; when a resumed run changes options (other than ``rounds``), say which
    on stderr and keep the earlier sets in the file's "earlier" list with the round they applied up to.
    A change of what the critic is (plants 0 or not, hidden) cannot resume: a ValueError."""
    current = json.loads(json.dumps(asdict(options)))      # as stored (tuples become lists)
    earlier: list[dict] = []
    if path.is_file() and rounds_done:
        stored = json.loads(path.read_text())
        earlier = stored.pop("earlier", [])
        changed = changed_options(stored, current, ignored=("rounds",))
        shape = {"plants": bool, "hidden": list}
        for name, kind in shape.items():
            if name in stored and kind(stored[name]) != kind(current[name]):
                raise ValueError(f"{path.parent} holds a critic trained with {name} {stored[name]}; --{name} "
                                 f"{current[name]} needs another --out")
        if changed:
            print(f"note: resuming {path.parent} after round {rounds_done - 1} with changed options: "
                  f"{describe_changes(changed)}; the earlier set is kept in {path.name}", file=sys.stderr)
            earlier.append({**stored, "used_for_rounds_before": rounds_done})
    path.write_text(json.dumps({**current, "earlier": earlier} if earlier else current))


def load_report(out: Path) -> dict:
    """out/report.json of a run (its rounds so far), or an empty one."""
    path = out / "report.json"
    return json.loads(path.read_text()) if path.is_file() else {"rounds": [], "seconds": 0.0}


def run_rounds(out: Path, report: dict, rounds: int, desc: str, one_round: Callable[[int], dict],
               save_as: Callable[[Path, dict], None], key: str = "rounds", best: float = -np.inf,
               names: tuple[str, str] = ("round-{:02d}.pt", "best.pt")) -> dict:
    """The DAgger loop of this module and of distill: ``one_round(index)`` collects, fits and scores (its entry
    holds "validation" and "seconds"); each round's network is saved as round-NN.pt and the best by validation
    (better than ``best`` too) as best.pt (``save_as(path, entry)``); report.json is written after every round,
    so a run resumes there. ``key``: the report's list of these rounds; ``names``: the round's file (a format)
    and the best's."""
    from tqdm import tqdm

    report.setdefault(key, [])
    done = len(report[key])
    best = max([entry["validation"] for entry in report[key]] + [best])
    for index in tqdm(range(done, rounds), desc=desc, unit="round", file=sys.stderr, initial=done, total=rounds):
        entry = {"round": index, **one_round(index)}
        report[key].append(entry)
        report["seconds"] += entry["seconds"]
        save_as(out / names[0].format(index), entry)
        if entry["validation"] > best:
            best = entry["validation"]
            save_as(out / names[1], entry | {"training_seconds": report["seconds"]})
        (out / "report.json").write_text(json.dumps(report, indent=1))
        print(json.dumps(entry), file=sys.stderr, flush=True)
    return report


def train(out: Path, params: PlantParameters, options: Options, public: np.ndarray | None) -> dict:
    """All rounds; returns the report (also written to out/report.json). Resumes from out/round-NN.pt."""
    torch.set_num_threads(1)        # small batches: threads only contend
    torch.manual_seed(options.seed)
    out.mkdir(parents=True, exist_ok=True)
    report = load_report(out)
    note_changed_options(out / "options.json", options, len(report["rounds"]))
    plant_inputs = PLANT_INPUTS if options.plants else ()
    validation = Validation(params, options)
    centre, scale = default_normalisation(params, plant_inputs)
    critic = Critic(2 * params.nx + len(plant_inputs), list(options.hidden), centre, scale)
    if report["rounds"]:
        critic = load_checkpoint(out / f"round-{len(report['rounds']) - 1:02d}.pt").critic
    generator = torch.Generator().manual_seed(options.seed)

    def one_round(index: int) -> dict:
        start = time.time()
        run_round(index, critic if index > 0 else None, params, options, out, plant_inputs)
        data_seconds = time.time() - start
        fitted = fit(critic, load_rounds(out, index + 1, params), params, options, generator)
        entry = {"validation": validation(critic, plant_inputs), **fitted, "data_seconds": data_seconds,
                 "seconds": time.time() - start}
        if public is not None:
            entry["public"], sigma = score(critic, params, public, plant_inputs=plant_inputs)
            entry["public_hot_ic_sigma_first_100"] = float(sigma[1, :100].mean()) if len(public) > 1 else None
        return entry

    return run_rounds(out, report, options.rounds, "greedy-dagger", one_round,
                      lambda path, entry: save(path, critic, params, options, entry, plant_inputs))


@quiet_broken_pipe
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m packcool_trainer.greedy_dagger", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("runs") / "greedy-dagger",
                        help="output folder: data/round-NN.npz, round-NN.pt, best.pt, report.json (resumable)")
    parser.add_argument("--config", help="plant file or config folder (default config/plant.yaml)")
    parser.add_argument("--public", type=Path, help="also score every round on this IC file (reporting only)")
    for entry in fields(Options):
        flag, text = f"--{entry.name.replace('_', '-')}", entry.metadata["help"]
        if entry.name in ("switches", "hidden"):
            parser.add_argument(flag, type=int, nargs="+", default=list(entry.default), help=text)
        elif entry.name in CHOICES:
            parser.add_argument(flag, choices=CHOICES[entry.name], default=entry.default, help=text)
        else:
            parser.add_argument(flag, type=type(entry.default), default=entry.default, help=text)
    parser.add_argument("--search-ics", type=Path, help="only score the labeller itself on this IC file and exit")
    args = parser.parse_args(argv)
    values = {entry.name: getattr(args, entry.name) for entry in fields(Options)}
    values["switches"], values["hidden"] = tuple(values["switches"]), tuple(values["hidden"])
    options = Options(**values)
    try:
        options.validate()
        params = load_plant(args.config)
        if args.search_ics is not None:
            result = evaluate_policy(SearchPolicy(params, options), load_initial_conditions(args.search_ics), params)
            print(json.dumps({"policy": "search", "mean": result.mean}))
            return 0
        public = load_initial_conditions(args.public) if args.public is not None else None
        report = train(args.out, params, options, public)
        print(json.dumps({"best_validation": max(entry["validation"] for entry in report["rounds"]),
                          "seconds": report["seconds"]}))
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        raise                              # stdout's reader went away: quiet_broken_pipe's
    except OSError as error:
        print(f"error: {error.filename or args.out}: {error.strerror or error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
