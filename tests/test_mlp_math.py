"""The closed-form network passes and optimiser steps against autograd and torch.optim.

Training uses ``packcool_controller.mlp_math`` and ``packcool_trainer.algorithm`` instead of
autograd for speed; these tests pin them to what autograd and torch.optim.Adam compute.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from packcool_controller.mlp_math import FlatMLP
from packcool_controller.networks import Actor, Critic, default_normalisation
from packcool_sim.plant import PlantParameters
from packcool_trainer.algorithm import FlatAdam
from packcool_trainer.config import TrainConfig
from packcool_trainer.hjb import HJBLoss, anchor_state, physics_terms
from packcool_trainer.ppo import actor_gradient, actor_loss_and_mean_gradient, gaussian_log_prob
from packcool_trainer.rollout import RolloutSamples

PARAMS = PlantParameters(nx=11, fourier_modes=4)


def networks(kind=Critic, hidden=(16, 16), seed=0):
    torch.manual_seed(seed)
    centre, scale = default_normalisation(PARAMS)
    fast = kind(2 * PARAMS.nx, list(hidden), centre, scale)
    reference = kind(2 * PARAMS.nx, list(hidden), centre, scale)
    with torch.no_grad():                       # non-trivial weights (the actor's output layer starts at ~0)
        for parameter in fast.parameters():
            parameter.copy_(torch.randn_like(parameter) * 0.3)
    reference.load_state_dict(fast.state_dict())
    return FlatMLP(fast), reference


def flat_gradient(module: nn.Module, loss: torch.Tensor) -> torch.Tensor:
    return torch.cat([g.reshape(-1) for g in torch.autograd.grad(loss, list(module.parameters()))])


def states(rows: int, seed: int = 1) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    u = 2.0 * torch.randn(rows, PARAMS.nx, generator=generator, dtype=torch.float64)
    w = PARAMS.inlet_temperature + 2.0 * torch.rand(rows, PARAMS.nx, generator=generator, dtype=torch.float64)
    return torch.cat([u, w], dim=1)


@pytest.mark.parametrize("hidden", [(16, 16), (8,), (12, 10, 6)])
def test_value_directional_derivatives_and_their_gradients_match_autograd(hidden):
    fast, reference = networks(hidden=hidden)
    x = states(9)
    tangents = torch.randn(2, 9, x.shape[1], dtype=torch.float64)
    dy, dt = torch.randn(9, dtype=torch.float64), torch.randn(2, 9, dtype=torch.float64)
    y, ydot, cache = fast.forward(x, tangents)
    grad = fast.backward(cache, dy, dt).clone()
    xr = x.clone().requires_grad_(True)
    value = reference(xr)
    (input_gradient,) = torch.autograd.grad(value.sum(), xr, create_graph=True)
    ydot_reference = (input_gradient[None] * tangents).sum(-1)
    expected = flat_gradient(reference, (dy * value).sum() + (dt * ydot_reference).sum())
    torch.testing.assert_close(y, value.detach(), rtol=0, atol=1e-12)
    torch.testing.assert_close(ydot, ydot_reference.detach(), rtol=0, atol=1e-12)
    torch.testing.assert_close(grad, expected, rtol=0, atol=1e-11)
    y_only, none, cache = fast.forward(x)                   # no tangents: plain backprop
    assert none is None
    torch.testing.assert_close(fast.backward(cache, dy), flat_gradient(reference, (dy * reference(x)).sum()),
                               rtol=0, atol=1e-12)


def test_all_directions_at_one_state_give_the_input_gradient_and_accumulate():
    fast, reference = networks()
    x = states(1)
    unit = torch.eye(x.shape[1], dtype=torch.float64)[:, None]          # D directions at one state
    y, gradient, cache = fast.forward(x, unit)
    xr = x.clone().requires_grad_(True)
    (expected,) = torch.autograd.grad(reference(xr).sum(), xr, create_graph=True)
    torch.testing.assert_close(gradient[:, 0], expected[0].detach(), rtol=0, atol=1e-12)
    before = fast.backward(*fast.forward(x)[2:], torch.ones(1, dtype=torch.float64)).clone()
    total = fast.backward(cache, 2.0 * y, 2.0 * gradient, accumulate=True)
    loss = reference(x).sum() + reference(xr).square().sum() + expected.square().sum()
    torch.testing.assert_close(total, flat_gradient(reference, loss), rtol=0, atol=1e-11)
    assert not torch.equal(before, total)


def test_flat_copy_writes_back_to_and_reads_from_the_module():
    fast, reference = networks()
    fast.flat.add_(1.0)
    assert torch.equal(fast.module.body[0].bias, reference.body[0].bias)    # untouched until write_back
    torch.testing.assert_close(fast.biases[0], reference.body[0].bias + 1.0)
    fast.write_back()
    torch.testing.assert_close(fast.module.body[0].bias, reference.body[0].bias + 1.0)
    fast.module.load_state_dict(reference.state_dict())
    fast.read_from_module()
    torch.testing.assert_close(fast.flat, FlatMLP(reference).flat, rtol=0, atol=0)
    single = FlatMLP(reference, torch.float32)                       # the training precision
    x = states(5)
    torch.testing.assert_close(single.forward(x.float())[0].double(), reference(x).detach(), rtol=1e-5, atol=1e-5)


def hjb_reference(critic: nn.Module, observation, reward, params, gamma, residual_scale, returns, weight):
    """The HJB critic loss written with autograd (double backward), as the paper states it."""
    nx = params.nx
    drift, direction = (torch.from_numpy(a) for a in physics_terms(observation.numpy(), params))
    inputs = torch.cat([observation, anchor_state(params)]).requires_grad_(True)
    value = critic(inputs)
    (gradient,) = torch.autograd.grad(value.sum(), inputs, create_graph=True)
    batch = observation.shape[0]
    switch = (gradient[:batch, nx:] * direction[:, nx:]).sum(-1)
    hamiltonian = (gradient[:batch] * drift).sum(-1) + torch.relu(-switch)
    residual = (gamma - 1.0) * value[:batch] + reward + gamma * params.dt * hamiltonian
    total = (residual_scale * residual).square().mean() + value[batch:].square().mean() + gradient[batch:].square().sum()
    return total + weight * 0.5 * (value[:batch] - returns).square().mean()


@pytest.mark.parametrize("residual_scale,weight", [(100.0, 0.0), (1.0, 1.0)])
def test_hjb_loss_gradient_matches_autograd(residual_scale, weight):
    fast, reference = networks()
    observation = states(12, seed=3)
    reward, returns = -torch.rand(12, dtype=torch.float64), torch.randn(12, dtype=torch.float64)
    drift, direction = physics_terms(observation.numpy(), PARAMS)
    tangents = torch.from_numpy(np.stack([drift, direction], axis=1))
    losses, grad = HJBLoss(PARAMS, 0.99, residual_scale, weight)(fast, observation, reward, tangents, returns)
    expected_loss = hjb_reference(reference, observation, reward, PARAMS, 0.99, residual_scale, returns, weight)
    expected = flat_gradient(reference, expected_loss)
    if weight == 0.0:
        assert float(losses["total"]) == pytest.approx(float(expected_loss.detach()), rel=1e-12)
    torch.testing.assert_close(grad, expected, rtol=1e-10, atol=1e-11)


def test_hjb_kernel_in_float32_matches_the_float64_autograd_loss_and_gradient():
    """Training runs the HJB kernel in float32 with a rational tanh: its loss and gradient stay within
    float32 round-off of the float64 autograd reference, and the minibatch's columns may come in any
    order from anywhere in the horizon (the kernel gathers them)."""
    _, reference = networks(hidden=(64, 64))
    observation = states(40, seed=4)
    reward, returns = -torch.rand(40, dtype=torch.float64), torch.randn(40, dtype=torch.float64)
    drift, direction = physics_terms(observation.numpy(), PARAMS)
    tangents = torch.from_numpy(np.stack([drift, direction], axis=1))
    single = FlatMLP(reference, torch.float32)
    loss = HJBLoss(PARAMS, 0.99, 100.0, 0.0, torch.float32)
    horizon = loss.stack(single, observation.float(), tangents.float())          # (3, 41, D), anchor last
    columns = torch.randperm(40, generator=torch.Generator().manual_seed(2))[:24]
    losses, grad = loss.stacked(single, horizon, columns, reward.float()[columns], returns.float()[columns])
    expected_loss = hjb_reference(reference, observation[columns], reward[columns], PARAMS, 0.99, 100.0,
                                  returns[columns], 0.0)
    expected = flat_gradient(reference, expected_loss)
    assert losses["total"] == pytest.approx(float(expected_loss.detach()), rel=1e-4)
    assert float((grad.double() - expected).norm() / expected.norm()) < 1e-4


@pytest.mark.parametrize("dtype,tolerance", [(np.float32, 3e-7), (np.float64, 1e-15)])
def test_the_kernels_tanh_matches_numpy(dtype, tolerance):
    """The HJB kernel's tanh (rational for float32, expm1 form for float64) and its slope 1 - tanh^2."""
    from packcool_trainer.mlp_kernels import activate

    pre = np.concatenate([np.linspace(-12.0, 12.0, 4001), [0.0, 1e-9, -1e-9, 1e-30, 40.0, -40.0]]).astype(dtype)[None]
    value, slope = np.empty_like(pre), np.empty_like(pre)
    activate(pre, np.zeros(pre.shape[1], dtype), 1, value, slope)
    exact = np.tanh(pre.astype(np.float64))
    assert np.abs(value - exact).max() <= tolerance * 1.01
    assert np.all(np.abs(value - exact) <= tolerance * np.abs(exact) + 1e-45)          # relative, near 0 too
    np.testing.assert_allclose(slope, 1.0 - value.astype(np.float64) ** 2, rtol=0, atol=4 * tolerance)


@pytest.mark.parametrize("penalty", [0.0, 10.0])
def test_ppo_actor_gradient_matches_autograd(penalty):
    fast, reference = networks(Actor)
    observation = states(32, seed=5)
    with torch.no_grad():
        old_mean = reference(observation).squeeze(-1)
    std = 0.3
    generator = torch.Generator().manual_seed(0)
    actions = old_mean + std * torch.randn(32, generator=generator, dtype=torch.float64)
    actions[:4] = 2.5                                      # some samples far out (clipped ratios, saturated means)
    log_probs = gaussian_log_prob(actions, old_mean, std) + 0.3 * torch.randn(32, generator=generator, dtype=torch.float64)
    advantages = torch.randn(32, generator=generator, dtype=torch.float64)
    normalised = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    batch = RolloutSamples(observation, actions, log_probs, torch.zeros(32), normalised, torch.zeros(32), None)
    mean, _, cache = fast.forward(observation)
    loss, d_mean, _ = actor_loss_and_mean_gradient(mean, batch, std, 0.2, penalty)
    grad = fast.backward(cache, d_mean).clone()
    inputs = fast.normalise(observation)[0]                       # training passes take input units
    kernel_loss, _ = actor_gradient(fast.flat.numpy(), fast.grad.numpy(), fast.layer_sizes, inputs.numpy(),
                                    actions.numpy(), log_probs.numpy(), normalised.numpy(), np.zeros(32), std, 0.2,
                                    penalty, 0.0)
    assert kernel_loss == pytest.approx(loss, rel=1e-12)
    torch.testing.assert_close(fast.grad, grad, rtol=1e-12, atol=1e-14)       # the training step's compiled passes
    mean_reference = reference(observation).squeeze(-1)
    ratio = torch.exp(gaussian_log_prob(actions, mean_reference, std) - log_probs)
    expected_loss = -torch.min(ratio * normalised, torch.clamp(ratio, 0.8, 1.2) * normalised).mean()
    expected_loss = expected_loss + penalty * torch.relu(mean_reference.abs() - 1.0 - std).square().mean()
    assert float(loss) == pytest.approx(float(expected_loss.detach()), rel=1e-12)
    torch.testing.assert_close(grad, flat_gradient(reference, expected_loss), rtol=1e-10, atol=1e-12)


def test_flat_adam_and_clipping_match_torch():
    fast, reference = networks()
    optimizer = FlatAdam(fast.flat, lr=1e-3)
    torch_optimizer = torch.optim.Adam(reference.parameters(), lr=1e-3)
    x = states(16, seed=7)
    for step in range(5):
        y, _, cache = fast.forward(x)
        optimizer.lr = torch_optimizer.param_groups[0]["lr"] = 1e-3 * (1.0 - 0.1 * step)
        optimizer.step(fast.backward(cache, (y - 1.0) / 16), 0.5)
        torch_optimizer.zero_grad()
        (0.5 * (reference(x) - 1.0).square().mean()).backward()
        nn.utils.clip_grad_norm_(reference.parameters(), 0.5)
        torch_optimizer.step()
    expected = torch.cat([p.detach().reshape(-1) for p in reference.parameters()])
    torch.testing.assert_close(fast.flat, expected, rtol=0, atol=1e-13)
    state = optimizer.state_dict()
    again = FlatAdam(fast.flat.clone(), lr=0.0)
    again.load_state_dict(state)
    assert again.steps == 5 and torch.equal(again.exp_avg_sq, optimizer.exp_avg_sq)


def test_config_rejects_options_no_run_can_use():
    for bad in ({"n_envs": 0}, {"checkpoint_interval": 0}, {"steps": 0}, {"steps": -1}, {"actor_lr": 0.0},
                {"hidden": []}, {"greedy_decay_fraction": 1.5}, {"algorithm": "sac"}):
        with pytest.raises(ValueError):
            TrainConfig(**bad).validate()


@pytest.mark.parametrize("algorithm", ["ppo", "hjbppo", "hjb-vi"])
def test_compiled_collection_step_matches_the_torch_passes(algorithm):
    """The trainer's one-call ``act`` (algorithm.act_kernel) against the torch passes it replaced, in float64: the
    actor's mean plus the generator's noise, the critic's value, the greedy law's action from its switching
    function (greedy.switching_function) where the generator's uniform draw says greedy, the Gaussian log-probability."""
    from packcool_controller.greedy import switching_function
    from packcool_trainer.train import build_algorithm

    config = TrainConfig(algorithm=algorithm, dtype="float64", hidden=(16, 16), greedy_probability=0.5)
    learner = build_algorithm(config, PARAMS)
    with torch.no_grad():                       # non-trivial weights: the greedy law then both cools and waits
        for net in learner.networks():
            net.flat.copy_(torch.randn(net.flat.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64))
    rng = np.random.default_rng(3)
    observation = np.concatenate([rng.normal(0.0, 1.0, (64, PARAMS.nx)), rng.normal(-4.0, 1.0, (64, PARAMS.nx))], axis=1)
    std = 0.4
    state = learner.generator.get_state()
    chosen = learner.act(observation, std)
    learner.generator.set_state(state)
    tensor = torch.from_numpy(observation)
    inputs = learner.critic_net.normalise(tensor)[0]
    value, switch = switching_function(learner.critic_net, tensor, PARAMS, inputs=inputs)
    greedy_action = torch.where(switch < 0.0, 1.0, -1.0).double()
    torch.testing.assert_close(torch.from_numpy(chosen.values), value, rtol=0, atol=1e-12)
    if algorithm == "hjb-vi":
        assert chosen.greedy.all() and np.array_equal(chosen.actions, greedy_action.numpy())
        assert not chosen.log_probs.any()
        return
    mean = learner.actor_net.forward(inputs, normalised=True)[0]
    sample = mean + std * torch.randn(64, generator=learner.generator, dtype=torch.float64)
    use_greedy = (torch.rand(64, generator=learner.generator, dtype=torch.float64) < 0.5 if algorithm == "hjbppo"
                  else torch.zeros(64, dtype=torch.bool))
    action = torch.where(use_greedy, greedy_action, sample)
    assert np.array_equal(chosen.greedy, use_greedy.numpy())
    if algorithm == "hjbppo":
        assert 0 < use_greedy.sum() < 64 and 0 < (greedy_action > 0).sum() < 64
    torch.testing.assert_close(torch.from_numpy(chosen.actions), action, rtol=0, atol=1e-12)
    torch.testing.assert_close(torch.from_numpy(chosen.log_probs), gaussian_log_prob(action, mean, std), rtol=0,
                               atol=1e-12)


@pytest.mark.parametrize("imitation", [0.0, 2.0])
def test_compiled_epochs_match_a_minibatch_loop_of_the_torch_passes(imitation):
    """ppo.actor_epochs and ppo.value_epochs (an update's minibatch steps in one compiled call each) against the
    loop they replaced, in float64: per minibatch of each epoch's order (a short last one too) the advantages
    normalised over that minibatch (torch.std_mean), the surrogate's d/dmu (actor_loss_and_mean_gradient), the
    gradient by FlatMLP.backward and the clipped Adam step (FlatAdam); networks, moments and diagnostics agree."""
    from packcool_trainer.algorithm import FlatAdam
    from packcool_trainer.ppo import actor_epochs, value_epochs

    generator = torch.Generator().manual_seed(5)
    fast_actor, _ = networks(Actor, seed=2)
    reference_actor, _ = networks(Actor, seed=2)
    fast_critic, _ = networks(Critic, seed=3)
    reference_critic, _ = networks(Critic, seed=3)
    count, batch_size, std, lr, max_norm = 70, 16, 0.4, 3e-3, 0.5
    observations = torch.randn(count, 2 * PARAMS.nx, generator=generator, dtype=torch.float64)
    greedy = (torch.rand(count, generator=generator) < 0.4).double()
    actions = torch.where(greedy > 0, torch.sign(torch.randn(count, generator=generator, dtype=torch.float64)),
                          torch.randn(count, generator=generator, dtype=torch.float64))
    log_probs = torch.randn(count, generator=generator, dtype=torch.float64) - 1.0
    advantages = 3.0 * torch.randn(count, generator=generator, dtype=torch.float64) + 1.0
    returns = torch.randn(count, generator=generator, dtype=torch.float64)
    orders = torch.stack([torch.randperm(count, generator=generator) for _ in range(3)])

    optimisers = {"actor": FlatAdam(reference_actor.flat, lr), "critic": FlatAdam(reference_critic.flat, lr)}
    actor_losses, clip_fractions, value_losses = [], [], []
    for order in orders:
        for start in range(0, count, batch_size):
            rows = order[start:start + batch_size]
            std_rows, mean_rows = torch.std_mean(advantages[rows])
            batch = RolloutSamples(observations[rows], actions[rows], log_probs[rows], torch.zeros(len(rows)),
                                   (advantages[rows] - mean_rows) / (std_rows + 1e-8), returns[rows], greedy[rows])
            mean, _, cache = reference_actor.forward(batch.observations, normalised=True)
            loss, d_mean, clip_fraction = actor_loss_and_mean_gradient(mean, batch, std, 0.2, 0.1, imitation)
            optimisers["actor"].step(reference_actor.backward(cache, d_mean), max_norm)
            actor_losses.append(loss)
            clip_fractions.append(clip_fraction)
            value, _, cache = reference_critic.forward(batch.observations, normalised=True)
            error = value - batch.returns
            optimisers["critic"].step(reference_critic.backward(cache, error / len(rows)), max_norm)
            value_losses.append(float(0.5 * error.square().mean()))

    compiled = {"actor": FlatAdam(fast_actor.flat, lr), "critic": FlatAdam(fast_critic.flat, lr)}
    loss, clip_fraction = actor_epochs(*compiled["actor"].arrays[:1], fast_actor.grad.numpy(),
                                       *compiled["actor"].arrays[1:], fast_actor.layer_sizes, observations.numpy(),
                                       actions.numpy(), log_probs.numpy(), advantages.numpy(), greedy.numpy(),
                                       orders.numpy(), batch_size, std, 0.2, 0.1, imitation, lr, 0.9, 0.999, 1e-8,
                                       max_norm, True)
    value_loss = value_epochs(*compiled["critic"].arrays[:1], fast_critic.grad.numpy(), *compiled["critic"].arrays[1:],
                              fast_critic.layer_sizes, observations.numpy(), returns.numpy(), orders.numpy(),
                              batch_size, lr, 0.9, 0.999, 1e-8, max_norm, True)
    assert loss == pytest.approx(np.mean(actor_losses), rel=1e-10)
    assert clip_fraction == pytest.approx(np.mean(clip_fractions), rel=1e-12) and 0.0 < clip_fraction < 1.0
    assert value_loss == pytest.approx(np.mean(value_losses), rel=1e-10)
    for name, fast, reference in (("actor", fast_actor, reference_actor), ("critic", fast_critic, reference_critic)):
        assert not torch.equal(fast.flat, networks(Actor if name == "actor" else Critic, seed=2 if name == "actor"
                                                   else 3)[0].flat)           # the steps moved the parameters
        torch.testing.assert_close(fast.flat, reference.flat, rtol=0, atol=1e-10)
        torch.testing.assert_close(compiled[name].exp_avg_sq, optimisers[name].exp_avg_sq, rtol=1e-9, atol=1e-16)
        assert compiled[name].steps == optimisers[name].steps == 3 * 5
