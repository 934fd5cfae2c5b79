"""The names of the controllers and of the training algorithms, defined once.

Light on purpose (no torch import): the launcher's and the CLIs' option choices import these.
"""

ALGORITHMS = ("ppo", "hjb-vi", "hjbppo")
# What a checkpoint says made it: a training algorithm, or hjb-greedy for a critic alone fitted to the greedy
# law's switching function (packcool_trainer.greedy_dagger).
CHECKPOINT_ALGORITHMS = ALGORITHMS + ("hjb-greedy",)
POLICY_NAMES = ("hjbppo", "hjb-greedy", "ppo", "hjb-vi", "constant", "pi", "bang-bang", "mpc", "probe")
