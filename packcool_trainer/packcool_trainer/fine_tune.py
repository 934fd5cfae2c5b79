"""The shipped learned controllers fine-tuned on one plant's model, within a wall-time budget (packcool-design --minutes).

The shipped hjb-greedy critic and hjbppo actor were trained over packcool's plant family; on a plant outside it
(a user's, identified from a bag) their decisions are an extrapolation. Two stages share the budget (half each, the actor
also what the critic left), both DAgger on that plant alone with the modules that trained them:

1. the critic (greedy_dagger): episodes of the behaviour mix under the current critic's greedy law on the plant,
   every 4th state labelled by the model search on the plant (bang-bang schedules over 0.3 s, then 1 s of PI),
   the critic fitted on all rounds so far, warm-started from the shipped critic (its grid and inputs stay; the
   plant's states are resampled onto them);
2. the actor (distill --teacher search): episodes under the current actor (PI in round 0), every 4th state
   labelled by the same search, the actor's mean regressed on them, warm-started from the shipped actor. The
   checkpoint is hjbppo with the critic of stage 1 (the shipped hjbppo's own where the two read other inputs).

A round runs about 8000 plant steps of episodes (a plant with short episodes runs more of them). Each stage keeps
its best network by mean reward on the tuning ICs, the shipped network scored first, so what comes out is never
worse than what shipped on those ICs (scoring elsewhere is the caller's business). A round starts only while the
stage's remaining time holds the previous round's duration (the first always runs). Episodes that blow up are
kept up to the blow-up, and states from which a search branch blows up get no label.
"""

from __future__ import annotations

import copy
import dataclasses
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from packcool_controller.checkpoint import Checkpoint, load_for_policy, save_checkpoint
from packcool_controller.classical import Policy
from packcool_controller.options import DEFAULT_OPTIONS
from packcool_controller.policies import ActorPolicy, HJBGreedyPolicy, calibrate_for_plant
from packcool_sim.plant import PlantParameters
from packcool_trainer import distill, greedy_dagger

CRITIC_SHARE = 0.5       # of the budget; the actor stage also gets what the critic stage left over
# One plant, a short budget: fewer behaviour episodes per round than a family run, more rounds. The labeller
# runs 1 s of PI after each candidate schedule (its long-term cost): on a plant with a heat offset, a slow
# coolant or a warm inlet the 0.3 s search alone is myopic (8 held-out ICs: search -464 / with the PI tail -442 /
# PI -453 on one such plant; -391 / -386 / -412 at U x0.5).
CRITIC_OPTIONS = greedy_dagger.Options(episodes=8, search_episodes=1, fit_steps=1000, plants=1, tail=100,
                                       tail_policy="pi")
# The actor is taught the same search (with its PI tail) on the plant, not the critic's greedy law: after one
# critic round the greedy law is still behind the search it was fitted to (-469 against -381 on one plant).
ACTOR_OPTIONS = distill.Options(episodes=8, stride=4, fit_steps=1500, teacher="search", search_horizon=30,
                                search_switches=(1, 3, 10, 30), search_tail=100)
STEPS_PER_ROUND = 8000   # plant steps of behaviour episodes per round: a plant with short episodes runs more of them
# CRITIC_OPTIONS.fit_steps is for a critic of this many weights (2 x 64 on 202 inputs, the single-plant critic that
# shipped when the budget was set); a larger critic takes fewer Adam steps, as many weight-steps in all (the
# plant-aware 2 x 128 critic's 1000 steps made a round 35 s on an idle machine, 146-178 s on a loaded one; 393
# steps: 21 s idle, and the actor stage of `--minutes 1` gets two rounds where it got one)
FIT_WEIGHTS = 202 * 64 + 64 + 64 * 64 + 64 + 64 + 1


def round_options(plant: PlantParameters, base: PlantParameters) -> tuple[greedy_dagger.Options, distill.Options]:
    """The stages' options for ``plant`` under a critic of ``base``: as many episodes as make STEPS_PER_ROUND
    steps (at least the defaults), one episode of the search's own path, and the steps run past an episode for
    its costs to go counted in base's steps (gamma^400 per base.dt: 4 s at dt 0.01 on every plant)."""
    episodes = max(CRITIC_OPTIONS.episodes, round(STEPS_PER_ROUND / plant.episode_steps))
    value_steps = max(1, round(CRITIC_OPTIONS.value_steps * base.dt / plant.dt))
    return (dataclasses.replace(CRITIC_OPTIONS, episodes=episodes, value_steps=value_steps),
            dataclasses.replace(ACTOR_OPTIONS, episodes=max(ACTOR_OPTIONS.episodes, episodes)))


@dataclass
class Stage:
    """What one stage did: rounds run, the mean reward on the tuning ICs of the shipped and of the kept network."""

    name: str
    path: Path
    rounds: int
    shipped: float
    tuned: float
    seconds: float

    @property
    def improved(self) -> bool:
        return self.tuned > self.shipped


def _rounds(deadline: float, one_round: Callable[[int], float], network: torch.nn.Module, best: float) -> tuple[int, float]:
    """Rounds of ``one_round(index) -> score`` (which trains ``network``) while the time to ``deadline`` holds the
    last round's duration; ``network`` ends with the weights of the best score, ``best`` (its own) included.
    Returns (rounds run, best score)."""
    best_state = copy.deepcopy(network.state_dict())
    index, last = 0, 0.0
    while index == 0 or time.monotonic() + last <= deadline:
        started = time.monotonic()
        score = one_round(index)
        if score > best:
            best, best_state = score, copy.deepcopy(network.state_dict())
        last, index = time.monotonic() - started, index + 1
    network.load_state_dict(best_state)
    return index, best


def tune_critic(plant: PlantParameters, score: Callable[[Policy], float], seconds: float, work: Path,
                progress: Callable[[str], None]) -> tuple[Checkpoint, Stage]:
    """Stage 1: the shipped critic, fine-tuned on ``plant`` for about ``seconds``; the best of it and the shipped."""
    started = time.monotonic()
    shipped = load_for_policy(None, "hjb-greedy")
    base, inputs = shipped.plant, shipped.plant_inputs
    options = round_options(plant, base)[0]
    critic = copy.deepcopy(shipped.critic)
    weights = sum(parameter.numel() for parameter in critic.parameters())
    options = dataclasses.replace(options, fit_steps=max(100, round(options.fit_steps * min(1.0, FIT_WEIGHTS / weights))))
    checkpoint = greedy_dagger.as_checkpoint(critic, base, inputs)

    def greedy_score() -> float:      # as a controller deploys it: calibrated for the plant (policies.make_policy)
        policy = HJBGreedyPolicy(checkpoint, plant=plant)
        return score(calibrate_for_plant(policy, "hjb-greedy", plant, DEFAULT_OPTIONS.calibration_ics, cache=False))

    shipped_score = greedy_score()
    generator = torch.Generator().manual_seed(options.seed)

    def one_round(index: int) -> float:
        greedy_dagger.run_round(index, critic, base, options, work, inputs, plants=[plant])
        fitted = greedy_dagger.fit(critic, greedy_dagger.load_rounds(work, index + 1, base), base, options,
                                   generator)
        result = greedy_score()
        progress(f"    critic round {index}: {result:10.2f} on the tuning ICs (shipped {shipped_score:.2f}; "
                 f"sign agreement {fitted['weighted_sign_agreement']:.3f})")
        return result

    rounds, best = _rounds(started + seconds, one_round, critic, shipped_score)
    return checkpoint, Stage("hjb-greedy", work / "hjb-greedy.pt", rounds, shipped_score, best,
                             time.monotonic() - started)


def tune_actor(plant: PlantParameters, teacher: Checkpoint, score: Callable[[Policy], float], seconds: float,
               work: Path, progress: Callable[[str], None]) -> tuple[Checkpoint, Stage]:
    """Stage 2: the shipped actor taught the model search on ``plant``, in one checkpoint with ``teacher`` (the
    critic of stage 1) where both read the same inputs, else with the shipped hjbppo's own critic (a plant-aware
    actor beside a single-plant critic: one checkpoint holds one set of plant inputs); the best of it and the
    shipped actor. Both are scored as deployed, their trigger calibrated for the plant; the rounds collect under the
    mean, as the shipped actor was trained (collecting under the trigger was not better: docs/findings.md)."""
    started = time.monotonic()
    shipped = load_for_policy(None, "hjbppo")
    if (shipped.actor.obs_dim, shipped.plant_inputs) != (2 * teacher.plant.nx + len(teacher.plant_inputs),
                                                         teacher.plant_inputs):
        teacher = shipped
    options = round_options(plant, teacher.plant)[1]
    actor = copy.deepcopy(shipped.actor)
    checkpoint = dataclasses.replace(teacher, algorithm="hjbppo", actor=actor, hidden=list(actor.hidden),
                                     trigger=shipped.trigger)       # the shipped actor's trigger stays with it

    def actor_score(candidate: Checkpoint) -> float:      # calibrated for the plant, as a controller deploys it
        policy = ActorPolicy(candidate, "hjbppo", plant.x, plant)
        return score(calibrate_for_plant(policy, "hjbppo", plant, DEFAULT_OPTIONS.calibration_ics, cache=False))

    shipped_score = actor_score(shipped)
    generator = torch.Generator().manual_seed(options.seed)

    def one_round(index: int) -> float:
        distill.run_round(index, actor, teacher, teacher.plant, options, work, plants=[plant])
        fitted = distill.fit(actor, distill.load_rounds(work, index + 1), options, generator)
        result = actor_score(checkpoint)
        progress(f"    actor round {index}: {result:10.2f} on the tuning ICs (shipped {shipped_score:.2f}; "
                 f"agreement with the search {fitted['agreement']:.3f})")
        return result

    rounds, best = _rounds(started + seconds, one_round, actor, shipped_score)
    return checkpoint, Stage("hjbppo", work / "hjbppo.pt", rounds, shipped_score, best, time.monotonic() - started)


def fine_tune(plant: PlantParameters, score: Callable[[Policy], float], seconds: float, out: Path,
              progress: Callable[[str], None] = print) -> list[Stage]:
    """Both stages within about ``seconds``; the checkpoints go to out/hjb-greedy.pt and out/hjbppo.pt (round data
    under out/fine-tune, removed after: it describes this plant only). ``score(policy)``: mean reward on the tuning
    ICs of the plant's model."""
    if plant.substeps > 1:
        raise ValueError(f"v dt / dx = {plant.courant_number:.3g} > 1: fine-tuning runs the plant's stepper at its "
                         f"own dt, which needs <= 1")
    torch.set_num_threads(1)            # small batches: threads only contend
    torch.manual_seed(CRITIC_OPTIONS.seed)
    work = out / "fine-tune"
    shutil.rmtree(work, ignore_errors=True)
    started = time.monotonic()
    try:
        teacher, critic_stage = tune_critic(plant, score, CRITIC_SHARE * seconds, work / "critic", progress)
        hjbppo, actor_stage = tune_actor(plant, teacher, score, seconds - (time.monotonic() - started),
                                         work / "actor", progress)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    stages = []
    # the plant trained on, on the networks' grid (the plant's states are resampled onto it): a controller on
    # this plant then warns of the grid only, not of parameters the networks were fine-tuned for
    trained_on = plant.replace(nx=teacher.plant.nx, stepper_limit=False)
    for stage, checkpoint in ((critic_stage, teacher), (actor_stage, hjbppo)):
        stage.path = out / f"{stage.name}.pt"
        save_checkpoint(stage.path, algorithm=checkpoint.algorithm, plant=trained_on, critic=checkpoint.critic,
                        actor=checkpoint.actor, steps=0, seed=0, action_std=0.0,
                        reward_scale=checkpoint.reward_scale, plant_inputs=checkpoint.plant_inputs,
                        trigger=checkpoint.trigger if checkpoint.actor is not None else None,
                        extra={"fine_tuned_on": plant.to_dict(), "rounds": stage.rounds,
                               "tuning_reward": stage.tuned, "shipped_tuning_reward": stage.shipped})
        stages.append(stage)
    return stages

