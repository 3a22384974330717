"""Clock steps: a step of the camera-IMU offset (a PTP/NTP correction, a driver restart)
is not drift: the td random walk allows microseconds. The newest td.step_frames frames are
given a td of their own (``split_td``); when it differs from the window's by more than
td.step_k sigma and td.step_min_ms in td.step_count consecutive frames, a step is declared
at the change point (``ClockSteps.detect``); the frames before it keep the old offset
(``freeze_before``) and the core re-opens td in the prior (Prior.reopen_td).

Owns: the step test's statistics and the list of steps found (summary.json). Must not
touch: values, factors, the prior (the core applies what is decided)."""
from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import T


# ridge (relative to the mean diagonal) of the clock-step test's solve
STEP_RIDGE = 1e-9


def split_td(vision, k: int, nonvis, nW: int, N: int, vidx, n_theta: int, n_glob: int | None = None):
    """Test of a td change inside the window: the newest k frames get a td of their own,
    td + delta, and delta is estimated with everything else (poses, landmarks, td, the
    prior) free, from the window's last linearisation: vision(newest) -> its reduced vision
    system (landmarks eliminated) with one more global dim, the newest slots' td change
    (VisionTerm.split_column_eliminated),
    and nonvis = (H, g), the IMU/static factors and the prior in the layout of size N.
    Linearised one step before the converged state, the test solves for delta at the minimum
    of that linear model, which is the converged state's to first order (and re-linearising
    the vision for it cost a reprojection per frame, 9 % of a run). vidx: the layout rows of
    the vision dims (n_glob of them global). Returns (delta, sigma) in seconds. (The window-alone td step is no test
    for this: a single td for a window that straddles a step explains neither side, and the
    poses absorb the step instead.)"""
    if nW < k + 3:
        return 0.0, np.inf
    newest = np.zeros(nW, bool)
    newest[-k:] = True
    Hv, gv = vision(newest)
    # the augmented vision dims are [poses, theta, delta, ext]: delta goes to index N
    nv = Hv.shape[0]
    # [vision blocks, theta, delta, ext]: the blocks are the slots' poses (and, with
    # satellites, their biases), the rows of vidx before the global dims
    d_pos = (6 * nW if n_glob is None else len(vidx) - n_glob) + n_theta
    idx = np.empty(nv, np.int64)
    base = [i for i in range(nv) if i != d_pos]
    idx[base] = vidx
    idx[d_pos] = N
    H = np.zeros((N + 1, N + 1))
    g = np.zeros(N + 1)
    H[:N, :N] = nonvis[0]
    g[:N] = nonvis[1]
    H[np.ix_(idx, idx)] += Hv
    g[idx] += gv
    return split_offset(H, g, N)


def split_offset(H: np.ndarray, g: np.ndarray, N: int):
    """The clock-step test's estimate: in the (N+1)-dim system whose last variable is the
    td change delta of the newest frames, delta and its sigma with everything else free.
    Returns (delta, sigma) in seconds ((0, inf) when not informed)."""
    h = H[:N, N]
    A = H[:N, :N] + STEP_RIDGE * np.eye(N) * max(1.0, float(np.trace(H[:N, :N])) / N)
    try:
        x = np.linalg.solve(A, np.column_stack([h, g[:N]]))
    except np.linalg.LinAlgError:
        return 0.0, np.inf
    info = float(H[N, N] - h @ x[:, 0])
    if not info > 0:
        return 0.0, np.inf
    return float((g[N] - h @ x[:, 1]) / info), float(1.0 / np.sqrt(info))


class ClockSteps:
    """The step decision (see the module docstring): split(k) -> (delta, sigma) is the
    newest k frames' own td change. Owns the list of steps found (summary.json)."""

    def __init__(self, cfg_td: dict, gate_sigma: float):
        self.tc = cfg_td
        self.gate_sigma = gate_sigma
        self.steps: list = []
        self._hist: list = []
        self._cooldown = 0

    def detect(self, split, window: list, window_size: int):
        """None, or the onset (t_cam of the first post-step frame) and the step record."""
        tc = self.tc
        if self._cooldown > 0:          # the window still holds pre-step frames
            self._cooldown -= 1
            return None
        k = int(tc["step_frames"])
        delta, sig = split(k)
        # evidence only from newest frames that pin their own td as well as the gate asks of
        # the window, and only within the linearisation's reach (image velocity x delta): a
        # parked, vibrating platform once gave delta = 12 s at sigma 12 ms (a false step)
        measurable = sig <= self.gate_sigma and abs(delta) <= float(tc["step_max_ms"]) * 1e-3
        big = (measurable and abs(delta) > float(tc["step_k"]) * sig
               and abs(delta) > float(tc["step_min_ms"]) * 1e-3)
        if not big or (self._hist and np.sign(delta) != self._hist[-1][0]):
            self._hist = []
        if not big:
            return None
        self._hist.append((float(np.sign(delta)), window[-k].t_cam, delta, sig))
        if len(self._hist) < int(tc["step_count"]):
            return None
        # where the step is: the newest frames at the first sighting straddle it (the
        # step may be only in the newest of them: on a 1.2 m/s figure-8 the onset was put
        # 0.14 s, 2 frames, early, and those pre-step frames took the new offset). The
        # change point is the split whose own td explains the most (largest
        # (delta/sigma)^2, the likelihood-ratio statistic) among the frames of the
        # sightings.
        n_split = min(k + len(self._hist) - 1, len(window) - 3)
        best, onset = -1.0, self._hist[0][1]
        pre = window[-k - 1].t_cam
        for kk in range(1, n_split + 1):
            d_k, s_k = split(kk)
            if np.isfinite(s_k) and np.sign(d_k) == np.sign(delta) and (d_k / s_k) ** 2 > best:
                best, onset, pre = (d_k / s_k) ** 2, window[-kk].t_cam, window[-kk - 1].t_cam
        self._hist = []
        self._cooldown = 2 * window_size
        # pre_t_cam_s: the window frame before the onset (frames dropped between the two are
        # on either side of the step: the caller can tell them by their stamps)
        step = {"t_s": float(window[-1].t_state), "onset_t_cam_s": float(onset), "pre_t_cam_s": float(pre),
                "innovation_s": float(delta), "window_sigma_s": float(sig)}
        self.steps.append(step)
        return onset, step

    def hold(self, frames: int):
        """No test for this many frames (a step was just applied: the window fills with
        post-step frames first)."""
        self._hist = []
        self._cooldown = int(frames)

    def retract_since(self, t_bad: float, t_fail: float, why: str):
        """Mark the clock steps detected at or after t_bad as retracted: they were found in an
        estimate that failed at t_fail (vio.health's reason why) and is thrown away. They
        stay in the list (the summary lists them with the reason) but are not steps."""
        for sp in self.steps:
            if "retracted" not in sp and sp["t_s"] >= t_bad:
                sp["retracted"] = (f"the estimate failed {t_fail - sp['t_s']:.2f} s later "
                                   f"({why}): found in the diverging estimate, not a clock step")


def freeze_before(window: list, dropped_rel: dict, t_cam_onset: float, th: np.ndarray):
    """Frames stamped before a clock step keep the offset they were taken with, th (the time
    parameters from before the step): their instant t_cam + coeff.th is baked into t_cam and
    they stop depending on the time parameters, so the re-opened td is learnt from the frames
    after the step only (a single td for a window that straddles the step is wrong for both
    sides). A state cut at another shift is moved to that instant by the next re-cut (s_lin
    keeps the difference, its coeff is zero)."""
    for kf in window:
        if kf.t_cam < t_cam_onset - 1e-9:
            target = float(kf.coeff @ th)
            kf.t_cam = kf.t_cam + target
            kf.s_lin = kf.s_lin - target     # t_state unchanged until the re-cut
            kf.coeff = np.zeros_like(kf.coeff)
    for lst in dropped_rel.values():
        for i, d in enumerate(lst):           # keyframes.DroppedFrame
            if d.t_cam < t_cam_onset - 1e-9:
                lst[i] = d._replace(t_cam=d.t_cam + float(d.coeff @ th), coeff=np.zeros_like(d.coeff))
