"""The one configuration loader: ROS 2 parameter files (``node_name: ros__parameters:``) to Python.

Plain YAML parsing with no rclpy import, so CLIs, tests and nodes read the same files the same way.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from packcool_sim.plant import PlantConfigError, PlantParameters

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


class ConfigError(ValueError):
    """A configuration file is missing, unreadable or invalid; the message says which and why."""


def read_parameters(path: str | Path, node_name: str = "/**") -> dict[str, Any]:
    """The ``ros__parameters`` mapping for node_name (merged over the ``/**`` wildcard block)."""
    path = Path(path)
    try:
        document = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: configuration file not found") from None
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        raise ConfigError(f"{path}: not valid YAML{where}: {getattr(error, 'problem', error)}") from None
    if not isinstance(document, dict):
        raise ConfigError(f"{path}: expected a mapping of node names to 'ros__parameters', got {type(document).__name__}")
    merged: dict[str, Any] = {}
    for name in ("/**", node_name):
        block = document.get(name)
        if block is None:
            continue
        if not isinstance(block, dict) or not isinstance(block.get("ros__parameters"), dict):
            raise ConfigError(f"{path}: '{name}' must contain a 'ros__parameters' mapping")
        merged.update(block["ros__parameters"])
    return merged


def flatten(parameters: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mapping -> dotted ROS parameter names ({'plant': {'nx': 1}} -> {'plant.nx': 1})."""
    flat: dict[str, Any] = {}
    for key, value in parameters.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, name + "."))
        else:
            flat[name] = value
    return flat


def plant_from_mapping(values: dict[str, Any], source: str = "plant", stepper_limit: bool = True) -> PlantParameters:
    """Validated PlantParameters from a plain mapping; errors name the source. ``stepper_limit=False``: a plant
    description beyond the stepper's v dt / dx <= 1 (an identified plant; models of it sub-step)."""
    try:
        return PlantParameters.from_dict(values, stepper_limit=stepper_limit)
    except (PlantConfigError, TypeError) as error:
        raise ConfigError(f"{source}: {error}") from None


def load_plant(path: str | Path | None = None, overrides: dict[str, Any] | None = None,
               stepper_limit: bool = True) -> PlantParameters:
    """PlantParameters from a plant file (default config/plant.yaml), with optional overrides."""
    path = Path(path) if path is not None else CONFIG_DIR / "plant.yaml"
    if path.is_dir():
        path = path / "plant.yaml"
    values = read_parameters(path).get("plant")
    if not isinstance(values, dict):
        raise ConfigError(f"{path}: expected a 'plant' mapping under ros__parameters")
    values = dict(values)
    values.update(overrides or {})
    return plant_from_mapping(values, str(path), stepper_limit)


def defaulted_physics(path: str | Path) -> tuple[str, ...]:
    """The grid, the step and the physical parameters (those a plant reports) that a plant file leaves to packcool's
    defaults: a hand-written file that omits one describes the paper's plant there, which a designer should hear of."""
    path = Path(path)
    values = read_parameters(path / "plant.yaml" if path.is_dir() else path).get("plant") or {}
    return tuple(name for name in ("nx", "dt", *PlantParameters.reported_names()) if name not in values)
