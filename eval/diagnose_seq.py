"""`vio diagnose SEQ`: the input-side diagnosis of a sequence, before (or without) a run.

On the loaded sequence only (no estimator run) it measures
  imu_batch        the IMU stamp-difference histogram and the bursts of equal stamps
                   (vio.eval.diagnose_checks.imu_burst_check, vio.preprocess.find_bursts)
  frame_drops      the sensor frame counter (cam0/sequence.csv) against the camera stamps
                   (diagnose_checks.frame_drop_check)
  exposure         the spread of cam0/exposure.csv (5-95 %)
  excitation       in windows of about WINDOW_S: gyro rate RMS and its varying part, accel RMS
                   after removing the gravity magnitude, and the image-plane speed of the cam0
                   tracks (px/s, each track's mean in the window, median over tracks; total and
                   vertical). Without tracks.csv the image speed is the rotation-induced one at
                   the image centre, focal x gyro rate across the optical axis (said so).
  still periods    the static-initialisation test of the run (vio.init.static_init with the
                   run's config) slid over the sequence; ``starts_still`` says whether it passes
                   at the first frame, i.e. whether the run can initialise static or must
                   initialise from motion

and from those, per effect of shared/FORMATS.md, whether this motion can test it, why, and
what would make it testable. Each finding has a status:
  present       the inputs show the effect (imu_batch, frame_drops): ``fix`` is the
                `vio run SEQ --out RUN --model NAME` to try
  absent        the inputs show it is not there
  testable      the inputs cannot tell (it shows only in a run's estimates), but this motion
                can test it: run, then `vio diagnose RUN`
  not testable  this sequence cannot show it (the evidence says why, ``needs`` what would)

Results: SEQ.diagnosis/diagnosis.json and excitation.png next to the sequence by default
(a sequence folder may be read-only; --out DIR elsewhere). Nothing in the sequence is changed.
Sign convention: t_imu = t_cam + td (camera stamps 12 ms late => td = -12 ms).
"""
from __future__ import annotations

import json
import shlex
from pathlib import Path

import numpy as np

from vio.calib.xcorr import GateThresholds
from vio.configs.loader import load_config
from vio.errors import VioError
from vio.datasets.jsonout import jsonable
from vio.datasets.source import load_source
from vio.datasets.types import ImuData
from vio.eval import diagnose_checks as C
from vio.eval.diagnose import CLEAN_THRESHOLD
from vio.init import static_init
from vio.preprocess import find_bursts

EFFECTS = ("imu_batch", "frame_drops", "time_offset", "exposure", "clock_drift", "rolling_shutter",
           "extrinsics", "clock_step")
INPUT_EFFECTS = ("imu_batch", "frame_drops")     # decided from the stamps alone
# the same line between "present" and "absent" as `vio diagnose RUN` (vio.eval.diagnose)
PRESENT_CONFIDENCE = CLEAN_THRESHOLD

WINDOW_S = 2.0              # [s] excitation window: the ~1.5 s blocks calib-td scores td on, rounded up
STILL_STEP_S = 0.2          # [s] the static test is slid over the sequence in steps of this
# rotation that excites td: the calib-td gate's minimum std of the gyro signal (a constant
# rate does not pin a time shift: the frame-to-frame rotation stays the same)
ROTATION_MIN_RAD_S = GateThresholds.min_rate_std_rad_s     # [rad/s], 0.05
# a td error d moves every feature by v * d; with 1 px noise (vision.pixel_sigma_px) and the
# ~2000 observations of a window (50 tracks at 20 Hz for 2 s), 1 ms (RELEVANCE time_offset)
# is resolved from v = 1 px / (1 ms x sqrt(2000)) = 22 px/s on
IMAGE_SPEED_TD_MIN_PX_S = 20.0
# rolling shutter: a row's capture time is (row - H/2) x line time, |row - H/2| / H has an
# RMS of 0.29, so a 1 ms readout (RELEVANCE readout_s) needs 1 / 0.29 times the td speed
# across the rows
VERTICAL_SPEED_RS_MIN_PX_S = IMAGE_SPEED_TD_MIN_PX_S / 0.29
# the drift that matters: relative clock drift of two free-running crystals is tens of ppm,
# 100 ppm at worst; the span over which that moves td by the 1 ms relevance
DRIFT_REFERENCE_PPM = 100.0
DRIFT_MIN_SPAN_S = C.RELEVANCE["drift_change_s"] / (DRIFT_REFERENCE_PPM * 1e-6)
# the exposure effect moves td by k x spread with |k| <= 0.5 (stamp at exposure start or end):
# below 1 ms of spread that is under half the 1 ms relevance, lost in a run's td sigma
EXPOSURE_SPREAD_MIN_S = 1.0e-3
# extrinsic rotation needs rotation about two axes (hand-eye: one axis leaves a rotation about
# it free); the second principal rotation rate must excite like td's
EXTRINSICS_SECOND_AXIS_MIN_RAD_S = ROTATION_MIN_RAD_S
IMAGE_BASELINE_S = 0.1      # [s] image velocities are taken over this baseline (see _track_velocities)
MIN_SHARED_TRACKS = 8       # tracks the first frame must share with a later one (as the initialiser)
DIAG_SUFFIX = ".diagnosis"
PLOT_NAME = "excitation.png"


# ------------------------------------------------------------------ what PATH is
def is_sequence(path) -> bool:
    """A sequence folder (mav0/), a TUM-VI export, or a ROS1/ROS2 bag / MCAP file that
    vio.datasets.source.load_source reads."""
    from vio.datasets.io import find_mav0
    from vio.datasets.kalibr import is_tumvi
    from vio.datasets.rosbag import is_recording
    p = Path(path)
    if not p.exists():
        return False
    if is_tumvi(p) or is_recording(p):
        return True
    try:
        find_mav0(p)
    except VioError:
        return False
    return True


def default_out_dir(seq_path) -> Path:
    """SEQ.diagnosis next to the sequence (a bag: BAG_STEM.diagnosis)."""
    p = Path(seq_path).resolve()
    name = p.stem if p.is_file() else p.name
    return p.parent / f"{name}{DIAG_SUFFIX}"


def run_command(seq_path, run_dir, models, extra_args=()) -> str:
    """The `vio run SEQ --out RUN [extra_args] --model ...` command line."""
    parts = ["vio", "run", str(seq_path), "--out", str(run_dir), *map(str, extra_args)]
    for m in models:
        parts += ["--model", m]
    return " ".join(shlex.quote(p) for p in parts)


# ------------------------------------------------------------------ measurements
def _windows(t0_ns: int, t1_ns: int) -> np.ndarray:
    """(n+1,) edges [ns] of n equal windows of about WINDOW_S covering [t0, t1]."""
    span = max(t1_ns - t0_ns, 1)
    n = max(1, int(round(span * 1e-9 / WINDOW_S)))
    return t0_ns + np.round(np.linspace(0, span, n + 1)).astype(np.int64)


def _track_velocities(tracks, frame_t_ns: np.ndarray):
    """(t_mid_ns, track_id, velocity (K,2) px/s) of each track over IMAGE_BASELINE_S (the
    observation that many frames later, or up to twice that when frames are missing), sorted
    by time. Why not frame to frame: 0.7 px of track noise reads 25 px/s at 20 Hz on a still
    camera, above the td threshold; over 0.1 s it reads 12 px/s, and a 4 Hz shake keeps 3/4
    of its speed (a longer baseline averages hand-held motion out: 4 Hz vanishes at 0.25 s)."""
    fi = np.clip(np.searchsorted(frame_t_ns, tracks.t_ns), 0, frame_t_ns.size - 1).astype(np.int64)
    period_s = float(np.median(np.diff(frame_t_ns))) * 1e-9
    k = max(1, int(round(IMAGE_BASELINE_S / period_s)))
    _, rank = np.unique(tracks.track_id, return_inverse=True)
    stride = int(frame_t_ns.size) + 2 * k + 1
    key = rank.astype(np.int64) * stride + fi
    o = np.argsort(key, kind="stable")
    key, t, uv, tid = key[o], tracks.t_ns[o].astype(np.int64), tracks.uv[o], tracks.track_id[o]
    j = np.searchsorted(key, key + k)
    j_ok = np.minimum(j, key.size - 1)
    ok = (j < key.size) & (key[j_ok] - key <= 2 * k) & (t[j_ok] > t)
    i, j = np.nonzero(ok)[0], j_ok[ok]
    vel = (uv[j] - uv[i]) / ((t[j] - t[i]) * 1e-9)[:, None]
    t_mid = t[i] + (t[j] - t[i]) // 2
    s = np.argsort(t_mid, kind="stable")
    return t_mid[s], tid[i][s], vel[s]


def _median_over_tracks(tid: np.ndarray, x: np.ndarray) -> float:
    """Each track's mean of x, then the median over tracks (nan when empty)."""
    if tid.size == 0:
        return float("nan")
    _, inv = np.unique(tid, return_inverse=True)
    per_track = np.bincount(inv, weights=x) / np.bincount(inv)
    return float(np.median(per_track))


def excitation_windows(seq, gravity: float) -> dict:
    """Per window of about WINDOW_S over the camera span: gyro RMS and std, accel RMS after
    removing the gravity magnitude, image speed (total, vertical) and the td excitation."""
    ft = np.asarray(seq.frames.t_ns, np.int64)
    t_ref = int(ft[0])
    edges = _windows(t_ref, int(ft[-1]))
    it = np.asarray(seq.imu.t_ns, np.int64)
    gyro, accel = np.asarray(seq.imu.gyro, float), np.asarray(seq.imu.accel, float)
    focal = float(np.mean(seq.cam.intrinsics[:2]))
    if seq.tracks is not None and len(seq.tracks):
        source = "tracks"
        tv, tid, vel = _track_velocities(seq.tracks, ft)
    else:
        # rotation-induced image speed at the image centre: focal x the rate across the
        # optical axis (camera frame x right, y down: a rate about y moves u, about x moves v)
        source = "gyro"
        R_cb = (np.asarray(seq.cam.T_BS, float)[:3, :3].T @ np.asarray(seq.imu_calib.T_BS, float)[:3, :3])
        w_c = gyro @ R_cb.T
        tv, tid, vel = it, np.zeros(it.size, np.int64), focal * np.column_stack([w_c[:, 1], w_c[:, 0]])
    rows = []
    for a, b in zip(edges[:-1], edges[1:]):
        i0, i1 = np.searchsorted(it, [a, b])
        g, ac = gyro[i0:i1], accel[i0:i1]
        j0, j1 = np.searchsorted(tv, [a, b])
        w_tid, w_vel = tid[j0:j1], vel[j0:j1]
        n = g.shape[0]
        row = {
            "t_start_s": (a - t_ref) * 1e-9, "t_end_s": (b - t_ref) * 1e-9, "imu_samples": int(n),
            "gyro_rms_rad_s": float(np.sqrt(np.mean(np.sum(g ** 2, 1)))) if n else float("nan"),
            "gyro_std_rad_s": float(np.sqrt(np.sum(np.var(g, 0)))) if n > 1 else float("nan"),
            "accel_rms_m_s2": (float(np.sqrt(np.mean((np.linalg.norm(ac, axis=1) - gravity) ** 2)))
                               if n else float("nan")),
            "image_speed_px_s": _median_over_tracks(w_tid, np.linalg.norm(w_vel, axis=1)),
            "image_vertical_speed_px_s": _median_over_tracks(w_tid, np.abs(w_vel[:, 1])),
            "tracks": int(np.unique(w_tid).size) if source == "tracks" else None,
        }
        row["td_excited"] = bool(row["gyro_std_rad_s"] >= ROTATION_MIN_RAD_S
                                 and row["image_speed_px_s"] >= IMAGE_SPEED_TD_MIN_PX_S)
        rows.append(row)
    # principal rotation rates over the whole camera span (sqrt of the eigenvalues of E[w w^T])
    i0, i1 = np.searchsorted(it, [edges[0], edges[-1]])
    g = gyro[i0:i1]
    principal = (np.sqrt(np.clip(np.linalg.eigvalsh(g.T @ g / max(len(g), 1)), 0, None))[::-1]
                 if len(g) else np.zeros(3))
    return {"window_s": float((edges[1] - edges[0]) * 1e-9), "t_ref_ns": t_ref,
            "image_velocity_source": source, "focal_px": focal, "windows": rows,
            "principal_rates_rad_s": principal.tolist(), "gravity_m_s2": gravity}


def _feature_motion_px(tracks, t0_ns: int, t1_ns: int) -> float | None:
    """The initialiser's image-stillness measure over [t0, t1] (tracks sorted by time): the
    largest, over the later frames, median displacement of the tracks they share with the
    first (inf when a frame shares fewer than MIN_SHARED_TRACKS); None without tracks there."""
    if tracks is None or not len(tracks):
        return None
    i0 = int(np.searchsorted(tracks.t_ns, t0_ns, side="left"))
    i1 = int(np.searchsorted(tracks.t_ns, t1_ns, side="right"))
    t, tid, uv = tracks.t_ns[i0:i1], tracks.track_id[i0:i1], tracks.uv[i0:i1]
    stamps, first_at = np.unique(t, return_index=True)
    if stamps.size < 2:
        return None
    bounds = np.r_[first_at, t.size]
    tid0, uv0 = tid[:bounds[1]], uv[:bounds[1]]
    worst = 0.0
    for a, b in zip(bounds[1:-1], bounds[2:]):
        _, ia, ib = np.intersect1d(tid0, tid[a:b], return_indices=True)
        if ia.size < MIN_SHARED_TRACKS:
            return float("inf")
        worst = max(worst, float(np.median(np.linalg.norm(uv0[ia] - uv[a:b][ib], axis=1))))
    return worst


def still_periods(seq, cfg: dict) -> dict:
    """The run's static-initialisation test (vio.init.static_init over init.still_s of IMU,
    and the features' displacement against init.image_still_px) slid over the camera span in
    steps of STILL_STEP_S: the union of the passing spans, and whether it passes at the first
    frame (where the run tries static initialisation first)."""
    from vio.datasets.types import Tracks
    still_s = float(cfg["init"]["still_s"])
    imu, imc = seq.imu, seq.imu_calib
    it = np.asarray(imu.t_ns, np.int64)
    ft = np.asarray(seq.frames.t_ns, np.int64)
    t_ref, w_ns = int(ft[0]), int(round(still_s * 1e9))
    tracks = seq.tracks
    if tracks is not None and np.any(np.diff(tracks.t_ns) < 0):
        o = np.argsort(tracks.t_ns, kind="stable")
        tracks = Tracks(tracks.t_ns[o], tracks.track_id[o], tracks.uv[o])

    def still(t0: int) -> tuple[bool, str]:
        i0, i1 = np.searchsorted(it, [t0, t0 + w_ns], side="left")
        part = ImuData(it[i0:i1 + 1], imu.gyro[i0:i1 + 1], imu.accel[i0:i1 + 1])

        def test(motion):
            res, reason = static_init(part, t0, t0 + w_ns, imc.gyroscope_noise_density,
                                      imc.accelerometer_noise_density, g_norm=float(cfg["imu"]["gravity"]),
                                      return_reason=True, feature_motion_px=motion,
                                      image_still_px=float(cfg["init"]["image_still_px"]))
            return res is not None, reason or ""
        ok, reason = test(None)            # the IMU first: the image test is the slower one
        if ok:
            motion = _feature_motion_px(tracks, t0, t0 + w_ns)
            if motion is not None:
                ok, reason = test(motion)
        return ok, reason

    starts = np.arange(t_ref, max(int(ft[-1]) - w_ns, t_ref) + 1, int(round(STILL_STEP_S * 1e9)))
    tests = [still(int(t0)) for t0 in starts]           # starts[0] is the first frame
    spans, cur = [], None
    for t0, (ok, _) in zip(starts.tolist(), tests):
        if ok:
            if cur is not None and t0 <= cur[1]:
                cur[1] = t0 + w_ns
            else:
                cur = [t0, t0 + w_ns]
                spans.append(cur)
    ok0, why0 = tests[0] if t_ref + w_ns <= int(it[-1]) else (False, "the IMU ends before the first still window")
    return {"still_periods_s": [[(a - t_ref) * 1e-9, (b - t_ref) * 1e-9] for a, b in spans],
            "starts_still": bool(ok0), "start_reason": why0,
            "start_feature_motion_px": _feature_motion_px(tracks, t_ref, t_ref + w_ns),
            "still_window_s": still_s}


# ------------------------------------------------------------------ per-effect testability
def _td_excitation(exc: dict) -> dict:
    rows = exc["windows"]
    hot = [r for r in rows if r["td_excited"]]
    span = (hot[-1]["t_end_s"] - hot[0]["t_start_s"]) if hot else 0.0
    return {"windows": len(hot), "of": len(rows), "seconds": sum(r["t_end_s"] - r["t_start_s"] for r in hot),
            "span_s": span,
            "gyro_std_max": max((r["gyro_std_rad_s"] for r in rows if np.isfinite(r["gyro_std_rad_s"])),
                                default=float("nan")),
            "image_speed_max": max((r["image_speed_px_s"] for r in rows if np.isfinite(r["image_speed_px_s"])),
                                   default=float("nan"))}


def _entry(ok: bool, reason: str, needs: str | None, **numbers) -> dict:
    return {"testable": bool(ok), "reason": reason, "needs": None if ok else needs, **numbers}


def testability(seq, exc: dict, burst: dict, drops: dict) -> dict:
    td = _td_excitation(exc)
    rows = exc["windows"]
    img = "image speed" + (" (from the gyro: no cam0/tracks.csv)" if exc["image_velocity_source"] == "gyro" else "")
    td_why = (f"{td['windows']} of {td['of']} windows ({td['seconds']:.1f} s) have a varying rotation rate "
              f"(gyro std >= {ROTATION_MIN_RAD_S:g} rad/s; max {td['gyro_std_max']:.2f}) and {img} >= "
              f"{IMAGE_SPEED_TD_MIN_PX_S:g} px/s (max {td['image_speed_max']:.0f})")
    td_needs = (f"rotation whose rate changes (gyro std >= {ROTATION_MIN_RAD_S:g} rad/s) moving the image "
                f"by >= {IMAGE_SPEED_TD_MIN_PX_S:g} px/s, for at least one {exc['window_s']:.1f} s window")
    out = {"time_offset": _entry(td["windows"] > 0, td_why, td_needs, **td)}
    out["clock_step"] = _entry(td["windows"] > 0, td_why + " (a step shows where td is pinned)", td_needs)
    drift_ok = td["windows"] > 0 and td["span_s"] >= DRIFT_MIN_SPAN_S
    out["clock_drift"] = _entry(
        drift_ok, f"td-exciting motion spans {td['span_s']:.1f} s (a {DRIFT_REFERENCE_PPM:g} ppm drift moves td by "
                  f"{C.RELEVANCE['drift_change_s'] * 1e3:g} ms in {DRIFT_MIN_SPAN_S:g} s)",
        f"td-exciting motion over at least {DRIFT_MIN_SPAN_S:g} s (record longer, keep rotating)",
        span_s=td["span_s"], min_span_s=DRIFT_MIN_SPAN_S)
    vert = [r["image_vertical_speed_px_s"] for r in rows if np.isfinite(r["image_vertical_speed_px_s"])]
    n_vert = sum(v >= VERTICAL_SPEED_RS_MIN_PX_S for v in vert)
    out["rolling_shutter"] = _entry(
        n_vert > 0, f"{n_vert} of {len(rows)} windows have a vertical {img} >= {VERTICAL_SPEED_RS_MIN_PX_S:.0f} px/s "
                    f"(max {max(vert, default=float('nan')):.0f})",
        f"image motion across the rows (pitch the camera, or move it up and down) of >= "
        f"{VERTICAL_SPEED_RS_MIN_PX_S:.0f} px/s", windows=n_vert)
    pr = exc["principal_rates_rad_s"]
    out["extrinsics"] = _entry(
        pr[1] >= EXTRINSICS_SECOND_AXIS_MIN_RAD_S,
        f"rotation about the principal axes: {', '.join(f'{x:.2f}' for x in pr)} rad/s RMS (the second must be >= "
        f"{EXTRINSICS_SECOND_AXIS_MIN_RAD_S:g} for the camera-IMU rotation to be observable)",
        "rotation about at least two axes (not only yaw: tilt or roll the rig too)", principal_rates_rad_s=pr)
    e = seq.frames.exposure_ns
    if e is None:
        out["exposure"] = _entry(False, "the sequence has no cam0/exposure.csv",
                                 "the driver's per-frame exposure time (cam0/exposure.csv), varying by >= "
                                 f"{EXPOSURE_SPREAD_MIN_S * 1e3:g} ms (auto exposure)")
    else:
        lo, hi = (float(x) * 1e-9 for x in np.percentile(np.asarray(e, float), [5, 95]))
        spread_ok = hi - lo >= EXPOSURE_SPREAD_MIN_S
        why = f"the exposure spans {lo * 1e3:.2f} to {hi * 1e3:.2f} ms (5-95 %)"
        needs = (f"exposure varying by >= {EXPOSURE_SPREAD_MIN_S * 1e3:g} ms (auto exposure, light changes)"
                 if not spread_ok else td_needs)
        out["exposure"] = _entry(spread_ok and td["windows"] > 0,
                                 why + ("" if td["windows"] else "; and td is not excited: " + td_why), needs,
                                 exposure_p5_s=lo, exposure_p95_s=hi)
    out["imu_batch"] = _entry(burst.get("testable", False), f"from the {burst.get('n_diffs', 0)} IMU stamp differences",
                              "at least 11 IMU samples")
    if drops.get("has_counter"):
        out["frame_drops"] = _entry(drops.get("testable", False), "cam0/sequence.csv: the sensor frame counter "
                                    "against the camera stamps", "at least 3 frames")
    else:
        out["frame_drops"] = _entry(
            False, f"no frame counter (cam0/sequence.csv): stamps that count delivered frames look regular "
                   f"({drops.get('stamp_gaps', 0)} visible stamp gaps, which keep their stamps right)",
            "the sensor's frame counter in cam0/sequence.csv, or a td-online run for `vio diagnose RUN` "
            "(td steps of a whole frame period)")
    return out


# ------------------------------------------------------------------ the diagnosis
def _input_finding(name: str, check: dict, extra: dict) -> tuple[str, float, str, str]:
    """(status, confidence, evidence, short summary) of imu_batch / frame_drops."""
    conf = float(check.get("confidence", 0.0))
    present = conf > PRESENT_CONFIDENCE
    if name == "imu_batch":
        summary = (f"IMU burst stamping ({extra['bursts']} bursts of ~{extra['median_size']:g} samples)"
                   if present else "no IMU burst stamping")
        ev = (f"{extra['bursts']} bursts of equal stamps (median {extra['median_size']:g} samples); " if extra["bursts"]
              else "") + check["evidence"]
    else:
        summary = (f"dropped frames the camera stamps hide ({check.get('mismatches', 0)} counter jumps with a "
                   f"one-period stamp step; the last stamps {check.get('stamp_shift_periods', 0)} periods "
                   f"({check.get('stamp_shift_periods', 0) * check.get('period_ns', 0.0) * 1e-6:.0f} ms) early)"
                   if present else "no frame-counter mismatch")
        ev = check["evidence"]
    return ("present" if present else "absent"), conf, ev, summary


def diagnose_sequence(seq_path, *, seq=None, config=None, run_dir=None, models=(), extra_args=(),
                      recording=None) -> dict:
    """The input-side diagnosis of a sequence (see the module docstring); writes nothing.
    seq: an already loaded Sequence (else loaded with vio.datasets.source.load_source, with the
    recording options of `vio run`); config: the run's config (default configs/default.yaml);
    run_dir, models, extra_args: the `vio run --out`, the models and other options the fix
    commands build on (default SEQ_run next to the sequence, none, none). A present effect
    whose model is among ``models`` is marked modelled and gets no fix."""

    cfg = load_config(config)
    if seq is None:
        seq = load_source(seq_path, recording=recording)
    if seq.imu is None or len(seq.imu) < 2 or len(seq.frames) < 2:
        raise VioError(f"{seq_path}: needs at least 2 IMU samples and 2 camera frames to diagnose")
    run_dir = run_dir or f"{Path(seq_path)}_run"
    models = list(models or [])

    burst = C.imu_burst_check(seq.imu.t_ns, getattr(seq.imu_calib, "rate_hz", None))
    starts, lengths = find_bursts(np.asarray(seq.imu.t_ns), burst.get("period_ns", 1.0), C.BURST_GAP_RATIO)
    drops = C.frame_drop_check(seq.frames.t_ns, seq.frames.counter, None)
    exc = excitation_windows(seq, float(cfg["imu"]["gravity"]))
    still = still_periods(seq, cfg)
    exc["still_periods_s"] = still["still_periods_s"]
    test = testability(seq, exc, burst, drops)
    extra = {"imu_batch": {"bursts": int(starts.size),
                           "median_size": float(np.median(lengths)) if lengths.size else 0.0}, "frame_drops": {}}
    checks = {"imu_batch": burst, "frame_drops": drops}

    findings = []
    for name in EFFECTS:
        t = test[name]
        f = {"effect": name, "status": "not testable", "confidence": 0.0, "evidence": t["reason"],
             "summary": f"{name} cannot be tested on this sequence", "needs": t["needs"], "fix": None,
             "modelled": name in models}
        if name in INPUT_EFFECTS and t["testable"]:
            f["status"], f["confidence"], f["evidence"], f["summary"] = _input_finding(name, checks[name], extra[name])
            if f["status"] == "present" and not f["modelled"]:
                f["fix"] = run_command(seq_path, run_dir, models + [name], extra_args)
        elif t["testable"]:
            f["status"] = "testable"
            f["summary"] = f"{name} is testable on this motion (run, then `vio diagnose RUN`)"
        f["confidence"] = round(f["confidence"], 4)
        findings.append(f)
    order = {"present": 0, "absent": 1, "testable": 2, "not testable": 3}
    findings.sort(key=lambda f: (order[f["status"]], -f["confidence"], EFFECTS.index(f["effect"])))
    missing = [f["effect"] for f in findings if f["status"] == "present" and not f["modelled"]]
    ft = np.asarray(seq.frames.t_ns, np.int64)
    diag = {
        "sequence": str(Path(seq_path).resolve()),
        "kind": "sequence",
        "findings": findings,
        "fix": run_command(seq_path, run_dir, models + missing, extra_args) if missing else None,
        "testability": test,
        "excitation": exc,
        "starts_still": still["starts_still"],
        "start": {k: still[k] for k in ("start_reason", "start_feature_motion_px", "still_window_s")},
        "initialisation_expected": "static" if still["starts_still"] else "motion",
        "inputs": {"frames": int(ft.size), "camera_span_s": float(ft[-1] - ft[0]) * 1e-9,
                   "imu_samples": int(len(seq.imu)), "has_tracks": seq.tracks is not None,
                   "has_exposure": seq.frames.exposure_ns is not None,
                   "has_counter": seq.frames.counter is not None},
        "checks": checks,
        "thresholds": {"present_confidence": PRESENT_CONFIDENCE, "rotation_min_rad_s": ROTATION_MIN_RAD_S,
                       "image_speed_td_min_px_s": IMAGE_SPEED_TD_MIN_PX_S,
                       "vertical_speed_rs_min_px_s": VERTICAL_SPEED_RS_MIN_PX_S,
                       "drift_min_span_s": DRIFT_MIN_SPAN_S, "exposure_spread_min_s": EXPOSURE_SPREAD_MIN_S,
                       "extrinsics_second_axis_min_rad_s": EXTRINSICS_SECOND_AXIS_MIN_RAD_S},
    }
    return jsonable(diag)


# ------------------------------------------------------------------ files
def write_diagnosis(diag: dict, out_dir, plots: bool = True) -> Path:
    """OUT/diagnosis.json and OUT/excitation.png; returns OUT."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        if plots:
            diag["plot"] = str(plot_excitation(diag, out / PLOT_NAME))
        (out / "diagnosis.json").write_text(json.dumps(diag, indent=2) + "\n")
    except OSError as err:
        raise VioError(f"cannot write the diagnosis to {out} ({err.strerror}); pass --out DIR") from None
    return out


def plot_excitation(diag: dict, path) -> Path:
    """Gyro, accel and image speed per window against time, still periods shaded, the
    testability thresholds dashed."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    exc = diag["excitation"]
    rows = exc["windows"]
    t = np.array([[r["t_start_s"], r["t_end_s"]] for r in rows])
    fig = Figure(figsize=(9.0, 7.5), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 1, sharex=True)

    def steps(ax, key, label, **kw):
        y = np.array([np.nan if r[key] is None else r[key] for r in rows], float)
        ax.stairs(y, np.r_[t[:, 0], t[-1, 1]], label=label, baseline=None, lw=1.6, **kw)

    steps(axes[0], "gyro_rms_rad_s", "gyro rate RMS")
    steps(axes[0], "gyro_std_rad_s", "gyro rate std (varying part)")
    axes[0].axhline(ROTATION_MIN_RAD_S, color="black", ls="--", lw=1, label=f"td excitation {ROTATION_MIN_RAD_S:g}")
    axes[0].set_ylabel("rad/s")
    steps(axes[1], "accel_rms_m_s2", f"RMS of |accel| - {exc['gravity_m_s2']:g}")
    axes[1].set_ylabel("m/s^2")
    src = "tracks" if exc["image_velocity_source"] == "tracks" else "focal x gyro (no tracks.csv)"
    steps(axes[2], "image_speed_px_s", f"image speed ({src})")
    steps(axes[2], "image_vertical_speed_px_s", "vertical image speed")
    axes[2].axhline(IMAGE_SPEED_TD_MIN_PX_S, color="black", ls="--", lw=1, label="td needs")
    axes[2].axhline(VERTICAL_SPEED_RS_MIN_PX_S, color="grey", ls=":", lw=1, label="rolling shutter needs (vertical)")
    axes[2].set_ylabel("px/s (median over tracks)")
    axes[2].set_xlabel("time since the first frame [s]")
    for ax in axes:
        for a, b in exc.get("still_periods_s", []):
            ax.axvspan(a, b, color="tab:green", alpha=0.15, lw=0)
        ax.set_ylim(bottom=0.0)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    start = "starts still" if diag["starts_still"] else "starts in motion"
    fig.suptitle(f"excitation of {Path(diag['sequence']).name} per {exc['window_s']:.1f} s window ({start}; "
                 f"green: still)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    return Path(path)


# ------------------------------------------------------------------ words
def format_report(d: dict) -> str:
    exc, inp = d["excitation"], d["inputs"]
    rows = exc["windows"]

    def rng(key, fmt):
        v = [r[key] for r in rows if r[key] is not None and np.isfinite(r[key])]
        return f"{fmt.format(min(v))}-{fmt.format(max(v))}" if v else "n/a"

    still = ", ".join(f"{a:.1f}-{b:.1f} s" for a, b in exc.get("still_periods_s", [])) or "none"
    start = ("still: the run can initialise static" if d["starts_still"]
             else f"in motion ({d['start']['start_reason']}): the run must initialise from motion")
    lines = [f"vio diagnose {d['sequence']} (input-side checks, no run)",
             f"  inputs     {inp['frames']} frames over {inp['camera_span_s']:.1f} s, {inp['imu_samples']} IMU samples; "
             f"tracks {'yes' if inp['has_tracks'] else 'no'}, exposure {'yes' if inp['has_exposure'] else 'no'}, "
             f"frame counter {'yes' if inp['has_counter'] else 'no'}",
             f"  start      {start}",
             f"  still      {still}",
             f"  excitation per {exc['window_s']:.1f} s window: gyro RMS {rng('gyro_rms_rad_s', '{:.2f}')} rad/s, "
             f"accel RMS {rng('accel_rms_m_s2', '{:.2f}')} m/s^2, image speed {rng('image_speed_px_s', '{:.0f}')} px/s "
             f"(vertical {rng('image_vertical_speed_px_s', '{:.0f}')})"
             + (" from the gyro" if exc["image_velocity_source"] == "gyro" else ""),
             "", f"  {'effect':<17}{'status':<14}{'confidence':>10}"]
    for f in d["findings"]:
        lines.append(f"  {f['effect']:<17}{f['status']:<14}{f['confidence']:>10.2f}")
        lines.append(f"       evidence: {f['evidence']}")
        if f["status"] == "not testable" and f.get("needs"):
            lines.append(f"       needs:    {f['needs']}")
        if f["fix"]:
            lines.append(f"       fix:      {f['fix']}")
    lines.append("")
    present = [f for f in d["findings"] if f["status"] == "present"]
    if present:
        lines.append("  present: " + "; ".join(_summary(f) for f in present))
        if d["fix"]:
            lines.append(f"  try:  {d['fix']}")
    else:
        lines.append("  no input-side effect present (IMU stamps, frame counter)")
    if d.get("plot"):
        lines.append(f"  plot: {d['plot']}")
    return "\n".join(lines)


def _summary(f: dict) -> str:
    return f["summary"] + (f" (modelled: --model {f['effect']})" if f.get("modelled") else "")


def failure_hint(d: dict, seq_arg=None) -> str:
    """The lines `vio run` adds to its error: the input-side findings present with the command
    to try (d["fix"]), the start, and the effects this motion cannot test (seq_arg: the
    sequence as the user named it)."""
    present = [f for f in d["findings"] if f["status"] == "present"]
    if present:
        head = "the input shows " + " and ".join(_summary(f) for f in present)
        head += f": try `{d['fix']}`" if d["fix"] else ""
    else:
        head = "the input-side checks find no IMU burst stamping or frame-counter mismatch"
    head += ("; it starts still" if d["starts_still"] else "; it starts in motion (no still "
             f"{d['start']['still_window_s']:g} s at the first frame for a static initialisation)")
    lines = [head]
    nt = [f for f in d["findings"] if f["status"] == "not testable"]
    if nt:
        lines.append("this motion cannot test: " + ", ".join(f["effect"] for f in nt)
                     + f" (`vio diagnose {shlex.quote(str(seq_arg or d['sequence']))}` says why and what would)")
    return "\n".join(lines)


def main_sequence(args) -> int:
    """`vio diagnose SEQ` (called by vio.eval.diagnose.main)."""
    recording = {k: getattr(args, k, None) for k in ("calib", "imu_calib", "imu_topic", "image_topic")}
    d = diagnose_sequence(args.run, recording=recording)
    out = write_diagnosis(d, args.out or default_out_dir(args.run), plots=not getattr(args, "no_plots", False))
    if getattr(args, "json", False):
        print(json.dumps(d, indent=2))
    else:
        print(format_report(d))
        print(f"wrote {out / 'diagnosis.json'}")
    return 0
