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
  clock_step:t_s=12,ms=40       camera stamps 40 ms later from 12 s on (a clock correction)

Realism knobs (all off by default; see datasets/sim/knobs.py for the models):
  --vibration RMS [--vibration-hz 120] [--vibration-gyro RMS]   rotor vibration of the IMU,
        narrow band, sampled at the IMU rate (120 Hz at 200 Hz aliases to 80 Hz), also while
        still; the camera pose is not perturbed (0.3 m/s^2 at 120 Hz moves it 0.5 um)
  --gyro-bias RAD_S|x,y,z  --accel-bias M_S2|x,y,z   initial IMU biases
  --max-tracks N                 tracks per frame cap (tracks stay long-lived)
  --outliers FRAC [--outlier-switch SHARE]   bad matches (displaced 5-50 px, or id switches)
  --preset v101like              25 tracks, 5 % outliers, 0.3 m/s^2 vibration, 0.08 rad/s gyro bias

Example: vio simulate --route slalom --speed 3.4 --duration 60 --effect time_offset:td_ms=-12 --out SEQ
         vio simulate --route figure8 --preset v101like --accel-bias 0.2 --out SEQ_HARD
"""
from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from .knobs import PRESETS, VIB_HZ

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
    p.add_argument("--max-tracks", type=int, default=None, metavar="N",
                   help="tracks per frame cap (default 150; v101like: 25)")
    p.add_argument("--preset", default=None, choices=sorted(PRESETS),
                   help="bundle of realism knobs; explicit options override it. v101like: "
                        "--max-tracks 25 --outliers 0.05 --vibration 0.3 --gyro-bias 0.08")
    p.add_argument("--vibration", type=float, default=None, metavar="RMS",
                   help="rotor vibration of the IMU: accel RMS per axis, m/s^2 (default 0 = off)")
    p.add_argument("--vibration-hz", type=float, default=None, metavar="F",
                   help=f"vibration band centre, Hz (default {VIB_HZ:g}; narrow band +-3 %%; sampled "
                        "at the IMU rate without anti-alias filter: 120 Hz at 200 Hz shows at 80 Hz)")
    p.add_argument("--vibration-gyro", type=float, default=None, metavar="RMS",
                   help="vibration gyro RMS per axis, rad/s (default 0.05 rad/s per 0.3 m/s^2 "
                        "of --vibration)")
    p.add_argument("--gyro-bias", default=None, metavar="RAD_S|x,y,z",
                   help="initial gyro bias: magnitude in rad/s (random direction from the seed) or "
                        "components x,y,z (default: N(0, 0.002 rad/s) per axis; a negative first "
                        "component needs '=': --gyro-bias=-0.05,0,0)")
    p.add_argument("--accel-bias", default=None, metavar="M_S2|x,y,z",
                   help="initial accel bias: magnitude in m/s^2 (random direction from the seed) or "
                        "components x,y,z (default: N(0, 0.02 m/s^2) per axis; a negative first "
                        "component needs '=': --accel-bias=-0.1,0,0)")
    p.add_argument("--outliers", type=float, default=None, metavar="FRAC",
                   help="fraction of track observations that are bad matches (default 0): displaced "
                        "5-50 px, or a track switched to another landmark for 2-8 frames (same id)")
    p.add_argument("--outlier-switch", type=float, default=None, metavar="SHARE",
                   help="share of the outliers that are id switches (default 0.25)")
    p.add_argument("--no-imu-noise", action="store_true", help="exact IMU, zero biases")
    p.add_argument("--out", default=None, help="sequence folder to write (default sim_<route>_s<seed>)")
    p.add_argument("--force", action="store_true", help="replace an existing simulated sequence at --out")


def describe_truth(truth: dict) -> list[str]:
    """The truth in words, one line per item."""
    from vio.datasets.timefmt import td_words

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
    if "clock_step" in effs:
        c = effs["clock_step"]
        lines.append(f"clock_step: camera stamps {c['ms']:g} ms later from {c['t_s']:g} s after the first "
                     f"frame on (td drops by {c['ms']:g} ms there)")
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
    lines += describe_knobs(truth)
    return lines


def _bias_words(vec, request, unit: str, scale: str) -> str:
    import numpy as np

    v = np.asarray(vec, float)
    comp = ", ".join(f"{x:+.4g}" for x in v)
    how = ("default random draw" if request is None else
           "magnitude as requested, random direction" if not isinstance(request, list) else
           "components as requested")
    return f"|b| = {np.linalg.norm(v):.4g} {unit} ({comp}; {how}; {scale})"


def describe_knobs(truth: dict) -> list[str]:
    """The realism knobs of a truth in words (nothing for knobs that are off)."""
    lines = []
    if truth.get("preset"):
        lines.append(f"preset {truth['preset']}: " + ", ".join(
            f"{k}={v:g}" for k, v in PRESETS[truth["preset"]].items()) + " (explicit options override)")
    v = truth.get("vibration")
    if v:
        lines.append(f"vibration: {v['accel_rms_m_s2']:g} m/s^2 and {v['gyro_rms_rad_s']:g} rad/s RMS per "
                     f"axis, narrow band {v['band_hz'][0]:.1f}-{v['band_hz'][1]:.1f} Hz; sampled at "
                     f"{v['imu_rate_hz']:g} Hz it shows at {v['aliased_hz']:g} Hz (aliased); present "
                     f"while still too; zero mean, not in the gt biases; camera pose not perturbed "
                     f"(displacement {v['displacement_rms_m'] * 1e6:.2g} um RMS); equivalent white "
                     f"density {v['equivalent_accel_density']:.3g} m/s^2/sqrt(Hz), "
                     f"{v['equivalent_gyro_density']:.3g} rad/s/sqrt(Hz) (sensor.yaml keeps the nominal)")
    if "gyro_bias_init_rad_s" in truth:
        lines.append("initial gyro bias " + _bias_words(truth["gyro_bias_init_rad_s"],
                                                        truth.get("gyro_bias_request"), "rad/s",
                                                        "ground truth b_w has it"))
        lines.append("initial accel bias " + _bias_words(truth["accel_bias_init_m_s2"],
                                                         truth.get("accel_bias_request"), "m/s^2",
                                                         "ground truth b_a has it"))
    if "max_tracks" in truth and "track_length_median_frames" in truth:
        lines.append(f"tracks: at most {truth['max_tracks']} per frame (mean "
                     f"{truth['tracks_per_frame_mean']:.1f}), track length median "
                     f"{truth['track_length_median_frames']:g} frames")
    o = truth.get("outliers")
    if o and o.get("fraction_requested", 0) > 0:
        lines.append(f"outliers: {o['n_outliers']} of {o['n_observations']} track observations "
                     f"({100 * o['fraction']:.2f} %, requested {100 * o['fraction_requested']:g} %): "
                     f"{o['n_displaced']} displaced {o['displacement_px'][0]:g}-{o['displacement_px'][1]:g} px, "
                     f"{o['n_switched']} in {o['n_switch_runs']} id-switch runs of "
                     f"{o['switch_frames'][0]}-{o['switch_frames'][1]} frames (track id kept; "
                     f"listed in the truth as [frame, track_id, kind])")
    return lines


def main(args) -> int:
    from vio.errors import VioError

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
                   max_tracks=args.max_tracks, progress=True, preset=args.preset,
                   vibration=args.vibration, vibration_hz=args.vibration_hz,
                   vibration_gyro=args.vibration_gyro, gyro_bias=args.gyro_bias,
                   accel_bias=args.accel_bias, outliers=args.outliers,
                   outlier_switch=args.outlier_switch)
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
