"""A plant-aware actor for HJBPPO by distillation: the HJB critic's greedy law, taught to the actor over the family.

    python -m packcool_trainer.distill --critic runs/family-greedy/best.pt --out runs/family-hjbppo --rounds 8
    python -m packcool_controller.evaluate --policy hjbppo --checkpoint runs/family-hjbppo/best.pt --ics FILE

The shipped single-plant HJBPPO is PPO with the HJB critic held fixed and a regression of the actor's
mean on the greedy actions that dominates its loss (scripts/reproduce.py, SHIPPED). Over a family of
plants the trainer's PPO would need a vector env of many plants; this module takes the regression
alone, as DAgger: each round (1) draws plants of the family (packcool_sim.plant.family_member) and runs
whole episodes under the current actor (part of them with random flips, and round 0 under the greedy law
itself), (2) labels every visited state with the greedy law of the plant-aware critic on that plant
(sigma = 1 where grad_W V . B W < 0, greedy.switching_function) or, with ``--teacher search``, with
greedy_dagger's model search on the plant itself (the first action of the best of its bang-bang
schedules; the behaviour of round 0 is then PI), (3) fits the actor's mean to 2 sigma - 1
on all rounds' states (mean squared error, Adam), (4) scores the actor on the validation plants (reward
relative to PI's, as greedy_dagger) and keeps the best. The checkpoint is algorithm hjbppo with the
critic it was taught by and the plant inputs of both networks; the actor has the critic's hidden widths
(a checkpoint describes one shape for both). Rounds are cached under --out: a run
resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from packcool_controller.checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from packcool_controller.classical import PIPolicy
from packcool_controller.greedy import greedy_sigma
from packcool_controller.mlp_math import FlatMLP
from packcool_controller.networks import Actor, default_normalisation
from packcool_controller.policies import ActorPolicy
from packcool_sim.plant import PlantParameters, Stepper, initial_state, sample_coefficients
from packcool_trainer.config import option
from packcool_trainer.greedy_dagger import (
    CriticInputs,
    Validation,
    in_steps_of,
    label,
    load_report,
    round_plants,
    run_rounds,
    write_round,
)

TEACHERS = ("greedy", "search")
LOSSES = ("mse", "gap-logistic")
CHOICES = {"teacher": TEACHERS, "loss": LOSSES}     # the options whose flag takes one of a few names
LOGISTIC_SHARPNESS = 4.0   # gap-logistic: softplus(-4 y mu): a label met with |mu| >= 1 costs <= 0.02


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
    teacher: str = option("greedy", "what labels the states: the critic's greedy law (greedy) or greedy_dagger's "
                                    "model search on the plant itself (search)")
    search_horizon: int = option(60, "teacher search: horizon in steps of the critic plant's dt")
    search_switches: tuple[int, ...] = option((1, 3, 10, 30, 60), "teacher search: steps the first action is held")
    search_tail: int = option(0, "teacher search: steps of PI run after each candidate schedule (its long-term "
                                 "cost), in steps of the critic plant's dt; 0: none")
    loss: str = option("mse", "fit: mean squared error on every label alike (mse), or a logistic loss on the sign of "
                              "the actor's mean weighted by the search's gap between its best cool and no-cool "
                              "branches (gap-logistic: bang-bang actions, a state where the decision costs more "
                              "counts more; teacher search only)")

    def validate(self) -> None:
        """A ValueError naming the first option no run can use."""
        for name in ("rounds", "plants", "episodes", "stride", "fit_steps", "batch_size", "validation_plants",
                     "validation_ics"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (math.isfinite(self.lr) and self.lr > 0.0 and 0.0 <= self.flip_probability <= 1.0):
            raise ValueError(f"lr must be > 0 and flip_probability in [0, 1], got {self.lr}, {self.flip_probability}")
        if self.teacher not in TEACHERS:
            raise ValueError(f"teacher must be one of {TEACHERS}, got {self.teacher!r}")
        if self.loss not in LOSSES or (self.loss == "gap-logistic" and self.teacher != "search"):
            raise ValueError(f"loss must be one of {LOSSES} (gap-logistic with teacher search), got {self.loss!r}")
        self.search_options().validate()

    def search_options(self):
        """The labeller of greedy_dagger that teacher 'search' runs."""
        from packcool_trainer.greedy_dagger import Options as DaggerOptions

        return DaggerOptions(horizon=self.search_horizon, switches=self.search_switches, tail=self.search_tail,
                             tail_policy="pi" if self.search_tail else "zero")


def greedy_options(options: Options):
    """The family draw of greedy_dagger for this run's plants (its Options with plants and seed set)."""
    from packcool_trainer.greedy_dagger import Options as DaggerOptions

    return DaggerOptions(plants=options.plants, seed=options.seed, validation_plants=options.validation_plants,
                         validation_ics=options.validation_ics)


def collect(actor: Actor | None, critic: FlatMLP, teacher: Checkpoint, plant: PlantParameters, options: Options,
            rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Episodes on ``plant`` under the actor (before there is one: the greedy law, or PI for teacher search),
    with random flips: every stride-th state in the networks' input units and the teacher's decision there."""
    inputs = CriticInputs.of(plant, teacher.plant, teacher.plant_inputs)
    stepper = Stepper(plant)
    u, w = initial_state(sample_coefficients(rng, plant, options.episodes), plant)
    kept, labels, kept_u, kept_w = [], [], [], []
    pi = PIPolicy(plant.dt)
    pi.reset(len(u))
    for step in range(plant.episode_steps):
        if options.teacher == "greedy":
            observation = torch.from_numpy(np.concatenate([u, w], axis=1))
            greedy = greedy_sigma(critic, observation, plant, inputs.matrix, inputs.features).numpy()
        pi_sigma = pi(u, w)
        if actor is None:
            sigma = greedy if options.teacher == "greedy" else pi_sigma
        else:
            with torch.no_grad():
                mean = actor(torch.from_numpy(inputs.observation(u, w))).squeeze(-1).numpy()
            sigma = np.clip((mean + 1.0) / 2.0, 0.0, 1.0)
        flip = rng.random(len(u)) < options.flip_probability
        sigma = np.where(flip, 1.0 - np.round(sigma), sigma)
        if step % options.stride == 0:
            kept.append(inputs.observation(u, w))
            if options.teacher == "greedy":
                labels.append(greedy)
            else:
                kept_u.append(u)
                kept_w.append(w)
        u, w, _ = stepper.step(u, w, sigma)
    if options.teacher == "search":              # one batched search over every kept state
        search = in_steps_of(options.search_options(), plant, teacher.plant)
        decision, gap = label(np.concatenate(kept_u), np.concatenate(kept_w), plant, search)
        labels, gaps = [decision], gap * plant.dt / teacher.plant.dt     # a cost per step of dt: per base step
    else:
        gaps = np.full(sum(len(part) for part in kept), np.nan)
    return {"observation": np.concatenate(kept), "label": np.concatenate(labels), "gap": gaps}


def run_round(index: int, actor: Actor | None, teacher: Checkpoint, params: PlantParameters, options: Options,
              out: Path, plants: list[PlantParameters] | None = None) -> Path:
    """Collect and label one round's states (cached); ``plants``: instead of round_plants' (fine_tune: one)."""
    path = out / "data" / f"round-{index:02d}.npz"
    if path.is_file():
        return path
    critic = FlatMLP(teacher.critic)
    parts: dict[str, list[np.ndarray]] = {}
    for number, plant in enumerate(round_plants(index, params, greedy_options(options)) if plants is None else plants):
        rng = np.random.default_rng([options.seed, index, 3, number])
        for key, value in collect(actor if index > 0 else None, critic, teacher, plant, options, rng).items():
            parts.setdefault(key, []).append(value)
    write_round(path, {key: np.concatenate(value) for key, value in parts.items()})
    return path


def load_rounds(out: Path, count: int) -> dict[str, torch.Tensor]:
    """The first ``count`` rounds' states, labels and the search's gaps (NaN where none), stacked (DAgger
    aggregates)."""
    parts: dict[str, list[np.ndarray]] = {}
    for index in range(count):
        with np.load(out / "data" / f"round-{index:02d}.npz") as sample:
            for key in ("observation", "label"):
                parts.setdefault(key, []).append(sample[key])
            parts.setdefault("gap", []).append(sample["gap"] if "gap" in sample else np.full(len(sample["label"]),
                                                                                              np.nan))
    return {key: torch.from_numpy(np.concatenate(value)) for key, value in parts.items()}


def fit(actor: Actor, data: dict[str, torch.Tensor], options: Options, generator: torch.Generator) -> dict[str, float]:
    """mse: the actor's mean regressed on y = 2 sigma_teacher - 1 (the teacher's actions in the actor's units).
    gap-logistic: softplus(-LOGISTIC_SHARPNESS y mu) weighted by |gap| / mean |gap| (at most 10, as greedy_dagger's
    sign loss; 1 where no gap), a cost-sensitive imitation in the manner of AggreVaTe: the search's decisions are
    bang-bang and an error costs what the gap between its branches says. Regressed on +-1, the mean sits between
    them near every switch and the clipped sigma (mu + 1) / 2 cools by halves: 4 default-plant ICs, that actor
    0.4% worse than PI, its sign 6.6% better; here |mu| grows past 1 wherever the teacher is sure."""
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


def train(out: Path, teacher: Checkpoint, options: Options) -> dict:
    """All rounds; returns the report (also out/report.json). Resumes from out/round-NN.pt."""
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
        actor = load_checkpoint(out / f"round-{len(report['rounds']) - 1:02d}.pt").actor
    generator = torch.Generator().manual_seed(options.seed)

    def one_round(index: int) -> dict:
        start = time.time()
        run_round(index, actor, teacher, params, options, out)
        data_seconds = time.time() - start
        fitted = fit(actor, load_rounds(out, index + 1), options, generator)
        return {"validation": validation.score(policy_of(actor, teacher)), **fitted, "data_seconds": data_seconds,
                "seconds": time.time() - start}

    return run_rounds(out, report, options.rounds, "distill", one_round,
                      lambda path, entry: save(path, actor, teacher, options, entry))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m packcool_trainer.distill", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--critic", type=Path, required=True,
                        help="the plant-aware hjb-greedy checkpoint whose greedy law is taught (greedy_dagger --plants)")
    parser.add_argument("--out", type=Path, default=Path("runs") / "distill",
                        help="output folder: data/round-NN.npz, round-NN.pt, best.pt, report.json (resumable)")
    for entry in fields(Options):
        flag, text = f"--{entry.name.replace('_', '-')}", entry.metadata["help"]
        if entry.name == "search_switches":
            parser.add_argument(flag, type=int, nargs="+", default=list(entry.default), help=text)
        elif entry.name in CHOICES:
            parser.add_argument(flag, choices=CHOICES[entry.name], default=entry.default, help=text)
        else:
            parser.add_argument(flag, type=type(entry.default), default=entry.default, help=text)
    args = parser.parse_args(argv)
    values = {entry.name: getattr(args, entry.name) for entry in fields(Options)}
    values["search_switches"] = tuple(values["search_switches"])
    options = Options(**values)
    try:
        options.validate()
        teacher = load_checkpoint(args.critic)
        if not teacher.plant_inputs:
            raise ValueError(f"{args.critic}: the critic reads no plant parameters; train a plant-aware one with "
                             "python -m packcool_trainer.greedy_dagger --plants N")
        report = train(args.out, teacher, options)
        print(json.dumps({"best_validation": max(entry["validation"] for entry in report["rounds"]),
                          "seconds": report["seconds"]}))
    except (ValueError, CheckpointError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"error: {error.filename or args.out}: {error.strerror or error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
