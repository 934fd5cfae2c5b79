"""The names of the controllers and of the training algorithms, defined once.

Light on purpose (no torch import): the launcher's and the CLIs' option choices import these.
"""

ALGORITHMS = ("ppo", "hjb-vi", "hjbppo")
POLICY_NAMES = ("hjbppo", "hjb-greedy", "ppo", "hjb-vi", "constant", "pi", "bang-bang", "mpc")
