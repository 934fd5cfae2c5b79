"""Training hyperparameters: the paper's appendix E, plus the choices it leaves open."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any


@dataclass
class TrainConfig:
    """Defaults follow the paper (appendix E, Algorithm 3) unless a comment says otherwise."""

    gamma: float = 0.99                 # discount
    # GAE parameter. Paper: 0.95. Ours: 1.0 (Monte-Carlo advantages over the gamma horizon). One
    # step of sigma moves the return by ~1e-3 of its noise, so the critic cannot resolve it; lambda
    # = 0.95 then credits only the next ~0.17 s, where cooling always pays, and PPO drifted to
    # sigma = 1 on 2 of 3 seeds (lambda 0.99 too); lambda = 1 follows the true, longer-term effect.
    gae_lambda: float = 1.0
    actor_lr: float = 3e-4
    critic_lr: float = 1e-3
    epochs: int = 10
    minibatch_size: int = 64
    clip: float = 0.2                   # PPO clip epsilon
    horizon: int = 1024                 # transitions per update, = n_envs * n_steps
    n_envs: int = 8                     # plants stepped together (batched vector env); our choice
    hidden: list[int] = field(default_factory=lambda: [64, 64])
    reward_scale: float = 0.01          # critic units: returns ~ O(1); our choice (paper silent)
    std_initial: float = 0.3            # s of N(mu, s), Algorithm 3
    std_decrement: float = 0.01         # s -= 0.01 ...
    std_decay_episodes: int = 1000      # ... every 1000 episodes
    std_minimum: float = 0.1            # ... down to 0.1
    greedy_probability: float = 0.5     # HJBPPO: P(i = 0) in Algorithm 3
    # HJBPPO: P(i = 0) falls linearly to 0 over this fraction of the run; None keeps the paper's fixed
    # 0.5. With 0.5 throughout, the actor learns to be the complement of a greedy law that seldom
    # cools (seed 2: greedy mean sigma 0.04, actor 0.30) and over-cools when deployed alone.
    greedy_decay_fraction: float | None = None
    # Actor loss + this x mean(relu(|mu| - 1 - s)^2). Past |mu| = 1 + s nearly every sample of
    # N(mu, s) clips to the same sigma and the surrogate has no gradient left; this pulls such a mean
    # back (the greedy phase of HJBPPO can push it there). 0: off (paper).
    mean_bound_penalty: float = 0.0
    max_grad_norm: float = 0.5          # gradient clipping (CleanRL / SB3 default); our choice
    # Learning rates decay linearly to 0 over the run (CleanRL's anneal_lr; paper silent). Without it
    # PPO's held-out score peaked near 330k steps and fell back (-1553 -> -2201 at 1M, seed 0); with
    # it the same seed kept improving to -1461 at 1M.
    anneal_lr: bool = True
    checkpoint_interval: int = 25       # updates between checkpoints (each also scored on the validation ICs)
    # HJB critics: weight of an extra regression on the GAE returns (paper: 0). The HJB critic alone
    # is a poor baseline for PPO's advantages: HJBPPO with no greedy actions at all (P = 0) reached
    # -4163 on the validation ICs at 384k steps where PPO's critic gave -1683.
    critic_return_weight: float = 0.0
    residual_scale: float = 100.0       # HJB residual x this before squaring (eq. HJBLoss2): 1/dt, rate units; our choice

    @property
    def n_steps(self) -> int:
        return self.horizon // self.n_envs

    def validate(self) -> None:
        if self.horizon % self.n_envs:
            raise ValueError(f"horizon {self.horizon} must be a multiple of n_envs {self.n_envs}")
        if not (0 < self.gamma <= 1 and 0 <= self.gae_lambda <= 1):
            raise ValueError("gamma must be in (0, 1] and gae_lambda in [0, 1]")
        if not 0.0 <= self.greedy_probability <= 1.0:
            raise ValueError(f"greedy_probability must lie in [0, 1], got {self.greedy_probability}")
        if self.greedy_decay_fraction is not None and not 0.0 < self.greedy_decay_fraction <= 1.0:
            raise ValueError(f"greedy_decay_fraction must lie in (0, 1], got {self.greedy_decay_fraction}")
        if self.mean_bound_penalty < 0.0 or self.critic_return_weight < 0.0:
            raise ValueError("mean_bound_penalty and critic_return_weight must be >= 0")
        if self.minibatch_size < 1 or self.epochs < 1:
            raise ValueError("minibatch_size and epochs must be >= 1")

    def learning_rate_fraction(self, progress: float) -> float:
        """Fraction of the initial learning rates after ``progress`` (0..1) of the run."""
        return max(0.0, 1.0 - progress) if self.anneal_lr else 1.0

    def action_std(self, episodes: int) -> float:
        """Algorithm 3's schedule: s = max(s_min, s_0 - 0.01 * floor(episodes / 1000))."""
        return max(self.std_minimum, self.std_initial - self.std_decrement * (episodes // self.std_decay_episodes))

    def greedy_probability_at(self, progress: float) -> float:
        """HJBPPO's P(greedy) after ``progress`` (0..1) of the run."""
        if self.greedy_decay_fraction is None:
            return self.greedy_probability
        return self.greedy_probability * max(0.0, 1.0 - progress / self.greedy_decay_fraction)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
