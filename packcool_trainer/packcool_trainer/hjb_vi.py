"""HJB value iteration (paper Algorithm 1): a critic only, trained as a PINN, acting greedily.

Each update, top to bottom: run the greedy controller (eq. OptimalControlExperiment,
a = -sign(grad_W V . B W)) for a horizon; then for each epoch and minibatch, one gradient step on
J = MSE_f + MSE_u + MSE_n (eqs. HJBLoss2, HJBInitLoss, HJBNeumannLoss; packcool_trainer.hjb).
"""

from __future__ import annotations

from packcool_trainer.algorithm import Algorithm
from packcool_trainer.hjb import HJBCriticMixin, HJBLoss


class HJBValueIteration(HJBCriticMixin, Algorithm):
    """Algorithm 1: greedy control from the critic, critic trained on the HJB losses only."""

    name = "hjb-vi"
    needs_physics = True
    greedy_probability = 1.0    # the greedy action at every plant

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.hjb_loss = HJBLoss(self.params, self.config.gamma, self.config.residual_scale,
                                self.config.critic_return_weight, self.dtype)
