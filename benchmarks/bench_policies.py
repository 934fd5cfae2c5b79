"""Decision time of each shipped policy for one plant (the controller node's case; prints figures, not a test).

    python benchmarks/bench_policies.py [--decisions 2000]

Each policy is built as the controller node builds it (make_policy with the plant and its grid) and asked for
one decision per state along a closed loop from a random IC, on the default plant and on a family plant on
another grid (its states resampled onto the networks' grid, its parameters read by a plant-aware network). The
budget at 100 Hz is 10 ms a step, of which the ROS round trip takes under 1 ms (docs/bench_system.txt).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from packcool_controller.policies import make_policy
from packcool_sim.cli import quiet_broken_pipe
from packcool_sim.plant import PlantParameters, Stepper, family_member, initial_state

POLICIES = ("hjbppo", "hjb-greedy", "ppo", "pi")


def decision_times(policy_name: str, plant: PlantParameters, decisions: int) -> np.ndarray:
    """Seconds per decision along one closed loop of ``decisions`` steps (restarted at the episode's end)."""
    policy = make_policy(policy_name, plant, grid=plant.x)
    stepper = Stepper(plant)
    rng = np.random.default_rng(0)
    u, w = initial_state(rng.uniform(-2, 2, (1, plant.fourier_modes)), plant)
    policy.reset(1)
    times = np.empty(decisions)
    for step in range(decisions):
        start = time.perf_counter()
        sigma = policy(u, w)
        times[step] = time.perf_counter() - start
        u, w, _ = stepper.step(u, w, np.clip(sigma, 0.0, 1.0))
        if (step + 1) % plant.episode_steps == 0:
            u, w = initial_state(rng.uniform(-2, 2, (1, plant.fourier_modes)), plant)
            policy.reset(1)
    return times


@quiet_broken_pipe
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--decisions", type=int, default=2000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    plants = {"default plant": PlantParameters(), "family plant (nx 47)": family_member(np.random.default_rng(3))
              .replace(nx=47, dt=0.01, episode_steps=1000)}
    print("| policy | plant | p50 | p99 | of the 10 ms step at 100 Hz (p99) |\n|---|---|---|---|---|")
    for name in POLICIES:
        for label, plant in plants.items():
            times = decision_times(name, plant, args.decisions)
            p50, p99 = np.percentile(times, [50, 99]) * 1e6
            print(f"| {name} | {label} | {p50:.0f} us | {p99:.0f} us | {p99 / 100:.1f} % |", flush=True)


if __name__ == "__main__":
    sys.exit(main())
