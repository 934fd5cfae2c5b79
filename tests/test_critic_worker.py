"""The critic's steps in a second process give the same networks as in one process, and its failures are clear."""

from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import time
from typing import Any, NamedTuple

import pytest
import torch

from packcool_sim.plant import PlantParameters
from packcool_trainer.config import TrainConfig
from packcool_trainer.critic_worker import usable_cpus
from packcool_trainer.train import Trainer

pytestmark = pytest.mark.skipif(usable_cpus() < 2, reason="the critic process needs two CPUs")


class Run(NamedTuple):
    trainer: Trainer
    stats: list[dict[str, float]]
    process: Any                  # the critic process (None without one)
    alive: bool                   # whether it was running after the last iteration, before trainer.close()


def run(config: TrainConfig, iterations: int) -> Run:
    """``iterations`` iterations; with a critic process, the first before it is up (its critic steps in this
    process), the rest after it said it is ready (in the worker)."""
    trainer = Trainer(config, PlantParameters(episode_steps=40))
    process, alive = None, False
    try:
        rows = trainer.iterate()
        worker = trainer.algorithm._worker
        if worker is not None:
            assert worker.ready(timeout=120.0)
        for _ in range(iterations - 1):
            rows += trainer.iterate()
        rows += trainer.sync()                      # (collection overlaps the last update's critic)
        stats = [row for row, _ in rows]
        assert [row["update"] for row in stats] == list(range(1, iterations + 1))
        if worker is not None:
            assert worker.updates == iterations - 1 or worker.updates == iterations   # (up already at the first)
            process = worker._process
            alive = process.is_alive()
    finally:
        trainer.close()
    return Run(trainer, stats, process, alive)


@functools.cache
def serial_and_parallel(algorithm: str, extra: tuple[tuple[str, float], ...]) -> tuple[Run, Run]:
    """Three iterations of one configuration in one process and with the critic process, once per test session
    (the hjbppo pair serves two tests: a critic process costs a torch import)."""
    config = dict(algorithm=algorithm, seed=4, horizon=256, n_envs=4, minibatch_size=32, epochs=3, **dict(extra))
    return run(TrainConfig(critic_process=False, **config), 3), run(TrainConfig(critic_process=True, **config), 3)


@pytest.mark.parametrize("algorithm, extra", [("hjbppo", ()), ("ppo", ()), ("hjbppo", (("critic_lr", 0.0),))])
def test_the_critic_process_gives_the_networks_of_one_process_bit_for_bit(algorithm, extra):
    (serial, serial_stats, *_), (parallel, parallel_stats, *_) = serial_and_parallel(algorithm, extra)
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
    serial, parallel = serial_and_parallel("hjbppo", ())
    assert serial.process is None
    assert parallel.process is not None and parallel.alive and parallel.process.pid != os.getpid()
    assert not parallel.process.is_alive()                  # trainer.close() stopped it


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


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, from /proc (Linux)."""
    fields = open(f"/proc/{pid}/stat").read().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="reads CPU times from /proc")
def test_the_critic_process_waits_out_a_long_collection_without_polling():
    """Between updates the worker polls for up to SPIN_SECONDS; once a collection has outlasted that (training over
    ROS: ~1 s) it blocks, leaving the core to the plants and the trainer."""
    from packcool_trainer.critic_worker import SPIN_SECONDS

    trainer = Trainer(TrainConfig(algorithm="ppo", horizon=256, n_envs=4), PlantParameters(episode_steps=40))
    try:
        trainer.iterate()
        worker = trainer.algorithm._worker
        assert worker.ready(timeout=120.0)
        idle = []
        for _ in range(3):
            trainer.iterate()
            before = cpu_seconds(worker._process.pid)
            time.sleep(2 * SPIN_SECONDS + 0.2)          # a collection longer than the spin
            idle.append(cpu_seconds(worker._process.pid) - before)
        trainer.sync()
        assert worker.updates >= 3
        assert idle[0] > 0.2 * SPIN_SECONDS           # after a short wait (the warm-up's reply) it polls
        assert max(idle[1:]) < 0.3 * SPIN_SECONDS      # after a long one it blocks
    finally:
        trainer.close()


FORKED_AND_SERIAL = """
import json
import torch
from packcool_sim.plant import PlantParameters
from packcool_trainer.config import TrainConfig
from packcool_trainer.train import Trainer

def run(critic_process):
    config = TrainConfig(algorithm="hjbppo", seed=4, horizon=256, n_envs=4, minibatch_size=32, epochs=3,
                         critic_process=critic_process)
    trainer = Trainer(config, PlantParameters(episode_steps=40))
    try:
        trainer.iterate()
        worker = trainer.algorithm._worker
        if worker is not None:
            assert worker.ready(timeout=120.0)
        for _ in range(2):
            trainer.iterate()
        trainer.sync()
        return (worker.start_method if worker else None, worker.updates if worker else 0,
                [net.flat.clone() for net in trainer.algorithm.networks()])
    finally:
        trainer.close()

serial, forked = run(False), run(True)
print(json.dumps({"method": forked[0], "updates": forked[1],
                  "same": all(torch.equal(a, b) for a, b in zip(serial[2], forked[2]))}))
"""


def test_a_forked_critic_process_gives_the_networks_of_one_process_bit_for_bit():
    """In a fresh interpreter (one thread, no rclpy: what a training CLI is) the worker is forked, and steps the
    shared critic exactly as one process does (the fork path, which a test session that loaded rclpy avoids)."""
    result = subprocess.run([sys.executable, "-c", FORKED_AND_SERIAL], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    outcome = json.loads(result.stdout.splitlines()[-1])
    assert outcome["method"] == "fork" and outcome["updates"] >= 2 and outcome["same"]


START_METHODS = """
import sys, threading
from packcool_trainer.critic_worker import start_method
methods = [start_method()]
stop = threading.Event()
helper = threading.Thread(target=stop.wait)
helper.start()
methods.append(start_method())
stop.set()
helper.join()
import rclpy
methods.append(start_method())
print(" ".join(methods))
"""

CHILDREN_DURING_TRAINING = """
import json, os, sys, tempfile
from pathlib import Path
from packcool_sim.plant import PlantParameters
from packcool_trainer.config import TrainConfig
from packcool_trainer.train import train

def children():
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if int((entry / "stat").read_text().rpartition(")")[2].split()[1]) == os.getpid():
                    found.append((entry / "cmdline").read_bytes().replace(b"\\0", b" ").decode())
            except (OSError, IndexError, ValueError):
                pass
    return found

seen = []
with tempfile.TemporaryDirectory() as out:
    config = TrainConfig(algorithm="ppo", steps=512, horizon=256, n_envs=4, out=out, validation=False,
                         tensorboard=True, checkpoint_interval=10**6)
    train(config, PlantParameters(episode_steps=40), progress=True, on_update=lambda stats: seen.append(children()))
print(json.dumps(seen[0]))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="fork is chosen on Linux only")
def test_the_worker_is_forked_only_from_one_thread_without_rclpy_and_train_starts_it_before_its_threads():
    result = subprocess.run([sys.executable, "-c", START_METHODS], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.split() == ["fork", "spawn", "spawn"]
    # train() with a progress bar and TensorBoard (each a thread) still forks: it starts the worker before them
    result = subprocess.run([sys.executable, "-c", CHILDREN_DURING_TRAINING], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    commands = json.loads(result.stdout.splitlines()[-1])
    workers = [command for command in commands if "resource_tracker" not in command]
    assert workers and not any("spawn_main" in command for command in workers), commands


KILLED_TRAINER = """
import time
from packcool_sim.plant import PlantParameters
from packcool_trainer.config import TrainConfig
from packcool_trainer.train import Trainer

trainer = Trainer(TrainConfig(algorithm="ppo", horizon=256, n_envs=4), PlantParameters(episode_steps=40))
trainer.iterate()
worker = trainer.algorithm._worker
assert worker.ready(timeout=120.0)
print(worker.start_method, worker._process.pid, flush=True)
time.sleep(300)
"""


def running(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie (an orphan's parent may never reap it)."""
    try:
        return open(f"/proc/{pid}/stat").read().rpartition(")")[2].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="fork is chosen on Linux only; reads /proc")
def test_a_forked_critic_process_ends_when_its_trainer_is_killed():
    """SIGKILL to the trainer (no cleanup runs) ends the forked worker too: it closed its copy of the parent's end
    of the pipe, so it sees the end of file instead of waiting forever (and holding the trainer's output pipes)."""
    trainer = subprocess.Popen([sys.executable, "-c", KILLED_TRAINER], stdout=subprocess.PIPE, text=True)
    pid = None
    try:
        method, pid = trainer.stdout.readline().split()
        pid = int(pid)
        assert method == "fork" and running(pid)
        trainer.kill()
        trainer.wait(timeout=30)
        deadline = time.monotonic() + 30
        while running(pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not running(pid)
    finally:
        trainer.kill()
        trainer.wait(timeout=30)
        if pid is not None and running(pid):
            os.kill(pid, signal.SIGKILL)
