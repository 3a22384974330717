"""Calibration files as users have them: Kalibr camchain(-imucam).yaml and imu.yaml, EuRoC
sensor.yaml, and TUM-VI dataset folders (dso/ + mav0/ layout, with per-frame exposure times).

Conventions converted here, once:

* Kalibr ``T_cam_imu`` maps IMU-frame points into the camera frame (p_cam = T_cam_imu p_imu).
  Our CameraCalib.T_BS is camera-to-body with the IMU as the body, so T_BS = inv(T_cam_imu)
  (composed with the IMU's own T_BS when an imu.yaml gives a non-identity ``T_i_b``).
* Kalibr ``timeshift_cam_imu`` is defined by t_imu = t_cam + timeshift - exactly our td sign
  (FORMATS.md), so it is returned unchanged as the td prior ``td_prior_s``.
* Kalibr ``radtan`` -> ``radial-tangential``, ``equidistant`` -> ``equidistant``.
* TUM-VI ``dso/cam0/times.txt`` rows are ``<frame id = stamp [ns]> <stamp [s]> <exposure [ms]>``;
  the exposure becomes CameraFrames.exposure_ns (the semantics of cam0/exposure.csv).

This module only reads and writes calibration and TUM-VI files; it knows nothing about bags
(rosbag.py) or estimation. It never guesses a calibration: missing keys are VioErrors.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from vio.errors import SequenceError, VioError
from .types import CameraCalib, ImuCalib, Sequence

_DIST_FROM_KALIBR = {"radtan": "radial-tangential", "equidistant": "equidistant",
                     "equi": "equidistant", "none": "radial-tangential"}
_DIST_TO_KALIBR = {"radial-tangential": "radtan", "radtan": "radtan", "plumb_bob": "radtan",
                   "equidistant": "equidistant", "equi": "equidistant", "fisheye": "equidistant"}
_IMU_KEYS = ("accelerometer_noise_density", "accelerometer_random_walk",
             "gyroscope_noise_density", "gyroscope_random_walk")


@dataclass
class Calibration:
    """What one set of calibration files says about the camera, the IMU and their timing."""
    cam: CameraCalib
    imu: ImuCalib | None = None            # None when only a camera file was given
    td_prior_s: float | None = None        # Kalibr timeshift_cam_imu (t_imu = t_cam + td)
    image_topic: str | None = None         # Kalibr cam rostopic, when given
    imu_topic: str | None = None           # Kalibr imu rostopic, when given
    sources: list = field(default_factory=list)   # files read, for messages
    cam_rate_known: bool = True            # False for Kalibr (no frame rate in a camchain)


# ---------------------------------------------------------------------------------------------
# small helpers

def _read_yaml(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise VioError(f"calibration file {path} does not exist")
    text = path.read_text()
    # EuRoC sensor.yaml files start with "%YAML:1.0" (OpenCV style), which PyYAML rejects.
    if text.startswith("%YAML:"):
        text = text.split("\n", 1)[1] if "\n" in text else ""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise SequenceError(path, getattr(getattr(exc, "problem_mark", None), "line", -1) + 1,
                            f"not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise SequenceError(path, None, "expected a YAML mapping at the top level")
    return data


def _matrix4(value, path: Path, key: str) -> np.ndarray:
    """A 4x4 from a Kalibr nested list or an EuRoC/OpenCV {rows, cols, data} mapping."""
    if isinstance(value, dict) and "data" in value:
        arr = np.asarray(value["data"], dtype=np.float64)
        rows, cols = int(value.get("rows", 4)), int(value.get("cols", 4))
        if arr.size != rows * cols:
            raise SequenceError(path, None, f"{key}: {arr.size} values for a {rows}x{cols} matrix")
        arr = arr.reshape(rows, cols)
    else:
        arr = np.asarray(value, dtype=np.float64)
    if arr.shape == (3, 4):
        arr = np.vstack([arr, [0.0, 0.0, 0.0, 1.0]])
    if arr.shape != (4, 4):
        raise SequenceError(path, None, f"{key} must be a 4x4 matrix, got shape {arr.shape}")
    R = arr[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise SequenceError(path, None, f"{key} rotation part is not a rotation matrix")
    return arr


def _need(d: dict, key: str, path: Path, where: str = ""):
    if key not in d:
        raise SequenceError(path, None, f"missing key {where}{key!r}")
    return d[key]


# ---------------------------------------------------------------------------------------------
# Kalibr

def is_kalibr_camchain(data: dict) -> bool:
    return any(isinstance(v, dict) and "intrinsics" in v and "T_BS" not in v
               for k, v in data.items() if str(k).startswith("cam"))


def load_kalibr_imu(path: str | Path, imu: str = "imu0") -> tuple[ImuCalib, str | None]:
    """Kalibr imu.yaml (top-level keys, or under ``imu0:`` as in imu-camchain results) ->
    (ImuCalib, rostopic). Noise densities are continuous-time, the same units as EuRoC."""
    path = Path(path)
    data = _read_yaml(path)
    if imu in data and isinstance(data[imu], dict):
        data = data[imu]
    vals = {k: float(_need(data, k, path)) for k in _IMU_KEYS}
    for k, v in vals.items():
        if not (np.isfinite(v) and v > 0):
            raise SequenceError(path, None, f"{k} must be a positive number, got {v}")
    rate = float(data.get("update_rate", data.get("rate_hz", 200.0)))
    T_BS = np.eye(4)
    if "T_i_b" in data:   # Kalibr multi-IMU: body (reference IMU) -> this IMU
        T_BS = np.linalg.inv(_matrix4(data["T_i_b"], path, "T_i_b"))
    return ImuCalib(T_BS=T_BS, rate_hz=rate, **vals), data.get("rostopic")


def load_kalibr_camchain(path: str | Path, cam: str = "cam0",
                         imu_T_BS: np.ndarray | None = None) -> tuple[CameraCalib, float | None, str | None]:
    """Kalibr camchain(-imucam).yaml -> (CameraCalib, td_prior_s, rostopic).

    td_prior_s is ``timeshift_cam_imu`` unchanged (Kalibr: t_imu = t_cam + shift, our sign),
    or None when the file has none (a camchain.yaml from camera-only calibration).
    A camchain without T_cam_imu (camera-only) is an error: the extrinsics are unknown."""
    path = Path(path)
    data = _read_yaml(path)
    if cam not in data or not isinstance(data[cam], dict):
        cams = [k for k in data if str(k).startswith("cam")]
        raise SequenceError(path, None, f"no camera {cam!r} in this camchain (has: {cams})")
    c = data[cam]
    model = str(c.get("camera_model", "pinhole")).lower()
    if model != "pinhole":
        raise SequenceError(path, None, f"{cam}: camera_model {model!r} is not supported "
                            f"(supported: pinhole with radtan or equidistant distortion)")
    dist_k = str(c.get("distortion_model", "none")).lower()
    if dist_k not in _DIST_FROM_KALIBR:
        raise SequenceError(path, None, f"{cam}: distortion_model {dist_k!r} is not supported "
                            f"(supported: radtan, equidistant)")
    intr = np.asarray(_need(c, "intrinsics", path, f"{cam}."), dtype=np.float64)
    if intr.shape != (4,):
        raise SequenceError(path, None, f"{cam}.intrinsics must be [fu, fv, pu, pv]")
    dist = np.asarray(c.get("distortion_coeffs", []) or [], dtype=np.float64)
    if dist_k == "none":
        dist = np.zeros(4)
    res = _need(c, "resolution", path, f"{cam}.")
    if "T_cam_imu" not in c:
        raise SequenceError(path, None, f"{cam} has no T_cam_imu: this is a camera-only "
                            f"camchain; give the camchain-imucam.yaml from "
                            f"kalibr_calibrate_imu_camera")
    T_cam_imu = _matrix4(c["T_cam_imu"], path, f"{cam}.T_cam_imu")
    T_B_imu = np.eye(4) if imu_T_BS is None else np.asarray(imu_T_BS, float)
    T_BS = T_B_imu @ np.linalg.inv(T_cam_imu)
    td = c.get("timeshift_cam_imu")
    calib = CameraCalib(T_BS=T_BS, resolution=(int(res[0]), int(res[1])), intrinsics=intr,
                        distortion_model=_DIST_FROM_KALIBR[dist_k], distortion=dist,
                        rate_hz=float(c.get("rate_hz", 20.0)), camera_model="pinhole")
    return calib, (None if td is None else float(td)), c.get("rostopic")


# ---------------------------------------------------------------------------------------------
# EuRoC sensor.yaml: read by vio.datasets.io (the project's one EuRoC reader)

def load_euroc_camera(path: str | Path) -> CameraCalib:
    from .io import load_cam_yaml
    return load_cam_yaml(path)


def load_euroc_imu(path: str | Path) -> ImuCalib:
    from .io import load_imu_yaml
    return load_imu_yaml(path)


# ---------------------------------------------------------------------------------------------
# one entry point for --calib / --imu-calib

def load_calibration(calib: str | Path, imu_calib: str | Path | None = None,
                     cam: str = "cam0") -> Calibration:
    """Read ``--calib`` (Kalibr camchain-imucam.yaml, a EuRoC cam0/sensor.yaml, or a sequence
    folder whose mav0/cam0/sensor.yaml and mav0/imu0/sensor.yaml are used) and the optional
    ``--imu-calib`` (Kalibr imu.yaml or EuRoC imu0/sensor.yaml)."""
    calib = Path(calib)
    out_imu: ImuCalib | None = None
    imu_topic = None
    sources = []
    if calib.is_dir():   # a sequence folder (or its mav0/)
        mav0 = calib / "mav0" if (calib / "mav0").is_dir() else calib
        cam_yaml, imu_yaml = mav0 / "cam0" / "sensor.yaml", mav0 / "imu0" / "sensor.yaml"
        if not cam_yaml.is_file():
            raise VioError(f"{calib}: no mav0/cam0/sensor.yaml to take the calibration from")
        if imu_calib is None and imu_yaml.is_file():
            imu_calib = imu_yaml
        calib = cam_yaml
    if imu_calib is not None:
        imu_calib = Path(imu_calib)
        d = _read_yaml(imu_calib)
        if "T_BS" in d:
            out_imu = load_euroc_imu(imu_calib)
        else:
            out_imu, imu_topic = load_kalibr_imu(imu_calib)
        sources.append(str(imu_calib))
    data = _read_yaml(calib)
    sources.insert(0, str(calib))
    if "T_BS" in data and "intrinsics" in data:
        cam_calib, td, topic = load_euroc_camera(calib), None, None
    elif is_kalibr_camchain(data):
        cam_calib, td, topic = load_kalibr_camchain(
            calib, cam, imu_T_BS=None if out_imu is None else out_imu.T_BS)
    else:
        raise VioError(f"{calib}: neither a Kalibr camchain (cam0: T_cam_imu, intrinsics, ...) "
                       f"nor a EuRoC sensor.yaml (T_BS, intrinsics, ...)")
    rate_known = "rate_hz" in data or "rate_hz" in data.get(cam, {})
    return Calibration(cam=cam_calib, imu=out_imu, td_prior_s=td, image_topic=topic,
                       imu_topic=imu_topic, sources=sources, cam_rate_known=rate_known)


# ---------------------------------------------------------------------------------------------
# writers (for users who want Kalibr files from a sequence, and for tests)

def _flow_list(values) -> list:
    return [float(v) for v in values]


def write_kalibr_camchain(path: str | Path, cam: CameraCalib, td_s: float = 0.0,
                          rostopic: str = "/cam0/image_raw",
                          imu_T_BS: np.ndarray | None = None) -> Path:
    """Write a Kalibr camchain-imucam.yaml for one camera (T_cam_imu = inv(T_BS_cam) when the
    IMU is the body). Floats are written with repr precision so they read back exactly."""
    path = Path(path)
    T_B_imu = np.eye(4) if imu_T_BS is None else np.asarray(imu_T_BS, float)
    T_cam_imu = np.linalg.inv(np.asarray(cam.T_BS, float)) @ T_B_imu
    dist_k = _DIST_TO_KALIBR.get(str(cam.distortion_model).lower())
    if dist_k is None:
        raise VioError(f"cannot express distortion_model {cam.distortion_model!r} in Kalibr terms")
    doc = {"cam0": {
        "T_cam_imu": [_flow_list(r) for r in T_cam_imu],
        "cam_overlaps": [],
        "camera_model": "pinhole",
        "distortion_coeffs": _flow_list(cam.distortion),
        "distortion_model": dist_k,
        "intrinsics": _flow_list(cam.intrinsics),
        "resolution": [int(cam.resolution[0]), int(cam.resolution[1])],
        "rostopic": rostopic,
        "timeshift_cam_imu": float(td_s),
    }}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("# Kalibr camchain-imucam: T_cam_imu maps IMU points into the camera;\n"
                    "# timeshift_cam_imu: t_imu = t_cam + shift [s]\n"
                    + yaml.safe_dump(doc, default_flow_style=None, sort_keys=False))
    return path


def write_kalibr_imu(path: str | Path, imu: ImuCalib, rostopic: str = "/imu0") -> Path:
    path = Path(path)
    doc = {k: float(getattr(imu, k)) for k in _IMU_KEYS}
    doc["rostopic"] = rostopic
    doc["update_rate"] = float(imu.rate_hz)
    if not np.allclose(np.asarray(imu.T_BS, float), np.eye(4), atol=0.0):
        doc["T_i_b"] = [_flow_list(r) for r in np.linalg.inv(np.asarray(imu.T_BS, float))]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("# Kalibr imu.yaml: continuous-time noise densities and bias random walks\n"
                    + yaml.safe_dump(doc, sort_keys=False))
    return path


# ---------------------------------------------------------------------------------------------
# TUM-VI

def is_tumvi(path: str | Path) -> bool:
    """A TUM-VI export: mav0/ with imu0 + cam0 data.csv, and a dso/ folder with camchain.yaml
    (the Kalibr calibration) instead of EuRoC sensor.yaml files."""
    p = Path(path)
    return ((p / "dso" / "camchain.yaml").is_file() and (p / "mav0" / "imu0" / "data.csv").is_file()
            and not (p / "mav0" / "cam0" / "sensor.yaml").is_file())


def read_tumvi_times(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """TUM-VI / DSO ``times.txt``: whitespace-separated ``<id> <t [s]> [<exposure [ms]>]`` with
    ``#`` comment lines. In TUM-VI the id is the frame stamp in ns (= the PNG file stem), which
    is returned exactly (int64, not via the float seconds column). Returns (t_ns, exposure_ns
    or None when the exposure column is absent)."""
    path = Path(path)
    t_ns, exp_ns = [], []
    n_cols = None
    for i, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if n_cols is None:
            n_cols = len(parts)
        if len(parts) != n_cols or len(parts) < 2:
            raise SequenceError(path, i, f"expected {n_cols} columns (id, t [s], exposure [ms])")
        try:
            stem = parts[0]
            if stem.isdigit() and len(stem) >= 13:        # an ns stamp
                t_ns.append(int(stem))
            else:                                          # DSO frame index: use the seconds
                t_ns.append(int(round(float(parts[1]) * 1e9)))
            if n_cols >= 3:
                e = float(parts[2])
                if not (np.isfinite(e) and e >= 0):
                    raise ValueError(f"exposure {e}")
                exp_ns.append(int(round(e * 1e6)))
        except ValueError as exc:
            raise SequenceError(path, i, f"not a number: {exc}") from None
    return np.asarray(t_ns, np.int64), (np.asarray(exp_ns, np.int64) if n_cols and n_cols >= 3 else None)


def load_tumvi(path: str | Path, cam: str = "cam0") -> Sequence:
    """A TUM-VI export folder (``dataset-room1_512_16`` style) as a Sequence: IMU from
    mav0/imu0/data.csv, frames from mav0/<cam>/data.csv + data/ (16-bit PNGs, which
    cv2.IMREAD_GRAYSCALE reads as 8-bit), calibration from dso/camchain.yaml and
    dso/imu_config.yaml, exposure from dso/<cam>/times.txt, ground truth from
    mav0/mocap0/data.csv (the IMU frame in the mocap world, as TUM-VI publishes it)."""
    root = Path(path)
    mav0, dso = root / "mav0", root / "dso"
    imu_yaml = next((p for p in (dso / "imu_config.yaml", dso / "imu.yaml") if p.is_file()), None)
    cal = load_calibration(dso / "camchain.yaml", imu_yaml, cam=cam)
    from .io import load_cam_csv, load_groundtruth_csv, load_imu_csv
    counters: dict = {}
    imu_rate = cal.imu.rate_hz if cal.imu is not None else None
    imu = load_imu_csv(mav0 / "imu0" / "data.csv", imu_rate, counters=counters)
    frames = load_cam_csv(mav0 / cam / "data.csv", None, counters=counters)
    if frames.t_ns.size > 1:           # a camchain has no frame rate: take it from the stamps
        cal.cam.rate_hz = float(round(1e9 / float(np.median(np.diff(frames.t_ns))), 3))
    times = dso / cam / "times.txt"
    if times.is_file():
        tt, ee = read_tumvi_times(times)
        if ee is not None:
            lut = dict(zip(tt.tolist(), ee.tolist()))
            missing = [int(x) for x in frames.t_ns if int(x) not in lut]
            if missing:
                raise SequenceError(times, None, f"{len(missing)} frames of {cam}/data.csv have "
                                    f"no exposure row (first stamp {missing[0]})")
            frames.exposure_ns = np.array([lut[int(x)] for x in frames.t_ns], np.int64)
    gt = None
    mocap = mav0 / "mocap0" / "data.csv"
    if mocap.is_file():
        gt = load_groundtruth_csv(mocap, counters=counters,
                                  ref_t_ns=float(np.median(imu.t_ns)) if len(imu) else None)
    if cal.imu is None:
        counters["calib:imu_noise_defaults_used"] = 1
    seq = Sequence(root=root, imu=imu, frames=frames, cam=cal.cam,
                   imu_calib=cal.imu or ImuCalib(), gt=gt, name=root.name, counters=counters)
    _set_td_prior(seq, cal.td_prior_s)
    return seq


def _set_td_prior(seq: Sequence, td_prior_s: float | None) -> None:
    """Record a calibration file's td prior on the Sequence. Sequence has no field for it yet,
    so it is an attribute (``getattr(seq, "td_prior_s", None)``) until types.py grows one."""
    seq.td_prior_s = td_prior_s
