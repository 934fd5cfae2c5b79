"""scripts/reproduce.py's resumability: a run counts as finished only when trained the steps asked."""

from __future__ import annotations

import importlib.util

from ros_util import REPO

from packcool_sim.plant import PlantParameters
from packcool_trainer.config import TrainConfig
from packcool_trainer.train import train


def load_reproduce():
    spec = importlib.util.spec_from_file_location("reproduce", REPO / "scripts" / "reproduce.py")
    reproduce = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(reproduce)
    return reproduce


def test_a_run_finished_at_fewer_steps_is_not_finished(tmp_path):
    reproduce = load_reproduce()
    config = TrainConfig(algorithm="ppo", steps=128, out=str(tmp_path), horizon=128, n_envs=4, epochs=1,
                         tensorboard=False, validation=False, critic_process=False)      # no second process to start
    assert not reproduce.finished(tmp_path, 128)
    train(config, PlantParameters(episode_steps=50), progress=False)
    assert reproduce.finished(tmp_path, 128)
    assert not reproduce.finished(tmp_path, 256)          # 3M asked of a 1M run: not done
    (tmp_path / "final.pt").write_bytes(b"truncated")
    assert not reproduce.finished(tmp_path, 128)


def test_only_the_full_protocol_writes_the_published_figures(tmp_path):
    """A smoke run (fewer steps or seeds) must not replace docs/'s figures: it draws into OUT/figures."""
    folder = load_reproduce().figures_folder
    assert folder(None, tmp_path, False, 1_000_000, 5) == REPO / "docs"
    assert folder(None, tmp_path, True, 2048, 1) == REPO / "docs"                  # --recipe shipped
    assert folder(None, tmp_path, False, 2048, 1) == tmp_path / "figures"
    assert folder(None, tmp_path, False, 1_000_000, 3) == tmp_path / "figures"
    assert folder(tmp_path / "mine", tmp_path, False, 2048, 1) == tmp_path / "mine"
