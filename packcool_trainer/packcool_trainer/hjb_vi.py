"""HJB value iteration (paper Algorithm 1): a critic only, trained as a PINN, acting greedily.

Each update, top to bottom: run the greedy controller (eq. OptimalControlExperiment,
a = -sign(grad_W V . B W)) for a horizon; then for each epoch and minibatch, one gradient step on
J = MSE_f + MSE_u + MSE_n (eqs. HJBLoss2, HJBInitLoss, HJBNeumannLoss).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from packcool_controller.networks import Critic
from packcool_controller.policies import greedy_sigma
from packcool_sim.env import sigma_to_action
from packcool_sim.plant import PlantParameters
from packcool_trainer.config import TrainConfig
from packcool_trainer.hjb import hjb_losses
from packcool_trainer.rollout import RolloutBuffer


def critic_hjb_step(critic: Critic, optimizer: torch.optim.Optimizer, batch: dict[str, torch.Tensor],
                    params: PlantParameters, config: TrainConfig) -> dict[str, float]:
    """One gradient step on J(phi) = MSE_f + MSE_u + MSE_n (Algorithm 1 step 3-4, Algorithm 2 step 7-8)."""
    losses = hjb_losses(critic, batch["observations"], batch["rewards"], params, config.gamma,
                        batch["drift"], batch["coolant_slope"], config.residual_scale)
    total = losses["total"]
    if config.critic_return_weight > 0.0:   # optional TD(lambda) regression next to the HJB terms
        total = total + config.critic_return_weight * 0.5 * (critic(batch["observations"]) - batch["returns"]).square().mean()
    optimizer.zero_grad()
    total.backward()
    nn.utils.clip_grad_norm_(critic.parameters(), config.max_grad_norm)
    optimizer.step()
    values = {key: float(losses[key].detach()) for key in ("total", "mse_f", "mse_u", "mse_n")}
    return {"value_loss": values.pop("total"), **values, "hjb_residual": float(losses["residual"].abs().mean())}


class HJBValueIteration:
    """Algorithm 1: greedy control from the critic, critic trained on the HJB losses only."""

    name = "hjb-vi"

    def __init__(self, params: PlantParameters, config: TrainConfig, actor: None, critic: Critic,
                 generator: torch.Generator) -> None:
        self.params, self.config, self.actor, self.critic, self.generator = params, config, None, critic, generator
        self.critic_optimizer = torch.optim.Adam(critic.parameters(), lr=config.critic_lr, fused=True)

    def act(self, observation: torch.Tensor, std: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        action = sigma_to_action(greedy_sigma(self.critic, observation, self.params).numpy())
        return action, np.zeros_like(action), np.ones(action.shape, dtype=bool)

    def update(self, buffer: RolloutBuffer, std: float) -> dict[str, float]:
        stats: dict[str, list[float]] = {}
        for _ in range(self.config.epochs):
            for batch in buffer.minibatches(self.config.minibatch_size, self.generator):
                for key, value in critic_hjb_step(self.critic, self.critic_optimizer, batch, self.params,
                                                  self.config).items():
                    stats.setdefault(key, []).append(value)
        return {key: float(np.mean(values)) for key, values in stats.items()}

    def set_progress(self, progress: float) -> None:
        """Schedules after ``progress`` (0..1) of the run (learning-rate annealing)."""
        fraction = self.config.learning_rate_fraction(progress)
        for group in self.critic_optimizer.param_groups:
            group["lr"] = fraction * self.config.critic_lr

    def optimizer_state(self) -> dict:
        return {"critic": self.critic_optimizer.state_dict()}

    def load_optimizer_state(self, state: dict) -> None:
        self.critic_optimizer.load_state_dict(state["critic"])
