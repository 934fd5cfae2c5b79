"""Training options: the one place they are defined (paper appendix E, plus the choices it leaves open).

Every field carries its help text. ``python -m packcool_trainer.train`` builds its flags from these
fields (``--gae-lambda`` for ``gae_lambda``), and the trainer node declares one ROS parameter per
field (``config/trainer.yaml``), so an option exists once and reaches both the same way.
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple, get_type_hints

from packcool_controller.names import ALGORITHMS

MALLOC_TRIM_THRESHOLD, MALLOC_MMAP_THRESHOLD = -1, -3     # glibc's mallopt parameters (malloc.h)


def keep_freed_memory() -> bool:
    """Let glibc's malloc keep freed blocks for reuse instead of returning them to the OS; False where there is no
    glibc's mallopt (the process then allocates as before).

    A training update frees and reallocates the same arrays every time (the horizon's tangents and tensors, 1.6 MB
    each; the kernels' work arrays). By default glibc maps blocks of that size fresh and unmaps them when freed (or
    trims its heap's top), so every update faults in and zeroes new pages: ~1,900 faults an HJBPPO update here (a
    VM), where one process's update took 87-89 ms against 66-81 ms with the blocks kept (interleaved runs; the
    tangents 4.5 to 2.0-2.6 ms, the tensors 3.5 to 0.7-1.0). Requests under 32 MiB are served from the heap, and up
    to 512 MiB of its free top is kept; the arithmetic is unchanged. The setting is the process's, for its life.
    """
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError, TypeError):        # TypeError: Windows has no CDLL(None)
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    applied = [mallopt(MALLOC_MMAP_THRESHOLD, 32 << 20), mallopt(MALLOC_TRIM_THRESHOLD, 512 << 20)]
    return all(applied)


def option(default: Any, help: str, **extra: Any) -> Any:
    """A dataclass field with its help text (and, for lists, a default factory)."""
    metadata = {"help": help, **extra}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=metadata)
    return field(default=default, metadata=metadata)


@dataclass
class TrainConfig:
    """Defaults follow the paper (appendix E, Algorithm 3) unless the help text says otherwise."""

    # the run
    algorithm: str = option("hjbppo", "ppo, hjb-vi or hjbppo", choices=ALGORITHMS, aliases=("--algo",))
    seed: int = option(0, "seed of the networks, the exploration and the plants' initial conditions")
    steps: int = option(1_000_000, "environment timesteps to train for")
    out: str = option("runs/train", "output folder: logs, checkpoint.pt, best.pt, final.pt")
    init_checkpoint: str = option("", "start the networks from this checkpoint's weights (critic, and actor where "
                                      "both have one); empty: random initialisation")
    checkpoint_interval: int = option(25, "updates between checkpoints (each also scored on the validation ICs)")
    validation: bool = option(True, "score every checkpoint's deployed policy on 20 held-out ICs; keep best.pt")
    tensorboard: bool = option(True, "write TensorBoard logs to OUT/tensorboard")
    threads: int = option(1, "torch intra-op threads (1 is fastest for 2 x 64 MLPs; the compiled training "
                             "kernels' BLAS always runs one)")
    critic_process: bool = option(True, "PPO/HJBPPO: the critic's minibatch steps run in a second process beside "
                                        "the actor's (a core each, same results as one process); needs 2 CPUs")
    overlap_collection: bool = option(True, "PPO/HJBPPO: collect the next horizon while the critic's update "
                                            "finishes (HJBPPO's greedy actions then read the critic of one update "
                                            "earlier; PPO's numbers are unchanged); off: Algorithm 2's order")
    dtype: str = option("float32", "training arithmetic: float32 (about 1.5x faster) or float64; checkpoints and "
                                   "controllers are float64 either way", choices=("float32", "float64"))
    # hyperparameters
    gamma: float = option(0.99, "discount per step (paper: 0.99)")
    gae_lambda: float = option(1.0, "GAE lambda (paper: 0.95; ours 1.0: with 0.95 PPO drifted to sigma = 1 on 2 "
                                    "of 3 seeds, docs/findings.md)")
    actor_lr: float = option(3e-4, "actor learning rate (Adam)")
    critic_lr: float = option(1e-3, "critic learning rate (Adam); 0: the critic is not trained (one given by "
                                    "--init-checkpoint stays as it is)")
    epochs: int = option(10, "passes over each horizon per update")
    minibatch_size: int = option(64, "transitions per gradient step")
    clip: float = option(0.2, "PPO clip epsilon")
    horizon: int = option(1024, "transitions per update, = n_envs x steps per plant")
    n_envs: int = option(8, "plants stepped together (batched vector env); our choice")
    hidden: list[int] = option([64, 64], "hidden layer widths of actor and critic (tanh)")
    reward_scale: float = option(0.01, "critic units: reward x this, returns ~ O(1); our choice (paper silent)")
    std_initial: float = option(0.3, "initial std s of the Gaussian exploration N(mu, s) (Algorithm 3)")
    std_decrement: float = option(0.01, "s -= this ...")
    std_decay_episodes: int = option(1000, "... every this many episodes ...")
    std_minimum: float = option(0.1, "... down to this")
    greedy_probability: float = option(0.5, "HJBPPO: P(greedy action) in Algorithm 3 (paper: 0.5)")
    greedy_decay_fraction: float = option(0.0, "HJBPPO: P(greedy) falls linearly to 0 over this fraction of the "
                                               "run; 0 keeps the paper's fixed probability")
    mean_bound_penalty: float = option(0.0, "actor loss + this x mean(relu(|mu| - 1 - s)^2): pulls back a mean "
                                            "past which every sample clips alike; 0: off (paper)")
    greedy_imitation_weight: float = option(0.0, "HJBPPO: actor loss + this x mean(greedy (mu - a_greedy)^2): the "
                                                 "actor also learns the HJB-greedy law's actions (not in the paper)")
    max_grad_norm: float = option(0.5, "gradient-norm clip (CleanRL / SB3 default); our choice")
    anneal_lr: bool = option(True, "learning rates decay linearly to 0 over the run (CleanRL's anneal_lr)")
    critic_return_weight: float = option(0.0, "HJB critics: weight of an extra regression on the GAE returns "
                                              "(paper: 0)")
    residual_scale: float = option(100.0, "HJB residual x this before squaring (eq. HJBLoss2): 1/dt, rate units; "
                                          "1 is the paper's weighting")

    @property
    def n_steps(self) -> int:
        return self.horizon // self.n_envs

    @property
    def torch_dtype(self):
        import torch

        return getattr(torch, self.dtype)

    def apply_threads(self) -> None:
        """``threads`` intra-op threads in torch, one in the BLAS that the compiled training kernels' products
        call: scipy's OpenBLAS starts one spinning thread per CPU, which on these small matrices only
        contends (measured 7-30x slower with 2, worse beside the critic process), and a different thread
        count in the critic process would give other sums than one process. Also keeps freed memory for reuse
        (``keep_freed_memory``)."""
        import scipy.linalg.cython_blas  # noqa: F401  (loaded now, so that the limit reaches it)
        import torch
        from threadpoolctl import threadpool_limits

        torch.set_num_threads(self.threads)
        threadpool_limits(1, user_api="blas")
        keep_freed_memory()

    def validate(self) -> None:
        """Raise ValueError (one line) for an option no run can use."""
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be float32 or float64, got {self.dtype!r}")
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm must be one of {', '.join(ALGORITHMS)}, got {self.algorithm!r}")
        positive = ("steps", "checkpoint_interval", "threads", "epochs", "minibatch_size", "horizon", "n_envs",
                    "std_decay_episodes")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.horizon % self.n_envs:
            raise ValueError(f"horizon {self.horizon} must be a multiple of n_envs {self.n_envs}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if not 0 <= self.gae_lambda <= 1:
            raise ValueError(f"gae_lambda must be in [0, 1], got {self.gae_lambda}")
        if not 0.0 <= self.greedy_probability <= 1.0:
            raise ValueError(f"greedy_probability must lie in [0, 1], got {self.greedy_probability}")
        if not 0.0 <= self.greedy_decay_fraction <= 1.0:
            raise ValueError(f"greedy_decay_fraction must lie in [0, 1], got {self.greedy_decay_fraction}")
        nonnegative = ("mean_bound_penalty", "critic_return_weight", "std_decrement", "residual_scale",
                       "greedy_imitation_weight", "critic_lr")
        for name in nonnegative:
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {getattr(self, name)}")
        for name in ("actor_lr", "clip", "std_initial", "std_minimum", "reward_scale", "max_grad_norm"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0.0):
                raise ValueError(f"{name} must be a finite number > 0, got {getattr(self, name)}")
        if not self.hidden or any(width < 1 for width in self.hidden):
            raise ValueError(f"hidden must list positive layer widths, got {self.hidden}")

    def learning_rate_fraction(self, progress: float) -> float:
        """Fraction of the initial learning rates after ``progress`` (0..1) of the run."""
        return max(0.0, 1.0 - progress) if self.anneal_lr else 1.0

    def action_std(self, episodes: int) -> float:
        """Algorithm 3's schedule: s = max(s_min, s_0 - 0.01 * floor(episodes / 1000))."""
        return max(self.std_minimum, self.std_initial - self.std_decrement * (episodes // self.std_decay_episodes))

    def greedy_probability_at(self, progress: float) -> float:
        """HJBPPO's P(greedy) after ``progress`` (0..1) of the run."""
        if self.greedy_decay_fraction <= 0.0:
            return self.greedy_probability
        return self.greedy_probability * max(0.0, 1.0 - progress / self.greedy_decay_fraction)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TrainConfig:
        """Build from a mapping of field names (unknown names are an error)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"unknown training option(s): {', '.join(unknown)}")
        return cls(**values)


def config_fields() -> list[tuple[dataclasses.Field, type]]:
    """(field, resolved type) of every TrainConfig option, in declaration order."""
    hints = get_type_hints(TrainConfig)
    return [(f, hints[f.name]) for f in dataclasses.fields(TrainConfig)]


class OptionHelp(NamedTuple):
    """One option as a node's --help lists it (the fields packcool_ros.ros_common.node_help reads)."""

    name: str
    default: object
    description: str
    value_range: tuple[float, float] | None = None


def HELP_PARAMETERS() -> list[OptionHelp]:  # noqa: N802  (the name node_help looks for)
    """The trainer node's parameters from TrainConfig, for ``packcool-trainer --help``."""
    return [OptionHelp(item.name, item.default if item.default is not dataclasses.MISSING else item.default_factory(),
                       item.metadata["help"]) for item, _ in config_fields()]


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per TrainConfig field, its help from the field's help text and default."""
    for item, kind in config_fields():
        default = item.default if item.default is not dataclasses.MISSING else item.default_factory()
        text = item.metadata["help"]
        if kind is bool:
            parser.add_argument(flag(item.name), dest=item.name, action=argparse.BooleanOptionalAction,
                                default=default, help=text)
        elif kind == list[int]:
            parser.add_argument(flag(item.name), dest=item.name, type=int, nargs="+", default=default, help=text)
        else:
            parser.add_argument(flag(item.name), *item.metadata.get("aliases", ()), dest=item.name, type=kind,
                                default=default, help=text, choices=item.metadata.get("choices"))


def config_from_arguments(arguments: argparse.Namespace) -> TrainConfig:
    return TrainConfig(**{item.name: getattr(arguments, item.name) for item, _ in config_fields()})


def changed_options(stored: dict[str, Any], current: dict[str, Any], ignored: tuple[str, ...] = ()
                    ) -> dict[str, tuple[Any, Any]]:
    """{option: (stored value, current value)} for each option a resumed run changes (those in ``ignored`` aside),
    values compared as JSON stores them (tuples as lists)."""
    current = json.loads(json.dumps(current))
    return {key: (stored.get(key), value) for key, value in current.items()
            if key not in ignored and stored.get(key) != value}


def describe_changes(changes: dict[str, tuple[Any, Any]]) -> str:
    """``seed 0 -> 1, critic_lr 0.001 -> 0.0003`` for a note."""
    return ", ".join(f"{key} {old} -> {new}" for key, (old, new) in changes.items())
