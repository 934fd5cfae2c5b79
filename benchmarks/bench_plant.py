"""Plant benchmark (prints figures; not a test): packcool's stepper against the paper's dense solve.

    python benchmarks/bench_plant.py [--quick]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dense_baseline import DenseStepper  # noqa: E402

from packcool_sim.cli import quiet_broken_pipe
from packcool_sim.env import PackCoolingEnv  # noqa: E402
from packcool_sim.plant import PlantParameters, Stepper, initial_state  # noqa: E402
from packcool_sim.vector_env import PackCoolingVectorEnv  # noqa: E402


def timed(function, repeats: int) -> float:
    function()
    start = time.perf_counter()
    for _ in range(repeats):
        function()
    return (time.perf_counter() - start) / repeats


@quiet_broken_pipe
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = parser.parse_args()
    scale = 0.2 if args.quick else 1.0
    params = PlantParameters()
    rng = np.random.default_rng(0)
    coefficients = rng.uniform(-2, 2, (1024, 10))

    # single plant: stepper call and full gymnasium env step
    stepper = Stepper(params)
    state = list(initial_state(coefficients[0], params))
    sigma_single = np.array([0.3])

    def single_step():
        state[0], state[1], _ = stepper.step(state[0], state[1], sigma_single)
    single = timed(single_step, int(20000 * scale))
    env = PackCoolingEnv(params)
    env.reset(seed=0)
    action = np.array([-0.4], dtype=np.float32)
    counter = [0]

    def env_step():
        counter[0] += 1
        if counter[0] % 1000 == 0:
            env.reset()
        env.step(action)
    env_time = timed(env_step, int(20000 * scale))

    # batched env-steps/s, Newton iterations per step (over whole episodes from random ICs)
    batched = {}
    for batch in (1, 64, 1024):
        vector = PackCoolingVectorEnv(batch, params)
        vector.reset(seed=1)
        sigma = rng.uniform(0, 1, batch)
        iterations = []
        steps = max(50, int(min(1000, 200000 // batch) * scale))
        vector.step_sigma(sigma)
        start = time.perf_counter()
        for _ in range(steps):
            _, _, _, _, info = vector.step_sigma(sigma)
            iterations.append(info["newton_iterations"].mean())
        elapsed = time.perf_counter() - start
        batched[batch] = (steps * batch / elapsed, float(np.mean(iterations)))

    # dense baseline: the paper's method (dense (2 nx)^2 solve, 10 Newton iterations)
    reference = params.replace(inlet="reference")
    dense = DenseStepper(reference)
    dense_state = list(initial_state(coefficients[0], reference))

    def dense_step():
        dense_state[0], dense_state[1] = dense.step(dense_state[0], dense_state[1], 0.3)
    dense_time = timed(dense_step, int(300 * scale))
    u0, w0 = initial_state(coefficients[1], reference)
    ours_u, ours_w, _ = Stepper(reference).step(u0, w0, np.array([0.3]))
    dense_u, dense_w = dense.step(u0, w0, 0.3)
    agreement = max(np.abs(ours_u - dense_u).max(), np.abs(ours_w - dense_w).max())

    print(f"machine: {sys.platform}, numpy {np.__version__}")
    print(f"dense baseline agrees with the packcool stepper (reference inlet) to {agreement:.1e}")
    print()
    print("| measure | packcool | dense baseline (paper's method) | speed-up |")
    print("|---|---|---|---|")
    print(f"| single-plant step (stepper call) | {single * 1e6:.1f} us | {dense_time * 1e6:.0f} us "
          f"| {dense_time / single:.0f}x |")
    print(f"| single-plant gymnasium env.step | {env_time * 1e6:.1f} us | - | {dense_time / env_time:.0f}x |")
    for batch, (rate, iterations) in batched.items():
        print(f"| batched env-steps/s, B = {batch} | {rate:,.0f} /s | {1 / dense_time:,.0f} /s | "
              f"{rate * dense_time:.0f}x |")
    print(f"| Newton iterations per step | {np.mean([v[1] for v in batched.values()]):.2f} (to 1e-12) | 10 (fixed) | |")


if __name__ == "__main__":
    sys.exit(main())
