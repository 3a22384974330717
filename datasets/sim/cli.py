"""Simulate a sequence folder (EuRoC layout + exposure.csv, tracks.csv, sequence.csv) with
known, injectable timing effects; the truth goes to OUT.truth.json next to the folder.

Effects (--effect NAME[:param=value,...], repeatable; names as in `vio run --model`):
  time_offset:td_ms=X           camera stamps shifted: written = true - td
  exposure:latency_ms=L         stamps at exposure start + L (td moves with exposure)
  clock_drift:ppm=P[,td_ms=X]   camera clock fast by P ppm
  imu_batch:size=32[,latency_ms=0]  IMU bursts stamped at arrival (equal stamps)
  rolling_shutter:line_us=30    rows exposed one after another
  frame_drops:rate=0.05[,seed=S]    dropped frames, stamps from the driver's local count
  extrinsics:rot_deg=1,trans_cm=2   wrong camera-IMU extrinsics written to cam0/sensor.yaml

Example: vio simulate --route slalom --speed 3.4 --duration 60 --effect time_offset:td_ms=-12 --out SEQ
"""
from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

ROUTE_CHOICES = ("slalom", "figure8", "shake", "corridor", "drive_park_drive")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--route", default="slalom", choices=ROUTE_CHOICES, help="trajectory (default slalom)")
    p.add_argument("--speed", type=float, default=2.0,
                   help="mean speed, m/s (shake: vigour, 2.0 = a few rad/s) (default 2.0)")
    p.add_argument("--duration", type=float, default=20.0, help="IMU span, s (default 20)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--effect", action="append", default=[], metavar="NAME[:p=v,...]",
                   help="inject an effect (repeatable), e.g. time_offset:td_ms=-12")
    p.add_argument("--images", action="store_true", help="also render 8-bit PNG images")
    p.add_argument("--exposure", choices=("auto", "fixed"), default="auto",
                   help="auto: 1 -> 20 -> 1 ms swings; fixed: --exposure-ms (default auto)")
    p.add_argument("--exposure-ms", type=float, default=5.0, help="fixed exposure, ms (default 5)")
    p.add_argument("--pixel-noise", type=float, default=0.7, help="track noise sigma, px (default 0.7)")
    p.add_argument("--camera-rate", type=float, default=20.0, help="camera rate, Hz (default 20)")
    p.add_argument("--imu-rate", type=float, default=200.0, help="IMU rate, Hz (default 200)")
    p.add_argument("--still-start", type=float, default=1.0,
                   help="seconds fully still at the start (default 1.0)")
    p.add_argument("--landmarks", type=int, default=None, help="number of landmarks (default: automatic)")
    p.add_argument("--camera-phase-ms", type=float, default=0.0,
                   help="frame instants this long after an IMU sample instant, ms (default 0)")
    p.add_argument("--max-tracks", type=int, default=150, help="tracks per frame cap (default 150)")
    p.add_argument("--no-imu-noise", action="store_true", help="exact IMU, zero biases")
    p.add_argument("--out", default=None, help="sequence folder to write (default sim_<route>_s<seed>)")
    p.add_argument("--force", action="store_true", help="replace an existing simulated sequence at --out")


def describe_truth(truth: dict) -> list[str]:
    """The truth in words, one line per item."""
    from vio_datasets.timefmt import td_words

    lines = []
    effs = {e["name"]: e for e in truth["effects"]}
    if not effs:
        lines.append("no effects: camera stamps are the true mid-exposure instants")
    if truth["td_true_s"] is not None:
        lines.append("true " + td_words(truth["td_true_s"]) + " for every frame")
    else:
        tds = truth["td_true_per_frame_s"]
        lines.append(f"true td varies per frame: from {td_words(min(tds))} to {td_words(max(tds))}")
    if "exposure" in effs:
        L = effs["exposure"]["latency_ms"]
        lines.append(f"exposure: stamps at exposure start + {L:g} ms, so td = exposure/2 - {L:g} ms "
                     f"(k = +0.5, td0 = {-L:g} ms)")
    if "clock_drift" in effs:
        P = effs["clock_drift"]["ppm"]
        lines.append(f"clock_drift: camera clock fast by {P:g} ppm, td changes by {-P * 1e-3:+.3f} ms per s")
    if "imu_batch" in effs:
        e = effs["imu_batch"]
        lines.append(f"imu_batch: IMU samples in bursts of {e['size']}, stamped at the last sample "
                     f"+ {e['latency_ms']:g} ms (equal stamps within a burst)")
    if "rolling_shutter" in effs:
        lt = truth["line_time_s"]
        lines.append(f"rolling_shutter: line time {lt * 1e6:g} us (readout {lt * 480 * 1e3:.2f} ms), "
                     f"stamps at the middle row")
    if "frame_drops" in effs:
        d = truth["frames_dropped"]
        lines.append(f"frame_drops: {len(d)} frames dropped; each drop makes later stamps one period "
                     f"early (sequence.csv has the true counter)")
    if "extrinsics" in effs:
        e = effs["extrinsics"]
        lines.append(f"extrinsics: written T_BS off by {e['rot_deg']:g} deg and {e['trans_cm']:g} cm "
                     f"(true T_BS in the truth file)")
    return lines


def main(args) -> int:
    from vio_datasets.errors import VioError

    from .core import simulate, truth_path

    out = Path(args.out or f"sim_{args.route}_s{args.seed}")
    tp = truth_path(out)
    if out.exists() and any(out.iterdir()):
        if not args.force:
            raise VioError(f"{out} exists and is not empty; use --force to replace it")
        if not (out / "mav0").is_dir():
            raise VioError(f"{out} is not a sequence folder; refusing to replace it")
        shutil.rmtree(out / "mav0")
    t0 = time.perf_counter()
    res = simulate(route=args.route, speed=args.speed, duration=args.duration, seed=args.seed,
                   effects=args.effect, images=args.images, exposure=args.exposure,
                   exposure_ms=args.exposure_ms, pixel_noise_px=args.pixel_noise,
                   camera_rate_hz=args.camera_rate, imu_rate_hz=args.imu_rate,
                   still_start_s=args.still_start, n_landmarks=args.landmarks,
                   imu_noise=not args.no_imu_noise, camera_phase_ms=args.camera_phase_ms,
                   max_tracks=args.max_tracks, progress=True)
    root = res.write(out)
    tr = res.truth
    print(f"wrote {root} ({len(res.seq.frames)} frames, {len(res.seq.imu)} IMU samples, "
          f"{tr['tracks_per_frame_mean']:.0f} tracks/frame, "
          f"{'images' if res.images else 'no images'}) in {time.perf_counter() - t0:.1f} s")
    print(f"truth: {tp}")
    print(f"route {tr['route']} at {tr['speed']:g} m/s for {tr['duration']:g} s, seed {tr['seed']}, "
          f"exposure {tr['exposure_mode']}")
    for line in describe_truth(tr):
        print("  " + line)
    return 0
