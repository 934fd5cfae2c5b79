"""The plant-aware laws' trigger chosen on the plant's model (packcool_controller.calibration): the batched
candidates score as each would alone, the best one is taken, make_policy applies it to the plant-aware policies
only, and the greedy law's trigger acts on the critic's normalised gain from cooling."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from packcool_controller.calibration import ACTOR_TRIGGERS, GREEDY_TRIGGERS, calibrate, trigger_name
from packcool_controller.checkpoint import load_for_policy
from packcool_controller.evaluate import evaluate_policy
from packcool_controller.greedy import switching_function
from packcool_controller.initial_conditions import tuning_coefficients
from packcool_controller.options import ControllerOptions
from packcool_controller.policies import ActorPolicy, HJBGreedyPolicy, calibrate_for_plant, make_policy
from packcool_sim.config import load_plant
from packcool_sim.plant import Stepper, initial_state, sample_coefficients

SMALL = load_plant().replace(nx=21, dt=0.02, episode_steps=150, inlet_temperature=-6.5, resistance=2.6)
OWN = ControllerOptions(calibration_ics=0)


@pytest.mark.parametrize("name", ["hjbppo", "hjb-greedy"])
def test_the_batched_candidates_score_as_each_alone_and_the_best_is_taken(name):
    """Three candidates on 3 tuning ICs of a small plant: each candidate's score is the mean reward of an episode
    run with that trigger alone (per-row thresholds in one batch change nothing), and the choice is the best."""
    checkpoint = load_for_policy(None, name)
    if name == "hjbppo":
        policy, candidates = ActorPolicy(checkpoint, name, SMALL.x, SMALL), (None, ACTOR_TRIGGERS[1], ACTOR_TRIGGERS[6])
    else:
        policy, candidates = HJBGreedyPolicy(checkpoint, name, SMALL), (None, GREEDY_TRIGGERS[1], GREEDY_TRIGGERS[4])
    result = calibrate(policy, SMALL, candidates, ics=3)
    assert set(result.scores) == {trigger_name(trigger) for trigger in candidates}
    for trigger in candidates:
        policy.trigger = trigger
        alone = evaluate_policy(policy, tuning_coefficients(SMALL, 3), SMALL).mean
        assert result.scores[trigger_name(trigger)] == pytest.approx(alone, rel=1e-12, abs=1e-9)
    assert result.scores[trigger_name(result.trigger)] == max(result.scores.values())
    assert len(set(result.scores.values())) > 1                   # the candidates act differently on this plant
    assert "3 tuning ICs" in result.note()


def test_make_policy_calibrates_the_plant_aware_laws_once_per_plant_and_zero_keeps_the_checkpoints():
    """hjbppo and hjb-greedy built for a plant carry the trigger calibration chose for it (one of the candidates, the
    same object when built again for that plant, a new but equal one uncached) and say so in their adaptation
    line; calibration_ics 0 keeps the checkpoint's trigger (hjbppo's shipped one, the greedy law's sign); ppo reads
    no plant and is not calibrated."""
    options = ControllerOptions(calibration_ics=3)
    for name, candidates in (("hjbppo", ACTOR_TRIGGERS), ("hjb-greedy", GREEDY_TRIGGERS)):
        policy = make_policy(name, SMALL, options=options)
        assert policy.trigger in candidates and "3 tuning ICs of the plant's model" in policy.adaptation
        checkpoint = load_for_policy(None, name)
        again = make_policy(name, SMALL, policy.checkpoint, options=options)
        assert again.calibration is policy.calibration                      # once per checkpoint and plant
        uncached = calibrate_for_plant(make_policy(name, SMALL, policy.checkpoint, options=OWN), name, SMALL, 3, cache=False)
        assert uncached.calibration is not policy.calibration and uncached.trigger == policy.trigger
        own = make_policy(name, SMALL, checkpoint, options=OWN)
        assert own.trigger == checkpoint.trigger and "tuning ICs" not in own.adaptation
    assert load_for_policy(None, "hjbppo").trigger is not None
    ppo = make_policy("ppo", SMALL, options=options)
    assert ppo.trigger is None and "tuning ICs" not in ppo.adaptation


def test_the_greedy_trigger_acts_on_the_normalised_gain_from_cooling_with_one_bit_of_memory():
    """Along a closed loop: with trigger (on, off) sigma is 1 where -grad_W V . B W / |V| exceeds on, 0 below off, the
    last sigma in between (which occurs); with (0, 0) it is the plain greedy law (sigma = 1 where grad_W V . B W < 0)."""
    checkpoint = load_for_policy(None, "hjb-greedy")
    triggered, plain = HJBGreedyPolicy(checkpoint, plant=SMALL), HJBGreedyPolicy(checkpoint, plant=SMALL)
    zero = HJBGreedyPolicy(checkpoint, plant=SMALL)
    on, off = 0.02, -0.04
    triggered.trigger, zero.trigger = (on, off), (0.0, 0.0)
    stepper = Stepper(SMALL)
    u, w = initial_state(sample_coefficients(np.random.default_rng(3), SMALL, 4), SMALL)
    previous, held = np.zeros(4), 0
    for _ in range(SMALL.episode_steps):
        observation = torch.from_numpy(np.concatenate([u, w], axis=-1))
        value, switch = switching_function(triggered.critic, observation, SMALL, triggered.grid_map,
                                           features=triggered.features)
        gain = (-switch / value.squeeze(-1).abs()).numpy()
        sigma = triggered(u, w)
        np.testing.assert_array_equal(sigma, np.where(gain > on, 1.0, np.where(gain < off, 0.0, previous)))
        np.testing.assert_array_equal(zero(u, w), plain(u, w))
        held += int(np.sum((gain <= on) & (gain >= off)))
        previous = sigma
        u, w, _ = stepper.step(u, w, sigma)
    assert held > 0
    one = triggered(u[0], w[0])                                     # one state of (nx,): one decision
    assert np.ndim(one) == 0 and one in (0.0, 1.0)


def test_a_law_the_model_cannot_run_keeps_its_own_trigger_and_says_why():
    """An actor whose weights went NaN (its sigma is NaN on every state): calibration refuses every candidate in one
    line and leaves the checkpoint's trigger in place; make_policy still builds the policy (the controller node
    rejects its NaN answers per state) instead of failing at start."""
    checkpoint = load_for_policy(None, "hjbppo")
    broken = copy.deepcopy(checkpoint.actor)
    with torch.no_grad():
        next(broken.parameters()).fill_(float("nan"))
    checkpoint = dataclasses.replace(checkpoint, actor=broken)
    result = calibrate(ActorPolicy(checkpoint, "hjbppo", SMALL.x, SMALL), SMALL, ACTOR_TRIGGERS[:3], ics=2)
    assert result.trigger == checkpoint.trigger and result.problem and "\n" not in result.note()
    assert "not calibrated" in result.note()
    policy = make_policy("hjbppo", SMALL, checkpoint, options=ControllerOptions(calibration_ics=2))
    assert policy.trigger == checkpoint.trigger and "not calibrated" in policy.adaptation


def test_evaluate_says_which_trigger_the_calibration_chose(tmp_path, capsys):
    """evaluate on two ICs: one line names the calibrated trigger and its JSON carries it; with --calibration-ics 0
    neither (the checkpoint's trigger)."""
    import json

    from packcool_controller.evaluate import main

    ics = tmp_path / "two.npz"
    np.savez(ics, C=sample_coefficients(np.random.default_rng(1), load_plant(), 2))
    assert main(["--policy", "hjbppo", "--ics", str(ics), "--json", "--calibration-ics", "2"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    noted = [line for line in lines if "plant-aware, on this plant's model: trigger" in line]
    report = json.loads(lines[-1])
    assert len(noted) == 1 and "2 tuning ICs" in noted[0]
    assert tuple(report["trigger"]) in ACTOR_TRIGGERS or report["trigger"] is None
    assert main(["--policy", "hjbppo", "--ics", str(ics), "--json", "--calibration-ics", "0"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert "trigger" not in json.loads(lines[-1]) and not any("tuning ICs" in line for line in lines)
