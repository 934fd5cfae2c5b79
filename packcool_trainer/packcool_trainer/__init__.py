"""packcool_trainer: PPO, HJB value iteration and HJBPPO, checkpoints and the trainer node."""
