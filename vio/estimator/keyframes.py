"""The keyframe policy: whether the second-newest frame stays in the window as a keyframe.

Owns: the decision only (a pure function of three frames and the window settings); the
core drops a frame that is no keyframe (its states marginalised, its observations out)."""
from __future__ import annotations

from typing import NamedTuple

import gtsam
import numpy as np

# a frame stays a keyframe when fewer than this fraction of the last keyframe's tracks
# are still seen (the tracks thinned out: the window needs new structure)
KEEP_WHEN_TRACKS_BELOW = 0.5


def keep_as_keyframe(a, b, cfg_window: dict, focal: float, min_interval_s: float = 0.0) -> bool:
    """Keep b (the second newest; a: the keyframe before it) only if it moved enough from a
    (median feature displacement >= kf_parallax_px), or too long has passed, or the tracks
    thinned out; otherwise drop it (VINS-Mono's second-newest marginalisation, here without
    its visual measurements). At low speed this spreads the window over more baseline, which
    scale and triangulation need. Parked frames stay: their zero-velocity anchors hold the
    platform, and the window then leaves the drive behind within size/20 Hz, so a park is
    `held` promptly. A frame less than min_interval_s after a is dropped unless the tracks
    thinned out (the start window: its keyframes must span seconds, see StartWindow)."""
    n_common, par_norm = _common_parallax(a, b)
    thinned = n_common < KEEP_WHEN_TRACKS_BELOW * max(1, a.track_ids.size)
    if b.static or thinned:
        return True
    dt = b.t_cam - a.t_cam
    if dt < min_interval_s:
        return False
    par = par_norm * focal if n_common else np.inf
    return bool(par >= cfg_window["kf_parallax_px"] or dt >= cfg_window["kf_max_interval_s"])


# frame pairs whose common tracks and parallax _common_parallax keeps: the same pair is asked
# about by the propagation test, the solve and the next frame's keyframe decision
PARALLAX_CACHE = 8
_par_cache: dict = {}


def _common_parallax(a, b):
    """(tracks a and b share, their median displacement in normalised units) of two frames
    (their tracks and points never change once made)."""
    hit = _par_cache.get((id(a), id(b)))
    if hit is not None and hit[0] is a and hit[1] is b:
        return hit[2]
    common, ia, ib = np.intersect1d(a.track_ids, b.track_ids, return_indices=True)
    out = (common.size, float(np.median(np.linalg.norm(a.xy[ia] - b.xy[ib], axis=1))) if common.size else 0.0)
    if len(_par_cache) >= PARALLAX_CACHE:
        del _par_cache[next(iter(_par_cache))]
    _par_cache[(id(a), id(b))] = (a, b, out)
    return out


class DroppedFrame(NamedTuple):
    """A frame that left the window as no keyframe, as kept until it is written (core
    _finish): its pose relative to the keyframe a before it, and the newest frame c's then,
    both from the solve that dropped it."""
    t_cam: float              # its camera stamp (+ coeff . time parameters: its instant)
    coeff: np.ndarray
    rel: gtsam.Pose3          # a -> b
    rel_c: gtsam.Pose3        # a -> c
    c_id: int
    frac: float               # (t_b - t_a) / (t_c - t_a)
    id: int


def bend_dropped(Pb: gtsam.Pose3, Pc_then: gtsam.Pose3, Pc_now: gtsam.Pose3, frac: float) -> gtsam.Pose3:
    """A dropped frame's pose Pb (carried by its keyframe) moved by frac (its time fraction
    from the keyframe to the frame c after it) of how c moved from where the dropping solve
    had it (Pc_then, carried by the same keyframe) to where it is now (Pc_now): position
    linearly in the world frame, rotation by frac of the world-frame rotation Pc_now Pc_then^-1.
    frac 0 leaves the keyframe's end untouched, frac 1 would put b on c: the written
    trajectory is continuous at both keyframes."""
    dR = Pc_now.rotation().compose(Pc_then.rotation().inverse())
    R = gtsam.Rot3.Expmap(frac * gtsam.Rot3.Logmap(dR)).compose(Pb.rotation())
    t = Pb.translation() + frac * (Pc_now.translation() - Pc_then.translation())
    return gtsam.Pose3(R, t)


class StartWindow:
    """How many keyframes the window keeps: window.size, or up to window.start_size while the
    newest state is less than window.start_span_s after the first state of an initialisation
    from motion. There the estimate knows least: the scale is known to 10-25 %, and on gentle
    motion only seconds later is it known better; a fixed-lag window writes those poses as it
    marginalises them, so the first seconds are kept until the data has pinned them (measured
    on a 1.2 m/s figure-8 started in motion: 0.5 m of error over the first 4 s with a
    10-keyframe window). A static start knows its velocity, zero, and so its scale: no start
    window. It ends early once the newest velocity's sigma along the motion is below
    window.start_exit_rel_sigma of the speed: the scale is pinned, and a longer window only
    costs time (a 2 m/s figure-8 or a shake knows it within a second or two)."""

    def __init__(self, cfg_window: dict):
        self.wc = cfg_window
        self.W = int(cfg_window["size"])
        self.t_start = None              # first state of this initialisation from motion
        self.t_init = None               # first state of this initialisation
        self.lasted_s = None             # how long the last start window lasted (summary)

    def min_interval_s(self, n_window: int, t_b: float) -> float:
        """How far apart keyframes of an open start window must be (0: closed): its free
        keyframe slots spread over the rest of its span, so that the start_size keyframes
        span start_span_s, at most kf_max_interval_s (then the window may fill first). By
        parallax alone a 1.2 m/s figure-8 keyframes ~8 times a second: 30 keyframes were
        3.6 s, and the first 3 s left the window with their scale 10-17 % short. The window
        starts with a few frames, so this is ~0.29 s from the start (8 s over ~27 slots) and
        adapts when frames are kept for thinned tracks or the window fills. A fixed 0.25 s did
        as well on average; with 30 % bad matches single seeds are sensitive to the keyframe
        instants either way (one seed ended +3.2 ms off with 0.25 s, +0.15 ms with this)."""
        if not self.open or not self.wc["start_kf_spread"]:
            return 0.0
        rem = self.t_start + float(self.wc["start_span_s"]) - t_b
        free = int(self.wc["start_size"]) - n_window
        if rem <= 0:
            return 0.0
        return min(rem / max(free, 1), float(self.wc["kf_max_interval_s"]))

    def begin(self, t_state: float, moving: bool):
        self.t_start = t_state if moving else None
        self.t_init = t_state                # either start: its first state (settled)
        self.lasted_s = None

    def settled(self, t_newest: float) -> bool:
        """The window is past its start: no start window open, and the newest state at least
        start_span_s after the initialisation's first state, static or from motion (while
        the scale and the biases converge the satellites' IMU terms pulled td: see
        vio.estimator.satellites)."""
        return (not self.open and self.t_init is not None
                and t_newest - self.t_init >= float(self.wc["start_span_s"]))

    @property
    def open(self) -> bool:
        return self.t_start is not None

    def size(self, t_newest: float | None) -> int:
        wc = self.wc
        if self.t_start is not None and t_newest is not None:
            if t_newest - self.t_start < float(wc["start_span_s"]):
                return max(self.W, int(wc["start_size"]))
            self.lasted_s = float(wc["start_span_s"])
            self.t_start = None
        return self.W

    def maybe_end(self, v: np.ndarray, cov_v: np.ndarray, t_newest: float):
        """End it if the newest velocity v (covariance cov_v) is pinned along the motion."""
        wc = self.wc
        sp = float(np.linalg.norm(v))
        if sp < float(wc["start_exit_min_speed_m_s"]):
            return
        u = v / sp
        rel = float(np.sqrt(max(u @ cov_v @ u, 0.0))) / sp
        if rel < float(wc["start_exit_rel_sigma"]):
            self.lasted_s = float(t_newest - self.t_start)
            self.t_start = None


# the td window ends when td is known to this fraction of window.td_window_sigma_ms
# (hysteresis: a sigma hovering at the threshold must not toggle the window every frame)
TD_WINDOW_EXIT = 0.75


class TdSigmaGate:
    """On while td is estimated online and known to less than a threshold: on above it, off
    below TD_WINDOW_EXIT x it (hysteresis); a held td leaves it as it was. Starts on (td is
    not known at the start); threshold 0: always on."""

    def __init__(self, threshold_s: float):
        self.sigma_s = float(threshold_s)
        self.on = True

    def update(self, status: str, sigma_s: float):
        if self.sigma_s <= 0 or status != "estimating":
            return
        if sigma_s > self.sigma_s:
            self.on = True
        elif sigma_s < TD_WINDOW_EXIT * self.sigma_s:
            self.on = False


class TdWindow:
    """How many keyframes the window keeps while td is poorly known: at least
    window.td_size while the last solve estimated td online with a sigma above
    window.td_window_sigma_ms (until it falls below TD_WINDOW_EXIT x that). Why: td's
    information is what survives the elimination of each track's landmark, and a track
    seen over more keyframes keeps more of it; on gentle motion that information is scarce
    (a 1.4 m/s slalom started in motion: sigma 0.70 ms after 30 s with 10 keyframes, 0.60
    with 12; 10 seeds: mean |td error| 0.53 -> 0.35 ms, ATE 0.058 -> 0.050 m), while on
    fast motion td is pinned within seconds and the extra keyframes would only cost CPU
    (td known to 0.1 ms is 0.3 mm of pose error at 3 m/s). Fixed td or kept landmarks: no
    td window; while held it stays as it was."""

    def __init__(self, cfg_window: dict, online: bool):
        # not with kept landmarks (sparse tracks): they keep the long tracks' points as states
        # already, and the two together cost: real V1_01 with the camera 30 ms late moved td
        # by 30.12 ms instead of 30.00, V1_01-like motion starts |td err| 0.35 -> 0.41 ms
        self.n = int(cfg_window["td_size"]) if online and int(cfg_window["kept_landmarks"]) == 0 else 0
        self.gate = TdSigmaGate(float(cfg_window["td_window_sigma_ms"]) * 1e-3)

    @property
    def on(self) -> bool:
        return self.n > 0 and self.gate.on

    def update(self, status: str, sigma_s: float):
        self.gate.update(status, sigma_s)   # a held td keeps the window it had (no toggling)

    def size(self, n: int) -> int:
        return max(n, self.n) if self.on else n
