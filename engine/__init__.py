"""hordewatch's learning engine: pure numpy (numba optional), no web or database code.

- ``SelectiveKanervaCoder``: binary features from the nearest prototypes.
- ``Horde``: many GVFs over one feature vector, TD(lambda) or AutoStep TIDBD(lambda).
"""

from engine.coding import SelectiveKanervaCoder
from engine.horde import Horde

__all__ = ["Horde", "SelectiveKanervaCoder"]
