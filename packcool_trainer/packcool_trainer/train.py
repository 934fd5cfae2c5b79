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
from packcool_controller.evaluate import evaluate_policy, validation_coefficients
from packcool_controller.policies import make_policy
from packcool_controller.networks import Actor, Critic, default_normalisation
from packcool_sim.config import ConfigError, load_plant
from packcool_sim.env import action_to_sigma
from packcool_sim.plant import PlantParameters
from packcool_sim.vector_env import PackCoolingVectorEnv
from packcool_trainer.config import TrainConfig
from packcool_trainer.hjb import physics_terms
from packcool_trainer.hjb_vi import HJBValueIteration
from packcool_trainer.hjbppo import HJBPPO
from packcool_trainer.ppo import PPO
from packcool_trainer.rollout import RolloutBuffer

ALGORITHM_CLASSES = {"ppo": PPO, "hjb-vi": HJBValueIteration, "hjbppo": HJBPPO}
PROGRESS_FIELDS = ["update", "timesteps", "episodes", "mean_episode_reward", "action_std", "policy_loss",
                   "value_loss", "mse_f", "mse_u", "mse_n", "hjb_residual", "entropy", "clip_fraction",
                   "greedy_fraction", "learning_rate_fraction", "steps_per_second", "wall_seconds"]
EPISODE_FIELDS = ["episode", "timesteps", "env", "reward"]
VALIDATION_FIELDS = ["update", "timesteps", "validation_reward"]


class Validator:
    """Scores checkpoints on the held-out validation ICs and keeps the best one as best.pt."""

    def __init__(self, algorithm: str, params: PlantParameters, out_dir: Path, resume_update: int | None) -> None:
        self.algorithm, self.params, self.out_dir = algorithm, params, out_dir
        self.coefficients = validation_coefficients(params)
        self.csv_path, self.best_path = out_dir / "validation.csv", out_dir / "best.pt"
        self.best = -float("inf")
        if resume_update is None:
            self.csv_path.unlink(missing_ok=True)
            self.best_path.unlink(missing_ok=True)
        else:
            _truncate_csv(self.csv_path, lambda row: int(row["update"]) <= resume_update)
            if self.csv_path.exists():
                with self.csv_path.open() as handle:
                    self.best = max((float(row["validation_reward"]) for row in csv.DictReader(handle)),
                                    default=-float("inf"))

    def __call__(self, checkpoint: Path, update: int, timesteps: int) -> float:
        score = evaluate_policy(make_policy(self.algorithm, self.params, checkpoint), self.coefficients, self.params).mean
        new = not self.csv_path.exists()
        with self.csv_path.open("a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=VALIDATION_FIELDS)
            if new:
                writer.writeheader()
            writer.writerow({"update": update, "timesteps": timesteps, "validation_reward": f"{score:.6f}"})
        if score > self.best:
            self.best = score
            temporary = self.best_path.with_suffix(".pt.tmp")
            shutil.copyfile(checkpoint, temporary)
            os.replace(temporary, self.best_path)
        return score


def build_algorithm(name: str, params: PlantParameters, config: TrainConfig, seed: int):
    """Networks (seeded) and the algorithm object."""
    if name not in ALGORITHM_CLASSES:
        raise ValueError(f"unknown algorithm {name!r}; choose from {', '.join(ALGORITHM_CLASSES)}")
    torch.manual_seed(seed)
    centre, scale = default_normalisation(params)
    obs_dim = 2 * params.nx
    critic = Critic(obs_dim, config.hidden, centre, scale)
    actor = Actor(obs_dim, config.hidden, centre, scale) if name != "hjb-vi" else None
    generator = torch.Generator().manual_seed(seed)
    return ALGORITHM_CLASSES[name](params, config, actor, critic, generator)


class Trainer:
    """Collect a horizon from a rollout source, compute advantages, update; log and checkpoint.

    The source is anything with the vector env's ``reset(seed=...)`` and ``step_sigma(sigma)``:
    the local batched env here, the ROS rollout source in the trainer node.
    """

    def __init__(self, algorithm_name: str, params: PlantParameters, config: TrainConfig, seed: int,
                 out_dir: Path | None, source: Any | None = None, total_steps: int | None = None) -> None:
        config.validate()
        self.params, self.config, self.seed, self.out_dir = params, config, seed, out_dir
        self.total_steps = total_steps          # the learning rates anneal over this many timesteps
        self.best_validation = float("nan")     # best score on the validation ICs, set by train()
        self.algorithm = build_algorithm(algorithm_name, params, config, seed)
        self.source = source if source is not None else PackCoolingVectorEnv(config.n_envs, params)
        self.buffer = RolloutBuffer(config.n_steps, config.n_envs, 2 * params.nx)
        self.observation, _ = self.source.reset(seed=seed)
        self.timesteps = 0
        self.update_index = 0
        self.episodes = 0
        self.running_reward = np.zeros(config.n_envs)
        self.recent_rewards: deque[float] = deque(maxlen=20)
        self.wall_seconds = 0.0
        self.on_update: list[Callable[[dict[str, float]], None]] = []
        self._writer = None

    @property
    def progress(self) -> float:
        """Fraction of the run done (0 without a total): drives the lr and P(greedy) schedules."""
        return min(1.0, self.timesteps / self.total_steps) if self.total_steps else 0.0

    # ---------------------------------------------------------------- collection
    def collect(self) -> list[tuple[int, int, float]]:
        """Fill the buffer with one horizon; returns finished episodes as (env, timesteps, reward)."""
        buffer, critic, scale = self.buffer, self.algorithm.critic, self.config.reward_scale
        buffer.reset()
        std = self.config.action_std(self.episodes)
        finished: list[tuple[int, int, float]] = []
        final_values = np.zeros((buffer.n_steps, buffer.n_envs))
        done_flags = np.zeros((buffer.n_steps, buffer.n_envs), dtype=bool)
        terminal_flags = np.zeros((buffer.n_steps, buffer.n_envs), dtype=bool)
        for t in range(buffer.n_steps):
            observation = torch.from_numpy(self.observation)
            action, log_prob, greedy = self.algorithm.act(observation, std)
            with torch.no_grad():
                value = critic(observation).numpy()
            next_observation, reward, terminated, truncated, info = self.source.step_sigma(action_to_sigma(action))
            buffer.add(self.observation, action, log_prob, reward * scale, value, greedy)
            self.running_reward += reward
            done = terminated | truncated
            if np.any(done):
                with torch.no_grad():
                    final_values[t] = critic(torch.from_numpy(info["final_obs"])).numpy()
                for env_index in np.flatnonzero(done):
                    self.episodes += 1
                    finished.append((int(env_index), self.timesteps + (t + 1) * buffer.n_envs,
                                     float(self.running_reward[env_index])))
                    self.recent_rewards.append(float(self.running_reward[env_index]))
                    self.running_reward[env_index] = 0.0
            done_flags[t], terminal_flags[t] = done, terminated
            self.observation = next_observation
        with torch.no_grad():
            last_value = critic(torch.from_numpy(self.observation)).numpy()
        for t in range(buffer.n_steps):
            following = buffer.values[t + 1] if t + 1 < buffer.n_steps else last_value
            next_value = np.where(done_flags[t], np.where(terminal_flags[t], 0.0, final_values[t]), following)
            buffer.set_next(t, next_value, done_flags[t].astype(np.float64))
        self.timesteps += buffer.n_steps * buffer.n_envs
        return finished

    # ---------------------------------------------------------------- one iteration
    def iterate(self) -> tuple[dict[str, float], list[tuple[int, int, float]]]:
        start = time.perf_counter()
        progress = self.progress
        self.algorithm.set_progress(progress)
        finished = self.collect()
        self.buffer.compute_physics(lambda observations: physics_terms(observations, self.params))
        self.buffer.compute_advantages(self.config.gamma, self.config.gae_lambda)
        std = self.config.action_std(self.episodes)
        stats = self.algorithm.update(self.buffer, std)
        self.update_index += 1
        elapsed = time.perf_counter() - start
        self.wall_seconds += elapsed
        stats.update({
            "update": self.update_index, "timesteps": self.timesteps, "episodes": self.episodes,
            "mean_episode_reward": float(np.mean(self.recent_rewards)) if self.recent_rewards else float("nan"),
            "action_std": std, "learning_rate_fraction": self.config.learning_rate_fraction(progress), "greedy_fraction": float(self.buffer.greedy.mean()),
            "steps_per_second": self.buffer.n_steps * self.buffer.n_envs / elapsed,
            "wall_seconds": self.wall_seconds,
        })
        for callback in self.on_update:
            callback(stats)
        return stats, finished

    # ---------------------------------------------------------------- checkpoints
    def save(self, path: Path) -> Path:
        source_state = {}
        if isinstance(self.source, PackCoolingVectorEnv):
            source_state = {"u": torch.from_numpy(self.source.u.copy()), "w": torch.from_numpy(self.source.w.copy()),
                            "steps": torch.from_numpy(self.source.steps.copy()),
                            "coefficients": torch.from_numpy(self.source.coefficients.copy()),
                            "rngs": [rng.bit_generator.state for rng in self.source._rngs]}
        extra = {
            "config": self.config.to_dict(), "update": self.update_index, "episodes": self.episodes,
            "wall_seconds": self.wall_seconds, "optimizer": self.algorithm.optimizer_state(),
            "generator": self.algorithm.generator.get_state(), "observation": torch.from_numpy(self.observation.copy()),
            "running_reward": torch.from_numpy(self.running_reward.copy()),
            "recent_rewards": list(self.recent_rewards), "source": source_state,
        }
        return save_checkpoint(path, algorithm=self.algorithm.name, plant=self.params, critic=self.algorithm.critic,
                               actor=self.algorithm.actor, steps=self.timesteps, seed=self.seed,
                               action_std=self.config.action_std(self.episodes),
                               reward_scale=self.config.reward_scale, extra=extra)

    def restore(self, path: Path) -> None:
        """Continue from a checkpoint written by save(): networks, optimisers, RNGs, plants."""
        loaded = load_checkpoint(path, expect_algorithm=self.algorithm.name)
        if loaded.plant != self.params:
            raise CheckpointError(f"{path}: trained on a different plant than the one configured")
        extra = loaded.extra
        self.algorithm.critic.load_state_dict(loaded.critic.state_dict())
        if self.algorithm.actor is not None and loaded.actor is not None:
            self.algorithm.actor.load_state_dict(loaded.actor.state_dict())
        self.algorithm.load_optimizer_state(extra["optimizer"])
        self.algorithm.generator.set_state(extra["generator"])
        self.timesteps, self.update_index, self.episodes = loaded.steps, int(extra["update"]), int(extra["episodes"])
        self.wall_seconds = float(extra["wall_seconds"])
        self.observation = extra["observation"].numpy().copy()
        self.running_reward = extra["running_reward"].numpy().copy()
        self.recent_rewards = deque(extra["recent_rewards"], maxlen=20)
        source_state = extra.get("source") or {}
        if source_state and isinstance(self.source, PackCoolingVectorEnv):
            self.source.u, self.source.w = source_state["u"].numpy().copy(), source_state["w"].numpy().copy()
            self.source.steps = source_state["steps"].numpy().copy()
            self.source.coefficients = source_state["coefficients"].numpy().copy()
            for rng, state in zip(self.source._rngs, source_state["rngs"]):
                rng.bit_generator.state = state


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


def train(algorithm: str, seed: int, steps: int, out_dir: Path, params: PlantParameters,
          config: TrainConfig | None = None, resume: bool = False, progress: bool = True,
          tensorboard: bool = True, validate: bool = True) -> Trainer:
    """Run training to ``steps`` timesteps with logs and checkpoints in out_dir."""
    config = config or TrainConfig()
    out_dir.mkdir(parents=True, exist_ok=True)
    trainer = Trainer(algorithm, params, config, seed, out_dir, total_steps=steps)
    checkpoint_path = out_dir / "checkpoint.pt"
    progress_path, episodes_path = out_dir / "progress.csv", out_dir / "episodes.csv"
    resumed = resume and checkpoint_path.exists()
    if resumed:
        trainer.restore(checkpoint_path)
        _truncate_csv(progress_path, lambda row: int(row["update"]) <= trainer.update_index)
        _truncate_csv(episodes_path, lambda row: int(row["timesteps"]) <= trainer.timesteps)
    else:
        for path in (progress_path, episodes_path):
            path.unlink(missing_ok=True)
    validator = Validator(algorithm, params, out_dir, trainer.update_index if resumed else None) if validate else None
    (out_dir / "config.json").write_text(json.dumps({"algorithm": algorithm, "seed": seed, "steps": steps,
                                                     "train": config.to_dict(), "plant": params.to_dict()}, indent=2))
    writer = None
    if tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out_dir / "tensorboard"), purge_step=trainer.timesteps or None)
    new_progress, new_episodes = not progress_path.exists(), not episodes_path.exists()
    with progress_path.open("a", newline="") as progress_file, episodes_path.open("a", newline="") as episode_file:
        progress_writer = csv.DictWriter(progress_file, fieldnames=PROGRESS_FIELDS, extrasaction="ignore")
        episode_writer = csv.DictWriter(episode_file, fieldnames=EPISODE_FIELDS)
        if new_progress:
            progress_writer.writeheader()
        if new_episodes:
            episode_writer.writeheader()
        bar = tqdm(total=steps, initial=min(trainer.timesteps, steps), unit="step", disable=not progress,
                   desc=f"{algorithm} seed {seed}", dynamic_ncols=True)
        episode_count = trainer.episodes
        while trainer.timesteps < steps:
            stats, finished = trainer.iterate()
            row = {key: stats.get(key, float("nan")) for key in PROGRESS_FIELDS}
            progress_writer.writerow(row)
            for env_index, timesteps, reward in finished:
                episode_count += 1
                episode_writer.writerow({"episode": episode_count, "timesteps": timesteps, "env": env_index,
                                         "reward": f"{reward:.6f}"})
            if writer is not None:
                for key in PROGRESS_FIELDS[3:]:
                    if key in stats and np.isfinite(stats[key]):
                        writer.add_scalar(f"train/{key}", stats[key], trainer.timesteps)
                for _, timesteps, reward in finished:
                    writer.add_scalar("train/episode_reward", reward, timesteps)
            bar.update(stats["timesteps"] - bar.n)
            bar.set_postfix(reward=f"{stats['mean_episode_reward']:.0f}", std=f"{stats['action_std']:.2f}")
            if trainer.update_index % config.checkpoint_interval == 0 or trainer.timesteps >= steps:
                progress_file.flush()
                episode_file.flush()
                trainer.save(checkpoint_path)
                if validator is not None:
                    score = validator(checkpoint_path, trainer.update_index, trainer.timesteps)
                    if writer is not None:
                        writer.add_scalar("validation/reward", score, trainer.timesteps)
        bar.close()
    if writer is not None:
        writer.close()
    trainer.save(out_dir / "final.pt")
    trainer.best_validation = validator.best if validator is not None else float("nan")
    return trainer


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m packcool_trainer.train", description=__doc__.splitlines()[0])
    parser.add_argument("--algo", required=True, choices=sorted(ALGORITHM_CLASSES))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=1_000_000, help="environment timesteps to train for")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt if present")
    parser.add_argument("--config", help="plant file or config folder (default config/plant.yaml)")
    parser.add_argument("--n-envs", type=int, default=TrainConfig.n_envs)
    parser.add_argument("--checkpoint-interval", type=int, default=TrainConfig.checkpoint_interval)
    parser.add_argument("--std-initial", type=float, default=TrainConfig.std_initial,
                        help="initial std of the Gaussian exploration, decayed per Algorithm 3 (paper: 0.3)")
    parser.add_argument("--greedy-probability", type=float, default=TrainConfig.greedy_probability,
                        help="HJBPPO: P(greedy action) in Algorithm 3 (paper: 0.5)")
    parser.add_argument("--greedy-decay-fraction", type=float, default=TrainConfig.greedy_decay_fraction,
                        help="HJBPPO: P(greedy action) falls linearly to 0 over this fraction of the run (paper: fixed)")
    parser.add_argument("--gae-lambda", type=float, default=TrainConfig.gae_lambda, help="GAE lambda (paper: 0.95)")
    parser.add_argument("--gamma", type=float, default=TrainConfig.gamma, help="discount per step (paper: 0.99)")
    parser.add_argument("--critic-return-weight", type=float, default=TrainConfig.critic_return_weight,
                        help="HJB critics: add this weight x MSE to the GAE returns (paper: 0)")
    parser.add_argument("--mean-bound-penalty", type=float, default=TrainConfig.mean_bound_penalty,
                        help="actor loss + this x mean(relu(|mu| - 1 - std)^2) (0: off)")
    parser.add_argument("--residual-scale", type=float, default=TrainConfig.residual_scale,
                        help="HJB critics: multiply the residual of eq. HJBLoss2 by this before squaring")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1 is fastest for 2x64 MLPs)")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--no-tensorboard", action="store_true")
    parser.add_argument("--no-validation", action="store_true", help="skip scoring checkpoints on the validation ICs")
    args = parser.parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    try:
        params = load_plant(args.config)
        config = TrainConfig(gamma=args.gamma, gae_lambda=args.gae_lambda, std_initial=args.std_initial,
                             n_envs=args.n_envs, checkpoint_interval=args.checkpoint_interval,
                             critic_return_weight=args.critic_return_weight,
                             residual_scale=args.residual_scale,
                             mean_bound_penalty=args.mean_bound_penalty, greedy_decay_fraction=args.greedy_decay_fraction)
        config.validate()
        trainer = train(args.algo, args.seed, args.steps, args.out, params, config, resume=args.resume,
                        progress=not args.no_progress, tensorboard=not args.no_tensorboard,
                        validate=not args.no_validation)
    except (ConfigError, CheckpointError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"trained {args.algo} seed {args.seed}: {trainer.timesteps} steps in {trainer.wall_seconds:.0f} s, "
          f"recent mean episode reward {np.mean(trainer.recent_rewards) if trainer.recent_rewards else float('nan'):.1f}; "
          f"checkpoint {args.out / 'final.pt'}"
          + (f"; best validation {trainer.best_validation:.1f} in {args.out / 'best.pt'}"
             if np.isfinite(trainer.best_validation) else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
