"""Realism knobs of the simulator: the difficulties of a real platform, switched on one by one
(all off by default, so the default output does not change): rotor vibration of the IMU,
large initial IMU biases, a small track budget, outlier observations, and named presets.

Vibration (``Vibration``). A multirotor's IMU sees the rotors: a narrow-band oscillation of
the specific force and of the angular rate near the rotor frequency (EuRoC V1_01 parked with
the rotors running: std|a| 0.2-0.3 m/s^2, gyro std 0.03-0.08 rad/s). Model, per axis and per
sensor independently: a sum of ``VIB_COMPONENTS`` sinusoids with frequencies drawn uniformly
in F * (1 +- VIB_REL_HALF_BAND), random phases, each with its own slowly wandering amplitude
1 + VIB_WANDER_DEPTH * sin(2 pi f_w t + psi), f_w in VIB_WANDER_HZ: random-phase narrow-band
noise, not a pure tone. The continuous signal is SAMPLED at the IMU instants (no anti-alias
filter, as on a bare MEMS), so it aliases: f_alias = |F - fs * round(F / fs)|; with a 200 Hz
IMU a 120 Hz vibration shows up at 80 Hz (and a band near a multiple of fs would show up near
DC, i.e. as a slowly moving bias: that is physical too). Its gain is set so that its RMS over
the IMU samples of the sequence is exactly the requested RMS per axis (while parked, std|a|
is then about that RMS: the component along gravity). It is zero mean and present from the
first sample, still start included (rotors running while parked). The gyro RMS defaults to
VIB_GYRO_PER_ACCEL (0.05 rad/s per 0.3 m/s^2) times the accel RMS.
Consistency: the integrated displacement is RMS / (2 pi F)^2 (0.3 m/s^2 at 120 Hz: 0.5 um)
and the rotation gyro_RMS / (2 pi F) (0.05 rad/s: 66 urad, 0.03 px at f = 458 px), far below
the pixel noise, so the camera pose and the ground truth are the smooth motion and are NOT
perturbed; gt biases (b_w, b_a) do not include the vibration. imu0/sensor.yaml keeps the
nominal noise densities (a user must inflate them, as on real data); the truth gives the
equivalent white density RMS / sqrt(fs).

Biases (``parse_bias`` / ``initial_bias``): the initial gyro / accel bias, either a magnitude
(random direction from the seed: the direction of the default Gaussian draw, so nothing
else in the sequence moves) or explicit components "x,y,z". The random walk is added as
usual; with imu_noise off an explicit bias is still applied (constant).

Outliers (``OutlierInjector``): a fraction of the track observations are bad matches, with
the track id kept (the estimator sees them as observations of the same track). Two kinds:
  1 displaced   the observation is moved OUTLIER_PX (uniform 5-50 px) in a random direction
                (kept inside the image)
  2 id switch   the track jumps to another visible landmark 5-50 px away (its true
                projection) for SWITCH_FRAMES (2-8) frames, then comes back
A share ``switch_share`` (default 0.25) of the requested fraction comes from id switches.
Pixel noise is added to outliers as to every observation. Which observations are outliers is
recorded in the truth ([frame index, track id, kind]). Outliers are in cam0/tracks.csv only:
rendered images (--images) show every landmark where it is, so a front end that tracks the
images makes its own mismatches.

Presets (``PRESETS``): named bundles of knobs; explicitly given values override them.
This module writes nothing.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vio.errors import VioError

# ---------------------------------------------------------------- vibration
VIB_HZ = 120.0                 # default band centre, Hz (rotor vibration)
VIB_GYRO_PER_ACCEL = 0.05 / 0.3  # default gyro RMS per accel RMS, rad/s per m/s^2
VIB_COMPONENTS = 6             # sinusoids per axis and sensor
VIB_REL_HALF_BAND = 0.03       # component frequencies in F * (1 +- this): 116.4-123.6 Hz at 120
VIB_WANDER_DEPTH = 0.3         # amplitude wander depth per component
VIB_WANDER_HZ = (0.1, 0.5)     # amplitude wander rates, Hz

# ---------------------------------------------------------------- outliers
OUTLIER_PX = (5.0, 50.0)       # displacement of a bad match, px (uniform)
SWITCH_FRAMES = (2, 8)         # length of an id-switch run, frames (uniform, inclusive)
SWITCH_SHARE = 0.25            # default share of the outliers that come from id switches
OUTLIER_MARGIN_PX = 4.0        # displaced observations stay this far inside the image

KIND_DISPLACED = 1
KIND_SWITCH = 2

PRESETS: dict[str, dict] = {
    # EuRoC V1_01-like difficulties: few tracks, some bad matches, rotor vibration, a large
    # gyro bias (the rest stays at the simulator's defaults)
    "v101like": {"max_tracks": 25, "outliers": 0.05, "vibration": 0.3, "gyro_bias": 0.08},
}


def resolve_knobs(preset: str | None, **given) -> dict:
    """The knob values: preset values first, then every explicitly given (not None) value."""
    out = {}
    if preset is not None:
        if preset not in PRESETS:
            raise VioError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
        out.update(PRESETS[preset])
    out.update({k: v for k, v in given.items() if v is not None})
    for k in given:
        out.setdefault(k, None)
    return out


def aliased_hz(freq_hz: float, rate_hz: float) -> float:
    """Where a tone at freq_hz appears when sampled at rate_hz without an anti-alias filter."""
    return float(abs(freq_hz - rate_hz * np.round(freq_hz / rate_hz)))


def _narrowband(t_s: np.ndarray, rms: float, freq_hz: float, rng: np.random.Generator) -> np.ndarray:
    """(N,3) zero-mean narrow-band noise sampled at t_s; RMS over t_s exactly ``rms`` per axis."""
    n = t_s.shape[0]
    out = np.zeros((n, 3))
    for axis in range(3):
        f = freq_hz * (1.0 + rng.uniform(-VIB_REL_HALF_BAND, VIB_REL_HALF_BAND, VIB_COMPONENTS))
        phi = rng.uniform(0.0, 2.0 * np.pi, VIB_COMPONENTS)
        fw = rng.uniform(*VIB_WANDER_HZ, VIB_COMPONENTS)
        psi = rng.uniform(0.0, 2.0 * np.pi, VIB_COMPONENTS)
        for k in range(VIB_COMPONENTS):
            env = 1.0 + VIB_WANDER_DEPTH * np.sin(2.0 * np.pi * fw[k] * t_s + psi[k])
            out[:, axis] += env * np.cos(2.0 * np.pi * f[k] * t_s + phi[k])
    if rms > 0.0 and n:
        out *= rms / np.sqrt(np.mean(out ** 2, axis=0))
    else:
        out[:] = 0.0
    return out


@dataclass
class Vibration:
    accel_rms: float        # m/s^2 per axis
    gyro_rms: float         # rad/s per axis
    freq_hz: float          # band centre, Hz
    rng: np.random.Generator

    @classmethod
    def make(cls, accel_rms, freq_hz, gyro_rms, rng) -> "Vibration | None":
        a = float(accel_rms or 0.0)
        f = VIB_HZ if freq_hz is None else float(freq_hz)
        g = a * VIB_GYRO_PER_ACCEL if gyro_rms is None else float(gyro_rms)
        if not (np.isfinite(a) and np.isfinite(g) and a >= 0 and g >= 0):
            raise VioError("vibration RMS values must be finite and >= 0")
        if not (np.isfinite(f) and f > 0):
            raise VioError(f"vibration frequency must be > 0 Hz, got {f}")
        if a == 0.0 and g == 0.0:
            return None
        return cls(a, g, f, rng)

    def sample(self, t_s: np.ndarray):
        """(gyro (N,3) rad/s, accel (N,3) m/s^2) at the true IMU instants t_s (s)."""
        t_s = np.asarray(t_s, float)
        acc = _narrowband(t_s, self.accel_rms, self.freq_hz, self.rng)
        gyr = _narrowband(t_s, self.gyro_rms, self.freq_hz, self.rng)
        return gyr, acc

    def info(self, imu_rate_hz: float) -> dict:
        w = 2.0 * np.pi * self.freq_hz
        return {"accel_rms_m_s2": self.accel_rms, "gyro_rms_rad_s": self.gyro_rms,
                "freq_hz": self.freq_hz,
                "band_hz": [round(self.freq_hz * (1 - VIB_REL_HALF_BAND), 9),
                            round(self.freq_hz * (1 + VIB_REL_HALF_BAND), 9)],
                "aliased_hz": aliased_hz(self.freq_hz, imu_rate_hz), "imu_rate_hz": float(imu_rate_hz),
                "components_per_axis": VIB_COMPONENTS, "amplitude_wander_depth": VIB_WANDER_DEPTH,
                "displacement_rms_m": self.accel_rms / w ** 2, "rotation_rms_rad": self.gyro_rms / w,
                "equivalent_accel_density": self.accel_rms / np.sqrt(imu_rate_hz),
                "equivalent_gyro_density": self.gyro_rms / np.sqrt(imu_rate_hz),
                "camera_pose_perturbed": False,
                "model": "per axis: sum of sinusoids in the band, random phases, wandering "
                         "amplitudes, sampled at the IMU instants (aliased), RMS per axis over "
                         "the sequence as given; zero mean; not in gt biases"}


# ---------------------------------------------------------------- biases
def parse_bias(value, what: str = "bias"):
    """None (default draw) | magnitude (float >= 0) | explicit components (3,) array.
    Accepts numbers, "0.08", "x,y,z" strings and 3-sequences."""
    if value is None:
        return None
    if isinstance(value, str):
        parts = [p.strip() for p in value.split(",") if p.strip()]
        try:
            nums = [float(p) for p in parts]
        except ValueError:
            raise VioError(f"{what}: expected a magnitude or x,y,z, got {value!r}") from None
    elif np.ndim(value) == 0:
        nums = [float(value)]
    else:
        nums = [float(v) for v in np.asarray(value, float).ravel()]
    if len(nums) not in (1, 3) or not np.all(np.isfinite(nums)):
        raise VioError(f"{what}: expected a magnitude or 3 finite components x,y,z, got {value!r}")
    if len(nums) == 1:
        if nums[0] < 0:
            raise VioError(f"{what}: a magnitude must be >= 0, got {nums[0]}")
        return float(nums[0])
    return np.array(nums, float)


def initial_bias(request, draw: np.ndarray) -> np.ndarray:
    """The initial bias vector: the default ``draw`` (request None), the draw's direction
    scaled to a magnitude, or the explicit components."""
    if request is None:
        return np.asarray(draw, float)
    if isinstance(request, float):
        n = float(np.linalg.norm(draw))
        u = draw / n if n > 0 else np.array([1.0, 0.0, 0.0])
        return request * u
    return np.asarray(request, float).copy()


def bias_request_json(request):
    if request is None or isinstance(request, float):
        return request
    return [float(x) for x in request]


# ---------------------------------------------------------------- outliers
class OutlierInjector:
    """Turns a fraction of the track observations into bad matches, frame by frame (see the
    module doc). ``frame()`` gets the noise-free projections of this frame's tracks and of
    all landmarks and returns the noise-free positions to write plus each one's kind."""

    def __init__(self, fraction: float, switch_share: float | None, rng: np.random.Generator,
                 width: int, height: int):
        fraction = float(fraction)
        share = SWITCH_SHARE if switch_share is None else float(switch_share)
        if not (0.0 <= fraction < 1.0):
            raise VioError(f"outlier fraction must be in [0, 1), got {fraction}")
        if not (0.0 <= share <= 1.0):
            raise VioError(f"outlier switch share must be in [0, 1], got {share}")
        self.fraction, self.share, self.rng = fraction, share, rng
        self.w, self.h = float(width), float(height)
        self.rest = max(1e-12, 1.0 - fraction * share)     # observations not inside a run
        self.p_disp = fraction * (1.0 - share) / self.rest
        self.runs: dict[int, list] = {}                      # track id -> [landmark, frames left]
        self.n_obs = self.n_disp = self.n_switch = self.n_runs = 0
        self.rows: list = []                                 # [frame, track id, kind]

    def _inside(self, uv):
        m = OUTLIER_MARGIN_PX
        return ((uv[:, 0] >= m) & (uv[:, 0] <= self.w - 1 - m)
                & (uv[:, 1] >= m) & (uv[:, 1] <= self.h - 1 - m))

    def frame(self, j: int, tids: np.ndarray, lms: np.ndarray, uv0: np.ndarray,
              uv_all: np.ndarray, visible: np.ndarray):
        n = len(tids)
        out = uv0.copy()
        kind = np.zeros(n, np.int8)
        self.n_obs += n
        if n == 0:
            return out, kind
        u = self.rng.random(n)
        lo, hi = OUTLIER_PX
        # runs end early when the track or the other landmark leaves the view: the start rate
        # uses the realised mean run length so far (prior: the nominal mean, weight 5 runs)
        nominal = 0.5 * (SWITCH_FRAMES[0] + SWITCH_FRAMES[1])
        mean_run = (self.n_switch + 5.0 * nominal) / (self.n_runs + 5.0)
        p_switch = self.fraction * self.share / mean_run / self.rest
        disp = []
        for i in range(n):
            tid = int(tids[i])
            run = self.runs.get(tid)
            if run is not None:
                other, left = run
                if left > 0 and visible[other]:
                    out[i] = uv_all[other]
                    kind[i] = KIND_SWITCH
                    run[1] -= 1
                    continue
                del self.runs[tid]
            if u[i] < p_switch:
                d = np.linalg.norm(uv_all - uv0[i], axis=1)
                cand = np.flatnonzero(visible & (d >= lo) & (d <= hi))
                cand = cand[cand != lms[i]]
                if cand.size:
                    other = int(cand[self.rng.integers(cand.size)])
                    length = int(self.rng.integers(SWITCH_FRAMES[0], SWITCH_FRAMES[1] + 1))
                    self.runs[tid] = [other, length - 1]
                    out[i] = uv_all[other]
                    kind[i] = KIND_SWITCH
                    self.n_runs += 1
                    continue
                disp.append(i)                 # no landmark near enough: a displaced match
            elif u[i] < p_switch + self.p_disp:
                disp.append(i)
        if disp:
            idx = np.array(disp)
            r = self.rng.uniform(lo, hi, idx.size)
            th = self.rng.uniform(0.0, 2.0 * np.pi, idx.size)
            moved = uv0[idx] + r[:, None] * np.stack([np.cos(th), np.sin(th)], 1)
            for _ in range(5):                 # redraw directions that leave the image
                bad = ~self._inside(moved)
                if not bad.any():
                    break
                th[bad] = self.rng.uniform(0.0, 2.0 * np.pi, int(bad.sum()))
                moved = uv0[idx] + r[:, None] * np.stack([np.cos(th), np.sin(th)], 1)
            bad = ~self._inside(moved)
            if bad.any():                      # towards the image centre: always inside
                c = np.array([0.5 * (self.w - 1), 0.5 * (self.h - 1)])
                dv = c - uv0[idx[bad]]
                dv /= np.maximum(np.linalg.norm(dv, axis=1, keepdims=True), 1e-9)
                moved[bad] = uv0[idx[bad]] + r[bad, None] * dv
            out[idx] = moved
            kind[idx] = KIND_DISPLACED
        self.n_disp += int((kind == KIND_DISPLACED).sum())
        self.n_switch += int((kind == KIND_SWITCH).sum())
        for i in np.flatnonzero(kind):
            self.rows.append([int(j), int(tids[i]), int(kind[i])])
        # runs of tracks that ended this frame are forgotten
        if self.runs:
            alive = set(map(int, tids))
            for tid in [t for t in self.runs if t not in alive]:
                del self.runs[tid]
        return out, kind

    def info(self) -> dict:
        n_out = self.n_disp + self.n_switch
        return {"fraction_requested": self.fraction, "switch_share": self.share,
                "displacement_px": list(OUTLIER_PX), "switch_frames": list(SWITCH_FRAMES),
                "n_observations": int(self.n_obs), "n_outliers": int(n_out),
                "fraction": n_out / max(1, self.n_obs),
                "n_displaced": int(self.n_disp), "n_switched": int(self.n_switch),
                "n_switch_runs": int(self.n_runs),
                "columns": ["frame", "track_id", "kind"], "kinds": {"1": "displaced", "2": "id_switch"},
                "frame_index": "into truth frames.* (written frames)",
                "observations": self.rows}


def no_outliers_info() -> dict:
    return {"fraction_requested": 0.0, "n_outliers": 0, "fraction": 0.0, "observations": []}
