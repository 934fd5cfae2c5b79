"""Learner throughput: packcool PPO and HJBPPO beside Stable-Baselines3 PPO, same plant and hyperparameters.

    python benchmarks/bench_train.py [--steps 102400] [--repeats 3] [--json]       (make bench-train)

All three train from scratch on the default plant with the paper's hyperparameters: 8 plants x
128 steps per update, 10 epochs, minibatch 64, 2 x 64 tanh actor and critic, gamma 0.99, clip 0.2,
gradient-norm clip 0.5, GAE lambda 1 (packcool's default), one torch thread, no validation and no
logging. SB3 gets the environment exactly as a user would, ``make_vec_env("PackCooling-v0", 8)``.
Stable-Baselines3 is a benchmark-only extra (``make bench-train`` installs it into the venv).
The three run one after another in each of ``--repeats`` rounds, each in a fresh process (as a user runs
it: nothing one trainer sets, such as packcool's allocator settings, reaches the next): a ratio is taken
within a round (this host's speed drifts by tens of percent over minutes) and the median of the rounds is
reported, with their range and the BLAS kernels that ran. Prints steps/s per trainer and the ratios; ``--json`` prints one JSON
line instead.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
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


def blas_kernels() -> str:
    """The BLAS the compiled training kernels call (scipy's OpenBLAS) and the core type it runs, as threadpoolctl
    reports it; OPENBLAS_CORETYPE where the environment sets it."""
    import scipy.linalg.cython_blas  # noqa: F401  (loaded, so that threadpoolctl sees it)
    from threadpoolctl import threadpool_info

    found = sorted({f"{pool.get('internal_api')} {pool.get('version')} {pool.get('architecture')}"
                    for pool in threadpool_info() if pool.get("user_api") == "blas"})
    forced = os.environ.get("OPENBLAS_CORETYPE")
    return ", ".join(found) + (f" (OPENBLAS_CORETYPE={forced} in the environment)" if forced else "")


TRAINERS = {"sb3_ppo": lambda steps, out: time_stable_baselines3(steps),
            "packcool_ppo": lambda steps, out: time_packcool("ppo", steps, out),
            "packcool_hjbppo": lambda steps, out: time_packcool("hjbppo", steps, out)}


def time_in_a_fresh_process(name: str, steps: int) -> float:
    """Seconds of one trainer's run in a new interpreter (``--one NAME``; its stderr passed through)."""
    result = subprocess.run([sys.executable, __file__, "--one", name, "--steps", str(steps)], stdout=subprocess.PIPE,
                            text=True)
    if result.returncode:
        raise SystemExit(result.returncode)
    return float(result.stdout.split()[-1])


def ratios_to_sb3(rates: dict[str, float]) -> dict[str, float]:
    """packcool PPO's and HJBPPO's steps/s over SB3 PPO's, of one round."""
    return {"ppo_vs_sb3": rates["packcool_ppo"] / rates["sb3_ppo"],
            "hjbppo_vs_sb3": rates["packcool_hjbppo"] / rates["sb3_ppo"]}


@quiet_broken_pipe
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=102_400, help="timesteps per trainer (a multiple of 1024)")
    parser.add_argument("--repeats", type=int, default=3, help="rounds of the three trainers, one after another "
                                                             "(a ratio is taken within a round; the median is reported)")
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    parser.add_argument("--one", choices=sorted(TRAINERS), help=argparse.SUPPRESS)   # a round's child: its seconds
    args = parser.parse_args(argv)
    if args.steps < 1024 or args.steps % 1024:
        print("error: --steps must be a positive multiple of 1024", file=sys.stderr)
        return 2
    if args.repeats < 1:
        print("error: --repeats must be at least 1", file=sys.stderr)
        return 2
    if args.one:
        torch.set_num_threads(1)
        with tempfile.TemporaryDirectory() as folder:
            print(TRAINERS[args.one](args.steps, Path(folder)))
        return 0
    rounds = []
    for _ in range(args.repeats):
        walls = {name: time_in_a_fresh_process(name, args.steps) for name in TRAINERS}
        rounds.append({name: args.steps / wall for name, wall in walls.items()})
        if not args.json:
            rates, ratios = rounds[-1], ratios_to_sb3(rounds[-1])
            print(f"round {len(rounds)}: " + "  ".join(f"{name} {rate:6.0f} steps/s" for name, rate in rates.items())
                  + f"  PPO {ratios['ppo_vs_sb3']:.2f}x  HJBPPO {ratios['hjbppo_vs_sb3']:.2f}x SB3 PPO", flush=True)
    rates = {name: float(np.median([r[name] for r in rounds])) for name in rounds[0]}
    per_round = [ratios_to_sb3(r) for r in rounds]
    ratios = {key: [r[key] for r in per_round] for key in per_round[0]}
    result = {"steps": args.steps, "repeats": args.repeats, "blas": blas_kernels(),
              "steps_per_second": {k: round(v, 1) for k, v in rates.items()},
              **{key: round(float(np.median(values)), 2) for key, values in ratios.items()},
              "ratio_range": {key: [round(min(values), 2), round(max(values), 2)] for key, values in ratios.items()},
              "hjbppo_1m_minutes": round(1e6 / rates["packcool_hjbppo"] / 60, 2)}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{args.steps} steps each, {args.repeats} rounds, paper hyperparameters, 1 torch thread; BLAS: {result['blas']}")
    for name, rate in rates.items():
        print(f"  {name:16s} median {rate:8.0f} steps/s  1M steps in {1e6 / rate / 60:5.1f} min")
    print(f"  median of the rounds' ratios: packcool PPO / SB3 PPO {result['ppo_vs_sb3']:.2f}x "
          f"(range {result['ratio_range']['ppo_vs_sb3'][0]:.2f}-{result['ratio_range']['ppo_vs_sb3'][1]:.2f}), "
          f"packcool HJBPPO / SB3 PPO {result['hjbppo_vs_sb3']:.2f}x "
          f"(range {result['ratio_range']['hjbppo_vs_sb3'][0]:.2f}-{result['ratio_range']['hjbppo_vs_sb3'][1]:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
