"""ControllerOptions is the one source of the controller options: the node's parameters, evaluate's flags and
run_system's flags are generated from its fields, and what is given reaches the policy."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import pytest
from ros_util import REPO

from packcool_controller.classical import PIPolicy
from packcool_controller.mpc import MPCPolicy
from packcool_controller.options import DEFAULT_OPTIONS, ControllerOptions
from packcool_controller.policies import make_policy
from packcool_sim.plant import PlantParameters

FIELDS = [item.name for item in dataclasses.fields(ControllerOptions)]


def help_text(help_output, *command: str) -> str:
    """``command --help``'s stdout (one launch per session, shared with tests/test_help.py)."""
    result, _ = help_output(*command, "--help")
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_every_option_is_a_node_parameter_and_a_flag_once(help_output):
    node = help_text(help_output, str(Path(sys.executable).with_name("packcool-controller")))
    evaluate = help_text(help_output, sys.executable, "-m", "packcool_controller.evaluate")
    launcher = help_text(help_output, sys.executable, str(REPO / "run_system.py"))
    for name in FIELDS:
        default = getattr(DEFAULT_OPTIONS, name)
        assert sum(line.strip().startswith(f"{name} = {default!r}:") for line in node.splitlines()) == 1, name
        flag = "--" + name.replace("_", "-")
        for text in (evaluate, launcher):
            assert sum(line.strip().startswith(flag + " ") or line.strip().startswith(flag + ",")
                       for line in text.splitlines()) == 1, (name, text)


def test_given_options_reach_the_policies():
    parser = argparse.ArgumentParser()
    ControllerOptions.add_arguments(parser)
    options = ControllerOptions.from_arguments(parser.parse_args(["--kp", "2.5", "--sigma", "0.3",
                                                                  "--mpc-horizon", "0.4", "--mpc-replan-interval", "0.05"]))
    assert (options.kp, options.constant_sigma, options.mpc_horizon) == (2.5, 0.3, 0.4)
    aliases = ControllerOptions.from_arguments(parser.parse_args(["--horizon", "0.4", "--replan-interval", "0.05"]))
    assert (aliases.mpc_horizon, aliases.mpc_replan_interval) == (0.4, 0.05)
    plant = PlantParameters()
    pi = make_policy("pi", plant, options=options)
    assert isinstance(pi, PIPolicy) and (pi.kp, pi.ki) == (2.5, DEFAULT_OPTIONS.ki)
    assert make_policy("constant", plant, options=options).sigma == 0.3
    mpc = make_policy("mpc", plant, options=options)
    assert isinstance(mpc, MPCPolicy) and (mpc.horizon_steps, mpc.replan_steps) == (40, 5) and mpc.feedback.kp == 2.5
    unset = argparse.ArgumentParser()
    ControllerOptions.add_arguments(unset, defaults=False)
    assert ControllerOptions.from_arguments(unset.parse_args([])) == DEFAULT_OPTIONS


def test_run_system_passes_only_the_options_given():
    sys.path.insert(0, str(REPO))
    try:
        import run_system
    finally:
        sys.path.remove(str(REPO))
    args = run_system.parse_args(["--policy", "pi", "--kp", "3", "--mpc-iterations", "7"])
    assert run_system.given_controller_options(args) == {"kp": 3.0, "mpc_iterations": 7}


@pytest.mark.parametrize("values,fragment", [({"kp": float("nan")}, "kp"), ({"constant_sigma": 1.5}, "constant_sigma"),
                                             ({"mpc_horizon": 0}, "mpc_horizon"), ({"mpc_iterations": 2.5}, "integer"),
                                             ({"mpc_horizon": 5, "mpc_replan_interval": 10}, "must not exceed")])
def test_bad_options_are_refused_with_their_name(values, fragment):
    with pytest.raises(ValueError, match=fragment):
        ControllerOptions(**values)
