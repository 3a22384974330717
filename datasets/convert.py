"""vio convert: turn a recording (ROS1 .bag, ROS2 bag folder, .mcap) or a TUM-VI folder into
the sequence folder of FORMATS.md (EuRoC layout, 8-bit grey PNG images), so that it can be
inspected, edited and rerun with ``vio run SEQ``.

    vio convert run.bag --out SEQ --calib camchain-imucam.yaml --imu-calib imu.yaml
    vio convert rosbag2_2024_05_01/ --out SEQ --calib camchain-imucam.yaml --image-topic /cam0/image_raw
    vio convert dataset-room1_512_16/ --out SEQ        (TUM-VI: calibration and exposure included)
    vio convert eqvio --out SEQ [--delay-cam-ms 15]    (EuRoC V1_01_easy, 30 s, shipped in gtsam)
    vio convert eqvio_processed_30s.csv --out SEQ      (the same, from an EqVIO processed CSV)

``eqvio`` is gtsam's Data/eqvio_processed_30s.csv (vio.datasets.eqvio): IMU and undistorted
feature tracks, calibration included, no images. --delay-cam-ms X writes its camera stamps X ms
later than recorded (the true td becomes about -X ms; EuRoC itself is synchronised); the
folder's NOTES.txt says so.

Measurement times are the messages' header.stamp, not the bag's receive time; messages with
a zero stamp are dropped, repeated or backward stamps are counted and sorted (printed below
and kept nowhere else: rerun ``vio convert`` to see them). Without --calib the folder is
written without the two sensor.yaml files (a recording carries no calibration); add them
before ``vio run``. A Kalibr ``timeshift_cam_imu`` is printed as the td prior (t_imu = t_cam
+ td); the folder format has no place for it.

This module only converts; it does not estimate.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from vio.errors import VioError
from .timefmt import td_words


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .rosbag import add_recording_arguments
    p.add_argument("recording", metavar="BAG_OR_MCAP",
                   help="ROS1 .bag, ROS2 bag folder (metadata.yaml + .db3/.mcap), .mcap file, "
                        "a TUM-VI folder (dso/ + mav0/), an EqVIO processed CSV, or 'eqvio' "
                        "(gtsam's Data/eqvio_processed_30s.csv)")
    p.add_argument("--out", required=True, metavar="SEQ", help="sequence folder to create")
    p.add_argument("--force", action="store_true", help="write into an existing --out folder")
    p.add_argument("--delay-cam-ms", type=float, default=None, metavar="X",
                   help="EqVIO input only: write the camera stamps X ms LATER than recorded "
                        "(written = recorded + X), i.e. a camera whose stamps are X ms late: "
                        "true td about -X ms (t_imu = t_cam + td)")
    add_recording_arguments(p)


def _check_out(out: Path, force: bool) -> None:
    if out.exists() and any(out.iterdir()) and not force:
        raise VioError(f"{out} exists and is not empty (use --force to write into it)")


def convert_recording(recording, out, calib=None, imu_calib=None, imu_topic=None,
                      image_topic=None, progress: bool = True):
    """Recording -> sequence folder ``out``. Returns (Sequence, wrote_calibration)."""
    from .io import write_sequence
    from .rosbag import _build_sequence, _resolve_calibration, ingest, is_recording
    from .types import CameraCalib, ImuCalib

    recording, out = Path(recording), Path(out)
    if not is_recording(recording):
        raise VioError(f"{recording} is not a ROS1 .bag, ROS2 bag folder or .mcap file")
    from .rosbag import find_sidecar_calibration
    if calib is None and find_sidecar_calibration(recording)[0] is None:
        cal = None
    else:
        cal = _resolve_calibration(calib, imu_calib, recording)
    hints = (cal.imu_topic, cal.image_topic) if cal is not None else (None, None)
    data_dir = out / "mav0" / "cam0" / "data"
    ing = ingest(recording, data_dir, imu_topic, image_topic, hints=hints, progress=progress)
    if cal is None:
        # write_sequence needs a calibration to write; the placeholder below only gives it
        # the image size, and the two sensor.yaml files it produces are removed at once.
        from .kalibr import Calibration
        h, w = ing.shape
        cal = Calibration(cam=CameraCalib(T_BS=np.eye(4), resolution=(w, h),
                                          intrinsics=np.array([1.0, 1.0, 0.0, 0.0])),
                          imu=ImuCalib(), cam_rate_known=False)
    seq = _build_sequence(recording, ing, data_dir, cal)
    write_sequence(seq, out)
    wrote_calib = cal.sources != [] or calib is not None
    if not wrote_calib:
        for p in (out / "mav0" / "cam0" / "sensor.yaml", out / "mav0" / "imu0" / "sensor.yaml"):
            p.unlink(missing_ok=True)
    return seq, wrote_calib


def convert_tumvi(folder, out, progress: bool = True):
    """TUM-VI folder -> sequence folder: 16-bit PNGs become 8-bit grey (high byte, as OpenCV
    reads them), dso/cam0/times.txt exposures become cam0/exposure.csv, mocap0 the ground truth."""
    from tqdm import tqdm

    from .io import write_sequence
    from .kalibr import load_tumvi

    seq = load_tumvi(folder)
    data_dir = Path(out) / "mav0" / "cam0" / "data"
    data_dir.mkdir(parents=True, exist_ok=True)
    new_paths = []
    for t, p in tqdm(list(zip(seq.frames.t_ns.tolist(), seq.frames.paths)), desc="images",
                     unit="img", disable=None if progress else True, leave=False):
        if p is None:
            new_paths.append(None)
            continue
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise VioError(f"cannot read image {p}")
        dst = data_dir / f"{t}.png"
        cv2.imwrite(str(dst), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        new_paths.append(dst)
    seq.frames.paths = new_paths
    write_sequence(seq, out)
    return seq


def convert_eqvio(args, out: Path) -> int:
    """vio convert eqvio | FILE.csv: gtsam's EqVIO-processed EuRoC excerpt -> folder."""
    from .eqvio import gtsam_eqvio_path, write_eqvio_sequence

    given = [o for o, v in (("--calib", args.calib), ("--imu-calib", args.imu_calib),
                            ("--imu-topic", args.imu_topic), ("--image-topic", args.image_topic))
             if v is not None]
    if given:
        raise VioError(f"{', '.join(given)}: not used with EqVIO input (the file carries its "
                       f"calibration and has no topics)")
    src = gtsam_eqvio_path() if args.recording == "eqvio" else Path(args.recording)
    delay = args.delay_cam_ms or 0.0
    seq = write_eqvio_sequence(out, src, delay_cam_ms=delay)
    fr, imu = seq.frames, seq.imu
    dur = (max(imu.t_ns[-1], fr.t_ns[-1]) - min(imu.t_ns[0], fr.t_ns[0])) * 1e-9
    print(f"wrote {out}: {len(imu)} IMU samples, {len(fr)} frames, {len(seq.tracks)} track "
          f"observations (pixels, zero-distortion pinhole), {dur:.1f} s, from {src}")
    for k, v in sorted(seq.counters.items()):
        print(f"  {k}: {v}")
    if delay:
        print(f"  camera stamps delayed by {delay:g} ms (written = recorded + {delay:g} ms): "
              f"expect {td_words(-delay * 1e-3)} (t_imu = t_cam + td); noted in {out / 'NOTES.txt'}")
    else:
        print("  camera stamps as recorded (EuRoC is hardware-synchronised: td about 0)")
    return 0


def main(args) -> int:
    from .eqvio import is_eqvio_csv
    from .kalibr import is_tumvi

    src, out = Path(args.recording), Path(args.out)
    _check_out(out, args.force)
    if args.recording == "eqvio" or is_eqvio_csv(src):
        return convert_eqvio(args, out)
    if args.delay_cam_ms is not None:
        raise VioError("--delay-cam-ms is only supported for EqVIO input (vio convert eqvio)")
    if src.is_dir() and is_tumvi(src):
        seq = convert_tumvi(src, out)
        wrote_calib = True
    else:
        seq, wrote_calib = convert_recording(src, out, args.calib, args.imu_calib,
                                             args.imu_topic, args.image_topic)
    fr, imu = seq.frames, seq.imu
    dur = (max(imu.t_ns[-1], fr.t_ns[-1]) - min(imu.t_ns[0], fr.t_ns[0])) * 1e-9
    topics = getattr(seq, "topics", None)
    print(f"wrote {out}: {len(imu)} IMU samples, {len(fr)} frames, {dur:.1f} s"
          + (f" (from {topics['imu']} and {topics['image']})" if topics else ""))
    if fr.exposure_ns is not None:
        print(f"  exposure: {fr.exposure_ns.min() * 1e-6:.2f} .. {fr.exposure_ns.max() * 1e-6:.2f} ms "
              f"(cam0/exposure.csv)")
    for k, v in sorted(seq.counters.items()):
        print(f"  {k}: {v}")
    if wrote_calib and "calib:imu_noise_defaults_used" in seq.counters:
        print("  no --imu-calib: imu0/sensor.yaml has default noise densities (edit them, or "
              "give Kalibr's imu.yaml)", file=sys.stderr)
    td = getattr(seq, "td_prior_s", None)
    if td is not None:
        print(f"  Kalibr timeshift_cam_imu: {td_words(td)} (t_imu = t_cam + td); not stored in "
              f"the folder, give it to the estimator as the td prior")
    if not wrote_calib:
        print("  no --calib given: add mav0/cam0/sensor.yaml and mav0/imu0/sensor.yaml before "
              "`vio run`", file=sys.stderr)
    return 0
