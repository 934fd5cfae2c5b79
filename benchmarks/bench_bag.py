"""Bag tools benchmark (prints figures; not a test): `packcool-bag summary` of a 100k-step bag.

    python benchmarks/bench_bag.py [--steps 100000]

Writes a bag as the recorder does (PackState per step, a chunk closed every 250 messages) from a
PI-controlled plant, then times the summary (read, deserialise, episodes, recomputed rewards).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer

from packcool_bag.cli import bag_summary
from packcool_bag.typestore import packcool_typestore
from packcool_controller.classical import PIPolicy
from packcool_sim.cli import quiet_broken_pipe
from packcool_sim.plant import PlantParameters, Stepper, initial_state, sample_coefficients

NAMES, VALUES = PlantParameters().report()


def write_bag(path: Path, steps: int) -> int:
    store = packcool_typestore()
    PackState = store.types["packcool_msgs/msg/PackState"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    params = PlantParameters()
    stepper, policy = Stepper(params), PIPolicy(params.dt)
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    connection = writer.add_connection("/pack/state", "packcool_msgs/msg/PackState", typestore=store)
    written, episode = 0, 0
    while written < steps:
        u, w = initial_state(sample_coefficients(np.random.default_rng(episode), params), params)
        policy.reset(1)
        sigma, reward = 0.0, 0.0
        for step in range(params.episode_steps + 1):
            message = PackState(header=Header(stamp=Time(sec=0, nanosec=0), frame_id="pde"), episode=episode, step=step,
                                t=step * params.dt, dt=params.dt, x0=0.0, dx=params.dx, u=u, w=w, sigma=sigma,
                                reward=reward, terminated=False, truncated=step == params.episode_steps,
                                fail_safe=False, authenticator="", plant="pde", parameter_names=list(NAMES),
                                parameter_values=np.array(VALUES), plant_parameters=np.zeros(0))
            writer.write(connection, written * 10_000_000, store.serialize_cdr(message, "packcool_msgs/msg/PackState"))
            written += 1
            if written % 250 == 0:
                writer.storage.close_chunk()
            sigma = float(policy(u[None], w[None])[0])
            result = stepper.advance(u, w, np.array([sigma]))
            u, w, reward = result.u[0], result.w[0], float(result.reward[0])
        episode += 1
    writer.close()
    return written


@quiet_broken_pipe
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100_000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        bag = Path(folder) / "bag"
        start = time.perf_counter()
        messages = write_bag(bag, args.steps)
        written = time.perf_counter() - start
        size = sum(f.stat().st_size for f in bag.iterdir()) / 2**20
        start = time.perf_counter()
        rows = bag_summary(bag)
        elapsed = time.perf_counter() - start
    print(f"bag: {messages} PackState messages, {len(rows)} episodes, {size:.0f} MiB (written in {written:.1f} s)")
    print(f"packcool-bag summary: {elapsed:.2f} s ({messages / elapsed:,.0f} messages/s); target <= 10 s for 100k steps")
    print(f"all recorded rewards match the fields: {all(r['rewards_match'] for r in rows)}")


if __name__ == "__main__":
    sys.exit(main())
