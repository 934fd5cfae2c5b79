"""Probe and identify (issue 25): the PRBS probe, the fit of the plant family to a record of packcool's own
plant (exact) and of an independent plant written here, refusals, and packcool-identify on a real bag."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from ros_util import CONFIG, REPO

from packcool_controller.classical import PIPolicy, ProbePolicy
from packcool_sim.config import load_plant
from packcool_sim.identify import FITTED, IdentificationError, Recording, identify, open_loop
from packcool_sim.plant import PlantParameters, Stepper, initial_state, sample_coefficients

NON_DEFAULT = dict(diffusion=0.015, resistance=2.6, inlet_temperature=-4.0, heat_rate=0.13, heat_offset=0.3,
                   heat_capacity=1.3, coolant_speed=0.8)


def probe_record(plant, episodes: int, steps: int, seed: int = 0) -> Recording:
    """``episodes`` probe runs of ``plant`` (anything with initial_state/advance/dt), as a bag would hold them."""
    probe, rng = ProbePolicy(plant.params.dt, seed=seed), np.random.default_rng(seed)
    us, ws, sigmas = [], [], []
    for _ in range(episodes):
        u, w = plant.initial_state(sample_coefficients(rng, plant.params)[None])
        probe.reset(1)
        path_u, path_w, path_sigma = [u[0]], [w[0]], []
        for _ in range(steps):
            sigma = probe(u, w)
            result = plant.advance(u, w, sigma)
            u, w = result.u, result.w
            path_u.append(u[0]), path_w.append(w[0]), path_sigma.append(sigma[0])
        us.append(np.array(path_u)), ws.append(np.array(path_w)), sigmas.append(np.array(path_sigma))
    return Recording(us, ws, sigmas, plant.params.dt)


class CellPlant:
    """An independent plant written from the contract, not packcool's scheme: 12 lumped cells at the cell
    centres, RK4 with 4 sub-steps, per-cell resistances, a heat offset, C != 1, v != 1, dt 0.05; the coolant
    moves cell to cell (upwind), the first cell fed at U."""

    cells, dt = 12, 0.05
    resistance = np.linspace(1.6, 2.4, 12)
    capacity, speed, offset, rate, conductance, inlet = 1.4, 0.7, 0.2, 0.12, 0.3, -4.5

    def __init__(self) -> None:
        self.params = PlantParameters(nx=self.cells, dt=self.dt, episode_steps=200)
        self.x = (np.arange(self.cells) + 0.5) / self.cells

    def initial_state(self, coefficients: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        modes = np.cos(np.pi * np.arange(coefficients.shape[-1])[:, None] * self.x[None])
        u = coefficients @ modes
        return u, np.full_like(u, self.inlet)

    def rates(self, u, w, sigma):
        left = np.concatenate([u[:, :1], u[:, :-1]], axis=1)
        right = np.concatenate([u[:, 1:], u[:, -1:]], axis=1)
        upstream = np.concatenate([np.full((len(w), 1), self.inlet), w[:, :-1]], axis=1)
        exchange = (w - u) / self.resistance
        u_dot = (self.conductance * (left - 2 * u + right) + self.offset + np.exp(self.rate * u) + exchange) / self.capacity
        return u_dot, -self.speed * sigma[:, None] * self.cells * (w - upstream) - exchange

    def advance(self, u, w, sigma):
        h = self.dt / 4
        for _ in range(4):
            k1 = self.rates(u, w, sigma)
            k2 = self.rates(u + h / 2 * k1[0], w + h / 2 * k1[1], sigma)
            k3 = self.rates(u + h / 2 * k2[0], w + h / 2 * k2[1], sigma)
            k4 = self.rates(u + h * k3[0], w + h * k3[1], sigma)
            u = u + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            w = w + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        return SimpleNamespace(u=u, w=w)


def relative_open_loop_error(plant: PlantParameters, recording: Recording) -> float:
    measured = np.concatenate(recording.u)
    error = np.concatenate(open_loop(plant, recording)) - measured
    return float(np.sqrt(np.mean(error**2)) / np.sqrt(np.mean((measured - measured.mean()) ** 2)))


def test_probe_excites_around_pi_within_bounds_and_repeats_for_a_seed():
    params = PlantParameters()
    stepper, probe, pi = Stepper(params), ProbePolicy(params.dt, seed=4), PIPolicy(params.dt)
    u, w = initial_state(sample_coefficients(np.random.default_rng(0), params, 2), params)
    probe.reset(2)
    pi.reset(2)
    sigmas, means = [], []
    for _ in range(1000):
        sigma = probe(u, w)
        reference = pi(u, w)
        excited = np.abs(np.mean(u, axis=1)) <= probe.limit
        centre = np.clip(reference, probe.amplitude, 1 - probe.amplitude)
        assert np.allclose(np.abs(sigma - centre)[excited], probe.amplitude)       # +-A about PI, even saturated
        assert np.allclose(sigma[~excited], reference[~excited])
        sigmas.append(sigma)
        result = stepper.advance(u, w, sigma)
        u, w = result.u, result.w
        means.append(np.mean(u, axis=1))
    sigmas = np.array(sigmas)
    flips = np.count_nonzero(np.diff(np.sign(sigmas - np.clip(sigmas.mean(0), 0.3, 0.7)), axis=0))
    assert flips >= 10 and 0.0 <= sigmas.min() and sigmas.max() <= 1.0
    assert np.max(np.abs(means[200:])) < 2.0                   # bounded: PI brings the pack back
    again = ProbePolicy(params.dt, seed=4)
    again.reset(2)
    u, w = initial_state(sample_coefficients(np.random.default_rng(0), params, 2), params)
    assert np.array_equal(again(u, w), sigmas[0])


@pytest.mark.parametrize("heat,inlet", [("exp", "exact"), ("linear", "upwind")])
def test_identify_recovers_a_packcool_plant_with_non_default_parameters(heat, inlet):
    truth = PlantParameters(nx=31, dt=0.02, episode_steps=300, heat_generation=heat, inlet=inlet,
                            **(NON_DEFAULT | ({"heat_offset": 1.3} if heat == "linear" else {})))
    recording = probe_record(Stepper(truth), episodes=2, steps=300)
    result = identify(recording)
    assert (result.plant.heat_generation, result.plant.inlet) == (heat, inlet)
    for name in FITTED:
        assert getattr(result.plant, name) == pytest.approx(getattr(truth, name), rel=1e-4), name
    assert result.one_step_relative < 1e-6 and result.open_loop_relative < 1e-6
    assert (result.plant.nx, result.plant.dt, result.plant.episode_steps) == (31, 0.02, 300)


def test_identify_an_independent_plant_predicts_it_far_better_than_the_default_plant():
    plant = CellPlant()
    recording = probe_record(plant, episodes=3, steps=200, seed=1)
    result = identify(recording)
    default = PlantParameters.from_dict(PlantParameters().to_dict() | {"nx": 12, "dt": 0.05}, stepper_limit=False)
    assert result.plant.inlet == "upwind"                        # its first cell is fed at U, not pinned to it
    assert result.open_loop_relative < 0.25
    assert result.open_loop_relative < 0.3 * relative_open_loop_error(default, recording)
    assert result.plant.inlet_temperature == pytest.approx(plant.inlet, rel=0.05)
    assert result.plant.coolant_speed == pytest.approx(plant.speed, rel=0.1)
    assert all(np.isfinite(result.standard_error[name]) for name in FITTED)
    assert any("open-loop prediction error" in line for line in result.lines())


def test_identify_refuses_records_that_identify_nothing():
    params = PlantParameters(nx=21, dt=0.02)
    stepper = Stepper(params)
    u, w = initial_state(sample_coefficients(np.random.default_rng(0), params), params)
    path_u, path_w = [u], [w]
    for _ in range(300):
        result = stepper.advance(path_u[-1], path_w[-1], np.array([0.4]))
        path_u.append(result.u[0]), path_w.append(result.w[0])
    with pytest.raises(IdentificationError, match="sigma hardly varies"):
        identify(Recording([np.array(path_u)], [np.array(path_w)], [np.full(300, 0.4)], params.dt))
    with pytest.raises(IdentificationError, match="recorded steps"):
        Recording([np.array(path_u[:20])], [np.array(path_w[:20])], [np.linspace(0, 1, 19)], params.dt)
    broken = np.array(path_u)
    broken[5, 3] = np.nan
    with pytest.raises(IdentificationError, match="non-finite"):
        Recording([broken], [np.array(path_w)], [np.linspace(0, 1, 300)], params.dt)
    with pytest.raises(IdentificationError, match="no episode"):
        Recording([], [], [], params.dt)


@pytest.mark.ros
def test_probe_run_over_ros_then_packcool_identify_recovers_the_plant(tmp_path):
    """policy:=probe against packcool's sim with non-default parameters, recorded by run_system; the bag
    identified by the console script: every parameter within 5% (exact here), a plant file packcool reads."""
    config = tmp_path / "config"
    config.mkdir()
    for source in CONFIG.glob("*.yaml"):
        (config / source.name).write_text(source.read_text())
    document = yaml.safe_load((CONFIG / "plant.yaml").read_text())
    document["/**"]["ros__parameters"]["plant"].update(NON_DEFAULT, nx=41, dt=0.02, episode_steps=250)
    (config / "plant.yaml").write_text(yaml.safe_dump(document))
    run = subprocess.run([sys.executable, "run_system.py", "--policy", "probe", "--episodes", "2", "--figures", "0",
                          "--config", str(config), "--namespace", "/probe", "--out", str(tmp_path / "runs"),
                          "--timeout", "200"], cwd=REPO, capture_output=True, text=True, timeout=260)
    assert run.returncode == 0 and "(probe)" in run.stdout, run.stdout + run.stderr
    (bag,) = (tmp_path / "runs").glob("*/bag")
    script = Path(sys.executable).with_name("packcool-identify")
    result = subprocess.run([str(script), str(bag), "--out", str(tmp_path / "plant.yaml")], capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0 and result.stderr == "", result.stderr
    fitted = load_plant(tmp_path / "plant.yaml", stepper_limit=False)
    truth = load_plant(config / "plant.yaml")
    for name in FITTED:
        assert getattr(fitted, name) == pytest.approx(getattr(truth, name), rel=0.05), name
    assert (fitted.nx, fitted.dt, fitted.episode_steps) == (41, 0.02, 250)
    assert "open-loop prediction error" in result.stdout and (tmp_path / "identify.png").stat().st_size > 10_000
    for arguments, fragment in (([str(tmp_path / "nothing")], "error:"),
                                ([str(bag), "--base", str(tmp_path / "missing.yaml")], "not found")):
        refused = subprocess.run([str(script), *arguments], capture_output=True, text=True, timeout=60)
        assert refused.returncode == 1 and fragment in refused.stderr and "Traceback" not in refused.stderr


def test_a_bag_with_gaps_and_two_grids_keeps_its_episode_length_and_says_what_it_left_out(capsys):
    from packcool_bag.identify import main, recording_from_episodes
    from packcool_bag.reader import Episode

    params = PlantParameters(nx=21, dt=0.02)
    record = probe_record(Stepper(params), episodes=1, steps=200)
    kept = np.flatnonzero(np.arange(201) % 10 != 5)             # every step 5, 15, ... lost
    gapped = Episode(topic="/pack/state", episode=0, step=kept, t=kept * params.dt, x=params.x, u=record.u[0][kept],
                     w=record.w[0][kept], sigma=record.sigma[0][kept[1:] - 1], reward=np.zeros(len(kept) - 1),
                     fail_safe=np.zeros(len(kept) - 1, dtype=bool), terminated=False, truncated=True)
    other = Episode(topic="/pack/state", episode=1, step=np.arange(3), t=np.arange(3) * params.dt,
                    x=np.linspace(0, 1, 31), u=np.zeros((3, 31)), w=np.zeros((3, 31)), sigma=np.zeros(2),
                    reward=np.zeros(2), fail_safe=np.zeros(2, dtype=bool), terminated=False, truncated=False)
    recording = recording_from_episodes([gapped, other])
    assert recording.episode_steps == 200 and recording.nx == 21 and len(recording.u) == 21
    assert all(np.all(np.diff(run, axis=0) != 0) for run in recording.u)
    assert "1 episode(s) on another grid" in capsys.readouterr().err
    with pytest.raises(SystemExit) as refused:
        main(["no_bag", "--figure", "figure.txt"])
    assert refused.value.code == 2 and "--figure must name a .png or .pdf file" in capsys.readouterr().err
