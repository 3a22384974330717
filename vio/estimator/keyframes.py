"""The keyframe policy: whether the second-newest frame stays in the window as a keyframe.

Owns: the decision only (a pure function of three frames and the window settings); the
core drops a frame that is no keyframe (its states marginalised, its observations out)."""
from __future__ import annotations

import numpy as np

# a frame stays a keyframe when fewer than this fraction of the last keyframe's tracks
# are still seen (the tracks thinned out: the window needs new structure)
KEEP_WHEN_TRACKS_BELOW = 0.5


def keep_as_keyframe(a, b, cfg_window: dict, focal: float) -> bool:
    """Keep b (the second newest; a: the keyframe before it) only if it moved enough from a
    (median feature displacement >= kf_parallax_px), or too long has passed, or the tracks
    thinned out; otherwise drop it (VINS-Mono's second-newest marginalisation, here without
    its visual measurements). At low speed this spreads the window over more baseline, which
    scale and triangulation need. Parked frames stay: their zero-velocity anchors hold the
    platform, and the window then leaves the drive behind within size/20 Hz, so a park is
    `held` promptly."""
    common, ia, ib = np.intersect1d(a.track_ids, b.track_ids, return_indices=True)
    par = float(np.median(np.linalg.norm(a.xy[ia] - b.xy[ib], axis=1))) * focal if common.size else np.inf
    return bool(b.static or par >= cfg_window["kf_parallax_px"]
                or b.t_cam - a.t_cam >= cfg_window["kf_max_interval_s"]
                or common.size < KEEP_WHEN_TRACKS_BELOW * max(1, a.track_ids.size))
