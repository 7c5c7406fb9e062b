"""JSON for episode metadata: numpy scalars/arrays and paths come straight from the env and the CLI."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def json_default(obj: Any) -> Any:
    """`json.dumps(default=...)` hook: numpy scalars and arrays to Python values, paths to strings."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")
