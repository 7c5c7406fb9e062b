"""Errors the user can act on: `DimwamError` (dimwam/errors.py, shared with the model package) and the
pipeline's kinds of it.

A `DimwamError` message is one line that says what is wrong and what to do; the CLI prints it without a
traceback and exits non-zero. Anything else escaping the library is a bug.
"""
from dimwam.errors import DimwamError


class StoreError(DimwamError):
    """The zarr episode dataset is missing, malformed, or used wrongly (pipeline/store.py)."""


class BagError(DimwamError):
    """A ROS 2 bag is missing, half-written, or used wrongly (pipeline/bag.py)."""
