"""The time model: the time parameters theta = [td, (exposure slope), (clock drift rate),
(line time)] shared by the window, their prior, the td random walk, the excitation gate
that decides when td is estimated or held, and the clock-step test.

Sign convention: t_imu = t_cam + td. A frame's instant is t_cam + coeff . theta (coeff: 1
for td, the exposure for the slope, t_cam - t_ref for the drift rate; the line time is per
observation, its row).

Owns: which parameters there are, their coefficients and prior sigmas, the gate's
threshold and decision, the last good td, the theta history, and the clock steps found.
Must not touch: values, factors, the prior's matrices (the core applies what it decides)."""
from __future__ import annotations

import numpy as np

THETA_NAMES = ("td", "exposure", "clock_drift", "rolling_shutter")
# ridge (relative to the mean diagonal) of the window-alone td sigma's solve
TD_SIGMA_RIDGE = 1e-10
# ridge (relative to the mean diagonal) of the clock-step test's solve
STEP_RIDGE = 1e-9


class TimeModel:
    def __init__(self, cfg: dict, theta_models: list, td_mode: str, td_init_s: float,
                 t_drift_ref: float = 0.0):
        self.models = ["td"] + [m for m in theta_models if m != "td"]
        self.n = len(self.models)
        self.mode = td_mode
        self.t_drift_ref = t_drift_ref
        tdc = cfg["td"]
        self.tdc = tdc
        self.mc = cfg["models"]
        self.rw_var_per_s = (tdc["random_walk_ms_per_sqrt_s"] * 1e-3) ** 2
        if "clock_drift" in theta_models:
            # the drift-rate state carries the change of td: a random walk on top would
            # absorb part of a linear drift and bias the rate low (measured ~10 %)
            self.rw_var_per_s *= float(cfg["models"]["clock_drift_rw_factor"])
        self.gate_sigma = tdc["gate_sigma_ms"] * 1e-3
        self.recut = tdc["recut_threshold_ms"] * 1e-3
        self.held = td_mode != "online"
        self.last_good_td = td_init_s
        # (newest frame's t_cam, theta after its solve): a clock step's pre-step frames are
        # frozen at the offset from before the step's first frames entered
        self.history: list = []

    def initial(self, td_s: float) -> np.ndarray:
        th = np.zeros(self.n)
        th[0] = td_s
        return th

    def coeff(self, t_cam: float, exposure_s: float) -> np.ndarray:
        """Frame-level coefficients of theta (the line time's row term is per observation)."""
        c = np.zeros(self.n)
        for k, m in enumerate(self.models):
            if m == "td":
                c[k] = 1.0
            elif m == "exposure":
                c[k] = exposure_s
            elif m == "clock_drift":
                c[k] = t_cam - self.t_drift_ref
        return c

    def prior_sigmas(self) -> np.ndarray:
        mc = self.mc
        return np.array([{"td": self.tdc["prior_sigma_ms"] * 1e-3,
                          "exposure": mc["exposure_prior_sigma"],
                          "clock_drift": mc["clock_drift_prior_sigma_ppm"] * 1e-6,
                          "rolling_shutter": mc["rolling_shutter_prior_sigma_us"] * 1e-6}[m]
                         for m in self.models])

    def gate(self, sigma_window: float) -> str:
        """Estimated when the window alone pins td to better than td.gate_sigma_ms."""
        return "estimating" if sigma_window < self.gate_sigma else "held"

    def excitation(self, sigma_window: float) -> float:
        return (self.gate_sigma / sigma_window) ** 2 if np.isfinite(sigma_window) else 0.0

    def record(self, t_cam: float, theta: np.ndarray, keep: int):
        self.history.append((float(t_cam), theta.copy()))
        if len(self.history) > keep:
            del self.history[0]

    def before(self, t_cam: float, default: np.ndarray) -> np.ndarray:
        """theta after the solve of the last frame stamped before t_cam (default: none)."""
        pre = [th for t, th in self.history if t < t_cam - 1e-9]
        return pre[-1] if pre else default


def window_td_sigma(H: np.ndarray, th0: int, n_theta: int) -> float:
    """Marginal sigma of td (row th0) from the window's own information H: vision + IMU +
    static factors + the prior with its theta information removed. It sees td's correlation
    with poses and landmarks, so a straight constant-speed drive (where a time shift is a
    position shift) gives a large sigma however fast the features move.

    The other time parameters (exposure slope, drift rate, line time) are conditioned on,
    not marginalised: inside one window they are collinear with td (exposure and t - t_ref
    barely change in half a second), and the question the gate asks is how well this window
    pins the CURRENT time shift. Their own information accumulates in the prior as exposure
    and time vary. The extrinsic stays in (marginalised)."""
    keep = np.setdiff1d(np.arange(H.shape[0]), np.arange(th0 + 1, th0 + n_theta))
    H = H[np.ix_(keep, keep)]
    n = H.shape[0]
    reg = TD_SIGMA_RIDGE * max(1.0, float(np.trace(H)) / n)
    e = np.zeros(n)
    e[th0] = 1.0
    try:
        x = np.linalg.solve(H + reg * np.eye(n), e)
    except np.linalg.LinAlgError:
        return np.inf
    var = float(x[th0])
    return float(np.sqrt(var)) if var > 0 else np.inf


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
    """A step of the camera-IMU offset (a PTP/NTP correction, a driver restart) is not
    drift: the random walk allows microseconds. The newest td.step_frames frames are given a
    td of their own (split(k) -> (delta, sigma)); when it differs from the window's by more
    than td.step_k sigma and td.step_min_ms in td.step_count consecutive frames, a step is
    declared at the change point (`detect`). Owns the list of steps found (summary.json)."""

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
        for kk in range(1, n_split + 1):
            d_k, s_k = split(kk)
            if np.isfinite(s_k) and np.sign(d_k) == np.sign(delta) and (d_k / s_k) ** 2 > best:
                best, onset = (d_k / s_k) ** 2, window[-kk].t_cam
        self._hist = []
        self._cooldown = 2 * window_size
        step = {"t_s": float(window[-1].t_state), "onset_t_cam_s": float(onset),
                "innovation_s": float(delta), "window_sigma_s": float(sig)}
        self.steps.append(step)
        return onset, step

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
        for i, (t_cam, coeff, rel) in enumerate(lst):
            if t_cam < t_cam_onset - 1e-9:
                lst[i] = (t_cam + float(coeff @ th), np.zeros_like(coeff), rel)
