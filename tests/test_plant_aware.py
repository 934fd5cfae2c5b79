"""Plant-aware controllers: the plant family, networks that read the plant's parameters, their checkpoint,
the greedy law and the controller node feeding them what the plant reports."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from packcool_controller.checkpoint import CheckpointError, load_checkpoint, load_for_policy, save_checkpoint
from packcool_controller.greedy import switching_function
from packcool_controller.grids import GridMap
from packcool_controller.mlp_math import FlatMLP
from packcool_controller.networks import PLANT_INPUTS, Critic, default_normalisation, plant_features
from packcool_controller.policies import POLICY_ALGORITHMS, make_policy
from packcool_sim.plant import (
    FAMILY_DT,
    FAMILY_EPISODE_SECONDS,
    FAMILY_NODES,
    LINEAR_BASE_LOAD,
    PlantParameters,
    Stepper,
    coolant_direction,
    family_member,
    initial_state,
    sample_coefficients,
)

DEFAULT = PlantParameters()


def test_family_members_lie_in_the_stated_ranges_and_the_stepper_takes_them():
    rng = np.random.default_rng(7)
    members = [family_member(rng) for _ in range(200)]
    for member in members:
        for name in ("diffusion", "resistance", "inlet_temperature", "heat_rate", "heat_capacity", "coolant_speed"):
            ratio = getattr(member, name) / getattr(DEFAULT, name)
            assert 0.5 <= ratio <= 1.5, (name, ratio)
        load = LINEAR_BASE_LOAD if member.heat_generation == "linear" else 0.0      # h(0) about exp(0) for both
        assert -0.5 <= member.heat_offset - load <= 0.5
        assert FAMILY_NODES[0] <= member.nx <= FAMILY_NODES[1] and FAMILY_DT[0] <= member.dt <= FAMILY_DT[1]
        assert member.courant_number <= 1.0
        assert member.episode_steps * member.dt == pytest.approx(FAMILY_EPISODE_SECONDS, rel=0.06)
        Stepper(member)
    assert {member.heat_generation for member in members} == {"exp", "linear"}
    assert min(m.nx for m in members) < 30 and max(m.nx for m in members) > 150     # the ends of the range are drawn
    again = np.random.default_rng(7)
    assert family_member(again) == members[0]


def test_a_fast_coolant_draws_only_members_the_stepper_takes_or_says_why_none_fit():
    """A base whose v x1.5 leaves no (nx, dt) of the family's ranges within the stepper limit (v <= 10 fits at
    nx 21, dt 0.005): every member is drawn, v again where no grid fits (a run used to die at a random round);
    a base too fast for any member is one PlantConfigError that names the limit."""
    from packcool_sim.plant import PlantConfigError

    fast = DEFAULT.replace(coolant_speed=7.0, dt=0.001, episode_steps=10_000)
    rng = np.random.default_rng(1)
    members = [family_member(rng, fast) for _ in range(300)]
    assert all(m.courant_number <= 1.0 and 3.5 <= m.coolant_speed <= 10.0 for m in members)
    with pytest.raises(PlantConfigError, match="v <= 10"):
        family_member(rng, DEFAULT.replace(coolant_speed=30.0, dt=0.0003, episode_steps=30_000))


def plant_aware_critic(seed: int = 0, hidden: tuple[int, ...] = (16, 16)) -> Critic:
    torch.manual_seed(seed)
    centre, scale = default_normalisation(DEFAULT, PLANT_INPUTS)
    return Critic(2 * DEFAULT.nx + len(PLANT_INPUTS), list(hidden), centre, scale)


def test_a_plant_aware_checkpoint_round_trips_and_a_bad_one_is_refused(tmp_path):
    critic = plant_aware_critic()
    path = save_checkpoint(tmp_path / "aware.pt", algorithm="hjb-greedy", plant=DEFAULT, critic=critic, actor=None,
                           steps=0, seed=0, action_std=0.0, reward_scale=0.01, plant_inputs=PLANT_INPUTS)
    loaded = load_checkpoint(path)
    assert loaded.plant_inputs == PLANT_INPUTS
    inputs = torch.randn(5, critic.obs_dim, dtype=torch.float64)
    assert torch.equal(loaded.critic(inputs), critic(inputs))
    payload = torch.load(path, weights_only=True)
    payload["plant_inputs"] = list(PLANT_INPUTS[:-1])           # one input fewer than the network reads
    torch.save(payload, tmp_path / "short.pt")
    with pytest.raises(CheckpointError, match="plus 8 plant inputs"):
        load_checkpoint(tmp_path / "short.pt")
    payload["plant_inputs"] = list(PLANT_INPUTS[:-1]) + ["pump_efficiency"]
    torch.save(payload, tmp_path / "unknown.pt")
    with pytest.raises(CheckpointError, match="need distinct plant parameter names"):
        load_checkpoint(tmp_path / "unknown.pt")


@pytest.mark.parametrize("policy", sorted(POLICY_ALGORITHMS))
def test_checkpoints_of_todays_format_still_load_and_run_without_plant_inputs(policy, data_dir):
    """Files without a plant_inputs key (the shipped ones but hjbppo and hjb-greedy; for those the single-plant
    files they replaced, kept in tests/data) load as networks of the state alone and run."""
    path = data_dir / f"{policy}-single-plant.pt" if policy in ("hjbppo", "hjb-greedy") else None
    checkpoint = load_for_policy(path, policy)
    assert "plant_inputs" not in torch.load(checkpoint.path, weights_only=True)
    assert checkpoint.plant_inputs == ()
    assert checkpoint.critic.obs_dim == 2 * checkpoint.plant.nx
    u, w = initial_state(np.random.default_rng(0).uniform(-2, 2, (3, 10)), DEFAULT)
    sigma = make_policy(policy, DEFAULT, checkpoint)(u, w)
    assert sigma.shape == (3,) and np.all((sigma >= 0.0) & (sigma <= 1.0))


def test_the_switching_function_with_plant_inputs_is_the_critics_derivative_along_the_coolant_direction():
    """grad_W V . M B W by autograd on the critic of (M u, M w, features), against the closed-form pass."""
    critic = plant_aware_critic(1)
    plant = family_member(np.random.default_rng(3))
    grid_map = GridMap.between(plant.x, DEFAULT.x)
    matrix = grid_map.u_matrix
    features = plant_features(plant, PLANT_INPUTS)
    u, w = initial_state(np.random.default_rng(1).uniform(-2, 2, (4, 10)), plant)
    w = w + np.random.default_rng(2).normal(0.0, 0.5, w.shape)
    observation = torch.from_numpy(np.concatenate([u, w], axis=1))
    _, switch = switching_function(FlatMLP(critic), observation, plant, grid_map, features=features)
    grid_u, grid_w = observation[:, :plant.nx] @ matrix.T, observation[:, plant.nx:] @ matrix.T
    inputs = torch.cat([grid_u, grid_w, features.expand(4, -1)], dim=1).requires_grad_(True)
    (gradient,) = torch.autograd.grad(critic(inputs).sum(), inputs)
    direction = coolant_direction(observation[:, plant.nx:], plant)
    expected = (gradient[:, DEFAULT.nx:2 * DEFAULT.nx] * (direction[:, plant.nx:] @ matrix.T)).sum(dim=1)
    assert torch.allclose(switch, expected, rtol=1e-10, atol=1e-12)


def sign_critic(tmp_path: Path) -> Path:
    """A plant-aware critic built so that its switching function's sign is the sign of the resistance input:
    V = tanh(a s + b r) - tanh(a s - b r) with s the mean coolant input and r the resistance input, so
    dV/ds = a (tanh'(a s + b r) - tanh'(a s - b r)) changes sign with r wherever s != 0."""
    centre, scale = default_normalisation(DEFAULT, PLANT_INPUTS)
    critic = Critic(2 * DEFAULT.nx + len(PLANT_INPUTS), [2], centre, scale)
    resistance = 2 * DEFAULT.nx + PLANT_INPUTS.index("resistance")
    with torch.no_grad():
        first, last = critic.body[0], critic.body[2]
        first.weight.zero_()
        first.bias.zero_()
        first.weight[:, DEFAULT.nx:2 * DEFAULT.nx] = 1.0 / DEFAULT.nx
        first.weight[0, resistance], first.weight[1, resistance] = 1.0, -1.0
        last.weight[:] = torch.tensor([[1.0, -1.0]], dtype=torch.float64)
        last.bias.zero_()
    return save_checkpoint(tmp_path / "sign.pt", algorithm="hjb-greedy", plant=DEFAULT, critic=critic, actor=None,
                           steps=0, seed=0, action_std=0.0, reward_scale=0.01, plant_inputs=PLANT_INPUTS)


def test_a_plant_aware_greedy_law_decides_by_the_plants_parameters(tmp_path):
    """The same state, two plants that differ only in R (which B W does not contain): opposite decisions."""
    path = sign_critic(tmp_path)
    u = np.zeros((1, DEFAULT.nx))
    w = np.linspace(-5.0, 3.0, DEFAULT.nx)[None]                # warm coolant downstream: B W > 0
    low, high = DEFAULT.replace(resistance=1.5), DEFAULT.replace(resistance=2.5)
    decisions = [make_policy("hjb-greedy", plant, path)(u, w)[0] for plant in (low, high)]
    assert sorted(decisions) == [0.0, 1.0]


def test_the_plant_aware_dagger_trains_over_plants_and_refuses_to_resume_as_one_plant(tmp_path, capsys):
    """One tiny round over two family plants: the data hold both, best.pt is plant-aware and runs on a
    family plant; resuming the folder as a one-plant run is refused in one line."""
    from packcool_trainer.greedy_dagger import main

    argv = ["--out", str(tmp_path), "--rounds", "1", "--plants", "2", "--episodes", "1", "--search-episodes", "1",
            "--fit-steps", "3", "--value-steps", "5", "--hidden", "8", "8", "--validation-plants", "2",
            "--validation-ics", "1"]
    assert main(argv) == 0
    with np.load(tmp_path / "data" / "round-00.npz") as data:
        assert set(np.unique(data["plant"]).tolist()) == {0, 1}
        assert data["observation"].shape[1] == 2 * DEFAULT.nx + len(PLANT_INPUTS)
        assert data["direction"].shape == (len(data["gap"]), DEFAULT.nx)
    checkpoint = load_for_policy(tmp_path / "best.pt", "hjb-greedy")
    assert checkpoint.plant_inputs == PLANT_INPUTS and checkpoint.hidden == [8, 8]
    plant = family_member(np.random.default_rng(11))
    u, w = initial_state(np.ones((2, 10)), plant)
    assert make_policy("hjb-greedy", plant, checkpoint, grid=plant.x)(u, w).shape == (2,)
    again = argv[:argv.index("--plants")] + argv[argv.index("--plants") + 2:]
    again[again.index("--rounds") + 1] = "2"
    capsys.readouterr()
    assert main(again) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert error[-1].startswith("error:") and "plants 2" in error[-1]


def test_the_controller_node_feeds_a_plant_aware_policy_what_the_plant_reports(ros_node, processes, tmp_path):
    """Over DDS: a plant that reports R = 2.5 gets the decision of the policy built for R = 2.5, then one that
    reports nothing is warned about once and gets the decision for the plant.* values (R = 2)."""
    from packcool_msgs.msg import CoolingCommand, PackState
    from ros_util import spin_until

    from packcool_ros.ros_common import COMMAND_QOS, STATE_QOS

    path = sign_critic(tmp_path)
    namespace = "/plant_aware"
    commands: list[CoolingCommand] = []
    listener = ros_node.create_subscription(CoolingCommand, f"{namespace}/cooling_command", commands.append,
                                            COMMAND_QOS)
    publisher = ros_node.create_publisher(PackState, f"{namespace}/state", STATE_QOS)
    processes.start("controller", [sys.executable, "-m", "packcool_controller.controller_node", "--ros-args", "-r",
                                   f"__ns:={namespace}", "-p", "policy:=hjb-greedy", "-p", f"checkpoint:={path}"])
    assert spin_until(ros_node, lambda: publisher.get_subscription_count() > 0 and listener.get_publisher_count() > 0,
                      90), processes.log("controller")
    w = np.linspace(-5.0, 3.0, DEFAULT.nx).tolist()
    names, values = list(DEFAULT.report()[0]), list(DEFAULT.replace(resistance=2.5).report()[1])

    def send(episode: int, step: int, **report) -> None:
        publisher.publish(PackState(episode=episode, step=step, dt=0.01, dx=0.01, u=[0.0] * 101, w=w,
                                    plant="aware", **report))

    deadline = time.monotonic() + 60
    while not commands and time.monotonic() < deadline:       # until the controller's reader has matched ours
        send(0, 0, parameter_names=names, parameter_values=values)
        spin_until(ros_node, lambda: bool(commands), 0.5)
    assert commands, processes.log("controller")
    send(1, 0)                                               # a new episode of a plant that reports nothing
    assert spin_until(ros_node, lambda: any(c.episode == 1 for c in commands), 20), processes.log("controller")
    reported = make_policy("hjb-greedy", DEFAULT.replace(resistance=2.5), path)(np.zeros((1, 101)), np.array([w]))
    configured = make_policy("hjb-greedy", DEFAULT, path)(np.zeros((1, 101)), np.array([w]))
    assert reported[0] != configured[0]
    assert commands[0].sigma == reported[0]
    assert next(c for c in commands if c.episode == 1).sigma == configured[0]
    log = processes.log("controller")
    assert sum("does not report" in line and "plant-aware hjb-greedy reads" in line for line in log.splitlines()) == 1
    assert "Traceback" not in log


def test_the_labeller_of_another_dt_searches_the_same_times():
    """Horizon and holds are times (steps of the critic plant's dt); the discount is per that dt."""
    from packcool_trainer.greedy_dagger import Options, in_steps_of

    options = Options()
    assert in_steps_of(options, DEFAULT, DEFAULT) is options
    finer = in_steps_of(options, DEFAULT.replace(dt=0.005), DEFAULT)
    assert finer.horizon == 2 * options.horizon and finer.switches == tuple(2 * s for s in options.switches)
    assert finer.label_gamma ** 2 == pytest.approx(options.label_gamma)
    coarser = in_steps_of(options, DEFAULT.replace(dt=0.05, nx=21), DEFAULT)
    assert coarser.horizon == 6 and coarser.switches == (1, 2, 6) and max(coarser.switches) <= coarser.horizon


def test_family_members_cost_pi_the_same_order_as_the_default_plant():
    """No member is a plant of another regime (the linear kind without its base load cost PI 10-100 times
    the default's: a pack held far below the set point), so one value scale and one PI bar serve them all."""
    from packcool_controller.classical import PIPolicy
    from packcool_controller.evaluate import evaluate_policy

    coefficients = np.random.default_rng(5).uniform(-2.0, 2.0, (2, 10))
    default = evaluate_policy(PIPolicy(DEFAULT.dt), coefficients, DEFAULT).mean
    rng = np.random.default_rng(8)
    for _ in range(8):
        member = family_member(rng).replace(nx=41, dt=0.015, episode_steps=667)     # coarse: the test's cost
        cost = evaluate_policy(PIPolicy(member.dt), coefficients, member).mean * member.dt / DEFAULT.dt
        assert cost / default < 8.0, member


def test_a_plant_at_the_stepper_limit_moves_its_coolant_one_node_a_step():
    """at_stepper_limit: v dt / dx = 1 and a 10 s episode; with no exchange and full cooling the upwind coolant is
    shifted by exactly one node a step (the sharp fronts the critic rounds add), which it is not at the family's dt."""
    from packcool_sim.plant import Stepper, at_stepper_limit

    member = family_member(np.random.default_rng(11))
    limit = at_stepper_limit(member)
    assert limit.coolant_speed * limit.dt / limit.dx == pytest.approx(1.0)
    assert limit.episode_steps * limit.dt == pytest.approx(10.0, abs=limit.dt)
    isolated = limit.replace(resistance=1e9)
    u = np.zeros((1, limit.nx))
    w = np.linspace(0.0, 1.0, limit.nx)[None] ** 3
    moved = Stepper(isolated).advance(u, w, np.ones(1)).w[0]
    assert np.allclose(moved[1:], w[0, :-1], atol=1e-9) and moved[0] == pytest.approx(isolated.inlet_temperature)
    smeared = Stepper(member.replace(resistance=1e9)).advance(u, w, np.ones(1)).w[0]
    assert member.coolant_speed * member.dt / member.dx < 0.9 and not np.allclose(smeared[1:], w[0, :-1], atol=1e-3)


def test_an_axis_member_changes_one_parameter_within_its_range_on_the_base_grid():
    """axis_member: the base plant with exactly one of the family's factors changed, in its range, at v dt / dx = 1
    on the base's nx (the paper's plant is there: its dt stays 0.01 unless v moved); every factor is drawn."""
    from packcool_sim.plant import FAMILY_FACTORS, axis_member

    rng = np.random.default_rng(3)
    moved = set()
    for _ in range(60):
        member = axis_member(rng, DEFAULT)
        changed = [name for name in FAMILY_FACTORS if getattr(member, name) != getattr(DEFAULT, name)]
        assert len(changed) == 1
        low, high = FAMILY_FACTORS[changed[0]]
        assert low <= getattr(member, changed[0]) / getattr(DEFAULT, changed[0]) <= high
        assert member.nx == DEFAULT.nx and member.coolant_speed * member.dt / member.dx == pytest.approx(1.0)
        assert member.dt == DEFAULT.dt or changed == ["coolant_speed"]
        moved.add(changed[0])
    assert moved == set(FAMILY_FACTORS)
    ends = set()
    for _ in range(60):                 # at_end: the factor is one of its range's two ends
        member = axis_member(rng, DEFAULT, at_end=True)
        changed = [name for name in FAMILY_FACTORS if getattr(member, name) != getattr(DEFAULT, name)]
        factor = getattr(member, changed[0]) / getattr(DEFAULT, changed[0])
        assert len(changed) == 1 and min(abs(factor - end) for end in FAMILY_FACTORS[changed[0]]) < 1e-12
        ends.add((changed[0], round(factor, 6)))
    assert len(ends) == 2 * len(FAMILY_FACTORS)
    from packcool_trainer import distill

    with pytest.raises(ValueError, match="critic_axis_plants must be <= plants"):     # not a hang building them
        distill.Options(plants=2, critic_axis_plants=10**20).validate()
    with pytest.raises(ValueError, match="critic_edge_plants must be <= plants"):
        distill.Options(plants=2, critic_edge_plants=3).validate()
    with pytest.raises(ValueError, match="critic_corner_plants must be <= plants"):
        distill.Options(plants=2, critic_corner_plants=3).validate()


def test_a_corner_member_has_two_or_three_parameters_at_their_ends_within_the_family_grids():
    """corner_member: a family member with 2 or 3 of the family's factors exactly at an end of their range (both
    counts, every parameter and both ends drawn), on a grid of the family's ranges within the stepper limit, and
    one the stepper runs."""
    from packcool_sim.plant import FAMILY_DT, FAMILY_FACTORS, FAMILY_NODES, corner_member

    rng = np.random.default_rng(5)
    counts, ends = set(), set()
    for _ in range(300):
        member = corner_member(rng, DEFAULT)
        at_end = [(name, end) for name in FAMILY_FACTORS for end in FAMILY_FACTORS[name]
                  if abs(getattr(member, name) / getattr(DEFAULT, name) - end) < 1e-12]
        assert all(low - 1e-12 <= getattr(member, name) / getattr(DEFAULT, name) <= high + 1e-12
                   for name, (low, high) in FAMILY_FACTORS.items())
        assert FAMILY_NODES[0] <= member.nx <= FAMILY_NODES[1] and FAMILY_DT[0] <= member.dt <= FAMILY_DT[1]
        assert member.coolant_speed * member.dt / member.dx <= 1.0 + 1e-9
        counts.add(len(at_end))
        ends.update(at_end)
    assert counts == {2, 3} and len(ends) == 2 * len(FAMILY_FACTORS)
    u, w = initial_state(np.ones((1, 10)), member)
    assert np.all(np.isfinite(Stepper(member).advance(u, w, np.ones(1)).u))


def test_distill_teaches_a_plant_aware_actor_and_critic_and_resumes(tmp_path):
    """Two distillation rounds with the search as teacher and no critic given, and a third resumed: the actor
    and a critic fitted to the same labels; the hjbppo checkpoint and the hjb-greedy one (best-greedy.pt) carry
    the plant inputs and run on a family plant; a critic's greedy law is not what --teacher search needs. The
    same run in one go on two processes (a round's parts in workers) gives the same networks bit for bit."""
    from packcool_trainer import distill

    actor_dir = tmp_path / "actor"
    argv = ["--out", str(actor_dir), "--plants", "2", "--episodes", "1", "--stride", "50", "--fit-steps", "2",
            "--critic-fit-steps", "3", "--value-steps", "5", "--hidden", "8", "8", "--validation-plants", "1",
            "--validation-ics", "1", "--teacher", "search", "--greedy-episodes", "1", "--critic-episodes", "1",
            "--critic-stride", "50", "--jobs", "1"]
    assert distill.main(argv + ["--rounds", "2"]) == 0
    critic_after_two = load_checkpoint(actor_dir / "round-01.pt").critic.state_dict()
    critic_stage = ["--rounds", "3", "--critic-limit-plants", "1", "--critic-axis-plants", "1",
                    "--critic-edge-plants", "1", "--critic-corner-plants", "1", "--critic-flip-probability", "0"]
    assert distill.main(argv + critic_stage + ["--critic-rounds", "1"]) == 0
    assert distill.main(argv + critic_stage + ["--critic-rounds", "2"]) == 0       # the critic stage resumes
    report = json.loads((actor_dir / "report.json").read_text())
    assert [entry["round"] for entry in report["rounds"]] == [0, 1, 2]
    assert [entry["round"] for entry in report["critic_rounds"]] == [0, 1]
    assert all(np.isfinite(entry["greedy_validation"]) for entry in report["rounds"])
    with np.load(actor_dir / "data" / "critic-round-00.npz") as data:      # labelled by the actor: no search gap
        assert np.all(np.abs(data["gap"]) <= 1.0) and np.all((data["gap"] > 0) == (data["label"] == 1.0))
        features = np.unique(data["observation"][:, 2 * DEFAULT.nx:], axis=0)
        assert len(features) == 7          # the base plant, 2 family plants, the first again at the stepper limit, one
        #                                    axis plant, one at the family's edge and one at a corner
    best_greedy = max([entry["greedy_validation"] for entry in report["rounds"]]
                      + [entry["validation"] for entry in report["critic_rounds"]])
    stored = load_checkpoint(actor_dir / "best-greedy.pt").extra["greedy_dagger"]        # the best of both stages
    assert stored.get("greedy_validation", stored["validation"]) == best_greedy
    unbroken = tmp_path / "unbroken"      # the same run in one go on 2 processes: resuming and workers changed nothing
    assert distill.main([*argv[:1], str(unbroken), *argv[2:-2], *critic_stage, "--critic-rounds", "2",
                         "--jobs", "2"]) == 0
    for name, network in (("round-02.pt", "actor"), ("round-02.pt", "critic"), ("critic-round-01.pt", "critic")):
        once = getattr(load_checkpoint(unbroken / name), network).state_dict()
        resumed = getattr(load_checkpoint(actor_dir / name), network).state_dict()
        assert all(torch.equal(once[key], resumed[key]) for key in once), name
    with np.load(actor_dir / "data" / "round-00.npz") as data:
        assert set(np.unique(data["label"]).tolist()) <= {0.0, 1.0}
        assert data["observation"].shape[1] == 2 * DEFAULT.nx + len(PLANT_INPUTS)
        assert data["direction"].shape == (len(data["label"]), DEFAULT.nx) and np.all(data["value"] < 0.0)
    resumed = load_checkpoint(actor_dir / "round-02.pt").critic.state_dict()
    assert any(not torch.equal(resumed[key], critic_after_two[key]) for key in resumed)    # fitted on from round 1
    plant = family_member(np.random.default_rng(4))
    u, w = initial_state(np.ones((3, 10)), plant)
    for policy, name in (("hjbppo", "best.pt"), ("hjb-greedy", "best-greedy.pt")):
        checkpoint = load_for_policy(actor_dir / name, policy)
        assert checkpoint.plant_inputs == PLANT_INPUTS and checkpoint.hidden == [8, 8]
        assert make_policy(policy, plant, checkpoint, grid=plant.x)(u, w).shape == (3,)
    assert distill.main(["--out", str(tmp_path / "x"), "--teacher", "greedy"]) == 2
    single_plant = Path(__file__).with_name("data") / "hjb-greedy-single-plant.pt"      # reads no plant parameters
    assert distill.main(["--critic", str(single_plant), "--out", str(tmp_path / "x")]) == 2


def test_the_critics_fit_on_search_labels_learns_the_sign_of_its_switching_function():
    """Decisions that depend on the state (cool where u_0 > 0) and a direction that is a function of w: fitted by
    distill's critic fit, the sign of grad_W V . direction follows the decisions (-S > 0 where cooling)."""
    from packcool_trainer import distill

    nx, count = 4, 2000
    rng = np.random.default_rng(0)
    observation = torch.from_numpy(rng.normal(size=(count, 2 * nx)))
    direction = observation[:, nx:] + 0.5
    decision = (observation[:, 0] > 0.0).double()
    data = {"observation": observation, "direction": direction, "label": decision,
            "gap": torch.from_numpy(rng.uniform(0.5, 2.0, count)) * (2 * decision - 1),
            "value": -observation[:, :nx].square().sum(dim=-1)}
    data["gap"][:5] = float("nan")                       # a state the search could not label is left out
    torch.manual_seed(0)
    critic = Critic(2 * nx, [32, 32], torch.zeros(2 * nx, dtype=torch.float64), torch.ones(2 * nx, dtype=torch.float64))
    options = distill.Options(teacher="search", critic_fit_steps=600, batch_size=256, lr=3e-3)
    fitted = distill.fit_critic(critic, data, DEFAULT.replace(nx=nx, fourier_modes=nx), options, torch.Generator().manual_seed(0))
    assert fitted["critic_states"] == count - 5
    assert fitted["critic_sign_agreement"] > 0.9 and np.isfinite(fitted["critic_value_nmse"])


def test_the_fits_run_on_one_thread_after_the_steppers_parallel_kernel():
    """The batched stepper's parallel kernel (numba's OpenMP) resets OpenMP's thread count, torch's with it: the
    fits of a round after its search ran on every core, a resumed round's on one, and the recipe's networks
    depended on where it had been resumed. Each fit now sets one thread itself."""
    from packcool_controller.networks import Actor
    from packcool_sim.plant import Stepper
    from packcool_trainer import distill

    u, w = initial_state(np.ones((128, 10)), DEFAULT)
    nx = 3
    observation = torch.from_numpy(np.random.default_rng(0).normal(size=(64, 2 * nx)))
    data = {"observation": observation, "label": (observation[:, 0] > 0).double(), "gap": torch.ones(64).double(),
            "value": -observation.square().sum(dim=-1), "direction": observation[:, nx:]}
    centre, scale = torch.zeros(2 * nx, dtype=torch.float64), torch.ones(2 * nx, dtype=torch.float64)
    for fit in (lambda: distill.fit(Actor(2 * nx, [8], centre, scale), data, distill.Options(fit_steps=2, batch_size=8),
                                    torch.Generator()),
                lambda: distill.fit_critic(Critic(2 * nx, [8], centre, scale), data, DEFAULT.replace(
                    nx=nx, fourier_modes=nx), distill.Options(teacher="search", critic_fit_steps=2, batch_size=8),
                    torch.Generator())):
        torch.set_num_threads(2)        # as the kernel leaves it on a machine of two or more cores
        Stepper(DEFAULT).step(u, w, np.ones(128))
        fit()
        assert torch.get_num_threads() == 1


def test_gap_logistic_imitation_follows_the_costlier_decision_and_saturates():
    """Two teachers disagree on the same states: the one whose decisions cost more (the larger gap) wins under
    gap-logistic, whereas mse splits the difference (sigma near 1/2); taught one teacher, gap-logistic's mean
    passes +-1, so the clipped sigma is bang-bang where the teacher is sure."""
    from packcool_controller.networks import Actor
    from packcool_trainer import distill

    rng = np.random.default_rng(0)
    observation = torch.from_numpy(rng.normal(size=(200, 4)))
    conflicting = {"observation": torch.cat([observation, observation]),
                   "label": torch.cat([torch.ones(200), torch.zeros(200)]).double(),
                   "gap": torch.cat([torch.full((200,), -3.0), torch.full((200,), 0.1)]).double()}  # cooling matters
    agreeing = {key: value[:200] for key, value in conflicting.items()}

    def fitted(loss: str, data: dict[str, torch.Tensor]) -> np.ndarray:
        torch.manual_seed(0)
        actor = Actor(4, [16], torch.zeros(4, dtype=torch.float64), torch.ones(4, dtype=torch.float64))
        options = distill.Options(teacher="search", loss=loss, fit_steps=300, batch_size=128, lr=1e-2)
        distill.fit(actor, data, options, torch.Generator().manual_seed(0))
        with torch.no_grad():
            return np.clip((actor(observation).squeeze(-1).numpy() + 1.0) / 2.0, 0.0, 1.0)

    assert np.all(fitted("gap-logistic", conflicting) > 0.8)
    assert np.all(np.abs(fitted("mse", conflicting) - 0.5) < 0.2)
    assert np.all(fitted("gap-logistic", agreeing) == 1.0)
    with pytest.raises(ValueError, match="gap-logistic"):
        distill.Options(teacher="greedy", loss="gap-logistic").validate()


def test_the_rollout_teacher_improves_on_its_base_and_prices_a_decision_by_its_cost_over_the_horizon():
    """distill.rollout_label: its gap is the cost of sigma = 0 for a step then the cheapest base for the rest of the
    horizon minus that of sigma = 1 (computed here step by step, for three horizons); run closed loop with a
    thermostat as its one base and the episode's end as horizon, no episode costs more than under that thermostat
    (the rollout's improvement), and some less. rollout_bases: PI before there is an actor, then the actor, and
    the plant's tuned thermostat in the branch's mode; collect labels its states with them; options it cannot
    use are refused by name."""
    from packcool_controller.classical import BangBangPolicy, PIPolicy, closed_loop, tune_thermostat
    from packcool_controller.initial_conditions import THERMOSTAT_TUNING_ICS, tuning_coefficients
    from packcool_controller.policies import ActorPolicy
    from packcool_trainer import distill

    params = PlantParameters(nx=12, dt=0.05, episode_steps=60)
    stepper = Stepper(params)

    def thermostat(rows: int, action: float) -> BangBangPolicy:
        policy = BangBangPolicy(-1.0, 0.25)
        policy.reset(rows)
        policy.cooling = np.full(rows, action > 0.5)
        return policy

    def pi(rows: int, action: float) -> PIPolicy:
        policy = PIPolicy(params.dt)
        policy.reset(rows)
        return policy

    u, w = initial_state(sample_coefficients(np.random.default_rng(4), params, 3), params)
    for horizon in (60, 25, 1):
        decision, gap = distill.rollout_label(u, w, horizon, params, [pi, thermostat], chunk=2)
        for row in range(3):
            branch = []
            for action in (0.0, 1.0):
                first = stepper.advance(u[row:row + 1], w[row:row + 1], np.array([action]))
                tails = [closed_loop(make(1, action), stepper, first.u, first.w, horizon - 1)[3][0]
                         for make in (pi, thermostat)]
                branch.append(-first.reward[0] + min(tails))
            assert gap[row] == pytest.approx(branch[0] - branch[1], rel=1e-9, abs=1e-12)
            assert decision[row] == float(branch[0] > branch[1])
    coefficients = sample_coefficients(np.random.default_rng(7), params, 3)
    u, w = initial_state(coefficients, params)
    rollout_cost = np.zeros(3)
    for step in range(params.episode_steps):
        sigma = distill.rollout_label(u, w, params.episode_steps - step, params, [thermostat])[0]
        result = stepper.advance(u, w, sigma)
        u, w, rollout_cost = result.u, result.w, rollout_cost - result.reward
    alone = thermostat(3, 0.0)
    alone_cost = closed_loop(alone, stepper, *initial_state(coefficients, params), params.episode_steps)[3]
    assert np.all(rollout_cost <= alone_cost + 1e-9) and np.any(rollout_cost < 0.99 * alone_cost)
    distill.Options(teacher="rollout", loss="gap-logistic", greedy_episodes=2).validate()
    teacher = load_for_policy(None, "hjbppo")
    first_base, tuned = distill.rollout_bases(None, teacher, params)
    assert isinstance(first_base(3, 1.0), PIPolicy)
    assert tuned(3, 1.0).cooling.tolist() == [True] * 3 and tuned(3, 0.0).cooling.tolist() == [False] * 3
    assert (tuned(1, 0.0).set_point, tuned(1, 0.0).band) == tune_thermostat(
        stepper, tuning_coefficients(params, THERMOSTAT_TUNING_ICS), params.episode_steps)
    assert isinstance(distill.rollout_bases(teacher.actor, teacher, params)[0](3, 0.0), ActorPolicy)
    options = distill.Options(teacher="rollout", episodes=2, stride=20, rollout_seconds=0.5, value_steps=10)
    data = distill.collect(None, FlatMLP(teacher.critic), teacher, params, options, np.random.default_rng(0))
    assert len(data["label"]) == 2 * params.episode_steps // 20 and set(np.unique(data["label"])) <= {0.0, 1.0}
    assert np.isfinite(data["gap"]).all() and np.all((data["gap"] > 0) == (data["label"] == 1.0))
    for seconds in (0.0, float("nan")):
        with pytest.raises(ValueError, match="rollout_seconds"):
            distill.Options(teacher="rollout", rollout_seconds=seconds).validate()


@pytest.mark.parametrize("policy", ["hjbppo", "hjb-greedy"])
def test_the_shipped_controllers_beat_pi_where_the_single_plant_ones_lost(policy, data_dir):
    """U x0.5 and R x1.5 (both), family 3 and D x0.5 (hjb-greedy) on the 20 ICs of ics_public: the shipped
    plant-aware controller, reading the plant's parameters, scores better than PI built for that plant (the
    single-plant hjbppo lost by 2.75x and 7.8% on the first two; the single-plant hjb-greedy by 59% on U x0.5,
    session 19's plant-aware one by 10% on R x1.5, session 21's by 2.2% on D x0.5)."""
    from packcool_controller.evaluate import evaluate_policy
    from packcool_controller.initial_conditions import load_initial_conditions

    ics = load_initial_conditions(data_dir / "ics_public.npz")
    rng = np.random.default_rng(2026)                      # scripts/robustness.py's family plants: its family 3
    family_3 = [family_member(rng, DEFAULT) for _ in range(4)][3]
    plants = [DEFAULT.replace(inlet_temperature=0.5 * DEFAULT.inlet_temperature),
              DEFAULT.replace(resistance=1.5 * DEFAULT.resistance)]
    if policy == "hjb-greedy":
        plants += [family_3, DEFAULT.replace(diffusion=0.5 * DEFAULT.diffusion)]
    for plant in plants:
        ours = evaluate_policy(make_policy(policy, plant), ics, plant)
        pi = evaluate_policy(make_policy("pi", plant), ics, plant)
        assert ours.mean > pi.mean and np.all(ours.bounded), (plant, ours.mean, pi.mean)


def test_a_grid_without_the_inlet_node_maps_the_coolant_to_the_inlet_temperature_there():
    """Cell centres (no node at x = 0 or 1): u held at both ends (insulated), w held at the outlet and equal to U at
    x = 0, linear in between; a grid from 0 to 1 maps u and w alike (no U term), as np.interp does."""
    cells = (np.arange(8) + 0.5) / 8
    target = DEFAULT.x
    grid_map = GridMap.between(cells, target)
    u, w = np.linspace(1.0, 2.0, 8)[None], np.linspace(-3.0, -1.0, 8)[None]
    mapped_u, mapped_w = grid_map.states(u, w, -5.0)
    assert mapped_u[0, 0] == u[0, 0] and mapped_u[0, -1] == u[0, -1] and mapped_w[0, -1] == w[0, -1]
    assert mapped_w[0, 0] == -5.0
    inside = (target >= cells[0]) & (target <= cells[-1])
    assert np.allclose(mapped_w[0, inside], np.interp(target[inside], cells, w[0]), atol=1e-12)
    assert np.allclose(mapped_w[0, target < cells[0]], np.interp(target[target < cells[0]], [0.0, cells[0]], [-5.0, w[0, 0]]))
    torch_u, torch_w = grid_map.states(torch.from_numpy(u), torch.from_numpy(w), -5.0)
    assert torch.equal(torch_u, torch.from_numpy(mapped_u)) and torch.equal(torch_w, torch.from_numpy(mapped_w))
    nodes = GridMap.between(np.linspace(0.0, 1.0, 21), target)
    assert not nodes.anchors_inlet and torch.equal(nodes.u_matrix, nodes.w_matrix)
    assert np.allclose(nodes.states(np.linspace(0, 1, 21)[None], np.zeros((1, 21)), -5.0)[0], target[None], atol=1e-12)
    assert GridMap.between(target, target) is None
    for bad in (cells[::-1], np.r_[cells[:4], cells[3:]], np.r_[cells[:-1], np.nan], cells[:1]):
        with pytest.raises(ValueError, match="strictly increasing"):
            GridMap.between(bad, target)


@pytest.mark.parametrize("policy", ["hjbppo", "hjb-greedy"])
def test_learned_policies_refuse_a_grid_unlike_the_plant_and_take_float32_states(policy):
    """A grid of another length than the plant's nodes, or one out of order, is refused when the policy is built
    (one ValueError, not a shape error at the first state); float32 states act as their float64 values do."""
    plant = DEFAULT.replace(nx=8, fourier_modes=8)
    cells = (np.arange(8) + 0.5) / 8
    for grid, message in ((cells[:7], "7 nodes"), (cells[::-1], "strictly increasing")):
        with pytest.raises(ValueError, match=message):
            make_policy(policy, plant, grid=grid)
    controller = make_policy(policy, plant, grid=cells)
    u, w = np.random.default_rng(0).uniform(-2, 2, (2, 4, 8))
    w = w - 4.0
    assert np.array_equal(controller(u.astype(np.float32), w.astype(np.float32)),
                          controller(u.astype(np.float32).astype(np.float64), w.astype(np.float32).astype(np.float64)))


def test_the_shipped_hjbppo_beats_pi_on_the_lumped_plant(data_dir):
    """The 8-cell lumped plant (its coolant well-mixed cells in series, on cell centres), 20 ICs of ics_public: the
    shipped hjbppo, its states mapped with w(0) = U, scores better than PI (2.6 % behind with w's first cell held)."""
    from packcool_controller.evaluate import evaluate_policy
    from packcool_controller.initial_conditions import load_initial_conditions
    from packcool_sim.lumped import LumpedPack

    ics = load_initial_conditions(data_dir / "ics_public.npz")
    plant = LumpedPack(DEFAULT)
    ours = evaluate_policy(make_policy("hjbppo", plant.params, grid=plant.x), ics, plant.params, plant=plant)
    pi = evaluate_policy(make_policy("pi", plant.params), ics, plant.params, plant=plant)
    assert ours.mean > pi.mean + 0.03 * abs(pi.mean) and np.all(ours.bounded), (ours.mean, pi.mean)


def test_robustness_rescore_replaces_only_the_policies_it_scores_and_keeps_the_optimum(tmp_path):
    """--rescore --policies ppo on two rows of a copy of docs/robustness.json: PPO's scores come out as stored (the
    same ICs, deterministic), every other policy's and the optimum are kept, the gaps are against that optimum.
    Rows scored on other ICs (another count, another order: PI's scores there differ) or a row missing are one
    usage error before anything is scored or written."""
    script = Path(__file__).resolve().parent.parent / "scripts" / "robustness.py"
    stored = json.loads((Path(__file__).resolve().parent.parent / "docs" / "robustness.json").read_text())
    table = tmp_path / "table.json"
    planted = json.loads(json.dumps(stored))
    for name in ("family 3", "U x0.5"):
        planted[name]["ppo"]["per_ic"] = [0.0] * len(stored[name]["ppo"]["per_ic"])    # to be replaced
        planted[name]["ppo"]["mean"] = planted[name]["ppo"]["gap"] = 0.0
    table.write_text(json.dumps(planted))
    result = subprocess.run([sys.executable, str(script), "--rescore", "--policies", "ppo", "--only", "family 3",
                             "U x0.5", "--json", str(table), "--figure", str(tmp_path / "table.png")],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    rescored = json.loads(table.read_text())
    assert rescored.keys() == stored.keys()
    for name, row in rescored.items():
        assert row.keys() == stored[name].keys(), name
        for policy in row:
            if policy != "ppo" or name not in ("family 3", "U x0.5"):
                assert row[policy] == planted[name][policy], (name, policy)
        np.testing.assert_allclose(row["ppo"]["per_ic"], stored[name]["ppo"]["per_ic"], rtol=1e-12)
        if "optimum" in row:
            assert row["ppo"]["gap"] == pytest.approx(stored[name]["ppo"]["gap"], rel=1e-9)
    assert "| U x0.5 |" in result.stdout and "| hjbppo | hjb-greedy |" in result.stdout    # the table of every policy
    with np.load(Path(__file__).resolve().parent / "data" / "ics_public.npz") as public:
        np.savez(tmp_path / "three.npz", C=public["C"][:3])
        np.savez(tmp_path / "reversed.npz", C=public["C"][::-1])
    before = table.read_bytes()
    missing = {name: row for name, row in rescored.items() if name != "family 5"}
    (tmp_path / "missing.json").write_text(json.dumps(missing))
    for ics, only, table_path, fragment in (("three.npz", ["U x0.5"], table, "PI's scores on 3 ICs"),
                                            ("reversed.npz", ["U x0.5"], table, "not scored on these ICs"),
                                            ("reversed.npz", ["family 5"], table, "not scored on these ICs"),
                                            (None, ["U x1.5", "family 5"], tmp_path / "missing.json", "no row 'family 5'")):
        unchanged = table_path.read_bytes()
        result = subprocess.run([sys.executable, str(script), "--rescore", "--policies", "hjbppo", "--only", *only,
                                 *(["--ics", str(tmp_path / ics)] if ics else []), "--json", str(table_path),
                                 "--figure", str(tmp_path / "x.png")], capture_output=True, text=True, timeout=120)
        assert result.returncode == 2 and "Traceback" not in result.stderr and fragment in result.stderr, result.stderr
        assert table_path.read_bytes() == unchanged          # refused before anything was scored or written
    assert table.read_bytes() == before


def test_robustness_rescore_refines_the_optimum_where_a_policy_beats_it(tmp_path):
    """An IC where the rescored policy scores above the stored optimum: the optimum there is refined from that
    policy's schedule (at least its score), counted as refined, and every policy's gap is against the new one."""
    script = Path(__file__).resolve().parent.parent / "scripts" / "robustness.py"
    stored = json.loads((Path(__file__).resolve().parent.parent / "docs" / "robustness.json").read_text())
    row = stored["family 3"]
    lowered = json.loads(json.dumps(stored))
    optimum = lowered["family 3"]["optimum"]
    optimum["per_ic"][0] = row["pi"]["per_ic"][0] - 50.0                # below what PI scores on IC 0
    optimum.pop("refined", None)
    table = tmp_path / "table.json"
    table.write_text(json.dumps(lowered))
    result = subprocess.run([sys.executable, str(script), "--rescore", "--policies", "pi", "--only", "family 3",
                             "--json", str(table), "--figure", str(tmp_path / "x.png")], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0 and "IC 0: pi beat the stored optimum" in result.stderr, result.stderr
    refined = json.loads(table.read_text())["family 3"]
    new = np.array(refined["optimum"]["per_ic"])
    assert refined["optimum"]["refined"] == 1 and new[0] >= row["pi"]["per_ic"][0]
    np.testing.assert_array_equal(new[1:], row["optimum"]["per_ic"][1:])
    assert refined["optimum"]["mean"] == pytest.approx(new.mean(), rel=1e-12)
    for policy in ("hjbppo", "hjb-greedy", "thermostat", "pi"):
        ours = np.array(refined[policy]["per_ic"][:len(new)])
        assert refined[policy]["gap"] == pytest.approx(np.mean((new - ours) / np.abs(new)), rel=1e-12), policy


def test_robustness_only_refuses_an_unknown_plant_or_a_missing_table_in_one_line(tmp_path):
    """--only re-scores rows of an existing table: a plant not in the table's list, or no table to update, is one
    usage error (exit 2) before anything is scored."""
    script = Path(__file__).resolve().parent.parent / "scripts" / "robustness.py"
    for extra, expected in ((["--only", "lumped"], "no plant 'lumped'"),
                            (["--only", "lumped, 8 cells", "--json", str(tmp_path / "none.json")], "no robustness table")):
        result = subprocess.run([sys.executable, str(script), *extra], capture_output=True, text=True, timeout=120)
        assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
        assert expected in result.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "none.json").exists()
    table = tmp_path / "table.json"           # a row that had an optimum loses it only with a warning that says so
    table.write_text(json.dumps({"U x0.5": {"plant": "U x0.5", "optimum": {"mean": -1.0, "per_ic": [-1.0], "n": 1}}}))
    result = subprocess.run([sys.executable, str(script), "--only", "U x0.5", "--policies", "pi", "--optimum-ics", "0",
                             "--json", str(table), "--figure", str(tmp_path / "table.png")], capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0 and "'U x0.5': its row" in result.stderr and "--optimum-ics" in result.stderr
    assert "optimum" not in json.loads(table.read_text())["U x0.5"]


def test_the_plants_figure_draws_one_bar_per_policy_and_plant_on_the_side_it_scored(tmp_path):
    """robustness.py's figure: a bar per (policy, plant), to the right of zero where a policy beat PI; one beyond
    the axis limit stops there with its value written beside it."""
    from packcool_sim.plotting import plants_figure, save_figure

    figure = plants_figure(["default", "U x0.5", "lumped"], {"hjbppo": np.array([5.0, -2.0, np.nan]),
                                                             "hjb-vi": np.array([1.0, -2561.0, 4.0])}, limit=30.0)
    bars = figure.axes[0].patches
    assert len(bars) == 6
    widths = [bar.get_width() for bar in bars]
    assert widths[:2] == [5.0, -2.0] and np.isnan(widths[2]) and widths[3:] == [1.0, -30.0, 4.0]
    assert [text.get_text().strip() for text in figure.axes[0].texts] == ["-2561%"]
    assert [label.get_text() for label in figure.axes[0].get_yticklabels()] == ["default", "U x0.5", "lumped"]
    assert save_figure(figure, tmp_path / "plants.png").stat().st_size > 1000


def test_the_optimum_of_the_robustness_table_is_never_below_a_policy_it_scored():
    """docs/robustness.json: the optimum of each IC is the best of the optimiser's starts and of the best scored
    policy's schedule, so no bounded policy episode scores above it (before session 23 the learned policies beat
    the optimum on 8 of the 20 ICs of family 4 and of U x1.5)."""
    report = json.loads((Path(__file__).resolve().parent.parent / "docs" / "robustness.json").read_text())
    rows = {name: row for name, row in report.items() if "optimum" in row}
    assert len(rows) >= 19
    for name, row in rows.items():
        optimum = np.array(row["optimum"]["per_ic"])
        for policy in ("hjbppo", "hjb-greedy", "thermostat", "pi"):
            scored = np.array(row[policy]["per_ic"][:len(optimum)])
            assert np.all(scored <= optimum + 1e-9 * np.abs(optimum)), (name, policy, np.max(scored - optimum))


def test_the_robustness_tables_thermostat_is_the_one_tuned_on_each_plant(data_dir):
    """docs/robustness.json's thermostat column: on the default plant and on family 3 (tuned to another set point),
    the thermostat tuned here from the tuning ICs has the json's set point and band and scores its rewards."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
    import robustness

    from packcool_controller.classical import tuned_thermostat
    from packcool_controller.evaluate import evaluate_policy
    from packcool_controller.initial_conditions import load_initial_conditions

    report = json.loads((Path(__file__).resolve().parent.parent / "docs" / "robustness.json").read_text())
    variants = robustness.plants(PlantParameters(), 8)
    ics = load_initial_conditions(data_dir / "ics_public.npz")
    for name in ("default", "family 3"):
        plant = variants[name]
        thermostat = tuned_thermostat(plant)
        assert report[name]["thermostat_options"] == {"set_point": thermostat.set_point, "band": thermostat.band}
        total = evaluate_policy(thermostat, ics, plant.params, plant=plant).per_ic * plant.params.dt / DEFAULT.dt
        np.testing.assert_allclose(total, report[name]["thermostat"]["per_ic"], rtol=1e-9)
    assert report["family 3"]["thermostat_options"] != report["default"]["thermostat_options"]


def test_a_robustness_table_whose_rows_scored_other_policies_prints_and_draws(tmp_path, capsys):
    """After --only with a policy the other rows never scored (the thermostat column, new in session 24), the
    table says n/a in those cells and the figure leaves that policy out (it was a KeyError after the scoring)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
    import robustness

    entry = {"mean": -800.0, "per_ic": [-800.0], "bounded": 1, "n": 1, "vs_pi": 0.1}
    report = {"default": {"plant": "default", "hjbppo": entry, "thermostat": entry, "pi": entry},
              "U x0.5": {"plant": "U x0.5", "hjbppo": entry, "pi": entry}}
    robustness.print_table(report, ("hjbppo", "thermostat", "pi"))
    assert "| U x0.5 | -800 (10.0% better than PI) | n/a | -800 | n/a |" in capsys.readouterr().out
    robustness.draw(report, ("hjbppo", "thermostat", "pi"), tmp_path / "figure.png", "1 IC")
    assert (tmp_path / "figure.png").stat().st_size > 1000


def test_the_robustness_optimum_starts_from_the_best_bounded_policy_of_each_ic():
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
    import robustness

    schedules = {"a": (np.array([-1.0, -5.0, -np.inf]), np.array([[0.1], [0.2], [0.3]])),
                 "b": (np.array([-2.0, -4.0, -3.0]), np.array([[0.4], [0.5], [0.6]]))}
    np.testing.assert_array_equal(robustness.best_schedules(schedules, 3), [[0.1], [0.5], [0.6]])
    np.testing.assert_array_equal(robustness.best_schedules(schedules, 2), [[0.1], [0.5]])
