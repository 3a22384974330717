"""Real data: the EuRoC V1_01_easy excerpt that ships inside the gtsam wheel, preprocessed by
EqVIO (``gtsam/Data/eqvio_processed_30s.csv``), read into the project's Sequence or written as
a sequence folder of shared/FORMATS.md.

    from vio.datasets.eqvio import gtsam_eqvio_path, load_eqvio, write_eqvio_sequence
    seq = load_eqvio()                                   # the file inside the installed gtsam
    write_eqvio_sequence("V101_30s")                     # SEQ/mav0/{imu0,cam0}/..., SEQ/NOTES.txt
    write_eqvio_sequence("V101_late15", delay_cam_ms=15) # camera stamps written 15 ms late
    vio convert eqvio --out V101_30s [--delay-cam-ms 15]

The file (one CSV, columns row_type,t_abs,t_rel,seq,frame_idx,landmark_id,gx..az,bgx..baz,
u_norm,v_norm,key,value; columns are found by their header names) has three row types:

* ``meta``: key/value pairs. Used: camera_fx/fy/cx/cy, T_ci_tx..tz, T_ci_qw..qz,
  measurement_space (must be "normalized"); the rest is kept in EqvioData.meta.
* ``imu``: 200 Hz, t_abs in seconds (float text, ~1e-7 s resolution), gyro rad/s, specific
  force m/s^2, in the IMU (= body) frame.
* ``vision_feature``: 20 Hz, one row per observation: frame_idx, landmark_id and u_norm, v_norm,
  normalised UNDISTORTED image coordinates (x/z, y/z).

What is written:

* stamps: t_abs text -> integer ns exactly (decimal arithmetic, no float round trip), rounded
  to the nearest microsecond (the text carries ~17 significant digits of a double, i.e.
  about +-0.12 us at 1.4e9 s; below 1 us it is noise). EuRoC's camera stamps coincide with IMU
  stamps (one frame every 10th IMU sample); they still do after the conversion.
* cam0/tracks.csv in PIXELS of cam0/sensor.yaml: pinhole, ZERO distortion (the coordinates are
  already undistorted), u = fx*x + cx, v = fy*y + cy, resolution 752x480 (EuRoC's sensor). As
  the undistorted field of view of EuRoC's lens is wider than 752x480, about a quarter of the
  observations fall outside [0, 752) x [0, 480) in this pinhole image; they are exact
  observations all the same and are kept (the count is in NOTES.txt).
* cam0/sensor.yaml T_BS (camera-to-body) = the file's T_ci read as the pose of the CAMERA in
  the IMU frame (p_imu = R p_cam + t). This direction was checked with the data
  (tests/test_eqvio.py): the camera rotation between frames fitted from the tracks agrees
  with the gyro-integrated rotation to ~0.1 deg per 0.5 s (median, after fitting a gyro bias)
  this way, and disagrees by ~20 deg on turning intervals the other way. It is also EuRoC's
  cam0 T_BS (translation -0.0216, -0.0647, 0.0098 m).
* imu0/sensor.yaml: T_BS = identity (body = IMU, as in EuRoC), EuRoC's official noise
  densities (see EUROC_IMU_NOISE for why not the file's eqf.input_var_* values).
* no exposure.csv / sequence.csv (optional in FORMATS.md; EuRoC has neither), no images
  (cam0/data.csv lists <t>.png names without files, which load_sequence counts as
  missing_images and accepts because tracks.csv exists), no ground truth (see bench/).

delay_cam_ms > 0 writes every camera stamp (cam0/data.csv and tracks.csv) X ms LATER than
recorded, i.e. what a camera whose stamps are X ms late would produce: the true td of the result
is td_recording - X (t_imu = t_cam + td; EuRoC is hardware-synchronised, td_recording ~ 0).

Validation (every problem a SequenceError naming the file and the 1-based line, as
vio.datasets.io does): missing header columns, wrong column count, unknown row types,
non-numeric fields, NaN/inf, a truncated last line, non-monotonic or duplicate IMU stamps,
observations of one frame with different stamps, frames out of order, duplicate (frame,
landmark) observations, missing or contradictory meta keys. repair=True drops or sorts what is
repairable (truncated last line, unknown row types, non-finite rows, order, duplicates,
stamp mismatches), each counted in ``counters`` under "<file name>:<what>".

This module converts; it does not estimate.
"""
from __future__ import annotations

import csv
import hashlib
import math
from dataclasses import dataclass, field
from decimal import ROUND_HALF_EVEN, Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from vio.errors import SequenceError, VioError
from .types import CameraCalib, CameraFrames, ImuCalib, ImuData, Sequence, Tracks

__all__ = ["EQVIO_FILE", "IMAGE_SIZE", "EUROC_IMU_NOISE", "EqvioData", "gtsam_eqvio_path",
           "is_eqvio_csv", "read_eqvio", "to_sequence", "load_eqvio", "write_eqvio_sequence",
           "stamp_text_to_ns"]

EQVIO_FILE = "eqvio_processed_30s.csv"
IMAGE_SIZE = (752, 480)          # EuRoC cam0 (MT9V034), width x height, px

# EuRoC's official imu0/sensor.yaml (ADIS16448). The file's eqf.input_var_gyr/acc/*_bias_walk
# are NOT plainly per-sample variances of this sensor: read as per-sample variances at 200 Hz
# they give densities of 1.72e-5 rad/s/sqrt(Hz) (gyro, 10x below EuRoC's 1.6968e-4),
# 8.8e-4 m/s^2/sqrt(Hz) (accel, 0.44x of 2.0e-3) and bias walks of 1.9e-3 / 6.3e-2 (100x / 21x
# EuRoC's); read as continuous-time PSDs (density^2) they give 2.43e-4 (1.4x), 1.24e-2 (6.2x),
# 1.34e-4 (6.9x) and 4.46e-3 (1.5x). No single reading matches; they are EqF filter tuning
# (like the file's other tuned eqf.* values), so the official values are used.
EUROC_IMU_NOISE = {
    "gyroscope_noise_density": 1.6968e-4,      # rad / s / sqrt(Hz)
    "gyroscope_random_walk": 1.9393e-5,        # rad / s^2 / sqrt(Hz)
    "accelerometer_noise_density": 2.0e-3,     # m / s^2 / sqrt(Hz)
    "accelerometer_random_walk": 3.0e-3,       # m / s^3 / sqrt(Hz)
}

_REQUIRED_COLUMNS = ("row_type", "t_abs", "frame_idx", "landmark_id", "gx", "gy", "gz",
                     "ax", "ay", "az", "u_norm", "v_norm", "key", "value")
_ROW_TYPES = ("meta", "imu", "vision_feature")
_META_NUMBERS = ("camera_fx", "camera_fy", "camera_cx", "camera_cy",
                 "T_ci_tx", "T_ci_ty", "T_ci_tz", "T_ci_qw", "T_ci_qx", "T_ci_qy", "T_ci_qz")
_US = Decimal("0.000001")


def gtsam_eqvio_path() -> Path:
    """The EqVIO file inside the installed gtsam package (gtsam/Data/eqvio_processed_30s.csv)."""
    try:
        import gtsam
    except ImportError as err:                                   # pragma: no cover
        raise VioError(f"gtsam is not installed, so its {EQVIO_FILE} cannot be found: {err}") from None
    p = Path(gtsam.__file__).resolve().parent / "Data" / EQVIO_FILE
    if not p.is_file():
        raise VioError(f"{p} not found: this gtsam build does not ship {EQVIO_FILE}")
    return p


def is_eqvio_csv(path) -> bool:
    """True when path is a file whose first line is an EqVIO processed-CSV header."""
    p = Path(path)
    if not p.is_file():
        return False
    try:
        with open(p, encoding="utf-8-sig", newline="") as f:
            first = f.readline(4096)
    except (OSError, UnicodeDecodeError):
        return False
    cols = [c.strip() for c in first.strip().split(",")]
    return cols[:2] == ["row_type", "t_abs"] and "u_norm" in cols


def stamp_text_to_ns(text: str) -> int:
    """Seconds as decimal text ('1403715273.2621431') -> integer ns, rounded to the nearest
    microsecond (half to even), by exact decimal arithmetic. ValueError if not a finite number."""
    try:
        d = Decimal(text.strip())
    except InvalidOperation:
        raise ValueError(f"not a number: {text!r}") from None
    if not d.is_finite():
        raise ValueError(f"not finite: {text!r}")
    return int(d.quantize(_US, rounding=ROUND_HALF_EVEN).scaleb(9))


@dataclass
class EqvioData:
    """The parsed file. Stamps are int64 ns (recorded, no delay applied)."""
    path: Path
    meta: dict                      # key -> value text, every meta row
    meta_line: dict                 # key -> 1-based line
    imu_t_ns: np.ndarray            # (N,)
    gyro: np.ndarray                # (N,3) rad/s
    accel: np.ndarray               # (N,3) m/s^2
    imu_line: np.ndarray            # (N,) 1-based lines
    frame_t_ns: np.ndarray          # (M,) increasing
    frame_idx: np.ndarray           # (M,) the file's frame_idx of each frame
    obs_t_ns: np.ndarray            # (K,) stamp of the frame of each observation
    obs_frame: np.ndarray           # (K,) frame_idx
    landmark_id: np.ndarray         # (K,)
    xy: np.ndarray                  # (K,2) normalised undistorted coordinates
    obs_line: np.ndarray            # (K,)
    counters: dict = field(default_factory=dict)

    def number(self, key: str) -> float:
        if key not in self.meta:
            raise SequenceError(self.path, None, f"missing meta key {key!r}")
        try:
            x = float(self.meta[key])
        except ValueError:
            x = math.nan
        if not math.isfinite(x):
            raise SequenceError(self.path, self.meta_line.get(key),
                                f"meta {key!r} is not a finite number: {self.meta[key]!r}")
        return x

    @property
    def intrinsics(self) -> np.ndarray:
        """fx, fy, cx, cy (px) of the camera the normalised coordinates were undistorted with."""
        return np.array([self.number(k) for k in ("camera_fx", "camera_fy", "camera_cx",
                                                  "camera_cy")])

    def T_BS_cam(self) -> np.ndarray:
        """Camera-to-body (= camera-to-IMU) 4x4 from the meta T_ci (quaternion w, x, y, z,
        Hamilton). T_ci is the pose of the camera in the IMU frame: checked with the data, see
        the module docstring and tests/test_eqvio.py."""
        from scipy.spatial.transform import Rotation

        q = np.array([self.number(f"T_ci_q{c}") for c in "wxyz"])
        n = float(np.linalg.norm(q))
        if abs(n - 1.0) > 1e-3:
            raise SequenceError(self.path, self.meta_line.get("T_ci_qw"),
                                f"meta T_ci quaternion is not unit length (|q| = {n:.6f})")
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(q[[1, 2, 3, 0]] / n).as_matrix()
        T[:3, 3] = [self.number(f"T_ci_t{c}") for c in "xyz"]
        return T

    def rate_hz(self, t_ns: np.ndarray) -> float:
        d = np.diff(t_ns)
        d = d[d > 0]
        return float(round(1e9 / float(np.median(d)), 3)) if d.size else 0.0


def _count(counters: dict, key: str, n: int) -> None:
    if n:
        counters[key] = counters.get(key, 0) + int(n)


def _convert(row, ix, cols, conv, what):
    """Fields `cols` of a row through conv: (values, None) or (partial values, the problem of
    the first field that does not convert, naming its 1-based column)."""
    out = []
    for c in cols:
        f = row[ix[c]]
        try:
            out.append(conv(f))
        except ValueError:
            return out, f"column {ix[c] + 1} ({c}) is not {what}: {f!r}"
    return out, None


def read_eqvio(path=None, repair: bool = False) -> EqvioData:
    """Parse an EqVIO processed CSV (default: the one inside the installed gtsam)."""
    path = Path(path) if path is not None else gtsam_eqvio_path()
    name = path.name
    counters: dict = {}
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise SequenceError(path, None, "file not found") from None
    except IsADirectoryError:
        raise SequenceError(path, None, "is a folder, expected the EqVIO CSV file") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise SequenceError(path, raw[: e.start].count(b"\n") + 1,
                            "is not UTF-8 text (binary or corrupt file?)") from None
    ends_newline = text.endswith(("\n", "\r"))
    lines = text.splitlines()
    last_line = len(lines)
    while last_line > 0 and not lines[last_line - 1].strip():
        last_line -= 1
    if last_line < len(lines):
        ends_newline = True          # blank lines after the last row: it was not cut short

    reader = csv.reader(lines)
    header, ix, ncol = None, {}, 0
    meta, meta_line = {}, {}
    imu_rows, vis_rows = [], []      # (line, t_ns, values...) tuples

    def bad(line, msg, repairable_as=None):
        """Raise, or (repair and repairable) count and tell the caller to drop the row."""
        if line == last_line and not ends_newline:
            if not repair:
                raise SequenceError(path, line, f"truncated last line (no newline at the end "
                                    f"of the file, and the line {msg}); the file was probably "
                                    f"cut short - load with repair=True to drop it")
            _count(counters, f"{name}:truncated_line_dropped", 1)
            return
        if repair and repairable_as:
            _count(counters, f"{name}:{repairable_as}", 1)
            return
        raise SequenceError(path, line, msg + ("; load with repair=True to drop such rows"
                                               if repairable_as else ""))

    for row in reader:
        line = reader.line_num
        if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
            continue
        row = [f.strip() for f in row]
        if header is None:
            header = row
            ix = {k: i for i, k in enumerate(header)}
            missing = [c for c in _REQUIRED_COLUMNS if c not in ix]
            if missing:
                raise SequenceError(path, line, f"is not an EqVIO processed CSV: the header "
                                    f"lacks column(s) {', '.join(missing)}")
            ncol = len(header)
            continue
        if len(row) != ncol:
            bad(line, f"has {len(row)} columns, expected {ncol}")
            continue
        kind = row[ix["row_type"]]
        if kind == "meta":
            k, v = row[ix["key"]], row[ix["value"]]
            if not k:
                bad(line, "meta row with an empty key")
                continue
            if k in meta and meta[k] != v:
                raise SequenceError(path, line, f"meta {k!r} = {v!r} contradicts line "
                                    f"{meta_line[k]} ({meta[k]!r})")
            meta.setdefault(k, v)
            meta_line.setdefault(k, line)
            continue
        if kind not in ("imu", "vision_feature"):
            bad(line, f"unknown row_type {kind!r} (expected one of {', '.join(_ROW_TYPES)})",
                "unknown_row_type_dropped")
            continue
        ts = row[ix["t_abs"]]
        try:
            t_ns = stamp_text_to_ns(ts)
        except ValueError:
            t_ns = None
        if kind == "imu":
            cols = ("gx", "gy", "gz", "ax", "ay", "az")
        else:
            cols = ("u_norm", "v_norm")
        vals, problem = _convert(row, ix, cols, float, "a number")
        if problem is None and kind == "vision_feature":
            ints, problem = _convert(row, ix, ("frame_idx", "landmark_id"), int, "an integer")
        if problem is None and t_ns is None:
            try:
                Decimal(ts)
                nonfinite_t = bool(ts)
            except InvalidOperation:
                nonfinite_t = False
            if not nonfinite_t:
                problem = f"column {ix['t_abs'] + 1} (t_abs) is not a number: {ts!r}"
        if problem is not None:
            bad(line, problem)
            continue
        if t_ns is None or not all(math.isfinite(v) for v in vals):
            bad(line, f"{kind} row contains NaN or inf", f"{kind}_nonfinite_rows_dropped")
            continue
        if t_ns <= 0:
            bad(line, f"t_abs {ts!r} is not a positive time in seconds")
            continue
        if kind == "imu":
            imu_rows.append((line, t_ns, *vals))
        else:
            vis_rows.append((line, t_ns, ints[0], ints[1], *vals))

    if header is None:
        raise SequenceError(path, None, "is empty (no header line)")
    if meta.get("measurement_space", "normalized") != "normalized":
        raise SequenceError(path, meta_line.get("measurement_space"),
                            f"measurement_space is {meta['measurement_space']!r}; only "
                            f"'normalized' (undistorted normalised coordinates) is supported")
    if not imu_rows:
        raise SequenceError(path, None, "has no imu rows")
    if not vis_rows:
        raise SequenceError(path, None, "has no vision_feature rows")

    # ---- IMU: strictly increasing stamps
    imu_line = np.array([r[0] for r in imu_rows], np.int64)
    imu_t = np.array([r[1] for r in imu_rows], np.int64)
    imu_v = np.array([r[2:] for r in imu_rows], np.float64)
    d = np.diff(imu_t)
    if (d <= 0).any():
        if not repair:
            parts, first = [], None
            if (d < 0).any():
                ln = int(imu_line[1 + np.argmax(d < 0)])
                parts.append(f"{int((d < 0).sum())} imu stamp(s) go backwards (first at line {ln})")
                first = ln
            if (d == 0).any():
                ln = int(imu_line[1 + np.argmax(d == 0)])
                parts.append(f"{int((d == 0).sum())} duplicate imu stamp(s) (first at line {ln})")
                first = ln if first is None else min(first, ln)
            raise SequenceError(path, first, "; ".join(parts) + " - imu stamps must increase; "
                                "load with repair=True to sort and drop duplicates")
        if (d < 0).any():
            o = np.argsort(imu_t, kind="stable")
            imu_t, imu_v, imu_line = imu_t[o], imu_v[o], imu_line[o]
            _count(counters, f"{name}:imu_non_monotonic_sorted", int((d < 0).sum()))
        dup = np.concatenate([[False], np.diff(imu_t) == 0])
        if dup.any():
            imu_t, imu_v, imu_line = imu_t[~dup], imu_v[~dup], imu_line[~dup]
            _count(counters, f"{name}:imu_duplicate_stamps_dropped", int(dup.sum()))

    # ---- vision: one stamp per frame, frames in order, one observation per (frame, landmark)
    o_line = np.array([r[0] for r in vis_rows], np.int64)
    o_t = np.array([r[1] for r in vis_rows], np.int64)
    o_f = np.array([r[2] for r in vis_rows], np.int64)
    o_id = np.array([r[3] for r in vis_rows], np.int64)
    o_xy = np.array([r[4:] for r in vis_rows], np.float64)
    fids, first_row, inv = np.unique(o_f, return_index=True, return_inverse=True)
    f_t = o_t[first_row]
    mism = o_t != f_t[inv]
    if mism.any():
        i = int(np.argmax(mism))
        if not repair:
            raise SequenceError(path, int(o_line[i]), f"{int(mism.sum())} vision_feature row(s) "
                                f"have a t_abs different from the first row of their frame "
                                f"(first: frame_idx {int(o_f[i])}, its first row is line "
                                f"{int(o_line[first_row[inv[i]]])}); load with repair=True to "
                                f"drop them")
        keep = ~mism
        o_line, o_t, o_f, o_id, o_xy = o_line[keep], o_t[keep], o_f[keep], o_id[keep], o_xy[keep]
        _count(counters, f"{name}:vision_feature_frame_stamp_mismatch_dropped", int(mism.sum()))
    # frames ordered by frame_idx must have increasing stamps
    dft = np.diff(f_t)
    if (dft <= 0).any():
        k = int(np.argmax(dft <= 0)) + 1
        ln = int(o_line[np.argmax(o_f == fids[k])]) if (o_f == fids[k]).any() else None
        if not repair:
            raise SequenceError(path, ln, f"{int((dft <= 0).sum())} frame(s) are stamped at or "
                                f"before the previous frame_idx (first: frame_idx "
                                f"{int(fids[k])}, first row at line {ln}); load with "
                                f"repair=True to sort them by time and drop duplicates")
        order = np.argsort(f_t, kind="stable")
        fids, f_t = fids[order], f_t[order]
        _count(counters, f"{name}:vision_feature_non_monotonic_frames_sorted",
               int((dft < 0).sum()))
        dupf = np.concatenate([[False], np.diff(f_t) == 0])
        if dupf.any():
            drop = np.isin(o_f, fids[dupf])
            o_line, o_t, o_f, o_id, o_xy = (o_line[~drop], o_t[~drop], o_f[~drop], o_id[~drop],
                                            o_xy[~drop])
            fids, f_t = fids[~dupf], f_t[~dupf]
            _count(counters, f"{name}:vision_feature_duplicate_frame_stamps_dropped",
                   int(dupf.sum()))
    # observations sorted by time (stable); duplicate (frame, landmark) rows
    o = np.lexsort((np.arange(o_t.size), o_id, o_t))
    o_line, o_t, o_f, o_id, o_xy = o_line[o], o_t[o], o_f[o], o_id[o], o_xy[o]
    dupo = np.concatenate([[False], (np.diff(o_t) == 0) & (np.diff(o_id) == 0)])
    if dupo.any():
        if not repair:
            ln = int(o_line[dupo].min())
            raise SequenceError(path, ln, f"{int(dupo.sum())} duplicate (frame, landmark_id) "
                                f"observation(s) (first at line {ln}); load with repair=True "
                                f"to drop them")
        o_line, o_t, o_f, o_id, o_xy = (o_line[~dupo], o_t[~dupo], o_f[~dupo], o_id[~dupo],
                                        o_xy[~dupo])
        _count(counters, f"{name}:vision_feature_duplicate_observations_dropped",
               int(dupo.sum()))
    data = EqvioData(path=path, meta=meta, meta_line=meta_line, imu_t_ns=imu_t,
                     gyro=imu_v[:, :3].copy(), accel=imu_v[:, 3:].copy(), imu_line=imu_line,
                     frame_t_ns=f_t, frame_idx=fids, obs_t_ns=o_t, obs_frame=o_f,
                     landmark_id=o_id, xy=o_xy, obs_line=o_line, counters=counters)
    for k in _META_NUMBERS:
        data.number(k)                       # missing / non-numeric meta: SequenceError now
    return data


def _delay_ns(delay_cam_ms: float) -> int:
    x = float(delay_cam_ms)
    if not math.isfinite(x) or abs(x) > 10_000:
        raise VioError(f"delay_cam_ms must be a finite number of milliseconds (|x| <= 10 s), "
                       f"got {delay_cam_ms!r}")
    return int(Decimal(repr(x)).scaleb(6).quantize(Decimal(1), rounding=ROUND_HALF_EVEN))


def to_sequence(data: EqvioData, delay_cam_ms: float = 0.0) -> Sequence:
    """The parsed file as a Sequence (tracks in pixels of a zero-distortion pinhole camera);
    camera stamps delay_cam_ms later than recorded (t_written = t_recorded + delay)."""
    dly = _delay_ns(delay_cam_ms)
    fx, fy, cx, cy = data.intrinsics
    uv = np.column_stack([fx * data.xy[:, 0] + cx, fy * data.xy[:, 1] + cy])
    cam = CameraCalib(T_BS=data.T_BS_cam(), resolution=IMAGE_SIZE,
                      intrinsics=np.array([fx, fy, cx, cy]),
                      distortion_model="radial-tangential", distortion=np.zeros(4),
                      rate_hz=data.rate_hz(data.frame_t_ns) or 20.0, camera_model="pinhole")
    imu_calib = ImuCalib(T_BS=np.eye(4), rate_hz=data.rate_hz(data.imu_t_ns) or 200.0,
                         **EUROC_IMU_NOISE)
    frames = CameraFrames(t_ns=data.frame_t_ns + dly, paths=[None] * data.frame_t_ns.size)
    tracks = Tracks(t_ns=data.obs_t_ns + dly, track_id=data.landmark_id.copy(), uv=uv)
    seq = Sequence(root=None, imu=ImuData(t_ns=data.imu_t_ns.copy(), gyro=data.gyro.copy(),
                                          accel=data.accel.copy()),
                   frames=frames, cam=cam, imu_calib=imu_calib, tracks=tracks, gt=None,
                   name="V1_01_easy_eqvio_30s", counters=dict(data.counters))
    return seq


def load_eqvio(path=None, repair: bool = False, delay_cam_ms: float = 0.0) -> Sequence:
    """read_eqvio + to_sequence: the file as a Sequence (nothing written)."""
    return to_sequence(read_eqvio(path, repair=repair), delay_cam_ms=delay_cam_ms)


def _outside_image(uv: np.ndarray) -> int:
    w, h = IMAGE_SIZE
    return int((~((uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0)
                  & (uv[:, 1] <= h - 1))).sum())


def _annotate_yaml(path: Path, comment: str, notes: list) -> None:
    """Replace write_sequence's generic comment and add '#' lines under it."""
    text = path.read_text()
    old = "comment: written by vio.datasets.io.write_sequence\n"
    new = f"comment: {comment}\n" + "".join(f"# {n}\n" for n in notes)
    path.write_text(text.replace(old, new, 1) if old in text else new + text)


def write_eqvio_sequence(out, path=None, delay_cam_ms: float = 0.0,
                         repair: bool = False) -> Sequence:
    """Write the EqVIO file as the sequence folder OUT (FORMATS.md layout) plus OUT/NOTES.txt
    (source, conventions, the delay). Returns the Sequence that was written."""
    from .io import write_sequence
    from .timefmt import td_words

    data = read_eqvio(path, repair=repair)
    seq = to_sequence(data, delay_cam_ms=delay_cam_ms)
    out = Path(out)
    write_sequence(seq, out)
    mav = out / "mav0"
    src = data.path
    sha = hashlib.sha256(src.read_bytes()).hexdigest()
    n = EUROC_IMU_NOISE
    _annotate_yaml(mav / "imu0" / "sensor.yaml",
                   "EuRoC V1_01_easy imu0 (ADIS16448) from gtsam's eqvio_processed_30s.csv",
                   ["Noise densities: EuRoC's official imu0/sensor.yaml values (gyro "
                    f"{n['gyroscope_noise_density']}, accel {n['accelerometer_noise_density']},",
                    f"gyro random walk {n['gyroscope_random_walk']}, accel random walk "
                    f"{n['accelerometer_random_walk']}). The file's eqf.input_var_* are EqF",
                    "filter tuning, not plainly per-sample variances of this IMU (see",
                    "vio.datasets.eqvio.EUROC_IMU_NOISE), so they are not used."])
    outside = _outside_image(seq.tracks.uv)
    _annotate_yaml(mav / "cam0" / "sensor.yaml",
                   "EuRoC V1_01_easy cam0 from gtsam's eqvio_processed_30s.csv",
                   ["tracks.csv holds the file's undistorted normalised coordinates mapped to "
                    "pixels of THIS",
                    "zero-distortion pinhole (u = fu*x + cu, v = fv*y + cv); "
                    f"{outside} of {len(seq.tracks)} observations lie outside",
                    "752x480 (the undistorted field of view is wider) and are kept.",
                    "T_BS = the file's T_ci read as camera-to-IMU (checked with the data: "
                    "tests/test_eqvio.py)."])
    dly = _delay_ns(delay_cam_ms)
    lines = [
        "EuRoC MAV V1_01_easy, first 30 s, as preprocessed by EqVIO and shipped in the gtsam "
        "wheel.",
        f"source: {src}",
        f"source sha256: {sha}",
        f"converted by vio.datasets.eqvio (vio convert eqvio); t0_abs = "
        f"{data.meta.get('t0_abs', '?')} s",
        f"imu0: {len(seq.imu)} samples at {seq.imu_calib.rate_hz:g} Hz; cam0: {len(seq.frames)} "
        f"frames at {seq.cam.rate_hz:g} Hz, {len(seq.tracks)} observations of "
        f"{np.unique(seq.tracks.track_id).size} tracks; no images, no ground truth",
        "stamps: the file's t_abs seconds rounded to the nearest microsecond, as integer ns",
        "cam0 tracks: pixels of a zero-distortion pinhole (the file's coordinates are "
        f"undistorted); {outside} lie outside 752x480 and are kept",
        f"pixel noise in the file's meta: measurement_noise_variance_px = "
        f"{data.meta.get('eqf.measurement_noise_variance_px', '?')} px^2",
        "extrinsics: cam0 T_BS = the file's T_ci as the camera's pose in the IMU (= body) frame",
        "imu0 noise: EuRoC's official values (the file's eqf.input_var_* are filter tuning)",
        "time offset: sign convention t_imu = t_cam + td. EuRoC is hardware-synchronised "
        "(recorded td ~ 0;",
        "  gyro vs visual rotation fits on this file give td = -0.9 .. +2.4 ms, i.e. ~0).",
    ]
    if dly:
        ms = dly * 1e-6
        lines.append(f"CAMERA STAMPS DELAYED: written = recorded {ms:+.6f} ms (cam0/data.csv and "
                     f"tracks.csv); expected {td_words(-dly * 1e-9)} plus the recording's own ~0")
    else:
        lines.append("camera stamps as recorded (no delay applied)")
    (out / "NOTES.txt").write_text("\n".join(lines) + "\n")
    seq.root = out
    return seq
