"""packcool-design (issue 25 point 3): candidates tuned on one IC set and scored on another, the table, and a
controller parameter file that packcool-controller's options and plant loader accept."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from packcool_controller.classical import PIPolicy
from packcool_controller.design import TUNING_SEED, main, score
from packcool_controller.options import ControllerOptions
from packcool_sim.config import plant_from_mapping
from packcool_sim.plant import PlantParameters, sample_coefficients

SMALL = PlantParameters(nx=15, dt=0.05, episode_steps=60, resistance=2.6, heat_offset=0.3, heat_capacity=1.3,
                        coolant_speed=0.8)


def plant_file(tmp_path, params: PlantParameters):
    path = tmp_path / "plant.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"plant": params.to_dict()}}}))
    return path


def test_design_tunes_scores_on_held_out_ics_and_writes_a_file_the_controller_reads(tmp_path, capsys):
    assert main(["--plant", str(plant_file(tmp_path, SMALL)), "--out", str(tmp_path / "out"), "--ics", "4",
                 "--optimum-ics", "1", "--mpc-horizon-seconds", "1", "--controllers", "pi-tuned", "thermostat",
                 "mpc"]) == 0
    printed = capsys.readouterr().out
    rows = json.loads((tmp_path / "out" / "design.json").read_text())["rows"]
    labels = [row["controller"] for row in rows]
    assert sorted(labels) == sorted(["pi (packcool's gains)", "pi (tuned on the model)", "thermostat (tuned)",
                                     "mpc (1 s horizon)"])
    means = [row["mean_reward"] for row in rows]
    assert means == sorted(means, reverse=True) and all(label in printed for label in labels)
    assert all(np.isfinite(row["gap_to_optimum_percent"]) for row in rows) and "open-loop optimum" in printed
    pi = next(row for row in rows if row["controller"].startswith("pi (packcool"))
    assert pi["vs_pi_percent"] == 0.0
    # the tuned gains are never worse than packcool's on the tuning ICs (the default is one of the starts)
    tuned = next(row for row in rows if row["controller"] == "pi (tuned on the model)")["options"]
    tuning = sample_coefficients(np.random.default_rng(TUNING_SEED), SMALL, 4)
    assert np.mean(score(PIPolicy(SMALL.dt, **tuned), SMALL, tuning)) >= np.mean(score(PIPolicy(SMALL.dt), SMALL,
                                                                                       tuning)) - 1e-9
    parameters = yaml.safe_load((tmp_path / "out" / "controller.yaml").read_text())["/**"]["ros__parameters"]
    best = rows[0]
    assert parameters["policy"] == best["policy"]
    options = ControllerOptions(**{k: v for k, v in parameters.items() if k not in ("policy", "plant")})
    assert all(getattr(options, name) == pytest.approx(value) for name, value in best["options"].items())
    assert plant_from_mapping(parameters["plant"], stepper_limit=False) == SMALL


def test_design_refuses_bad_input_with_one_error_line(tmp_path, capsys):
    assert main(["--plant", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "out")]) == 1
    assert capsys.readouterr().err.startswith("error:")
    with pytest.raises(SystemExit) as exit_info:
        main(["--plant", str(plant_file(tmp_path, SMALL)), "--out", str(tmp_path / "out"), "--ics", "0"])
    assert exit_info.value.code == 2
