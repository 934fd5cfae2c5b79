"""The one checkpoint format: a torch file loadable with ``torch.load(weights_only=True)``.

Contents: format tag and version, algorithm, network shapes, actor/critic weights (with their
observation normalisation buffers), the plant parameters and grid trained on, steps trained, seed,
and (for --resume) the optimiser, RNG and environment state. Writes are atomic (temp + rename).

A plant-aware checkpoint names its ``plant_inputs``: the plant parameters its networks read after
the state (networks.PLANT_INPUTS); a file without the key (every file before them) has none.
An actor's checkpoint may carry a ``trigger`` (on, off): its policy cools once the actor's mean rises above
``on`` and stops once it falls below ``off`` (policies.ActorPolicy); a file without one runs the mean as it is.
"""

from __future__ import annotations

import io
import math
import os
import tempfile
import zipfile
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import torch

from packcool_controller.names import CHECKPOINT_ALGORITHMS
from packcool_controller.networks import Actor, Critic
from packcool_sim.plant import PlantConfigError, PlantParameters

FORMAT = "packcool-checkpoint"
VERSION = 1
PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"
# The checkpoint algorithms each learned policy runs. An actor policy runs its own algorithm's
# networks only (an hjbppo file must not score as ppo). hjb-greedy needs only a critic, so it takes
# any: its shipped one (pretrained/hjb-greedy.pt, algorithm hjb-greedy, no actor) is the critic
# packcool_trainer.greedy_dagger fits to the switching function; the HJB-trained critics of hjbppo
# and hjb-vi run too, and a ppo critic (fitted to returns) is accepted, but both make a poor
# switching function (docs/optimal-control.md). hjb-greedy files written before that label existed
# say hjb-vi.
CRITIC_POLICIES = ("hjb-vi", "hjb-greedy")   # run the critic's greedy law where there is no actor
POLICY_ALGORITHMS: dict[str, tuple[str, ...]] = {"hjbppo": ("hjbppo",), "ppo": ("ppo",), "hjb-vi": ("hjb-vi",),
                                                 "hjb-greedy": ("hjb-greedy", "hjbppo", "hjb-vi", "ppo")}


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, truncated or does not fit; the message is one line."""


@dataclass
class Checkpoint:
    """A loaded checkpoint: networks ready for inference plus everything it was trained with."""

    algorithm: str
    plant: PlantParameters
    critic: Critic
    actor: Actor | None
    hidden: list[int]
    steps: int
    seed: int
    action_std: float
    reward_scale: float
    extra: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None
    plant_inputs: tuple[str, ...] = ()      # plant parameters the networks read after the state (plant-aware)
    trigger: tuple[float, float] | None = None   # (on, off) thresholds on the actor's mean (None: the mean itself)


def save_checkpoint(path: str | Path, *, algorithm: str, plant: PlantParameters, critic: Critic,
                    actor: Actor | None, steps: int, seed: int, action_std: float, reward_scale: float,
                    extra: dict[str, Any] | None = None, plant_inputs: tuple[str, ...] = (),
                    trigger: tuple[float, float] | None = None) -> Path:
    """Write atomically: a crash mid-write leaves the previous file intact."""
    if algorithm not in CHECKPOINT_ALGORITHMS:
        raise ValueError(f"algorithm must be one of {CHECKPOINT_ALGORITHMS}, got {algorithm!r}")
    _check_plant_inputs(plant_inputs, critic.obs_dim, plant, Path(path))
    if trigger is not None:
        check_trigger(trigger, actor is not None, Path(path))
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "algorithm": algorithm,
        "network": {"obs_dim": critic.obs_dim, "hidden": list(critic.hidden), "activation": "tanh"},
        "plant": plant.to_dict(),
        "grid": {"nx": plant.nx, "x0": 0.0, "dx": plant.dx},
        "critic": critic.state_dict(),
        "actor": actor.state_dict() if actor is not None else None,
        "steps": int(steps),
        "seed": int(seed),
        "action_std": float(action_std),
        "reward_scale": float(reward_scale),
        "extra": extra or {},
    }
    if plant_inputs:
        payload["plant_inputs"] = list(plant_inputs)
    if trigger is not None:
        payload["trigger"] = [float(trigger[0]), float(trigger[1])]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.fchmod(descriptor, 0o666 & ~_umask())       # mkstemp makes 0600; a checkpoint is an ordinary file
    try:
        with os.fdopen(descriptor, "wb") as handle:
            handle.write(buffer.getvalue())
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _require(condition: bool, path: Path, message: str) -> None:
    if not condition:
        raise CheckpointError(f"{path}: {message}")


def _damaged_member(path: Path) -> str | None:
    """The first member of a checkpoint's zip archive whose bytes fail their CRC (torch.load does not check them:
    a flipped bit in a tensor loads as a slightly different weight), or None; a file that is no zip archive is
    torch.load's to judge."""
    try:
        with zipfile.ZipFile(path) as archive:
            return archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError):
        return None


def load_checkpoint(path: str | Path, expect_algorithm: str | tuple[str, ...] | None = None) -> Checkpoint:
    """Load and validate; every failure is a CheckpointError with a one-line message."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    damaged = _damaged_member(path)
    if damaged is not None:
        raise CheckpointError(f"{path}: corrupt checkpoint ({damaged} fails its CRC check)")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for corrupt or truncated files; its text misleads here
        raise CheckpointError(f"{path}: not a readable checkpoint (corrupt or truncated?; {type(error).__name__})") from None
    _require(isinstance(payload, dict) and payload.get("format") == FORMAT, path, "not a packcool checkpoint")
    _require(payload.get("version") == VERSION, path, f"checkpoint version {payload.get('version')} is not {VERSION}")
    algorithm = payload.get("algorithm")
    _require(algorithm in CHECKPOINT_ALGORITHMS, path, f"unknown algorithm {algorithm!r}")
    if expect_algorithm is not None:
        expected = (expect_algorithm,) if isinstance(expect_algorithm, str) else tuple(expect_algorithm)
        _require(algorithm in expected, path, f"is a {algorithm} checkpoint, expected {' or '.join(expected)}")
    try:
        plant = PlantParameters.from_dict(payload["plant"], stepper_limit=False)   # a description: nothing steps it
        network = payload["network"]
        obs_dim, hidden = int(network["obs_dim"]), [int(h) for h in network["hidden"]]
        plant_inputs = tuple(payload.get("plant_inputs") or ())
        _check_plant_inputs(plant_inputs, obs_dim, plant, path)
        _check_grid(payload.get("grid"), plant, path)
        trigger = payload.get("trigger")
        if trigger is not None:
            check_trigger(trigger, payload.get("actor") is not None, path)
            trigger = (float(trigger[0]), float(trigger[1]))
        critic_state = payload["critic"]
        critic = Critic(obs_dim, hidden, critic_state["centre"], critic_state["scale"])
        critic.load_state_dict(critic_state)
        actor = None
        if payload.get("actor") is not None:
            actor_state = payload["actor"]
            actor = Actor(obs_dim, hidden, actor_state["centre"], actor_state["scale"])
            actor.load_state_dict(actor_state)
    except CheckpointError:
        raise
    except (KeyError, TypeError, ValueError, RuntimeError, PlantConfigError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise CheckpointError(f"{path}: checkpoint does not fit its own network description: {first[:200]}") from None
    for module in (critic, actor):
        if module is not None:
            module.eval()
            for parameter in module.parameters():
                _require(bool(torch.isfinite(parameter).all()), path, "network weights contain NaN or inf")
            _require(bool(torch.isfinite(module.centre).all() and (torch.isfinite(module.scale)
                                                                    & (module.scale > 0.0)).all()), path,
                     "input normalisation has a non-finite centre or a scale that is not a positive number")
    return Checkpoint(algorithm=algorithm, plant=plant, critic=critic, actor=actor, hidden=hidden,
                      steps=int(payload.get("steps", 0)), seed=int(payload.get("seed", -1)),
                      action_std=float(payload.get("action_std", 0.0)),
                      reward_scale=float(payload.get("reward_scale", 1.0)),
                      extra=payload.get("extra") or {}, path=path, plant_inputs=plant_inputs, trigger=trigger)


def check_trigger(trigger: object, has_actor: bool, path: Path) -> None:
    """A trigger is two finite thresholds (numbers, not strings or booleans) on the actor's mean, on >= off, in a
    checkpoint with an actor; a CheckpointError otherwise."""
    _require(has_actor, path, "a trigger acts on an actor's mean: this checkpoint has no actor")
    _require(isinstance(trigger, (list, tuple)) and len(trigger) == 2 and all(
        isinstance(value, (int, float)) and not isinstance(value, bool) for value in trigger), path,
             f"trigger must be two numbers (on, off), got {trigger!r}")
    _require(all(math.isfinite(value) for value in trigger) and trigger[0] >= trigger[1], path,
             f"trigger (on, off) must be two finite numbers with on >= off, got {tuple(trigger)}")


def _check_plant_inputs(plant_inputs: tuple[str, ...], obs_dim: int, plant: PlantParameters, path: Path) -> None:
    """Plant inputs are PlantParameters fields, each once, and the network reads 2 nx states plus them."""
    known = {item.name for item in fields(PlantParameters)}
    _require(all(isinstance(name, str) and name in known for name in plant_inputs) and
             len(set(plant_inputs)) == len(plant_inputs), path,
             f"plant_inputs {list(plant_inputs)}: need distinct plant parameter names")
    _require(obs_dim == 2 * plant.nx + len(plant_inputs), path,
             f"network input {obs_dim} does not match the plant grid 2 x {plant.nx}"
             + (f" plus {len(plant_inputs)} plant inputs" if plant_inputs else ""))


def _check_grid(grid: object, plant: PlantParameters, path: Path) -> None:
    """The stored grid, where there is one, is the plant's: nx nodes from a finite x0 at spacing dx > 0."""
    if grid is None:
        return
    _require(isinstance(grid, dict), path, "grid must be a mapping of nx, x0 and dx")
    nx, x0, dx = int(grid["nx"]), float(grid["x0"]), float(grid["dx"])
    _require(nx == plant.nx, path, f"grid has {nx} nodes, its plant {plant.nx}")
    _require(math.isfinite(x0) and math.isfinite(dx) and dx > 0, path,
             f"grid x0 {x0} and dx {dx}: need finite values and dx > 0")
    _require(math.isclose(dx, plant.dx, rel_tol=1e-9), path, f"grid dx {dx} is not its plant's {plant.dx}")


def check_algorithm(checkpoint: Checkpoint, policy: str) -> Checkpoint:
    """The checkpoint itself if ``policy`` runs its algorithm (POLICY_ALGORITHMS), else a one-line CheckpointError."""
    expected = POLICY_ALGORITHMS.get(policy)
    if expected is None:
        raise CheckpointError(f"policy {policy!r} takes no checkpoint")
    _require(checkpoint.algorithm in expected, checkpoint.path or Path("<checkpoint>"),
             f"is a {checkpoint.algorithm} checkpoint; policy {policy} runs {' or '.join(expected)} checkpoints only")
    _require(checkpoint.actor is not None or policy in CRITIC_POLICIES, checkpoint.path or Path("<checkpoint>"),
             f"{checkpoint.algorithm} checkpoint has no actor; policy {policy} runs its actor")
    return checkpoint


def load_for_policy(path: str | Path | None, policy: str) -> Checkpoint:
    """The checkpoint for a learned policy (``path``, or the shipped one when None), refused if of another algorithm."""
    return check_algorithm(load_checkpoint(path if path is not None else pretrained_path(policy)), policy)


def pretrained_path(policy: str) -> Path:
    """The shipped checkpoint for a learned policy name (hjb-greedy: the critic of packcool_trainer.greedy_dagger)."""
    name = {"hjbppo": "hjbppo", "ppo": "ppo", "hjb-vi": "hjb-vi", "hjb-greedy": "hjb-greedy"}.get(policy)
    if name is None:
        raise CheckpointError(f"no pretrained checkpoint for policy {policy!r}")
    return PRETRAINED_DIR / f"{name}.pt"


def save_for_inference(source: str | Path | Checkpoint, destination: str | Path,
                       extra: dict[str, Any] | None = None) -> Path:
    """The same checkpoint (a file, or one loaded) without its training state (optimiser moments, rollout state):
    what ships; ``extra``: what the shipped file says of itself (default: nothing)."""
    checkpoint = source if isinstance(source, Checkpoint) else load_checkpoint(source)
    return save_checkpoint(destination, algorithm=checkpoint.algorithm, plant=checkpoint.plant,
                           critic=checkpoint.critic, actor=checkpoint.actor, steps=checkpoint.steps,
                           seed=checkpoint.seed, action_std=checkpoint.action_std,
                           reward_scale=checkpoint.reward_scale, plant_inputs=checkpoint.plant_inputs,
                           trigger=checkpoint.trigger, extra=extra)
