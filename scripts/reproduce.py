"""Reproduce the paper's experiment: PPO, HJB value iteration and HJBPPO, 5 seeds x 1M steps each.

    python scripts/reproduce.py [--steps 1000000] [--seeds 5] [--jobs 2] [--out runs/reproduce] [--figures-only]

Runs are independent processes (``--jobs`` at a time, one per core), each resumable: rerunning the
command after a kill continues every unfinished run from its last checkpoint and skips finished
ones. At the end it draws the paper's figures into docs/: the reward curves (mean over seeds of
20-episode averages, shaded 0.2 std) and the trajectory of each algorithm's seed-0 policy from one
fixed initial condition, and writes docs/reproduction.json with every run's score on ics_public.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
ALGORITHMS = ("ppo", "hjb-vi", "hjbppo")
LABELS = {"ppo": "PPO", "hjb-vi": "HJB value iteration", "hjbppo": "HJBPPO"}


def run_dir(out: Path, algorithm: str, seed: int) -> Path:
    return out / f"{algorithm}-seed{seed}"


def finished(path: Path, steps: int) -> bool:
    config = path / "config.json"
    return (path / "final.pt").exists() and config.exists() and json.loads(config.read_text())["steps"] <= steps


def train_all(out: Path, steps: int, seeds: int, jobs: int) -> None:
    pending = [(a, s) for s in range(seeds) for a in ALGORITHMS if not finished(run_dir(out, a, s), steps)]
    running: list[tuple[subprocess.Popen, str]] = []
    print(f"{len(pending)} runs to do, {jobs} at a time", flush=True)
    while pending or running:
        while pending and len(running) < jobs:
            algorithm, seed = pending.pop(0)
            path = run_dir(out, algorithm, seed)
            path.mkdir(parents=True, exist_ok=True)
            log = (path / "train.log").open("a")
            command = [sys.executable, "-m", "packcool_trainer.train", "--algo", algorithm, "--seed", str(seed),
                       "--steps", str(steps), "--out", str(path), "--resume", "--no-progress"]
            running.append((subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, cwd=REPO), path.name))
            print(f"started {path.name}", flush=True)
        time.sleep(2)
        for process, name in list(running):
            if process.poll() is not None:
                running.remove((process, name))
                print(f"{name} exited with {process.returncode}", flush=True)
                if process.returncode != 0:
                    raise SystemExit(f"run {name} failed; see {out / name / 'train.log'}")


def episode_rewards(path: Path) -> np.ndarray:
    with (path / "episodes.csv").open() as handle:
        return np.array([float(row["reward"]) for row in csv.DictReader(handle)])


def figures(out: Path, seeds: int) -> None:
    from packcool_controller.evaluate import evaluate_policy, load_initial_conditions
    from packcool_controller.policies import make_policy
    from packcool_sim.config import load_plant
    from packcool_sim.plotting import reward_curves_figure, save_figure, trajectory_figure

    docs = REPO / "docs"
    params = load_plant()
    curves = {}
    for algorithm in ALGORITHMS:
        runs = [episode_rewards(run_dir(out, algorithm, s)) for s in range(seeds)
                if (run_dir(out, algorithm, s) / "final.pt").exists()]      # finished runs only
        if runs:
            length = min(len(r) for r in runs)
            curves[LABELS[algorithm]] = np.stack([r[:length] for r in runs])
    done = ", ".join(f"{label} {len(runs)}" for label, runs in curves.items())
    save_figure(reward_curves_figure(curves, title=f"Training reward, random ICs (seeds: {done})"),
                docs / "reward_curves.png")
    ics = load_initial_conditions(REPO / "tests" / "data" / "ics_public.npz")
    report: dict[str, dict] = {}
    for algorithm in ALGORITHMS:
        scores = {}
        for seed in range(seeds):
            checkpoint = run_dir(out, algorithm, seed) / "final.pt"
            if checkpoint.exists():
                policy = make_policy(algorithm, params, checkpoint)
                scores[seed] = evaluate_policy(policy, ics, params).mean
        report[algorithm] = {"per_seed": scores, "mean": float(np.mean(list(scores.values()))) if scores else None}
        if algorithm == "hjbppo":      # the same checkpoints' critic, acting greedily (the paper's controller)
            greedy = {seed: evaluate_policy(make_policy("hjb-greedy", params, run_dir(out, algorithm, seed) / "final.pt"),
                                            ics, params).mean for seed in scores}
            report["hjbppo-greedy"] = {"per_seed": greedy,
                                       "mean": float(np.mean(list(greedy.values()))) if greedy else None}
        checkpoint = run_dir(out, algorithm, 0) / "final.pt"
        if checkpoint.exists():
            policy = make_policy(algorithm, params, checkpoint)
            trajectory = evaluate_policy(policy, ics[:1], params, keep_trajectories=True)
            t = np.arange(params.episode_steps + 1) * params.dt
            figure = trajectory_figure(t, params.x, trajectory.sigma[0], trajectory.u[0], trajectory.w[0],
                                       title=f"{LABELS[algorithm]} (seed 0), IC 0 of ics_public: "
                                             f"cumulative reward {trajectory.per_ic[0]:.1f}")
            save_figure(figure, docs / f"trajectory_{algorithm}.png")
    (docs / "reproduction.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))


def ship(out: Path, seeds: int) -> None:
    """Ship, per algorithm, the run whose best checkpoint (``best.pt``: the training CLI keeps the one
    that scored highest on the held-out validation ICs) scores best there, as an inference-only copy."""
    from packcool_controller.checkpoint import PRETRAINED_DIR, save_for_inference
    from packcool_controller.evaluate import evaluate_policy, validation_coefficients
    from packcool_controller.policies import make_policy
    from packcool_sim.config import load_plant

    params = load_plant()
    validation = validation_coefficients(params)
    for algorithm in ALGORITHMS:
        scores = {}
        for seed in range(seeds):
            path = run_dir(out, algorithm, seed)
            source = path / "best.pt" if (path / "best.pt").exists() else path / "final.pt"
            if (path / "final.pt").exists():
                scores[seed] = (evaluate_policy(make_policy(algorithm, params, source), validation, params).mean, source)
        if scores:
            best = max(scores, key=lambda seed: scores[seed][0])
            score, source = scores[best]
            destination = save_for_inference(source, PRETRAINED_DIR / f"{algorithm}.pt")
            print(f"shipped {algorithm} seed {best} {source.name} (validation {score:.1f}; all "
                  f"{ {seed: round(value[0], 1) for seed, value in scores.items()} }) -> {destination}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel (one per core)")
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "reproduce")
    parser.add_argument("--figures-only", action="store_true")
    parser.add_argument("--ship", action="store_true", help="copy the best seed (held-out validation ICs) to packcool_controller/pretrained")
    args = parser.parse_args()
    if not args.figures_only:
        train_all(args.out, args.steps, args.seeds, args.jobs)
    figures(args.out, args.seeds)
    if args.ship:
        ship(args.out, args.seeds)


if __name__ == "__main__":
    main()
