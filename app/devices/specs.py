"""Built-in sensor specs, by name."""

from __future__ import annotations

from dataclasses import asdict

from engine.mpl import MPL_SENSORS


def mpl_v3_sensors() -> list[dict]:
    """The simulated Modular Prosthetic Limb's 108 sensors, exactly as ``engine.mpl`` streams them."""
    return [asdict(spec) for spec in MPL_SENSORS]


BUILTIN_SENSOR_SPECS = {"mpl-v3": mpl_v3_sensors}
