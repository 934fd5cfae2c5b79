"""The run key's authenticators: a message signed by the run's node checks, any change to a field or another key
does not (states with the plant's parameters by name included)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from packcool_sim.authenticity import RunKey
from packcool_sim.plant import PlantParameters


def signed_state(key: RunKey) -> SimpleNamespace:
    names, values = PlantParameters().report()
    state = SimpleNamespace(episode=3, step=17, t=0.17, dt=0.01, x0=0.0, dx=0.01, u=np.linspace(-1, 1, 101),
                            w=np.full(101, -5.0), sigma=0.4, reward=-0.7, terminated=False, truncated=False,
                            fail_safe=False, plant="pde", parameter_names=list(names),
                            parameter_values=np.array(values), plant_parameters=np.zeros(0), authenticator="")
    state.authenticator = key.state_tag(state.episode, state.step, state.t, state.dt, state.x0, state.dx, state.u,
                                        state.w, state.sigma, state.reward, (False, False, False),
                                        (state.plant, names, values, ()))
    return state


@pytest.mark.parametrize("change", [
    {"step": 18}, {"sigma": 0.41}, {"reward": -0.71}, {"fail_safe": True}, {"plant": "lumped"},
    {"u": np.linspace(-1, 1, 101) + 1e-12}, {"parameter_values": None}, {"parameter_names": None}])
def test_a_signed_state_checks_and_any_change_does_not(change):
    key = RunKey.generate()
    state = signed_state(key)
    assert key.state_is_authentic(state)
    assert not RunKey.generate().state_is_authentic(state)            # another run's key
    forged = SimpleNamespace(**vars(state))
    for name, value in change.items():
        if name == "parameter_values":
            value = state.parameter_values.copy()
            value[state.parameter_names.index("resistance")] = 3.0    # a plant with another R
        elif name == "parameter_names":
            value = list(reversed(state.parameter_names))
        setattr(forged, name, value)
    assert not key.state_is_authentic(forged)


def test_commands_and_summaries_are_signed_over_their_fields():
    key = RunKey.from_hex(RunKey.generate().hex())
    command = SimpleNamespace(episode=1, step=2, sigma=0.5, policy="pi", controller_id="/pack/controller pid 1")
    command.authenticator = key.command_tag(1, 2, 0.5, "pi", "/pack/controller pid 1")
    assert key.command_is_authentic(command)
    assert not key.command_is_authentic(SimpleNamespace(**(vars(command) | {"sigma": 0.6})))
    with pytest.raises(ValueError, match="16 bytes"):
        RunKey(b"short")
