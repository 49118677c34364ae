"""Reading and writing the reference implementation's pickle data format, safely (``docs/interop.md``).

``safe_pickle``: the restricted unpickler every foreign pickle is read with; ``convert``: the conversion to and
from this project's HDF5 files.
"""

from ltsgns_pyro.data.interop.convert import (
    LAYOUTS,
    ImportReport,
    InteropError,
    PointClouds,
    ReferenceLayout,
    export_pickles,
    import_pickles,
    prescribed_mask,
    split_files,
)
from ltsgns_pyro.data.interop.safe_pickle import UnsafePickleError, safe_load

__all__ = [
    "LAYOUTS", "ImportReport", "InteropError", "PointClouds", "ReferenceLayout", "UnsafePickleError",
    "export_pickles", "import_pickles", "prescribed_mask", "safe_load", "split_files",
]
