"""Plant-aware HJBPPO (and an HJB critic) by distillation of a model search over the plant family.

A model search is taught to the actor over the family, and the actor to the HJB critic's greedy law.

    python -m packcool_trainer.distill --teacher search --out runs/family --rounds 12 --critic-rounds 8
    python -m packcool_controller.evaluate --policy hjbppo --checkpoint runs/family/best.pt --ics FILE
    python -m packcool_controller.evaluate --policy hjb-greedy --checkpoint runs/family/best-greedy.pt --ics FILE

The shipped single-plant HJBPPO is PPO with the HJB critic held fixed and a regression of the actor's mean
on the greedy actions that dominates its loss (scripts/reproduce.py, SHIPPED). Over a family of plants this
module takes the imitation alone, as DAgger. Each actor round (1) draws plants of the family
(packcool_sim.plant.family_member) and runs whole episodes under the current actor (round 0: PI), with
random flips, and with ``--greedy-episodes`` some under the critic's greedy law; (2) labels every stride-th
state with greedy_dagger's model search on the plant itself (``--teacher search``, the shipped recipe's: the
first action of the best of its bang-bang schedules with a PI tail, and the gap between its best cooling and
non-cooling branches), with a rollout on the plant (``--teacher rollout``: sigma = 0 or 1 for one step, then
the current actor, PI in round 0, or the thermostat tuned on that plant for --rollout-seconds, the same from
every state; the first action of the cheapest, the gap between the cheapest of each: near optimal closed
loop, not yet learnt well, docs/findings.md), or with the greedy law of a given critic (``--teacher
greedy``); (3) fits the actor's mean to those decisions on all rounds' states (gap-weighted logistic or mean squared
error, Adam) and, with teacher rollout or search, the critic too (greedy_dagger's loss: the sign of the
switching function grad_W V . B W against the decision, weighted by the gap, plus its value on the
behaviour's costs to go); (4) scores the actor and the greedy law on the validation plants (reward relative
to PI's, as greedy_dagger) and keeps the best of each (best.pt, best-greedy.pt). Then ``--critic-rounds``
rounds of the critic alone (``teach_critic``): its greedy law is run and the best actor labels what it
visits, which costs a forward pass where the search cost seconds. The hjbppo checkpoint holds the actor with
the critic of its round and the plant inputs of both networks (one shape for both). Everything is cached
under --out: a run resumes where it stopped, and a finished stage returns at once. What ships as hjbppo also
carries a trigger on the actor's mean (``choose_trigger``: a Schmitt trigger chosen on the validation plants,
policies.ActorPolicy), which ``ship_with_trigger`` writes into the shipped file.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing
import os
import pickle
import sys
import time
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from packcool_controller.checkpoint import (
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
    save_for_inference,
)
from packcool_controller.classical import BangBangPolicy, PIPolicy, Policy, closed_loop, tuned_thermostat
from packcool_controller.greedy import greedy_sigma
from packcool_controller.mlp_math import FlatMLP
from packcool_controller.networks import PLANT_INPUTS, Actor, Critic, default_normalisation
from packcool_controller.policies import ActorPolicy
from packcool_sim.cli import quiet_broken_pipe
from packcool_sim.config import load_plant
from packcool_sim.plant import (
    PlantParameters,
    Stepper,
    at_stepper_limit,
    axis_member,
    corner_member,
    initial_state,
    sample_coefficients,
)
from packcool_trainer import greedy_dagger
from packcool_trainer.config import option
from packcool_trainer.greedy_dagger import (
    CriticInputs,
    Validation,
    as_checkpoint,
    in_steps_of,
    label,
    load_report,
    round_plants,
    run_rounds,
    value_targets,
    write_round,
)

TEACHERS = ("greedy", "search", "rollout")
LABELLERS = ("search", "rollout")      # teachers that run the plant model: their labels carry a gap; a critic is fitted
LOSSES = ("mse", "gap-logistic")
CHOICES = {"teacher": TEACHERS, "loss": LOSSES}     # the options whose flag takes one of a few names
LOGISTIC_SHARPNESS = 4.0   # gap-logistic: softplus(-4 y mu): a label met with |mu| >= 1 costs <= 0.02


def _run_pickled(task: bytes) -> Any:
    """A worker's task: (function, args, kwargs) pickled when it was submitted."""
    function, args, kwargs = pickle.loads(task)
    return function(*args, **kwargs)


def _start_worker() -> None:
    """One core a worker: torch's threads and the batched stepper's (numba), so the workers do not contend (its
    rows are independent: the same results on any number of threads). Ctrl-C is the run's to handle: it stops
    the workers (Workers.close), which would otherwise each print their interruption."""
    import signal

    import numba

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    numba.set_num_threads(1)


class Workers:
    """Processes for a round's independent parts (a plant's episodes, the critic's fit beside the actor's, a
    score). Every part is seeded where it runs and its inputs are pickled when it is submitted, so a run gives
    the same rounds, bit for bit, with any number of jobs; jobs 1 runs each part at once, in this process."""

    def __init__(self, jobs: int) -> None:
        if jobs < 1:
            raise ValueError(f"jobs must be >= 1, got {jobs}")
        self.inline = jobs == 1
        self.pool = None if self.inline else ProcessPoolExecutor(
            jobs, mp_context=multiprocessing.get_context("spawn"), initializer=_start_worker)

    def submit(self, function: Callable, *args: Any, **kwargs: Any) -> Future:
        if self.pool is not None:
            return self.pool.submit(_run_pickled, pickle.dumps((function, args, kwargs)))
        future: Future = Future()
        try:
            future.set_result(function(*args, **kwargs))
        except Exception as error:   # raised again by result(), where a worker's would be
            future.set_exception(error)
        return future

    def close(self, abort: bool = False) -> None:
        """Shut the processes down; ``abort`` (an interrupted or failed run): at once, their parts unfinished."""
        if self.pool is None:
            return
        if abort:       # the pool has no public way to stop a running part (Python 3.14 adds terminate_workers)
            for process in list(getattr(self.pool, "_processes", {}).values()):
                process.terminate()
        self.pool.shutdown(cancel_futures=True)


def default_jobs() -> int:
    """One process per core, at most 4 (a round's parts are a dozen plants and two fits)."""
    return max(1, min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))


@dataclass
class Options:
    """What a run does (written to out/options.json)."""

    rounds: int = option(8, "DAgger rounds (each: collect, label, fit, score)")
    plants: int = option(12, "plants of the family per round")
    episodes: int = option(4, "episodes per plant and round")
    flip_probability: float = option(0.1, "probability per step that the behaviour takes the other action")
    stride: int = option(2, "keep every stride-th visited state")
    fit_steps: int = option(3000, "Adam steps per round (warm-started from the previous round's actor)")
    batch_size: int = option(512, "states per Adam step")
    lr: float = option(1e-3, "Adam learning rate (cosine-annealed over each round)")
    validation_plants: int = option(8, "validation plants (the --config plant and family members)")
    validation_ics: int = option(5, "validation ICs per validation plant")
    seed: int = option(0, "seed of the plants, the ICs, the exploration and the fit")
    teacher: str = option("greedy", "what labels the states: the critic's greedy law (greedy), greedy_dagger's "
                                    "model search on the plant itself (search), or a rollout on the plant of the "
                                    "current actor and of the plant's tuned thermostat: each action for one step, then "
                                    "either base for --rollout-seconds, the first action of the cheapest (rollout)")
    rollout_seconds: float = option(5.0, "teacher rollout: seconds of plant time each branch is costed for, the same "
                                         "from every state (a receding horizon: the actor sees no clock)")
    search_horizon: int = option(60, "teacher search: horizon in steps of the critic plant's dt")
    search_switches: tuple[int, ...] = option((1, 3, 10, 30, 60), "teacher search: steps the first action is held")
    search_tail: int = option(0, "teacher search: steps of PI run after each candidate schedule (its long-term "
                                 "cost), in steps of the critic plant's dt; 0: none")
    loss: str = option("mse", "fit: mean squared error on every label alike (mse), or a logistic loss on the sign of "
                              "the actor's mean weighted by the search's gap between its best cool and no-cool "
                              "branches (gap-logistic: bang-bang actions, a state where the decision costs more "
                              "counts more; teacher search only)")
    critic_fit_steps: int = option(2000, "teacher search: Adam steps per round of the critic's fit on the same labels "
                                         "(the sign of its switching function and its value: greedy_dagger's loss); "
                                         "0: the critic is kept as given")
    value_steps: int = option(400, "teacher search: steps run past the episode for the critic's costs to go")
    greedy_episodes: int = option(0, "teacher search, from round 1: episodes per plant and round under the critic's "
                                     "greedy law (with flips), besides --episodes under the actor: the states "
                                     "the greedy law drives itself into get labels too (DAgger for the critic)")
    hidden: tuple[int, ...] = option((128, 128), "without --critic: the hidden widths of both networks")
    critic_rounds: int = option(0, "teacher search, after the actor's rounds: DAgger rounds of the critic alone, its "
                                   "greedy law run and the best actor labelling what it visits (no search: cheap)")
    critic_episodes: int = option(8, "critic rounds: episodes per plant and round under the critic's greedy law")
    critic_stride: int = option(4, "critic rounds: keep every critic_stride-th visited state")
    critic_flip_probability: float = option(0.1, "critic rounds: flip probability of the greedy law's episodes (0: "
                                                 "its own states; with flips it never drifted where it fails)")
    critic_limit_plants: int = option(0, "critic rounds: as many of the round's family plants again with dt at the "
                                         "stepper limit (v dt / dx = 1, sharp coolant fronts: the paper's plant and "
                                         "its variants, which the family's dt seldom draws)")
    critic_axis_plants: int = option(0, "critic rounds: plants besides the family's (at most --plants): the --config "
                                        "plant with one physical parameter scaled within the family's range, on its "
                                        "grid at the stepper limit (the one-at-a-time variants a robustness table "
                                        "scores)")
    critic_edge_plants: int = option(0, "critic rounds: plants besides those (at most --plants): the --config plant "
                                        "with one physical parameter at an end of the family's range (x0.5 or x1.5), "
                                        "on its grid at the stepper limit (the family's edges, where the axis plants' "
                                        "uniform draws seldom land)")
    critic_corner_plants: int = option(0, "critic rounds: plants besides those (at most --plants): family members "
                                          "with two or three physical parameters at an end of their range at once "
                                          "(the family's corners, which the other draws seldom reach)")

    def validate(self) -> None:
        """A ValueError naming the first option no run can use."""
        for name in ("rounds", "plants", "episodes", "stride", "fit_steps", "batch_size", "validation_plants",
                     "validation_ics", "critic_episodes", "critic_stride"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("critic_fit_steps", "value_steps", "greedy_episodes", "critic_rounds", "critic_limit_plants",
                     "critic_axis_plants", "critic_edge_plants", "critic_corner_plants"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("critic_axis_plants", "critic_edge_plants", "critic_corner_plants"):
            if getattr(self, name) > self.plants:
                raise ValueError(f"{name} must be <= plants ({self.plants}): each is a plant's episodes of a round, "
                                 f"besides its family plants; got {getattr(self, name)}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must be one or more widths >= 1, got {self.hidden}")
        if not (math.isfinite(self.rollout_seconds) and self.rollout_seconds > 0.0):
            raise ValueError(f"rollout_seconds must be > 0, got {self.rollout_seconds}")
        if not (math.isfinite(self.lr) and self.lr > 0.0 and 0.0 <= self.flip_probability <= 1.0
                and 0.0 <= self.critic_flip_probability <= 1.0):
            raise ValueError(f"lr must be > 0 and flip_probabilities in [0, 1], got {self.lr}, {self.flip_probability}, "
                             f"{self.critic_flip_probability}")
        if self.teacher not in TEACHERS:
            raise ValueError(f"teacher must be one of {TEACHERS}, got {self.teacher!r}")
        if self.loss not in LOSSES:
            raise ValueError(f"--loss must be one of {', '.join(LOSSES)}, got {self.loss!r}")
        for name, used in (("loss", self.loss == "gap-logistic"), ("greedy_episodes", self.greedy_episodes),
                           ("critic_rounds", self.critic_rounds)):
            if used and self.teacher not in LABELLERS:
                raise ValueError(f"--{name.replace('_', '-')} {getattr(self, name)} needs --teacher search or "
                                 "rollout (the labeller's gaps and a critic fitted beside the actor)")
        self.search_options().validate()

    def search_options(self):
        """The labeller of greedy_dagger that teacher 'search' runs."""
        from packcool_trainer.greedy_dagger import Options as DaggerOptions

        return DaggerOptions(horizon=self.search_horizon, switches=self.search_switches, tail=self.search_tail,
                             tail_policy="pi" if self.search_tail else "zero")


def greedy_options(options: Options):
    """greedy_dagger's Options for this run: its family draw (plants, seed, validation) and the critic's fit (the
    search's horizon sets the temperature of the sign loss; the rollout's branches differ in one step)."""
    from packcool_trainer.greedy_dagger import Options as DaggerOptions

    return DaggerOptions(plants=options.plants, seed=options.seed, validation_plants=options.validation_plants,
                         validation_ics=options.validation_ics,
                         **({"horizon": 1, "switches": (1,)} if options.teacher == "rollout" else
                            {"horizon": options.search_horizon}),
                         fit_steps=max(1, options.critic_fit_steps), batch_size=options.batch_size, lr=options.lr,
                         hidden=options.hidden)


def rollout_label(u: np.ndarray, w: np.ndarray, horizon: int, plant: PlantParameters,
                  bases: list[Callable[[int, float], Policy]], chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Teacher rollout: per state, (decision, gap) of sigma = a for one step, then each base policy
    (``bases[j](rows, a)``, reset; a thermostat in the mode a), ``horizon`` steps in all, undiscounted: the
    decision is the first action of the cheapest, the gap the cheapest 0-branch's cost minus the cheapest
    1-branch's. With the horizon to the episode's end a rollout is at least as good as each of its (memoryless)
    bases from every state, a step of policy iteration; a fixed horizon has no such guarantee."""
    stepper = Stepper(plant)
    decision, gap = np.zeros(len(u)), np.zeros(len(u))
    for start in range(0, len(u), chunk):
        rows = slice(start, min(start + chunk, len(u)))
        count = rows.stop - rows.start
        branch_cost = np.empty((count, 2))
        for action in (0, 1):
            first = stepper.advance(u[rows], w[rows], np.full(count, float(action)))
            tails = [closed_loop(make(count, float(action)), stepper, first.u, first.w, horizon - 1)[3] for make in bases]
            branch_cost[:, action] = -first.reward + np.min(tails, axis=0)
        gap[rows] = branch_cost[:, 0] - branch_cost[:, 1]
        decision[rows] = (gap[rows] > 0.0).astype(np.float64)
    return decision, gap


def rollout_bases(actor: Actor | None, teacher: Checkpoint, plant: PlantParameters) -> list[Callable[[int, float], Policy]]:
    """Teacher rollout's base policies on ``plant``: the actor (PI before there is one) and the thermostat tuned on
    the plant (packcool-design's tuner), which starts in the mode of the branch's first action."""
    tuned = tuned_thermostat(Stepper(plant))
    behaviour = policy_of(actor, teacher)(plant) if actor is not None else None

    def thermostat(rows: int, action: float) -> Policy:
        policy = BangBangPolicy(tuned.set_point, tuned.band)
        policy.reset(rows)
        policy.cooling = np.full(rows, action > 0.5)
        return policy

    def actor_or_pi(rows: int, action: float) -> Policy:
        policy = behaviour if behaviour is not None else PIPolicy(plant.dt)
        policy.reset(rows)
        return policy

    return [actor_or_pi, thermostat]


def collect(actor: Actor | None, critic: FlatMLP, teacher: Checkpoint, plant: PlantParameters, options: Options,
            rng: np.random.Generator, episodes: int | None = None, greedy_behaviour: bool = False,
            actor_labels: bool = False) -> dict[str, np.ndarray]:
    """``episodes`` (default options.episodes) on ``plant`` under the actor (before there is one: the greedy law, or
    PI for a model teacher; ``greedy_behaviour``: the critic's greedy law), with random flips: every stride-th
    state in the networks' input units and the teacher's decision there. A model teacher (search, rollout)
    also keeps what the critic's fit needs: the switching function's direction on the critic's grid and the
    value target (the behaviour's cost to go, run value_steps past the episode to be complete).
    ``actor_labels`` (the critic stage): the actor labels the states instead of the search (its decision mu >
    0, and as the gap its mean clipped to [-1, 1], the sign flipped: cooling is a positive gap)."""
    torch.set_num_threads(1)                 # see greedy_dagger.fit
    inputs = CriticInputs.of(plant, teacher.plant, teacher.plant_inputs)
    stepper = Stepper(plant)
    u, w = initial_state(sample_coefficients(rng, plant, options.episodes if episodes is None else episodes), plant)
    kept, labels, kept_u, kept_w = [], [], [], []
    pi = PIPolicy(plant.dt)
    pi.reset(len(u))
    searching = options.teacher in LABELLERS
    steps = plant.episode_steps + (options.value_steps if searching else 0)
    costs = np.zeros((len(u), steps))
    cost_weight = plant.dt / teacher.plant.dt
    for step in range(steps):
        if options.teacher == "greedy" or greedy_behaviour:
            observation = torch.from_numpy(np.concatenate([u, w], axis=1))
            greedy = greedy_sigma(critic, observation, plant, inputs.grid_map, inputs.features).numpy()
        keep = step % options.stride == 0 and step < plant.episode_steps
        network_input = inputs.observation(u, w) if keep or (actor is not None and not greedy_behaviour) else None
        if greedy_behaviour:
            sigma = greedy
        elif actor is None:
            sigma = greedy if options.teacher == "greedy" else pi(u, w)    # PI runs only while it behaves
        else:
            with torch.no_grad():
                mean = actor(torch.from_numpy(network_input)).squeeze(-1).numpy()
            sigma = np.clip((mean + 1.0) / 2.0, 0.0, 1.0)
        flip = rng.random(len(u)) < options.flip_probability
        sigma = np.where(flip, 1.0 - np.round(sigma), sigma)
        if keep:
            kept.append(network_input)
            if options.teacher == "greedy":
                labels.append(greedy)
            else:
                kept_u.append(u)
                kept_w.append(w)
        u, w, _ = stepper.step(u, w, sigma)
        costs[:, step] = cost_weight * plant.dx * np.sum(u ** 2, axis=1)
    observation = np.concatenate(kept)
    bounded = np.isfinite(observation).all(axis=1) & (np.abs(observation[:, :2 * teacher.plant.nx])
                                                        .max(axis=1) < plant.blowup_limit)
    if not searching:
        return {"observation": observation[bounded], "label": np.concatenate(labels)[bounded],
                "gap": np.full(int(bounded.sum()), np.nan)}
    observation = observation[bounded]
    kept_u, kept_w = np.concatenate(kept_u)[bounded], np.concatenate(kept_w)[bounded]
    if actor_labels:
        with torch.no_grad():
            mean = actor(torch.from_numpy(observation)).squeeze(-1).numpy()
        decision, gap = (mean > 0.0).astype(np.float64), np.clip(mean, -1.0, 1.0)
    elif options.teacher == "rollout":
        horizon = max(1, round(options.rollout_seconds / plant.dt))
        decision, gap = rollout_label(kept_u, kept_w, horizon, plant, rollout_bases(actor, teacher, plant))
        gap = gap * cost_weight                                          # a cost per step of dt: per base step
    else:
        search = in_steps_of(options.search_options(), plant, teacher.plant)  # one batched search over every state
        decision, gap = label(kept_u, kept_w, plant, search)
        gap = gap * cost_weight                                          # a cost per step of dt: per base step
    value = value_targets(costs, cost_weight)[:, :plant.episode_steps:options.stride].T.reshape(-1)[bounded]
    return {"observation": observation, "label": decision, "gap": gap, "direction": inputs.direction(kept_w, plant),
            "value": np.where(np.isfinite(value), value, np.nan)}


def collect_seeded(actor: Actor | None, teacher: Checkpoint, plant: PlantParameters, options: Options,
                   seed: list[int], episodes: int | None = None, **kinds: bool) -> dict[str, np.ndarray]:
    """``collect`` under the greedy law of teacher's critic as it is now, its randomness drawn from ``seed`` (a
    worker's part of a round)."""
    return collect(actor, FlatMLP(teacher.critic), teacher, plant, options, np.random.default_rng(seed), episodes,
                   **kinds)


def gather(futures: list[Future]) -> dict[str, np.ndarray]:
    """The parts' states in the order they were submitted, one array per key."""
    parts: dict[str, list[np.ndarray]] = {}
    for future in futures:
        for key, value in future.result().items():
            parts.setdefault(key, []).append(value)
    return {key: np.concatenate(value) for key, value in parts.items()}


def round_parts(index: int, actor: Actor | None, teacher: Checkpoint, options: Options,
                plants: list[PlantParameters], workers: Workers, greedy: bool = False) -> list[Future]:
    """A round's episodes of one behaviour, a plant's a part: under the actor (PI in round 0), or ``greedy``
    (--greedy-episodes) under the greedy law of teacher's critic. The actor's do not read the critic."""
    if greedy:
        return [workers.submit(collect_seeded, actor, teacher, plant, options, [options.seed, index, 4, number],
                               options.greedy_episodes, greedy_behaviour=True) for number, plant in enumerate(plants)]
    return [workers.submit(collect_seeded, actor if index > 0 else None, teacher, plant, options,
                           [options.seed, index, 3, number]) for number, plant in enumerate(plants)]


def run_round(index: int, actor: Actor | None, teacher: Checkpoint, params: PlantParameters, options: Options,
              out: Path, plants: list[PlantParameters] | None = None, workers: Workers | None = None,
              under_actor: list[Future] | None = None) -> Path:
    """Collect and label one round's states (cached), a plant's episodes a part of ``workers`` (default: here);
    ``plants``: instead of round_plants' (fine_tune: one); ``under_actor``: the actor's parts, started already."""
    path = out / "data" / f"round-{index:02d}.npz"
    if path.is_file():
        return path
    workers = Workers(1) if workers is None else workers
    plants = round_plants(index, params, greedy_options(options)) if plants is None else plants
    if under_actor is None:
        under_actor = round_parts(index, actor, teacher, options, plants, workers)
    greedy = index > 0 and fits_critic(options) and options.greedy_episodes > 0
    under_greedy = round_parts(index, actor, teacher, options, plants, workers, greedy=True) if greedy else []
    parts = [part for number in range(len(plants))
             for part in [under_actor[number]] + ([under_greedy[number]] if greedy else [])]
    write_round(path, gather(parts))
    return path


def load_rounds(out: Path, count: int) -> dict[str, torch.Tensor]:
    """The first ``count`` rounds' states, labels and the search's gaps (NaN where none), stacked (DAgger
    aggregates); with the critic's direction and value targets where every round has them (teacher search)."""
    parts: dict[str, list[np.ndarray]] = {}
    for index in range(count):
        with np.load(out / "data" / f"round-{index:02d}.npz") as sample:
            for key in ("observation", "label", "direction", "value"):
                if key in sample:
                    parts.setdefault(key, []).append(sample[key])
            parts.setdefault("gap", []).append(sample["gap"] if "gap" in sample else np.full(len(sample["label"]),
                                                                                              np.nan))
    return {key: torch.from_numpy(np.concatenate(value)) for key, value in parts.items() if len(value) == count}


def fit_critic(critic: Critic, data: dict[str, torch.Tensor], params: PlantParameters, options: Options,
               generator: torch.Generator) -> dict[str, float]:
    """The critic fitted to the same labels as the actor, with greedy_dagger's loss (the gap-weighted sign of
    its switching function grad_W V . B W against the search's decision, and its value on the behaviour's
    costs to go), on the states with a finite gap: its greedy law learns the teacher the actor learns."""
    labelled = torch.isfinite(data["gap"])
    rows = {"observation": data["observation"], "decision": data["label"], "gap": data["gap"],
            "value": data["value"], "direction": data["direction"], "kind": torch.zeros_like(data["label"])}
    fitted = greedy_dagger.fit(critic, {key: value[labelled] for key, value in rows.items()}, params,
                        greedy_options(options), generator)
    return {f"critic_{key}": value for key, value in fitted.items()}


def fit_and_score_critic(critic: Critic, data: dict[str, torch.Tensor] | tuple[Path, int], params: PlantParameters,
                         options: Options, generator_state: torch.Tensor, validation: Validation,
                         plant_inputs: tuple[str, ...]) -> tuple[dict[str, torch.Tensor], torch.Tensor, dict]:
    """An actor round's critic part (a worker's, beside the actor's fit): fit_critic on ``data`` (or the first
    n rounds under a folder) from the fit's random stream where it stood, and its greedy law's validation score.
    Returns the fitted weights, the stream's state after the fit and the entry."""
    generator = torch.Generator()
    generator.set_state(generator_state)
    if isinstance(data, tuple):
        data = load_rounds(*data)
    entry = fit_critic(critic, data, params, options, generator)
    entry["greedy_validation"] = validation(critic, plant_inputs)
    return critic.state_dict(), generator.get_state(), entry


def fit(actor: Actor, data: dict[str, torch.Tensor], options: Options, generator: torch.Generator) -> dict[str, float]:
    """mse: the actor's mean regressed on y = 2 sigma_teacher - 1 (the teacher's actions in the actor's units).
    gap-logistic: softplus(-LOGISTIC_SHARPNESS y mu) weighted by |gap| / mean |gap| (at most 10, as greedy_dagger's
    sign loss; 1 where no gap), a cost-sensitive imitation in the manner of AggreVaTe: the search's decisions are
    bang-bang and an error costs what the gap between its branches says. Regressed on +-1, the mean sits between
    them near every switch and the clipped sigma (mu + 1) / 2 cools by halves: 4 default-plant ICs, that actor
    0.4% worse than PI, its sign 6.6% better; here |mu| grows past 1 wherever the teacher is sure."""
    torch.set_num_threads(1)                 # see greedy_dagger.fit: the same sums whatever ran before
    target = 2.0 * data["label"] - 1.0
    weight = torch.ones_like(target)
    if options.loss == "gap-logistic":
        gap = data["gap"].abs()
        known = torch.isfinite(gap)
        if known.any():
            weight = torch.where(known, gap / gap[known].mean(), 1.0).clamp(max=10.0)
    optimizer = torch.optim.Adam(actor.parameters(), lr=options.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, options.fit_steps)
    count = len(target)
    actor.train()
    for _ in range(options.fit_steps):
        batch = torch.randint(count, (options.batch_size,), generator=generator)
        mean = actor(data["observation"][batch]).squeeze(-1)
        if options.loss == "gap-logistic":
            loss = (weight[batch] * torch.nn.functional.softplus(-LOGISTIC_SHARPNESS * target[batch] * mean)).mean()
        else:
            loss = (mean - target[batch]).square().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
    actor.eval()
    with torch.no_grad():
        mean = actor(data["observation"]).squeeze(-1)
    return {"states": count, "mse": float((mean - target).square().mean()),
            "agreement": float(((mean > 0.0).double() == data["label"]).double().mean())}


def save(path: Path, actor: Actor, teacher: Checkpoint, options: Options, report: dict) -> None:
    """Actor and the critic it was taught by, in the one checkpoint format (algorithm hjbppo)."""
    save_checkpoint(path, algorithm="hjbppo", plant=teacher.plant, critic=teacher.critic, actor=actor, steps=0,
                    seed=options.seed, action_std=0.0, reward_scale=teacher.reward_scale,
                    extra={"distill": report}, plant_inputs=teacher.plant_inputs)


def policy_of(actor: Actor, teacher: Checkpoint) -> Callable[[PlantParameters], ActorPolicy]:
    """The actor as the controller of a plant (what validation scores)."""
    checkpoint = Checkpoint(algorithm="hjbppo", plant=teacher.plant, critic=teacher.critic, actor=actor,
                            hidden=list(actor.hidden), steps=0, seed=0, action_std=0.0,
                            reward_scale=teacher.reward_scale, plant_inputs=teacher.plant_inputs)
    return lambda plant: ActorPolicy(checkpoint, "hjbppo", plant.x, plant)


TRIGGER_BANDS = (0.3, 0.6, 0.9, 1.2, 1.5)   # choose_trigger's symmetric bands b: cool above mu = b, stop below -b


def trigger_score(checkpoint: Checkpoint, trigger: tuple[float, float] | None, validation: Validation) -> float:
    """The validation score (mean reward relative to PI's over the validation plants) of the checkpoint's actor
    under ``trigger`` (None: its mean as it is)."""
    triggered = dataclasses.replace(checkpoint, trigger=trigger)
    return validation.score(lambda plant: ActorPolicy(triggered, "hjbppo", plant.x, plant))


def choose_trigger(checkpoint: Checkpoint, bands: tuple[float, ...] = TRIGGER_BANDS, jobs: int = 1,
                   options: Options | None = None) -> tuple[tuple[float, float] | None, dict[str, float]]:
    """The actor's trigger (policies.ActorPolicy): of the symmetric ones (b, -b) for b in ``bands`` and none, the one
    of the best score on distill's validation plants (the --config plant and 7 family members of the selection
    seed, 5 ICs each: never a table's ICs). Symmetric about mu = 0, the actor's own decision boundary: one number
    chosen, not two. ``options``: another validation (its validation_plants, validation_ics, seed). Returns (the
    trigger, the score of each candidate by name)."""
    if not bands or not all(math.isfinite(band) and band > 0.0 for band in bands):
        raise ValueError(f"trigger bands must be numbers > 0, got {bands}")
    validation = Validation(checkpoint.plant, greedy_options(Options() if options is None else options))
    candidates: dict[str, tuple[float, float] | None] = {"none": None, **{f"{band:g}": (band, -band) for band in bands}}
    workers = Workers(jobs)
    try:
        parts = {name: workers.submit(trigger_score, checkpoint, trigger, validation)
                 for name, trigger in candidates.items()}
        scores = {name: part.result() for name, part in parts.items()}
    finally:
        workers.close()
    best = max(scores, key=lambda name: scores[name])         # the first of equal ones: none before any band
    return candidates[best], scores


def ship_with_trigger(source: Path, destination: Path, jobs: int = 1, **choice: Any
                      ) -> tuple[tuple[float, float] | None, dict]:
    """``source``'s actor and critic without training state (checkpoint.save_for_inference), with its trigger chosen
    by choose_trigger (``choice``: its bands, options) and the candidates' scores in its extra (what
    scripts/reproduce.py ships as hjbppo)."""
    checkpoint = load_checkpoint(source, expect_algorithm="hjbppo")
    trigger, scores = choose_trigger(checkpoint, jobs=jobs, **choice)
    save_for_inference(dataclasses.replace(checkpoint, trigger=trigger), destination,
                       extra={"trigger_validation": scores})
    return trigger, scores


def fits_critic(options: Options) -> bool:
    """Whether a run fits its critic to a model teacher's labels (and scores and keeps its greedy law)."""
    return options.teacher in LABELLERS and options.critic_fit_steps > 0


def new_critic(params: PlantParameters, options: Options) -> Checkpoint:
    """An untrained plant-aware critic on params' grid (what teacher search starts from without --critic)."""
    torch.manual_seed(options.seed)
    centre, scale = default_normalisation(params, PLANT_INPUTS)
    critic = Critic(2 * params.nx + len(PLANT_INPUTS), list(options.hidden), centre, scale)
    return as_checkpoint(critic, params, PLANT_INPUTS)


def train(out: Path, teacher: Checkpoint, options: Options, jobs: int = 1) -> dict:
    """All rounds; returns the report (also out/report.json). Resumes from out/round-NN.pt. With teacher search
    and critic_fit_steps the critic is fitted too each round, its greedy law scored, and the best critic by that
    score written as best-greedy.pt (an hjb-greedy checkpoint). ``jobs``: processes (Workers): the same rounds."""
    workers = Workers(jobs)
    try:
        report = train_with(workers, out, teacher, options)
    except BaseException:
        workers.close(abort=True)
        raise
    workers.close()
    return report


def train_with(workers: Workers, out: Path, teacher: Checkpoint, options: Options) -> dict:
    """train() on ``workers``."""
    torch.set_num_threads(1)
    torch.manual_seed(options.seed)
    out.mkdir(parents=True, exist_ok=True)
    params = teacher.plant
    report = load_report(out)
    (out / "options.json").write_text(json.dumps(asdict(options)))
    validation = Validation(params, greedy_options(options))
    centre, scale = default_normalisation(params, teacher.plant_inputs)
    actor = Actor(2 * params.nx + len(teacher.plant_inputs), list(teacher.hidden), centre, scale)
    if report["rounds"]:
        last = load_checkpoint(out / f"round-{len(report['rounds']) - 1:02d}.pt")
        actor, teacher = last.actor, dataclasses.replace(teacher, critic=last.critic)
    generator = torch.Generator().manual_seed(options.seed)
    critic_generator = torch.Generator().manual_seed(options.seed + 1)   # the actor's draws do not depend on it
    if report["rounds"]:
        restore_generators(out / f"rng-{len(report['rounds']) - 1:02d}.pt", actor=generator, critic=critic_generator)
    best_greedy = max((entry.get("greedy_validation", -np.inf) for entry in report["rounds"]), default=-np.inf)

    started: dict[int, list[Future]] = {}       # the next round's episodes under the actor, begun beside the critic

    def one_round(index: int) -> dict:
        nonlocal best_greedy
        start = time.time()
        run_round(index, actor, teacher, params, options, out, workers=workers, under_actor=started.pop(index, None))
        data_seconds = time.time() - start
        data = load_rounds(out, index + 1)
        critic_part = None
        if fits_critic(options):      # the critic's fit and score, beside the actor's (their streams are their own)
            critic_part = workers.submit(fit_and_score_critic, teacher.critic, data if workers.inline else
                                         (out, index + 1), params, options, critic_generator.get_state(),
                                         validation, teacher.plant_inputs)
        entry = fit(actor, data, options, generator)
        entry["validation"] = validation.score(policy_of(actor, teacher))
        if index + 1 < options.rounds and not (out / "data" / f"round-{index + 1:02d}.npz").is_file():
            started[index + 1] = round_parts(index + 1, actor, teacher, options, round_plants(
                index + 1, params, greedy_options(options)), workers)     # the actor is this round's final one
        if critic_part is not None:
            weights, stream, critic_entry = critic_part.result()
            teacher.critic.load_state_dict(weights)
            critic_generator.set_state(stream)
            entry |= critic_entry
            if entry["greedy_validation"] > best_greedy:
                best_greedy = entry["greedy_validation"]
                greedy_dagger.save(out / "best-greedy.pt", teacher.critic, params, greedy_options(options),
                            {"round": index, **entry}, teacher.plant_inputs)
        save_generators(out / f"rng-{index:02d}.pt", actor=generator, critic=critic_generator)
        return entry | {"data_seconds": data_seconds, "seconds": time.time() - start}

    report = run_rounds(out, report, options.rounds, "distill", one_round,
                        lambda path, entry: save(path, actor, teacher, options, entry))
    if fits_critic(options) and options.critic_rounds:
        report = teach_critic(out, report, teacher, actor, options, validation, best_greedy, critic_generator,
                              workers)
    return report


def save_generators(path: Path, **generators: torch.Generator) -> None:
    """The fits' random streams after a round (atomically), so that a resumed run draws what an unbroken one
    would: re-seeded on resume, its rounds differed from the uninterrupted run's (an outside check's finding)."""
    temporary = path.with_suffix(".tmp")
    torch.save({name: generator.get_state() for name, generator in generators.items()}, temporary)
    temporary.replace(path)


def restore_generators(path: Path, **generators: torch.Generator) -> None:
    """The streams saved after the round a run resumes from (none saved: a run from before they were)."""
    if path.is_file():
        states = torch.load(path, weights_only=True)
        for name, generator in generators.items():
            generator.set_state(states[name])


def teach_critic(out: Path, report: dict, teacher: Checkpoint, actor: Actor, options: Options,
                 validation: Validation, best: float, generator: torch.Generator, workers: Workers | None = None) -> dict:
    """The critic rounds: DAgger of the critic's greedy law with the final actor as its teacher. Each round runs
    the greedy law (flipped with critic_flip_probability) on the --config plant, fresh family plants and
    critic_limit_plants of them again at the stepper limit, critic_axis_plants one-at-a-time variants of the
    --config plant, critic_edge_plants such variants at the family's edges and critic_corner_plants family members
    with several parameters at their ends (the family's draws never give the base plant itself: at nx 101 and
    v dt / dx = 1 the greedy law of a critic fitted on family plants alone cost 1.6 times PI's, better than PI on 6
    of the 7 others; the one-at-a-time variants took it past PI on D x0.5; with flips, the states it visited were
    those where it agreed with the actor, 98 %, while unflipped it drifted within 600 steps to where it disagreed on 75 %), has
    the actor label every critic_stride-th state (its decision; as the gap its mean clipped to [-1, 1] in units of
    the search's median gap) and fits the critic on these and as many of the search's labels of the actor's
    rounds, drawn at random (all of those outnumbered the actor's labels ten to one, and the greedy law stayed
    behind PI). A critic fitted on the actor's states alone sees few of those its greedy law drives itself into
    (its validation stalled around twice PI's cost); the actor, which learned the search, labels them at the cost
    of a forward pass. With ``workers``, a round's greedy law is scored while the next round's episodes run under
    it, both beside the fit."""
    params = teacher.plant
    workers = Workers(1) if workers is None else workers
    if report.get("critic_rounds"):
        done = len(report["critic_rounds"])
        teacher = dataclasses.replace(teacher, critic=load_checkpoint(out / f"critic-round-{done - 1:02d}.pt").critic)
        restore_generators(out / f"critic-rng-{done - 1:02d}.pt", critic=generator)
    searched = load_rounds(out, options.rounds)
    median_gap = float(searched["gap"][torch.isfinite(searched["gap"])].abs().median())
    behaviour = dataclasses.replace(options, stride=options.critic_stride,
                                    flip_probability=options.critic_flip_probability)
    dagger_options = greedy_options(options)
    pending: dict[int, list[Future]] = {}          # a round's episodes, started under the critic that runs them
    loaded: dict[int, dict[str, torch.Tensor]] = {}    # the critic rounds' states read so far

    def episodes(index: int) -> list[Future]:
        """The round's greedy-law episodes under the critic as it is now, a plant's a part."""
        family = round_plants(options.rounds + index, params, dagger_options)
        axis_rng = np.random.default_rng([options.seed, options.rounds + index, 6])
        edge_rng = np.random.default_rng([options.seed, options.rounds + index, 7])
        corner_rng = np.random.default_rng([options.seed, options.rounds + index, 8])
        plants = ([params] + family + [at_stepper_limit(plant) for plant in family[:options.critic_limit_plants]]
                  + [axis_member(axis_rng, params) for _ in range(options.critic_axis_plants)]
                  + [axis_member(edge_rng, params, at_end=True) for _ in range(options.critic_edge_plants)]
                  + [corner_member(corner_rng, params) for _ in range(options.critic_corner_plants)])
        return [workers.submit(collect_seeded, actor, teacher, plant, behaviour, [options.seed, index, 5, number],
                               options.critic_episodes, greedy_behaviour=True, actor_labels=True)
                for number, plant in enumerate(plants)]

    def one_round(index: int) -> dict:
        start = time.time()
        path = out / "data" / f"critic-round-{index:02d}.npz"
        if not path.is_file():
            write_round(path, gather(pending.pop(index, None) or episodes(index)))
        data_seconds = time.time() - start
        for number in range(index + 1):
            if number not in loaded:
                with np.load(out / "data" / f"critic-round-{number:02d}.npz") as sample:
                    taught = {key: torch.from_numpy(sample[key]) for key in searched}
                loaded[number] = taught | {"gap": taught["gap"] * median_gap}
        labelled = [loaded[number] for number in range(index + 1)]
        count = min(len(searched["label"]), sum(len(part["label"]) for part in labelled))
        rows = torch.randperm(len(searched["label"]), generator=torch.Generator().manual_seed(index))[:count]
        labelled.append({key: value[rows] for key, value in searched.items()})     # as many as the actor's
        data = {key: torch.cat([part[key] for part in labelled]) for key in searched}
        entry = fit_critic(teacher.critic, data, params, options, generator)
        save_generators(out / f"critic-rng-{index:02d}.pt", critic=generator)
        score = workers.submit(validation, teacher.critic, teacher.plant_inputs)
        if index + 1 < options.critic_rounds and not (out / "data" / f"critic-round-{index + 1:02d}.npz").is_file():
            pending[index + 1] = episodes(index + 1)
        return {**entry, "validation": score.result(), "data_seconds": data_seconds, "seconds": time.time() - start}

    return run_rounds(out, report, options.critic_rounds, "critic", one_round,
                      lambda path, entry: greedy_dagger.save(path, teacher.critic, params, dagger_options, entry,
                                                             teacher.plant_inputs),
                      key="critic_rounds", best=best, names=("critic-round-{:02d}.pt", "best-greedy.pt"))


@quiet_broken_pipe
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m packcool_trainer.distill", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--critic", type=Path,
                        help="the plant-aware hjb-greedy checkpoint whose greedy law is taught (greedy_dagger --plants) "
                             "or, with --teacher search, fitted further; without it (teacher search only) a new critic "
                             "of --hidden widths on the --config plant's grid")
    parser.add_argument("--config", help="without --critic: plant file or config folder (default config/plant.yaml)")
    parser.add_argument("--out", type=Path, default=Path("runs") / "distill",
                        help="output folder: data/round-NN.npz, round-NN.pt, best.pt, report.json (resumable)")
    for entry in fields(Options):
        flag, text = f"--{entry.name.replace('_', '-')}", entry.metadata["help"]
        if entry.name in ("search_switches", "hidden"):
            parser.add_argument(flag, type=int, nargs="+", default=list(entry.default), help=text)
        elif entry.name in CHOICES:
            parser.add_argument(flag, choices=CHOICES[entry.name], default=entry.default, help=text)
        else:
            parser.add_argument(flag, type=type(entry.default), default=entry.default, help=text)
    parser.add_argument("--jobs", type=int, default=default_jobs(),
                        help="processes for a round's parts (a plant's episodes, the critic's fit beside the actor's); "
                             "the rounds are the same for any number")
    args = parser.parse_args(argv)
    values = {entry.name: getattr(args, entry.name) for entry in fields(Options)}
    values["search_switches"], values["hidden"] = tuple(values["search_switches"]), tuple(values["hidden"])
    options = Options(**values)
    try:
        options.validate()
        if args.critic is None and options.teacher not in LABELLERS:
            raise ValueError("--teacher greedy teaches a critic's greedy law: give it with --critic")
        teacher = load_checkpoint(args.critic) if args.critic is not None else new_critic(load_plant(args.config),
                                                                                           options)
        if not teacher.plant_inputs:
            raise ValueError(f"{args.critic}: the critic reads no plant parameters; train a plant-aware one with "
                             "python -m packcool_trainer.greedy_dagger --plants N")
        report = train(args.out, teacher, options, args.jobs)
        greedy = [entry[name] for key, name in (("rounds", "greedy_validation"), ("critic_rounds", "validation"))
                  for entry in report.get(key, []) if name in entry]
        print(json.dumps({"best_validation": max(entry["validation"] for entry in report["rounds"]),
                          "best_greedy_validation": max(greedy, default=None), "seconds": report["seconds"]}))
    except (ValueError, CheckpointError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted: the rounds done are in {args.out}; the same command resumes there", file=sys.stderr)
        return 130
    except BrokenPipeError:
        raise                              # stdout's reader went away: quiet_broken_pipe's
    except OSError as error:
        print(f"error: {error.filename or args.out}: {error.strerror or error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
