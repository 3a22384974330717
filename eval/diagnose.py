"""`vio diagnose RUN`: which timing (or geometric) effect is this run's model missing?

For every effect of shared/FORMATS.md one discriminating measurement, ranked by confidence,
printed as a report and written to RUN/diagnosis.json with one PNG of its evidence per
finding in RUN/diagnosis/ and ``fix``, the exact `vio run` command line that adds the missing
model (null when the run already has it):

  imu_batch        the IMU stamp-difference histogram of the input (bimodal at 0 and at the
                   burst period = burst stamping)
  frame_drops      camera stamps against the sensor frame counter (cam0/sequence.csv): counter
                   gaps the stamps do not show; without a counter, td steps of a frame period
  exposure         k of td = td0 + k * exposure, with its sigma            } estimated by the
  clock_drift      the td drift rate (ppm)                                 } probe run (below)
  rolling_shutter  the line time                                           }
  extrinsics       the camera-IMU rotation / lever-arm correction          }
  time_offset      (td fixed runs) td online against the fixed value, and the run's
                   error-vs-speed slope

Why probe runs: measured on simulated sequences, the run's own outputs do not carry these
effects. The td random walk (0.05 ms/sqrt(s)) is too stiff for td.csv to follow an exposure-
or drift-driven td (k came out -0.05 for a true +0.5; -170 ppm for a true -500 ppm), and the
per-frame poses and landmarks absorb >98 % of a rolling shutter or td error from the
reprojection residuals (a 30 us line time left 0.4 us in residuals.npz). So the diagnosis
re-runs the estimator on the same sequence, sequentially and conditionally: once with td
online and the user's own models (RUN/diagnosis/probe_td/, unless the run is that already),
and once per continuous effect the run does not model, with that one parameter added
(RUN/diagnosis/probe_<effect>/; each reused while newer than the run). One at a time, because
switching every model on at once spreads the information over all of them (td's sigma 1 ms
where td alone gets 0.1 ms on a 1.2 m/s figure-8). The timing probes (exposure, drift, line
time) keep up to 40 long tracks' points as states (KEPT_PROBES below). Each parameter is scored by how far it is
from its no-model value in its own sigma AND by how much it moves td (vio.eval.diagnose_checks),
and gets a verdict with honest power: present (size +- sigma), absent (with the smallest size
this data would have detected) or not testable here (and what motion or duration would make
it testable). The run's own numbers (td against exposure and time, residuals against image
row, the residual pattern over the image, error against speed) are reported beside them as
the checkable evidence. ``--no-probe`` keeps to the run's own files (input-side checks and,
for td-fixed runs, error against speed).

Sign convention: t_imu = t_cam + td (camera stamps 12 ms late => td = -12 ms).
This module reads files, calls the checks and writes results; it does not change the run.
"""
from __future__ import annotations

import json
import math
import shlex
from pathlib import Path

import numpy as np

from vio import mcap_out
from vio.datasets.source import load_source
from vio.errors import VioError
from vio.datasets.jsonout import jsonable
from vio.datasets.timefmt import td_words
from vio.eval import diagnose_checks as C
from vio.eval.report import read_json as _json, write_report

EFFECTS = ("time_offset", "exposure", "clock_drift", "imu_batch", "rolling_shutter", "frame_drops", "extrinsics",
           "clock_step")
PROBE_MODELS = ("exposure", "clock_drift", "rolling_shutter", "extrinsics")
# The probes of the timing parameters (not extrinsics) keep up to this many long tracks'
# points as states (window.kept_landmarks, whatever the track count: the user's runs keep
# them only for sparse tracks, window.kept_landmarks_max_tracks): a probe measures
# one parameter, and on gentle motion most of the timing information is in the identity of
# tracks that outlive the window (a 1.2 m/s, 60 s figure-8 with an 80 ppm drift: -73 +- 25
# ppm, 2.9 sigma, with the default window; -80 +- 18 ppm, 4.4 sigma, with 40 kept points).
# What kept points cost - more yaw drift over minutes without first-estimate Jacobians - is
# a trajectory cost, not a parameter's. Such a probe is not the fix command's run (its
# estimator is configured differently), so its fix is run as printed.
KEPT_PROBES = ("exposure", "clock_drift", "rolling_shutter")
PROBE_KEPT_LANDMARKS = 40
INPUT_MODELS = ("imu_batch", "frame_drops")
DIAG_DIR = "diagnosis"
PROBE_PREFIX = "probe_"
CLEAN_THRESHOLD = 0.5


# ------------------------------------------------------------------ small readers
def read_theta_csv(path: Path) -> dict | None:
    """RUN/theta.csv ('#t [s],name,name_sigma,...,status') -> {t_s, name, name_sigma, ..., status}."""
    if not path.is_file():
        return None
    lines = path.read_text().splitlines()
    head = [h.strip() for h in lines[0].lstrip("#").split(",")]
    rows = [ln.split(",") for ln in lines[1:] if ln.strip() and not ln.startswith("#")]
    if not rows:
        return None
    out = {"t_s": np.array([float(r[0]) for r in rows])}
    for j, name in enumerate(head[1:-1], start=1):
        out[name] = np.array([float(r[j]) for r in rows])
    out["status"] = np.array([r[-1].strip() for r in rows], dtype=object)
    return out


def _theta(summary: dict | None, name: str):
    th = (summary or {}).get("theta", {}).get(name)
    if not th:
        return None, None
    return float(th["value"]), float(th["sigma"])


def fix_command(sequence: str, run_dir: Path, models: list, effect: str) -> str:
    """`vio run SEQ --out RUN_<effect> --td online --model ...`: the run's own models plus
    the missing one (time_offset adds --td online only)."""
    new = list(models) + ([effect] if effect not in ("time_offset", "clock_step") and effect not in models
                          else [])
    parts = ["vio", "run", str(sequence), "--out", f"{Path(run_dir).resolve()}_{effect}", "--td", "online"]
    for m in new:
        parts += ["--model", m]
    return " ".join(shlex.quote(p) for p in parts)


# ------------------------------------------------------------------ evaluation (optional)
def _error_vs_speed(run_dir: Path, seq) -> tuple[dict | None, tuple | None]:
    """(fit, (speeds, errors)) from RUN/eval.json when it is newer than the trajectory,
    otherwise computed with vio.eval.metrics against the sequence's ground truth (nothing
    written); (None, None) without ground truth."""
    traj = run_dir / "trajectory.tum"
    ej = run_dir / "eval.json"
    if ej.is_file() and traj.is_file() and ej.stat().st_mtime >= traj.stat().st_mtime:
        d = _json(ej) or {}
        evs = d.get("error_vs_speed")
        if evs:
            seg = evs.get("segments") or {}
            return evs, ((seg.get("speed_mps"), seg.get("error_m")) if seg.get("speed_mps") else None)
    if seq is None or seq.gt is None or not traj.is_file():
        return None, None
    from vio.eval import metrics as M
    from vio.eval.tum import read_tum
    try:
        ev = M.evaluate(read_tum(traj), M.poses_from_groundtruth(seq.gt))
    except VioError:
        return None, None
    return ev.error_vs_speed, (ev.segments.speed_mps.tolist(), ev.segments.error_m.tolist())


# ------------------------------------------------------------------ the probe run
def probe_plan(run_models: list, td_mode: str, seq, burst: dict, drops: dict) -> dict:
    """The probe runs of a sequential, conditional diagnosis: {key: models}, each with td online.

    'td' is the user's model with td online (the run's models plus the input-side models whose
    input check fires: a probe on burst-stamped IMU or counter-shifted frames would otherwise
    fail for the wrong reason); it tests time_offset and clock_step for a td-fixed run and is
    left out when the run itself is that model. Each continuous effect the run does not model
    gets its own probe: the 'td' models plus that one effect (exposure only when exposure.csv
    varies), so each parameter is tested against the model the user has now, not against all
    the others at once (which spreads the information over all of them)."""
    base = list(run_models)
    if burst.get("confidence", 0) > CLEAN_THRESHOLD and "imu_batch" not in base:
        base.append("imu_batch")
    if drops.get("confidence", 0) > CLEAN_THRESHOLD and drops.get("has_counter") and "frame_drops" not in base:
        base.append("frame_drops")
    plan = {}
    if not (td_mode == "online" and base == list(run_models)):
        plan["td"] = base
    has_exp = seq.frames.exposure_ns is not None and np.ptp(seq.frames.exposure_ns) * 1e-9 > C.EXPOSURE_VARIES_S
    for name in PROBE_MODELS:
        if name in run_models or (name == "exposure" and not has_exp):
            continue
        plan[name] = base + [name]
    return plan


def _probe_with_fix_config(probes: dict, models: list, effect: str) -> str | None:
    """The probe run that already is the fix command's run (td online, the run's models plus the
    effect's: the same configuration), so the user can look at it instead of running it."""
    want = sorted(set(models) | ({effect} if effect in PROBE_MODELS + INPUT_MODELS else set()))
    pr = probes.get(effect if effect in PROBE_MODELS else "td") or {}   # input-side models are in probe_td
    if pr.get("error") or pr.get("self") or not pr.get("dir") or sorted(pr.get("models") or []) != want:
        return None
    if pr.get("kept_landmarks"):      # a timing probe: it keeps points whatever the track count, the fix only for sparse tracks
        return None
    return pr["dir"]


def run_probe(sequence: str, run_dir: Path, key: str, models: list, td_init_ms: float, reuse: bool,
              progress: bool, run_sequence=None) -> dict:
    """Run (or reuse) RUN/diagnosis/probe_<key>; returns {'summary', 'theta', 'td', 'dir',
    'models', 'kept_landmarks'} or {'error', ...}. The timing probes (KEPT_PROBES) keep
    PROBE_KEPT_LANDMARKS points. run_sequence: the estimator's runner (vio.pipeline.run_sequence,
    passed down by the CLI: evaluation sits above the estimator and never imports it)."""
    from vio.eval.tdreport import read_td_csv
    pdir = run_dir / DIAG_DIR / f"{PROBE_PREFIX}{key}"
    ps = pdir / "summary.json"
    rs = run_dir / "summary.json"
    kept = PROBE_KEPT_LANDMARKS if key in KEPT_PROBES else 0
    summ = None
    if reuse and ps.is_file() and ps.stat().st_mtime >= rs.stat().st_mtime:
        old = _json(ps)
        if (old and sorted(old.get("models", [])) == sorted(models) and (old.get("kept_landmarks") or 0) == kept
                and old.get("sequence") == str(Path(sequence).resolve())):
            summ = old
    if summ is None:
        if run_sequence is None:
            raise VioError("the diagnosis needs probe runs and was given no runner: pass "
                           "run_sequence=vio.pipeline.run_sequence (or probe=False)")
        try:
            summ = run_sequence(sequence, pdir, td_mode="online", td_init_ms=td_init_ms, models=models,
                                progress=progress, output={"mcap": False, "progress": progress},
                                **({"window": {"kept_landmarks": kept, "kept_landmarks_max_tracks": 0}}
                                   if kept else {}))
        except VioError as err:
            return {"error": f"the probe run with td online and {', '.join(models) or 'no other model'} failed: {err}",
                    "models": models, "dir": str(pdir), "kept_landmarks": kept}
    return {"summary": summ, "theta": read_theta_csv(pdir / "theta.csv"), "td": read_td_csv(pdir / "td.csv"),
            "dir": str(pdir), "models": models, "kept_landmarks": kept}


# ------------------------------------------------------------------ the diagnosis
def baseline_of(run_dir: Path) -> Path | None:
    """The run a fix command started from: `vio diagnose` names the fix run RUN_<effect>, so
    RUN_<effect> (next to RUN, which has a summary.json) was made from RUN."""
    for name in EFFECTS:
        if run_dir.name.endswith(f"_{name}"):
            parent = run_dir.with_name(run_dir.name[: -len(name) - 1])
            if (parent / "summary.json").is_file():
                return parent
    return None


def _structure(run_dir: Path, seq, baseline) -> dict | None:
    """Where the remaining error is (vio.eval.error_structure), against the sequence's ground
    truth; with the run before the fix, whether the fix helped less than half."""
    if seq.gt is None or not (run_dir / "trajectory.tum").is_file():
        return None
    from vio.eval import metrics as M
    from vio.eval.error_structure import run_error_structure
    try:
        st = run_error_structure(run_dir, M.poses_from_groundtruth(seq.gt), baseline)
    except VioError as err:
        return {"error": str(err), "findings": [f"the error structure could not be measured: {err}"]}
    return {k: st[k] for k in ("baseline_run_dir", "ate_before_m", "ate_after_m", "ratio",
                               "fix_helped_less_than_half", "findings")} | {
        "interpretation": st["structure"]["interpretation"], "scale_error_pct": st["structure"]["scale_error_pct"]}


def diagnose_run(run_dir, *, sequence=None, probe: bool = True, reuse_probe: bool = True, plots: bool = True,
                 progress: bool = False, baseline=None, run_sequence=None) -> dict:
    """Diagnose RUN (see the module docstring); writes RUN/diagnosis.json, the figures and
    RUN/report.html, returns the diagnosis dict. ``baseline``: the run before the fix that
    made RUN (default: found from RUN's name, see baseline_of), for the error structure.
    ``run_sequence``: the estimator's runner for the probe runs (see run_probe)."""
    from vio.eval.tdreport import exposure_rows, read_td_csv

    run_dir = Path(run_dir).resolve()
    summary = _json(run_dir / "summary.json")
    if summary is None:
        raise VioError(f"{run_dir}: no summary.json (is this a run directory written by `vio run`?)")
    seq_path = str(sequence or summary.get("sequence") or "")
    if not seq_path:
        raise VioError(f"{run_dir}: summary.json names no sequence; pass --sequence SEQ")
    seq = load_source(seq_path)
    models = list(summary.get("models") or [])
    td_mode = summary.get("td_mode", "online")
    td_series = read_td_csv(run_dir / "td.csv") if (run_dir / "td.csv").is_file() else None
    res = np.load(run_dir / "residuals.npz") if (run_dir / "residuals.npz").is_file() else None
    evs, segments = _error_vs_speed(run_dir, seq)
    ddir = run_dir / DIAG_DIR
    ddir.mkdir(parents=True, exist_ok=True)

    frames_t = np.asarray(seq.frames.t_ns, np.int64)
    exposure_ns = seq.frames.exposure_ns
    period_s = float(np.median(np.diff(frames_t))) * 1e-9 if frames_t.size > 1 else 0.0
    span_s = float(frames_t[-1] - frames_t[0]) * 1e-9 if frames_t.size > 1 else 0.0
    H = int(seq.cam.resolution[1])

    # ---- the run's own td: rows, exposure-matched rows, joint fit against time and exposure
    own_fit, own_exp = None, None
    est_rows = None
    if td_series is not None:
        est_rows = np.nonzero(td_series.status == "estimating")[0]
        if exposure_ns is not None and len(td_series) >= 3:
            rows, ex, used = exposure_rows(td_series, frames_t, exposure_ns)
            keep = td_series.status[rows] == "estimating"
            own_exp = (ex[keep], td_series.td_s[rows][keep])
            own_fit = C.td_fit_time_exposure(td_series.t_s[rows][keep], td_series.td_s[rows][keep], ex[keep])
        elif est_rows.size:
            own_fit = C.td_fit_time_exposure(td_series.t_s[est_rows], td_series.td_s[est_rows], None)
    row_fit = grid = None
    if res is not None and res["residual_xy"].shape[0] > 50:
        f = float(res["focal_px"])
        row_fit = C.residual_row_fit(res["residual_xy"], res["vel_xy"], res["row_minus_half_px"], f)
        grid = C.residual_grid(res["xy"], res["residual_xy"], f, seq.cam.intrinsics[2:4], seq.cam.resolution)

    # ---- input-side checks
    burst = C.imu_burst_check(seq.imu.t_ns, getattr(seq.imu_calib, "rate_hz", None))
    steps = C.td_steps(td_series.t_s, td_series.td_s, td_series.status, period_s) if td_series is not None else None
    drops = C.frame_drop_check(frames_t, seq.frames.counter, steps)

    # ---- the probe runs: td online with the user's model, then one effect added at a time
    plan = probe_plan(models, td_mode, seq, burst, drops)
    own = {"summary": summary, "theta": read_theta_csv(run_dir / "theta.csv"), "td": td_series,
           "dir": str(run_dir), "models": models, "self": True}
    probes = {} if "td" in plan else {"td": own}
    if probe:
        td_init_ms = float(summary.get("td_init_s") or 0.0) * 1e3
        for key, pmodels in plan.items():
            probes[key] = run_probe(seq_path, run_dir, key, pmodels, td_init_ms, reuse_probe, progress,
                                    run_sequence)

    def probe_of(name):   # the run with td online that estimates this effect's parameter
        if name in models:
            return own if td_mode == "online" else probes.get("td")
        return probes.get(name)

    def src(name):
        return (probe_of(name) or {}).get("summary")

    # ---- parameter checks, each against the user's model with td online plus that effect
    k, ks = _theta(src("exposure"), "exposure")
    exp_s = exposure_ns * 1e-9 if exposure_ns is not None else None
    checks = {}
    checks["exposure"] = C.exposure_check(k, ks, exp_s, own_fit, span_s)
    rate, rs_ = _theta(src("clock_drift"), "clock_drift")
    checks["clock_drift"] = C.drift_check(rate, rs_, span_s, own_fit)
    lt, lts = _theta(src("rolling_shutter"), "rolling_shutter")
    checks["rolling_shutter"] = C.rolling_shutter_check(lt, lts, H, row_fit, span_s)
    ext = (src("extrinsics") or {}).get("extrinsics") or {}
    checks["extrinsics"] = C.extrinsics_check(ext.get("T_BS_written"), ext.get("T_BS_estimated"), evs, grid,
                                              ext.get("sigma_rot_trans"), span_s)
    checks["imu_batch"] = burst
    checks["frame_drops"] = drops
    tdsum = (probes.get("td") or {}).get("summary")
    if td_mode == "fixed":
        td_fixed = float(summary.get("td_final_s") or 0.0)
        td_p = tds_p = None
        if tdsum is not None:
            td0, tds_p = _theta(tdsum, "td")
            kk = _theta(tdsum, "exposure")[0] or 0.0
            rr = _theta(tdsum, "clock_drift")[0] or 0.0
            e_mean = float(np.mean(exp_s)) if exp_s is not None and kk else 0.0
            td_p = td0 + kk * e_mean + rr * 0.5 * span_s   # the probe's td averaged over the run
        checks["time_offset"] = C.time_offset_check(td_fixed, td_p, tds_p, evs, span_s)
    else:
        tdv = summary.get("td_final_s")
        checks["time_offset"] = {"effect": "time_offset", "testable": True, "confidence": 0.0,
                                 "evidence": f"td was estimated online: {td_words(tdv, summary.get('td_sigma_s'))}"}
    checks["clock_step"] = C.clock_step_check(summary.get("clock_steps"), (tdsum or {}).get("clock_steps"),
                                              td_mode, drops.get("stamp_jumps"),
                                              float(frames_t[0]) * 1e-9 if frames_t.size else 0.0)

    # ---- findings: every effect with its verdict (present / absent / not testable here)
    findings = []
    for name in EFFECTS:
        c = checks[name]
        modelled = (name in models) or (name in ("time_offset", "clock_step") and td_mode == "online")
        if name == "time_offset" and td_mode == "online":
            continue
        f = {"effect": name, "status": _status(c), "confidence": round(float(c["confidence"]), 4),
             "evidence": c["evidence"], "fix": None if modelled else fix_command(seq_path, run_dir, models, name),
             "modelled": modelled, "plot": None}
        for key in ("detectable", "needs"):
            if c.get(key):
                f[key] = c[key]
        pr = probe_of(name) if name in PROBE_MODELS else None
        if pr and pr.get("error"):
            f["probe_error"] = pr["error"]
        done = None if modelled else _probe_with_fix_config(probes, models, name)
        if done:
            f["fix_run"] = done
        findings.append(f)
    rank_findings(findings, checks)
    clean = not any(f["confidence"] > CLEAN_THRESHOLD and not f["modelled"] for f in findings)

    if plots:
        _draw(ddir, [f for f in findings if f["status"] != "not testable" or checks[f["effect"]].get("z") is not None],
              checks, seq, td_series, est_rows, own_exp, row_fit, grid, evs, segments, probe_of)

    diag = {
        "findings": findings, "clean": clean, "run": str(run_dir.resolve()), "sequence": str(Path(seq_path).resolve()),
        "models": models, "td_mode": td_mode,
        "td_final_s": summary.get("td_final_s"), "td_words": td_words(summary.get("td_final_s"), summary.get("td_sigma_s")),
        "probes": {key: {k: v for k, v in pr.items() if k in ("dir", "models", "error", "self", "kept_landmarks")}
                   for key, pr in probes.items()},
        "checks": jsonable(checks), "error_vs_speed": jsonable({k: v for k, v in (evs or {}).items()
                                                                       if k in ("slope_s", "intercept_m", "r2")}) or None,
        "confidence_threshold": CLEAN_THRESHOLD,
        "structure": _structure(run_dir, seq, Path(baseline).resolve() if baseline else baseline_of(run_dir)),
    }
    (run_dir / "diagnosis.json").write_text(json.dumps(jsonable(diag), indent=2) + "\n")
    _append_mcap(run_dir, diag)
    if plots:   # RUN/report.html: the findings, fixes and every figure in one page
        diag["report"] = str(write_report(run_dir, jsonable(diag)))
    return diag


def _draw(ddir, findings, checks, seq, td_series, est_rows, own_exp, row_fit, grid, evs, segments, probe_of):
    from vio.eval import diagnose_plots as P
    for f in findings:
        name = f["effect"]
        c = checks[name]
        pr = probe_of(name if name in PROBE_MODELS else "td") or {}
        psum, track = pr.get("summary"), pr.get("theta")
        path = ddir / f"{name}.png"
        try:
            if name == "exposure":
                line = None
                if psum:
                    line = (_theta(psum, "td")[0], c["k"])
                P.plot_exposure(path, c, own_exp[0] if own_exp else None, own_exp[1] if own_exp else None, line, track)
            elif name == "clock_drift":
                t = td_series.t_s[est_rows] if td_series is not None else None
                td = td_series.td_s[est_rows] if td_series is not None else None
                line = None
                if psum and t is not None and len(t):
                    line = (_theta(psum, "td")[0], c["drift_ppm"] * 1e-6, float(t[0]))
                P.plot_clock_drift(path, c, t, td, line, track)
            elif name == "rolling_shutter":
                P.plot_rolling_shutter(path, c, row_fit, track)
            elif name == "extrinsics":
                P.plot_extrinsics(path, c, grid, segments, evs, seq.cam.resolution)
            elif name == "imu_batch":
                P.plot_imu_batch(path, c, seq.imu.t_ns)
            elif name == "frame_drops":
                P.plot_frame_drops(path, c, seq.frames.t_ns, seq.frames.counter,
                                   td_series.t_s if td_series is not None else None,
                                   td_series.td_s if td_series is not None else None)
            elif name == "clock_step":
                from vio.eval.plots import plot_td_over_time
                series = td_series if td_series is not None and "step" in set(td_series.status) \
                    else (pr or {}).get("td")
                if series is None:
                    raise ValueError("no td series")
                plot_td_over_time([("td", series)], path, title="clock steps (dotted: detected)")
            elif name == "time_offset":
                ptd = (pr or {}).get("td")
                P.plot_time_offset(path, c, None if ptd is None else ptd.t_s, None if ptd is None else ptd.td_s,
                                   None if ptd is None else ptd.sigma_s, segments, evs)
            f["plot"] = str(path)
        except (KeyError, TypeError, ValueError) as err:   # a figure must never sink the diagnosis
            f["plot"] = None
            f["plot_error"] = f"{type(err).__name__}: {err}"


VERDICT_ORDER = {"present": 0, "absent": 1, "not testable": 2}


def rank_findings(findings: list, checks: dict) -> list:
    """Sort in place: present first, and among them the counted input-side effects (every probe
    is wrong without their model), then the largest z: z^2 is the likelihood-ratio statistic of
    adding that one parameter, so the top finding is the forward-selection step. (A strong
    unmodelled effect leaks into every single-parameter probe: a 30 us line time gave exposure k
    16 sigma and drift 7 sigma, the line time itself 52 sigma; all three confidences were ~1.)
    Then absent, then not testable, each input-side first and by confidence."""
    def key(f):
        z = checks[f["effect"]].get("z")
        z = z if isinstance(z, float) and math.isfinite(z) else 0.0
        return (VERDICT_ORDER[f["status"]], f["effect"] not in INPUT_MODELS,
                -z if f["status"] == "present" else 0.0, -f["confidence"])
    findings.sort(key=key)
    return findings


def _status(c: dict) -> str:
    """The verdict of a check: parameter checks carry their own (vio.eval.diagnose_checks.verdict);
    counted input-side checks are present above the threshold, absent below it."""
    if c.get("status"):
        return c["status"]
    if not c.get("testable", False):
        return "not testable"
    return "present" if c.get("confidence", 0.0) > CLEAN_THRESHOLD else "absent"


def _append_mcap(run_dir: Path, diag: dict) -> None:
    """Add /vio/diagnostics to RUN/vio.mcap when the run wrote one (vio.mcap_out)."""
    if not (run_dir / "vio.mcap").is_file():
        return
    try:
        mcap_out.append_diagnostics(run_dir, jsonable(diag))
    except Exception as err:   # the MCAP copy is a convenience; the JSON is the result
        diag["mcap_error"] = f"{type(err).__name__}: {err}"


# ------------------------------------------------------------------ report and CLI
def format_report(d: dict) -> str:
    lines = [f"vio diagnose {d['run']}",
             f"  sequence   {d['sequence']}",
             f"  model      td {d['td_mode']}, models: {', '.join(d['models']) or 'none'}",
             f"  td         {d['td_words']}"]
    for key, pr in (d.get("probes") or {}).items():
        if pr.get("self"):
            continue
        what = "td online" + (f" + {', '.join(pr['models'])}" if pr.get("models") else "")
        if pr.get("kept_landmarks"):
            what += f" ({pr['kept_landmarks']} kept points)"
        lines.append(f"  probe      {key:<16} {pr['error'] if pr.get('error') else what + ': ' + pr['dir']}")
    lines.append("")
    lines.append(f"  {'rank':<5}{'effect':<17}{'status':<14}{'confidence':>10}")
    for i, f in enumerate(d["findings"], 1):
        tag = "  (modelled in this run)" if f["modelled"] else ""
        lines.append(f"  {i:<5}{f['effect']:<17}{f['status']:<14}{f['confidence']:>10.2f}{tag}")
        lines.append(f"       evidence: {f['evidence']}")
        for key in ("detectable", "needs", "probe_error", "plot"):
            if f.get(key):
                label = {"probe_error": "probe", "detectable": "power"}.get(key, key)
                lines.append(f"       {label + ':':<10}{f[key]}")
        if f["fix"] and f["confidence"] > CLEAN_THRESHOLD:
            lines.append(f"       fix:      {f['fix']}")
            if f.get("fix_run"):
                lines.append(f"                 (already run by the diagnosis: {f['fix_run']})")
    st = d.get("structure")
    if st and st.get("findings"):
        lines.append("")
        lines.append("  where the remaining error is (against the ground truth):")
        lines.extend(f"    {x}" for x in st["findings"])
    lines.append("")
    missing = [f for f in d["findings"] if f["confidence"] > CLEAN_THRESHOLD and not f["modelled"]]
    if not missing:
        lines.append(f"  clean: no missing effect above confidence {CLEAN_THRESHOLD:g}")
    else:
        top = missing[0]
        lines.append(f"  most likely missing: {top['effect']} (confidence {top['confidence']:.2f})")
        lines.append(f"  try:  {top['fix']}")
    return "\n".join(lines)


def add_arguments(p) -> None:
    p.add_argument("run", metavar="RUN|SEQ",
                   help="run directory written by `vio run` (summary.json, td.csv, residuals.npz, trajectory.tum), "
                        "or a sequence (folder, .bag, ROS2 bag folder, .mcap): then only the input-side checks run, "
                        "no run needed (vio.eval.diagnose_seq)")
    p.add_argument("--sequence", default=None, help="the run's input (default: the sequence named in RUN/summary.json)")
    p.add_argument("--no-probe", action="store_true",
                   help="do not run the probes (td online with the run's models, then one of exposure, clock_drift, "
                        "rolling_shutter, extrinsics added at a time); only input-side checks and error against "
                        "speed are then scored")
    p.add_argument("--rerun-probe", action="store_true",
                   help="run the probes again even if RUN/diagnosis/probe_* are current")
    p.add_argument("--no-plots", action="store_true", help="write diagnosis.json only")
    p.add_argument("--baseline", default=None, metavar="RUN0",
                   help="the run before the fix that made RUN (default: RUN0 when RUN is named RUN0_<effect>, "
                        "as fix commands name it): says whether the fix halved the error and what is left")
    p.add_argument("--json", action="store_true", help="print diagnosis.json instead of the report")
    p.add_argument("--progress", action="store_true", help="progress bar for the probe run")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="SEQ only: folder for diagnosis.json and excitation.png (default: SEQ.diagnosis beside the "
                        "sequence, not inside it: a sequence folder may be read-only); a run's diagnosis always goes "
                        "into RUN")
    try:
        from vio.datasets.rosbag import add_recording_arguments
        add_recording_arguments(p)
    except ImportError:
        pass


NEEDS_RUNNER = True      # vio.cli passes run_sequence (the probe runs)


def main(args, run_sequence=None) -> int:
    from vio.eval import diagnose_seq
    if not (Path(args.run) / "summary.json").is_file():
        if diagnose_seq.is_sequence(args.run):
            return diagnose_seq.main_sequence(args)
        raise VioError(f"{args.run}: neither a run directory (no summary.json) nor a sequence (no mav0/ folder, "
                       f"not a ROS bag or MCAP file)")
    if args.out:
        raise VioError(f"--out is for a sequence; the diagnosis of run {args.run} is written into it")
    d = diagnose_run(args.run, sequence=args.sequence, probe=not args.no_probe, reuse_probe=not args.rerun_probe,
                     plots=not args.no_plots, progress=args.progress, baseline=args.baseline,
                     run_sequence=run_sequence)
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        print(format_report(d))
        print(f"wrote {Path(args.run) / 'diagnosis.json'}" + (f" and {d['report']}" if d.get("report") else ""))
    return 0
