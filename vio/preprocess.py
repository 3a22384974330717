"""Input-side effect models, applied to a loaded Sequence before estimation:
- imu_batch: IMU samples delivered in bursts and all stamped at arrival are back-dated, each
  by its index in the burst at the nominal rate (the last sample keeps the arrival stamp);
- frame_drops: camera frames stamped by a local counter of *delivered* frames are re-stamped
  from the sensor's own frame counter (cam0/sequence.csv).
They change stamps only, report what they did, and never drop data silently."""
from __future__ import annotations

import numpy as np

from vio_datasets.errors import VioError
from vio_datasets.types import Sequence


def find_bursts(t_ns: np.ndarray, period_ns: float, gap_ratio: float = 0.2):
    """Runs of samples whose stamp differences are below gap_ratio x nominal period.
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


def backdate_imu_bursts(seq: Sequence, gap_ratio: float = 0.2) -> dict:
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


def restamp_frames(seq: Sequence, gap_ratio: float = 1.5) -> dict:
    fr = seq.frames
    t = fr.t_ns.astype(np.int64)
    if t.shape[0] < 3:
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
