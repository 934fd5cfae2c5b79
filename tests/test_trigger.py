"""The trigger on an actor's mean: its checkpoint key, the policy's one bit of memory, its choice on the validation
plants, and what it is worth on a plant where the mean alone hesitates (scored)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from packcool_controller.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_for_policy,
    save_checkpoint,
    save_for_inference,
)
from packcool_controller.evaluate import evaluate_policy
from packcool_controller.options import ControllerOptions
from packcool_controller.policies import make_policy
from packcool_sim.config import load_plant
from packcool_sim.plant import PlantParameters, Stepper, family_member, initial_state, sample_coefficients
from packcool_trainer.distill import Options, choose_trigger, ship_with_trigger, trigger_score
from packcool_trainer.greedy_dagger import Validation

SHIPPED = load_for_policy(None, "hjbppo")
OWN_TRIGGER = ControllerOptions(calibration_ics=0)     # the checkpoint's trigger, not one chosen for the plant


def save_like_shipped(path, **changes):
    fields = {"algorithm": "hjbppo", "plant": SHIPPED.plant, "critic": SHIPPED.critic, "actor": SHIPPED.actor,
              "steps": 0, "seed": 0, "action_std": 0.0, "reward_scale": SHIPPED.reward_scale,
              "plant_inputs": SHIPPED.plant_inputs} | changes
    return save_checkpoint(path, **fields)


def test_a_trigger_round_trips_and_a_bad_one_is_refused_on_save_and_on_load(tmp_path):
    assert load_checkpoint(save_like_shipped(tmp_path / "t.pt", trigger=(0.5, -0.25))).trigger == (0.5, -0.25)
    assert load_checkpoint(save_like_shipped(tmp_path / "none.pt")).trigger is None      # a file without the key
    for trigger, fragment in (((-1.0, 1.0), "on >= off"), ((float("nan"), 0.0), "finite")):
        with pytest.raises(CheckpointError, match=fragment):
            save_like_shipped(tmp_path / "bad.pt", trigger=trigger)
    for trigger in ("ab", (0.9, None), (True, False)):
        with pytest.raises(CheckpointError, match="two numbers"):
            save_like_shipped(tmp_path / "bad.pt", trigger=trigger)
    with pytest.raises(CheckpointError, match="no actor"):
        save_like_shipped(tmp_path / "bad.pt", actor=None, algorithm="hjb-greedy", trigger=(1.0, 0.0))
    assert not (tmp_path / "bad.pt").exists()
    assert load_checkpoint(save_for_inference(tmp_path / "t.pt", tmp_path / "inference.pt")).trigger == (0.5, -0.25)
    with pytest.raises(CheckpointError, match="on >= off"):     # a trigger set in memory is checked too
        make_policy("hjbppo", SHIPPED.plant, dataclasses.replace(SHIPPED, trigger=(-1.0, 1.0)))
    good = torch.load(tmp_path / "t.pt", weights_only=True)
    for value, fragment in (([1.0], "two numbers"), ("on", "two numbers"), ([0.0, float("inf")], "finite"),
                            (["a", "b"], "two numbers"), ([True, False], "two numbers"), (["0.9", "-0.9"], "two numbers")):
        torch.save(good | {"trigger": value}, tmp_path / "edited.pt")
        with pytest.raises(CheckpointError, match=fragment) as error:
            load_checkpoint(tmp_path / "edited.pt")
        assert "\n" not in str(error.value)


def test_the_policy_cools_from_above_on_until_below_off_and_reset_forgets():
    """Along a closed loop on a family plant: sigma is 1 where the mean exceeds on, 0 where it is below off, the last
    sigma in between (steps of both kinds occur, and steps where that differs from the mean's sign); the untriggered
    checkpoint's sigma is (mu + 1) / 2 clipped."""
    plant = family_member(np.random.default_rng(2026), load_plant())
    on, off = 0.9, -0.9
    policy = make_policy("hjbppo", plant, dataclasses.replace(SHIPPED, trigger=(on, off)), options=OWN_TRIGGER)
    plain = make_policy("hjbppo", plant, dataclasses.replace(SHIPPED, trigger=None), options=OWN_TRIGGER)
    stepper = Stepper(plant)
    u, w = initial_state(sample_coefficients(np.random.default_rng(5), plant, 3), plant)
    policy.reset(3)
    previous, held, against_sign, cooled = np.zeros(3), 0, 0, 0
    for _ in range(300):
        mean = policy.mean(u, w)
        np.testing.assert_array_equal(plain(u, w), np.clip((mean + 1.0) / 2.0, 0.0, 1.0))
        sigma = policy(u, w)
        expected = np.where(mean > on, 1.0, np.where(mean < off, 0.0, previous))
        np.testing.assert_array_equal(sigma, expected)
        between = (mean <= on) & (mean >= off)
        held += int(between.sum())
        against_sign += int(np.sum(between & (sigma != (mean > 0.0))))
        previous, cooled = sigma, cooled + int(sigma.sum())
        u, w, _ = stepper.step(u, w, sigma)
    assert held > 0 and against_sign > 0 and 0 < cooled < 3 * 300
    policy.reset(3)
    np.testing.assert_array_equal(policy.cooling, np.zeros(3, dtype=bool))
    policy(np.zeros((2, plant.nx)), np.zeros((2, plant.nx)))          # another batch size starts afresh
    assert policy.cooling.shape == (2,)
    one = policy(u[0], w[0])                                           # one state of (nx,): one decision
    assert np.ndim(one) == 0 and one in (0.0, 1.0)


def test_choose_trigger_takes_the_best_validation_score_and_ship_writes_it(tmp_path):
    """On a cheap validation (2 plants, 1 IC each): the chosen trigger is the candidate of the highest score, each
    score is what trigger_score gives, and ship_with_trigger writes that trigger and the scores."""
    options = Options(validation_plants=2, validation_ics=1)
    trigger, scores = choose_trigger(SHIPPED, bands=(0.5, 1.5), options=options)
    assert set(scores) == {"none", "0.5", "1.5"}
    best = max(scores, key=scores.get)
    assert trigger == {"none": None, "0.5": (0.5, -0.5), "1.5": (1.5, -1.5)}[best]
    from packcool_trainer.distill import greedy_options

    validation = Validation(SHIPPED.plant, greedy_options(options))
    assert scores["1.5"] == pytest.approx(trigger_score(SHIPPED, (1.5, -1.5), validation), rel=1e-12)
    with pytest.raises(ValueError, match="bands"):
        choose_trigger(SHIPPED, bands=(0.0,), options=options)
    source = save_like_shipped(tmp_path / "source.pt")
    shipped_trigger, shipped_scores = ship_with_trigger(source, tmp_path / "shipped.pt", options=options,
                                                        bands=(0.5, 1.5))
    written = load_checkpoint(tmp_path / "shipped.pt")
    assert written.trigger == shipped_trigger == trigger and written.extra["trigger_validation"] == shipped_scores
    assert torch.equal(written.actor.body[0].weight, SHIPPED.actor.body[0].weight)


def test_the_shipped_trigger_was_chosen_on_validation_and_beats_the_mean_where_it_hesitates(data_dir):
    """The shipped hjbppo carries the trigger its validation scores picked, and on the robustness table's family 3
    (coarse dt, small heat capacity: the untriggered mean cost 14.6 % above the optimum there) it costs less than the
    mean alone on 5 of ics_public's ICs (scored)."""
    from packcool_controller.initial_conditions import load_initial_conditions

    scores = SHIPPED.extra["trigger_validation"]
    chosen = max(scores, key=scores.get)
    assert SHIPPED.trigger == (float(chosen), -float(chosen)) and scores[chosen] > scores["none"]
    rng = np.random.default_rng(2026)                     # scripts/robustness.py's FAMILY_SEED: family 0..3
    plant: PlantParameters = [family_member(rng, load_plant()) for _ in range(4)][3]
    ics = load_initial_conditions(data_dir / "ics_public.npz")[:5]
    triggered = evaluate_policy(make_policy("hjbppo", plant, options=OWN_TRIGGER), ics, plant).mean
    plain = evaluate_policy(make_policy("hjbppo", plant, dataclasses.replace(SHIPPED, trigger=None), options=OWN_TRIGGER),
                            ics, plant).mean
    assert triggered > plain, (triggered, plain)
