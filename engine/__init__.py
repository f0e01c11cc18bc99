"""hordewatch's learning engine: pure numpy (numba optional), no web or database code.

- ``SelectiveKanervaCoder``: binary features from the nearest prototypes.
- ``Horde``: many GVFs over one feature vector, TD(lambda) or AutoStep TIDBD(lambda).
- ``HordePipeline``, ``EngineProfile``: the one path from a raw reading to learning (normalise,
  code, learn, step-size snapshots), and the settings it is built from.
- ``MPLSession``: a seeded simulation of the paper's Modular Prosthetic Limb session.
- ``Stuck``, ``Broken``, ``Flatline``, ``Drift``: fault injection as stream transforms.
- ``read_csv``, ``write_csv``, ``CsvDialect``, ``MinMaxNormaliser``: recorded data in and out;
  ``MissingValueHold`` (missing values) and ``split_at_gaps`` (time gaps).
- ``discounted_returns``, ``paper_rmse``, ``normalised_rmse``, ``per_period``: evaluation.

The paper's reproduction (``hordewatch reproduce``: experiments, report, command line) is
the subpackage :mod:`engine.paper`, which is not imported here: it brings plotly and a
process pool, and this package imports nothing but numpy (numba optional) and the stdlib.
"""

from engine.coding import SelectiveKanervaCoder
from engine.datasets import (CsvDialect, CsvFormatError, MinMaxNormaliser, MissingValueHold, Period, SensorStream,
                             find_gaps, read_csv, split_at_gaps, write_csv)
from engine.evaluation import discounted_returns, normalised_rmse, paper_rmse, per_period
from engine.faults import Broken, Drift, FaultChain, Flatline, Stuck, apply_faults
from engine.horde import Horde
from engine.mpl import MPL_SENSORS, SENSOR_GROUPS, SENSOR_NAMES, MPLSession, SensorSpec
from engine.pipeline import HordePipeline
from engine.profile import EngineProfile

__all__ = [
    "Broken",
    "CsvDialect",
    "CsvFormatError",
    "Drift",
    "EngineProfile",
    "FaultChain",
    "Flatline",
    "Horde",
    "HordePipeline",
    "MPLSession",
    "MPL_SENSORS",
    "MinMaxNormaliser",
    "MissingValueHold",
    "Period",
    "SENSOR_GROUPS",
    "SENSOR_NAMES",
    "SelectiveKanervaCoder",
    "SensorSpec",
    "SensorStream",
    "Stuck",
    "apply_faults",
    "discounted_returns",
    "find_gaps",
    "normalised_rmse",
    "paper_rmse",
    "per_period",
    "read_csv",
    "split_at_gaps",
    "write_csv",
]
