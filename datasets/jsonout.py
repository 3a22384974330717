"""JSON that every reader accepts: the run's and the diagnosis's output files (summary.json,
eval.json, diagnosis.json) go through jsonable() before json.dumps. Python's json writes NaN and
Infinity, which jq, JavaScript and most other parsers refuse; they become null here, and
numpy scalars and arrays become plain numbers and lists, paths strings."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def jsonable(o):
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return jsonable(o.tolist())
    if isinstance(o, (np.floating, float)):
        x = float(o)
        return x if math.isfinite(x) else None
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, Path):
        return str(o)
    return o
