"""``simulate()``: one physically consistent sequence (IMU, camera tracks, optional images,
ground truth) with injected timing effects, as an in-memory Sequence plus its truth.

Clocks: the IMU clock is true time, starting at T0_NS (a realistic epoch). Frame i's true
capture instant (mid-exposure, row H/2) is t_i = t_cam_start + i * period; tracks are the
projections at t_i (per row with a rolling shutter). What is written (``SimResult.seq``) has
the effects applied (effects.py); ``SimResult.truth`` (json-serialisable) keeps what really
happened. ``SimResult.write(out_dir)`` writes the sequence folder through vio.datasets.io and
the truth to ``<out_dir>.truth.json`` NEXT TO (not inside) the folder.
Realism knobs (knobs.py, all off by default): rotor vibration of the IMU, initial bias
magnitudes, the track budget, outlier observations, presets; each is recorded in the truth.
This module does not estimate anything and has no command-line parsing (see cli.py).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vio.errors import VioError
from vio.datasets.types import CameraFrames, GroundTruth, ImuData, Sequence, Tracks

from . import effects as fx
from . import knobs as kn
from .camera import HEIGHT, Projector, Tracker, default_calib, project_frame
from .imu import simulate_imu
from .routes import DriveParkDrive, make_route
from .world import make_world

T0_NS = 1_700_000_000 * 10 ** 9     # first IMU sample, ns (IMU clock = true time)
CAM_MARGIN_S = 0.2                  # camera starts this long after the IMU and ends before it
AUTO_EXPOSURE_MS = (1.0, 20.0)      # auto-exposure range, ms
AUTO_EXPOSURE_CYCLE_S = 15.0        # target length of one bright -> dim -> bright cycle, s
MAX_TRACKS = 150                    # tracks per frame (the tracker's cap)
TRUTH_FORMAT = "vio-sim-truth/1"

# random streams, one per component, so that e.g. adding an effect never moves a landmark
_STREAM = {"imu": 1, "world": 2, "pixels": 3, "drops": 4, "extrinsics": 5, "images": 6,
           "vibration": 7, "outliers": 8}


def _rng(seed: int, what: str) -> np.random.Generator:
    return np.random.default_rng([int(seed), _STREAM[what]])


def truth_path(seq_dir) -> Path:
    """Where the truth of a simulated sequence folder lives: ``<seq_dir>.truth.json``."""
    p = Path(seq_dir)
    return p.parent / (p.name.rstrip("/") + ".truth.json")


def truth_json(truth: dict) -> str:
    """One top-level key per line, each value compact (per-frame lists stay one line)."""
    body = ",\n".join(f" {json.dumps(k)}: {json.dumps(v)}" for k, v in truth.items())
    return "{\n" + body + "\n}\n"


def load_truth(seq_dir) -> dict:
    """Read the truth written next to a simulated sequence folder."""
    p = truth_path(seq_dir)
    if not p.is_file():
        raise VioError(f"no truth file {p} next to {seq_dir} (is it a simulated sequence?)")
    return json.loads(p.read_text())


def exposure_profile(t_s: np.ndarray, mode: str, exposure_ms: float) -> np.ndarray:
    """Per-frame exposure in ns (whole microseconds, as drivers report it). ``fixed``: the
    constant exposure_ms. ``auto``: the scene brightness varies along the route and the
    auto-exposure follows it smoothly, 1 ms (bright) -> 20 ms (dim) -> 1 ms, log-uniformly,
    in whole cycles of about AUTO_EXPOSURE_CYCLE_S over the camera's time span."""
    t_s = np.asarray(t_s, float)
    if mode == "fixed":
        if not (0.0 < exposure_ms < 1000.0):
            raise VioError(f"exposure_ms must be in (0, 1000), got {exposure_ms}")
        e_ms = np.full_like(t_s, float(exposure_ms))
    elif mode == "auto":
        span = max(float(t_s[-1] - t_s[0]), 1e-9) if t_s.size else 1.0
        cycle = span / max(1, int(round(span / AUTO_EXPOSURE_CYCLE_S)))
        w = 0.5 - 0.5 * np.cos(2.0 * np.pi * (t_s - t_s[0]) / cycle)
        lo, hi = AUTO_EXPOSURE_MS
        e_ms = lo * (hi / lo) ** w
    else:
        raise VioError(f"exposure must be 'auto' or 'fixed', got {mode!r}")
    return (np.rint(e_ms * 1e3).astype(np.int64)) * 1000


@dataclass
class SimResult:
    seq: Sequence                       # what is WRITTEN (effects applied)
    truth: dict                         # json-serialisable truth (see truth.json schema)
    images: dict | None                 # frame index in seq.frames -> (H,W) uint8, or None
    landmarks: np.ndarray               # (L,3) world points
    route: object = None                # the analytic route (routes.Route), for tests
    extras: dict = field(default_factory=dict)   # noise-free uv etc., for tests

    def write(self, out_dir) -> Path:
        """Write the sequence folder (vio.datasets.io.write_sequence) and the truth next to it."""
        from vio.datasets.io import write_sequence   # the project's one writer
        out = Path(out_dir)
        root = write_sequence(self.seq, out, images=self.images)
        tp = truth_path(out)
        tp.write_text(truth_json(self.truth))
        return Path(root) if root is not None else out


def _still_intervals(route, t0_ns: int) -> list:
    """[start_ns, end_ns] stretches (IMU clock) where the body is exactly still; shrunk by
    1 us at each end so that float rounding at the boundaries never leaks motion in."""
    iv = []
    if route.still_start_s > 0:
        iv.append((0.0, route.still_start_s))
    if isinstance(route, DriveParkDrive):
        iv.append((route.park_start_s, route.park_end_s))
    return [[t0_ns + int(np.ceil(a * 1e9)) + 1000, t0_ns + int(np.floor(b * 1e9)) - 1000]
            for a, b in iv]


def simulate(route: str = "slalom", speed: float = 2.0, duration: float = 20.0, seed: int = 0,
             effects=(), images: bool = False, exposure: str = "auto", exposure_ms: float = 5.0,
             pixel_noise_px: float = 0.7, camera_rate_hz: float = 20.0, imu_rate_hz: float = 200.0,
             still_start_s: float = 1.0, n_landmarks: int | None = None, imu_noise: bool = True,
             max_tracks: int | None = None, camera_phase_ms: float = 0.0, name: str | None = None,
             progress: bool = False, preset: str | None = None, vibration: float | None = None,
             vibration_hz: float | None = None, vibration_gyro: float | None = None,
             gyro_bias=None, accel_bias=None, outliers: float | None = None,
             outlier_switch: float | None = None) -> SimResult:
    """Simulate one sequence. Units: speed m/s, duration s (IMU span), exposure_ms ms (fixed
    mode), pixel_noise_px px (Gaussian sigma per axis), rates Hz, still_start_s s. ``effects``:
    strings "NAME:param=value,..." (effects.parse_effect) or (name, params) pairs.
    ``camera_phase_ms``: true frame instants start this much after the IMU sample grid point
    (0 = every frame instant is an IMU instant, as in EuRoC's hardware-synchronised rig).
    ``max_tracks``: the tracker's cap on tracks per frame (default MAX_TRACKS).
    Realism knobs (knobs.py; None = the preset's value, else off / the default):
    ``vibration`` accel RMS per axis, m/s^2 (0), ``vibration_hz`` band centre, Hz (120),
    ``vibration_gyro`` gyro RMS per axis, rad/s (vibration * 0.05/0.3); ``gyro_bias`` rad/s
    and ``accel_bias`` m/s^2: initial bias magnitude (random direction) or "x,y,z" (default
    draw: N(0, 2 mrad/s) and N(0, 0.02 m/s^2) per axis); ``outliers``: fraction of bad track
    observations (0), ``outlier_switch``: share of them from id switches (0.25);
    ``preset``: a name of knobs.PRESETS (explicit arguments override it)."""
    kb = kn.resolve_knobs(preset, max_tracks=max_tracks, vibration=vibration,
                          vibration_hz=vibration_hz, vibration_gyro=vibration_gyro,
                          gyro_bias=gyro_bias, accel_bias=accel_bias, outliers=outliers,
                          outlier_switch=outlier_switch)
    max_tracks = MAX_TRACKS if kb["max_tracks"] is None else int(kb["max_tracks"])
    if max_tracks < 1:
        raise VioError(f"max_tracks must be >= 1, got {max_tracks}")
    bg_req = kn.parse_bias(kb["gyro_bias"], "gyro_bias")
    ba_req = kn.parse_bias(kb["accel_bias"], "accel_bias")
    outlier_frac = float(kb["outliers"] or 0.0)
    vib = kn.Vibration.make(kb["vibration"], kb["vibration_hz"], kb["vibration_gyro"],
                            _rng(seed, "vibration"))
    eff = fx.parse_effects(effects)
    if camera_rate_hz <= 0 or imu_rate_hz <= 0:
        raise VioError("camera_rate_hz and imu_rate_hz must be positive")
    if pixel_noise_px < 0:
        raise VioError("pixel_noise_px must be >= 0")
    if duration <= 2 * CAM_MARGIN_S + 1.0 / camera_rate_hz:
        raise VioError(f"duration {duration} s is too short (at least 1 s)")
    rt = make_route(route, speed, duration, still_start_s)

    # ---- IMU and ground truth (true stamps)
    ims = simulate_imu(rt, T0_NS, imu_rate_hz, duration, _rng(seed, "imu"), noise=imu_noise,
                       gyro_bias=bg_req, accel_bias=ba_req, vibration=vib)

    # ---- camera frames: true instants and exposure
    period_ns = int(round(1e9 / camera_rate_hz))
    if not (0.0 <= camera_phase_ms < 1e3 / camera_rate_hz):
        raise VioError("camera_phase_ms must be in [0, one camera period)")
    cam_start_ns = T0_NS + int(round(CAM_MARGIN_S * 1e9)) + int(round(camera_phase_ms * 1e6))
    n_frames = int(np.floor((duration - 2 * CAM_MARGIN_S) * 1e9 / period_ns)) + 1
    counter_all = np.arange(n_frames, dtype=np.int64)
    t_true_all = cam_start_ns + counter_all * period_ns
    t_route_all = (t_true_all - T0_NS).astype(float) * 1e-9
    exp_all = exposure_profile(t_route_all, exposure, exposure_ms)

    # ---- frame drops: which frames reach the writer
    if "frame_drops" in eff:
        p = eff["frame_drops"]
        dseed = seed if p["seed"] is None else p["seed"]
        keep = fx.choose_drops(n_frames, p["rate"], np.random.default_rng([int(dseed), _STREAM["drops"]]))
    else:
        keep = np.ones(n_frames, bool)
    counter = counter_all[keep]
    t_true = t_true_all[keep]
    t_route = t_route_all[keep]
    exp_ns = exp_all[keep]

    # ---- written camera stamps
    stamps = fx.camera_stamps(t_true, exp_ns, int(t_true_all[0]), eff)
    if "frame_drops" in eff:
        stamps = fx.restamp_drops(stamps, counter, period_ns)

    # ---- world and tracks (true calibration, true instants)
    calib_true = default_calib(camera_rate_hz)
    proj = Projector(calib_true)
    world = make_world(rt, _rng(seed, "world"), n_landmarks)
    line_time_s = eff["rolling_shutter"]["line_us"] * 1e-6 if "rolling_shutter" in eff else 0.0
    tracker = Tracker(world.priority, max_tracks)
    prng = _rng(seed, "pixels")
    injector = None
    if outlier_frac > 0 or kb["outlier_switch"] is not None:
        injector = kn.OutlierInjector(outlier_frac, kb["outlier_switch"], _rng(seed, "outliers"),
                                      proj.model.width, proj.model.height)
    obs_kind = []
    obs_t, obs_id, obs_uv, obs_uv0, obs_lm = [], [], [], [], []
    n_visible = np.zeros(len(t_true), np.int64)
    frame_obs = []   # per written frame: (uv of all visible landmarks, their indices) for images
    it = range(len(t_true))
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc="tracks", unit="frame")
    for j in it:
        uv, ok, _, depth = project_frame(proj, rt, world.points, float(t_route[j]), line_time_s)
        n_visible[j] = int(ok.sum())
        lms, tids = tracker.step(ok)
        uv0 = uv[lms]
        if injector is not None:
            uvw, kind = injector.frame(j, tids, lms, uv0, uv, ok)
            obs_kind.append(kind)
        else:
            uvw = uv0
        noisy = uvw + prng.normal(0.0, pixel_noise_px, uv0.shape) if pixel_noise_px > 0 else uvw.copy()
        noisy[:, 0] = np.clip(noisy[:, 0], 0.0, proj.model.width - 1.0)
        noisy[:, 1] = np.clip(noisy[:, 1], 0.0, proj.model.height - 1.0)
        obs_t.append(np.full(len(lms), stamps[j], np.int64))
        obs_id.append(tids)
        obs_uv.append(noisy)
        obs_uv0.append(uv0)
        obs_lm.append(lms)
        if images:
            vis = np.flatnonzero(ok)
            frame_obs.append((vis, uv[vis], depth[vis]))
    tracks = Tracks(t_ns=np.concatenate(obs_t), track_id=np.concatenate(obs_id),
                    uv=np.concatenate(obs_uv).reshape(-1, 2))

    # ---- IMU stamps as written
    imu_t = ims.imu.t_ns.copy()
    if "imu_batch" in eff:
        p = eff["imu_batch"]
        imu_t = fx.imu_batch_stamps(imu_t, int(p["size"]), fx.ms_to_ns(p["latency_ms"]))
    imu_w = ImuData(t_ns=imu_t, gyro=ims.imu.gyro, accel=ims.imu.accel)

    # ---- written calibration
    calib_w = default_calib(camera_rate_hz)
    ext_info = None
    if "extrinsics" in eff:
        p = eff["extrinsics"]
        calib_w.T_BS, ext_info = fx.perturb_extrinsics(calib_true.T_BS, p["rot_deg"], p["trans_cm"],
                                                       _rng(seed, "extrinsics"))

    frames = CameraFrames(t_ns=stamps, paths=[None] * len(stamps), exposure_ns=exp_ns.copy(),
                          counter=counter.copy())
    seq_name = name or f"sim_{route}_v{speed:g}_s{seed}"
    seq = Sequence(root=None, imu=imu_w, frames=frames, cam=calib_w, imu_calib=ims.calib,
                   tracks=tracks, gt=ims.gt, name=seq_name)

    # ---- truth
    td_pf = (t_true - stamps).astype(float) * 1e-9
    const = bool(np.all(t_true - stamps == (t_true - stamps)[0]))
    td0 = 0.0
    if "time_offset" in eff:
        td0 += eff["time_offset"]["td_ms"] * 1e-3
    if "clock_drift" in eff:
        td0 += eff["clock_drift"]["td_ms"] * 1e-3
    k_exp = 0.0
    if "exposure" in eff:
        td0 -= eff["exposure"]["latency_ms"] * 1e-3
        k_exp = 0.5
    drift = -eff["clock_drift"]["ppm"] * 1e-6 if "clock_drift" in eff else 0.0
    effects_list = [{"name": n, **eff[n]} for n in fx.ORDER if n in eff]
    if ext_info is not None:
        effects_list[[e["name"] for e in effects_list].index("extrinsics")].update(ext_info)
    _, track_len = np.unique(tracks.track_id, return_counts=True)
    truth = {
        "format": TRUTH_FORMAT,
        "sign_convention": "t_imu = t_cam + td",
        "route": route, "speed": float(speed), "duration": float(duration), "seed": int(seed),
        "still_start_s": float(still_start_s), "exposure_mode": exposure,
        "exposure_ms": float(exposure_ms) if exposure == "fixed" else None,
        "pixel_noise_px": float(pixel_noise_px), "camera_rate_hz": float(camera_rate_hz),
        "imu_rate_hz": float(imu_rate_hz), "imu_noise": bool(imu_noise),
        "camera_phase_ms": float(camera_phase_ms), "max_tracks": int(max_tracks),
        "effects": effects_list,
        "effect_order": list(fx.ORDER),
        "td_true_s": float(td_pf[0]) if const else None,
        "td_true_per_frame_s": td_pf.tolist(),
        "td_model": {"td0_s": td0, "k_exposure": k_exp, "drift_s_per_s": drift,
                     "t_ref_ns": int(t_true_all[0]),
                     "formula": "td_i = td0_s + k_exposure * exposure_i_s + drift_s_per_s * "
                                "(t_true_i - t_ref) * 1e-9, before frame-drop restamping"},
        "t0_ns": int(T0_NS), "camera_period_ns": int(period_ns),
        "frames": {"t_true_ns": t_true.tolist(), "t_written_ns": stamps.tolist(),
                   "counter": counter.tolist(), "exposure_ns": exp_ns.tolist()},
        "frames_dropped": counter_all[~keep].tolist(),
        "T_BS_cam_true": calib_true.T_BS.tolist(),
        "T_BS_cam_written": calib_w.T_BS.tolist(),
        "line_time_s": float(line_time_s),
        "rolling_shutter_row_ref": HEIGHT / 2,
        "still_intervals_ns": _still_intervals(rt, T0_NS),
        "visible_per_frame_mean": float(n_visible.mean()) if n_visible.size else 0.0,
        "tracks_per_frame_mean": float(len(tracks) / max(1, len(stamps))),
        "n_tracks": int(tracker.next_id),
        "track_length_median_frames": float(np.median(track_len)) if track_len.size else 0.0,
        "track_length_mean_frames": float(track_len.mean()) if track_len.size else 0.0,
        "preset": preset,
        "vibration": vib.info(ims.calib.rate_hz) if vib is not None else None,
        "gyro_bias_request": kn.bias_request_json(bg_req),
        "accel_bias_request": kn.bias_request_json(ba_req),
        "gyro_bias_init_rad_s": ims.gt.bg[0].tolist(),
        "accel_bias_init_m_s2": ims.gt.ba[0].tolist(),
        "outliers": injector.info() if injector is not None else kn.no_outliers_info(),
        "track_landmark": list(map(int, tracker.track_landmark)),
        "landmarks": world.points.tolist(),
    }
    extras = {"uv_true": np.concatenate(obs_uv0).reshape(-1, 2), "landmark": np.concatenate(obs_lm),
              "t_true_ns": t_true, "n_visible": n_visible, "imu_t_true_ns": ims.imu.t_ns,
              "calib_true": calib_true, "world": world,
              "outlier_kind": (np.concatenate(obs_kind) if obs_kind else np.zeros(len(tracks), np.int8))}
    imgs = None
    if images:
        from .images import render_sequence
        imgs = render_sequence(rt, proj, world, t_route, exp_ns, frame_obs, exposure,
                               _rng(seed, "images"), line_time_s, progress=progress)
    return SimResult(seq=seq, truth=truth, images=imgs, landmarks=world.points, route=rt,
                     extras=extras)
