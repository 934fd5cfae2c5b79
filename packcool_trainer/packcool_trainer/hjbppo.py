"""HJBPPO (paper Algorithm 2 with the action selection of Algorithm 3).

Action selection, per plant and step: with probability P(greedy) (0.5 in the paper) the HJB-greedy
action (a = -sign(grad_W V . B W), eq. OptimalControlExperiment), else a ~ N(mu(s), s), clipped
to [-1, 1] by the environment. Both kinds are stored and train the actor (Algorithm 3's text).
Choice (paper silent): the stored log-probability of a greedy action is that of a = +-1 under the
Gaussian N(mu, s) at collection time, so PPO's ratio treats it like any other sample.

Options, off by default: ``greedy_decay_fraction`` lets P(greedy) fall to 0 early in the run,
``critic_return_weight`` adds return regression to the critic's J, ``mean_bound_penalty`` bounds
the actor mean, and ``greedy_imitation_weight`` adds a regression of the actor mean on the greedy
actions taken. The shipped HJBPPO (scripts/reproduce.py, SHIPPED) is the HJB-critic distillation
recipe: the critic is the shipped HJB-greedy critic held fixed (``init_checkpoint``, ``critic_lr``
0), Algorithm 3's mixture as written, and ``greedy_imitation_weight`` 10.

The update, top to bottom: advantages by GAE from the HJB-trained critic; then for each epoch and
minibatch, (1) the clipped surrogate step on the actor (Algorithm 2 steps 4-6), (2) one step on
J = MSE_f + MSE_u + MSE_n for the critic (steps 7-8).

Choice (the order of Algorithm 2's loop): with ``overlap_collection`` (the default) the next horizon is
collected while the critic's steps finish in the critic process, so that horizon's greedy actions read the
critic as it was when its last update began, one update older than Algorithm 2's; GAE's values are taken
again from the updated critic before the advantages (train.Trainer.bootstrap). The critic's epochs are the
longest part of an update, so this hides the collection behind them (HJBPPO ~1.25x faster; the seeds'
results against ``--no-overlap-collection``, Algorithm 2's order: docs/findings.md). With a frozen critic (the
shipped recipe) nothing changes.
"""

from __future__ import annotations

from packcool_trainer.hjb import HJBCriticMixin, HJBLoss
from packcool_trainer.ppo import PPO


class HJBPPO(HJBCriticMixin, PPO):
    """PPO actor + HJB critic, mixed greedy / Gaussian exploration (networks and optimisers as PPO's)."""

    name = "hjbppo"
    needs_physics = True

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.greedy_probability = self.config.greedy_probability      # Algorithm 3: P(i = 0), the greedy action
        self.imitation_weight = self.config.greedy_imitation_weight   # + w mean(greedy (mu - a)^2), ppo.surrogate_loss
        self.hjb_loss = HJBLoss(self.params, self.config.gamma, self.config.residual_scale,
                                self.config.critic_return_weight, self.dtype)

    def set_progress(self, progress: float) -> None:
        super().set_progress(progress)
        self.greedy_probability = self.config.greedy_probability_at(progress)
