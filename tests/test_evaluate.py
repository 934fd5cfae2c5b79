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
