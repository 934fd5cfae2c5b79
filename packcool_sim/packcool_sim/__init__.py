"""packcool_sim: the battery-pack cooling plant (no ROS import at package level).

Importing it registers the gymnasium environment ``PackCooling-v0``.
"""

from packcool_sim.plant import PlantConfigError, PlantParameters, Stepper

__all__ = ["PlantConfigError", "PlantParameters", "Stepper"]

from packcool_sim import env as _env  # noqa: E402  (registers PackCooling-v0)

_env.register_environment()
