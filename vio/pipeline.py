"""`vio run` as a function: load a sequence (folder, bag or MCAP), apply the input-side
effect models (IMU burst back-dating, frame re-stamping), feed frames to the estimator,
write the run directory of shared/FORMATS.md (trajectory.tum, td.csv, summary.json, plus
cov-free extras: frames.csv with per-frame status and residuals.npz for `vio diagnose`).

It owns files and the frame loop; the estimation itself is vio.estimator.
"""
from __future__ import annotations

import json
from collections import deque
import sys
import zipfile
from array import array
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vio.configs.loader import load_config, merge as merge_config
from vio.errors import VioError
from vio.datasets.jsonout import jsonable
from vio.datasets.timefmt import td_words
from vio.datasets.source import load_source
from vio.datasets.types import Sequence
from vio.factors.camera import CameraModel
from vio.factors.imu import ImuBuffer


from .estimator import Estimator
from .initializer import Initialiser
from .observations import FrameObservations
from . import health, preprocess

RESIDUALS_PART = "residuals.part.f64"   # streamed residual rows, turned into residuals.npz at the end
COV_PART = "cov.part.f64"               # streamed (t, 6x6 pose covariance, 3x4 pose) rows, into cov.npz
MODEL_NAMES = ("time_offset", "exposure", "clock_drift", "imu_batch", "rolling_shutter",
               "frame_drops", "extrinsics", "clock_step")
THETA_MODELS = ("exposure", "clock_drift", "rolling_shutter")
FRONTENDS = ("tracks", "klt")
# the image part of the zero-velocity test needs this many tracks common to both frames
# (a median of fewer is no evidence of standstill)
STATIC_MIN_COMMON_TRACKS = 10
# [s] frames whose state instant is within this of the first or last IMU sample are skipped:
# the preintegration to them needs a sample on each side
IMU_EDGE_S = 1e-3
# a re-initialisation is carried by the IMU when its velocity matches within
# failure.propagation_tolerance_m_s + this x the new initialisation's velocity sigma
REANCHOR_SIGMAS = 3.0
# clock steps (vio.estimator.core.Estimator.apply_step): a snapshot of the estimator every
# this many frames, this many kept (2 s at 20 Hz: a step is found 3-5 frames after its onset
# when every frame is solved, up to 1.1 s after it when frames between keyframes are
# propagated - a 40 ms step on a 3.4 m/s slalom - and the snapshots must reach before it)
STEP_SNAPSHOT_EVERY = 4
STEP_SNAPSHOTS = 10
# a frame interval off the period by more than this x the period shows a step's onset
STEP_STAMP_JUMP = 0.25
# [s] the good states kept for a rewind span failure.rewind_s and this much more
HISTORY_EXTRA_S = 1.0
# keyframes marginalised per frame at most: the start window shrinks by one a frame, so a
# frame can end it with two too many
MAX_MARGINALISE_PER_FRAME = 2
# [s] a clock step's size is td this long after its detection (or at the end of the run)
CLOCK_STEP_SETTLE_S = 5.0
# [s] a retracted step is the td.csv step row nearest it within this (steps are two windows
# apart at least)
STEP_ROW_MATCH_S = 0.5


def _frame_observations(seq: Sequence, cam: CameraModel, frontend: str, cfg: dict, progress: bool,
                        tracks_out=None, debug_dir=None, debug_every=0):
    """Per frame: (track_ids, xy normalised, vel [1/s], row - H/2, raw uv)."""
    tracks = seq.tracks
    if frontend == "klt" or tracks is None:
        if not any(p is not None for p in seq.frames.paths):
            raise VioError("the sequence has neither cam0/tracks.csv nor images in cam0/data/")
        from .frontend import track_sequence
        tracks = track_sequence(seq, cfg["frontend"], progress=progress, debug_dir=debug_dir,
                                debug_every=debug_every,
                                tracks_csv=(Path(tracks_out) / "tracks.csv") if tracks_out is not None else None)
    ft = seq.frames.t_ns
    order = np.argsort(tracks.t_ns, kind="stable")
    tt = tracks.t_ns[order]
    fidx = np.searchsorted(ft, tt)
    ok = (fidx < ft.shape[0]) & (ft[np.minimum(fidx, ft.shape[0] - 1)] == tt)
    if not ok.all():
        seq.count("tracks.csv:observations_not_on_a_frame_dropped", int((~ok).sum()))
    order, fidx = order[ok], fidx[ok]
    ids = tracks.track_id[order]
    uv = tracks.uv[order]
    bounds = np.searchsorted(fidx, np.arange(ft.shape[0] + 1))
    obs = FrameObservations(ids, uv, bounds, (ft - ft[0]) * 1e-9, cam.undistort, cam.height)
    # the compact copy is all the run needs: the loaded tracks (32 bytes per observation)
    # are let go, so that resident memory does not grow with the recording's length
    seq.tracks = None
    return obs


def _return_freed_heap():
    """Hand the heap freed after loading back to the operating system. Why by hand: glibc
    keeps it (the CSV reader's line lists are many small blocks), so a 5-minute sequence
    stayed 60 MB above a 1-minute one for the whole run (measured: 208 -> 144 MB resident
    after malloc_trim, 143 -> 126 MB for 1 minute). No-op where there is no glibc."""
    import gc
    gc.collect()                    # the loader's garbage sits in reference cycles until then
    try:
        import ctypes
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _is_static(est, imu: ImuBuffer, t0: float, t1: float, obs_prev, obs_cur, cfg) -> bool:
    """Zero-velocity test over one frame interval (OpenVINS-style): the mean specific force
    must equal gravity seen through the current attitude and bias estimate (a norm test
    misses horizontal acceleration), the gyro must read its bias, the velocity estimate must
    be small (an IMU cannot tell constant velocity from standstill) and the features must not
    move more than the pixel noise explains."""
    sc = cfg["static"]
    # the IMU means span at least static.imu_window_s (ending at this frame): over one 50 ms
    # frame interval a rotor vibration (0.3 m/s^2 at 113 Hz) leaves 0.02-0.07 m/s^2 in the
    # mean, as much as the test allows, so a vibrating park flickered between static and not
    gy, ac = imu.window(min(t0, t1 - float(sc["imu_window_s"])), t1)
    n = gy.shape[0]
    if n < 2:
        return False
    _, pose, vel, bias = est.newest_state()
    f_expected = pose.rotation().unrotate(-est.gravity)
    acc_res = np.linalg.norm(ac.mean(0) - bias.accelerometer() - f_expected)
    gyr_res = np.linalg.norm(gy.mean(0) - bias.gyroscope())
    if acc_res > sc["accel_max_m_s2"] or gyr_res > sc["gyro_max_rad_s"]:
        return False
    # constant-velocity motion reads like standstill on an IMU: also require a slow estimate
    if np.linalg.norm(vel) > sc["max_velocity_m_s"]:
        return False
    common, ia, ib = np.intersect1d(obs_cur[0], obs_prev[0], return_indices=True)
    if common.size < STATIC_MIN_COMMON_TRACKS:
        return False
    disp = np.linalg.norm(obs_cur[4][ia] - obs_prev[4][ib], axis=1)
    return bool(np.median(disp) < sc["image_max_px"])


def _write_summary(out: Path, summary: dict):
    (out / "summary.json").write_text(json.dumps(jsonable(summary), indent=2, allow_nan=False))


def run_sequence(source, out_dir, config=None, progress: bool | None = None, **overrides) -> dict:
    """Run VIO on `source` and write the run directory. overrides: td_mode, td_init_ms,
    models (list of effect names), frontend ('tracks'|'klt', or a dict: the config's frontend
    section), window, any config section (a dict, merged with its keys checked)."""
    t_wall0 = time.perf_counter()
    t_cpu0 = time.process_time()
    cfg = load_config(config)                 # a dict is overlaid on the defaults too
    models = list(overrides.pop("models", None) or cfg["models"]["enabled"] or [])
    for m in models:
        if m not in MODEL_NAMES:
            raise VioError(f"unknown model {m!r}; known: {', '.join(MODEL_NAMES)}")
    td_mode = overrides.pop("td_mode", None) or cfg["td"]["mode"]
    if "time_offset" in models or "clock_step" in models:
        td_mode = "online"           # clock_step: td online, steps detected (td.detect_steps)
    if "clock_step" in models:
        cfg["td"]["detect_steps"] = True
    if td_mode not in ("fixed", "online"):
        raise VioError(f"td mode must be fixed or online, not {td_mode!r}")
    td_init_ms = overrides.pop("td_init_ms", None)
    td_init_from = "config" if td_init_ms is None else "argument"
    td_init_ms = cfg["td"]["init_ms"] if td_init_ms is None else td_init_ms
    frontend = overrides.pop("frontend", None) or "tracks"
    if isinstance(frontend, dict):       # the config section, not the choice of input
        merge_config(cfg["frontend"], frontend, "override frontend")
        frontend = "tracks"
    if frontend not in FRONTENDS:
        raise VioError(f"frontend must be one of {', '.join(FRONTENDS)}, not {frontend!r}")
    recording = overrides.pop("recording", None)
    write_tracks = bool(overrides.pop("write_tracks", False))
    debug_frames = int(overrides.pop("debug_frames", 0) or 0)
    for k, v in overrides.items():
        if k in cfg and isinstance(cfg[k], dict) and isinstance(v, dict):
            merge_config(cfg[k], v, f"override {k}")     # unknown keys refused here too
        elif v is not None:
            raise VioError(f"unknown override {k!r}")
    if progress is None:
        progress = bool(cfg["output"]["progress"])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    t_io0 = time.perf_counter()
    seq = load_source(source, recording=recording, progress=progress, ground_truth=False)
    if seq.imu is None:
        raise VioError(f"{source}: no IMU data")
    pre_report = {}
    if "imu_batch" in models:
        pre_report["imu_batch"] = preprocess.backdate_imu_bursts(seq, cfg["models"]["imu_batch_gap_ratio"])
    if "frame_drops" in models:
        pre_report["frame_drops"] = preprocess.restamp_frames(seq, cfg["models"]["frame_drops_gap_ratio"])
    preprocess.check_imu_monotonic(seq)
    if cfg["imu"]["remove_bad_samples"]:
        bad = preprocess.remove_bad_imu(seq, float(cfg["imu"]["spike_accel_m_s2"]),
                                        float(cfg["imu"]["spike_gyro_rad_s"]))
        if bad["saturated"] or bad["junk"]:
            print(f"vio run: imu0/data.csv: {bad['saturated']} saturated (an axis clipped at its "
                  f"full scale) and {bad['junk']} junk IMU samples removed; the gaps are bridged",
                  file=sys.stderr)
    preprocess.check_coverage(seq, source, frontend)
    calib_report = None
    if td_init_ms == "calib":
        from vio.calib.td_calib import initial_td_from_calib
        td_s, cres = initial_td_from_calib(seq)
        calib_report = {"td_s": td_s, "refused": bool(cres.refused), "reason": cres.reason}
        if td_s is None:
            print(f"vio run: calib-td refused ({cres.reason}); starting from td = 0", file=sys.stderr)
            td_s = 0.0
        td_init_ms = td_s * 1e3
        td_init_from = "calib"
    if td_init_from == "config" and getattr(seq, "td_prior_s", None) is not None:
        td_init_ms = float(seq.td_prior_s) * 1e3      # Kalibr timeshift_cam_imu
        td_init_from = "calibration (timeshift_cam_imu)"
    td_init_ms = float(td_init_ms)
    cam = CameraModel(seq.cam)
    obs = _frame_observations(seq, cam, frontend, cfg, progress, out if write_tracks else None,
                              out / "debug" if debug_frames else None, debug_frames)
    # the ground truth is for `vio eval`, not the run (~1.6 MB a minute at 200 Hz): a sequence
    # folder's is not read (ground_truth=False above), a bag's or TUM-VI's is dropped here
    seq.gt = None
    _return_freed_heap()            # (after the builder's locals, the loaded tracks, are gone)
    t_io = time.perf_counter() - t_io0

    t_ref_ns = int(seq.imu.t_ns[0])
    imu_t = (seq.imu.t_ns - t_ref_ns) * 1e-9
    imu = ImuBuffer(imu_t, seq.imu.gyro, seq.imu.accel, gap_periods=cfg["imu"]["gap_periods"])
    if len(imu.gaps):
        g = imu.gaps[:, 1] - imu.gaps[:, 0]
        seq.counters["imu0:gap_seconds"] = round(float(g.sum()), 4)
        worst = int(np.argmax(g))
        print(f"vio run: {len(g)} IMU gap(s), {g.sum():.2f} s in all (longest {g[worst]:.2f} s "
              f"at t = {imu.gaps[worst, 0]:.2f} s): bridged with the motion unknown there",
              file=sys.stderr)
    cam_t = (seq.frames.t_ns - t_ref_ns) * 1e-9
    exposure_s = (seq.frames.exposure_ns * 1e-9 if seq.frames.exposure_ns is not None
                  else np.zeros(cam_t.shape[0]))
    if "exposure" in models and seq.frames.exposure_ns is None:
        raise VioError("model 'exposure' needs cam0/exposure.csv, which this sequence does not have")
    theta_models = [m for m in THETA_MODELS if m in models]
    # kept landmarks only for sparse tracks (window.kept_landmarks_max_tracks)
    tpf = obs.tracks_per_frame()
    median_tracks = float(np.median(tpf[tpf > 0])) if (tpf > 0).any() else 0.0
    max_tracks = float(cfg["window"]["kept_landmarks_max_tracks"])
    if max_tracks > 0 and median_tracks > max_tracks:
        cfg["window"]["kept_landmarks"] = 0
    est = Estimator(cfg, imu, seq.imu_calib, seq.cam.T_BS, cam.focal, theta_models,
                    "extrinsics" in models, td_init_ms * 1e-3, td_mode,
                    t_drift_ref=float(cam_t[0]))

    n = cam_t.shape[0]
    initer = Initialiser(seq, obs, cam_t, t_ref_ns, cam.focal, cfg, td_init_ms * 1e-3,
                         search_td=td_mode == "online")
    st = _RunState(reinits=[], td_start=td_init_ms * 1e-3)

    def make_initer(td_s):
        # a re-initialisation keeps td (known by then): no search
        return Initialiser(seq, obs, cam_t, t_ref_ns, cam.focal, cfg, td_s, search_td=False)
    writer = _StreamWriter(out, t_ref_ns, est.theta_models)
    rows = writer.log
    est.residual_sink = writer.residuals
    bar = tqdm(total=n, desc="vio run", unit="frame", disable=not progress, leave=False)
    try:
        _frame_loop(st, est, initer, obs, cam_t, imu_t, imu, exposure_s, td_init_ms, cfg,
                    writer, bar, make_initer)
    except BaseException as exc:        # Ctrl-C, SIGTERM, any error: keep what was done
        bar.close()
        reason = ("interrupted" if isinstance(exc, KeyboardInterrupt)
                  else f"{type(exc).__name__}: {exc}")
        try:
            if st.init is not None:
                est.flush()
            writer.poses(est.finished_poses)
            writer.close()
            st.poses_out_of_order = writer.out_of_order
            if len(rows):
                _write_outputs(out, est, rows, t_ref_ns, cfg)
            else:
                for part in (RESIDUALS_PART, COV_PART):
                    (out / part).unlink(missing_ok=True)
            info = _RunInfo(source, seq, td_mode, models, td_init_ms, td_init_from, calib_report,
                            frontend, pre_report, cfg, t_wall0, t_cpu0, t_io, median_tracks)
            summary = _build_summary(info, est, initer, st, rows, cam_t, t_ref_ns)
            summary.update(complete=False, stopped_because=reason,
                           stopped_at_s=(float(cam_t[min(st.f, n - 1)] - cam_t[0]) if n else 0.0))
            _write_summary(out, summary)
        except Exception:               # the original error matters more than this one
            pass
        raise
    bar.close()
    if st.init is None:
        writer.close()
        for part in (RESIDUALS_PART, COV_PART):
            (out / part).unlink(missing_ok=True)
        raise VioError(initer.failure_message())
    est.flush()
    writer.poses(est.finished_poses)
    writer.close()
    st.poses_out_of_order = writer.out_of_order
    t_w0 = time.perf_counter()
    _write_outputs(out, est, rows, t_ref_ns, cfg)
    t_io += time.perf_counter() - t_w0
    info = _RunInfo(source, seq, td_mode, models, td_init_ms, td_init_from, calib_report, frontend,
                    pre_report, cfg, t_wall0, t_cpu0, t_io, median_tracks)
    summary = _build_summary(info, est, initer, st, rows, cam_t, t_ref_ns)
    summary["complete"] = True
    _write_summary(out, summary)
    if cfg["output"]["mcap"]:
        try:
            from .mcap_out import write_run_mcap
            write_run_mcap(out)
        except ImportError:
            pass
    return summary


@dataclass
class _RunState:
    """Where the frame loop is (read by the summary, also after an interruption)."""
    f: int = 0
    init: object = None              # the first initialisation (summary.json)
    cur: object = None               # the one the estimator runs on now (None: initialising)
    anchor: object = None            # after a failure: the last good state to re-anchor on
    last_anchor: object = None       # the anchor of the latest re-initialisation
    reinits: list = None
    td_start: float = 0.0
    vision_bad: int = 0              # consecutive frames with a reprojection RMS too high
    reinit_not_before: float = 0.0   # camera time before which no re-initialisation is tried
    frames_used: int = 0
    skipped: int = 0
    poses_out_of_order: int = 0


@dataclass
class _RunInfo:
    source: object
    seq: Sequence
    td_mode: str
    models: list
    td_init_ms: float
    td_init_from: str
    calib_report: dict | None
    frontend: str
    pre_report: dict
    cfg: dict
    t_wall0: float
    t_cpu0: float
    t_io: float
    median_tracks: float = 0.0       # tracks per frame (window.kept_landmarks_max_tracks)


class _RunLog:
    """What the run keeps of each frame's StepResult: time, td, sigma and status as compact
    arrays (25 bytes a frame), and the newest result whole (the summary's final td and
    theta). Per-frame covariances and theta rows go to disk as the run goes (_StreamWriter)."""
    STATUSES = ("estimating", "held", "fixed", "step")

    def __init__(self):
        self.t = array("d")
        self.td = array("d")
        self.sigma = array("d")
        self.status = array("b")
        self.last = None

    def add(self, r):
        self.t.append(r.t_state)
        self.td.append(r.td)
        self.sigma.append(r.sigma)
        self.status.append(self.STATUSES.index(r.status) if r.status in self.STATUSES else -1)
        self.last = r

    def __len__(self) -> int:
        return len(self.t)

    def counts(self) -> dict:
        st = np.frombuffer(self.status, np.int8) if len(self) else np.zeros(0, np.int8)
        return {name: int(np.sum(st == k)) for k, name in enumerate(self.STATUSES)}


class _StreamWriter:
    """trajectory.tum, td.csv (and theta.csv with more than one time parameter) written as the
    run goes (flushed every FLUSH_EVERY rows), so an interrupted run keeps them; the pose
    covariances and the final residuals streamed to raw part files that _write_outputs turns
    into cov.npz and residuals.npz. Poses arrive in time order: a keyframe when it leaves the
    window, then the dropped frames that hang on it; they are written and let go."""
    FLUSH_EVERY = 20

    def __init__(self, out: Path, t_ref_ns: int, theta_models=()):
        self.t_ref_ns = int(t_ref_ns)
        self.log = _RunLog()
        self.traj = open(out / "trajectory.tum", "w")
        self.traj.write("# timestamp tx ty tz qx qy qz qw  (body in world, IMU clock, s)\n")
        self.td = open(out / "td.csv", "w")
        self.td.write("#t [s],td [s],sigma [s],excitation,status\n")
        self.theta = None
        if len(theta_models) > 1:
            self.theta = open(out / "theta.csv", "w")
            self.theta.write("#t [s]," + ",".join(f"{m},{m}_sigma" for m in theta_models)
                             + ",status\n")
        self.res = open(out / RESIDUALS_PART, "wb")
        self.cov = open(out / COV_PART, "wb")
        self.n_rows = 0
        self.t_last = -np.inf
        self.out_of_order = 0
        self._files = [f for f in (self.traj, self.td, self.theta, self.res, self.cov) if f]
        # what the last `hold` frames produced is held back (frame number, writer, payload):
        # a clock step rolls the window back a few frames (rollback), and what those frames
        # wrote is then written again, not twice
        self.hold = 0
        self.frame = 0
        self._held: list = []

    def next_frame(self):
        """A new frame begins: what is older than `hold` frames is written out."""
        self.frame += 1
        keep = self.frame - self.hold
        n = 0
        while n < len(self._held) and self._held[n][0] < keep:
            n += 1
        for _, fn, arg in self._held[:n]:
            fn(arg)
        del self._held[:n]

    def rollback(self, frame: int):
        """Forget what frames from `frame` on produced (they are run again)."""
        if frame < self.frame - self.hold:
            raise RuntimeError("rollback beyond the writer's hold")
        self._held = [h for h in self._held if h[0] < frame]
        self.frame = frame

    def _put(self, fn, arg):
        if self.hold:
            self._held.append((self.frame, fn, arg))
        else:
            fn(arg)

    def poses(self, finished: list):
        """Write the poses in `finished` (t_state, Pose3) and empty it."""
        if finished:
            self._put(self._poses, list(finished))
        finished.clear()

    def _poses(self, finished: list):
        for t, P in finished:
            if t <= self.t_last:
                # a pose finalised after td moved far (a re-cut) can fall behind one already
                # written: TUM needs increasing stamps, so it is left out, and counted
                self.out_of_order += 1
                continue
            self.t_last = t
            q = P.rotation().toQuaternion()
            tr = P.translation()
            ts = (self.t_ref_ns + t * 1e9) * 1e-9
            self.traj.write(f"{ts:.9f} {tr[0]:.9f} {tr[1]:.9f} {tr[2]:.9f} {q.x():.9f} "
                            f"{q.y():.9f} {q.z():.9f} {q.w():.9f}\n")

    def td_row(self, r):
        self._put(self._td_row, r)

    def _td_row(self, r):
        self.log.add(r)
        ts = (self.t_ref_ns + r.t_state * 1e9) * 1e-9
        self.td.write(f"{ts:.9f},{r.td:.9e},{r.sigma:.9e},{r.excitation:.6g},{r.status}\n")
        if self.theta is not None:
            vals = ",".join(f"{v:.9e},{s:.9e}" for v, s in zip(r.theta, r.theta_sigma))
            self.theta.write(f"{ts:.9f},{vals},{r.status}\n")
        if r.pose_cov is not None:
            np.r_[r.t_state, np.asarray(r.pose_cov, np.float64).ravel(),
                  np.asarray(r.pose, np.float64)[:3].ravel()].tofile(self.cov)
        self.n_rows += 1
        if self.n_rows % self.FLUSH_EVERY == 0:
            for fh in (self.traj, self.td, self.theta):
                if fh is not None:
                    fh.flush()

    def residuals(self, rows: np.ndarray):
        """Final residual rows (10 float64 each) streamed to disk: memory stays flat in run
        length (300 s of a 150-track slalom are ~0.9 M rows, 72 MB)."""
        self._put(self._residuals, rows)

    def _residuals(self, rows: np.ndarray):
        np.ascontiguousarray(rows, dtype=np.float64).tofile(self.res)

    def close(self):
        """Write what is held and close (also after an interruption: nothing done is lost)."""
        held, self._held = self._held, []
        for _, fn, arg in held:
            fn(arg)
        for fh in self._files:
            if not fh.closed:
                fh.close()


def _frame_loop(st, est, initer, obs, cam_t, imu_t, imu, exposure_s, td_init_ms, cfg,
                writer, bar, make_initer=None):
    """Feed the frames to the initialiser until it succeeds, then to the estimator. After each
    frame the state is checked (vio.health); on a failure the estimator restarts, a fresh
    initialiser (make_initer(td_s)) starts at the next frame and its result is re-anchored on
    the last good state, IMU-propagated, so the trajectory keeps its frame."""
    n = cam_t.shape[0]
    t_ref_ns = writer.t_ref_ns
    prev_obs = None
    fc = cfg["failure"]
    active = initer                  # the initialiser in charge (a fresh one after a failure)
    history: list = []               # GoodState of the last failure.rewind_s + HISTORY_EXTRA_S

    def step_done(res):
        st.frames_used += 1
        writer.td_row(res)
        writer.poses(est.finished_poses)

    # clock steps are applied at their onset on a state from before it (Estimator.apply_step):
    # a snapshot every STEP_SNAPSHOT_EVERY frames, the last STEP_SNAPSHOTS kept, and the
    # writer holds back what the frames since the oldest one produced
    rollback = est.td_mode == "online" and bool(cfg["td"]["detect_steps"])
    est.rollback_steps = rollback
    snaps: deque = deque(maxlen=STEP_SNAPSHOTS)
    writer.hold = STEP_SNAPSHOTS * STEP_SNAPSHOT_EVERY + 2 if rollback else 0
    pending = None                   # (frame index of the onset, onset t_cam, step record)

    while st.f < n:
        f = st.f
        init = st.cur
        if init is None:
            bar.update(1)
        tid, xy, vel, row_c, uv = obs[f]
        t_state_guess = cam_t[f] + td_init_ms * 1e-3
        if t_state_guess <= imu_t[0] + IMU_EDGE_S or t_state_guess >= imu_t[-1] - IMU_EDGE_S:
            if init is None or f > init.decided_frame:
                st.skipped += 1
            st.f += 1
            continue
        if init is None:
            if st.reinits and cam_t[f] < st.reinit_not_before:
                st.f += 1                  # let what broke the estimate pass first
                continue
            try:
                init = active.step(f)      # raises VioError after init.give_up_after_s
            except VioError as e:
                if active is initer:
                    raise
                raise VioError(f"after the failure at t = {st.reinits[-1]['t_s']:.2f} s the "
                               f"re-initialisation failed: {e}") from None
            if init is None:
                st.f += 1
                continue
            st.cur = init
            if st.init is None:
                st.init = init
            # start at the first frame of the data the initialisation used; frames between
            # it and the decision frame are fed again below, now with a state
            s = init.start_frame
            if init.td_shift_s:
                est.set_td(float(est.theta()[0]) + init.td_shift_s)
            kf = est.make_keyframe(cam_t[s], exposure_s[s], *obs[s][:3], obs[s][3])
            R_wb, p_wb, v_w, lms = init.R_wb, init.p_wb, init.v_w, init.landmarks
            if st.anchor is not None:
                # a re-initialisation: its own yaw and origin, put onto the old trajectory
                tol = (float(fc["propagation_tolerance_m_s"])
                       + REANCHOR_SIGMAS * float(init.velocity_sigma or 0.0))
                R_a, t_a, how = health.reanchor(st.anchor, imu, est.params, kf.t_state,
                                                R_wb, p_wb, v_w, tol)
                R_wb, p_wb, v_w = R_a @ R_wb, R_a @ p_wb + t_a, R_a @ v_w
                lms = {k: R_a @ np.asarray(P, float) + t_a for k, P in lms.items()}
                st.reinits[-1].update(kind=init.kind, resumed_at_s=float(kf.t_state),
                                      blind_s=float(kf.t_state - st.anchor.t_state),
                                      propagated=how)
                st.anchor = None
            est.initialise(kf, R_wb, p_wb, v_w, init.bg, init.ba,
                           moving=init.kind == "motion", velocity_sigma=init.velocity_sigma)
            if cfg["init"]["seed_landmarks"]:
                est.seed_landmarks(lms)
            prev_obs = obs[s]
            step_done(est.optimise())
            st.f = s + 1
            continue
        if f > init.decided_frame:
            bar.update(1)
        writer.next_frame()
        if pending is not None and f == pending[0]:
            est.apply_step(pending[1], pending[2])
            pending = None
            snaps.clear()
        elif rollback and f % STEP_SNAPSHOT_EVERY == 0:
            snaps.append((f, est.snapshot(), writer.frame, list(history), prev_obs, st.vision_bad,
                          st.frames_used))
        kf = est.make_keyframe(cam_t[f], exposure_s[f], tid, xy, vel, row_c)
        static = _is_static(est, imu, est.newest_state()[0].t_state, kf.t_state, prev_obs, obs[f], cfg)
        est.add_keyframe(kf, static)
        est.select_keyframe()
        prev_obs = obs[f]
        res = est.optimise()
        if est.found_step is not None:
            onset, step = est.found_step
            est.found_step = None
            f_on = _step_onset_frame(cam_t, step)
            back = [sn for sn in snaps if sn[0] <= f_on] if f_on is not None else []
            if back:
                # the frames since the onset bent the window before the step was found: back
                # to a state from before it, the step applied at its onset, the frames again
                f_s, snap, mark, hist, prev_obs, st.vision_bad, st.frames_used = back[-1]
                est.restore(snap)
                writer.rollback(mark)
                history[:] = hist
                bar.update(-sum(1 for g in range(f_s, f + 1) if g > init.decided_frame))
                snaps.clear()
                step["onset_t_cam_s"] = float(cam_t[f_on])
                pending = (f_on, float(cam_t[f_on]), step)
                st.f = f_s
                continue
            est.apply_step(onset, step, where_found=True)   # no state from before it
            res.status = "step"
        now = health.newest_state(est)
        v_lim = float(fc["max_vision_rms"])
        st.vision_bad = st.vision_bad + 1 if v_lim > 0 and res.vision_rms > v_lim else 0
        why = (health.failure_reason(now, history[-1] if history else None, st.td_start, fc,
                                     st.vision_bad)
               if fc["enabled"] and make_initer is not None else None)
        if why is not None:
            if len(st.reinits) >= int(fc["max_reinits"]):
                raise VioError(f"the estimate failed again at t = {now.t_state:.2f} s ({why}) "
                               f"after {len(st.reinits)} re-initialisations; giving up "
                               f"(failure.max_reinits)")
            # the last state from at least failure.rewind_s before: a divergence builds up
            # over several frames before a check fires
            older = [g for g in history if g.t_state <= now.t_state - float(fc["rewind_s"])]
            # none that old since the last re-initialisation: the previous anchor, carried
            # further (the short run since is not trusted either)
            good = older[-1] if older else st.last_anchor
            st.reinits.append({"t_s": float(now.t_state), "reason": why,
                               "anchored_at_s": None if good is None else float(good.t_state)})
            # a clock step found after the anchor was found in the estimate now thrown away:
            # a diverging estimate (saturated IMU) shifts its residuals along the image
            # velocity as a time offset would (measured: a false +71 ms step 0.23 s before
            # the failure check fired), so it is not reported as a step
            t_bad = float(good.t_state) if good is not None else now.t_state - float(fc["rewind_s"])
            est.retract_steps_since(t_bad, now.t_state, why)
            print(f"vio run: the estimate failed at t = {now.t_state:.2f} s ({why}); "
                  f"re-initialising", file=sys.stderr)
            td_good = good.td if good is not None else est.last_good_td
            est.restart(td_good)
            snaps.clear()                # states of the estimate thrown away
            pending = None
            st.anchor, st.last_anchor, st.cur = good, good, None
            active = make_initer(td_good)
            history.clear()
            st.vision_bad = 0
            st.reinit_not_before = cam_t[f] + float(fc["reinit_delay_s"])
            st.f += 1
            continue
        history.append(now)
        while history and history[0].t_state < now.t_state - float(fc["rewind_s"]) - HISTORY_EXTRA_S:
            history.pop(0)
        for _ in range(MAX_MARGINALISE_PER_FRAME):
            if est.window_full():
                est.marginalise_oldest()
        step_done(res)
        st.f += 1


def _step_onset_frame(cam_t: np.ndarray, step: dict):
    """Index of the first frame after a clock step found by the estimator (None: not a frame
    of cam_t). The step test puts the onset at a window keyframe; frames dropped (no
    keyframe) between it and the keyframe before can be on either side of the step. Where the
    stamps show it - an interval longer than the frame period for a step to later stamps (td
    falls), shorter for one to earlier stamps, by more than STEP_STAMP_JUMP x the period - the
    onset is the frame after that interval: on a 3.4 m/s slalom a first post-step frame
    taken as pre-step kept its 40 ms error in the window (ATE 2.2x the clean run, 1.0x so)."""
    f_on = int(np.searchsorted(cam_t, step["onset_t_cam_s"] - 1e-9))
    if f_on >= cam_t.shape[0] or abs(cam_t[f_on] - step["onset_t_cam_s"]) > 1e-6:
        return None
    lo = int(np.searchsorted(cam_t, step.get("pre_t_cam_s", step["onset_t_cam_s"]) + 1e-9))
    if lo < 1 or lo >= f_on or cam_t.shape[0] < 3:
        return f_on
    period = float(np.median(np.diff(cam_t)))
    later = -np.sign(step["innovation_s"])          # td falls: camera stamps later, longer interval
    dev = later * (np.diff(cam_t[lo - 1:f_on + 1]) - period)
    g = int(np.argmax(dev))
    return lo + g if dev[g] > STEP_STAMP_JUMP * period else f_on


def _clock_steps(steps: list, log: _RunLog, t_ref_ns: int,
                 settle_s: float = CLOCK_STEP_SETTLE_S) -> list:
    """Detected clock steps for summary.json: time (IMU clock, s), size (td settle_s after
    the detection, or at the end of the run if sooner, minus td before the step's first
    frames) and its sigma."""
    out = []
    if not len(log):
        return out
    t = np.frombuffer(log.t, np.float64)
    t_ref = t_ref_ns * 1e-9
    for sp in steps:
        if "retracted" in sp:
            continue
        i0 = max(int(np.searchsorted(t, sp["t_s"])) - 1, 0)
        i1 = min(int(np.searchsorted(t, sp["t_s"] + settle_s)), len(log) - 1)
        # from the td the pre-step frames were frozen at (the frames straddling the step
        # had pulled the window's td by then: -11.5 -> -6.5 ms before a -40 ms step)
        a, b = sp.get("td_before_s", log.td[i0]), log.td[i1]
        out.append({"t_s": t_ref + sp["t_s"], "onset_t_cam_s": t_ref + sp["onset_t_cam_s"],
                    "size_s": b - a,
                    "sigma_s": float(np.hypot(log.sigma[i0], log.sigma[i1])),
                    "innovation_s": sp["innovation_s"], "window_sigma_s": sp["window_sigma_s"],
                    "size_words": f"td moved {1e3 * (b - a):+.2f} ms "
                                  f"(camera stamps {'later' if b < a else 'earlier'})"})
    return out


def _build_summary(info: _RunInfo, est, initer, st: _RunState, rows: _RunLog, cam_t,
                   t_ref_ns: int) -> dict:
    seq, cfg, init = info.seq, info.cfg, st.init
    n = cam_t.shape[0]
    wall = time.perf_counter() - info.t_wall0
    cpu = time.process_time() - info.t_cpu0
    # the span actually processed (all of it when complete)
    last_f = min(st.f, n - 1) if n else 0
    duration = float(cam_t[last_f] - cam_t[0]) if n > 1 else 0.0
    counters = dict(seq.counters)
    counters.update({k: v for k, v in est.counters.__dict__.items()})
    counters["frames_skipped_outside_imu"] = st.skipped
    counters["poses_left_out_out_of_order"] = st.poses_out_of_order
    counters["reinitialisations"] = len(st.reinits or [])
    if init is not None:
        counters["frames_before_init"] = int(init.start_frame - initer.first)
    theta = est.theta()
    if len(rows):
        last = rows.last
        td, sig, th, th_sig = last.td, last.sigma, last.theta, last.theta_sigma
    else:
        td, sig, th, th_sig = float(theta[0]), None, theta, [None] * len(theta)
    summary = {
        "sequence": str(Path(info.source).resolve()),
        "td_mode": info.td_mode,
        "models": info.models,
        "td_init_s": info.td_init_ms * 1e-3,
        "td_init_from": info.td_init_from,
        "calib_td": info.calib_report,
        "td_final_s": td,
        "td_sigma_s": sig,
        "td_final_words": td_words(td, sig) if sig is not None else td_words(td),
        "td_last_good_s": est.last_good_td,
        "theta": {name: {"value": float(v), "sigma": (None if s is None else float(s))}
                  for name, v, s in zip(est.theta_models, th, th_sig)},
        "frames": st.frames_used,
        "duration_s": duration,
        "wall_time_s": wall,
        "realtime_factor": duration / wall if wall > 0 else None,
        "cpu_time_s": cpu,
        "realtime_per_cpu_s": duration / max(cpu, 1e-9),
        "initialisation": init.kind if init is not None else None,
        "init_time_s": (float(cam_t[init.start_frame] - cam_t[initer.first])
                        if init is not None else None),
        "init_decided_at_s": (float(cam_t[init.decided_frame] - cam_t[initer.first])
                              if init is not None else None),
        "init_details": dict(init.details if init is not None else {}, **initer.summary()),
        "frontend": info.frontend,
        "status_counts": rows.counts(),
        "start_window_s": est.start_window_s,
        "clock_steps": _clock_steps(est.steps, rows, t_ref_ns),
        "clock_steps_retracted": [{"t_s": t_ref_ns * 1e-9 + sp["t_s"], "why": sp["retracted"]}
                                  for sp in est.steps if "retracted" in sp],
        # failures of the estimate (vio.health) and where the run re-initialised (IMU clock,
        # seconds from the first IMU sample, like td.csv's rows minus the stamp reference)
        "reinitialisations": list(st.reinits or []),
        "stage_times_s": dict(est.times.as_dict(), io=round(info.t_io, 4)),
        "counters": counters,
        "preprocess": info.pre_report,
        "window": cfg["window"]["size"],
        "kept_landmarks": cfg["window"]["kept_landmarks"],          # as used (see median_tracks_per_frame)
        "median_tracks_per_frame": info.median_tracks,
    }
    if "clock_drift" in est.theta_models and len(rows):
        k = est.theta_models.index("clock_drift")
        summary["clock_drift_ppm"] = {"value": float(th[k] * 1e6), "sigma": float(th_sig[k] * 1e6)}
    if est.ext:
        summary["extrinsics"] = {"T_BS_estimated": est.T_bc().matrix().tolist(),
                                 "T_BS_written": np.asarray(seq.cam.T_BS).tolist(),
                                 # marginal sigma of the correction, GTSAM tangent order [rot (rad), trans (m)]
                                 "sigma_rot_trans": None if est.ext_sigma is None else est.ext_sigma.tolist()}
    return summary


def _write_outputs(out: Path, est, rows: _RunLog, t_ref_ns, cfg):
    """The outputs written at the end from the streamed part files (trajectory.tum, td.csv
    and theta.csv are streamed whole)."""
    part = out / COV_PART
    if part.exists() and part.stat().st_size:
        C = np.fromfile(part, np.float64).reshape(-1, 49)
        # pose: the newest keyframe's estimate at that frame (world from body, top 3 rows of
        # the 4x4), the one pose_cov is the covariance of - trajectory.tum has the final,
        # window-refined poses instead (consistency, bench/nees_bench.py)
        np.savez_compressed(out / "cov.npz", t_s=t_ref_ns * 1e-9 + C[:, 0],
                            pose_cov=C[:, 1:37].reshape(-1, 6, 6), order="rot_trans", frame="body",
                            pose=C[:, 37:].reshape(-1, 3, 4))
        del C
    part.unlink(missing_ok=True)
    part = out / RESIDUALS_PART
    scalars = {"focal_px": est.focal, "pixel_sigma_px": cfg["vision"]["pixel_sigma_px"]}
    if part.exists() and part.stat().st_size:
        _residuals_npz_from_part(part, out / "residuals.npz", t_ref_ns * 1e-9, scalars)
    elif est.residual_log:
        R = np.concatenate(est.residual_log)
        np.savez_compressed(out / "residuals.npz", **{k: f(R, t_ref_ns * 1e-9)
                                                      for k, (_, _, f) in RESIDUAL_COLUMNS.items()},
                            **scalars)
    part.unlink(missing_ok=True)
    _unmark_retracted_steps(out, est, t_ref_ns)


def _unmark_retracted_steps(out: Path, est, t_ref_ns: int):
    """td.csv (and theta.csv) are streamed, so a clock step retracted later (found in an
    estimate that then failed, see _frame_loop) is still a `step` row: that row becomes the
    `estimating` row it was (the step re-opened td, which was being estimated), so the td plot
    and `vio diagnose` do not mark it. summary.json's clock_steps_retracted says why."""
    t_bad = [t_ref_ns * 1e-9 + sp["t_s"] for sp in est.steps if "retracted" in sp]
    if not t_bad:
        return
    for name in ("td.csv", "theta.csv"):
        path = out / name
        if not path.exists():
            continue
        lines = path.read_text().splitlines(keepends=True)
        rows = [i for i, line in enumerate(lines)
                if not line.startswith("#") and line.rstrip().endswith(",step")]
        t_row = np.array([float(lines[i].split(",", 1)[0]) for i in rows])
        for tb in t_bad:
            # the row's stamp is t_cam + td after the step, the step's before it: the nearest
            # step row (steps are 2 windows apart at least)
            if len(rows) and np.min(np.abs(t_row - tb)) < STEP_ROW_MATCH_S:
                i = rows[int(np.argmin(np.abs(t_row - tb)))]
                lines[i] = lines[i].rstrip()[:-len("step")] + "estimating\n"
        tmp = path.with_suffix(".tmp")
        tmp.write_text("".join(lines))
        tmp.replace(path)


# residuals.npz: name -> (dtype, shape after the row count, from the (n, 10) rows and t_ref_s)
RESIDUAL_COLUMNS = {
    "t_cam_s": (np.float64, (), lambda R, t0: t0 + R[:, 0]),
    "track_id": (np.int64, (), lambda R, t0: R[:, 1].astype(np.int64)),
    "row_minus_half_px": (np.float64, (), lambda R, t0: R[:, 2]),
    "xy": (np.float64, (2,), lambda R, t0: R[:, 3:5]),
    "vel_xy": (np.float64, (2,), lambda R, t0: R[:, 5:7]),
    "residual_xy": (np.float64, (2,), lambda R, t0: R[:, 7:9]),
    "depth_m": (np.float64, (), lambda R, t0: R[:, 9]),
}


# residuals.npz columns written without deflate (float noise: see _residuals_npz_from_part)
RESIDUAL_STORED = ("xy", "vel_xy", "residual_xy", "depth_m")


def _residuals_npz_from_part(part: Path, dest: Path, t_ref_s: float, scalars: dict,
                             block_rows: int = 1 << 16):
    """residuals.npz (what np.savez_compressed writes, read by np.load) from the streamed part
    file, one array at a time and a block of rows at a time. Why by hand: savez_compressed
    needs every array whole in memory, and a memory map of the part file counts as resident
    while it is read: a 5-minute run peaked 190 MB above its running size writing it."""
    n = part.stat().st_size // (10 * 8)
    # (deflate level 1 for the stamps, ids and rows, 2.6-59 % of their size; the pixel,
    # velocity, residual and depth columns are float noise, 94-96 % deflated for 0.7 of the
    # 1.06 CPU-s that deflating everything took on a 170 s run: those are stored, 23.6 MB
    # instead of 22.7 of 30.6; np.load reads either)
    with zipfile.ZipFile(dest, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1, allowZip64=True) as zf:
        for name, (dtype, tail, f) in RESIDUAL_COLUMNS.items():
            # (the archive's compression applies to each entry opened by name)
            zf.compression = zipfile.ZIP_STORED if name in RESIDUAL_STORED else zipfile.ZIP_DEFLATED
            with zf.open(name + ".npy", "w", force_zip64=True) as fh, open(part, "rb") as src:
                np.lib.format.write_array_header_1_0(
                    fh, {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)),
                         "fortran_order": False, "shape": (int(n),) + tail})
                while True:
                    blk = np.fromfile(src, np.float64, count=block_rows * 10)
                    if blk.size == 0:
                        break
                    fh.write(np.ascontiguousarray(f(blk.reshape(-1, 10), t_ref_s), dtype).tobytes())
        zf.compression = zipfile.ZIP_DEFLATED
        for name, v in scalars.items():
            with zf.open(name + ".npy", "w") as fh:
                np.lib.format.write_array(fh, np.asarray(v))
