"""hordewatch's learning engine: pure numpy (numba optional), no web or database code.

- ``SelectiveKanervaCoder``: binary features from the nearest prototypes.
- ``Horde``: many GVFs over one feature vector, TD(lambda) or AutoStep TIDBD(lambda).
- ``MPLSession``: a seeded simulation of the paper's Modular Prosthetic Limb session.
- ``Stuck``, ``Broken``, ``Flatline``, ``Drift``: fault injection as stream transforms.
- ``read_csv``, ``write_csv``, ``MinMaxNormaliser``: recorded data in and out.
- ``discounted_returns``, ``paper_rmse``, ``normalised_rmse``, ``per_period``: evaluation.
"""

from engine.coding import SelectiveKanervaCoder
from engine.datasets import CsvFormatError, MinMaxNormaliser, Period, SensorStream, read_csv, write_csv
from engine.evaluation import discounted_returns, normalised_rmse, paper_rmse, per_period
from engine.faults import Broken, Drift, FaultChain, Flatline, Stuck, apply_faults
from engine.horde import Horde
from engine.mpl import MPL_SENSORS, SENSOR_GROUPS, SENSOR_NAMES, MPLSession, SensorSpec

__all__ = [
    "Broken",
    "CsvFormatError",
    "Drift",
    "FaultChain",
    "Flatline",
    "Horde",
    "MPLSession",
    "MPL_SENSORS",
    "MinMaxNormaliser",
    "Period",
    "SENSOR_GROUPS",
    "SENSOR_NAMES",
    "SelectiveKanervaCoder",
    "SensorSpec",
    "SensorStream",
    "Stuck",
    "apply_faults",
    "discounted_returns",
    "normalised_rmse",
    "paper_rmse",
    "per_period",
    "read_csv",
    "write_csv",
]
