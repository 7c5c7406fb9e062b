"""The user-facing error type, at the bottom of the package stack so that the model and the pipeline share it.

A `DimwamError` message is one line that says what is wrong and what to do; the CLI prints it without a
traceback and exits non-zero. Anything else escaping the library is a bug.
"""


class DimwamError(Exception):
    """A user-facing failure: one line, what is wrong and what to do."""
