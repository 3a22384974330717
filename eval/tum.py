"""Read and write TUM trajectory files (``timestamp tx ty tz qx qy qz qw``, seconds, metres,
quaternion scalar LAST as evo_ape/evo_traj read it).

Forgiving about form: '#' comment lines, blank lines, any run of spaces/tabs (or commas)
between fields, CRLF line ends, trailing whitespace. Strict about content: exactly eight finite
numbers per line, unit quaternions (within 1e-3; renormalised), strictly increasing stamps;
anything else is a SequenceError naming the file and line. Must not do any evaluation.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from vio.errors import SequenceError, VioError
from vio.eval.metrics import Poses

_SPLIT = re.compile(r"[,\s]+")
QUAT_NORM_TOL = 1e-3


def read_tum(path: str | Path) -> Poses:
    path = Path(path)
    if not path.is_file():
        raise VioError(f"{path}: no such trajectory file")
    rows, lines = [], []
    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        # a binary file (an evo .zip, a bag) named as a trajectory: say where, no traceback
        raise SequenceError(path, data.count(b"\n", 0, e.start) + 1,
                            "is not text (not UTF-8: a binary file?)") from None
    for lineno, raw in enumerate(text.replace("\r\n", "\n").replace("\r", "\n").split("\n"), start=1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        fields = [f for f in _SPLIT.split(s) if f]
        if len(fields) != 8:
            raise SequenceError(path, lineno, f"expected 8 fields 'timestamp tx ty tz qx qy qz qw', found {len(fields)}")
        try:
            vals = [float(f) for f in fields]
        except ValueError:
            raise SequenceError(path, lineno, f"not a number in {s!r}") from None
        if not all(np.isfinite(vals)):
            raise SequenceError(path, lineno, "non-finite value (nan or inf)")
        n = np.linalg.norm(vals[4:8])
        if abs(n - 1.0) > QUAT_NORM_TOL:
            raise SequenceError(path, lineno, f"quaternion norm is {n:.6f}, not 1")
        if rows and vals[0] <= rows[-1][0]:
            raise SequenceError(path, lineno, f"timestamp {fields[0]} does not increase (previous {rows[-1][0]:.9f})")
        rows.append(vals)
        lines.append(lineno)
    if not rows:
        raise SequenceError(path, None, "no poses (file is empty or only comments)")
    a = np.array(rows, dtype=float)
    q_xyzw = a[:, 4:8] / np.linalg.norm(a[:, 4:8], axis=1, keepdims=True)
    q_wxyz = q_xyzw[:, [3, 0, 1, 2]]
    return Poses(a[:, 0], a[:, 1:4], q_wxyz)


def write_tum(path: str | Path, poses: Poses, header: str | None = None) -> Path:
    """Write poses (quaternions w,x,y,z in memory) as TUM (x,y,z,w on disk), 9 decimals of
    a second (nanoseconds) and 9 decimals of a metre."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    q = poses.q[:, [1, 2, 3, 0]]
    a = np.column_stack([poses.t_s, poses.p, q])
    with open(path, "w", encoding="utf-8") as fh:
        if header:
            for line in header.splitlines():
                fh.write(f"# {line}\n")
        np.savetxt(fh, a, fmt="%.9f")
    return path
