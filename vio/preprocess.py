"""Input-side effect models, applied to a loaded Sequence before estimation:
- imu_batch: IMU samples delivered in bursts and all stamped at arrival are back-dated, each
  by its index in the burst at the nominal rate (the last sample keeps the arrival stamp);
- frame_drops: camera frames stamped by a local counter of *delivered* frames are re-stamped
  from the sensor's own frame counter (cam0/sequence.csv).
They change stamps only, report what they did, and never drop data silently.
Checks every run does: monotonic IMU stamps, saturated IMU samples (removed and counted:
the gap they leave is bridged, see vio.factors.imu), and the coverage of the inputs."""
from __future__ import annotations

import numpy as np

from vio.errors import VioError
from vio.datasets.types import Sequence


def find_bursts(t_ns: np.ndarray, period_ns: float, gap_ratio: float):
    """Runs of samples whose stamp differences are below gap_ratio x nominal period
    (models.imu_batch_gap_ratio of configs/default.yaml).
    Returns (start, length) arrays of the runs with length >= 2."""
    d = np.diff(t_ns.astype(np.int64))
    same = d < gap_ratio * period_ns
    starts, lengths = [], []
    i = 0
    n = same.shape[0]
    while i < n:
        if same[i]:
            j = i
            while j < n and same[j]:
                j += 1
            starts.append(i)
            lengths.append(j - i + 1)
            i = j
        else:
            i += 1
    return np.array(starts, np.int64), np.array(lengths, np.int64)


def backdate_imu_bursts(seq: Sequence, gap_ratio: float) -> dict:
    """imu_batch: back-date each burst (find_bursts with gap_ratio, the config's
    models.imu_batch_gap_ratio) at the nominal rate; returns what it did."""
    rate = float(seq.imu_calib.rate_hz or 0)
    if rate <= 0:
        raise VioError("imu_batch needs imu0/sensor.yaml rate_hz (the nominal IMU rate)")
    period_ns = 1e9 / rate
    t = seq.imu.t_ns.astype(np.int64).copy()
    starts, lengths = find_bursts(t, period_ns, gap_ratio)
    for s, n in zip(starts.tolist(), lengths.tolist()):
        arrival = t[s + n - 1]
        t[s:s + n] = arrival - np.round((n - 1 - np.arange(n)) * period_ns).astype(np.int64)
    order_ok = np.all(np.diff(t) > 0)
    if not order_ok:
        bad = int(np.sum(np.diff(t) <= 0))
        seq.count("imu_batch:overlapping_bursts_after_backdating", bad)
        o = np.argsort(t, kind="stable")
        seq.imu.gyro = seq.imu.gyro[o]
        seq.imu.accel = seq.imu.accel[o]
        t = t[o]
    seq.imu.t_ns = t
    seq.count("imu_batch:samples_backdated", int(lengths.sum()))
    return {"bursts": int(starts.shape[0]),
            "median_burst_size": float(np.median(lengths)) if lengths.size else 0.0,
            "samples_backdated": int(lengths.sum())}


def restamp_frames(seq: Sequence, gap_ratio: float) -> dict:
    """frame_drops: re-stamp the frames from the sensor's frame counter; without one, count
    the stamp gaps above gap_ratio x the period (the config's models.frame_drops_gap_ratio)."""
    fr = seq.frames
    t = fr.t_ns.astype(np.int64)
    if t.shape[0] < RESTAMP_MIN_FRAMES:
        return {"restamped": 0}
    if fr.counter is None:
        period = float(np.median(np.diff(t)))
        gaps = int(np.sum(np.diff(t) > gap_ratio * period))
        seq.count("frame_drops:no_counter_gaps_seen", gaps)
        return {"restamped": 0, "counter": False, "gaps": gaps}
    c = fr.counter.astype(np.int64)
    if np.any(np.diff(c) <= 0):
        raise VioError("cam0/sequence.csv: the frame counter is not strictly increasing")
    dc = np.diff(c)
    dt = np.diff(t)
    # the true period: stamp differences of consecutive counter steps of 1
    period = float(np.median(dt[dc == 1])) if np.any(dc == 1) else float(np.median(dt / dc))
    new = t[0] + np.round((c - c[0]) * period).astype(np.int64)
    changed = int(np.sum(new != t))
    drops = int(np.sum(dc - 1))
    if seq.tracks is not None:
        m = dict(zip(t.tolist(), new.tolist()))
        seq.tracks.t_ns = np.array([m.get(int(x), int(x)) for x in seq.tracks.t_ns], np.int64)
    fr.t_ns = new
    seq.count("frame_drops:frames_restamped", changed)
    return {"restamped": changed, "counter": True, "dropped_frames": drops, "period_ns": period}


# a median frame period needs a few stamp differences: below this many frames nothing is re-stamped
RESTAMP_MIN_FRAMES = 3


# A clipped MEMS axis reads its full scale, the same value sample after sample. Runs of at
# least SAT_RUN identical samples at the axis' extreme over the sequence are saturation, if
# that extreme is at least a plausible full scale (a noise-free simulated axis sitting at 0 or
# at gravity is not): 2 g and 2 rad/s are below every MEMS range in use (+-2..16 g,
# +-125..2000 deg/s).
SAT_RUN = 3                    # [samples]
SAT_MIN_ACCEL = 2.0 * 9.81     # m/s^2 (2 g: standard gravity, not the config's imu.gravity)
SAT_MIN_GYRO = 2.0             # rad/s


def _saturated(x: np.ndarray, floor: float) -> np.ndarray:
    """(N,) bool: samples of any axis of x (N,3) inside a run of >= SAT_RUN identical values
    at that axis' extreme |value| (>= floor)."""
    bad = np.zeros(x.shape[0], bool)
    for k in range(x.shape[1]):
        a = x[:, k]
        ext = float(np.max(np.abs(a))) if a.size else 0.0
        if ext < floor:
            continue
        at = np.abs(a) >= ext * (1 - 1e-9)
        same = np.r_[False, a[1:] == a[:-1]]
        # runs of consecutive at-extreme samples with one repeated value
        start = at & ~(same & np.r_[False, at[:-1]])
        run_id = np.cumsum(start)
        ids, counts = np.unique(run_id[at], return_counts=True)
        bad |= at & np.isin(run_id, ids[counts >= SAT_RUN])
    return bad


# Junk samples (a corrupted stream, an electrical spike) are not clipped, so the run test
# above misses them: a sample further than the spike limit from the median of its SPIKE_WIN
# neighbours is junk, and where junk is dense (more than SPIKE_DENSITY of the samples within
# +-SPIKE_SPREAD) the whole neighbourhood is (between the junk, the values that happen to be
# near the median are junk too). Rotor vibration is far below the limits (EuRoC V1_01 in
# flight: a few m/s^2, a few tenths of rad/s around the local median).
SPIKE_WIN = 7                  # [samples] median window (the sample and 3 on each side)
SPIKE_SPREAD = 10              # [samples] half-width of the density window
SPIKE_DENSITY = 0.2            # [-] fraction of junk within +-SPIKE_SPREAD that condemns the neighbourhood


def _spikes(x: np.ndarray, limit: float) -> np.ndarray:
    from scipy.ndimage import median_filter, uniform_filter1d
    if limit <= 0 or x.shape[0] < SPIKE_WIN:
        return np.zeros(x.shape[0], bool)
    med = median_filter(x, size=(SPIKE_WIN, 1), mode="nearest")
    bad = np.any(np.abs(x - med) > limit, axis=1)
    dense = uniform_filter1d(bad.astype(float), 2 * SPIKE_SPREAD + 1, mode="constant") > SPIKE_DENSITY
    grow = uniform_filter1d(dense.astype(float), 2 * SPIKE_SPREAD + 1, mode="constant") > 0
    return bad | grow


def remove_bad_imu(seq: Sequence, spike_accel_m_s2: float, spike_gyro_rad_s: float) -> dict:
    """Drop the IMU samples that are not measurements: clipped axes (an impact, a hard
    landing) and junk (spikes further than the limits from the local median; limit 0 = off).
    Integrated, either puts tens of m/s into the velocity within half a second. The gap they
    leave is bridged like any IMU gap. Counted as imu0:saturated_samples_removed and
    imu0:junk_samples_removed; returns both counts."""
    imu = seq.imu
    sat = _saturated(imu.accel, SAT_MIN_ACCEL) | _saturated(imu.gyro, SAT_MIN_GYRO)
    junk = (_spikes(imu.accel, spike_accel_m_s2) | _spikes(imu.gyro, spike_gyro_rad_s)) & ~sat
    bad = sat | junk
    if bad.any():
        keep = ~bad
        imu.t_ns, imu.gyro, imu.accel = imu.t_ns[keep], imu.gyro[keep], imu.accel[keep]
    if sat.any():
        seq.count("imu0:saturated_samples_removed", int(sat.sum()))
    if junk.any():
        seq.count("imu0:junk_samples_removed", int(junk.sum()))
    return {"saturated": int(sat.sum()), "junk": int(junk.sum())}


def check_imu_monotonic(seq: Sequence) -> None:
    d = np.diff(seq.imu.t_ns.astype(np.int64))
    eq = int(np.sum(d == 0))
    if eq:
        seq.count("imu0:equal_stamps_kept", eq)
    if np.any(d < 0):
        raise VioError(f"imu0/data.csv: {int(np.sum(d < 0))} non-monotonic IMU stamps remain")


def check_coverage(seq: Sequence, source, frontend: str) -> None:
    """One-line errors, naming the file, for inputs that cannot give a run: a tracks file
    with no observations (and no images to track instead), no IMU samples at all, or a
    camera span that the IMU never overlaps."""
    src = str(source)
    if seq.imu is None or len(seq.imu.t_ns) < 2:
        raise VioError(f"{src}: imu0/data.csv has no IMU samples (need at least 2)")
    if len(seq.frames.t_ns) == 0:
        raise VioError(f"{src}: cam0/data.csv has no camera frames")
    has_images = any(p is not None for p in seq.frames.paths)
    if frontend != "klt" and seq.tracks is not None and len(seq.tracks.t_ns) == 0:
        hint = ("use --frontend klt to track the images instead" if has_images
                else "there are no images in cam0/data/ to track instead")
        raise VioError(f"{src}: cam0/tracks.csv has no observations (a header and no rows); "
                       f"{hint}")
    t_imu0, t_imu1 = int(seq.imu.t_ns[0]), int(seq.imu.t_ns[-1])
    t_cam0, t_cam1 = int(seq.frames.t_ns[0]), int(seq.frames.t_ns[-1])
    inside = (seq.frames.t_ns > t_imu0) & (seq.frames.t_ns < t_imu1)
    if not inside.any():
        raise VioError(
            f"{src}: the camera (cam0/data.csv, {t_cam0 * 1e-9:.3f} .. {t_cam1 * 1e-9:.3f} s) never "
            f"overlaps the IMU (imu0/data.csv, {t_imu0 * 1e-9:.3f} .. {t_imu1 * 1e-9:.3f} s): "
            f"different clocks? (a constant offset that large is not a td to estimate)")
    n_in = int(np.sum((seq.imu.t_ns >= t_cam0) & (seq.imu.t_ns <= t_cam1)))
    if n_in < 2:
        raise VioError(f"{src}: imu0/data.csv has {n_in} sample(s) within the camera span "
                       f"({t_cam0 * 1e-9:.3f} .. {t_cam1 * 1e-9:.3f} s)")
