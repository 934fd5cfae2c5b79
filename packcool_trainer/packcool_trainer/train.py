"""Train PPO, HJB value iteration or HJBPPO on batched local rollouts.

    python -m packcool_trainer.train --algo hjbppo --seed 1 --steps 1000000 --out runs/train/hjbppo-1

Writes DIR/progress.csv (one row per update), DIR/episodes.csv (one row per finished episode),
TensorBoard logs in DIR/tensorboard, DIR/checkpoint.pt every --checkpoint-interval updates
(atomic) and DIR/final.pt at the end. At every checkpoint the deployed policy (actor mean; greedy for
HJB value iteration) is scored on 20 held-out validation ICs (DIR/validation.csv) and the best so
far is kept as DIR/best.pt, as SB3's EvalCallback does. ``--resume`` continues from DIR/checkpoint.pt after a kill,
bit-for-bit as if never stopped (CPU, same thread count). Training uses random initial
conditions only.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from tqdm import tqdm

from packcool_controller.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from packcool_controller.evaluate import evaluate_policy
from packcool_controller.initial_conditions import validation_coefficients
from packcool_controller.networks import Actor, Critic, default_normalisation
from packcool_controller.policies import make_policy
from packcool_sim.cli import quiet_broken_pipe
from packcool_sim.config import ConfigError, load_plant
from packcool_sim.env import action_to_sigma
from packcool_sim.plant import PlantParameters, Stepper
from packcool_sim.vector_env import PackCoolingVectorEnv
from packcool_trainer.algorithm import Algorithm
from packcool_trainer.config import TrainConfig, add_config_arguments, changed_options, config_from_arguments, describe_changes
from packcool_trainer.hjb import physics_terms
from packcool_trainer.hjb_vi import HJBValueIteration
from packcool_trainer.hjbppo import HJBPPO
from packcool_trainer.ppo import PPO
from packcool_trainer.rollout import RolloutBuffer

ALGORITHM_CLASSES = {"ppo": PPO, "hjb-vi": HJBValueIteration, "hjbppo": HJBPPO}
PROGRESS_FIELDS = ["update", "timesteps", "episodes", "mean_episode_reward", "action_std", "policy_loss",
                   "value_loss", "mse_f", "mse_u", "mse_n", "hjb_residual_mean_abs", "entropy", "clip_fraction",
                   "greedy_fraction", "learning_rate_fraction", "steps_per_second", "wall_seconds"]
EPISODE_FIELDS = ["episode", "timesteps", "env", "reward"]
VALIDATION_FIELDS = ["update", "timesteps", "validation_reward", "scored_on"]
TRAINING_PLANT = "the training plant"     # what validation scores on locally (over ROS: a model of the plant)


class Validator:
    """Scores checkpoints on the held-out validation ICs and keeps the best one as best.pt."""

    def __init__(self, algorithm: str, params: PlantParameters, out_dir: Path, resume_update: int | None,
                 scored_on: str = TRAINING_PLANT) -> None:
        self.algorithm, self.params, self.out_dir, self.scored_on = algorithm, params, out_dir, scored_on
        self.plant = Stepper(params, substep=True)     # a plant reported or identified beyond the scheme's limit
        self.coefficients = validation_coefficients(params)
        self.csv_path, self.best_path = out_dir / "validation.csv", out_dir / "best.pt"
        self.best = -float("inf")
        self.last_update = 0            # the last update scored (validation.csv)
        if resume_update is None:
            self.csv_path.unlink(missing_ok=True)
            self.best_path.unlink(missing_ok=True)
        else:
            _truncate_csv(self.csv_path, lambda row: int(row["update"]) <= resume_update)
            if self.csv_path.exists():
                with self.csv_path.open() as handle:
                    rows = list(csv.DictReader(handle))
                self.best = max((float(row["validation_reward"]) for row in rows), default=-float("inf"))
                self.last_update = max((int(row["update"]) for row in rows), default=0)

    def __call__(self, checkpoint: Path, update: int, timesteps: int) -> float:
        score = evaluate_policy(make_policy(self.algorithm, self.params, checkpoint), self.coefficients, self.params,
                                plant=self.plant).mean
        new = not self.csv_path.exists()
        with self.csv_path.open("a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=VALIDATION_FIELDS)
            if new:
                writer.writeheader()
            writer.writerow({"update": update, "timesteps": timesteps, "validation_reward": f"{score:.6f}",
                             "scored_on": self.scored_on})
        if score > self.best:
            self.best = score
            temporary = self.best_path.with_suffix(".pt.tmp")
            shutil.copyfile(checkpoint, temporary)
            os.replace(temporary, self.best_path)
        return score


def build_algorithm(config: TrainConfig, params: PlantParameters) -> Algorithm:
    """Networks (seeded, or from ``config.init_checkpoint``) and the algorithm object."""
    torch.manual_seed(config.seed)
    centre, scale = default_normalisation(params)
    obs_dim = 2 * params.nx
    critic = Critic(obs_dim, config.hidden, centre, scale)
    actor = Actor(obs_dim, config.hidden, centre, scale) if config.algorithm != "hjb-vi" else None
    if config.init_checkpoint:
        initial = load_checkpoint(config.init_checkpoint)
        if initial.plant.nx != params.nx or initial.hidden != list(config.hidden):
            raise CheckpointError(f"{config.init_checkpoint}: networks for nx {initial.plant.nx}, hidden "
                                  f"{initial.hidden}; this run has nx {params.nx}, hidden {list(config.hidden)}")
        critic.load_state_dict(initial.critic.state_dict())
        if actor is not None and initial.actor is not None:
            actor.load_state_dict(initial.actor.state_dict())
    generator = torch.Generator().manual_seed(config.seed)
    return ALGORITHM_CLASSES[config.algorithm](params, config, actor, critic, generator)


class Trainer:
    """Collect a horizon from a rollout source, compute advantages, update; checkpoint state.

    The source is anything with the vector env's ``reset(seed=...)``, ``step_sigma(sigma)``,
    ``num_envs`` and ``get_state()`` / ``set_state()``: the local batched env for the CLI, the ROS
    rollout source in the trainer node. Everything else is the same code. A source whose ``compiled_record()``
    gives a record (the local env on packcool's PDE stepper) has its plants stepped inside the act's compiled
    call, then ``step_transition`` (``compiled_collection``; the same numbers, tests/test_training.py).
    """

    compiled_collection = True      # step a source's plants in the act's compiled call where it offers that

    def __init__(self, config: TrainConfig, params: PlantParameters, source: Any | None = None) -> None:
        config.validate()
        config.apply_threads()      # the same intra-op threads here and in the critic process: the same sums
        self.params, self.config = params, config
        self.algorithm = build_algorithm(config, params)
        self.source = source if source is not None else PackCoolingVectorEnv(config.n_envs, params)
        if self.source.num_envs != config.n_envs:
            raise ValueError(f"the rollout source has {self.source.num_envs} plants, n_envs is {config.n_envs}")
        self.buffer = RolloutBuffer(config.n_steps, config.n_envs, 2 * params.nx)
        self.observation, _ = self.source.reset(seed=config.seed)
        self.timesteps = 0
        self.update_index = 0
        self.episodes = 0
        self.running_reward = np.zeros(config.n_envs)
        self.recent_rewards: deque[float] = deque(maxlen=20)
        self.wall_seconds = 0.0
        self.best_validation = float("nan")     # best score on the validation ICs, set by train()
        self._open_row: tuple[dict[str, float], list[tuple[int, int, float]]] | None = None   # its critic in flight
        self._finished_rows: list[tuple[dict[str, float], list[tuple[int, int, float]]]] = []
        self._final_observations: dict[int, np.ndarray] = {}
        self._done_flags = np.zeros((config.n_steps, config.n_envs), dtype=bool)
        self._terminal_flags = np.zeros((config.n_steps, config.n_envs), dtype=bool)

    @property
    def progress(self) -> float:
        """Fraction of the run done: drives the lr and P(greedy) schedules."""
        return min(1.0, self.timesteps / self.config.steps)

    def _tensor(self, observation: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(observation).to(self.algorithm.dtype)

    # ---------------------------------------------------------------- collection
    def collect(self, std: float) -> list[tuple[int, int, float]]:
        """Fill the buffer with one horizon at exploration std ``std`` and its bootstrap values; returns finished
        episodes as (env, timesteps, reward)."""
        finished = self.gather(std)
        self.bootstrap()
        return finished

    def gather(self, std: float) -> list[tuple[int, int, float]]:
        """Step the plants through one horizon into the buffer (values as the collection critic gives them);
        ``bootstrap`` then adds the values that GAE needs past each step. Reads no parameter of the training
        critic, so it may run while a critic update finishes (``overlap_collection``)."""
        buffer, scale = self.buffer, self.config.reward_scale
        buffer.reset()
        finished: list[tuple[int, int, float]] = []
        self._final_observations = {}
        # packcool's own plants are stepped inside the act's compiled call; any other source through step_sigma
        offers = self.compiled_collection and hasattr(self.source, "compiled_record")
        record = self.source.compiled_record() if offers else None
        for t in range(buffer.n_steps):
            if record is not None:
                chosen, sigma, transition = self.algorithm.act_and_step(self.observation, self.source.u,
                                                                        self.source.w, std, record)
                next_observation, reward, terminated, truncated, info = self.source.step_transition(sigma, transition)
            else:
                chosen = self.algorithm.act(self.observation, std)
                next_observation, reward, terminated, truncated, info = self.source.step_sigma(
                    action_to_sigma(chosen.actions))
            buffer.add(self.observation, chosen.actions, chosen.log_probs, reward * scale, chosen.values, chosen.greedy)
            self.running_reward += reward
            done = terminated | truncated
            if np.any(done):
                self._final_observations[t] = info["final_obs"]
                for env_index in np.flatnonzero(done):
                    self.episodes += 1
                    finished.append((int(env_index), self.timesteps + (t + 1) * buffer.n_envs,
                                     float(self.running_reward[env_index])))
                    self.recent_rewards.append(float(self.running_reward[env_index]))
                    self.running_reward[env_index] = 0.0
            self._done_flags[t], self._terminal_flags[t] = done, terminated
            self.observation = next_observation
        self.timesteps += buffer.n_steps * buffer.n_envs
        return finished

    def bootstrap(self) -> None:
        """The values past each step of the gathered horizon (0 at a terminal state, V(final observation) at a
        truncation, else the next step's), from the training critic as it is now; where collection read an
        earlier copy of a critic in training, the horizon's own values are taken again first."""
        buffer, critic, algorithm = self.buffer, self.algorithm.critic_net, self.algorithm
        if algorithm.overlaps and algorithm.base_rates["critic"] > 0.0:
            buffer.values[:] = algorithm.critic_values(buffer.observations)
        final_values = np.zeros((buffer.n_steps, buffer.n_envs))
        for t, final_observation in self._final_observations.items():
            final_values[t] = critic.forward(self._tensor(final_observation))[0].numpy()
        last_value = critic.forward(self._tensor(self.observation))[0].numpy()
        following = np.concatenate([buffer.values[1:], last_value[None]])
        done_flags, terminal_flags = self._done_flags, self._terminal_flags
        next_values = np.where(done_flags, np.where(terminal_flags, 0.0, final_values), following)
        for t in range(buffer.n_steps):
            buffer.set_next(t, next_values[t], done_flags[t].astype(np.float64))

    # ---------------------------------------------------------------- one iteration
    def iterate(self) -> list[tuple[dict[str, float], list[tuple[int, int, float]]]]:
        """One PPO iteration: schedules, collection, advantages, update (one std for both). Returns the rows
        (statistics, finished episodes) of the updates whose critic has finished: this one's, or with
        ``overlap_collection`` the previous one's (this update's critic goes on through the next collection;
        ``sync`` waits for it)."""
        start = time.perf_counter()
        self.algorithm.critic_worker()          # starting up beside this collection (its first updates: here)
        progress = self.progress
        self.algorithm.set_progress(progress)
        std = self.config.action_std(self.episodes)
        finished = self.gather(std)
        if self.algorithm.needs_physics:        # (no network involved: before the wait)
            self.buffer.compute_physics(lambda observations: physics_terms(observations, self.params))
        self._finish_critic()                   # the previous update's, which ran beside this collection
        self.bootstrap()
        self.buffer.compute_advantages(self.config.gamma, self.config.gae_lambda)
        stats = self.algorithm.begin_update(self.buffer, std)
        self.update_index += 1
        self._open_row = (stats, finished)
        if not self.algorithm.overlaps:         # (its critic's time is this iteration's)
            self._finish_critic()
        elapsed = time.perf_counter() - start
        self.wall_seconds += elapsed
        stats.update({
            "update": self.update_index, "timesteps": self.timesteps, "episodes": self.episodes,
            "mean_episode_reward": float(np.mean(self.recent_rewards)) if self.recent_rewards else float("nan"),
            "action_std": std, "learning_rate_fraction": self.config.learning_rate_fraction(progress),
            "greedy_fraction": float(self.buffer.greedy.mean()),
            "steps_per_second": self.buffer.n_steps * self.buffer.n_envs / elapsed,
            "wall_seconds": self.wall_seconds,
        })
        return self._take_rows()

    def sync(self) -> list[tuple[dict[str, float], list[tuple[int, int, float]]]]:
        """Wait for the critic update in flight (if any): the networks are then the update's; its row is returned."""
        self._finish_critic()
        return self._take_rows()

    def _finish_critic(self) -> None:
        if self._open_row is not None:
            stats, finished = self._open_row
            self._open_row = None
            stats.update(self.algorithm.finish_update())
            self._finished_rows.append((stats, finished))

    def _take_rows(self) -> list[tuple[dict[str, float], list[tuple[int, int, float]]]]:
        rows, self._finished_rows = self._finished_rows, []
        return rows

    def close(self) -> None:
        """Stop the algorithm's critic process (if any); the trainer can still save checkpoints."""
        self.algorithm.close()

    # ---------------------------------------------------------------- checkpoints
    def save(self, path: Path) -> Path:
        """A training checkpoint at ``path`` (after the critic update in flight, whose row ``sync`` then returns)."""
        self._finish_critic()
        self.algorithm.write_back()
        extra = {
            "config": self.config.to_dict(), "update": self.update_index, "episodes": self.episodes,
            "wall_seconds": self.wall_seconds, "optimizer": self.algorithm.optimizer_state(),
            "generator": self.algorithm.generator.get_state(), "observation": torch.from_numpy(self.observation.copy()),
            "running_reward": torch.from_numpy(self.running_reward.copy()),
            "recent_rewards": list(self.recent_rewards),
            "source": {key: torch.from_numpy(value) if isinstance(value, np.ndarray) else value
                       for key, value in self.source.get_state().items()},
        }
        if self.algorithm.collection_critic is not None:
            extra["collection_critic"] = self.algorithm.collection_critic.clone()
        return save_checkpoint(path, algorithm=self.algorithm.name, plant=self.params, critic=self.algorithm.critic,
                               actor=self.algorithm.actor, steps=self.timesteps, seed=self.config.seed,
                               action_std=self.config.action_std(self.episodes),
                               reward_scale=self.config.reward_scale, extra=extra)

    def restore(self, path: Path) -> None:
        """Continue from a checkpoint written by save(): networks, optimisers, RNGs, plants.

        A source that cannot restore its plants (simulators over ROS) starts new episodes instead.
        """
        loaded = load_checkpoint(path, expect_algorithm=self.algorithm.name)
        extra = loaded.extra
        missing = [key for key in ("optimizer", "generator", "update", "observation") if key not in extra]
        if missing:
            raise CheckpointError(f"{path}: not a training checkpoint (no {', '.join(missing)}); --resume needs "
                                  f"the checkpoint.pt of a run")
        if loaded.plant != self.params:
            raise CheckpointError(f"{path}: trained on a different plant than the one configured")
        try:
            self.algorithm.load_optimizer_state(extra["optimizer"])
        except (KeyError, TypeError, ValueError) as error:
            raise CheckpointError(f"{path}: {error}") from None
        self.algorithm.critic.load_state_dict(loaded.critic.state_dict())
        if self.algorithm.actor is not None and loaded.actor is not None:
            self.algorithm.actor.load_state_dict(loaded.actor.state_dict())
        self.algorithm.read_from_modules()
        if self.algorithm.overlaps:   # the critic the next collection reads (the current one if the run kept none)
            saved, flat = extra.get("collection_critic"), self.algorithm.critic_net.flat
            usable = isinstance(saved, torch.Tensor) and saved.shape == flat.shape
            self.algorithm.collection_critic = saved.to(flat.dtype).clone() if usable else None
        self.algorithm.generator.set_state(extra["generator"])
        self.timesteps, self.update_index, self.episodes = loaded.steps, int(extra["update"]), int(extra["episodes"])
        self.wall_seconds = float(extra["wall_seconds"])
        self.recent_rewards = deque(extra["recent_rewards"], maxlen=20)
        source_state = {key: value.numpy() if isinstance(value, torch.Tensor) else value
                        for key, value in (extra.get("source") or {}).items()}
        if self.source.set_state(source_state):
            self.observation = extra["observation"].numpy().copy()
            self.running_reward = extra["running_reward"].numpy().copy()
        else:
            self.observation, _ = self.source.reset(seed=self.config.seed + self.update_index)
            self.running_reward = np.zeros(self.config.n_envs)


def _truncate_csv(path: Path, keep: Callable[[dict[str, str]], bool]) -> None:
    """Drop rows written after the checkpoint we resume from (they will be produced again)."""
    if not path.exists():
        return
    with path.open() as handle:
        reader = csv.DictReader(handle)
        fields, rows = reader.fieldnames, [row for row in reader if keep(row)]
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)


class RunLogs:
    """progress.csv, episodes.csv and TensorBoard of one run folder (truncated to a resumed checkpoint)."""

    def __init__(self, out_dir: Path, trainer: Trainer, resumed: bool, tensorboard: bool) -> None:
        progress_path, episodes_path = out_dir / "progress.csv", out_dir / "episodes.csv"
        if resumed:
            _truncate_csv(progress_path, lambda row: int(row["update"]) <= trainer.update_index)
            _truncate_csv(episodes_path, lambda row: int(row["timesteps"]) <= trainer.timesteps)
        else:
            for path in (progress_path, episodes_path):
                path.unlink(missing_ok=True)
        self.episode_count = trainer.episodes
        new_progress, new_episodes = not progress_path.exists(), not episodes_path.exists()
        self.progress_file, self.episode_file = progress_path.open("a", newline=""), episodes_path.open("a", newline="")
        self.progress_writer = csv.DictWriter(self.progress_file, fieldnames=PROGRESS_FIELDS, extrasaction="ignore")
        self.episode_writer = csv.DictWriter(self.episode_file, fieldnames=EPISODE_FIELDS)
        if new_progress:
            self.progress_writer.writeheader()
        if new_episodes:
            self.episode_writer.writeheader()
        self.writer = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(out_dir / "tensorboard"), purge_step=trainer.timesteps or None)

    def write(self, stats: dict[str, float], finished: list[tuple[int, int, float]]) -> None:
        """One update's row, and a row per finished episode; progress.csv reaches the OS at once (a row per update:
        `tail -f` and bench_system follow a run live)."""
        self.progress_writer.writerow({key: stats.get(key, float("nan")) for key in PROGRESS_FIELDS})
        self.progress_file.flush()
        for env_index, timesteps, reward in finished:
            self.episode_count += 1
            self.episode_writer.writerow({"episode": self.episode_count, "timesteps": timesteps, "env": env_index,
                                          "reward": f"{reward:.6f}"})
        if self.writer is not None:
            for key in PROGRESS_FIELDS[3:]:
                if key in stats and np.isfinite(stats[key]):
                    self.writer.add_scalar(f"train/{key}", stats[key], int(stats["timesteps"]))
            for _, timesteps, reward in finished:
                self.writer.add_scalar("train/episode_reward", reward, timesteps)

    def scalar(self, name: str, value: float, timesteps: int) -> None:
        if self.writer is not None:
            self.writer.add_scalar(name, value, timesteps)

    def flush(self) -> None:
        self.progress_file.flush()
        self.episode_file.flush()

    def close(self) -> None:
        self.progress_file.close()
        self.episode_file.close()
        if self.writer is not None:
            self.writer.close()


# options a resumed run may change without changing what is learned (steps extends the run)
OPERATIONAL_OPTIONS = ("steps", "out", "checkpoint_interval", "validation", "tensorboard", "threads", "critic_process")


def write_run_config(path: Path, config: TrainConfig, params: PlantParameters, resumed_update: int | None,
                     scored_on: str = TRAINING_PLANT) -> None:
    """OUT/config.json: the run's options, plant and what validation scores on. A resume that changes a learning
    option says which on stderr, and the file keeps the earlier options in its "earlier" list with the update
    they applied up to."""
    current = {"train": config.to_dict(), "plant": params.to_dict(), "validation_scored_on": scored_on}
    earlier: list[dict] = []
    if resumed_update is not None and path.is_file():
        try:
            stored = json.loads(path.read_text())
        except (OSError, ValueError):
            stored = {}
        earlier = stored.get("earlier", []) if isinstance(stored, dict) else []
        changed = changed_options(stored.get("train", {}) if isinstance(stored, dict) else {}, current["train"],
                                  ignored=OPERATIONAL_OPTIONS)
        if changed:
            print(f"note: resuming {path.parent} at update {resumed_update} with changed options: "
                  f"{describe_changes(changed)} (the updates so far used the earlier ones, kept in {path.name})",
                  file=sys.stderr)
            earlier.append({"train": stored["train"], "used_for_updates_up_to": resumed_update})
    path.write_text(json.dumps({**current, "earlier": earlier} if earlier else current, indent=2))


def train(config: TrainConfig, params: PlantParameters, source: Any | None = None, resume: bool = False,
          progress: bool = True, on_update: Callable[[dict[str, float]], None] | None = None,
          on_checkpoint: Callable[[Path, int], None] | None = None, scored_on: str = TRAINING_PLANT) -> Trainer:
    """Train to ``config.steps`` timesteps with logs and checkpoints in ``config.out``.

    The one training loop: the CLI calls it with the local batched env, the trainer node with its
    ROS rollout source and callbacks that publish statistics and announce checkpoints. ``scored_on`` names
    what validation scores on (validation.csv, config.json): over ROS, packcool's model of the plant.
    """
    config.validate()
    out_dir = Path(config.out)
    trainer = Trainer(config, params, source)     # first: a bad --init-checkpoint leaves no empty OUT behind
    out_dir.mkdir(parents=True, exist_ok=True)
    checkpoint_path = out_dir / "checkpoint.pt"
    resumed = resume and checkpoint_path.exists()
    if resumed:
        trainer.restore(checkpoint_path)
        print(f"resuming {checkpoint_path} at update {trainer.update_index} ({trainer.timesteps} of {config.steps} steps)",
              file=sys.stderr)
    trainer.algorithm.critic_worker()      # before the bar's and the logs' threads: a forked critic process is up at once
    try:
        validator = Validator(config.algorithm, params, out_dir, trainer.update_index if resumed else None, scored_on) \
            if config.validation else None
        write_run_config(out_dir / "config.json", config, params, trainer.update_index if resumed else None, scored_on)
        logs = RunLogs(out_dir, trainer, resumed, config.tensorboard)
        if validator is not None and resumed and validator.last_update < trainer.update_index:
            # the run stopped while it scored this checkpoint (Ctrl-C during validation): score it now
            logs.scalar("validation/reward", validator(checkpoint_path, trainer.update_index, trainer.timesteps),
                        trainer.timesteps)
    except BaseException:
        trainer.close()                     # the critic process too
        raise
    bar = tqdm(total=config.steps, initial=min(trainer.timesteps, config.steps), unit="step", disable=not progress,
               desc=f"{config.algorithm} seed {config.seed}", dynamic_ncols=True)
    try:
        while trainer.timesteps < config.steps:
            rows = trainer.iterate()
            due = trainer.update_index % config.checkpoint_interval == 0 or trainer.timesteps >= config.steps
            if due:                         # the checkpoint holds the update's critic, and its row goes first
                rows += trainer.sync()
            for stats, finished in rows:
                logs.write(stats, finished)
                if on_update is not None:
                    on_update(stats)
                bar.update(stats["timesteps"] - bar.n)
                bar.set_postfix(reward=f"{stats['mean_episode_reward']:.0f}", std=f"{stats['action_std']:.2f}")
            if due:
                logs.flush()
                trainer.save(checkpoint_path)
                if on_checkpoint is not None:
                    on_checkpoint(checkpoint_path, trainer.timesteps)
                if validator is not None:
                    score = validator(checkpoint_path, trainer.update_index, trainer.timesteps)
                    logs.scalar("validation/reward", score, trainer.timesteps)
    finally:
        bar.close()
        logs.close()
        trainer.close()
    final = trainer.save(out_dir / "final.pt")
    if on_checkpoint is not None:
        on_checkpoint(final, trainer.timesteps)
    trainer.best_validation = validator.best if validator is not None else float("nan")
    return trainer


@quiet_broken_pipe
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m packcool_trainer.train", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add_config_arguments(parser)
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt if present")
    parser.add_argument("--plant", "--config", dest="plant",
                        help="plant file or config folder (default: config/plant.yaml when not given)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    try:
        config = config_from_arguments(args)
        config.validate()
        params = load_plant(args.plant)
        trainer = train(config, params, resume=args.resume, progress=not args.no_progress)
    except (ConfigError, CheckpointError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        raise                              # stdout's reader went away: quiet_broken_pipe's
    except OSError as error:
        print(f"error: {error.filename or args.out}: {error.strerror or error}", file=sys.stderr)
        return 2
    except RuntimeError as error:        # the critic process ended or failed: its own one-line reason
        print(f"error: {str(error).splitlines()[0]}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        checkpoint = Path(args.out) / "checkpoint.pt"
        print(f"interrupted: {checkpoint} holds the last checkpoint (--resume continues from it)" if checkpoint.is_file()
              else "interrupted before the first checkpoint: nothing to resume", file=sys.stderr)
        return 130
    recent = np.mean(trainer.recent_rewards) if trainer.recent_rewards else float("nan")
    best = trainer.best_validation
    print(f"trained {config.algorithm} seed {config.seed}: {trainer.timesteps} steps in {trainer.wall_seconds:.0f} s "
          f"of training{' (all runs of this folder)' if args.resume else ''}, "
          f"recent mean episode reward {recent:.1f}; checkpoint {Path(config.out) / 'final.pt'}"
          + (f"; best validation {best:.1f} in {Path(config.out) / 'best.pt'}" if np.isfinite(best) else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
