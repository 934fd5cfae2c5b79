"""Every shipped policy and PI on plants other than the one they were trained on.

    python scripts/robustness.py [--ics tests/data/ics_public.npz] [--json docs/robustness.json]

Plants: the default; D, R, U and the heat-generation rate k at +-50%; the PDE on nx = 51 and 201
(dt = 0.005 on 201 so that sigma dt / dx <= 1); the 8-cell lumped plant. States on another grid
are resampled to the policy's 101 nodes by linear interpolation, as the controller node does
(``make_policy(..., grid=...)``). Rewards are per 0.01 s of plant time, so every row is on the default's
scale. Prints a markdown table: cumulative reward (mean over the ICs), max pack temperature, and
how many episodes stayed bounded (no blow-up, |u| < 10 throughout).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from packcool_controller.evaluate import evaluate_policy
from packcool_controller.initial_conditions import load_initial_conditions
from packcool_controller.policies import make_policy
from packcool_sim.config import load_plant
from packcool_sim.lumped import LumpedPack
from packcool_sim.plant import Plant, PlantParameters, Stepper

REPO = Path(__file__).resolve().parent.parent
POLICIES = ("hjbppo", "hjb-greedy", "ppo", "hjb-vi", "pi")
BOUND = 10.0


def plants(default: PlantParameters) -> dict[str, Plant]:
    variants: dict[str, Plant] = {"default": Stepper(default)}
    for field, label in (("diffusion", "D"), ("resistance", "R"), ("inlet_temperature", "U"), ("heat_rate", "k")):
        for factor in (0.5, 1.5):
            variants[f"{label} x{factor:g}"] = Stepper(dataclasses.replace(default, **{field: getattr(default, field) * factor}))
    variants["nx = 51"] = Stepper(dataclasses.replace(default, nx=51))
    variants["nx = 201"] = Stepper(dataclasses.replace(default, nx=201, dt=0.005, episode_steps=2000))
    variants["lumped, 8 cells"] = LumpedPack(default)
    return variants


def controller(name: str, plant: Plant):
    """The policy for the plant it controls: its dt and parameters, its grid (learned policies resample
    its states onto their checkpoint's grid themselves)."""
    return make_policy(name, plant.params, grid=plant.x)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ics", type=Path, default=REPO / "tests" / "data" / "ics_public.npz")
    parser.add_argument("--json", type=Path, default=REPO / "docs" / "robustness.json")
    parser.add_argument("--policies", nargs="+", choices=POLICIES, default=list(POLICIES),
                        help="score only these (default: all); a subset's table is not docs/robustness.json's")
    args = parser.parse_args()
    policies = tuple(args.policies)
    default = load_plant()
    coefficients = load_initial_conditions(args.ics)
    report: dict[str, dict[str, dict[str, float]]] = {}
    for plant_name, plant in plants(default).items():
        report[plant_name] = {}
        for name in policies:
            policy = controller(name, plant)
            result = evaluate_policy(policy, coefficients, plant.params, plant=plant)
            total = result.per_ic * plant.params.dt / default.dt
            max_u = np.where(result.bounded, result.max_abs_temperature, np.inf)
            report[plant_name][name] = {"mean": float(total.mean()), "max_u": float(np.max(max_u)),
                                        "bounded": int(np.sum(max_u < BOUND)), "n": len(total)}
            print(f"{plant_name:16s} {name:11s} {total.mean():10.1f}  max u {np.max(max_u):8.2f}", flush=True)
    args.json.write_text(json.dumps(report, indent=2))
    header = "| plant | " + " | ".join(policies) + " |"
    print("\n" + header + "\n|" + "---|" * (len(policies) + 1))
    for plant_name, row in report.items():
        cells = [f"{row[n]['mean']:.0f} / {row[n]['max_u']:.1f} / {row[n]['bounded']}" for n in policies]
        print(f"| {plant_name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
