"""The evaluation CLI against the measured anchors, and the classical controllers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from packcool_controller.classical import PIPolicy
from packcool_controller.evaluate import main as evaluate_main


def test_evaluation_cli_anchors(data_dir, capsys):
    """The CLI (main(argv), in this process) reproduces the measured anchors of PI and sigma = 0.18."""
    for policy, extra, mean, std in (("pi", [], -823.0, 273.0), ("constant", ["--sigma", "0.18"], -1749.0, 401.0)):
        assert evaluate_main(["--policy", policy, *extra, "--ics", str(data_dir / "ics_public.npz"), "--json"]) == 0
        report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert report["policy"] == policy and len(report["per_ic"]) == 20
        assert report["mean"] == pytest.approx(mean, rel=0.01) and report["std"] == pytest.approx(std, rel=0.01)


def test_the_compiled_pi_step_is_the_array_form_number_for_number():
    """PIPolicy's compiled step against its equations written as array operations (as they were): equal numbers
    over 400 steps of a batch that saturates both ways, crosses zero and holds a NaN row."""
    rng = np.random.default_rng(3)
    pi, dt, kp, ki = PIPolicy(dt=0.01, kp=2.0, ki=3.0), 0.01, 2.0, 3.0
    integral, outputs = np.zeros(6), []
    for step in range(400):
        u = rng.normal(0.0, 1.5, (6, 11)) + np.sin(step / 40.0)
        u[5, 3] = np.nan if step == 100 else u[5, 3]
        m = u.sum(axis=-1) / u.shape[-1]
        tentative = integral + m * dt
        raw = 0.5 + kp * m + ki * tentative
        saturated = ((raw > 1.0) & (m > 0.0)) | ((raw < 0.0) & (m < 0.0))
        integral = np.where(saturated, integral, tentative)
        expected = np.minimum(np.maximum(0.5 + kp * m + ki * integral, 0.0), 1.0)
        np.testing.assert_array_equal(pi(u, u), expected)
        outputs.append(expected)
    finite = np.array(outputs)[:, :5]
    assert np.isnan(expected[5]) and np.any(finite == 1.0) and np.any(finite == 0.0)
    assert np.any((finite > 0.0) & (finite < 1.0))
    with pytest.raises(ValueError, match="batch, nodes"):
        pi(np.zeros((2, 3, 11)), None)


def test_pi_conditional_integration_stops_windup():
    pi = PIPolicy(dt=0.01)
    pi.reset(1)
    hot = np.full((1, 5), 3.0)
    for _ in range(100):
        sigma = pi(hot, hot)
    assert sigma[0] == 1.0 and pi.integral[0] == 0.0    # saturated high with m > 0: no integration
    cool = np.full((1, 5), -0.1)
    sigma = pi(cool, cool)
    assert sigma[0] == pytest.approx(0.5 - 0.1 - 10 * 0.001)
