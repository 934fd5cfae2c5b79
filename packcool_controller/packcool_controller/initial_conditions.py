"""Initial conditions: the held-out validation ICs and the IC files that scores are measured on.

An IC is a row of Fourier coefficients C_n of u(x, 0) = sum_n C_n cos(n pi x) (packcool_sim.plant.initial_state).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from packcool_sim.plant import PlantParameters, sample_coefficients

VALIDATION_SEED = 999   # held-out random ICs for model selection; the IC files are for scoring only
TUNING_SEED = 1000      # the ICs a classical controller is tuned on (packcool-design, distill's rollout thermostat)
THERMOSTAT_TUNING_ICS = 10   # how many a thermostat tuned for a table or a teacher takes (packcool-design: its --ics, 8)


def validation_coefficients(params: PlantParameters, count: int = 20) -> np.ndarray:
    """``count`` random ICs from the training distribution, drawn with VALIDATION_SEED (never trained on:
    training draws its ICs from the run's seed)."""
    return sample_coefficients(np.random.default_rng(VALIDATION_SEED), params, count)


def tuning_coefficients(params: PlantParameters, count: int) -> np.ndarray:
    """``count`` random ICs drawn with TUNING_SEED: what packcool-design tunes a classical controller on."""
    return sample_coefficients(np.random.default_rng(TUNING_SEED), params, count)


def load_initial_conditions(path: str | Path) -> np.ndarray:
    """Fourier coefficients C of shape (N, modes) from an .npz with key 'C'."""
    path = Path(path)
    try:
        data = np.load(path)
    except FileNotFoundError:
        raise ValueError(f"{path}: initial-condition file not found") from None
    except (OSError, EOFError, ValueError) as error:    # numpy says ValueError ("pickled data") for garbage
        raise ValueError(f"{path}: not a readable .npz file: {str(error).splitlines()[0][:120]}") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: not an .npz archive (expected key 'C' with the Fourier coefficients)")
    with data:
        if "C" not in data:
            raise ValueError(f"{path}: no key 'C' (Fourier coefficients) in the file")
        coefficients = np.asarray(data["C"], dtype=np.float64)
    if coefficients.ndim != 2 or not np.all(np.isfinite(coefficients)):
        raise ValueError(f"{path}: 'C' must be a finite (N, modes) array, got shape {coefficients.shape}")
    return coefficients
