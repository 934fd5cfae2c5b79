"""Every shipped policy and PI on plants other than the one they were trained on, beside each plant's optimum.

    python scripts/robustness.py [--ics tests/data/ics_public.npz] [--family 8] [--optimum-ics 20]
                                 [--checkpoint hjb-greedy=runs/family/best-greedy.pt] [--json docs/robustness.json]
                                 [--figure docs/robustness.png] [--only 'lumped, 8 cells' ...]

Plants: the default; D, R, U and the heat-generation rate k at +-50%; the PDE on nx = 51 and 201 (dt =
0.005 on 201 so that v dt / dx <= 1); the 8-cell lumped plant; and ``--family`` plants drawn from the
family the plant-aware controllers are trained over (packcool_sim.plant.family_member, with a seed no
training or selection uses). States on another grid are resampled to the policy's 101 nodes by linear
interpolation, as the controller node does; a plant-aware policy also reads the plant's parameters.
Rewards are per 0.01 s of plant time, so every row is on the default's scale. PI is built for each plant
(its dt); the thermostat is tuned on each plant as packcool-design tunes it (its set point and band: the
best of a grid on 10 tuning ICs, never the scored ones; packcool-design's default is 8). The optimum
(packcool_controller.optimal, cached under runs/cache) is computed for the PDE plants on the first
``--optimum-ics`` ICs, from the optimiser's own starts and from the closed-loop schedule of the policy
that scored best on each IC (a local optimiser: a policy's schedule can lie in a better basin); "gap" is
the policies' mean gap to it on those ICs. Prints a markdown table: mean cumulative reward (higher is
better), its change against PI, the gap to the optimum, and how many episodes stayed bounded (|u| < 10
throughout).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from packcool_controller.classical import tuned_thermostat
from packcool_controller.evaluate import evaluate_policy
from packcool_controller.initial_conditions import load_initial_conditions
from packcool_controller.policies import make_policy
from packcool_sim.cli import quiet_broken_pipe
from packcool_sim.config import load_plant
from packcool_sim.lumped import LumpedPack
from packcool_sim.plant import Plant, PlantParameters, Stepper, family_member

REPO = Path(__file__).resolve().parent.parent
POLICIES = ("hjbppo", "hjb-greedy", "ppo", "hjb-vi", "thermostat", "pi")
LEARNED = ("hjbppo", "hjb-greedy", "ppo", "hjb-vi")
BOUND = 10.0
FAMILY_SEED = 2026        # the family plants scored here; training draws with its run's seed, selection with 999


def plants(default: PlantParameters, family: int = 0) -> dict[str, Plant]:
    variants: dict[str, Plant] = {"default": Stepper(default)}
    for field, label in (("diffusion", "D"), ("resistance", "R"), ("inlet_temperature", "U"), ("heat_rate", "k")):
        for factor in (0.5, 1.5):
            variants[f"{label} x{factor:g}"] = Stepper(dataclasses.replace(default, **{field: getattr(default, field) * factor}))
    variants["nx = 51"] = Stepper(dataclasses.replace(default, nx=51))
    variants["nx = 201"] = Stepper(dataclasses.replace(default, nx=201, dt=0.005, episode_steps=2000))
    variants["lumped, 8 cells"] = LumpedPack(default)
    rng = np.random.default_rng(FAMILY_SEED)
    for index in range(family):
        member = family_member(rng, default)
        variants[f"family {index}"] = Stepper(member)
    return variants


def describe(params: PlantParameters, default: PlantParameters) -> str:
    """The parameters of a family plant that differ from the default, compactly."""
    short = {"diffusion": "D", "resistance": "R", "inlet_temperature": "U", "heat_rate": "k", "heat_offset": "a",
             "heat_capacity": "C", "coolant_speed": "v", "nx": "nx", "dt": "dt", "heat_generation": "h"}
    return ", ".join(f"{label} {getattr(params, name):.3g}" if not isinstance(getattr(params, name), str)
                     else f"{label} {getattr(params, name)}" for name, label in short.items()
                     if getattr(params, name) != getattr(default, name))


def checkpoint_overrides(items: list[str]) -> dict[str, Path]:
    """--checkpoint NAME=PATH pairs: score that checkpoint in place of the shipped one."""
    overrides = {}
    for item in items:
        name, _, path = item.partition("=")
        if name not in LEARNED or not path:
            raise SystemExit(f"error: --checkpoint {item!r}: need NAME=PATH with NAME one of {', '.join(LEARNED)}")
        overrides[name] = Path(path)
    return overrides


@quiet_broken_pipe
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ics", type=Path, default=REPO / "tests" / "data" / "ics_public.npz")
    parser.add_argument("--json", type=Path, default=REPO / "docs" / "robustness.json")
    parser.add_argument("--figure", type=Path, default=REPO / "docs" / "robustness.png",
                        help="bars of each learned policy against PI per plant (drawn at the end)")
    parser.add_argument("--policies", nargs="+", choices=POLICIES, default=list(POLICIES),
                        help="score only these (default: all); a subset's table is not docs/robustness.json's")
    parser.add_argument("--family", type=int, default=8, help="plants drawn from the family (0: none)")
    parser.add_argument("--optimum-ics", type=int, default=20,
                        help="ICs per PDE plant whose open-loop optimum is computed (0: no optimum; minutes per IC)")
    parser.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                        help="score this checkpoint for policy NAME in place of the shipped one (repeatable)")
    parser.add_argument("--only", nargs="+", metavar="PLANT", default=[],
                        help="score only these plants (names as in the table, e.g. 'lumped, 8 cells') and replace "
                             "their rows in --json, keeping the others")
    parser.add_argument("--figure-only", action="store_true",
                        help="score nothing: the table and the figure from the scores in --json")
    parser.add_argument("--rescore", action="store_true",
                        help="score only --policies and put them into --json's rows (of --only, or all), keeping the "
                             "other policies' scores and the optimum (where a rescored policy beats it on an IC, "
                             "refined from that policy's schedule; the gaps against it)")
    args = parser.parse_args()
    if args.figure_only:
        try:
            report = json.loads(args.json.read_text())
            first = next(iter(report.values()), None) if isinstance(report, dict) else None
            policies = tuple(name for name in POLICIES if isinstance(first, dict) and name in first)
            draw(report, policies, args.figure, f"{len(first['pi']['per_ic'])} ICs")
            print_table(report, policies)
        except BrokenPipeError:
            raise                          # the reader of stdout went away: quiet_broken_pipe's, not a bad file
        except (OSError, ValueError, KeyError, TypeError) as error:
            parser.error(f"--figure-only: {args.json} holds no robustness scores with PI's ({error!r})")
        return
    if args.family < 0 or args.optimum_ics < 0:
        parser.error("--family and --optimum-ics must be >= 0")
    overrides = checkpoint_overrides(args.checkpoint)
    policies = tuple(args.policies)
    default = load_plant()
    coefficients = load_initial_conditions(args.ics)
    optimum_count = min(args.optimum_ics, len(coefficients))
    variants = plants(default, args.family)
    report: dict[str, dict] = {}
    if args.only or args.rescore:
        unknown = [name for name in args.only if name not in variants]
        if unknown:
            parser.error(f"--only: no plant {unknown[0]!r}; the plants: {', '.join(variants)}")
        try:
            report = json.loads(args.json.read_text())
            if not (isinstance(report, dict) and all(isinstance(row, dict) for row in report.values())):
                raise ValueError("not a table of plants")
        except (OSError, ValueError) as error:
            parser.error(f"--only, --rescore: {args.json} holds no robustness table to update ({error!r})")
    selected = {name: plant for name, plant in variants.items() if not args.only or name in args.only}
    if args.rescore:
        problem = rows_scored_on(report, selected, coefficients, default)
        if problem:
            parser.error(f"--rescore: {args.json}: {problem}; nothing was scored or written")
    for plant_name, plant in selected.items():
        row: dict = {"plant": describe(plant.params, default) if plant_name.startswith("family") else plant_name}
        if args.rescore:
            row = report[plant_name]
        scale = plant.params.dt / default.dt
        schedules = {}
        for name in policies:
            if name == "thermostat":
                policy = tuned_thermostat(plant)
                row["thermostat_options"] = {"set_point": policy.set_point, "band": policy.band}
            else:
                policy = make_policy(name, plant.params, overrides.get(name), grid=plant.x)
            result = evaluate_policy(policy, coefficients, plant.params, keep_sigma=True, plant=plant)
            total = result.per_ic * scale
            max_u = np.where(result.bounded, result.max_abs_temperature, np.inf)
            row[name] = {"mean": float(total.mean()), "per_ic": total.tolist(), "max_u": float(np.max(max_u)),
                         "bounded": int(np.sum(max_u < BOUND)), "n": len(total)}
            schedules[name] = (np.where(max_u < BOUND, total, -np.inf), result.sigma)
        if args.rescore and "optimum" in row:
            from packcool_controller.optimal import OptimalOptions, refine_from

            optimum = np.array(row["optimum"]["per_ic"])
            for name in policies:              # an IC where a rescored policy beats the optimum: refined from its schedule
                bounded_score, sigma = schedules[name]
                for index in np.flatnonzero(bounded_score[:len(optimum)] > optimum + 1e-9 * np.abs(optimum)):
                    reward = refine_from(coefficients[index], plant.params, sigma[index], OptimalOptions())[1] * scale
                    optimum[index] = max(optimum[index], reward, bounded_score[index])
                    row["optimum"]["refined"] = row["optimum"].get("refined", 0) + 1    # by --rescore
                    print(f"{plant_name!r}: IC {index}: {name} beat the stored optimum; refined from its schedule",
                          file=sys.stderr)
            row["optimum"] |= {"per_ic": optimum.tolist(), "mean": float(optimum.mean())}
            for name in [name for name in POLICIES if name in row]:
                ours = np.array(row[name]["per_ic"][:len(optimum)])
                row[name]["gap"] = float(np.mean((optimum - ours) / np.abs(optimum)))
        elif optimum_count and isinstance(plant, Stepper):
            from packcool_controller.optimal import optimal_control

            plain = optimal_control(coefficients[:optimum_count], plant.params).per_ic * scale
            optimum = optimal_control(coefficients[:optimum_count], plant.params,
                                      starts=best_schedules(schedules, optimum_count)).per_ic * scale
            row["optimum"] = {"mean": float(optimum.mean()), "per_ic": optimum.tolist(), "n": optimum_count,
                              "tightened": int(np.sum(optimum > plain))}
            for name in policies:
                ours = np.array(row[name]["per_ic"][:optimum_count])
                row[name]["gap"] = float(np.mean((optimum - ours) / np.abs(optimum)))
        elif args.only and not args.rescore and "optimum" in report.get(plant_name, {}):
            print(f"warning: {plant_name!r}: its row in {args.json} had an optimum over {report[plant_name]['optimum']['n']} "
                  "ICs; with --optimum-ics 0 the new row has none (give --optimum-ics to keep it: cached ICs cost "
                  "nothing)", file=sys.stderr)
        if "pi" in row:
            for name in [name for name in POLICIES if name in row]:
                row[name]["vs_pi"] = float((row[name]["mean"] - row["pi"]["mean"]) / abs(row["pi"]["mean"]))
        report[plant_name] = row
        cells = "  ".join(f"{name} {row[name]['mean']:8.1f}" for name in POLICIES if name in row)
        print(f"{plant_name:16s} {cells}" + (f"  optimum {row['optimum']['mean']:8.1f}" if "optimum" in row else ""),
              flush=True)
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))       # as it goes: a long run keeps what it scored
    if args.rescore:                      # the table of every policy the rows hold
        policies = tuple(name for name in POLICIES if any(name in row for row in report.values()))
    draw(report, policies, args.figure, f"{len(coefficients)} ICs of {args.ics.name}")
    print_table(report, policies)


def rows_scored_on(report: dict[str, dict], selected: dict[str, Plant], coefficients: np.ndarray,
                   default: PlantParameters) -> str | None:
    """Why --rescore cannot update ``report``'s rows of the ``selected`` plants with scores on ``coefficients``, or
    None: each row needs PI's scores, and PI scored here again on these ICs must give them (PI is deterministic,
    so another set or order of ICs shows), before anything is scored or written."""
    for name, plant in selected.items():
        kept = report.get(name, {}).get("pi")
        if not isinstance(kept, dict) or kept.get("n") != len(coefficients):
            return f"no row {name!r} with PI's scores on {len(coefficients)} ICs (those of --ics) to keep"
        scores = evaluate_policy(make_policy("pi", plant.params), coefficients, plant.params, plant=plant).per_ic
        if not np.allclose(scores * plant.params.dt / default.dt, kept["per_ic"], rtol=1e-9, atol=0.0):
            return f"row {name!r} was not scored on these ICs (PI's scores on them differ from the row's)"
    return None


def best_schedules(schedules: dict[str, tuple[np.ndarray, np.ndarray]], count: int) -> np.ndarray:
    """Per IC, the closed-loop sigma of the policy that scored best there (bounded episodes only): the optimum's
    extra start, so that the optimum is never below a scored policy."""
    names = list(schedules)
    scores = np.stack([schedules[name][0][:count] for name in names])
    best = np.argmax(scores, axis=0)
    return np.stack([schedules[names[choice]][1][index] for index, choice in enumerate(best)])


def draw(report: dict[str, dict], policies: tuple[str, ...], path: Path, ics: str) -> None:
    """The policies against PI on each plant (needs PI among the policies; a policy that some row has not scored,
    as after --only with another --policies, is left out)."""
    names = [name for name in policies if name != "pi" and all(name in row for row in report.values())]
    if "pi" not in policies or not names:
        return
    from packcool_sim.plotting import plants_figure, save_figure

    save_figure(plants_figure(list(report), {name: np.array([100 * row[name]["vs_pi"] for row in report.values()])
                                             for name in names}, title=f"Against PI on each plant, {ics}"), path)


def print_table(report: dict[str, dict], policies: tuple[str, ...]) -> None:
    """The markdown table of a report."""
    print("\nmean reward (higher is better; against PI; gap to the optimum), bounded episodes of n\n")
    header = "| plant | " + " | ".join(policies) + " | optimum |"
    print(header + "\n|" + "---|" * (len(policies) + 2))
    for plant_name, row in report.items():
        cells = []
        for name in policies:
            if name not in row:
                cells.append("n/a")
                continue
            entry = row[name]
            better = "better" if entry.get("vs_pi", 0.0) >= 0.0 else "worse"
            notes = [f"{100 * abs(entry['vs_pi']):.1f}% {better} than PI"] if name != "pi" and "vs_pi" in entry else []
            notes += [f"gap {100 * entry['gap']:.1f}%"] if "gap" in entry else []
            cells.append(f"{entry['mean']:.0f}" + (f" ({', '.join(notes)})" if notes else "")
                         + ("" if entry["bounded"] == entry["n"] else f" {entry['bounded']}/{entry['n']} bounded"))
        optimum = f"{row['optimum']['mean']:.0f} ({row['optimum']['n']} ICs)" if "optimum" in row else "n/a"
        label = plant_name if not plant_name.startswith("family") else f"{plant_name}: {row['plant']}"
        print(f"| {label} | " + " | ".join(cells) + f" | {optimum} |")


if __name__ == "__main__":
    sys.exit(main())
