"""Reproduce the paper's experiment: PPO, HJB value iteration and HJBPPO, 5 seeds x 1M steps each.

    python scripts/reproduce.py [--steps 1000000] [--seeds 5] [--jobs 2] [--out runs/reproduce] [--figures-only]
                                [--docs DIR]
    python scripts/reproduce.py --recipe shipped --ship      # train and ship the pretrained checkpoints
    python scripts/reproduce.py --recipe family [--ship]     # the plant-aware hjbppo and hjb-greedy

``--recipe paper`` (default) is the paper's protocol with our defaults. ``--recipe shipped`` trains
what ``packcool_controller/pretrained`` holds into runs/pretrained: PPO and HJB-VI with the trainer
(``SHIPPED``), the plant-aware HJBPPO actor and HJB-greedy critic with packcool_trainer.distill
(``FAMILY`` and ``CRITIC_PHASES``; ``--recipe family`` runs that part alone, 45-63 minutes on 2
cores, ``--jobs`` processes), and draws PPO's
validation curves and the shipped HJBPPO's trajectory (docs/*_shipped.png).

Runs are independent processes (``--jobs`` at a time, one per core), each resumable: rerunning the
command after a kill continues every unfinished run from its last checkpoint and skips finished
ones. At the end it draws the paper's figures into docs/ (OUT/figures for a shorter protocol, or
--docs DIR): the reward curves (mean over seeds of
20-episode averages, shaded 0.2 std), the validation curves of the deterministic policies beside
the classical controllers, and the trajectory of each algorithm's selected policy from one fixed
initial condition; it writes docs/reproduction.json with every run's score on ics_public.

Selection (what ``--ship`` copies and the trajectories show): per algorithm, the run whose
``final.pt`` (trained the full run, at least 1M steps) scores best on the held-out validation ICs.
``best.pt`` (the best checkpoint on those ICs during training, possibly early) is reported beside
it but never shipped. ics_public chooses nothing; it only scores.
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

from packcool_controller.names import ALGORITHMS
from packcool_sim.cli import quiet_broken_pipe

REPO = Path(__file__).resolve().parent.parent
LABELS = {"ppo": "PPO", "hjb-vi": "HJB value iteration", "hjbppo": "HJBPPO"}


def run_dir(out: Path, algorithm: str, seed: int) -> Path:
    return out / f"{algorithm}-seed{seed}"


def finished(path: Path, steps: int) -> bool:
    """final.pt exists and was trained at least ``steps`` (a 1M run is not done when 3M are asked)."""
    if not (path / "final.pt").exists():
        return False
    from packcool_controller.checkpoint import CheckpointError, load_checkpoint

    try:
        return load_checkpoint(path / "final.pt").steps >= steps
    except CheckpointError:
        return False


# What ships in packcool_controller/pretrained from the trainer: algorithm -> (seeds, steps, extra training
# flags). PPO trains 3M steps (seed 3: -1272 on the validation ICs at 1M, -996 at 3M). The seed that ships is
# chosen on the validation ICs only. hjbppo ships from FAMILY (below); the single-plant HJBPPO recipe it
# replaced (PPO on the fixed greedy_dagger critic with a regression on its greedy actions) is in
# docs/findings.md.
SHIPPED: dict[str, tuple[tuple[int, ...], int, list[str]]] = {
    "ppo": ((3,), 3_000_000, []),
    "hjb-vi": ((0, 1, 2, 3, 4), 1_000_000, []),
}


# What ships as hjbppo and hjb-greedy: one distill run under OUT/family. The plant-aware actor is taught a 60-step
# model search with a 1 s PI tail on 12 family plants a round (16 episodes under the actor and 4 under the greedy
# law of the critic fitted beside it, per plant; gap-weighted logistic loss); the final round's actor ships, as
# the trainer's final networks do (docs/findings.md, "Plant-aware HJBPPO ships"). The critic is then taught by
# that actor in critic rounds, in the four phases this recipe grew in (each resumes the run): 8 rounds as
# session 18 ran them, 6 with 6 of each round's plants again at the stepper limit, 8 more without the greedy
# law's flips, and 8 with 6 one-at-a-time variants of the base plant besides (session 22: they took hjb-greedy
# past PI on D x0.5), 6 more at the family's edges (x0.5 or x1.5 of one parameter; session 30: U x1.5 within
# 8 % of its optimum) and 6 family members at its corners (two or three parameters at an end at once; session 31);
# the final critic round ships as hjb-greedy (docs/findings.md, "The plant-aware critic's greedy law", "More
# critic rounds", "Axis plants", "Edge plants", "Corner plants").
FAMILY = ["--rounds", "12", "--plants", "12", "--episodes", "16", "--greedy-episodes", "4", "--stride", "16",
          "--teacher", "search", "--search-tail", "100", "--loss", "gap-logistic"]
CRITIC_PHASES = [["--critic-rounds", "8"],
                 ["--critic-rounds", "14", "--critic-limit-plants", "6"],
                 ["--critic-rounds", "22", "--critic-limit-plants", "6", "--critic-flip-probability", "0"],
                 ["--critic-rounds", "30", "--critic-limit-plants", "6", "--critic-flip-probability", "0",
                  "--critic-axis-plants", "6", "--critic-edge-plants", "6", "--critic-corner-plants", "6"]]
FAMILY_SHIPS = {"hjbppo": f"round-{int(FAMILY[FAMILY.index('--rounds') + 1]) - 1:02d}.pt",
                "hjb-greedy": f"critic-round-{int(CRITIC_PHASES[-1][1]) - 1:02d}.pt"}


def train_family(out: Path, jobs: int) -> None:
    """The plant-aware actor, then its critic's phases (each resumes where it stopped; a finished one returns),
    a round's parts on ``jobs`` processes (the same rounds for any number)."""
    start = time.time()
    for phase in [[]] + CRITIC_PHASES:
        command = [sys.executable, "-m", "packcool_trainer.distill", "--out", str(out / "family"), *FAMILY, *phase,
                   "--jobs", str(jobs)]
        print(f"training the plant-aware hjbppo and hjb-greedy: {' '.join(command[1:])}", flush=True)
        if subprocess.run(command, cwd=REPO).returncode != 0:
            raise SystemExit("the plant-aware run failed")
    print(f"done in {time.time() - start:.0f} s", flush=True)


def ship_family(out: Path, jobs: int) -> None:
    """The family run's final actor as hjbppo, with the trigger on its mean chosen on the validation plants
    (distill.ship_with_trigger), and its final critic round as hjb-greedy."""
    from packcool_controller.checkpoint import PRETRAINED_DIR, save_for_inference
    from packcool_trainer.distill import ship_with_trigger

    for policy, name in FAMILY_SHIPS.items():
        source, destination = out / "family" / name, PRETRAINED_DIR / f"{policy}.pt"
        if policy == "hjbppo":
            start = time.time()
            trigger, scores = ship_with_trigger(source, destination, jobs)
            print(f"hjbppo's trigger {trigger} of validation scores {scores} ({time.time() - start:.0f} s)", flush=True)
        else:
            save_for_inference(source, destination)
        print(f"shipped {policy}: {source} -> {destination}", flush=True)


def paper_runs(steps: int, seeds: int) -> list[tuple[str, int, int, list[str]]]:
    return [(a, s, steps, []) for s in range(seeds) for a in ALGORITHMS]


def shipped_runs() -> list[tuple[str, int, int, list[str]]]:
    return [(a, s, steps, flags) for a, (seeds, steps, flags) in SHIPPED.items() for s in seeds]


def train_all(out: Path, runs: list[tuple[str, int, int, list[str]]], jobs: int) -> None:
    """Train (algorithm, seed, steps, flags) runs, ``jobs`` at a time, each resumable."""
    pending = [run for run in runs if not finished(run_dir(out, run[0], run[1]), run[2])]
    running: list[tuple[subprocess.Popen, str]] = []
    print(f"{len(pending)} runs to do, {jobs} at a time", flush=True)
    while pending or running:
        while pending and len(running) < jobs:
            algorithm, seed, steps, flags = pending.pop(0)
            path = run_dir(out, algorithm, seed)
            path.mkdir(parents=True, exist_ok=True)
            log = (path / "train.log").open("a")
            command = [sys.executable, "-m", "packcool_trainer.train", "--algo", algorithm, "--seed", str(seed),
                       "--steps", str(steps), "--out", str(path), "--resume", "--no-progress", *flags,
                       *(["--no-critic-process"] if jobs > 1 else [])]   # a core per run: no second process each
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


def validation_curve(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with (path / "validation.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    return np.array([int(r["timesteps"]) for r in rows]), np.array([float(r["validation_reward"]) for r in rows])


def select(out: Path, seeds: range | tuple[int, ...], algorithm: str) -> tuple[int, Path, dict[int, float]] | None:
    """(seed, checkpoint, validation score per seed) of the run that ships for this algorithm."""
    scores, sources = {}, {}
    for seed in seeds:
        path = run_dir(out, algorithm, seed)
        if (path / "final.pt").exists() and (path / "validation.csv").exists():
            timesteps, values = validation_curve(path)
            scores[seed], sources[seed] = float(values[np.argmax(timesteps)]), path / "final.pt"
    if not scores:
        return None
    best = max(scores, key=scores.get)
    return best, sources[best], scores


def figures(out: Path, seeds: int, docs: Path) -> None:
    """The paper's figures and reproduction.json from the runs in ``out``, into ``docs``."""
    from packcool_controller.evaluate import evaluate_policy
    from packcool_controller.initial_conditions import load_initial_conditions
    from packcool_controller.policies import make_policy
    from packcool_sim.config import load_plant
    from packcool_sim.plotting import reward_curves_figure, save_figure, validation_curves_figure

    docs.mkdir(parents=True, exist_ok=True)
    params = load_plant()
    finished_runs = {a: [s for s in range(seeds) if (run_dir(out, a, s) / "final.pt").exists()] for a in ALGORITHMS}
    curves = {}
    for algorithm in ALGORITHMS:
        runs = [episode_rewards(run_dir(out, algorithm, s)) for s in finished_runs[algorithm]]
        if runs:
            length = min(len(r) for r in runs)
            curves[LABELS[algorithm]] = np.stack([r[:length] for r in runs])
    done = ", ".join(f"{label} {len(runs)}" for label, runs in curves.items())
    save_figure(reward_curves_figure(curves, title=f"Training reward, random ICs (seeds: {done})"),
                docs / "reward_curves.png")

    references = validation_references(params)
    validation_curves = {}
    for algorithm in ALGORITHMS:
        series = [validation_curve(run_dir(out, algorithm, s)) for s in finished_runs[algorithm]]
        if series:
            length = min(len(t) for t, _ in series)
            validation_curves[LABELS[algorithm]] = (series[0][0][:length], np.stack([v[:length] for _, v in series]))
    save_figure(validation_curves_figure(validation_curves, references,
                                         title="Deterministic policy on 20 held-out random ICs during training"),
                docs / "validation_curves.png")

    ics = load_initial_conditions(REPO / "tests" / "data" / "ics_public.npz")

    def score(name: str, checkpoint: Path) -> float:
        return evaluate_policy(make_policy(name, params, checkpoint), ics, params).mean

    report: dict[str, dict] = {"validation_references": references}
    for algorithm in ALGORITHMS:
        final = {s: score(algorithm, run_dir(out, algorithm, s) / "final.pt") for s in finished_runs[algorithm]}
        best = {s: score(algorithm, run_dir(out, algorithm, s) / "best.pt") for s in finished_runs[algorithm]}
        report[algorithm] = {"final_per_seed": final, "best_per_seed": best,
                             "final_mean": float(np.mean(list(final.values()))) if final else None,
                             "best_mean": float(np.mean(list(best.values()))) if best else None}
        if algorithm == "hjbppo":      # the same checkpoints' critic, acting greedily (the paper's controller)
            greedy = {s: score("hjb-greedy", run_dir(out, algorithm, s) / "final.pt") for s in finished_runs[algorithm]}
            report["hjbppo-greedy"] = {"final_per_seed": greedy,
                                       "final_mean": float(np.mean(list(greedy.values()))) if greedy else None}
        chosen = select(out, range(seeds), algorithm)
        if chosen is not None:
            seed, checkpoint, validation_scores = chosen
            report[algorithm]["selected"] = {"seed": seed, "checkpoint": str(checkpoint.relative_to(out)),
                                             "validation_per_seed": validation_scores, "ics_public": final[seed]}
            trajectory_plot(algorithm, checkpoint, f"{LABELS[algorithm]} (selected: seed {seed}, final.pt)",
                            docs / f"trajectory_{algorithm}.png")
    (docs / "reproduction.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))


def validation_references(params) -> dict[str, float]:
    """PI, bang-bang and the best constant on the validation ICs (the lines beside the curves)."""
    from packcool_controller.evaluate import evaluate_policy
    from packcool_controller.initial_conditions import validation_coefficients
    from packcool_controller.policies import make_policy

    validation = validation_coefficients(params)

    def score(name: str) -> float:
        return evaluate_policy(make_policy(name, params), validation, params).mean

    return {"PI": score("pi"), "bang-bang": score("bang-bang"), "best constant": score("constant")}


def trajectory_plot(algorithm: str, checkpoint: Path, label: str, path: Path) -> None:
    """The policy's closed loop from IC 0 of ics_public, drawn to ``path``."""
    from packcool_controller.evaluate import evaluate_policy
    from packcool_controller.initial_conditions import load_initial_conditions
    from packcool_controller.policies import make_policy
    from packcool_sim.config import load_plant
    from packcool_sim.plotting import save_figure, trajectory_figure

    params = load_plant()
    ics = load_initial_conditions(REPO / "tests" / "data" / "ics_public.npz")
    trajectory = evaluate_policy(make_policy(algorithm, params, checkpoint), ics[:1], params, keep_trajectories=True)
    t = np.arange(params.episode_steps + 1) * params.dt
    save_figure(trajectory_figure(t, params.x, trajectory.sigma[0], trajectory.u[0], trajectory.w[0],
                                  title=f"{label}, IC 0 of ics_public: cumulative reward {trajectory.per_ic[0]:.1f}"), path)


def shipped_figures(out: Path, docs: Path) -> None:
    """Validation curves of the shipped trainer recipe's PPO runs (band: min-max over seeds) and the shipped
    plant-aware HJBPPO's trajectory (packcool_controller/pretrained, with its trigger), into ``docs``."""
    from packcool_sim.config import load_plant
    from packcool_sim.plotting import save_figure, validation_curves_figure

    curves = {}
    for algorithm in ("ppo",):
        seeds, steps, _ = SHIPPED[algorithm]
        series = [validation_curve(run_dir(out, algorithm, s)) for s in seeds if finished(run_dir(out, algorithm, s), steps)]
        if series:
            length = min(len(t) for t, _ in series)
            curves[f"{LABELS[algorithm]}, shipped recipe"] = (series[0][0][:length], np.stack([v[:length] for _, v in series]))
    save_figure(validation_curves_figure(curves, validation_references(load_plant()),
                                         title="Shipped recipes: deterministic policy on the 20 validation ICs"),
                docs / "validation_curves_shipped.png")
    from packcool_controller.checkpoint import pretrained_path

    trajectory_plot("hjbppo", pretrained_path("hjbppo"), "HJBPPO shipped (plant-aware, its trigger)",
                    docs / "trajectory_hjbppo_shipped.png")


def ship(out: Path, seeds: dict[str, range | tuple[int, ...]]) -> None:
    """Copy each algorithm's selected checkpoint (see ``select``) to packcool_controller/pretrained,
    without its training state."""
    from packcool_controller.checkpoint import PRETRAINED_DIR, save_for_inference

    for algorithm in seeds:
        chosen = select(out, seeds[algorithm], algorithm)
        if chosen is not None:
            seed, source, scores = chosen
            destination = save_for_inference(source, PRETRAINED_DIR / f"{algorithm}.pt")
            print(f"shipped {algorithm} seed {seed} {source.name} (validation {scores[seed]:.1f}; all "
                  f"{ {s: round(v, 1) for s, v in scores.items()} }) -> {destination}", flush=True)


def figures_folder(docs: Path | None, out: Path, shipped: bool, steps: int, seeds: int) -> Path:
    """Where the figures and reproduction.json go: ``docs`` if given, else docs/ (what the README shows) for the
    full protocol only (1M steps and 5 seeds, or the shipped recipe), else OUT/figures."""
    if docs is not None:
        return docs
    return REPO / "docs" if shipped or (steps >= 1_000_000 and seeds >= 5) else out / "figures"


@quiet_broken_pipe
def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        epilog="Figures and reproduction.json go to docs/ (what the README shows) only for the full protocol "
               "(--steps 1000000 --seeds 5, or --recipe shipped); a shorter run writes them to OUT/figures, "
               "so that a smoke test never replaces the published results. --docs DIR chooses the folder.")
    parser.add_argument("--steps", type=int, default=1_000_000, help="timesteps per run (paper: 1,000,000)")
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0 .. N-1 of each algorithm (paper: 5)")
    parser.add_argument("--jobs", type=int, default=2,
                        help="runs in parallel, one per core; with more than one, each run trains with "
                             "--no-critic-process (no second process per run), so that the runs do not compete "
                             "for the cores")
    parser.add_argument("--out", type=Path, help="runs folder (default runs/reproduce, or runs/pretrained for --recipe shipped)")
    parser.add_argument("--recipe", choices=("paper", "shipped", "family"), default="paper",
                        help="paper: the paper's protocol with our defaults; shipped: the recipes of what "
                             "packcool_controller/pretrained holds (SHIPPED and FAMILY in this script); family: "
                             "the plant-aware hjbppo alone")
    parser.add_argument("--figures-only", action="store_true",
                        help="train nothing: draw the figures and scores from the finished runs in OUT")
    parser.add_argument("--docs", type=Path, help="folder for the figures and reproduction.json (see below)")
    parser.add_argument("--ship", action="store_true",
                        help="copy the best seed (held-out validation ICs) to packcool_controller/pretrained")
    args = parser.parse_args()
    shipped = args.recipe == "shipped"
    out = args.out or REPO / "runs" / ("pretrained" if args.recipe != "paper" else "reproduce")
    if args.recipe == "family":
        if not args.figures_only:
            train_family(out, args.jobs)
        if args.ship:
            ship_family(out, args.jobs)
        return
    docs = figures_folder(args.docs, out, shipped, args.steps, args.seeds)
    if not args.figures_only:
        train_all(out, shipped_runs() if shipped else paper_runs(args.steps, args.seeds), args.jobs)
        if shipped:
            train_family(out, args.jobs)
    if shipped:
        shipped_figures(out, docs)
    else:
        figures(out, args.seeds, docs)
    print(f"figures and scores: {docs}", flush=True)
    if args.ship:
        ship(out, {a: SHIPPED[a][0] for a in SHIPPED} if shipped else {a: range(args.seeds) for a in ALGORITHMS})
        if shipped:
            ship_family(out, args.jobs)


if __name__ == "__main__":
    sys.exit(main())
