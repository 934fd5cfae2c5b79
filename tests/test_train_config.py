"""TrainConfig is the one source of training options: the CLI's flags and the trainer node's
parameters are generated from its fields and reach the same config."""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
import sys

import pytest
import torch
from ros_util import REPO

from packcool_sim.plant import PlantParameters
from packcool_trainer.config import TrainConfig, add_config_arguments, config_fields, config_from_arguments, flag
from packcool_trainer.train import Trainer, main


def changed_values() -> dict[str, object]:
    """A valid value different from the default for every field."""
    values = {}
    for item, kind in config_fields():
        default = item.default if item.default is not dataclasses.MISSING else item.default_factory()
        if item.name == "algorithm":
            values[item.name] = "ppo"
        elif item.name == "dtype":
            values[item.name] = "float64"
        elif kind is bool:
            values[item.name] = not default
        elif kind is int:
            values[item.name] = {"horizon": 512, "n_envs": 4}.get(item.name, default + 2)
        elif kind is float:
            values[item.name] = round(default * 0.5 + 0.01, 6) if item.name not in ("gamma", "gae_lambda") else 0.9
        elif kind is str:
            values[item.name] = default + "-changed" if default else "x.pt"
        elif kind == list[int]:
            values[item.name] = [32, 16]
        else:
            raise AssertionError(f"no test value for {item.name}: {kind}")
    return values


def test_every_flag_reaches_the_config():
    import argparse

    values = changed_values()
    argv = []
    for item, kind in config_fields():
        value = values[item.name]
        if kind is bool:
            argv.append(flag(item.name) if value else "--no-" + item.name.replace("_", "-"))
        elif kind == list[int]:
            argv += [flag(item.name), *map(str, value)]
        else:
            argv += [flag(item.name), str(value)]
    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    config = config_from_arguments(parser.parse_args(argv))
    assert config == TrainConfig(**values)
    assert config != TrainConfig()


def test_help_lists_every_option_with_its_text(help_output):
    result, _ = help_output(sys.executable, "-m", "packcool_trainer.train", "--help")     # shared with test_help
    assert result.returncode == 0
    for item, _ in config_fields():
        assert flag(item.name) in result.stdout
    assert "GAE lambda" in result.stdout and "--algo" in result.stdout


@pytest.mark.parametrize("argv,message", [
    (["--n-envs", "0"], "n_envs must be >= 1"),
    (["--checkpoint-interval", "0"], "checkpoint_interval must be >= 1"),
    (["--steps", "0"], "steps must be >= 1"),
    (["--steps", "-1"], "steps must be >= 1"),
    (["--horizon", "1000", "--n-envs", "3"], "multiple of n_envs"),
])
def test_bad_options_give_one_error_line(argv, message, tmp_path, capsys):
    assert main(["--out", str(tmp_path), *argv]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and error[0].startswith("error:") and message in error[0]


def test_resume_from_a_checkpoint_that_is_not_a_training_one_gives_one_line(tmp_path, capsys):
    import shutil

    from packcool_controller.checkpoint import pretrained_path

    shutil.copyfile(pretrained_path("ppo"), tmp_path / "checkpoint.pt")
    assert main(["--algorithm", "ppo", "--out", str(tmp_path), "--resume", "--steps", "1024", "--no-progress"]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "not a training checkpoint" in error[0]


def test_ppo_ratio_is_one_at_the_old_parameters_on_the_first_minibatch():
    """SB3's invariant: before the first step of an update the new policy is the old one."""
    params = PlantParameters(episode_steps=20)
    config = TrainConfig(algorithm="ppo", steps=1024, horizon=256, n_envs=4, std_initial=0.5, std_decay_episodes=1)
    trainer = Trainer(config, params)
    std = config.action_std(trainer.episodes)
    trainer.collect(std)
    assert trainer.episodes > 0 and config.action_std(trainer.episodes) != std   # the schedule stepped mid-horizon
    trainer.buffer.compute_advantages(config.gamma, config.gae_lambda)
    algorithm = trainer.algorithm
    samples = trainer.buffer.samples(algorithm.dtype, normalise=algorithm.critic_net.normalise)
    rows = torch.randperm(256)[:64]                   # the first minibatch of an epoch
    from packcool_trainer.ppo import gaussian_log_prob

    mean, _, _ = algorithm.actor_net.forward(samples.observations[rows], normalised=True)
    ratio = torch.exp(gaussian_log_prob(samples.actions[rows], mean, std) - samples.log_probs[rows])
    torch.testing.assert_close(ratio, torch.ones_like(ratio), rtol=0, atol=1e-5)


@pytest.mark.ros
def test_every_option_is_a_trainer_node_parameter_and_reaches_its_config(tmp_path):
    """The node declares one parameter per TrainConfig field (n_envs = the number of simulators)."""
    values = changed_values()
    values.pop("n_envs")
    values["out"] = str(tmp_path)
    overrides = []
    for name, value in values.items():
        text = json.dumps(value) if not isinstance(value, str) else value
        overrides += ["-p", f"{name}:={text}"]
    overrides += ["-p", "sims:=['/a', '/b']", "-p", "horizon:=512"]
    script = ("import json, sys, rclpy\n"
              "from packcool_trainer.trainer_node import TrainerNode\n"
              "rclpy.init(args=sys.argv)\n"
              "node = TrainerNode()\n"
              "print(json.dumps(node.config.to_dict()))\n"
              "node.destroy_node(); rclpy.try_shutdown()\n")
    result = subprocess.run([sys.executable, "-c", script, "--ros-args", *overrides], capture_output=True, text=True,
                            cwd=REPO, timeout=60)
    assert result.returncode == 0, result.stderr
    config = TrainConfig(**json.loads(result.stdout.strip().splitlines()[-1]))
    assert config == TrainConfig(**{**values, "horizon": 512, "n_envs": 2})



MALLOC_STATE = """
import ctypes, sys
import numpy as np

class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                      "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2
if sys.argv[1] == "apply":
    from packcool_trainer.config import TrainConfig
    TrainConfig().apply_threads()
before = libc.mallinfo2()
block = np.ones(1 << 19)                  # 4 MiB: above glibc's initial mmap threshold (128 KiB)
mapped = libc.mallinfo2().hblkhd - before.hblkhd          # bytes the block took in mappings of its own
del block
print(mapped, libc.mallinfo2().arena - before.arena)      # what the heap grew by and kept once it is freed
"""


def malloc_state(mode: str) -> tuple[int, int]:
    """(bytes a 4 MiB array took in mappings of its own, what the heap grew by and kept after its free) in a fresh
    interpreter, without the environment's malloc tunables."""
    environment = {key: value for key, value in os.environ.items()
                   if key != "GLIBC_TUNABLES" and not key.startswith("MALLOC_")}
    result = subprocess.run([sys.executable, "-c", MALLOC_STATE, mode], capture_output=True, text=True, timeout=120,
                            env=environment)
    assert result.returncode == 0, result.stderr[-2000:]
    mapped, heap = map(int, result.stdout.split())
    return mapped, heap


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's allocator")
def test_a_training_process_keeps_freed_memory_on_its_heap_for_reuse():
    """The trainer's process settings (``keep_freed_memory``): a horizon-sized array comes from the heap, not a
    mapping of its own, and the heap keeps it once freed, so the next update's arrays fault in no new pages."""
    try:
        default = malloc_state("default")
    except AssertionError as error:
        pytest.skip(f"no mallinfo2 here (glibc < 2.33): {error}")
    if default[0] < 1 << 22:
        pytest.skip(f"this allocator maps no 4 MiB block by default ({default})")
    mapped, heap = malloc_state("apply")
    assert mapped < 1 << 20                 # served from the heap (M_MMAP_THRESHOLD)
    assert heap >= 1 << 22                  # and kept there after the free (M_TRIM_THRESHOLD)
    assert default[1] < 1 << 20
