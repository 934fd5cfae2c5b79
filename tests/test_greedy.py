"""The shipped HJB-greedy controller and the DAgger module that trains it."""

from __future__ import annotations

import numpy as np
import pytest

from packcool_controller.checkpoint import load_for_policy, pretrained_path
from packcool_controller.evaluate import evaluate_policy
from packcool_controller.initial_conditions import load_initial_conditions
from packcool_controller.policies import make_policy
from packcool_sim.plant import PlantParameters


def test_shipped_hjb_greedy_beats_pi_on_ics_public(data_dir):
    """The greedy law on the shipped critic beats PI on ics_public (both scored here, nothing hard-coded)
    and cools the hot IC (ic 1: mean u 1.9 at t = 0) at once."""
    params = PlantParameters()
    ics = load_initial_conditions(data_dir / "ics_public.npz")
    greedy = evaluate_policy(make_policy("hjb-greedy", params), ics, params, keep_sigma=True)
    pi = evaluate_policy(make_policy("pi", params), ics, params)
    assert greedy.mean > pi.mean
    assert np.all(greedy.bounded)
    assert greedy.sigma[1, :20].mean() > 0.5


def test_shipped_hjb_greedy_critic_is_small_plant_aware_and_has_no_actor():
    """What ships for hjb-greedy: the plant-aware 2 x 128 critic alone, no optimiser state."""
    from packcool_controller.networks import PLANT_INPUTS

    checkpoint = load_for_policy(None, "hjb-greedy")
    assert checkpoint.actor is None and checkpoint.hidden == [128, 128] and checkpoint.plant_inputs == PLANT_INPUTS
    assert pretrained_path("hjb-greedy").stat().st_size < 400_000


def test_dagger_labeller_prefers_cooling_a_hot_pack():
    """The labeller's search says cool for a hot pack with warm coolant and wait for a cold one."""
    from packcool_trainer.greedy_dagger import Options, label

    params = PlantParameters()
    hot, cold = np.full((1, params.nx), 2.0), np.full((1, params.nx), -1.0)
    decision, gap = label(np.concatenate([hot, cold]), np.concatenate([hot, cold]), params, Options())
    assert decision.tolist() == [1.0, 0.0] and gap[0] > 0.0 > gap[1]


def test_dagger_keeps_no_state_past_a_blow_up_and_labels_none_whose_search_blows_up():
    """On a plant that runs away without cooling (an identified one may), collection stops keeping an episode's
    states at its blow-up and gives it no value target; the labeller leaves a state unlabelled (NaN gap) when a
    branch blows up, with the PI tail too, instead of raising on PI's NaN."""
    from packcool_trainer.greedy_dagger import Options, collect, label

    params = PlantParameters(nx=12, dt=0.05, episode_steps=100, heat_rate=0.3, heat_offset=0.5, blowup_limit=50.0)
    options = Options(episodes=8, search_episodes=0, value_steps=200)
    visited = collect(None, params, options, np.random.default_rng(1))
    assert np.abs(visited["u"]).max() <= params.blowup_limit and np.isfinite(visited["u"]).all()
    assert len(visited["u"]) < 8 * params.episode_steps // options.stride      # an episode blew up: cut there
    assert np.isfinite(visited["value"]).any() and np.all(np.isfinite(visited["value"]) | np.isnan(visited["value"]))
    runaway, cold = np.full((1, params.nx), 45.0), np.full((1, params.nx), -1.0)
    decision, gap = label(np.concatenate([runaway, cold]), np.concatenate([runaway, cold]), params,
                          Options(tail=20, tail_policy="pi"))
    assert np.isnan(gap[0]) and np.isfinite(gap[1]) and decision[1] == 0.0


def test_dagger_cli_writes_a_greedy_checkpoint_and_resumes(tmp_path, capsys):
    """One tiny round end to end: data cached per round, the critic in the one checkpoint format
    (hjb-vi, no actor) that --policy hjb-greedy runs; a second call finds the round done. The CLI runs
    in this process (main(argv)), on 100-step episodes (a plant file): the round's mechanics are those
    of the 1000-step ones."""
    import json

    from packcool_trainer.greedy_dagger import main

    plant = tmp_path / "plant.yaml"
    plant.write_text("/**:\n  ros__parameters:\n    plant:\n      episode_steps: 100\n")
    out = tmp_path / "run"
    command = ["--out", str(out), "--config", str(plant), "--rounds", "1", "--episodes", "2", "--search-episodes", "1",
               "--fit-steps", "5", "--value-steps", "10"]

    def run(arguments: list[str]) -> tuple[str, str]:
        assert main(arguments) == 0
        captured = capsys.readouterr()
        return captured.out, captured.err

    first_out, first_err = run(command)
    assert (out / "data" / "round-00.npz").is_file() and "greedy-dagger" in first_err
    checkpoint = load_for_policy(out / "best.pt", "hjb-greedy")
    assert checkpoint.actor is None and checkpoint.extra["greedy_dagger"]["round"] == 0
    assert checkpoint.plant.episode_steps == 100
    second_out, _ = run(command)
    assert json.loads(second_out.strip().splitlines()[-1])["seconds"] == pytest.approx(
        json.loads(first_out.strip().splitlines()[-1])["seconds"])
    changed = command[:command.index("--fit-steps") + 1] + ["6"] + command[command.index("--fit-steps") + 2:]
    _, third_err = run(changed)                                                  # resumed with another option
    assert "changed options: fit_steps 5 -> 6" in third_err
    stored = json.loads((out / "options.json").read_text())
    assert stored["fit_steps"] == 6 and stored["earlier"][0]["fit_steps"] == 5


def _small_plant() -> PlantParameters:
    return PlantParameters(nx=12, dt=0.05, episode_steps=100)


def test_a_batch_of_thermostats_runs_each_row_as_its_own_thermostat():
    """BangBangPolicy with a set point and band per row (how the tuner scores its grid in one batch) takes, row
    by row, the actions of the scalar thermostat of that row; a batch of another size or a 2-D set point is an
    error."""
    from packcool_controller.classical import BangBangPolicy, closed_loop
    from packcool_sim.plant import Stepper, initial_state, sample_coefficients

    params = _small_plant()
    coefficients = sample_coefficients(np.random.default_rng(3), params, 3)
    set_points, bands = np.array([-1.5, -1.0, -0.5]), np.array([0.1, 0.0, 0.5])
    batch = BangBangPolicy(set_points, bands)
    batch.reset(3)
    sigma, *_ = closed_loop(batch, Stepper(params), *initial_state(coefficients, params), params.episode_steps)
    for row in range(3):
        single = BangBangPolicy(set_points[row], bands[row])
        single.reset(1)
        alone, *_ = closed_loop(single, Stepper(params), *initial_state(coefficients[row:row + 1], params),
                                params.episode_steps)
        np.testing.assert_array_equal(sigma[row], alone[0])
    assert 0.0 < sigma.mean() < 1.0
    with pytest.raises(ValueError, match="band"):
        BangBangPolicy(set_points, np.array([0.1, -0.1, 0.0]))
    with pytest.raises(ValueError, match="a batch of 3 thermostats"):
        batch(np.zeros((5, params.nx)), np.zeros((5, params.nx)))
    with pytest.raises(ValueError, match="one per row"):
        BangBangPolicy(set_points.reshape(3, 1), 0.1)


def test_the_thermostat_tuner_picks_the_best_grid_point_and_one_that_blows_up_least():
    """tune_thermostat's one batch finds the point a loop of evaluate_policy over scalar thermostats finds (fewest
    blown-up ICs, then the most mean reward), on the small plant, with a heat offset, and on a plant where some
    ICs blow up under every thermostat (where scoring by reward alone prefers one that blows up early); no IC
    or no step is an error."""
    from packcool_controller.classical import THERMOSTAT_GRID, BangBangPolicy, tune_thermostat
    from packcool_controller.evaluate import evaluate_policy
    from packcool_controller.initial_conditions import tuning_coefficients
    from packcool_controller.options import DEFAULT_OPTIONS
    from packcool_sim.plant import Stepper

    runaway = PlantParameters(nx=12, dt=0.05, episode_steps=100, heat_rate=0.3, heat_offset=0.5, blowup_limit=5.0)
    for params, count in ((_small_plant(), 4), (PlantParameters(nx=12, dt=0.05, episode_steps=100, heat_rate=0.3,
                                                                heat_offset=0.5), 4), (runaway, 6)):
        coefficients = tuning_coefficients(params, count)
        points = [(DEFAULT_OPTIONS.bang_bang_set_point, DEFAULT_OPTIONS.bang_bang_band)]
        points += [(s, b) for s in THERMOSTAT_GRID[0] for b in THERMOSTAT_GRID[1]]
        scored = [evaluate_policy(BangBangPolicy(*point), coefficients, params) for point in points]
        keys = [(int(np.sum(~result.bounded)), -result.mean) for result in scored]
        best = points[keys.index(min(keys))]
        assert tune_thermostat(Stepper(params), coefficients, params.episode_steps) == pytest.approx(best)
        if params is runaway:
            by_reward = points[int(np.argmax([result.mean for result in scored]))]
            assert min(keys)[0] > 0 and by_reward != pytest.approx(best)
    with pytest.raises(ValueError, match="one IC or more"):
        tune_thermostat(Stepper(runaway), np.zeros((0, 4)), 10)
    with pytest.raises(ValueError, match="steps >= 1"):
        tune_thermostat(Stepper(runaway), tuning_coefficients(runaway, 2), 0)
