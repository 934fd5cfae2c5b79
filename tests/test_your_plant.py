"""Your plant, your controller, end to end over DDS (issue 25 point 4): a plant node written here (12 lumped
cells, RK4, per-cell resistances, a heat offset, C 1.4, v 0.7, dt 0.05: not packcool's scheme, and it
reports none of its parameters) is probed and recorded, the bag identified, controllers designed on the
model, and the designed one deployed in lockstep against packcool's PI and a thermostat on mean u
(hysteresis +-0.25) from the same three initial conditions."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from rclpy.executors import SingleThreadedExecutor
from ros_util import Processes, node_command
from test_deploy import LOCKSTEP_DEADLINE, STARTUP_DEADLINE, PlantNode, controller_command, run_until
from test_identify import CellPlant

from packcool_controller.checkpoint import load_checkpoint

pytestmark = pytest.mark.ros

PROBE_SEEDS = (100, 101, 102)       # the record the model is identified from
DEPLOY_SEEDS = (0, 1, 2)            # never seen by identification or design
BIN = Path(sys.executable).parent


class CellShell:
    """The cell plant as the plant node drives it: 1-D arrays, its own ICs, its own cost; reports nothing."""

    name, nx, dt, steps = "cells-rk4", 12, 0.05, 200
    dx = 1.0 / 12
    x0 = dx / 2.0

    def __init__(self) -> None:
        self.model = CellPlant()

    def initial(self, seed: int) -> tuple[np.ndarray, np.ndarray]:
        u, w = self.model.initial_state(np.random.default_rng(seed).uniform(-2.0, 2.0, (1, 10)))
        return u[0], w[0]

    def step(self, u: np.ndarray, w: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
        result = self.model.advance(u[None], w[None], np.array([sigma]))
        return result.u[0], result.w[0]

    def reward(self, u: np.ndarray) -> float:
        return -self.dx * float(np.sum(u * u))

    def reported(self) -> list[float]:
        return []


@pytest.fixture
def cell_node(tmp_path):
    rclpy.init()
    node = PlantNode("/your_plant", CellShell())
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    yield node, executor
    executor.remove_node(node)
    node.destroy_node()
    rclpy.try_shutdown()


def episodes(node: PlantNode, executor: SingleThreadedExecutor, seeds: tuple[int, ...]) -> list:
    """One lockstep episode per seed, each to its end."""
    done = []
    for seed in seeds:
        episode = node.start(seed, realtime=False)
        assert run_until(executor, lambda: episode.done, LOCKSTEP_DEADLINE), (seed, episode.steps)
        done.append(episode)
    return done


def controlled_by(processes: Processes, node: PlantNode, executor: SingleThreadedExecutor, name: str,
                  command: list[str], seeds: tuple[int, ...]) -> list:
    """Start a controller, run the episodes, stop it and wait until its publisher is gone."""
    processes.start(name, command)
    assert run_until(executor, node.listened, STARTUP_DEADLINE), processes.log(name)
    result = episodes(node, executor, seeds)
    assert processes.stop(name) == 0, processes.log(name)
    assert run_until(executor, lambda: node.command_subscription.get_publisher_count() == 0, 30)
    assert "Traceback" not in processes.log(name)
    return result


def test_probe_identify_design_deploy_beats_pi_and_a_thermostat(cell_node, processes, tmp_path):
    node, executor = cell_node
    bag = tmp_path / "probe_bag"
    processes.start("recorder", node_command("packcool_bag.recorder_node", "/your_plant", f"bag_path:={bag}"))
    probe = controller_command("/your_plant", "policy:=probe")
    processes.start("probe", probe)
    assert run_until(executor, lambda: node.listened() and node.state_publisher.get_subscription_count() >= 2,
                     90), processes.log("probe") + processes.log("recorder")
    probed = episodes(node, executor, PROBE_SEEDS)
    assert all(e.fail_safe_steps == [] and e.steps == CellShell.steps for e in probed)
    assert processes.stop("probe") == 0 and processes.stop("recorder") == 0, processes.log("recorder")
    assert run_until(executor, lambda: node.command_subscription.get_publisher_count() == 0, 30)

    identified = subprocess.run([str(BIN / "packcool-identify"), str(bag), "--out", str(tmp_path / "plant.yaml")],
                                capture_output=True, text=True, timeout=300)
    assert identified.returncode == 0, identified.stdout + identified.stderr
    assert "inlet                    upwind" in identified.stdout, identified.stdout
    design_dir = tmp_path / "design"
    designed = subprocess.run([str(BIN / "packcool-design"), "--plant", str(tmp_path / "plant.yaml"), "--out",
                               str(design_dir), "--ics", "6", "--optimum-ics", "0", "--minutes", "0", "--controllers",
                               "pi-tuned", "thermostat", "hjb-greedy"], capture_output=True, text=True, timeout=600)
    assert designed.returncode == 0, designed.stdout + designed.stderr
    parameters = yaml.safe_load((design_dir / "controller.yaml").read_text())["/**"]["ros__parameters"]
    assert parameters["plant"]["nx"] == 12 and parameters["plant"]["dt"] == pytest.approx(0.05)
    print(designed.stdout)

    base = [sys.executable, "-m", "packcool_controller.controller_node", "--ros-args", "-r", "__ns:=/your_plant"]
    scores = {}
    for label, command in (("designed", base + ["--params-file", str(design_dir / "controller.yaml")]),
                           ("pi", controller_command("/your_plant", "policy:=pi")),
                           ("thermostat", controller_command("/your_plant", "policy:=bang-bang",
                                                             "bang_bang_band:=0.25"))):
        run = controlled_by(processes, node, executor, label, command, DEPLOY_SEEDS)
        assert all(e.fail_safe_steps == [] and e.rejected == 0 and e.steps == CellShell.steps for e in run), label
        scores[label] = float(np.mean([e.reward for e in run]))
    print(f"on the cell plant, mean reward over seeds {DEPLOY_SEEDS}: " +
          ", ".join(f"{label} {value:.2f}" for label, value in scores.items()) + f" ({parameters['policy']})")
    assert scores["designed"] > scores["pi"] and scores["designed"] > scores["thermostat"]


class SmallerShell(CellShell):
    """The cell plant with 8 cells: a grid that changes in the middle of a training run."""

    nx = 8
    dx = 1.0 / 8
    x0 = dx / 2.0

    def initial(self, seed: int) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(self.nx), np.full(self.nx, -1.0)


class DivergingShell(CellShell):
    """The cell plant whose temperatures turn to NaN after 50 steps: a plant whose own numerics blew up."""

    def __init__(self) -> None:
        super().__init__()
        self.steps_taken = 0

    def step(self, u: np.ndarray, w: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
        u, w = super().step(u, w, sigma)
        self.steps_taken += 1
        return (np.full_like(u, np.nan) if self.steps_taken > 50 else u), w


def trainer_command(out: Path, *parameters: str) -> list[str]:
    """The trainer node on the cell plant's namespace: PPO, 2 updates of 256 steps, a checkpoint after each."""
    return node_command("packcool_trainer.trainer_node", "/your_plant", "algorithm:=ppo", "steps:=512",
                        "horizon:=256", "checkpoint_interval:=1", "tensorboard:=false", "seed:=3", f"out:={out}",
                        *parameters, node_file="trainer.yaml")


def test_the_trainer_trains_on_a_foreign_plant_from_its_states(cell_node, processes, tmp_path):
    """Training over ROS on the cell plant (12 cells centred at (i + 1/2) / 12, dt 0.05, no parameters
    reported; the trainer is configured with the default 101-node plant): the grid and dt come from the
    states, the states are resampled as the controller resamples them, every episode starts with a reset that
    asks for the trainer's command timeout, and validation is labelled as scored on a model of the plant."""
    node, executor = cell_node
    node.serve_reset()
    out = tmp_path / "training"
    trainer = processes.start("trainer", trainer_command(out))
    assert run_until(executor, lambda: trainer.poll() is not None, 600), processes.log("trainer")
    log = processes.log("trainer")
    assert trainer.returncode == 0 and "Traceback" not in log, log
    assert ("training on plant 'cells-rk4' (its 12 nodes on [0.0416667, 0.958333] resampled onto 101 on [0, 1], "
            "dt 0.05); the plant reports no parameters") in log, log
    label = "model of plant 'cells-rk4' (packcool's PDE with the plant.* parameters: it reports none)"
    assert f"validation scores on the {label}, not on the plant itself" in log
    rows = list(csv.DictReader((out / "validation.csv").open()))
    assert len(rows) == 2 and all(row["scored_on"] == label for row in rows)
    trained = load_checkpoint(out / "final.pt")
    assert trained.plant.nx == 101 and trained.plant.dt == pytest.approx(0.05)
    assert trained.steps == 512
    # 512 steps of 200-step episodes: the first reset (seed 3) and one after each of the 2 episodes that ended
    assert [seed for seed, _ in node.reset_requests] == [3, -1, -1]
    assert all(timeout == 300.0 for _, timeout in node.reset_requests)
    assert all(e.fail_safe_steps == [] and e.steps == CellShell.steps for e in node.finished_episodes)


def trainer_error(cell_node, processes: Processes, out: Path, returncode: int, shells: dict | None = None) -> str:
    """Run the trainer on the cell plant (``shells``: reset number -> plant shell from then on) until it exits
    with ``returncode``, without a traceback; its one `error:` line."""
    node, executor = cell_node
    node.serve_reset()
    node.shell_at_reset.update(shells or {})
    trainer = processes.start("trainer", trainer_command(out))
    assert run_until(executor, lambda: trainer.poll() is not None, 600), processes.log("trainer")
    log = processes.log("trainer")
    assert trainer.returncode == returncode and "Traceback" not in log, log
    (line,) = [line for line in log.splitlines() if line.startswith("error:")]
    return line


def test_a_plant_whose_grid_changes_stops_the_trainer_with_one_line(cell_node, processes, tmp_path):
    """The plant's second episode has 8 cells, not 12: one `error: trainer:` line naming both, exit 1."""
    line = trainer_error(cell_node, processes, tmp_path / "training", 1, {1: SmallerShell()})
    assert line.startswith("error: trainer: /your_plant episode 1 step 0: u 8 and w 8 nodes") and \
        "its first state had 12 nodes" in line, line


def test_a_plant_that_publishes_nan_stops_the_trainer_with_one_line(cell_node, processes, tmp_path):
    """From step 51 of its first episode the plant's u is NaN: one `error: trainer:` line naming the state, exit 1
    (was a traceback from the env's finite-action check)."""
    line = trainer_error(cell_node, processes, tmp_path / "training", 1, {0: DivergingShell()})
    assert line.startswith("error: trainer: /your_plant episode 0 step 51: the state holds NaN or inf"), line


def test_an_unwritable_out_is_refused_before_the_trainer_touches_the_plant(cell_node, processes, tmp_path):
    """out under a regular file: one `error:` line, exit 2, and no reset was asked of the plant."""
    (tmp_path / "afile").write_text("not a folder")
    line = trainer_error(cell_node, processes, tmp_path / "afile" / "training", 2)
    assert "cannot write the run folder there: Not a directory" in line, line
    assert cell_node[0].reset_requests == []
