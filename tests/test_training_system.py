"""Training through the launcher: run_system.py --train runs the one training loop over DDS
(validation, best.pt, logs), resumes, and leaves a checkpoint that --policy then runs."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time

import pytest
from ros_util import REPO

from packcool_controller.checkpoint import load_checkpoint
from packcool_sim.plant import PlantParameters
from packcool_trainer.config import TrainConfig
from packcool_trainer.train import train

pytestmark = pytest.mark.ros


def run_system(*arguments: str, timeout: float = 400.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "run_system.py", *arguments, "--timeout", str(timeout - 60)], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


def test_run_system_trains_resumes_and_its_checkpoint_runs(tmp_path):
    training = tmp_path / "training"
    first = run_system("--train", "ppo", "--train-steps", "2048", "--no-record", "--out", str(tmp_path / "runs"),
                       "--train-out", str(training))
    assert first.returncode == 0, first.stdout + first.stderr
    assert f"trained checkpoint: {training / 'final.pt'}" in first.stdout
    for name in ("final.pt", "checkpoint.pt", "best.pt", "progress.csv", "episodes.csv", "validation.csv", "tensorboard"):
        assert (training / name).exists(), name
    validation = list(csv.DictReader((training / "validation.csv").open()))
    assert [int(row["timesteps"]) for row in validation] == [2048]
    assert validation[0]["scored_on"] == "model of plant 'pde' (packcool's PDE with the parameters it reports)"

    # the same seed and options on the local batched env: the same episodes (the trainer resets each one with
    # the initial condition the local env draws), the same updates
    config = json.loads((training / "config.json").read_text())["train"]
    train(TrainConfig(**config | {"out": str(tmp_path / "local"), "tensorboard": False}), PlantParameters(),
          progress=False)
    over_ros, local = (list(csv.DictReader((folder / "progress.csv").open())) for folder in (training, tmp_path / "local"))
    compared = ("timesteps", "episodes", "mean_episode_reward", "policy_loss", "value_loss", "entropy")
    assert len(over_ros) == len(local) == 2
    assert [[row[key] for key in compared] for row in over_ros] == [[row[key] for key in compared] for row in local]

    resumed = run_system("--train", "ppo", "--train-steps", "3072", "--resume", "--no-record",
                         "--out", str(tmp_path / "runs"), "--train-out", str(training))
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    updates = [int(row["update"]) for row in csv.DictReader((training / "progress.csv").open())]
    assert updates == [1, 2, 3]                                 # continued from update 2, not restarted
    assert load_checkpoint(training / "final.pt").steps == 3072

    played = run_system("--policy", "ppo", "--checkpoint", str(training / "final.pt"), "--episodes", "1",
                        "--no-record", "--out", str(tmp_path / "play"))
    assert played.returncode == 0, played.stdout + played.stderr
    (run_folder,) = (tmp_path / "play").iterdir()
    (episode,) = json.loads((run_folder / "summary.json").read_text())["episodes"]
    assert episode["truncated"] and episode["steps"] == 1000 and episode["fail_safe_steps"] == 0
    assert episode["policy"] == "ppo"


def test_a_trainer_stopped_by_a_signal_is_not_a_finished_run(tmp_path):
    """A node stopped by SIGTERM exits 0, as a trainer that finished does: the launcher tells them apart by the
    final.pt this run wrote, and says how to continue."""
    training = tmp_path / "training"
    launcher = subprocess.Popen([sys.executable, "run_system.py", "--train", "ppo", "--train-steps", "1000000",
                                 "--no-record", "--out", str(tmp_path / "runs"), "--train-out", str(training),
                                 "--timeout", "300"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
    try:
        deadline = time.monotonic() + 240
        while not (training / "progress.csv").exists() and time.monotonic() < deadline and launcher.poll() is None:
            time.sleep(0.2)
        assert (training / "progress.csv").exists(), "the trainer did not start training"
        trainer = subprocess.run(["pgrep", "-f", f"packcool_trainer.trainer_node.*{training}"], capture_output=True,
                                 text=True).stdout.split()
        assert len(trainer) == 1
        os.kill(int(trainer[0]), signal.SIGTERM)
        stdout, stderr = launcher.communicate(timeout=120)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    assert launcher.returncode == 1, stdout + stderr
    assert "error: the trainer stopped before its last step" in stderr and "--resume" in stderr
    assert "trained checkpoint" not in stdout and not (training / "final.pt").exists()
