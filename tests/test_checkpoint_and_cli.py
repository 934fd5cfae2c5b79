"""Checkpoint format, bad files, the evaluation CLI anchors, training CLI behaviour."""

from __future__ import annotations

import csv
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from packcool_controller.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from packcool_controller.evaluate import evaluate_policy, validation_coefficients
from packcool_controller.networks import Actor, Critic, default_normalisation
from packcool_controller.policies import ActorPolicy, HJBGreedyPolicy, PIPolicy, make_policy
from packcool_sim.plant import PlantParameters, sample_coefficients
from packcool_trainer.config import TrainConfig
from packcool_trainer.train import train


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
    torch.save({"hello": 1}, tmp_path / "foreign.pt")
    payload = torch.load(good, weights_only=True)
    payload["network"]["obs_dim"] = 100
    torch.save(payload, tmp_path / "mismatch.pt")
    for name, fragment in [("truncated.pt", "corrupt or truncated"), ("garbage.pt", "corrupt or truncated"),
                           ("foreign.pt", "not a packcool checkpoint"), ("mismatch.pt", "does not match"),
                           ("missing.pt", "not found")]:
        with pytest.raises(CheckpointError, match=fragment) as error:
            load_checkpoint(tmp_path / name)
        assert "\n" not in str(error.value)
    with pytest.raises(CheckpointError, match="expected hjbppo"):
        load_checkpoint(good, expect_algorithm="hjbppo")
    result = subprocess.run([sys.executable, "-m", "packcool_controller.evaluate", "--policy", "ppo", "--checkpoint",
                             str(tmp_path / "truncated.pt"), "--ics", "tests/data/ics_public.npz"],
                            capture_output=True, text=True)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "corrupt or truncated" in result.stderr


def test_evaluation_cli_anchors(data_dir):
    for policy, extra, mean, std in (("pi", [], -823.0, 273.0), ("constant", ["--sigma", "0.18"], -1749.0, 401.0)):
        result = subprocess.run([sys.executable, "-m", "packcool_controller.evaluate", "--policy", policy, *extra,
                                 "--ics", str(data_dir / "ics_public.npz"), "--json"],
                                capture_output=True, text=True, check=True)
        report = json.loads(result.stdout.strip().splitlines()[-1])
        assert report["policy"] == policy and len(report["per_ic"]) == 20
        assert report["mean"] == pytest.approx(mean, rel=0.01) and report["std"] == pytest.approx(std, rel=0.01)


def test_shipped_checkpoints_are_trained_1m_steps_and_hjbppo_beats_bang_bang(data_dir):
    """Issue 4's quality bar on the shipped files: >= 1M training steps each; HJBPPO's actor beats
    bang-bang on ics_public (both scored here, nothing hard-coded)."""
    from packcool_controller.checkpoint import pretrained_path
    from packcool_controller.evaluate import load_initial_conditions

    for name in ("ppo", "hjb-vi", "hjbppo"):
        assert load_checkpoint(pretrained_path(name)).steps >= 1_000_000, name
    params = PlantParameters()
    ics = load_initial_conditions(data_dir / "ics_public.npz")
    score = lambda name: evaluate_policy(make_policy(name, params), ics, params).mean
    assert score("hjbppo") > score("bang-bang")


def test_pi_conditional_integration_stops_windup():
    pi = PIPolicy(dt=0.01)
    pi.reset(1)
    hot = np.full((1, 5), 3.0)
    for _ in range(100):
        sigma = pi(hot, hot)
    assert sigma[0] == 1.0 and pi.integral[0] == 0.0    # saturated high with m > 0: no integration
    cool = np.full((1, 5), -0.1)
    sigma = pi(cool, cool)
    assert sigma[0] == pytest.approx(0.5 - 0.1 - 10 * 0.001)


def test_resume_is_bit_identical(tmp_path):
    """A 256-step run resumed to 512 equals a straight 512-step run (fixed learning rates here: an
    annealed schedule spans the --steps of the run, which this extension changes)."""
    params = PlantParameters(episode_steps=100)
    config = TrainConfig(algorithm="hjbppo", seed=3, steps=512, out=str(tmp_path / "straight"), horizon=128, n_envs=4,
                         epochs=2, minibatch_size=32, checkpoint_interval=2, anneal_lr=False, tensorboard=False)
    straight = train(config, params, progress=False)
    resumed_config = dataclasses.replace(config, out=str(tmp_path / "resumed"))
    train(dataclasses.replace(resumed_config, steps=256), params, progress=False)
    resumed = train(resumed_config, params, resume=True, progress=False)
    for a, b in zip(straight.algorithm.actor.parameters(), resumed.algorithm.actor.parameters()):
        assert torch.equal(a, b)
    for a, b in zip(straight.algorithm.critic.parameters(), resumed.algorithm.critic.parameters()):
        assert torch.equal(a, b)
    straight_rows = (tmp_path / "straight" / "progress.csv").read_text().splitlines()
    resumed_rows = (tmp_path / "resumed" / "progress.csv").read_text().splitlines()
    strip = lambda rows: [",".join(r.split(",")[:-2]) for r in rows]      # drop the timing columns
    assert strip(straight_rows) == strip(resumed_rows) and len(straight_rows) == 5
    validation = (tmp_path / "straight" / "validation.csv").read_text()
    assert validation == (tmp_path / "resumed" / "validation.csv").read_text()
    scores = [float(row["validation_reward"]) for row in csv.DictReader(validation.splitlines())]
    assert len(scores) == 2                       # one per checkpoint (updates 2 and 4)
    best = evaluate_policy(make_policy("hjbppo", params, tmp_path / "resumed" / "best.pt"),
                           validation_coefficients(params), params).mean
    assert best == pytest.approx(max(scores), abs=1e-6)


def test_learning_rates_anneal_linearly_over_the_run(tmp_path):
    params = PlantParameters(episode_steps=100)
    config = TrainConfig(algorithm="ppo", steps=512, out=str(tmp_path), horizon=128, n_envs=4, epochs=1,
                         minibatch_size=64, checkpoint_interval=10, tensorboard=False, validation=False)
    trainer = train(config, params, progress=False)
    # the 4th and last update ran after 384 of 512 steps: lr = (1 - 384/512) x the configured rate
    assert trainer.algorithm.learning_rate("actor") == pytest.approx(0.25 * config.actor_lr)
    assert trainer.algorithm.learning_rate("critic") == pytest.approx(0.25 * config.critic_lr)
    fractions = [float(row["learning_rate_fraction"]) for row in csv.DictReader((tmp_path / "progress.csv").open())]
    assert fractions == pytest.approx([1.0, 0.75, 0.5, 0.25])


def test_greedy_probability_decays_to_zero_over_its_fraction_of_the_run(tmp_path):
    """HJBPPO with greedy_decay_fraction 0.5: P(greedy) = 0.5 (1 - progress / 0.5), 0 from half-way on."""
    params = PlantParameters(episode_steps=100)
    config = TrainConfig(algorithm="hjbppo", steps=1024, out=str(tmp_path), horizon=256, n_envs=4, epochs=1,
                         minibatch_size=64, checkpoint_interval=10, greedy_decay_fraction=0.5, tensorboard=False,
                         validation=False)
    assert [config.greedy_probability_at(p) for p in (0.0, 0.25, 0.5, 0.9)] == pytest.approx([0.5, 0.25, 0.0, 0.0])
    assert TrainConfig().greedy_probability_at(0.9) == 0.5           # the paper's fixed probability by default
    train(config, params, progress=False)
    greedy = [float(row["greedy_fraction"]) for row in csv.DictReader((tmp_path / "progress.csv").open())]
    assert greedy[0] == pytest.approx(0.5, abs=0.1) and greedy[1] == pytest.approx(0.25, abs=0.1)
    assert greedy[2:] == [0.0, 0.0]
    with pytest.raises(ValueError, match="greedy_decay_fraction"):
        TrainConfig(greedy_decay_fraction=-0.1).validate()


@pytest.mark.parametrize("algorithm", ["ppo", "hjbppo", "hjb-vi"])
def test_trained_checkpoints_load_as_policies(tmp_path, algorithm):
    params = PlantParameters(episode_steps=50)
    config = TrainConfig(algorithm=algorithm, steps=128, out=str(tmp_path), horizon=128, n_envs=4, epochs=1,
                         minibatch_size=64, tensorboard=False)
    train(config, params, progress=False)
    policy = make_policy(algorithm if algorithm != "hjb-vi" else "hjb-vi", params, tmp_path / "final.pt")
    assert isinstance(policy, HJBGreedyPolicy if algorithm == "hjb-vi" else ActorPolicy)
    greedy = make_policy("hjb-greedy", params, tmp_path / "final.pt")
    coefficients = sample_coefficients(np.random.default_rng(0), params, 3)
    for controller in (policy, greedy):
        result = evaluate_policy(controller, coefficients, params)
        assert np.all(np.isfinite(result.per_ic))
