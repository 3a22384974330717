"""Timing (and one geometric) effects injected by the simulator. Each changes only what is
WRITTEN (stamps, counters, the written T_BS, the observed pixel rows); the simulator keeps
the truth. Names are those of shared/FORMATS.md. Sign convention: t_imu = t_cam + td.

Effect strings: "NAME" or "NAME:param=value,param=value" (see ``parse_effect``).

  time_offset:td_ms=X         written cam stamp = t_i - td (td = -12 ms => stamps 12 ms late)
  exposure:latency_ms=L       stamp taken at exposure start plus L: written = t_i - e_i/2 + L,
                              so td_i = e_i/2 - L (model td = td0 + k e: k = +0.5, td0 = -L)
  clock_drift:ppm=P[,td_ms=X] camera clock fast by P ppm: written = t_i - td + P 1e-6 (t_i - t_first),
                              so td(t) = td - P 1e-6 (t - t_first)
  imu_batch:size=32[,latency_ms=0]   IMU samples in bursts of ``size`` all stamped with the
                              true time of the burst's LAST sample + latency (equal stamps)
  rolling_shutter:line_us=X   row r captured at t_i + (r - H/2) line_time (t_i = mid-frame);
                              stamps unchanged, the observed pixels move
  frame_drops:rate=R[,seed=S] frames dropped at random (never the first); the driver stamps by
                              its local count of delivered frames, so after each drop later
                              stamps are one period too early; sequence.csv keeps the sensor's
                              own counter (the true frame index)
  clock_step:t_s=T,ms=M      camera stamps of the frames captured T s or more after the first
                              frame are M ms later (a PTP/NTP correction): td drops by M there
  extrinsics:rot_deg=R,trans_cm=T   the WRITTEN cam0 T_BS is rotated by R deg about a fixed
                              random axis and its lever arm moved T cm in a fixed random direction

Fixed order of application (``ORDER``): rolling_shutter (what the sensor sees), frame_drops
(what is delivered), the camera clock effects time_offset + exposure + clock_drift (their
stamp changes add up; the td of time_offset and of clock_drift add), the frame-drop
restamping (written -= (counter - n_local) * period, which equals t_first + n_local * period
when no other effect is present), imu_batch, extrinsics.
This module does not simulate motion or images.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from vio.errors import VioError

# name -> {param: default}; None = required
EFFECT_PARAMS: dict[str, dict] = {
    "time_offset": {"td_ms": None},
    "exposure": {"latency_ms": 0.0},
    "clock_drift": {"ppm": None, "td_ms": 0.0},
    "imu_batch": {"size": 32, "latency_ms": 0.0},
    "rolling_shutter": {"line_us": 30.0},
    "frame_drops": {"rate": 0.05, "seed": None},
    "extrinsics": {"rot_deg": 1.0, "trans_cm": 2.0},
    "clock_step": {"t_s": None, "ms": None},
}
ORDER = ("rolling_shutter", "frame_drops", "time_offset", "exposure", "clock_drift",
         "clock_step", "imu_batch", "extrinsics")
_INT_PARAMS = {"size", "seed"}


def parse_effect(spec) -> tuple[str, dict]:
    """'time_offset:td_ms=-12' -> ('time_offset', {'td_ms': -12.0}); defaults filled in.
    Also accepts (name, params) tuples and {'name': ..., **params} dicts."""
    if isinstance(spec, dict):
        d = dict(spec)
        name = str(d.pop("name", ""))
        raw = {k: v for k, v in d.items()}
    elif isinstance(spec, (tuple, list)) and len(spec) == 2:
        name, raw = str(spec[0]), dict(spec[1] or {})
    else:
        text = str(spec).strip()
        name, _, rest = text.partition(":")
        name = name.strip()
        raw = {}
        for part in filter(None, (p.strip() for p in rest.split(","))):
            key, eq, value = part.partition("=")
            if not eq or not key.strip() or not value.strip():
                raise VioError(f"effect {text!r}: expected param=value, got {part!r}")
            raw[key.strip()] = value.strip()
    if name not in EFFECT_PARAMS:
        raise VioError(f"unknown effect {name!r}; choose from {', '.join(EFFECT_PARAMS)}")
    allowed = EFFECT_PARAMS[name]
    params = {}
    for key, value in raw.items():
        if key not in allowed:
            raise VioError(f"effect {name}: unknown parameter {key!r} "
                           f"(parameters: {', '.join(allowed)})")
        try:
            num = float(value)
        except (TypeError, ValueError):
            raise VioError(f"effect {name}: {key}={value!r} is not a number") from None
        if not np.isfinite(num):
            raise VioError(f"effect {name}: {key} must be finite")
        if key in _INT_PARAMS:
            if num != int(num):
                raise VioError(f"effect {name}: {key} must be an integer, got {value}")
            num = int(num)
        params[key] = num
    for key, default in allowed.items():
        if key not in params:
            if default is None and key != "seed":
                raise VioError(f"effect {name}: parameter {key} is required "
                               f"(e.g. {name}:{key}=...)")
            params[key] = default
    _check(name, params)
    return name, params


def _check(name, p):
    if name == "imu_batch" and p["size"] < 1:
        raise VioError("effect imu_batch: size must be >= 1")
    if name == "rolling_shutter" and p["line_us"] < 0:
        raise VioError("effect rolling_shutter: line_us must be >= 0")
    if name == "frame_drops" and not (0.0 <= p["rate"] < 1.0):
        raise VioError("effect frame_drops: rate must be in [0, 1)")
    if name == "exposure" and abs(p["latency_ms"]) > 1000:
        raise VioError("effect exposure: latency_ms must be within +-1000")


def parse_effects(specs) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for spec in specs or ():
        name, params = parse_effect(spec)
        if name in out:
            raise VioError(f"effect {name} given twice")
        out[name] = params
    return out


def ms_to_ns(ms: float) -> int:
    return int(round(ms * 1e6))


# ---------------------------------------------------------------- camera stamps
def camera_stamps(t_true_ns: np.ndarray, exposure_ns: np.ndarray, t_first_ns: int,
                  effects: dict) -> np.ndarray:
    """Stamps the camera clock writes for frames captured (mid-exposure) at t_true_ns, before
    frame-drop restamping. All arithmetic in integer ns (drift rounded to the nearest ns)."""
    t = np.asarray(t_true_ns, np.int64)
    out = t.copy()
    td_ns = 0
    if "time_offset" in effects:
        td_ns += ms_to_ns(effects["time_offset"]["td_ms"])
    if "clock_drift" in effects:
        td_ns += ms_to_ns(effects["clock_drift"]["td_ms"])
    out -= td_ns
    if "exposure" in effects:
        e = np.asarray(exposure_ns, np.int64)
        out += -(e // 2) + ms_to_ns(effects["exposure"]["latency_ms"])
    if "clock_drift" in effects:
        ppm = effects["clock_drift"]["ppm"]
        out += np.rint(ppm * 1e-6 * (t - t_first_ns).astype(np.float64)).astype(np.int64)
    if "clock_step" in effects:
        cs = effects["clock_step"]
        out[t - t_first_ns >= ms_to_ns(cs["t_s"] * 1e3)] += ms_to_ns(cs["ms"])
    return out


def choose_drops(n_frames: int, rate: float, rng: np.random.Generator) -> np.ndarray:
    """Delivered-mask: each frame but the first is dropped with probability ``rate``."""
    keep = rng.random(n_frames) >= rate
    keep[0] = True
    return keep


def restamp_drops(stamps_ns: np.ndarray, counter: np.ndarray, period_ns: int) -> np.ndarray:
    """The driver counts delivered frames locally: each earlier drop makes a stamp one period
    early. counter = true frame index of each delivered frame (first frame = 0)."""
    counter = np.asarray(counter, np.int64)
    n_local = np.arange(counter.shape[0], dtype=np.int64)
    return np.asarray(stamps_ns, np.int64) - (counter - counter[0] - n_local) * int(period_ns)


def imu_batch_stamps(t_ns: np.ndarray, size: int, latency_ns: int = 0) -> np.ndarray:
    """Every sample of a burst of ``size`` gets the true stamp of the burst's last sample plus
    the latency (a trailing partial burst arrives with its own last sample)."""
    t = np.asarray(t_ns, np.int64)
    n = t.shape[0]
    last = np.minimum((np.arange(n) // size + 1) * size - 1, n - 1)
    return t[last] + int(latency_ns)


def perturb_extrinsics(T_BS: np.ndarray, rot_deg: float, trans_cm: float,
                       rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """The written (wrong) T_BS: R' = R_err R (R_err rotates by rot_deg about a random unit
    axis, in the body frame), t' = t + trans_cm/100 * (random unit direction)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    R_err = Rotation.from_rotvec(np.deg2rad(rot_deg) * axis).as_matrix()
    T = np.array(T_BS, float, copy=True)
    T[:3, :3] = R_err @ T[:3, :3]
    T[:3, 3] = T[:3, 3] + 0.01 * trans_cm * direction
    return T, {"axis": axis.tolist(), "direction": direction.tolist()}
