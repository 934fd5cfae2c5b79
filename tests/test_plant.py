"""The plant core: agreement with the authors' solver, convergence, physics, validation."""

from __future__ import annotations

import numpy as np
import pytest

from packcool_sim.config import ConfigError, load_plant, read_parameters
from packcool_sim.plant import (
    PlantConfigError,
    PlantParameters,
    Stepper,
    dynamics,
    initial_state,
    laplacian,
    reward,
)

# Documented difference between the exact inlet (default) and the authors' inlet row over 300 steps,
# max abs over the 4 ICs and the stored steps of the trimmed file (docs/plant-interface.md, "Inlet"): sequence -> (u, w).
# Over every step of the full golden file it is (8.72e-3, 2.14e-2) and (2.61e-2, 1.48e-1).
EXACT_INLET_DIFFERENCE = {"const_p1": (8.718e-03, 2.127e-02), "rand_seed7": (2.603e-02, 1.174e-01)}


def run_golden(golden, params: PlantParameters, action_index: int) -> tuple[np.ndarray, np.ndarray]:
    """Max abs error in u and w against the golden fields at the stored steps."""
    stepper = Stepper(params)
    u, w = initial_state(golden["C"], params)
    stored = {int(s): k for k, s in enumerate(golden["steps"])}
    error_u, error_w = np.zeros(4), np.zeros(4)
    for step in range(1, 301):
        sigma = np.full(4, (golden["actions"][action_index, step - 1] + 1.0) / 2.0)
        u, w, iterations = stepper.step(u, w, sigma)
        assert np.all(iterations > 0)
        if step in stored:
            k = stored[step]
            error_u = np.maximum(error_u, np.abs(u - golden["u"][:, action_index, k]).max(axis=1))
            error_w = np.maximum(error_w, np.abs(w - golden["w"][:, action_index, k]).max(axis=1))
    return error_u, error_w


@pytest.fixture(scope="module")
def golden(data_dir):
    with np.load(data_dir / "golden_public_trimmed.npz") as data:
        return {key: data[key] for key in data.files}


def test_initial_condition_matches_golden(golden):
    u, w = initial_state(golden["C"], PlantParameters())
    assert np.abs(u - golden["u"][:, 0, 0]).max() < 1e-13
    assert np.all(w == -5.0)


@pytest.mark.parametrize("action_index", [0, 1, 2])
def test_reference_inlet_matches_authors_solver(golden, action_index):
    error_u, error_w = run_golden(golden, PlantParameters(inlet="reference"), action_index)
    assert error_u.max() <= 1e-10 and error_w.max() <= 1e-10


def test_exact_inlet_matches_at_sigma_zero_and_differs_by_documented_amount(golden):
    params = PlantParameters()  # inlet = exact
    error_u, error_w = run_golden(golden, params, 0)
    assert error_u.max() <= 1e-10 and error_w.max() <= 1e-10
    for index, name in enumerate(golden["action_names"]):
        if name in EXACT_INLET_DIFFERENCE:
            error_u, error_w = run_golden(golden, params, index)
            expected_u, expected_w = EXACT_INLET_DIFFERENCE[str(name)]
            assert error_u.max() == pytest.approx(expected_u, rel=0.01)
            assert error_w.max() == pytest.approx(expected_w, rel=0.01)


def test_golden_reward_is_ours_without_dx(golden):
    params = PlantParameters(inlet="reference")
    stepper = Stepper(params)
    u, w = initial_state(golden["C"], params)
    for step in range(20):
        u, w, _ = stepper.step(u, w, np.full(4, (golden["actions"][2, step] + 1) / 2))
        assert np.allclose(reward(u, params) / params.dx, golden["reward_ref_nodx"][:, 2, step], rtol=1e-12)


def _solve(coefficients, nx: int, sigma: float, t_end: float = 3.0) -> np.ndarray:
    params = PlantParameters(nx=nx, dt=1.0 / (nx - 1))     # sigma dt / dx held fixed across grids
    stepper = Stepper(params)
    u, w = initial_state(coefficients, params)
    for _ in range(int(round(t_end / params.dt))):
        u, w, _ = stepper.step(u, w, sigma)
    return u


@pytest.mark.parametrize("sigma,order", [(0.0, 2.0), (1.0, 2.0), (0.5, 1.0)])
def test_convergence_order_against_refined_solution(data_dir, sigma, order):
    coefficients = np.load(data_dir / "ics_public.npz")["C"][0]
    fine_nx = 1601
    reference = _solve(coefficients, fine_nx, sigma)
    errors = []
    for nx in (51, 101, 201):
        u = _solve(coefficients, nx, sigma)
        stride = (fine_nx - 1) // (nx - 1)
        errors.append(np.sqrt(np.trapezoid((u - reference[::stride]) ** 2, dx=1.0 / (nx - 1))))
    observed = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(np.abs(observed - order) < 0.25), observed


def test_no_cooling_heats_and_full_cooling_cools():
    params = PlantParameters()
    stepper = Stepper(params)
    u0, _ = initial_state(np.zeros((2, 10)), params)
    u, w = u0, np.zeros_like(u0)                 # pack and coolant both at the set point
    for _ in range(300):
        u, w, _ = stepper.step(u, w, np.array([0.0, 1.0]))
    assert u[0].mean() > u0[0].mean() + 0.5      # sigma = 0: h(u) > 0 heats the pack
    assert u[1].mean() < u0[1].mean() - 0.5      # sigma = 1: cold coolant flushes through


def test_neumann_boundaries_hold():
    params = PlantParameters()
    stepper = Stepper(params)
    u, w = initial_state(np.array([0.0, 1.5, -1.0, 0.5, 0.0, 0.3]), params)
    for _ in range(200):
        u, w, _ = stepper.step(u, w, 0.4)
    dx = params.dx
    left = (-3 * u[0] + 4 * u[1] - u[2]) / (2 * dx)       # second-order one-sided u_x
    right = (3 * u[-1] - 4 * u[-2] + u[-3]) / (2 * dx)
    interior = np.abs(np.gradient(u, dx)).max()
    assert abs(left) < 0.02 * interior and abs(right) < 0.02 * interior


def test_heat_conserved_without_generation_or_flow():
    params = PlantParameters(heat_generation="linear", heat_rate=0.0)
    stepper = Stepper(params)
    u, w = initial_state(np.array([0.3, 1.0, -0.7, 0.4, 0.2]), params)
    total0 = np.trapezoid(u, dx=params.dx) + np.trapezoid(w, dx=params.dx)
    for _ in range(500):
        u, w, _ = stepper.step(u, w, 0.0)
    total = np.trapezoid(u, dx=params.dx) + np.trapezoid(w, dx=params.dx)
    assert abs(total - total0) <= 1e-11 * max(1.0, abs(total0))
    assert np.abs(u - u.mean()).max() < 1.0                  # diffusion has smoothed it


def test_blow_up_terminates_with_finite_reward():
    params = PlantParameters(heat_rate=3.0, blowup_limit=50.0)
    stepper = Stepper(params)
    u, w = initial_state(np.full((1, 10), 2.0), params)
    for _ in range(400):
        result = stepper.advance(u, w, np.zeros(1))
        u, w = result.u, result.w
        assert np.all(np.isfinite(result.u)) and np.all(np.isfinite(result.reward))
        if result.terminated[0]:
            break
    assert result.terminated[0]
    assert np.abs(u).max() <= 50.0


def test_newton_converges_quadratically_in_few_iterations():
    params = PlantParameters()
    stepper = Stepper(params)
    u, w = initial_state(np.random.default_rng(0).uniform(-2, 2, (16, 10)), params)
    counts = []
    for _ in range(50):
        u, w, iterations = stepper.step(u, w, np.linspace(0, 1, 16))
        counts.append(iterations)
    assert np.all(np.asarray(counts) >= 1) and np.mean(counts) <= 3.0


def test_dynamics_is_the_stepper_limit():
    """f(u, w, sigma) is the semi-discrete system the stepper integrates: (z' - z)/dt -> f as dt -> 0."""
    params = PlantParameters(nx=101, dt=1e-5)
    u, w = initial_state(np.array([0.5, 1.0, -0.5]), params)
    w = w + 2.0 * params.x   # a coolant gradient, so advection matters
    u_next, w_next, _ = Stepper(params).step(u, w, 0.7)
    u_dot, w_dot = dynamics(u, w, 0.7, params)
    assert np.allclose((u_next - u) / params.dt, u_dot, atol=2e-2)
    assert np.allclose((w_next[1:] - w[1:]) / params.dt, w_dot[1:], atol=2e-2)


def test_dynamics_differentiable_with_torch():
    torch = pytest.importorskip("torch")
    params = PlantParameters()
    u = torch.randn(3, params.nx, dtype=torch.float64, requires_grad=True)
    w = torch.randn(3, params.nx, dtype=torch.float64)
    u_dot, _ = dynamics(u, w, torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64), params)
    u_dot.sum().backward()
    assert torch.isfinite(u.grad).all()
    numpy_u_dot, _ = dynamics(u.detach().numpy(), w.numpy(), np.array([0.0, 0.5, 1.0]), params)
    assert np.allclose(u_dot.detach().numpy(), numpy_u_dot, atol=1e-12)
    assert np.allclose(laplacian(np.cos(np.pi * params.x), params), -np.pi**2 * np.cos(np.pi * params.x), atol=2e-2)


@pytest.mark.parametrize("changes,fragment", [
    ({"dt": 0.02}, "sigma dt / dx"),
    ({"nx": 2}, "nx"),
    ({"resistance": 0.0}, "resistance"),
    ({"heat_generation": "cubic"}, "heat_generation"),
    ({"inlet": "sideways"}, "inlet"),
    ({"diffusion": float("nan")}, "diffusion"),
    ({"fourier_modes": 500}, "fourier_modes"),
])
def test_invalid_parameters_refused_with_clear_message(changes, fragment):
    with pytest.raises(PlantConfigError, match=fragment):
        PlantParameters(**changes)


def test_config_loader(tmp_path):
    assert load_plant() == PlantParameters()
    assert read_parameters(load_plant.__globals__["CONFIG_DIR"] / "plant.yaml")["plant"]["nx"] == 101
    bad = tmp_path / "plant.yaml"
    bad.write_text("/**:\n  ros__parameters:\n    plant:\n      nx: 101\n      dtt: 0.01\n")
    with pytest.raises(ConfigError, match="unknown plant parameter"):
        load_plant(bad)
    bad.write_text("/**:\n  ros__parameters:\n    plant: {nx: [1,\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_plant(bad)
    with pytest.raises(ConfigError, match="not found"):
        load_plant(tmp_path / "missing.yaml")


# Every physical parameter away from its default (the plant family's members differ in all of them), so
# that a parameter forgotten in the stepper, the dynamics or the adjoint fails the tests below.
FAMILY_MEMBER = dict(nx=41, dt=0.004, diffusion=0.023, resistance=1.3, inlet_temperature=-3.2, heat_rate=0.17,
                     heat_offset=0.4, heat_capacity=2.5, coolant_speed=3.0)


def test_family_member_changes_every_reported_parameter():
    member = PlantParameters(**FAMILY_MEMBER)
    defaults = PlantParameters()
    numeric = [name for name in PlantParameters.reported_names() if name not in ("heat_generation", "inlet")]
    assert all(getattr(member, name) != getattr(defaults, name) for name in numeric)


@pytest.mark.parametrize("heat", ["exp", "linear"])
def test_dynamics_is_the_stepper_limit_for_a_family_member(heat):
    params = PlantParameters(**(FAMILY_MEMBER | {"dt": 1e-6}), heat_generation=heat)
    u, w = initial_state(np.array([0.5, 1.0, -0.5]), params)
    w = w + 2.0 * params.x
    for sigma in (0.0, 0.7):
        u_next, w_next, _ = Stepper(params).step(u, w, sigma)
        u_dot, w_dot = dynamics(u, w, sigma, params)
        assert np.allclose((u_next - u) / params.dt, u_dot, rtol=1e-3, atol=1e-3)
        assert np.allclose((w_next[1:] - w[1:]) / params.dt, w_dot[1:], rtol=1e-3, atol=1e-3)
    # the parameters do enter: the default plant's dynamics differ at this state
    assert not np.allclose(dynamics(u, w, 0.7, PlantParameters(nx=41))[0], u_dot, atol=1e-2)


def test_upwind_inlet_is_the_dynamics_limit_at_every_node_and_a_substepped_plant_is_stepped():
    """inlet upwind: node 0 a cell fed with U (not pinned), so (z' - z)/dt -> f at node 0 as well; a plant beyond
    v dt / dx <= 1 is refused by a plain Stepper and advanced in sub-steps by Stepper(substep=True)."""
    params = PlantParameters(**(FAMILY_MEMBER | {"dt": 1e-6}), inlet="upwind")
    u, w = initial_state(np.array([0.5, 1.0, -0.5]), params)
    w = w + 2.0 * params.x
    u_next, w_next, _ = Stepper(params).step(u, w, 0.7)
    u_dot, w_dot = dynamics(u, w, 0.7, params)
    assert np.allclose((w_next - w) / params.dt, w_dot, rtol=1e-3, atol=1e-3)
    assert np.allclose((u_next - u) / params.dt, u_dot, rtol=1e-3, atol=1e-3)
    assert w_next[0] != params.inlet_temperature
    fast = PlantParameters.from_dict(PlantParameters().to_dict() | {"dt": 0.025}, stepper_limit=False)
    assert fast.substeps == 3
    with pytest.raises(PlantConfigError, match="characteristic foot"):
        Stepper(fast)
    u, w = initial_state(np.array([0.5, 1.0, -0.5]), fast)
    stepped = Stepper(fast, substep=True).advance(u, w, 0.6)
    third = Stepper(fast.replace(dt=fast.dt / 3))
    expected_u, expected_w = u[None], w[None]
    for _ in range(3):
        expected_u, expected_w, _ = third.step(expected_u, expected_w, np.array([0.6]))
    assert np.array_equal(stepped.u, expected_u) and np.array_equal(stepped.w, expected_w)


def test_lumped_plant_and_the_pde_share_the_family_record():
    from packcool_sim.lumped import LumpedPack, LumpedParameters

    params = PlantParameters(**FAMILY_MEMBER)
    pack = LumpedPack(params, LumpedParameters(cells=6, conductance=0.0))
    u, w = np.full((1, 6), 0.3), np.full((1, 6), -1.0)
    state = np.stack([u, w], axis=1).reshape(-1)
    rates = pack._rates(state, np.array([0.5]), 1).reshape(2, 6)
    heat = params.heat_offset + np.exp(params.heat_rate * 0.3)
    assert np.allclose(rates[0], (heat + (-1.0 - 0.3) / params.resistance) / params.heat_capacity)
    assert np.isclose(rates[1, 0], params.coolant_speed * 0.5 * 6 * (params.inlet_temperature + 1.0)
                      + (0.3 + 1.0) / params.resistance)


def test_stepper_limit_counts_the_coolant_speed():
    with pytest.raises(PlantConfigError, match="sigma dt / dx"):
        PlantParameters(nx=101, dt=0.006, coolant_speed=2.0)
    described = PlantParameters(nx=101, dt=0.006, coolant_speed=2.0, stepper_limit=False)
    assert described.substeps == 2 and PlantParameters().substeps == 1


def test_reported_parameters_round_trip_by_name():
    member = PlantParameters(**FAMILY_MEMBER, heat_generation="linear", inlet="reference")
    names, values = member.report()
    assert set(names) == {"diffusion", "resistance", "inlet_temperature", "heat_generation", "heat_rate",
                          "heat_offset", "heat_capacity", "coolant_speed", "inlet"}
    rebuilt, unknown = PlantParameters().replace(nx=41, dt=0.004).with_report(names, values)
    assert rebuilt == member and unknown == ()
    shuffled = list(zip(names, values))[::-1] + [("pump_efficiency", 0.9)]
    rebuilt, unknown = PlantParameters(nx=41, dt=0.004).with_report([n for n, _ in shuffled], [v for _, v in shuffled])
    assert rebuilt == member and unknown == ("pump_efficiency",)
    with pytest.raises(PlantConfigError, match="heat_generation"):
        PlantParameters().with_report(["heat_generation"], [7.0])
    with pytest.raises(PlantConfigError, match="resistance"):
        PlantParameters().with_report(["resistance"], [-1.0])
