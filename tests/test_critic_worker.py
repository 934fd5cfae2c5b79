"""The critic's steps in a second process give the same networks as in one process, and its failures are clear."""

from __future__ import annotations

import os
import signal

import pytest
import torch

from packcool_sim.plant import PlantParameters
from packcool_trainer.config import TrainConfig
from packcool_trainer.critic_worker import usable_cpus
from packcool_trainer.train import Trainer

pytestmark = pytest.mark.skipif(usable_cpus() < 2, reason="the critic process needs two CPUs")

pytestmark = pytest.mark.slow


def run(config: TrainConfig, iterations: int) -> tuple[Trainer, list[dict[str, float]]]:
    trainer = Trainer(config, PlantParameters(episode_steps=40))
    try:
        stats = [trainer.iterate()[0] for _ in range(iterations)]
    finally:
        trainer.close()
    return trainer, stats


@pytest.mark.parametrize("algorithm, extra", [("hjbppo", {}), ("ppo", {}), ("hjbppo", {"critic_lr": 0.0})])
def test_the_critic_process_gives_the_networks_of_one_process_bit_for_bit(algorithm, extra):
    config = dict(algorithm=algorithm, seed=4, horizon=256, n_envs=4, minibatch_size=32, epochs=3, **extra)
    serial, serial_stats = run(TrainConfig(critic_process=False, **config), 3)
    parallel, parallel_stats = run(TrainConfig(critic_process=True, **config), 3)
    assert serial.algorithm._worker is None
    for mine, theirs in zip(serial.algorithm.networks(), parallel.algorithm.networks()):
        assert torch.equal(mine.flat, theirs.flat)
    for name, state in serial.algorithm.optimizer_state().items():
        other = parallel.algorithm.optimizer_state()[name]
        assert torch.equal(state["exp_avg"], other["exp_avg"]) and state["steps"] == other["steps"]
        assert state["steps"] > 0 or serial.algorithm.base_rates[name] == 0.0       # a frozen critic takes no step
    drop = ("steps_per_second", "wall_seconds")
    assert [{k: v for k, v in s.items() if k not in drop} for s in serial_stats] == \
        [{k: v for k, v in s.items() if k not in drop} for s in parallel_stats]


def test_the_critic_process_runs_during_training_and_stops_with_the_trainer():
    trainer = Trainer(TrainConfig(algorithm="hjbppo", horizon=256, n_envs=4), PlantParameters(episode_steps=40))
    trainer.iterate()
    process = trainer.algorithm._worker._process
    assert process.is_alive() and process.pid != os.getpid()
    trainer.close()
    assert not process.is_alive()


def test_a_critic_process_that_dies_is_a_clear_error_not_a_hang():
    trainer = Trainer(TrainConfig(algorithm="ppo", horizon=256, n_envs=4), PlantParameters(episode_steps=40))
    try:
        trainer.iterate()
        process = trainer.algorithm._worker._process
        os.kill(process.pid, signal.SIGKILL)
        process.join(10.0)
        with pytest.raises(RuntimeError, match="critic process ended"):
            trainer.iterate()
    finally:
        trainer.close()
