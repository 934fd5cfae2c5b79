"""Learner throughput: packcool PPO and HJBPPO beside Stable-Baselines3 PPO, same plant and hyperparameters.

    python benchmarks/bench_train.py [--steps 102400] [--json]       (make bench-train)

All three train from scratch on the default plant with the paper's hyperparameters: 8 plants x
128 steps per update, 10 epochs, minibatch 64, 2 x 64 tanh actor and critic, gamma 0.99, clip 0.2,
gradient-norm clip 0.5, GAE lambda 1 (packcool's default), one torch thread, no validation and no
logging. SB3 gets the environment exactly as a user would, ``make_vec_env("PackCooling-v0", 8)``.
Stable-Baselines3 is a benchmark-only extra (``make bench-train`` installs it into the venv).
Prints steps/s per trainer and the ratios; ``--json`` prints one JSON line instead.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

from packcool_sim.cli import quiet_broken_pipe
from packcool_sim.config import load_plant
from packcool_trainer.config import TrainConfig
from packcool_trainer.train import train


def time_packcool(algorithm: str, steps: int, out: Path) -> float:
    config = TrainConfig(algorithm=algorithm, steps=steps, out=str(out / algorithm), validation=False,
                         tensorboard=False, checkpoint_interval=10**6)
    start = time.perf_counter()
    train(config, load_plant(None), progress=False)
    return time.perf_counter() - start


def time_stable_baselines3(steps: int) -> float:
    try:
        from stable_baselines3 import PPO
        from stable_baselines3.common.env_util import make_vec_env
    except ImportError:
        raise SystemExit("error: stable-baselines3 is not installed; run `make bench-train` (it installs it)") from None
    import packcool_sim  # noqa: F401  (registers PackCooling-v0)

    config = TrainConfig()
    env = make_vec_env("PackCooling-v0", n_envs=config.n_envs, seed=0)
    model = PPO("MlpPolicy", env, n_steps=config.n_steps, batch_size=config.minibatch_size, n_epochs=config.epochs,
                learning_rate=config.actor_lr, gamma=config.gamma, gae_lambda=config.gae_lambda,
                clip_range=config.clip, max_grad_norm=config.max_grad_norm, ent_coef=0.0, device="cpu", seed=0,
                policy_kwargs={"net_arch": {"pi": list(config.hidden), "vf": list(config.hidden)},
                               "activation_fn": torch.nn.Tanh}, verbose=0)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    return time.perf_counter() - start


@quiet_broken_pipe
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=102_400, help="timesteps per trainer (a multiple of 1024)")
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    args = parser.parse_args(argv)
    if args.steps < 1024 or args.steps % 1024:
        print("error: --steps must be a positive multiple of 1024", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as folder:
        walls = {"sb3_ppo": time_stable_baselines3(args.steps),
                 "packcool_ppo": time_packcool("ppo", args.steps, Path(folder)),
                 "packcool_hjbppo": time_packcool("hjbppo", args.steps, Path(folder))}
    rates = {name: args.steps / wall for name, wall in walls.items()}
    result = {"steps": args.steps, "steps_per_second": {k: round(v, 1) for k, v in rates.items()},
              "ppo_vs_sb3": round(rates["packcool_ppo"] / rates["sb3_ppo"], 2),
              "hjbppo_vs_sb3": round(rates["packcool_hjbppo"] / rates["sb3_ppo"], 2),
              "hjbppo_1m_minutes": round(1e6 / rates["packcool_hjbppo"] / 60, 2)}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{args.steps} steps each, paper hyperparameters, 1 torch thread")
    for name, wall in walls.items():
        print(f"  {name:16s} {wall:7.1f} s  {rates[name]:8.0f} steps/s  1M steps in {1e6 / rates[name] / 60:5.1f} min")
    print(f"  packcool PPO / SB3 PPO: {result['ppo_vs_sb3']:.2f}x   packcool HJBPPO / SB3 PPO: {result['hjbppo_vs_sb3']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
