"""MPC in real time: durations in seconds of plant time, re-plans off the control path (a background thread that
the control step never waits for), one decision for the newest of the states that queued up, and a clean stop
on SIGINT, through run_system.py with real processes."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from ros_util import REPO, load_per_core

from packcool_bag.reader import open_bag, read_episodes
from packcool_controller.classical import ConstantPolicy, PIPolicy
from packcool_controller.controller_node import superseded
from packcool_controller.evaluate import evaluate_policy
from packcool_controller.mpc import MPCPolicy, steps_of
from packcool_controller.options import ControllerOptions
from packcool_controller.policies import make_policy
from packcool_sim.plant import PlantParameters, initial_state, sample_coefficients

FULL_RATE = 100.0          # [steps per wall s] the default plant's 1 / dt
MAX_COMMAND_LAG = 5        # sim.yaml: a realtime command may answer a state at most this many steps old


def test_mpc_durations_are_seconds_of_plant_time():
    """Horizon, re-plan interval and segment are seconds, converted with the plant's dt: the defaults are the old
    step counts at dt 0.01 (200, 10, 10), and a plant with a longer control period plans as far ahead in time."""
    assert (steps_of(2.0, 0.01, "mpc_horizon"), steps_of(0.1, 0.01, "x"), steps_of(0.1, 0.05, "x")) == (200, 10, 2)
    default = MPCPolicy(PlantParameters())
    assert (default.horizon_steps, default.replan_steps, default.segment_steps) == (200, 10, 10)
    coarse = MPCPolicy(PlantParameters(nx=21, dt=0.05))
    assert (coarse.horizon_steps, coarse.replan_steps, coarse.segment_steps) == (40, 2, 2)
    # dt 0.02 on 101 nodes is beyond v dt / dx <= 1: the model takes 2 substeps, its plans count model steps
    plant = PlantParameters.from_dict(PlantParameters().to_dict() | {"dt": 0.02}, stepper_limit=False)
    substepped = make_policy("mpc", plant, options=ControllerOptions(mpc_horizon=1.0, mpc_replan_interval=0.1))
    assert (substepped.horizon_steps, substepped.substeps, substepped.model_horizon) == (50, 2, 100)
    for options, message in [({"horizon": 0.005}, "mpc_horizon = 0.005 s is shorter than the plant's control "
                                                  "period dt = 0.01 s"),
                             ({"replan_interval": 0.004}, "mpc_replan_interval = 0.004 s is shorter"),
                             ({"segment": 0.0}, "mpc_segment = 0 s is shorter"),
                             ({"horizon": 0.5, "replan_interval": 1.0}, "mpc_replan_interval .1 s, 100 steps. must not "
                                                                        "exceed mpc_horizon .0.5 s, 50 steps")]:
        with pytest.raises(ValueError, match=message):
            MPCPolicy(PlantParameters(), **options)
    with pytest.raises(ValueError, match=r"mpc_replan_interval \(3 s\) must not exceed mpc_horizon \(2 s\)"):
        ControllerOptions(mpc_replan_interval=3.0)


def test_asynchronous_mpc_answers_at_once_from_the_current_plan_while_a_replan_runs():
    """While the planner thread is busy, each call returns at once with the current plan's action at the state's
    step relative to the plan's start (PI's before the first plan); a finished plan is swapped in at the next
    call, shifted to that call's step, and it is the plan synchronous planning makes from the same state."""
    params = PlantParameters()
    u, w = initial_state(sample_coefficients(np.random.default_rng(0), params), params)
    u, w = u[None], w[None]
    heavy = {"iterations": 200}      # a re-plan of some 0.1-1 s, far longer than the calls below
    synchronous = MPCPolicy(params, **heavy)
    synchronous.reset(1)
    synchronous(u, w, step=0)
    pi = PIPolicy(params.dt)
    pi.reset(1)
    policy = MPCPolicy(params, asynchronous=True, **heavy)
    try:
        policy.reset(1)
        assert policy(u, w, step=0) == pi(u, w) and policy.pending is not None and policy.pending.step == 0
        policy.pending.result.result(timeout=120)
        sigma = policy(u, w, step=12)           # the plan from step 0 comes in; a re-plan is due (12 >= 10 steps)
        np.testing.assert_array_equal(policy.plans, synchronous.plans)
        assert policy.plan_step == 0 and sigma[0] == policy.plans[0, 12]
        running = policy.pending
        assert running is not None and running.step == 12
        started = time.perf_counter()
        answers = [policy(u, w, step=step)[0] for step in range(13, 18)]
        elapsed = time.perf_counter() - started
        assert not running.result.done(), "the calls waited for the re-plan"
        assert answers == list(policy.plans[0, 13:18]) and policy.plan_step == 0
        running.result.result(timeout=120)
        assert elapsed < policy.planning_seconds[-1], (elapsed, policy.planning_seconds[-1])
        sigma = policy(u, w, step=20)           # the plan from step 12, 8 steps on
        assert policy.plan_step == 12 and sigma[0] == policy.plans[0, 8] and list(policy.plan_delays) == [12, 8]
        policy(u, w, step=22)                   # due again (10 steps on): a re-plan from step 22 starts
        stale = policy.pending
        policy.reset(1)                         # a new episode: the plan in flight for the last one is dropped
        pi.reset(1)
        stale.result.result(timeout=120)
        assert policy(u, w, step=0) == pi(u, w) and policy.plan_step is None
        assert policy.pending is not stale and policy.pending.step == 0
    finally:
        policy.close()
    assert policy.planner is None and policy.pending is None


def test_only_the_newest_of_the_states_taken_together_gets_a_decision():
    """Keys (episode, step) in arrival order, None for a state that is not the run's (forged, ended)."""
    assert superseded([(0, 5), (0, 6), None, (0, 7)]) == [True, True, False, False]
    assert superseded([(0, 999), (1, 0), (1, 1)]) == [True, True, False]
    assert superseded([(0, 3), (0, 3), (0, 2)]) == [False, False, False]    # re-sends and a step back: their own rules
    assert superseded([(0, 7), None]) == [False, False] and superseded([]) == []


def episode_line_pid(line: str) -> int:
    """The controller's pid from run_system's episode line ('commanded by /ns/controller pid 123 (mpc)')."""
    match = re.search(r"controller pid (\d+) \(mpc\)", line)
    assert match, line
    return int(match.group(1))


@pytest.mark.ros
def test_mpc_in_realtime_answers_every_state_from_the_latest_plan_and_stops_cleanly_on_sigint(tmp_path):
    """run_system --policy mpc --mode realtime: episode 0 with no fail-safe step and no rejected command (each
    answer within the sim's 5-step lag), no answers for a finished episode, and a better reward than PI and
    sigma = 0 from the same initial condition; then SIGINT to the controller mid-episode 1 ends it with exit
    code 0, its background planner stopped and no traceback. The step rate is 100 Hz on an idle machine and
    falls with the load per core (on 2 busy cores, the sim, the recorder and the planner compete for CPU time)."""
    rate = round(FULL_RATE / max(1.0, load_per_core()), 1)
    launcher = subprocess.Popen([sys.executable, "run_system.py", "--policy", "mpc", "--mode", "realtime",
                                 "--rate", str(rate), "--episodes", "2", "--seed", "0", "--figures", "0", "--out",
                                 str(tmp_path), "--namespace", "/mpc_rt", "--timeout", "300"], cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = ""
        while not line.startswith("episode 0 "):
            line = launcher.stdout.readline()
            assert line, launcher.communicate(timeout=60)
        time.sleep(2.0)                     # into episode 1, re-plans running
        controller = episode_line_pid(line)
        signalled = time.monotonic()
        os.kill(controller, signal.SIGINT)
        out, err = launcher.communicate(timeout=120)
        stopped_within = time.monotonic() - signalled
    finally:
        if launcher.poll() is None:
            launcher.kill()
    (run_dir,) = tmp_path.iterdir()
    log = (run_dir / "controller.log").read_text()
    print(f"rate {rate} Hz (load per core {load_per_core():.1f}); {line.strip()}; launcher ended "
          f"{stopped_within:.1f} s after the SIGINT; {log.splitlines()[-1]}")
    assert "node 'controller' exited with code 0" in err, out + err
    assert "mpc planner stopped: replans" in log and "Traceback" not in log and "context is invalid" not in log, log
    assert stopped_within < 30.0
    summary = json.loads((run_dir / "summary.json").read_text())["episodes"][0]
    assert summary["steps"] == 1000 and summary["fail_safe_steps"] == 0 and summary["rejected_commands"] == 0, summary
    params = PlantParameters()
    coefficients = sample_coefficients(np.random.default_rng(0), params)[None]
    pi = evaluate_policy(PIPolicy(params.dt), coefficients, params).mean
    off = evaluate_policy(ConstantPolicy(0.0), coefficients, params).mean
    print(f"mpc realtime {summary['cumulative_reward']:.1f}, pi {pi:.1f}, sigma = 0 {off:.1f}")
    assert summary["cumulative_reward"] > max(pi, off)
    # the bag: episode 0's answers in step order, up to its last step, and none after it ended but those in flight
    (episode,) = [e for e in read_episodes(run_dir / "bag") if e.episode == 0]
    answers = episode_commands(run_dir / "bag", 0)
    steps = [step for _, step in answers]
    assert episode.steps == 1000 and steps == sorted(set(steps)) and steps[-1] >= 999 - MAX_COMMAND_LAG, steps[-20:]
    after_the_end = [step for stamp, step in answers if stamp > episode.log_time[-1]]
    assert len(after_the_end) <= MAX_COMMAND_LAG, after_the_end


def episode_commands(bag: Path, number: int) -> list[tuple[int, int]]:
    """(bag receive time, step) of each command answering episode ``number``, in bag order."""
    with open_bag(bag) as reader:
        connections = [c for c in reader.connections if "/cooling_command" in c.topic]
        messages = ((stamp, reader.deserialize(raw, c.msgtype)) for c, stamp, raw in
                    reader.messages(connections=connections))
        return [(stamp, int(message.step)) for stamp, message in messages if message.episode == number]
