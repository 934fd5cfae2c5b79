"""The optimality reference and MPC: adjoint gradients, optimiser, MPC against PI, CLIs and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from packcool_controller import evaluate, optimal
from packcool_controller.classical import PIPolicy
from packcool_controller.evaluate import evaluate_policy
from packcool_controller.initial_conditions import load_initial_conditions
from packcool_controller.mpc import MPCPolicy
from packcool_controller.optimal import OptimalOptions, optimal_control
from packcool_controller.options import ControllerOptions
from packcool_controller.policies import make_policy
from packcool_sim.plant import PlantParameters, initial_state, rollout


@pytest.fixture(scope="module")
def public_ics(data_dir):
    return load_initial_conditions(data_dir / "ics_public.npz")


def central_difference(function, x: np.ndarray, index: tuple, step: float = 1e-6) -> np.ndarray:
    plus, minus = x.copy(), x.copy()
    plus[index] += step
    minus[index] -= step
    return (function(plus) - function(minus)) / (2 * step)


@pytest.mark.parametrize("inlet", ["exact", "reference"])
def test_adjoint_gradient_matches_finite_differences(public_ics, inlet):
    params = PlantParameters(inlet=inlet)
    u0, w0 = initial_state(public_ics[:2], params)
    sigma = np.random.default_rng(0).uniform(0.2, 0.8, (2, 40))   # away from the exact inlet's kink at 0
    exact = rollout(u0, w0, sigma, params, discount=0.99)
    for step in (0, 17, 39):
        numeric = central_difference(lambda s: rollout(u0, w0, s, params, 0.99, gradient=False).cost, sigma,
                                     (slice(None), step))
        np.testing.assert_allclose(exact.grad_sigma[:, step], numeric, rtol=1e-5, atol=1e-7)
    for node in (0, 50, 100):
        numeric_u = central_difference(lambda u: rollout(u, w0, sigma, params, 0.99, gradient=False).cost, u0,
                                       (slice(None), node))
        numeric_w = central_difference(lambda w: rollout(u0, w, sigma, params, 0.99, gradient=False).cost, w0,
                                       (slice(None), node))
        np.testing.assert_allclose(exact.costate[:, node], numeric_u, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(exact.costate[:, params.nx + node], numeric_w, rtol=1e-5, atol=1e-7)


def test_rollout_cost_is_minus_the_evaluated_reward(public_ics):
    params = PlantParameters(episode_steps=200)
    u0, w0 = initial_state(public_ics[:3], params)
    constant = make_policy("constant", params, options=ControllerOptions(constant_sigma=0.3))
    scored = evaluate_policy(constant, public_ics[:3], params)
    np.testing.assert_allclose(-rollout(u0, w0, np.full((3, 200), 0.3), params, gradient=False).cost,
                               scored.per_ic, rtol=1e-12)


def test_optimum_beats_pi_and_is_cached(public_ics, tmp_path):
    params = PlantParameters(episode_steps=200)
    options = OptimalOptions(max_iterations=100, polish_iterations=50)
    first = optimal_control(public_ics[:2], params, options, tmp_path, progress=False)
    assert len(list(tmp_path.glob("*.npz"))) == 2
    second = optimal_control(public_ics[:2], params, options, tmp_path, progress=False)
    np.testing.assert_array_equal(first.per_ic, second.per_ic)
    pi = evaluate_policy(PIPolicy(params.dt), public_ics[:2], params)
    assert np.all(first.per_ic >= pi.per_ic - 1e-9 * np.abs(pi.per_ic)) and first.mean > pi.mean
    u0, w0 = initial_state(public_ics[:2], params)
    np.testing.assert_allclose(-rollout(u0, w0, first.sigma, params, gradient=False).cost, first.per_ic, rtol=1e-12)


def test_a_controller_schedule_tightens_the_optimum_and_is_cached(public_ics, tmp_path):
    """The optimiser is local: a better schedule from elsewhere (a controller's closed loop; here a stronger
    optimiser's) as one more start and candidate gives an optimum never below it, here above the weak
    optimiser's own (2 iterations, no polish)."""
    params = PlantParameters(episode_steps=200)
    weak = OptimalOptions(max_iterations=2, polish=False)
    better = optimal_control(public_ics[1:3], params, OptimalOptions(max_iterations=100, polish_iterations=50), None,
                             progress=False)
    plain = optimal_control(public_ics[1:3], params, weak, tmp_path, progress=False)
    tightened = optimal_control(public_ics[1:3], params, weak, tmp_path, progress=False, starts=better.sigma)
    assert np.any(plain.per_ic < better.per_ic)            # the weak optimiser alone falls below the other schedule
    assert np.all(tightened.per_ic >= np.maximum(plain.per_ic, better.per_ic) - 1e-9 * np.abs(better.per_ic))
    u0, w0 = initial_state(public_ics[1:3], params)
    np.testing.assert_allclose(-rollout(u0, w0, tightened.sigma, params, gradient=False).cost, tightened.per_ic,
                               rtol=1e-12)
    assert len(list(tmp_path.glob("*-from-*.npz"))) == 2 and len(list(tmp_path.glob("*.npz"))) == 4
    again = optimal_control(public_ics[1:3], params, weak, tmp_path, progress=False, starts=better.sigma)
    np.testing.assert_array_equal(again.per_ic, tightened.per_ic)
    with pytest.raises(ValueError, match="one schedule per IC"):
        optimal_control(public_ics[1:3], params, weak, tmp_path, progress=False, starts=better.sigma[:, :100])
    with pytest.raises(ValueError, match="finite"):
        optimal_control(public_ics[1:3], params, weak, tmp_path, progress=False, starts=better.sigma * np.nan)
    optimal_control(public_ics[1:3], params, weak, tmp_path, progress=False, starts=np.full_like(better.sigma, 0.3))
    assert len(list(tmp_path.glob("*-from-*.npz"))) == 4                # another start, another file
    for path in tmp_path.glob("*-from-*.npz"):                         # the cache is read: a planted reward is taken
        with np.load(path) as cached:
            sigma = cached["sigma"]
        np.savez(path, sigma=sigma, reward=0.0)
    planted = optimal_control(public_ics[1:3], params, weak, tmp_path, progress=False, starts=better.sigma)
    np.testing.assert_array_equal(planted.per_ic, [0.0, 0.0])


def test_a_refined_start_improves_on_it_and_a_bad_cache_or_start_is_survived(public_ics, tmp_path, capsys):
    params = PlantParameters(episode_steps=200)
    options = OptimalOptions(max_iterations=20, polish=False)
    constant = np.full(200, 0.5)
    u0, w0 = initial_state(public_ics[1], params)
    sigma, reward = optimal.refine_from(public_ics[1], params, constant, options)
    assert reward > -rollout(u0[None], w0[None], constant[None], params, gradient=False).cost[0] + 1.0
    first = optimal_control(public_ics[1:2], params, options, tmp_path, progress=False, starts=constant[None])
    for path in tmp_path.glob("*.npz"):
        path.write_bytes(path.read_bytes()[:100])                      # cut short: computed again, with a warning
    again = optimal_control(public_ics[1:2], params, options, tmp_path, progress=False, starts=constant[None])
    assert "unreadable cached optimum" in capsys.readouterr().err
    np.testing.assert_array_equal(first.per_ic, again.per_ic)
    hot = PlantParameters(episode_steps=300, heat_rate=0.35)           # finite on the plant, NaN on the optimiser's
    coefficients = np.zeros(hot.fourier_modes)                          # model (its reference inlet): no crash
    coefficients[:2] = 2.0
    sigma, reward = optimal.refine_from(coefficients, hot, np.full(300, 0.0902), OptimalOptions(max_iterations=50))
    assert np.isfinite(reward) and np.all((0.0 <= sigma) & (sigma <= 1.0))
    hotter = PlantParameters(episode_steps=300, heat_rate=0.38)        # the constant start blows up (a NaN cost
    found = optimal_control(coefficients[None], hotter, OptimalOptions(max_iterations=50, polish_iterations=50),
                            None, progress=False)                      # once hid the P and PI starts' finite ones)
    assert np.isfinite(found.per_ic[0])


def test_mpc_beats_pi_on_three_initial_conditions(public_ics):
    params = PlantParameters(episode_steps=300)
    pi = evaluate_policy(PIPolicy(params.dt), public_ics[:3], params)
    mpc = evaluate_policy(MPCPolicy(params, horizon=1.0, replan_interval=0.1, iterations=10), public_ics[:3], params)
    assert mpc.mean > pi.mean
    assert np.all(mpc.per_ic >= pi.per_ic - 1e-6 * np.abs(pi.per_ic))


def test_mpc_rejects_bad_options():
    params = PlantParameters()
    for options, fragment in [({"horizon": 0}, "mpc_horizon"), ({"replan_interval": 300}, "must not exceed"),
                              ({"iterations": 2.5}, "iterations"), ({"initial_sigma": 2.0}, "initial_sigma")]:
        with pytest.raises(ValueError, match=fragment):
            MPCPolicy(params, **options)
    for options, fragment in [({"mpc_horizon": 0}, "mpc_horizon"), ({"mpc_replan_interval": 300}, "must not exceed"),
                              ({"mpc_iterations": 2.5}, "mpc_iterations"), ({"constant_sigma": 2.0}, "constant_sigma")]:
        with pytest.raises(ValueError, match=fragment):
            ControllerOptions(**options)


def bad_ics_files(tmp_path):
    (tmp_path / "garbage.npz").write_bytes(b"not a zip file at all")
    np.savez(tmp_path / "no_key.npz", X=np.zeros((2, 10)))
    np.savez(tmp_path / "nan.npz", C=np.full((2, 10), np.nan))
    return [tmp_path / "missing.npz", tmp_path / "garbage.npz", tmp_path / "no_key.npz", tmp_path / "nan.npz"]


def test_optimal_cli_bad_ics_give_one_error_line(tmp_path, capsys):
    for path in bad_ics_files(tmp_path):
        assert optimal.main(["--ics", str(path), "--no-cache"]) == 2
        captured = capsys.readouterr()
        lines = captured.err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:") and str(path.name) in lines[0]
        assert captured.out == ""


def test_optimal_cli_json_and_evaluate_gap(public_ics, tmp_path, capsys):
    np.savez(tmp_path / "two.npz", C=public_ics[:2])
    config = tmp_path / "plant.yaml"
    config.write_text("/**:\n  ros__parameters:\n    plant:\n      episode_steps: 100\n")
    arguments = ["--ics", str(tmp_path / "two.npz"), "--config", str(config), "--json"]
    assert optimal.main(arguments + ["--cache-dir", str(tmp_path / "cache"), "--max-iterations", "50"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    report = json.loads(line)
    assert len(report["per_ic"]) == 2 and np.isclose(report["mean"], np.mean(report["per_ic"]))
    (tmp_path / "optimum.json").write_text(line)
    assert evaluate.main(["--policy", "pi", "--optimal-file", str(tmp_path / "optimum.json")] + arguments) == 0
    scored = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert np.isclose(scored["gap"], scored["mean"] / report["mean"] - 1.0) and scored["gap"] >= 0.0
    assert np.allclose(scored["per_ic_gap"], np.array(scored["per_ic"]) / np.array(report["per_ic"]) - 1.0)


def test_evaluate_bad_optimum_file_gives_one_error_line(public_ics, tmp_path, capsys):
    np.savez(tmp_path / "two.npz", C=public_ics[:2])
    (tmp_path / "three.json").write_text(json.dumps({"inlet": "exact", "mean": -1.0, "per_ic": [-1.0, -2.0, -3.0]}))
    (tmp_path / "reference.json").write_text(json.dumps({"inlet": "reference", "mean": -1.0, "per_ic": [-1.0, -2.0]}))
    (tmp_path / "text.json").write_text("hello")
    for name, fragment in [("missing.json", "not found"), ("three.json", "has 3 ICs"),
                           ("reference.json", "reference inlet"), ("text.json", "not a JSON optimum")]:
        code = evaluate.main(["--policy", "pi", "--ics", str(tmp_path / "two.npz"),
                              "--optimal-file", str(tmp_path / name)])
        lines = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and fragment in lines[0]


def test_costate_path_is_the_gradient_of_the_cost_to_go(public_ics):
    params, discount, t = PlantParameters(), 0.99, 20
    u0, w0 = initial_state(public_ics[:1], params)
    sigma = np.random.default_rng(2).uniform(0.1, 0.9, (1, 60))
    whole = rollout(u0, w0, sigma, params, discount, costate_path=True)
    tail = rollout(whole.u[:, t], whole.w[:, t], sigma[:, t:], params, discount)
    np.testing.assert_allclose(whole.costates[:, t] / discount**t, tail.costate, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(whole.costate, rollout(u0, w0, sigma, params, discount).costate, rtol=1e-12)


@pytest.mark.parametrize("heat,inlet", [("exp", "exact"), ("linear", "reference"), ("exp", "upwind")])
def test_adjoint_gradient_matches_finite_differences_for_a_family_member(public_ics, heat, inlet):
    """Every physical parameter away from its default: a parameter forgotten in the adjoint fails here."""
    from test_plant import FAMILY_MEMBER

    params = PlantParameters(**FAMILY_MEMBER, heat_generation=heat, inlet=inlet)
    u0, w0 = initial_state(public_ics[:2], params)
    w0 = w0 + np.linspace(0.0, 2.0, params.nx)
    sigma = np.random.default_rng(1).uniform(0.2, 0.8, (2, 30))

    def cost(s=sigma, u=u0, w=w0):
        return rollout(u, w, s, params, 0.99, gradient=False).cost

    exact = rollout(u0, w0, sigma, params, discount=0.99)
    for step in (0, 11, 29):
        numeric = central_difference(lambda s: cost(s=s), sigma, (slice(None), step))
        np.testing.assert_allclose(exact.grad_sigma[:, step], numeric, rtol=1e-5, atol=1e-7)
    for node in (0, 20, 40):
        numeric_u = central_difference(lambda u: cost(u=u), u0, (slice(None), node))
        numeric_w = central_difference(lambda w: cost(w=w), w0, (slice(None), node))
        np.testing.assert_allclose(exact.costate[:, node], numeric_u, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(exact.costate[:, params.nx + node], numeric_w, rtol=1e-5, atol=1e-7)
