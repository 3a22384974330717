"""Faults real recordings have, injected into a written sequence folder (in place), for the
tests and bench/faults_bench.py. Each returns what it did. Times are seconds after the
first IMU sample (the IMU clock = true time in the simulator).

  drop_imu(d, t0, t1)           IMU rows in [t0, t1) removed (a USB hiccup)
  camera_blackout(d, t0, t1)    tracks of the frames in [t0, t1) removed (lens covered, a wall)
  camera_delay(d, ms)           every camera stamp (data, tracks, exposure, sequence) later by ms
  camera_step(d, t, ms)         camera stamps from t on later by ms (a PTP/NTP correction)
  imu_saturate(d, t0, t1, a)    accelerometer x reads a m/s^2 in [t0, t1) (an impact that
                                saturates the sensor), or junk with a=None (a corrupted stream)
"""
from __future__ import annotations

from pathlib import Path

CAM_FILES = ("data.csv", "tracks.csv", "exposure.csv", "sequence.csv")


def _rows(p: Path):
    lines = p.read_text().splitlines()
    return lines, [ln for ln in lines if ln and not ln.startswith("#")]


def _t_first_imu(d: Path) -> int:
    _, rows = _rows(Path(d) / "mav0" / "imu0" / "data.csv")
    return int(rows[0].split(",", 1)[0])


def _drop_rows(p: Path, d, t0_s: float, t1_s: float) -> int:
    """Remove the rows of the CSV p stamped in [t0, t1) (seconds after the first IMU sample)."""
    lines, _ = _rows(p)
    t_first = _t_first_imu(d)
    keep = [ln for ln in lines if not ln or ln.startswith("#")
            or not (t0_s <= (int(ln.split(",", 1)[0]) - t_first) * 1e-9 < t1_s)]
    p.write_text("\n".join(keep) + "\n")
    return len(lines) - len(keep)


def drop_imu(d, t0_s: float, t1_s: float) -> int:
    return _drop_rows(Path(d) / "mav0" / "imu0" / "data.csv", d, t0_s, t1_s)


def camera_blackout(d, t0_s: float, t1_s: float) -> int:
    return _drop_rows(Path(d) / "mav0" / "cam0" / "tracks.csv", d, t0_s, t1_s)


def _shift_camera(d, ms: float, from_s: float | None) -> int:
    t_first = _t_first_imu(d)
    sh = int(round(ms * 1e6))
    n = 0
    for name in CAM_FILES:
        p = Path(d) / "mav0" / "cam0" / name
        if not p.exists():
            continue
        lines, _ = _rows(p)
        out = []
        for ln in lines:
            if not ln or ln.startswith("#"):
                out.append(ln)
                continue
            t, rest = ln.split(",", 1)
            t = int(t)
            if from_s is None or (t - t_first) * 1e-9 >= from_s:
                t += sh
                n += name == "data.csv"
            out.append(f"{t},{rest}")
        p.write_text("\n".join(out) + "\n")
    return n


def camera_delay(d, ms: float) -> int:
    """Stamps ms later: the true td becomes td - ms (t_imu = t_cam + td)."""
    return _shift_camera(d, ms, None)


def camera_step(d, t_s: float, ms: float) -> int:
    return _shift_camera(d, ms, t_s)


def imu_saturate(d, t0_s: float, t1_s: float, accel_m_s2: float | None = 156.9, seed: int = 0) -> int:
    """The accelerometer's x axis pinned at accel_m_s2 (default 16 g, a common full scale)
    for the IMU rows in [t0, t1): what an impact or a hard landing does to a MEMS IMU. With
    accel_m_s2=None the axis reads junk instead (uniform in +-16 g, a corrupted stream):
    not recognisable as clipping, so only the estimator's failure checks can catch it."""
    import numpy as np
    rng = np.random.default_rng(seed)
    p = Path(d) / "mav0" / "imu0" / "data.csv"
    lines, _ = _rows(p)
    t_first = _t_first_imu(d)
    out, n = [], 0
    for ln in lines:
        if ln and not ln.startswith("#"):
            f = ln.split(",")
            if t0_s <= (int(f[0]) - t_first) * 1e-9 < t1_s:
                v = accel_m_s2 if accel_m_s2 is not None else rng.uniform(-156.9, 156.9)
                f[4] = repr(float(v))          # columns: t, wx, wy, wz, ax, ay, az
                ln = ",".join(f)
                n += 1
        out.append(ln)
    p.write_text("\n".join(out) + "\n")
    return n
