"""An HJB critic from optimal-control data: value and costate targets, Sobolev fit (Nakamura-Zimmerer et al. 2021).

An experiment with a negative result (its greedy law does not beat PI; docs/optimal-control.md and
docs/findings.md), kept outside the product packages: nothing in packcool imports it.

    .venv/bin/python experiments/costate.py generate --out runs/costate --trajectories 200
    .venv/bin/python experiments/costate.py fit --out runs/costate --checkpoint runs/costate/critic.pt

generate: from sampled states (random ICs, then a random stretch of PI or of random bang-bang
coolant pulses, so w is not only U), solve the discounted (gamma per step, as the critic's)
open-loop problem over ``horizon`` steps with packcool_controller.optimal (best of a constant and a
PI start). Along the solution, every ``stride``-th of the first ``keep`` states gets its target
value V = reward_scale * (minus the discounted cost from that state on) and, from the adjoint pass,
its gradient dV/d(u, w): the costate, which is what the greedy law sigma = 1 where
grad_W V . B W < 0 needs and what a plain value regression leaves unconstrained. One .npz per
trajectory is written as it is solved: generate resumes where it stopped.

fit: the Critic of packcool_controller.networks (same architecture and normalisation as the
trainer's, so the checkpoint format is unchanged) trained on the normalised value error plus the
normalised gradient error (a Sobolev loss), optionally plus the HJB residual of
packcool_trainer.hjb on the same states (data plus physics). Writes an hjb-vi checkpoint without
an actor: ``evaluate --policy hjb-greedy --checkpoint FILE`` scores its greedy law.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from packcool_controller.checkpoint import load_checkpoint, save_checkpoint
from packcool_controller.classical import PIPolicy
from packcool_controller.greedy import greedy_sigma
from packcool_controller.networks import Critic, default_normalisation
from packcool_controller.optimal import optimise_schedule, schedule_cost
from packcool_sim.config import load_plant
from packcool_sim.plant import PlantParameters, Stepper, coolant_gradient, initial_state, rollout, sample_coefficients
from packcool_trainer.config import TrainConfig

GAMMA = TrainConfig.gamma                # the trainer's discount per step
REWARD_SCALE = TrainConfig.reward_scale  # the trainer's critic units


def sample_start(rng: np.random.Generator, params: PlantParameters, stepper: Stepper,
                 behaviour: Critic | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A random IC advanced by up to 600 steps of PI or of random sigma in {0, 1} held 5-100 steps, or
    (half of the time, when a behaviour critic is given) of that critic's greedy law: the states the
    greedy law visits, where a critic fitted on optimal trajectories alone is wrong (DAgger-like)."""
    u, w = initial_state(sample_coefficients(rng, params)[None], params)
    steps = int(rng.integers(0, 600))
    if behaviour is not None and rng.random() < 0.5:
        for _ in range(steps):
            observation = torch.from_numpy(np.concatenate([u, w], axis=1))
            u, w, _ = stepper.step(u, w, greedy_sigma(behaviour, observation, params).detach().numpy())
    elif rng.random() < 0.5:
        controller = PIPolicy(params.dt)
        controller.reset(1)
        for _ in range(steps):
            u, w, _ = stepper.step(u, w, controller(u, w))
    else:
        remaining = steps
        while remaining > 0:
            hold = min(remaining, int(rng.integers(5, 100)))
            sigma = np.array([float(rng.random() < 0.3)])
            for _ in range(hold):
                u, w, _ = stepper.step(u, w, sigma)
            remaining -= hold
    return u[0], w[0]


def pi_schedule(u: np.ndarray, w: np.ndarray, steps: int, params: PlantParameters, stepper: Stepper) -> np.ndarray:
    """PI's sigma(t) from (u, w) with a zero integral: a start for the optimiser."""
    controller = PIPolicy(params.dt)
    controller.reset(1)
    u, w = u[None], w[None]
    sigma = np.empty(steps)
    for step in range(steps):
        sigma[step] = controller(u, w)[0]
        u, w, _ = stepper.step(u, w, sigma[step:step + 1])
    return sigma


def solve_trajectory(u0: np.ndarray, w0: np.ndarray, params: PlantParameters, horizon: int, keep: int, stride: int,
                     iterations: int, stepper: Stepper) -> dict[str, np.ndarray]:
    """Discounted open-loop optimum from (u0, w0); states, values and value gradients along it."""
    best_sigma, best_cost = None, np.inf
    for start in (np.full(horizon, 0.18), pi_schedule(u0, w0, horizon, params, stepper)):
        sigma, _ = optimise_schedule(u0, w0, start, params, 10, iterations, discount=GAMMA)
        cost = schedule_cost(u0, w0, sigma, params, GAMMA)
        if cost < best_cost:
            best_sigma, best_cost = sigma, cost
    result = rollout(u0[None], w0[None], best_sigma[None], params, GAMMA, costate_path=True)
    step_cost = params.dx * np.sum(result.u[0, 1:] ** 2, axis=1)
    cost_to_go = np.zeros(horizon + 1)
    for t in range(horizon - 1, -1, -1):
        cost_to_go[t] = step_cost[t] + GAMMA * cost_to_go[t + 1]
    index = np.arange(0, keep, stride)
    discount = GAMMA ** index.astype(np.float64)
    return {"observation": np.concatenate([result.u[0, index], result.w[0, index]], axis=1),
            "value": -REWARD_SCALE * cost_to_go[index],
            "gradient": -REWARD_SCALE * result.costates[0, index] / discount[:, None],
            "reward": -REWARD_SCALE * step_cost[index],
            "sigma": best_sigma[index]}


def generate(out: Path, trajectories: int, seed: int, params: PlantParameters, horizon: int = 600, keep: int = 200,
             stride: int = 4, iterations: int = 80, behaviour: Path | None = None) -> None:
    """Solve ``trajectories`` problems, one file each under out/data (existing files are kept: resumable)."""
    from tqdm import tqdm

    data = out / "data"
    data.mkdir(parents=True, exist_ok=True)
    stepper = Stepper(params)
    critic = load_checkpoint(behaviour).critic if behaviour is not None else None
    for index in tqdm(range(trajectories), desc="costate", unit="trajectory", file=sys.stderr):
        path = data / f"trajectory-{seed}-{index:05d}.npz"
        if path.is_file():
            continue
        rng = np.random.default_rng([seed, index])
        u0, w0 = sample_start(rng, params, stepper, critic)
        sample = solve_trajectory(u0, w0, params, horizon, keep, stride, iterations, stepper)
        temporary = path.with_suffix(".tmp.npz")
        np.savez(temporary, **sample)
        temporary.replace(path)


def load_data(out: Path) -> dict[str, torch.Tensor]:
    """Every trajectory file under out/data, stacked."""
    files = sorted((out / "data").glob("trajectory-*.npz"))
    if not files:
        raise ValueError(f"{out / 'data'}: no trajectory files; run generate first")
    parts: dict[str, list[np.ndarray]] = {}
    for file in files:
        with np.load(file) as sample:
            for key in ("observation", "value", "gradient", "reward"):
                parts.setdefault(key, []).append(sample[key])
    return {key: torch.from_numpy(np.concatenate(value)) for key, value in parts.items()}


def fit(out: Path, checkpoint: Path, params: PlantParameters, epochs: int = 300, gradient_weight: float = 1.0,
        seed: int = 0, batch_size: int = 256, switch_weight: float = 1.0,
        initial: Path | None = None) -> dict[str, float]:
    """Sobolev fit (value + gradient + switching function) of a fresh Critic.

    The switching term fits grad_W V . B W, the one projection of the gradient the greedy law reads:
    a gradient accurate to 7% in the mean can still get its sign wrong a quarter of the time.
    """
    torch.manual_seed(seed)
    torch.set_num_threads(1)        # small batches: threads only contend
    data = load_data(out)
    count = len(data["value"])
    generator = torch.Generator().manual_seed(seed)
    order = torch.randperm(count, generator=generator)
    validation, training = order[: count // 10], order[count // 10:]
    centre, scale = default_normalisation(params)
    critic = Critic(2 * params.nx, [64, 64], centre, scale) if initial is None else load_checkpoint(initial).critic
    critic.train()
    nx = params.nx
    data["switch"] = (data["gradient"][:, nx:] * coolant_gradient(data["observation"][:, nx:], params)).sum(dim=-1)
    value_scale = data["value"][training].var()
    gradient_scale = data["gradient"][training].square().mean()
    switch_scale = data["switch"][training].square().mean()
    optimizer = torch.optim.Adam(critic.parameters(), lr=1e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, epochs)

    def losses(rows: torch.Tensor, graph: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        observation = data["observation"][rows].clone().requires_grad_(True)
        value = critic(observation)
        (gradient,) = torch.autograd.grad(value.sum(), observation, create_graph=graph)
        value_loss = (value - data["value"][rows]).square().mean() / value_scale
        gradient_loss = (gradient - data["gradient"][rows]).square().mean() / gradient_scale
        switch = (gradient[:, nx:] * coolant_gradient(observation[:, nx:].detach(), params)).sum(dim=-1)
        switch_loss = (switch - data["switch"][rows]).square().mean() / switch_scale
        return value_loss, gradient_loss, switch_loss

    start = time.time()
    for epoch in range(epochs):
        permutation = training[torch.randperm(len(training), generator=generator)]
        for batch in permutation.split(batch_size):
            value_loss, gradient_loss, switch_loss = losses(batch, True)
            loss = value_loss + gradient_weight * gradient_loss + switch_weight * switch_loss
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        schedule.step()
        if epoch % 25 == 0 or epoch == epochs - 1:
            value_loss, gradient_loss, switch_loss = losses(validation, False)
            print(f"epoch {epoch:4d}: validation value {value_loss.item():.4f} gradient {gradient_loss.item():.4f} "
                  f"switch {switch_loss.item():.4f} "
                  f"({time.time() - start:.0f} s)", file=sys.stderr, flush=True)
    value_loss, gradient_loss, switch_loss = losses(validation, False)
    report = {"states": count, "initial": str(initial) if initial else None,
              "validation_value_nmse": value_loss.item(),
              "validation_gradient_nmse": gradient_loss.item(), "validation_switch_nmse": switch_loss.item(),
              "epochs": epochs, "gradient_weight": gradient_weight, "switch_weight": switch_weight,
              "seconds": time.time() - start}
    save_checkpoint(checkpoint, algorithm="hjb-vi", plant=params, critic=critic, actor=None, steps=0, seed=seed,
                    action_std=0.0, reward_scale=REWARD_SCALE, extra={"costate_fit": report})
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="experiments/costate.py", description=__doc__.splitlines()[0])
    parser.add_argument("command", choices=("generate", "fit"))
    parser.add_argument("--out", type=Path, default=Path("runs") / "costate", help="data folder (out/data)")
    parser.add_argument("--config", help="plant file or config folder (default config/plant.yaml)")
    parser.add_argument("--trajectories", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=int, default=600, help="generate: steps of each discounted problem")
    parser.add_argument("--iterations", type=int, default=80, help="generate: L-BFGS-B iterations per start")
    parser.add_argument("--behaviour", type=Path, help="generate: also start from states this critic's greedy law visits")
    parser.add_argument("--checkpoint", type=Path, help="fit: checkpoint to write (default out/critic.pt)")
    parser.add_argument("--epochs", type=int, default=300)
    parser.add_argument("--gradient-weight", type=float, default=1.0)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--switch-weight", type=float, default=1.0, help="weight of the switching-function error")
    parser.add_argument("--initial", type=Path, help="fit: start from this checkpoint's critic (fine-tune)")
    args = parser.parse_args(argv)
    try:
        params = load_plant(args.config)
        if args.command == "generate":
            generate(args.out, args.trajectories, args.seed, params, args.horizon, iterations=args.iterations,
                     behaviour=args.behaviour)
        else:
            report = fit(args.out, args.checkpoint or args.out / "critic.pt", params, args.epochs,
                         args.gradient_weight, args.seed, args.batch_size, args.switch_weight,
                         args.initial)
            print(json.dumps(report))
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
