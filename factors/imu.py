"""IMU preintegration between two arbitrary instants, the project's one scheme (used by the
estimator's CombinedImuFactors and by the initialiser): the samples are read as a
piecewise-linear signal, cut exactly at the interval's ends, and each piece is fed to GTSAM
with its midpoint value and the specific force pre-rotated by half the piece's rotation
(second order; see integrate_pieces). The estimator can re-cut the intervals whenever the
keyframe instants move with td. ImuBuffer keeps recent preintegrations and continues a new
one from a kept one that starts at the same instant and bias. The pieces' values and the
pre-rotation are compiled (numba, cached per checkout like vio.estimator.kernels). No I/O."""
from __future__ import annotations

from typing import Protocol

import gtsam
import numpy as np
from numba import njit


class ImuCalib(Protocol):
    """What the preintegration needs of an IMU calibration (vio.datasets.types.ImuCalib has
    it): factors sit below the data readers and never import them."""
    gyroscope_noise_density: float
    accelerometer_noise_density: float
    gyroscope_random_walk: float
    accelerometer_random_walk: float


def make_params(imu_calib: ImuCalib, gravity: float = 9.81, noise_scale: float = 1.0,
                integration_sigma: float = 1e-4, gyro_density: float | None = None,
                accel_density: float | None = None) -> gtsam.PreintegrationCombinedParams:
    """Continuous-time noise densities from sensor.yaml (GTSAM divides by dt itself);
    gyro_density / accel_density replace the white-noise densities (gap bridging)."""
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(gravity)
    s = noise_scale
    gd = s * imu_calib.gyroscope_noise_density if gyro_density is None else gyro_density
    ad = s * imu_calib.accelerometer_noise_density if accel_density is None else accel_density
    p.setGyroscopeCovariance(gd ** 2 * np.eye(3))
    p.setAccelerometerCovariance(ad ** 2 * np.eye(3))
    p.setBiasOmegaCovariance((s * imu_calib.gyroscope_random_walk) ** 2 * np.eye(3))
    p.setBiasAccCovariance((s * imu_calib.accelerometer_random_walk) ** 2 * np.eye(3))
    p.setIntegrationCovariance(integration_sigma ** 2 * np.eye(3))
    return p


# preintegrations an ImuBuffer keeps (the satellites of one keyframe interval ask for the
# same a -> b and a -> c again at every drop while no solve has moved a's bias)
PIM_CACHE = 64

# starts (params, bias, t0) whose checkpoints an ImuBuffer keeps, and checkpoints per start
# (a keyframe interval's frames continue the newest; a refresh at a new bias starts again)
CHECKPOINT_STARTS = 32
CHECKPOINTS_PER_START = 8

# pieces shorter than this are skipped (two samples with the same stamp, or an interval end
# on a sample)
MIN_PIECE_S = 1e-9


def pieces(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, t0: float, t1: float):
    """(dt, gyro, accel) pieces covering [t0, t1] of the piecewise-linear signal through the
    samples (t, gyro, accel): cut at every sample inside and at t0, t1, each with its value at
    the piece's midpoint (= the mean of its two end values)."""
    if t1 <= t0:
        return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    i0 = int(np.searchsorted(t, t0, side="right"))
    i1 = int(np.searchsorted(t, t1, side="left"))
    cuts = np.concatenate([[t0], t[i0:i1], [t1]])
    # only the samples that bracket [t0, t1] (the same values: a midpoint reads its two
    # neighbours, the ends clamp as before)
    lo, hi = max(i0 - 1, 0), min(i1 + 1, t.shape[0])
    dt, v = piece_values(t[lo:hi], gyro[lo:hi], accel[lo:hi], cuts)
    return dt, v[:, :3], v[:, 3:]


def piece_values(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, cuts: np.ndarray):
    """(dt, values (k, 6) [gyro, accel]) of the pieces between consecutive cuts of the
    signal (gyro, accel), each (n, 3), sampled at t: each piece's value at its midpoint as
    np.interp gives it (its formula on the bracketing samples; before the first sample the
    first value, from the last on the last). Pieces of at most MIN_PIECE_S are left out. A
    piece's value depends on its own cuts alone, so a preintegration extended piece by piece
    equals one made at once (ImuBuffer.preintegrate)."""
    # (writable C arrays: a read-only one is another signature, compiled anew; ImuBuffer's
    # are its own, the initialiser's are short slices)
    req = ("C", "W")
    return _piece_values(np.require(t, np.float64, req), np.require(gyro, np.float64, req),
                         np.require(accel, np.float64, req), np.require(cuts, np.float64, req), MIN_PIECE_S)


@njit(cache=True, nogil=True)
def _piece_values(t, gyro, accel, cuts, min_piece):
    """piece_values, compiled. Why by hand: numpy's ~25 small array operations a call (six
    interp calls before, or the vectorised form) cost ~50 us for the ~40 pieces of a frame
    interval, more than GTSAM's integration of them."""
    k = cuts.shape[0] - 1
    n = t.shape[0]
    dt = np.empty(k)
    v = np.zeros((k, 6))
    m = 0
    j = np.searchsorted(t, 0.5 * (cuts[0] + cuts[1]), side="right") if k > 0 and n else 0
    for i in range(k):
        d = cuts[i + 1] - cuts[i]
        if not d > min_piece:
            continue
        x = 0.5 * (cuts[i] + cuts[i + 1])
        dt[m] = d
        if n:
            while j < n and t[j] <= x:                  # t[j - 1] <= x < t[j] (cuts ascend)
                j += 1
            for c in range(6):
                sig = gyro if c < 3 else accel
                q = c % 3
                if j == 0:
                    v[m, c] = sig[0, q]
                elif j >= n:
                    v[m, c] = sig[n - 1, q]
                else:
                    lo = j - 1
                    s_lo = sig[lo, q]
                    v[m, c] = (sig[j, q] - s_lo) / (t[j] - t[lo]) * (x - t[lo]) + s_lo
        m += 1
    return dt[:m], v[:m]


def half_step_rotated(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Exp(w) x for rotation vectors w (k, 3) and vectors x (k, 3) (Rodrigues on the vectors:
    x + A w × x + B w × (w × x), A = sin|w| / |w|, B = 2 sin^2(|w|/2) / |w|^2, their series
    below 1e-4 rad). Why by hand: scipy's Rotation costs ~130 us a call (from_rotvec +
    apply) for the ~40 pieces of a frame interval, more than the integration it feeds."""
    req = ("C", "W")
    return _half_step_rotated(np.require(w, np.float64, req), np.require(x, np.float64, req))


@njit(cache=True, nogil=True)
def _half_step_rotated(w, x):
    out = np.empty_like(x)
    for i in range(w.shape[0]):
        w0, w1, w2 = w[i, 0], w[i, 1], w[i, 2]
        x0, x1, x2 = x[i, 0], x[i, 1], x[i, 2]
        t2 = w0 * w0 + w1 * w1 + w2 * w2
        th = np.sqrt(t2)
        if th < 1e-4:
            A, B = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
        else:
            h = np.sin(0.5 * th) / th
            A, B = np.sin(th) / th, 2.0 * h * h
        c0 = w1 * x2 - w2 * x1
        c1 = w2 * x0 - w0 * x2
        c2 = w0 * x1 - w1 * x0
        out[i, 0] = x0 + A * c0 + B * (w1 * c2 - w2 * c1)
        out[i, 1] = x1 + A * c1 + B * (w2 * c0 - w0 * c2)
        out[i, 2] = x2 + A * c2 + B * (w0 * c1 - w1 * c0)
    return out


def copy_preintegration(pim):
    """An independent copy of a GTSAM combined preintegration. Why this way: the wheel wraps
    no copy constructor, and copy.copy goes through its serialisation (0.3-0.6 ms); a
    CombinedImuFactor copies the preintegration it is given in C++ and hands out its own copy
    (kept alive with it): ~10 us."""
    return gtsam.CombinedImuFactor(0, 1, 2, 3, 4, 5, pim).preintegratedMeasurements()


def integrate_pieces(pim, dt: np.ndarray, gyro: np.ndarray, accel: np.ndarray, bias_gyro, bias_accel):
    """Feed the pieces to a GTSAM preintegration. GTSAM rotates a step's specific force by the
    rotation at the START of the step; the mean of R(tau) a over the step is
    R_start Exp(w dt/2) a (to second order), so the midpoint specific force is pre-rotated
    by half the step's rotation (bias removed first; GTSAM subtracts its biasHat from what it
    is given, so the bias is added back after rotating). Without it the velocity integrates a
    specific force that lags the rotation by half a sample period (2.5 ms at 200 Hz)."""
    bg = np.asarray(bias_gyro, float)
    ba = np.asarray(bias_accel, float)
    if not dt.shape[0]:
        return pim
    a_rot = half_step_rotated((gyro - bg) * (0.5 * dt)[:, None], accel - ba) + ba
    for k in range(dt.shape[0]):
        pim.integrateMeasurement(a_rot[k], gyro[k], float(dt[k]))
    return pim


class ImuBuffer:
    """IMU samples on a float time axis (seconds from a reference) with interval
    preintegration (pieces + integrate_pieces): the interval ends are cut exactly at the
    requested instants, between samples the signal is linear."""

    def __init__(self, t_s: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                 gap_periods: float = 5.0):
        # (writable C arrays, copied only if not: the compiled piece_values takes them as
        # they are, and a read-only array would be another signature to compile)
        req = ("C", "W")
        self.t = np.require(t_s, np.float64, req)
        self.gyro = np.require(gyro, np.float64, req).reshape(-1, 3)
        self.accel = np.require(accel, np.float64, req).reshape(-1, 3)
        # gaps: sample steps longer than gap_periods x the median period (a USB hiccup, a
        # driver restart). Across one the interpolated signal is made up, not measured.
        d = np.diff(self.t)
        pos = d[d > 0]
        self.period = float(np.median(pos)) if pos.size else 0.0
        big = np.nonzero(d > gap_periods * self.period)[0] if self.period > 0 else np.zeros(0, int)
        self.gaps = np.column_stack([self.t[big], self.t[big + 1]]) if big.size else np.zeros((0, 2))
        self._pims: dict = {}
        # (id(params), t0, bias) -> (params, {sample index m: preintegration over the whole
        # pieces from t0 to sample m - 1}) (_integrate)
        self._checkpoints: dict = {}

    def gap_within(self, t0: float, t1: float) -> float:
        """Seconds of [t0, t1] that fall inside IMU gaps."""
        if not len(self.gaps):
            return 0.0
        lo = np.maximum(self.gaps[:, 0], t0)
        hi = np.minimum(self.gaps[:, 1], t1)
        return float(np.sum(np.clip(hi - lo, 0.0, None)))

    def preintegrate(self, params, bias: gtsam.imuBias.ConstantBias, t0: float, t1: float):
        """The preintegration over [t0, t1] at bias. The last PIM_CACHE are kept and returned
        again for the same (params, bias, t0, t1): the result is the same object, which no
        caller changes (GTSAM's factors copy it; the satellites only predict with it). On a
        170 s sequence with satellites 9,096 preintegrations were asked for, 3,340 of them
        distinct. A new one continues the longest one kept from the same (params, bias, t0)
        that ends at a sample before t1 (_checkpoint): the frames of a keyframe interval ask
        for a -> b, a -> c, a -> d ... at one bias, and each was integrated from a again
        (329,636 GTSAM steps for 68,000 samples on that sequence)."""
        key = (id(params), float(t0), float(t1), np.asarray(bias.vector(), float).tobytes())
        hit = self._pims.get(key)
        if hit is not None and hit[0] is params:      # (params held: its id is not reused)
            return hit[1]
        pim = self._integrate(params, bias, float(t0), float(t1), key[3])
        if len(self._pims) >= PIM_CACHE:
            del self._pims[next(iter(self._pims))]
        self._pims[key] = (params, pim)
        return pim

    def _integrate(self, params, bias, t0: float, t1: float, bias_key: bytes):
        """The preintegration over [t0, t1] (pieces: cut at t0, at every sample inside and at
        t1), continued from the checkpoint of (params, bias, t0) that has integrated the most
        whole pieces before t1: a preintegration up to a sample is the start of every longer
        one (GTSAM integrates step by step, piece_values gives the same pieces), so the result
        is bit for bit the one made from t0. Whole pieces reached are kept as a checkpoint;
        the last, partial piece goes into a copy."""
        pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
        if t1 <= t0:
            return pim
        bg, ba = bias.gyroscope(), bias.accelerometer()
        t = self.t
        i0 = int(np.searchsorted(t, t0, side="right"))
        i1 = int(np.searchsorted(t, t1, side="left"))
        if i1 > i0:
            ck = (id(params), t0, bias_key)
            held = self._checkpoints.get(ck)
            if held is None or held[0] is not params:
                held = (params, {})
            m, base = i0, None
            for mm, p in held[1].items():
                if m < mm <= i1:
                    m, base = mm, p
            if i1 > m:
                run = pim if base is None else copy_preintegration(base)
                cuts = np.concatenate([[t0 if m == i0 else t[m - 1]], t[m:i1]])
                dt, v = piece_values(t, self.gyro, self.accel, cuts)
                integrate_pieces(run, dt, v[:, :3], v[:, 3:], bg, ba)
                held[1][i1] = run
                if len(held[1]) > CHECKPOINTS_PER_START:
                    del held[1][next(iter(held[1]))]
                base = run
            self._checkpoints.pop(ck, None)
            self._checkpoints[ck] = held                 # (most recently used last)
            if len(self._checkpoints) > CHECKPOINT_STARTS:
                del self._checkpoints[next(iter(self._checkpoints))]
            pim = copy_preintegration(base)
        last = np.array([t0 if i1 == i0 else t[i1 - 1], t1])
        dt, v = piece_values(t, self.gyro, self.accel, last)
        return integrate_pieces(pim, dt, v[:, :3], v[:, 3:], bg, ba)

    def span(self, t0: float, t1: float) -> slice:
        """The samples stamped within [t0, t1] (both ends included)."""
        return slice(int(np.searchsorted(self.t, t0, side="left")), int(np.searchsorted(self.t, t1, side="right")))

    def window(self, t0: float, t1: float):
        """(gyro, accel) of the samples within [t0, t1]."""
        s = self.span(t0, t1)
        return self.gyro[s], self.accel[s]
