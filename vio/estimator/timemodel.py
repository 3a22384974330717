"""The time model: the time parameters theta = [td, (exposure slope), (clock drift rate),
(line time)] shared by the window, their prior, the td random walk, the excitation gate
that decides when td is estimated or held, and the clock-step test.

Sign convention: t_imu = t_cam + td. A frame's instant is t_cam + coeff . theta (coeff: 1
for td, the exposure for the slope, t_cam - t_ref for the drift rate; the line time is per
observation, its row).

Owns: which parameters there are, their coefficients and prior sigmas, the gate's
threshold and decision, the last good td and the theta history (the clock-step test is
vio.estimator.steps).
Must not touch: values, factors, the prior's matrices (the core applies what it decides)."""
from __future__ import annotations

import copy

import numpy as np

THETA_NAMES = ("td", "exposure", "clock_drift", "rolling_shutter")
# ridge of the window-alone td sigma's solve, on the Jacobi-scaled (unit-diagonal) system
TD_SIGMA_RIDGE = 1e-14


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
        self.gate_hysteresis = float(tdc["gate_hysteresis"])
        self._estimating = False         # the gate's last decision (hysteresis)
        self.held_by_imu = False         # ... and whether the IMU alone held td
        self.imu_spread = float(tdc["excitation_imu_spread"])
        self.imu_rate = np.deg2rad(float(tdc["excitation_min_rate_dps"]))
        self.recut = tdc["recut_threshold_ms"] * 1e-3
        self.settled = tdc["settled_threshold_ms"] * 1e-3
        self.held = td_mode != "online"
        self.last_good_td = td_init_s
        # (newest frame's t_cam, theta after its solve): a clock step's pre-step frames are
        # frozen at the offset from before the step's first frames entered
        self.history: list = []

    def __deepcopy__(self, memo):
        """A snapshot's copy (Estimator.snapshot): the state (the gate's decision, the last
        good td, the theta history) copied; the configuration sections shared (read only;
        deep-copying them was most of a snapshot's cost here)."""
        new = copy.copy(self)
        new.models = list(self.models)
        new.history = [(t, th.copy()) for t, th in self.history]
        return new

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

    def gate(self, sigma_window: float, imu_motion: tuple[float, float] = (np.inf, np.inf)) -> str:
        """Estimated when the window alone pins td to better than td.gate_sigma_ms and the
        IMU says the window is not at constant velocity (imu_motion = ImuTerm.
        motion_excitation: spread >= td.excitation_imu_spread or rate >=
        td.excitation_min_rate_dps); once estimating, until its sigma exceeds
        td.gate_hysteresis x that, or the IMU's figures fall below 1/td.gate_hysteresis x
        theirs (a window near a threshold otherwise flips between held and estimating from
        frame to frame, and every held frame's information on td is lost).

        Why the IMU test: on a straight 3.4 m/s drive at constant speed (backend bench's
        corridor, spread 1.0) the window's own sigma fell from 95 to 9 ms over 30 s with no
        excitation at all, and td went to -30 ms for a true -12 with sigma 4.5 (4 sigma).
        That information comes from the estimate's own small velocity and bias errors (the
        image velocity that multiplies td is the state's), not from the motion. Constant
        velocity makes a time shift exactly a shift along the track, so no model can measure
        td there; the IMU sees that directly, independent of the estimate."""
        f = 1.0 / self.gate_hysteresis if self._estimating else 1.0
        limit = self.gate_sigma * (self.gate_hysteresis if self._estimating else 1.0)
        spread, rate = imu_motion
        moving = spread >= self.imu_spread * f or rate >= self.imu_rate * f
        self._estimating = bool(sigma_window < limit and moving)
        self.held_by_imu = bool(sigma_window < limit and not moving)
        return "estimating" if self._estimating else "held"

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
    # Jacobi scaling before the ridge: the diagonal spans ~1e10 (bias random walk) to ~1
    # (velocity along the motion); a ridge relative to the MEAN diagonal (as before, 1e-10 x
    # ~8e9) added ~0.8 to every entry and read td's sigma 1.9 % low (tests/test_reference_gtsam.py)
    d = np.diag(H)
    s = np.where(d > 0, 1.0 / np.sqrt(np.where(d > 0, d, 1.0)), 1.0)
    e = np.zeros(n)
    e[th0] = 1.0
    try:
        x = np.linalg.solve(s[:, None] * H * s[None, :] + TD_SIGMA_RIDGE * np.eye(n), e * s)
    except np.linalg.LinAlgError:
        return np.inf
    var = float(x[th0] * s[th0])
    return float(np.sqrt(var)) if var > 0 else np.inf
