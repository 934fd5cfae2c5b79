"""Learning pieces against hand-computed values: GAE, PPO clip, HJB losses, greedy sign."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from packcool_controller.checkpoint import load_checkpoint
from packcool_controller.evaluate import evaluate_policy
from packcool_controller.greedy import greedy_sigma, switching_function
from packcool_controller.initial_conditions import load_initial_conditions
from packcool_controller.mlp_math import FlatMLP
from packcool_controller.networks import Actor, Critic
from packcool_controller.policies import ActorPolicy
from packcool_sim.plant import PlantParameters
from packcool_trainer.config import TrainConfig
from packcool_trainer.hjb import HJBLoss, physics_terms
from packcool_trainer.ppo import actor_loss_and_mean_gradient, gaussian_log_prob
from packcool_trainer.rollout import RolloutBuffer, RolloutSamples, generalized_advantage_estimate
from packcool_trainer.train import Trainer, train


def test_gae_hand_computed():
    rewards = np.array([[1.0], [2.0], [3.0]])
    values = np.array([[0.5], [0.4], [0.3]])
    next_values = np.array([[0.4], [0.3], [0.2]])
    advantages, returns = generalized_advantage_estimate(rewards, values, next_values, np.zeros((3, 1)), 0.9, 0.8)
    assert advantages[:, 0] == pytest.approx([3.699392, 3.9436, 2.88], abs=1e-12)
    assert returns[:, 0] == pytest.approx([4.199392, 4.3436, 3.18], abs=1e-12)
    # episode terminated after step 1: no bootstrap and no advantage carried across the end
    next_values = np.array([[0.4], [0.0], [0.2]])
    advantages, _ = generalized_advantage_estimate(rewards, values, next_values, np.array([[0.0], [1.0], [0.0]]), 0.9, 0.8)
    assert advantages[:, 0] == pytest.approx([2.012, 1.6, 2.88], abs=1e-12)


def test_rollout_samples_flatten_the_horizon_once():
    buffer = RolloutBuffer(4, 2, 6)
    for t in range(4):
        buffer.add(np.full((2, 6), t), np.array([t, -t]), np.zeros(2), np.ones(2), np.zeros(2), np.zeros(2, bool))
    assert buffer.full
    samples = buffer.samples()
    assert sorted(samples.actions.tolist()) == sorted([0, 0, 1, -1, 2, -2, 3, -3])
    assert torch.equal(samples.observations[:, 0], torch.tensor([0.0, 0.0, 1.0, 1.0, 2.0, 2.0, 3.0, 3.0]))


def test_hjb_samples_stack_the_horizons_critic_inputs_with_the_anchor_last():
    """HJB samples carry the horizon's stacked observations, drift and (0, B W) with the anchor observation in the
    last column (zero tangents); the observations are row 0 of that block (one copy)."""
    buffer = RolloutBuffer(5, 2, 6)
    generator = np.random.default_rng(0)
    for t in range(5):
        buffer.add(generator.normal(size=(2, 6)), generator.normal(size=2), np.zeros(2), np.ones(2),
                   np.zeros(2), np.zeros(2, bool))
    buffer.tangents = generator.normal(size=(2, 5, 2, 6))
    anchor = torch.arange(6, dtype=torch.float64)
    samples = buffer.samples(anchor=anchor)
    inputs = samples.critic_inputs
    assert inputs.shape == (3, 11, 6) and torch.equal(inputs[0, -1], anchor) and not inputs[1:, -1].any()
    torch.testing.assert_close(inputs[1:, :-1], torch.from_numpy(buffer.tangents.reshape(2, 10, 6)), rtol=0, atol=0)
    assert torch.equal(inputs[0, :-1], samples.observations)
    assert torch.equal(samples.observations, torch.from_numpy(buffer.observations.reshape(10, 6)))


def test_greedy_imitation_adds_the_regression_on_greedy_actions_and_its_gradient():
    """HJBPPO's optional greedy_imitation_weight: loss + w mean(greedy (mu - a)^2); d/dmu matches autograd."""
    from packcool_trainer.config import TrainConfig
    from packcool_trainer.train import build_algorithm

    params = PlantParameters(nx=11, fourier_modes=4)
    plain = build_algorithm(TrainConfig(algorithm="hjbppo", dtype="float64"), params)
    imitating = build_algorithm(TrainConfig(algorithm="hjbppo", dtype="float64", greedy_imitation_weight=2.0), params)
    generator = torch.Generator().manual_seed(4)
    mean = torch.randn(16, generator=generator, dtype=torch.float64)
    greedy = (torch.rand(16, generator=generator) < 0.5).double()
    actions = torch.where(greedy > 0, torch.sign(torch.randn(16, generator=generator, dtype=torch.float64)),
                          mean + 0.3 * torch.randn(16, generator=generator, dtype=torch.float64))
    batch = RolloutSamples(torch.zeros(16, 22), actions, torch.randn(16, generator=generator, dtype=torch.float64),
                           torch.zeros(16), torch.randn(16, generator=generator, dtype=torch.float64), torch.zeros(16),
                           greedy)
    base_loss, base_gradient, _ = plain.actor_loss(mean, batch, 0.3)
    loss, gradient, _ = imitating.actor_loss(mean, batch, 0.3)
    leaf = mean.clone().requires_grad_(True)
    extra = 2.0 * (greedy * (leaf - actions)).square().mean()
    (expected,) = torch.autograd.grad(extra, leaf)
    assert float(loss - base_loss) == pytest.approx(float(extra.detach()), rel=1e-12)
    torch.testing.assert_close(gradient - base_gradient, expected, rtol=0, atol=1e-12)


def test_ppo_clipped_loss_hand_computed():
    """Ratios 1.5, 0.5, 1.1 (mu = 0, s = 1, a = 0.1: the old log-probabilities set the ratio)."""
    ratio = torch.tensor([1.5, 0.5, 1.1], dtype=torch.float64)
    advantages = torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    actions = torch.full((3,), 0.1, dtype=torch.float64)
    log_probs = gaussian_log_prob(actions, torch.zeros(3, dtype=torch.float64), 1.0) - ratio.log()
    batch = RolloutSamples(None, actions, log_probs, None, advantages, None, None)
    loss, d_mean, clip_fraction = actor_loss_and_mean_gradient(torch.zeros(3, dtype=torch.float64), batch, 1.0, 0.2)
    # min(1.5, 1.2) = 1.2; min(0.5, 0.8) = 0.5; min(-1.1, -1.1) = -1.1 -> mean 0.2
    assert loss == pytest.approx(-0.2, abs=1e-12) and clip_fraction == pytest.approx(2 / 3)
    # d loss / d ratio: clipped from above with A > 0: none; otherwise -A / n; d ratio / d mu = ratio (a - mu) / s^2
    assert d_mean.tolist() == pytest.approx([0.0, -1.0 / 3 * 0.5 * 0.1, 1.0 / 3 * 1.1 * 0.1], abs=1e-12)
    value = gaussian_log_prob(torch.tensor([0.3]), torch.tensor([0.1]), 0.5)
    assert float(value) == pytest.approx(float(torch.distributions.Normal(0.1, 0.5).log_prob(torch.tensor(0.3))), abs=1e-6)


def test_mean_bound_penalty_pulls_a_saturated_mean_back():
    """Past |mu| = 1 + s every sample clips alike and the surrogate is flat; the penalty restores mu."""
    torch.manual_seed(0)
    actor = Actor(4, [8], torch.zeros(4, dtype=torch.float64), torch.ones(4, dtype=torch.float64))
    with torch.no_grad():
        actor.body[-1].bias.fill_(3.0)                           # mu ~ 3: sigma = 1 for any sample
    network = FlatMLP(actor)
    observations = torch.randn(64, 4, dtype=torch.float64)
    zeros = torch.zeros(64, dtype=torch.float64)
    batch = RolloutSamples(observations, torch.full((64,), 3.0, dtype=torch.float64), zeros, zeros, zeros, zeros, None)
    before = actor(observations).mean().item()
    for penalty, moves in ((0.0, False), (10.0, True)):
        mean, _, cache = network.forward(observations)
        _, d_mean, _ = actor_loss_and_mean_gradient(mean, batch, 0.3, 0.2, penalty)
        network.flat.sub_(0.01 * network.backward(cache, d_mean))       # one SGD step
        network.write_back()
        after = actor(observations).mean().item()
        assert (after < before - 1e-3) == moves, (penalty, before, after)
        before = after


def test_hjb_losses_hand_computed_for_a_linear_critic():
    """V(s) = c + g . s (a critic with no hidden layer): the HJB terms by hand."""
    params = PlantParameters(nx=3, dt=0.5, diffusion=0.01, resistance=2.0, inlet_temperature=-5.0, heat_rate=0.1,
                             fourier_modes=3)
    gamma, dx, D, R, k, U = 0.99, 0.5, 0.01, 2.0, 0.1, -5.0
    u = np.array([1.0, 0.0, -1.0])
    w = np.array([-4.0, -3.0, -1.0])
    g = np.array([0.1, -0.2, 0.3, 0.05, -0.1, 0.15])
    critic = Critic(6, [], torch.zeros(6, dtype=torch.float64), torch.ones(6, dtype=torch.float64))
    with torch.no_grad():
        critic.body[0].weight.copy_(torch.tensor(g)[None])
        critic.body[0].bias.fill_(0.7)
    reward = -0.25
    # by hand: Neumann ghost nodes, upwind w_x with the inlet value, h = exp(k u)
    lap = np.array([2 * (u[1] - u[0]), u[0] - 2 * u[1] + u[2], 2 * (u[1] - u[2])]) / dx**2
    u_dot = D * lap + np.exp(k * u) + (w - u) / R
    w_exchange = (u - w) / R
    w_slope = np.array([w[0] - U, w[1] - w[0], w[2] - w[1]]) / dx
    s = np.concatenate([u, w])
    value = 0.7 + g @ s
    switch = np.dot(g[3:], w_slope)
    residual = (gamma - 1) * value + reward + gamma * params.dt * (np.dot(g[:3], u_dot) + np.dot(g[3:], w_exchange)
                                                                   + max(0.0, -switch))
    anchor = np.concatenate([np.zeros(3), np.full(3, -R)])
    anchor_value = 0.7 + g @ anchor
    observation = torch.tensor(s[None], dtype=torch.float64)
    drift, direction = physics_terms(observation.numpy(), params)
    tangents = torch.from_numpy(np.stack([drift, direction], axis=1))
    losses, _ = HJBLoss(params, gamma, 1.0)(FlatMLP(critic), observation, torch.tensor([reward], dtype=torch.float64),
                                            tangents)
    assert float(losses["mse_f"]) == pytest.approx(residual**2, rel=1e-12)
    assert float(losses["mse_u"]) == pytest.approx(anchor_value**2, rel=1e-12)
    assert float(losses["mse_n"]) == pytest.approx(np.sum(g**2), rel=1e-12)
    assert float(losses["total"]) == pytest.approx(residual**2 + anchor_value**2 + np.sum(g**2), rel=1e-12)


def linear_critic(weights: torch.Tensor) -> Critic:
    """V(s) = weights . s: a critic with no hidden layer and no normalisation."""
    dimension = len(weights)
    critic = Critic(dimension, [], torch.zeros(dimension, dtype=torch.float64), torch.ones(dimension, dtype=torch.float64))
    with torch.no_grad():
        critic.body[0].weight.copy_(weights[None])
        critic.body[0].bias.zero_()
    return critic


def test_greedy_controller_sign_on_constructed_case():
    params = PlantParameters()
    nx = params.nx
    u = np.ones(nx)
    w = params.inlet_temperature + 6.0 * params.x          # coolant warms along the pipe: B W > 0
    observation = torch.tensor(np.concatenate([u, w])[None], dtype=torch.float64)
    prefers_cold = linear_critic(torch.cat([torch.zeros(nx), -torch.ones(nx)]).double())   # dV/dw < 0
    prefers_warm = linear_critic(torch.cat([torch.zeros(nx), torch.ones(nx)]).double())    # dV/dw > 0
    _, switch = switching_function(prefers_cold, observation, params)
    assert float(switch) == pytest.approx(-np.sum(np.diff(np.concatenate([[params.inlet_temperature], w]))) / params.dx)
    assert float(greedy_sigma(prefers_cold, observation, params)) == 1.0   # flush the warm coolant out
    assert float(greedy_sigma(prefers_warm, observation, params)) == 0.0
    faster = params.replace(coolant_speed=0.5)                              # B W scales with the coolant speed
    assert float(switching_function(prefers_cold, observation, faster)[1]) == pytest.approx(0.5 * float(switch))
    from packcool_trainer.train import build_algorithm

    learner = build_algorithm(TrainConfig(algorithm="hjb-vi", dtype="float64"), params)
    for weights, action in ((-1.0, 1.0), (1.0, -1.0)):      # the trainer's greedy actions are the same law
        learner.critic_net = FlatMLP(linear_critic(torch.cat([torch.zeros(nx), torch.full((nx,), weights)]).double()))
        assert float(learner.act(observation.numpy(), 1.0).actions[0]) == action


def test_short_ppo_training_improves_on_its_initial_policy(tmp_path, data_dir):
    """40k PPO steps on random ICs beat the untrained actor (sigma ~ 0.5) on 6 fixed scoring ICs, in the median of
    3 seeds: one short run's score spreads widely with the seed (seeds 0-2: -2859, -2226, -4718 against an untrained
    -3898), so one seed's pass would pin an arithmetic path, not the machinery.

    With the paper's lambda = 0.95, whose short-horizon advantages improve fastest at first (our
    default lambda = 1 dips before it climbs, around 100k steps): this checks the update machinery. The critic
    steps in this process (the critic process gives the same networks, tests/test_critic_worker.py, and on a busy
    2-CPU machine it doubled this test's time)."""
    params = PlantParameters()
    ics = load_initial_conditions(data_dir / "ics_public.npz")[:6]
    gains = []
    for seed in range(3):
        out = tmp_path / f"seed-{seed}"
        config = TrainConfig(algorithm="ppo", seed=seed, steps=40_960, out=str(out), checkpoint_interval=1,
                             gae_lambda=0.95, tensorboard=False, validation=False, critic_process=False)
        Trainer(config, params).save(tmp_path / "start.pt")                       # the untrained networks
        initial = evaluate_policy(ActorPolicy(load_checkpoint(tmp_path / "start.pt"), "ppo"), ics, params).mean
        trained_run = train(config, params, progress=False)
        trained = evaluate_policy(ActorPolicy(load_checkpoint(out / "final.pt"), "ppo"), ics, params).mean
        assert trained_run.timesteps == 40_960
        gains.append(trained - initial)
    assert np.median(gains) > 300.0, gains
