"""packcool-design (issue 25 point 3): candidates tuned on one IC set and scored on another, the learned ones
fine-tuned on the model within --minutes, the table, and a controller parameter file that packcool-controller's
options, plant loader and checkpoint loader accept."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from packcool_controller.checkpoint import load_checkpoint, load_for_policy
from packcool_controller.classical import PIPolicy
from packcool_controller.initial_conditions import TUNING_SEED
from packcool_controller.options import ControllerOptions
from packcool_controller.policies import make_policy
from packcool_sim.config import plant_from_mapping
from packcool_sim.plant import PlantParameters, sample_coefficients
from packcool_trainer.design import Candidate, controller_file, main, score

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
    options = ControllerOptions(**{k: v for k, v in parameters.items() if k not in ("policy", "plant", "checkpoint")})
    assert all(getattr(options, name) == pytest.approx(value) for name, value in best["options"].items())
    assert plant_from_mapping(parameters["plant"], stepper_limit=False) == SMALL


def test_design_refuses_bad_input_with_one_error_line(tmp_path, capsys):
    assert main(["--plant", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "out")]) == 1
    assert capsys.readouterr().err.startswith("error:")
    with pytest.raises(SystemExit) as exit_info:
        main(["--plant", str(plant_file(tmp_path, SMALL)), "--out", str(tmp_path / "out"), "--ics", "0"])
    assert exit_info.value.code == 2


def test_design_fine_tunes_the_learned_controllers_and_never_keeps_a_worse_one(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["--plant", str(plant_file(tmp_path, SMALL)), "--out", str(out), "--ics", "3", "--optimum-ics", "0",
                 "--minutes", "0.1", "--controllers", "hjb-greedy", "hjbppo"]) == 0
    printed = capsys.readouterr().out
    rows = {row["controller"]: row for row in json.loads((out / "design.json").read_text())["rows"]}
    tuning = sample_coefficients(np.random.default_rng(TUNING_SEED), SMALL, 3)
    for name in ("hjb-greedy", "hjbppo"):
        checkpoint = load_checkpoint(out / f"{name}.pt")
        assert checkpoint.algorithm == name and checkpoint.extra["fine_tuned_on"] == SMALL.to_dict()
        assert checkpoint.trigger == load_for_policy(None, name).trigger     # the shipped actor's trigger stays
        improved = checkpoint.extra["tuning_reward"] > checkpoint.extra["shipped_tuning_reward"]
        # a row of its own only where it differs from the shipped network
        assert (f"{name} (fine-tuned)" in rows) == improved and f"{name} (shipped)" in rows
        if improved:
            assert rows[f"{name} (fine-tuned)"]["checkpoint"] == str(out / f"{name}.pt")
        assert checkpoint.extra["rounds"] >= 1 and f"{name}: {checkpoint.extra['rounds']} round" in printed
        # it describes the plant it was tuned on, on the networks' grid (a controller there warns of the grid only)
        assert checkpoint.plant.to_dict() == {**SMALL.to_dict(), "nx": 101}
        # the kept network is the best of the shipped and the tuned ones on the tuning ICs: never worse there
        tuned = np.mean(score(make_policy(name, SMALL, checkpoint), SMALL, tuning))
        shipped = np.mean(score(make_policy(name, SMALL), SMALL, tuning))
        assert tuned == pytest.approx(checkpoint.extra["tuning_reward"]) and tuned >= shipped - 1e-9
    assert not (out / "fine-tune").exists()         # the round data describe this plant only: removed
    best = max(rows.values(), key=lambda row: row["mean_reward"])
    parameters = yaml.safe_load((out / "controller.yaml").read_text())["/**"]["ros__parameters"]
    assert parameters["policy"] == best["policy"] and parameters.get("checkpoint") == best.get("checkpoint")


def test_the_controller_file_of_a_fine_tuned_candidate_names_its_checkpoint(tmp_path):
    path = tmp_path / "hjbppo.pt"
    candidate = Candidate("hjbppo (fine-tuned)", "hjbppo", {}, np.array([-1.0]), 0.0, path)
    parameters = yaml.safe_load(controller_file(candidate, SMALL))["/**"]["ros__parameters"]
    assert parameters["policy"] == "hjbppo" and parameters["checkpoint"] == str(path.resolve())


def test_design_refuses_a_bad_budget(tmp_path):
    for minutes in ("-1", "nan", "1e9"):
        with pytest.raises(SystemExit) as exit_info:
            main(["--plant", str(plant_file(tmp_path, SMALL)), "--out", str(tmp_path / "out"), "--minutes", minutes])
        assert exit_info.value.code == 2


def test_design_names_the_physics_a_plant_file_leaves_to_the_defaults(tmp_path, capsys):
    given = {"nx": SMALL.nx, "dt": SMALL.dt, "episode_steps": SMALL.episode_steps, "resistance": 2.6}
    path = tmp_path / "partial.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"plant": given}}}))
    assert main(["--plant", str(path), "--out", str(tmp_path / "out"), "--ics", "1", "--optimum-ics", "0",
                 "--controllers", "thermostat"]) == 0
    note = [line for line in capsys.readouterr().err.splitlines() if line.startswith("note:")]
    assert len(note) == 1 and "heat_capacity 1.0" in note[0] and "coolant_speed 1.0" in note[0]
    assert "resistance" not in note[0] and " dt " not in note[0]
    assert main(["--plant", str(plant_file(tmp_path, SMALL)), "--out", str(tmp_path / "out"), "--ics", "1",
                 "--optimum-ics", "0", "--controllers", "thermostat"]) == 0
    assert "note:" not in capsys.readouterr().err
