"""JSON as every reader accepts it: no ``NaN`` or ``Infinity`` tokens (RFC 8259 has none).

Python's :func:`json.dumps` writes ``Infinity`` for an overflowed value (the power of a record
holding 1e300 is inf) and most JSON readers then refuse the whole file.  A value that is not
finite is written as ``null``, which the report's readers take as "no value".
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np


def finite_tree(obj):
    """``obj`` with every non-finite float replaced by None, numpy scalars and arrays as Python
    values, paths as strings (dicts, lists and tuples walked)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_tree(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite_tree(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite_tree(obj.tolist())
    if isinstance(obj, np.floating):
        return finite_tree(float(obj))
    if isinstance(obj, np.integer | np.bool_):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def dumps(obj, **kwargs) -> str:
    """:func:`json.dumps` of :func:`finite_tree` of ``obj`` (``allow_nan=False``: a miss is a bug here)."""
    return json.dumps(finite_tree(obj), allow_nan=False, **kwargs)
