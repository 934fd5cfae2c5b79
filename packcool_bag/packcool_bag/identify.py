"""packcool-identify: fit the plant family to a bag recorded from any plant that follows the contract.

    packcool-identify BAG [--out plant.yaml] [--figure identify.png] [--topic TOPIC] [--base plant.yaml]

Prints the fitted parameters with their standard errors and the model's one-step and open-loop
(whole-episode) prediction errors, draws measured against predicted, and writes the fitted plant
as a plant file (config/plant.yaml's layout) that packcool's nodes and CLIs read. Record with the
probe controller (``policy:=probe``): a constant sigma identifies nothing. Errors print one
``error:`` line (exit 1).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import yaml

from packcool_bag.reader import BagError, Episode, read_episodes
from packcool_sim.cli import quiet_broken_pipe
from packcool_sim.config import ConfigError, load_plant
from packcool_sim.identify import Identification, IdentificationError, Recording, identify
from packcool_sim.plant import PlantParameters
from packcool_sim.plotting import identification_figure, save_figure

MIN_RUN = 2     # a run of consecutive recorded steps needs at least two states
FIGURE_SUFFIXES = (".png", ".pdf")


def recording_from_episodes(episodes: list[Episode]) -> Recording:
    """The runs of consecutive steps of the bag's episodes (a gap splits one) on the grid most of them use (ties:
    the one with more states); the episodes on other grids are named in a note. The episode length is the longest
    recorded episode's last step."""
    if not episodes:
        raise IdentificationError("the bag holds no episode")
    nodes = max({len(e.x) for e in episodes}, key=lambda n: (sum(len(e.x) == n for e in episodes),
                                                             sum(len(e.step) for e in episodes if len(e.x) == n)))
    if others := [e.episode for e in episodes if len(e.x) != nodes]:
        print(f"note: {len(others)} episode(s) on another grid than the {nodes} nodes of the others left out: "
              f"{', '.join(map(str, others[:10]))}{' ...' if len(others) > 10 else ''}", file=sys.stderr)
    us, ws, sigmas, steps = [], [], [], []
    for episode in episodes:
        if len(episode.x) != nodes or len(episode.step) < MIN_RUN:
            continue
        breaks = np.flatnonzero(np.diff(episode.step) != 1) + 1
        for start, end in zip(np.r_[0, breaks], np.r_[breaks, len(episode.step)]):
            if end - start >= MIN_RUN:
                us.append(episode.u[start:end])
                ws.append(episode.w[start:end])
                sigmas.append(episode.sigma[start:end - 1])
                steps.append(np.diff(episode.t[start:end]))
    if not us:
        raise IdentificationError("no episode holds two consecutive states")
    reported = [float(e.messages[0].dt) for e in episodes if e.messages and float(e.messages[0].dt) > 0]
    dt = float(np.median(reported)) if reported else float(np.median(np.concatenate(steps)))
    length = max(int(e.step[-1]) for e in episodes if len(e.x) == nodes)
    return Recording(us, ws, sigmas, dt, episode_steps=length)


def plant_file(plant: PlantParameters, result: Identification, source: Path) -> str:
    """The fitted plant in config/plant.yaml's layout, its provenance and errors in the header."""
    header = [f"# Identified by packcool-identify from {source}",
              *[f"#   {line}" for line in result.lines()],
              "# nx and dt are the recording's; the other fields not fitted come from the base plant file."]
    body = yaml.safe_dump({"/**": {"ros__parameters": {"plant": plant.to_dict()}}}, sort_keys=False)
    return "\n".join(header) + "\n" + body


def draw_identification(result: Identification, recording: Recording, path: Path) -> Path:
    """Measured against predicted (open loop): mean and max of u over time, sigma beneath, up to 3 runs."""
    runs = list(range(min(3, len(recording.u))))
    series = [(np.arange(len(recording.u[i])) * recording.dt, recording.u[i], result.predicted_u[i],
               recording.sigma[i]) for i in runs]
    title = f"packcool-identify: open-loop RMS error {result.open_loop_rms:.3g} ({100 * result.open_loop_relative:.1f}%)"
    return save_figure(identification_figure(series, title=title), path)


@quiet_broken_pipe
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="packcool-identify", description=__doc__.splitlines()[0])
    parser.add_argument("bag", type=Path)
    parser.add_argument("--out", type=Path, help="write the fitted plant file here (e.g. plant.yaml)")
    parser.add_argument("--figure", type=Path, help="measured vs predicted figure (default: identify.png beside "
                                                    "--out, else beside the bag)")
    parser.add_argument("--topic", help="the PackState topic (default: every one in the bag)")
    parser.add_argument("--base", type=Path, help="plant file for the fields not fitted (default config/plant.yaml)")
    args = parser.parse_args(argv)
    figure_path = args.figure or ((args.out.parent if args.out else args.bag.parent) / "identify.png")
    if figure_path.suffix.lower() not in FIGURE_SUFFIXES or figure_path.is_dir():
        parser.error(f"--figure must name a .png or .pdf file, got {figure_path}")
    try:
        for flag, path in [("--figure", figure_path)] + ([("--out", args.out)] if args.out else []):
            if path.is_dir():
                raise OSError(f"{flag} {path} is a folder; name a file")
            try:
                path.parent.mkdir(parents=True, exist_ok=True)      # an unwritable place fails here, before the fit
            except OSError as error:
                raise OSError(f"{flag} {path}: cannot create its folder ({error.strerror})") from None
        base = load_plant(args.base, stepper_limit=False)
        episodes = list(read_episodes(args.bag, args.topic))
        recording = recording_from_episodes(episodes)
        runs = f"{len(recording.u)} run{'s' if len(recording.u) > 1 else ''} of consecutive steps"
        print(f"{args.bag}: {recording.transitions} steps in {runs}, {recording.nx} nodes, dt {recording.dt:g} s, "
              f"episodes of {recording.episode_steps} steps", flush=True)
        result = identify(recording, base)
        for line in result.lines():
            print(line)
        if result.plant.substeps > 1:
            print(f"note: v dt / dx = {result.plant.courant_number:.3g} > 1: packcool's models of this plant take "
                  f"{result.plant.substeps} sub-steps per step")
        print(f"figure: {draw_identification(result, recording, figure_path)}")
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(plant_file(result.plant, result, args.bag))
            print(f"plant file: {args.out}")
    except BrokenPipeError:
        raise                              # stdout's reader went away: quiet_broken_pipe's
    except (BagError, IdentificationError, ConfigError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
