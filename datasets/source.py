"""Open a recording whatever its kind: a sequence folder (EuRoC ASL layout, shared/FORMATS.md),
a TUM-VI folder, a ROS1/ROS2 bag or an MCAP file. Every command that takes a SEQ goes
through ``load_source``."""
from __future__ import annotations

from pathlib import Path

from vio.errors import VioError
from vio.datasets.types import Sequence


def load_source(source, repair: bool = True, recording: dict | None = None,
                progress: bool = False, ground_truth: bool = True) -> Sequence:
    """ground_truth=False: a sequence folder's ground truth is not read (seq.gt None; `vio
    run` does not use it, `vio eval` reads and checks it)."""
    p = Path(source)
    if not p.exists():
        raise VioError(f"{p} does not exist")
    from vio.datasets.kalibr import is_tumvi, load_tumvi
    from vio.datasets.rosbag import is_recording, load_recording
    if is_tumvi(p):
        return load_tumvi(p)
    if is_recording(p):
        kw = {k: v for k, v in (recording or {}).items() if v is not None}
        return load_recording(p, progress=progress, **kw)
    from vio.datasets.io import load_sequence
    return load_sequence(p, repair=repair, ground_truth=ground_truth)
