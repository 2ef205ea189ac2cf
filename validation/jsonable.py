"""Metric results as JSON can hold them: numpy scalars and arrays to Python, NaN and infinities to null."""

from __future__ import annotations

import math

import numpy as np


def jsonable(x):
    """``x`` with dict keys as strings, arrays as lists, numpy scalars as Python ones, non-finite floats as None."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x
