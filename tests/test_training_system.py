"""Training through the launcher: run_system.py --train runs the one training loop over DDS
(validation, best.pt, logs), resumes, and leaves a checkpoint that --policy then runs."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest
from ros_util import REPO

from packcool_controller.checkpoint import load_checkpoint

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
