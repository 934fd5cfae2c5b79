"""The training loop: bit-identical resume, schedules over the run, checkpoints that load as policies.

The tests not about the critic process run without it (critic_process=False): its start, a second process that
imports torch, costs about 3 s, and tests/test_critic_worker.py pins its networks to those of one process.
"""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest
import torch

from packcool_controller.evaluate import evaluate_policy
from packcool_controller.initial_conditions import validation_coefficients
from packcool_controller.policies import ActorPolicy, HJBGreedyPolicy, make_policy
from packcool_sim.lumped import LumpedPack
from packcool_sim.plant import PARALLEL_BATCH_THRESHOLD, PlantParameters, Stepper, sample_coefficients
from packcool_sim.vector_env import PackCoolingVectorEnv
from packcool_trainer.config import TrainConfig
from packcool_trainer.train import Trainer, train


def test_resume_is_bit_identical(tmp_path):
    """A 256-step run resumed to 512 equals a straight 512-step run (fixed learning rates here: an
    annealed schedule spans the --steps of the run, which this extension changes). The resumed half
    restores into the critic process (where there are two CPUs); the other runs keep the critic in this
    process, which gives the same networks and optimiser state bit for bit (tests/test_critic_worker.py). The first
    run is cut short as if stopped during its checkpoint's validation: the resumed run scores that checkpoint first."""
    params = PlantParameters(episode_steps=100)
    config = TrainConfig(algorithm="hjbppo", seed=3, steps=512, out=str(tmp_path / "straight"), horizon=128, n_envs=4,
                         epochs=2, minibatch_size=32, checkpoint_interval=2, anneal_lr=False, tensorboard=False,
                         critic_process=False)
    straight = train(config, params, progress=False)
    resumed_config = dataclasses.replace(config, out=str(tmp_path / "resumed"))
    train(dataclasses.replace(resumed_config, steps=256), params, progress=False)
    for name in ("validation.csv", "best.pt"):    # as if stopped (Ctrl-C) while it scored update 2's checkpoint
        (tmp_path / "resumed" / name).unlink()
    resumed = train(dataclasses.replace(resumed_config, critic_process=True), params, resume=True, progress=False)
    for a, b in zip(straight.algorithm.actor.parameters(), resumed.algorithm.actor.parameters()):
        assert torch.equal(a, b)
    for a, b in zip(straight.algorithm.critic.parameters(), resumed.algorithm.critic.parameters()):
        assert torch.equal(a, b)
    straight_rows = (tmp_path / "straight" / "progress.csv").read_text().splitlines()
    resumed_rows = (tmp_path / "resumed" / "progress.csv").read_text().splitlines()

    def strip(rows: list[str]) -> list[str]:
        return [",".join(r.split(",")[:-2]) for r in rows]      # drop the timing columns

    assert strip(straight_rows) == strip(resumed_rows) and len(straight_rows) == 5
    validation = (tmp_path / "straight" / "validation.csv").read_text()
    assert validation == (tmp_path / "resumed" / "validation.csv").read_text()
    scores = [float(row["validation_reward"]) for row in csv.DictReader(validation.splitlines())]
    assert len(scores) == 2                       # one per checkpoint (updates 2 and 4)
    best = evaluate_policy(make_policy("hjbppo", params, tmp_path / "resumed" / "best.pt"),
                           validation_coefficients(params), params).mean
    assert best == pytest.approx(max(scores), abs=1e-6)


def test_a_checkpoint_keeps_the_critic_that_the_next_collection_reads(tmp_path):
    """With overlap_collection the next horizon reads the critic of one update before; a resumed run must too."""
    params = PlantParameters(episode_steps=40)
    config = TrainConfig(algorithm="hjbppo", seed=3, horizon=128, n_envs=4, epochs=2, minibatch_size=32,
                         validation=False, critic_process=False)
    trainer = Trainer(config, params)
    trainer.iterate()
    trainer.iterate()
    trainer.save(tmp_path / "checkpoint.pt")
    resumed = Trainer(config, params)
    resumed.restore(tmp_path / "checkpoint.pt")
    assert torch.equal(resumed.algorithm.collection_critic, trainer.algorithm.collection_critic)
    assert not torch.equal(resumed.algorithm.collection_critic, resumed.algorithm.critic_net.flat)


def test_a_resume_with_other_learning_options_says_so_and_keeps_the_earlier_ones(tmp_path, capsys):
    """Resuming with another learning rate notes the change (not the longer --steps, which a resume
    is for) and config.json keeps the options the first updates used."""
    params = PlantParameters(episode_steps=100)
    config = TrainConfig(algorithm="ppo", seed=1, steps=256, out=str(tmp_path), horizon=128, n_envs=2, epochs=1,
                         minibatch_size=64, checkpoint_interval=1, validation=False, tensorboard=False,
                         critic_process=False)
    train(config, params, progress=False)
    train(dataclasses.replace(config, steps=512), params, resume=True, progress=False)
    assert "changed options" not in capsys.readouterr().err
    train(dataclasses.replace(config, steps=768, critic_lr=3e-4), params, resume=True, progress=False)
    err = capsys.readouterr().err
    assert "changed options: critic_lr 0.001 -> 0.0003" in err and "steps" not in err.split("changed options")[1]
    stored = json.loads((tmp_path / "config.json").read_text())
    assert stored["train"]["critic_lr"] == 3e-4 and stored["train"]["steps"] == 768
    assert [(e["train"]["critic_lr"], e["used_for_updates_up_to"]) for e in stored["earlier"]] == [(1e-3, 4)]


def test_run_files_are_written_with_one_mode(tmp_path):
    params = PlantParameters(episode_steps=50)
    config = TrainConfig(algorithm="ppo", steps=128, out=str(tmp_path), horizon=128, n_envs=4, epochs=1,
                         checkpoint_interval=1, tensorboard=False, critic_process=False)
    train(config, params, progress=False)
    modes = {name: (tmp_path / name).stat().st_mode & 0o777 for name in ("checkpoint.pt", "final.pt", "best.pt",
                                                                         "progress.csv")}
    assert len(set(modes.values())) == 1, modes


def test_learning_rates_anneal_linearly_over_the_run(tmp_path):
    params = PlantParameters(episode_steps=100)
    config = TrainConfig(algorithm="ppo", steps=512, out=str(tmp_path), horizon=128, n_envs=4, epochs=1,
                         minibatch_size=64, checkpoint_interval=10, tensorboard=False, validation=False,
                         critic_process=False)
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
                         validation=False, critic_process=False)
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
                         minibatch_size=64, tensorboard=False, critic_process=False)
    train(config, params, progress=False)
    policy = make_policy(algorithm if algorithm != "hjb-vi" else "hjb-vi", params, tmp_path / "final.pt")
    assert isinstance(policy, HJBGreedyPolicy if algorithm == "hjb-vi" else ActorPolicy)
    greedy = make_policy("hjb-greedy", params, tmp_path / "final.pt")
    coefficients = sample_coefficients(np.random.default_rng(0), params, 3)
    for controller in (policy, greedy):
        result = evaluate_policy(controller, coefficients, params)
        assert np.all(np.isfinite(result.per_ic))


@pytest.mark.parametrize("algorithm", ["hjbppo", "ppo", "hjb-vi"])
def test_collection_with_the_plant_step_in_the_act_call_gives_the_same_horizons(algorithm):
    """The local env's plants stepped inside the act's compiled call (Algorithm.act_and_step) against act, then
    the env's step_sigma: the same horizons to the bit, through episode ends (autoreset) and a terminated plant;
    a non-finite action (an actor's) is action_to_sigma's error on both paths; a plant the kernel cannot step in
    one call, a subclass's own step and another plant take step_sigma."""
    params = PlantParameters(episode_steps=40)
    config = TrainConfig(algorithm=algorithm, seed=5, steps=1024, horizon=128, n_envs=4, validation=False,
                         critic_process=False)
    horizons, finished = [], []
    for compiled in (True, False):
        trainer = Trainer(config, params)
        trainer.compiled_collection = compiled
        assert trainer.source.compiled_record() is not None
        trainer.source.u[2] = 1e3                 # beyond the blow-up limit within a step: terminated
        episodes = trainer.collect(0.3) + trainer.collect(0.3)
        buffer = trainer.buffer
        horizons.append([buffer.observations, buffer.actions, buffer.log_probs, buffer.rewards, buffer.values,
                         buffer.next_values, buffer.episode_ends, buffer.greedy, trainer.observation])
        finished.append(episodes)
    assert finished[0] == finished[1] and len(finished[0]) > 4
    assert all(np.array_equal(a, b) for a, b in zip(*horizons))
    for compiled in (True, False) if algorithm != "hjb-vi" else ():     # (greedy actions are +-1 whatever V is)
        trainer = Trainer(config, params)
        trainer.compiled_collection = compiled
        trainer.algorithm.actor_net.flat.fill_(float("nan"))
        with pytest.raises(ValueError, match="action must be finite"):
            trainer.collect(0.3)
    assert Stepper(PlantParameters(coolant_speed=4.0, stepper_limit=False), substep=True).compiled_record(4) is None
    assert Stepper(params).compiled_record(PARALLEL_BATCH_THRESHOLD) is None

    class OwnStep(Stepper):                       # a subclass's own advance is what steps its plants
        def advance(self, u, w, sigma):
            result = super().advance(u, w, sigma)
            return dataclasses.replace(result, u=result.u + 1.0)

    class OwnEnv(PackCoolingVectorEnv):
        def step_sigma(self, sigma):
            return super().step_sigma(1.0 - sigma)

    for source in (PackCoolingVectorEnv(4, plant=OwnStep(params)), OwnEnv(4, params),
                   PackCoolingVectorEnv(4, plant=LumpedPack(params))):
        assert source.compiled_record() is None
        trainer = Trainer(config, source.params, source=source)
        calls = []
        original = source.step_sigma
        source.step_sigma = lambda sigma: calls.append(sigma) or original(sigma)
        trainer.collect(0.3)
        assert len(calls) == config.n_steps and np.all(np.isfinite(trainer.buffer.rewards))


def test_overlapped_collection_reads_the_critic_of_the_update_before_and_changes_nothing_else():
    """overlap_collection: the next horizon is gathered while the critic's update finishes. PPO (its values taken
    again from the updated critic) and HJBPPO with a frozen critic give the networks and rows of Algorithm 2's
    order bit for bit; a trained HJBPPO critic's greedy actions read the critic as the last update began."""
    params = PlantParameters(episode_steps=40)

    def config(algorithm: str, overlap: bool, **extra) -> TrainConfig:
        return TrainConfig(algorithm=algorithm, seed=2, horizon=128, n_envs=4, minibatch_size=32, epochs=2,
                           critic_process=False, overlap_collection=overlap, validation=False, **extra)

    def run(algorithm: str, overlap: bool, **extra) -> tuple[Trainer, list[dict]]:
        trainer = Trainer(config(algorithm, overlap, **extra), params)
        rows = trainer.iterate() + trainer.iterate() + trainer.iterate() + trainer.sync()
        drop = ("steps_per_second", "wall_seconds")
        return trainer, [{key: "nan" if value != value else value for key, value in row.items() if key not in drop}
                         for row, _ in rows]

    losses = {"ppo": ("policy_loss", "clip_fraction", "entropy", "value_loss"),
              "hjbppo": ("policy_loss", "clip_fraction", "entropy", "value_loss", "mse_f", "mse_u", "mse_n",
                         "hjb_residual_mean_abs")}
    for algorithm, extra in (("ppo", {}), ("hjbppo", {"critic_lr": 0.0})):
        (overlapped, overlapped_rows), (ordered, ordered_rows) = run(algorithm, True, **extra), run(algorithm, False, **extra)
        assert overlapped.algorithm.overlaps and not ordered.algorithm.overlaps
        assert [row["update"] for row in overlapped_rows] == [1, 2, 3] and overlapped_rows == ordered_rows
        assert all(np.isfinite(row[key]) for row in overlapped_rows for key in losses[algorithm])
        for mine, theirs in zip(overlapped.algorithm.networks(), ordered.algorithm.networks()):
            assert torch.equal(mine.flat, theirs.flat)
        # the values act_kernel takes at collection are the numbers critic_values computes (the bootstrap's retake)
        ordered.collect(0.3)
        assert np.array_equal(ordered.buffer.values, ordered.algorithm.critic_values(ordered.buffer.observations))
    # a trained HJBPPO critic: the first update is Algorithm 2's to the bit, the second's collection reads the lag
    (overlapped, overlapped_rows), (ordered, ordered_rows) = run("hjbppo", True), run("hjbppo", False)
    assert overlapped_rows[0] == ordered_rows[0] and overlapped_rows[1:] != ordered_rows[1:]

    trainer = Trainer(config("hjbppo", True), params)
    algorithm = trainer.algorithm
    before = algorithm.critic_net.flat.clone()
    trainer.iterate()                             # update 1: its critic stepped (here, in this process)
    assert torch.equal(algorithm.collection_critic, before) and not torch.equal(algorithm.critic_net.flat, before)
    trainer.gather(0.3)
    gathered = trainer.buffer.values.copy()
    live = algorithm.critic_values(trainer.buffer.observations)
    algorithm.critic_net.flat, current = before.clone(), algorithm.critic_net.flat
    earlier = algorithm.critic_values(trainer.buffer.observations)
    algorithm.critic_net.flat = current
    assert np.allclose(gathered, earlier, rtol=1e-5, atol=1e-6) and not np.allclose(gathered, live, rtol=1e-5, atol=1e-6)
    trainer.sync()
    trainer.bootstrap()
    assert np.array_equal(trainer.buffer.values, live)


def test_a_critic_at_learning_rate_zero_stays_as_given():
    """critic_lr 0 freezes the critic (a recipe trains an actor against a fixed HJB critic); the actor learns."""
    params = PlantParameters(episode_steps=40)
    config = TrainConfig(algorithm="hjbppo", steps=512, horizon=256, n_envs=4, critic_lr=0.0, validation=False,
                         critic_process=False)     # with the critic process: tests/test_critic_worker.py
    trainer = Trainer(config, params)
    critic, actor = trainer.algorithm.critic_net.flat.clone(), trainer.algorithm.actor_net.flat.clone()
    weights = {key: value.clone() for key, value in trainer.algorithm.critic.state_dict().items()}
    trainer.iterate()
    trainer.algorithm.write_back()
    assert torch.equal(trainer.algorithm.critic_net.flat, critic)
    assert not torch.equal(trainer.algorithm.actor_net.flat, actor)
    assert all(torch.equal(value, weights[key]) for key, value in trainer.algorithm.critic.state_dict().items())


def test_ctrl_c_ends_training_with_one_line_and_no_process_left(tmp_path, capsys):
    """SIGINT to the training CLI's process group (a terminal's Ctrl-C): one line, exit 130, the critic process
    gone, and --resume continues from the last checkpoint."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from packcool_controller.checkpoint import load_checkpoint
    from packcool_trainer.train import main

    arguments = ["--algorithm", "hjbppo", "--steps", "400000", "--horizon", "256", "--n-envs", "4",
                 "--checkpoint-interval", "1", "--no-validation", "--no-tensorboard", "--no-progress",
                 "--out", str(tmp_path)]
    # SIGINT as a terminal's foreground job has it: a process started while this one ignores SIGINT (pytest run in
    # the background by a non-interactive shell) would inherit the SIG_IGN; a handled one is SIG_DFL after exec
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        process = subprocess.Popen([sys.executable, "-m", "packcool_trainer.train", *arguments], stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True, process_group=0)
    finally:
        signal.signal(signal.SIGINT, previous)
    deadline = time.monotonic() + 120
    while not (tmp_path / "checkpoint.pt").exists() and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.05)
    workers = [int(pid) for pid in os.listdir("/proc") if pid.isdigit() and _parent(int(pid)) == process.pid]
    assert workers, "no critic process started"
    os.killpg(process.pid, signal.SIGINT)
    try:
        _, stderr = process.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)          # leave no training process behind a failed test
        process.communicate()
        raise
    assert process.returncode == 130 and "Traceback" not in stderr, stderr
    assert stderr.strip().splitlines()[-1].startswith("interrupted:")
    deadline = time.monotonic() + 1.0               # the trainer has exited: its critic process must be gone too
    while [pid for pid in workers if _parent(pid) is not None] and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not [pid for pid in workers if _parent(pid) is not None], "the critic process outlived the trainer"
    # the resume, of the checkpoint the interrupted process left: one more update, in this process and with the
    # critic in it (a restore into the critic process is test_resume_is_bit_identical's)
    steps = load_checkpoint(tmp_path / "checkpoint.pt").steps + 256
    capsys.readouterr()
    code = main([*arguments[:arguments.index("400000")], str(steps), *arguments[arguments.index("400000") + 1:],
                 "--resume", "--no-critic-process"])
    stderr = capsys.readouterr().err
    assert code == 0 and "resuming" in stderr, stderr
    assert load_checkpoint(tmp_path / "final.pt").steps == steps


def _parent(pid: int) -> int | None:
    """The parent pid of a running process (None once it is gone or a zombie)."""
    try:
        fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return None if fields[0] == "Z" else int(fields[1])
