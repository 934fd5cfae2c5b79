"""The one checkpoint format: round trip, damaged and mismatched files, the shipped files."""

from __future__ import annotations

import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from packcool_controller.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from packcool_controller.evaluate import evaluate_policy
from packcool_controller.networks import Actor, Critic, default_normalisation
from packcool_controller.policies import make_policy
from packcool_sim.plant import PlantParameters

DATA = Path(__file__).resolve().parent / "data"


def make_networks(params: PlantParameters):
    torch.manual_seed(0)
    centre, scale = default_normalisation(params)
    return Actor(2 * params.nx, [64, 64], centre, scale), Critic(2 * params.nx, [64, 64], centre, scale)


def test_checkpoint_round_trip(tmp_path):
    params = PlantParameters()
    actor, critic = make_networks(params)
    path = save_checkpoint(tmp_path / "c.pt", algorithm="hjbppo", plant=params, critic=critic, actor=actor,
                           steps=123, seed=4, action_std=0.3, reward_scale=0.01, extra={"note": "x"})
    raw = torch.load(path, weights_only=True)
    assert raw["grid"] == {"nx": 101, "x0": 0.0, "dx": 0.01} and raw["network"]["hidden"] == [64, 64]
    loaded = load_checkpoint(path)
    assert loaded.algorithm == "hjbppo" and loaded.plant == params and loaded.steps == 123 and loaded.seed == 4
    observation = torch.randn(5, 202, dtype=torch.float64)
    assert torch.equal(loaded.critic(observation), critic(observation))
    assert torch.equal(loaded.actor(observation), actor(observation))
    assert torch.equal(loaded.critic.centre, critic.centre)


def test_corrupt_truncated_and_mismatched_files_give_one_line_errors(tmp_path):
    params = PlantParameters()
    actor, critic = make_networks(params)
    good = save_checkpoint(tmp_path / "good.pt", algorithm="ppo", plant=params, critic=critic, actor=actor,
                           steps=1, seed=0, action_std=0.3, reward_scale=0.01)
    data = good.read_bytes()
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 2])
    (tmp_path / "garbage.pt").write_bytes(np.random.default_rng(0).bytes(5000))
    with zipfile.ZipFile(good) as archive:     # four bytes inside the largest tensor's data: a wrong weight, silently
        member = max(archive.infolist(), key=lambda info: info.file_size)
        archive.fp.seek(member.header_offset + 26)
        name_length, extra_length = struct.unpack("<HH", archive.fp.read(4))
    start = member.header_offset + 30 + name_length + extra_length + member.compress_size // 2
    flipped = bytearray(data)
    flipped[start:start + 4] = bytes(255 - byte for byte in flipped[start:start + 4])
    (tmp_path / "flipped.pt").write_bytes(bytes(flipped))
    torch.save({"hello": 1}, tmp_path / "foreign.pt")
    payload = torch.load(good, weights_only=True)
    payload["network"]["obs_dim"] = 100
    torch.save(payload, tmp_path / "mismatch.pt")
    for network, buffer, value in (("actor", "scale", 0.0), ("critic", "centre", float("nan"))):
        payload = torch.load(good, weights_only=True)          # a normalisation that makes every output NaN
        payload[network][buffer][:] = value
        torch.save(payload, tmp_path / f"{network}-{buffer}.pt")
    for name, fragment in [("truncated.pt", "corrupt or truncated"), ("garbage.pt", "corrupt or truncated"),
                           ("flipped.pt", "fails its CRC check"),
                           ("foreign.pt", "not a packcool checkpoint"), ("mismatch.pt", "does not match"),
                           ("missing.pt", "not found"), ("actor-scale.pt", "normalisation"),
                           ("critic-centre.pt", "normalisation")]:
        with pytest.raises(CheckpointError, match=fragment) as error:
            load_checkpoint(tmp_path / name)
        assert "\n" not in str(error.value)
    with pytest.raises(CheckpointError, match="expected hjbppo"):
        load_checkpoint(good, expect_algorithm="hjbppo")
    result = subprocess.run([sys.executable, "-m", "packcool_controller.evaluate", "--policy", "ppo", "--checkpoint",
                             str(tmp_path / "truncated.pt"), "--ics", str(DATA / "ics_public.npz")],
                            capture_output=True, text=True, cwd=tmp_path)    # paths do not depend on the cwd
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "corrupt or truncated" in result.stderr


def test_shipped_checkpoints_are_trained_1m_steps_and_hjbppo_beats_pi_by_3_percent(data_dir):
    """The quality bars on the shipped files: >= 1M training steps for the trainer's (PPO, HJB-VI); HJBPPO is the
    plant-aware actor (distilled, no trainer steps) and costs at least 3% less than PI on ics_public (so it beats
    bang-bang too); so does HJB-greedy's plant-aware critic. Scored here."""
    from packcool_controller.checkpoint import pretrained_path
    from packcool_controller.initial_conditions import load_initial_conditions
    from packcool_controller.networks import PLANT_INPUTS

    for name in ("ppo", "hjb-vi"):
        assert load_checkpoint(pretrained_path(name)).steps >= 1_000_000, name
    assert load_checkpoint(pretrained_path("hjbppo")).plant_inputs == PLANT_INPUTS
    params = PlantParameters()
    ics = load_initial_conditions(data_dir / "ics_public.npz")

    def score(name: str) -> float:
        return evaluate_policy(make_policy(name, params), ics, params).mean

    hjbppo, greedy, pi = score("hjbppo"), score("hjb-greedy"), score("pi")
    assert hjbppo >= 0.97 * pi and hjbppo > score("bang-bang"), (hjbppo, pi)
    assert load_checkpoint(pretrained_path("hjb-greedy")).plant_inputs == PLANT_INPUTS and greedy >= 0.97 * pi
