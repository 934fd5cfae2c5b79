"""A plant-aware learned law tuned to the plant it controls: its trigger chosen on the plant's model.

The plant-aware hjbppo and hjb-greedy read the plant's parameters, and both run a Schmitt trigger on the score
of their decision (hjbppo: the actor's mean mu; hjb-greedy: -grad_W V . B W / |V|, the critic's normalised gain
from cooling): cool once the score rises above ``on``, stop once it falls below ``off``. Where the trigger
sits decides how early or late each coolant pulse comes, and the pulse timing is what the learned laws lose
to the optimum off their training plants (docs/findings.md). So, given the plant they control, they choose
it among a few candidates by one batched episode per candidate from each of the plant's tuning ICs on the
PDE model of that plant's parameters (initial_conditions.tuning_coefficients: never the ICs that a table
scores): at the start of a controller on an idle 2-core machine hjbppo 1-4 s, hjb-greedy 3-8 s (a 201-node plant
7-13 s; more under load), once per plant.

The candidates are few on purpose: each is scored on the same tuning ICs, and the more there are, the more
the best of them is chosen for those ICs' noise.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from packcool_sim.plant import PlantParameters

Trigger = tuple[float, float] | None      # (on, off) on the law's score; None: the law as it is, untriggered

ACTOR_TRIGGERS: tuple[Trigger, ...] = (None, (0.3, -0.3), (0.6, -0.6), (0.9, -0.9), (1.2, -1.2), (1.5, -1.5),
                                       (1.2, -0.45), (0.9, -0.3))
# hjb-greedy's: the sign law, bands, shifts toward cooling, and (session 34) late starts that cool until the gain is
# gone, (0.1-0.3, 0): chosen on 7 of the 20 robustness plants' tuning ICs, none worse on fresh ICs (docs/findings.md)
GREEDY_TRIGGERS: tuple[Trigger, ...] = (None, (0.03, -0.03), (0.05, -0.05), (-0.02, -0.02), (-0.04, -0.04),
                                        (-0.06, -0.06), (0.01, -0.05), (-0.01, -0.07), (0.1, 0.0), (0.2, 0.0),
                                        (0.3, 0.0))


@dataclass(frozen=True)
class Calibration:
    """The trigger chosen for a plant, each candidate's mean reward on the tuning ICs (-inf: an episode blew up),
    and what it cost; or, where the model cannot run the plant, the policy's own trigger and why."""

    trigger: Trigger
    scores: dict[str, float]
    ics: int
    seconds: float
    problem: str | None = None

    def note(self) -> str:
        chosen = "none" if self.trigger is None else f"({self.trigger[0]:g}, {self.trigger[1]:g})"
        if self.problem is not None:
            return f"trigger {chosen} as the checkpoint has it, not calibrated: {self.problem}"
        return (f"trigger {chosen} chosen of {len(self.scores)} on {self.ics} tuning ICs of the plant's model "
                f"({self.seconds:.1f} s)")


def trigger_name(trigger: Trigger) -> str:
    return "none" if trigger is None else f"{trigger[0]:g},{trigger[1]:g}"


def calibrate(policy, params: PlantParameters, candidates: tuple[Trigger, ...], ics: int) -> Calibration:
    """The candidate trigger under which ``policy`` (an object with a ``trigger`` attribute that its __call__
    reads, and a per-row memory that ``reset`` clears) scores best over one episode from each of ``ics`` tuning
    ICs of the PDE for ``params``; a candidate under which an episode blows up scores -inf. The candidates run
    as one batch, thresholds per row (NaN: the law untriggered). The policy's trigger is left at the choice. A
    plant beyond the stepper's limit (v dt / dx > 1) is modelled in substeps; where the model still cannot run
    it the policy keeps its trigger and the Calibration says why."""
    from packcool_controller.initial_conditions import tuning_coefficients
    from packcool_sim.plant import PlantConfigError, Stepper

    start, own = time.perf_counter(), policy.trigger
    try:
        model = Stepper(params, substep=True)
        coefficients = tuning_coefficients(params, ics)
        return _choose(policy, params, model, coefficients, candidates, start)
    except (PlantConfigError, ValueError) as error:
        policy.trigger = own
        return Calibration(own, {}, ics, time.perf_counter() - start, problem=str(error).splitlines()[0])


def _choose(policy, params: PlantParameters, model, coefficients: np.ndarray, candidates: tuple[Trigger, ...],
            start: float) -> Calibration:
    """calibrate's scoring on ``model``: one episode per candidate and IC, every candidate in one batch (a row's
    thresholds NaN: that row untriggered)."""
    ics = len(coefficients)
    on = np.repeat([np.nan if trigger is None else trigger[0] for trigger in candidates], ics)
    off = np.repeat([np.nan if trigger is None else trigger[1] for trigger in candidates], ics)
    policy.trigger = (on, off)
    rows = np.tile(coefficients, (len(candidates), 1))
    scores = {trigger_name(trigger): float(score) for trigger, score in
              zip(candidates, _mean_bounded(policy, model, rows, params.episode_steps, len(candidates)))}
    best = max(candidates, key=lambda trigger: scores[trigger_name(trigger)])
    policy.trigger = best
    policy.reset(1)
    return Calibration(best, scores, ics, time.perf_counter() - start)


def _mean_bounded(policy, model, coefficients: np.ndarray, steps: int, candidates: int) -> np.ndarray:
    """Per candidate (``candidates`` consecutive blocks of the rows), the mean episode reward of its rows from
    these ICs under ``policy``, -inf where one of its episodes blew up (the model's terminated)."""
    u, w = model.initial_state(coefficients)
    policy.reset(len(u))
    total, bounded = np.zeros(len(u)), np.ones(len(u), dtype=bool)
    for _ in range(steps):
        result = model.advance(u, w, np.clip(np.asarray(policy(u, w), dtype=np.float64), 0.0, 1.0))
        total += np.where(bounded, result.reward, 0.0)
        bounded &= ~result.terminated
        u, w = result.u, result.w
    total, bounded = total.reshape(candidates, -1), bounded.reshape(candidates, -1)
    return np.where(bounded.all(axis=1), total.mean(axis=1), -np.inf)
