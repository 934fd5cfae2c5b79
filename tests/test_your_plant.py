"""Your plant, your controller, end to end over DDS (issue 25 point 4): a plant node written here (12 lumped
cells, RK4, per-cell resistances, a heat offset, C 1.4, v 0.7, dt 0.05: not packcool's scheme, and it
reports none of its parameters) is probed and recorded, the bag identified, controllers designed on the
model, and the designed one deployed in lockstep against packcool's PI and a thermostat on mean u
(hysteresis +-0.25) from the same three initial conditions."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from rclpy.executors import SingleThreadedExecutor
from ros_util import Processes, node_command
from test_deploy import PlantNode, controller_command, run_until
from test_identify import CellPlant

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
        assert run_until(executor, lambda: episode.done, 120), (seed, episode.steps)
        done.append(episode)
    return done


def controlled_by(processes: Processes, node: PlantNode, executor: SingleThreadedExecutor, name: str,
                  command: list[str], seeds: tuple[int, ...]) -> list:
    """Start a controller, run the episodes, stop it and wait until its publisher is gone."""
    processes.start(name, command)
    assert run_until(executor, node.listened, 90), processes.log(name)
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
                               str(design_dir), "--ics", "6", "--optimum-ics", "0", "--controllers", "pi-tuned",
                               "thermostat", "hjb-greedy"], capture_output=True, text=True, timeout=600)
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
