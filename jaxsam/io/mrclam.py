"""The MR.CLAM loader, now :mod:`jaxsam.datasets.mrclam` (re-exported here)."""

from ..datasets._mrclam_loader import (MrclamDataset, MrclamError, MrclamRobot,  # noqa: F401
                                       default_data_root, load_mrclam, read_table)

__all__ = ["MrclamRobot", "MrclamDataset", "MrclamError", "load_mrclam", "read_table",
           "default_data_root"]
