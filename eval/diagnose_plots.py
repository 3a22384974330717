"""PNG figures of the evidence behind each `vio diagnose` finding, written to RUN/diagnosis/
(matplotlib object API on an Agg canvas, as vio.eval.plots). Every number drawn is passed in;
nothing is computed here beyond binning for display. Titles carry units and the td sign.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from vio.eval.plots import TD_SIGN


def _fig(ncols=2, size=(11.0, 4.5)):
    fig = Figure(figsize=size, dpi=100)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(1, ncols, squeeze=False)[0]


def _legend(ax, size):
    if ax.get_legend_handles_labels()[0]:   # a legend only where something is labelled
        ax.legend(loc="best", fontsize=size)


def _save(fig, path, title) -> str:
    fig.suptitle(title, fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    return str(path)


def _param_track(ax, track, name, scale, unit, neutral=0.0, label=None):
    """A probe parameter over time with its one-sigma band and the no-model value."""
    if track is None or name not in track:
        ax.text(0.5, 0.5, "no probe track", ha="center", va="center", transform=ax.transAxes)
        return
    m = track["status"] == "estimating"      # held rows carry the prior's sigma, not an estimate
    if not m.any():
        ax.text(0.5, 0.5, "the probe never left the held state", ha="center", va="center", transform=ax.transAxes)
        return
    t = track["t_s"][m] - track["t_s"][0]
    v = track[name][m] * scale
    s = track[name + "_sigma"][m] * scale
    ax.plot(t, v, lw=1.2, label=f"probe estimate (final {v[-1]:+.3g} {unit})")
    ax.fill_between(t, v - s, v + s, alpha=0.25, lw=0, label="+-1 sigma")
    ax.axhline(neutral * scale, color="black", ls="--", lw=1.0, label=f"without the model: {neutral * scale:g} {unit}")
    ax.set_xlabel("time since first frame [s]")
    ax.set_ylabel(label or f"{name} [{unit}]")
    ax.grid(True, alpha=0.3)
    _legend(ax, 7)


def _td_axes(a, xlabel: str) -> None:
    """Labels of an axis that shows td in ms, with the sign convention in its title."""
    a.set_xlabel(xlabel)
    a.set_ylabel("td [ms]")
    a.grid(True, alpha=0.3)
    _legend(a, 7)
    a.set_title(TD_SIGN, fontsize=8)


def _speed_panel(b, segments, fit, title: str) -> None:
    """The run's per-segment error against speed with its fitted line e = m*v + b."""
    if segments is None or not fit or fit.get("slope_s") is None:
        b.text(0.5, 0.5, "no ground truth: no error-vs-speed fit", ha="center", va="center", transform=b.transAxes)
        return
    v = np.asarray(segments[0])
    e = np.asarray(segments[1])
    b.plot(v, e * 1e3, "o", ms=4, label="segments")
    vv = np.linspace(0, max(v.max(), 1e-3) * 1.05, 20)
    b.plot(vv, (fit["slope_s"] * vv + fit["intercept_m"]) * 1e3, color="tab:red",
           label=f"e = {fit['slope_s'] * 1e3:+.2f} ms * v + {fit['intercept_m'] * 1e3:.1f} mm")
    b.set_xlim(left=0)
    b.set_ylim(bottom=0)
    b.set_xlabel("segment speed [m/s]")
    b.set_ylabel("mean position error [mm]")
    _legend(b, 7)
    b.grid(True, alpha=0.3)
    b.set_title(title, fontsize=8)


def plot_exposure(path, check, exposure_s, td_s, probe_line, track) -> str:
    fig, (a, b) = _fig()
    if exposure_s is not None and len(exposure_s):
        a.plot(np.asarray(exposure_s) * 1e3, np.asarray(td_s) * 1e3, ".", ms=4, label="this run's td (estimating frames)")
    if probe_line is not None:
        ee = np.linspace(check["exposure_p5_s"], check["exposure_p95_s"], 20)
        a.plot(ee * 1e3, (probe_line[0] + probe_line[1] * ee) * 1e3, color="tab:red",
               label=f"td = td0 + k * exposure, k = {check['k']:+.3f}")
    _td_axes(a, "exposure time [ms]")
    _param_track(b, track, "exposure", 1.0, "-", label="k [ms of td per ms of exposure]")
    return _save(fig, path, f"exposure: td moves with exposure by {check['td_swing_s'] * 1e3:.2f} ms (k {check['k']:+.3f}, "
                            f"{check['z']:.1f} sigma)")


def plot_clock_drift(path, check, t_s, td_s, probe_line, track) -> str:
    fig, (a, b) = _fig()
    if t_s is not None and len(t_s):
        t0 = t_s[0]
        a.plot(np.asarray(t_s) - t0, np.asarray(td_s) * 1e3, ".", ms=4, label="this run's td (estimating frames)")
        if probe_line is not None:
            tt = np.array([t_s[0], t_s[-1]])
            a.plot(tt - t0, (probe_line[0] + probe_line[1] * (tt - probe_line[2])) * 1e3, color="tab:red",
                   label=f"probe: td0 + drift * t, drift {check['drift_ppm']:+.1f} ppm")
    _td_axes(a, "time since first frame [s]")
    _param_track(b, track, "clock_drift", 1e6, "ppm", label="clock drift [ppm]")
    return _save(fig, path, f"clock_drift: {check['drift_ppm']:+.1f} +- {check['drift_sigma_ppm']:.1f} ppm, "
                            f"td changes {check['td_change_s'] * 1e3:+.2f} ms over the run")


def plot_rolling_shutter(path, check, row_fit, track) -> str:
    fig, (a, b) = _fig()
    if row_fit and row_fit.get("bins_x"):
        a.errorbar(row_fit["bins_x"], row_fit["bins_res_px"], yerr=row_fit["bins_err_px"], fmt="o", ms=4,
                   label="this run: mean residual along the image velocity")
        a.axhline(0.0, color="black", lw=0.8)
        a.set_xlabel("(row - H/2) x image speed [px / s, normalised]")
        a.set_ylabel("residual along velocity [px]")
        _legend(a, 7)
        a.grid(True, alpha=0.3)
    else:
        a.text(0.5, 0.5, "no residuals.npz in the run", ha="center", va="center", transform=a.transAxes)
    _param_track(b, track, "rolling_shutter", 1e6, "us", label="line time [us]")
    return _save(fig, path, f"rolling_shutter: line time {check['line_time_s'] * 1e6:+.2f} +- "
                            f"{check['line_time_sigma_s'] * 1e6:.2f} us (readout {check['readout_s'] * 1e3:.2f} ms)")


def plot_extrinsics(path, check, grid, segments, fit, size_px) -> str:
    fig, (a, b) = _fig()
    if grid and grid.get("dof"):
        n = grid["n"]
        m = np.asarray(grid["mean_px"])
        xs = (np.arange(n) + 0.5) * size_px[0] / n
        ys = (np.arange(n) + 0.5) * size_px[1] / n
        X, Y = np.meshgrid(xs, ys)
        q = a.quiver(X, Y, m[..., 0], m[..., 1], angles="xy", scale_units="xy", scale=0.005, color="tab:red")
        a.quiverkey(q, 0.8, 1.03, 0.5, "0.5 px", labelpos="E")
        a.set_xlim(0, size_px[0])
        a.set_ylim(size_px[1], 0)
        a.set_xlabel("u [px]")
        a.set_ylabel("v [px]")
        a.set_title(f"mean residual per cell (x200), chi2 {grid['chi2']:.0f} / {grid['dof']} dof", fontsize=8)
    else:
        a.text(0.5, 0.5, "no residuals.npz in the run", ha="center", va="center", transform=a.transAxes)
    _speed_panel(b, segments, fit, "this run: error vs speed (intercept = static error)")
    return _save(fig, path, f"extrinsics: estimating T_BS moves the rotation {check['rotation_deg']:.2f} deg and the "
                            f"lever arm {check['lever_m'] * 100:.1f} cm")


def plot_imu_batch(path, check, imu_t_ns) -> str:
    fig, (a,) = _fig(1, (7.0, 4.5))
    d = np.diff(np.asarray(imu_t_ns, np.int64)) * 1e-6
    a.hist(d, bins=80, log=True)
    a.axvline(check["period_ns"] * 1e-6, color="tab:red", ls="--", label=f"nominal period {check['period_ns'] * 1e-6:.2f} ms")
    a.set_xlabel("IMU stamp difference [ms]")
    a.set_ylabel("count (log)")
    _legend(a, 8)
    a.grid(True, alpha=0.3)
    return _save(fig, path, f"imu_batch: {check['fraction_equal'] * 100:.1f} % of stamp differences near 0 "
                            f"(bursts of about {check['burst_size_estimate']:.1f})")


def plot_frame_drops(path, check, frame_t_ns, counter, td_t_s=None, td_s=None) -> str:
    fig, (a,) = _fig(1, (8.0, 4.5))
    t = np.asarray(frame_t_ns, np.int64)
    per = check["period_ns"]
    k = np.arange(1, t.size)
    a.plot(k, np.diff(t) / per, ".", ms=3, label="camera stamp step [periods]")
    if counter is not None:
        dc = np.diff(np.asarray(counter, np.int64))
        a.plot(k, dc, "x", ms=4, label="frame counter step (sequence.csv)")
        bad = check.get("mismatch_index", [])
        if bad:
            a.plot(bad, np.diff(t)[np.asarray(bad) - 1] / per, "o", mfc="none", color="tab:red", ms=8,
                   label=f"{len(bad)} mismatches (stamps one period early after each)")
    elif td_t_s is not None:
        ax2 = a.twinx()
        ax2.plot(np.arange(len(td_s)), np.asarray(td_s) * 1e3, color="tab:green", lw=0.8, label="td [ms]")
        ax2.set_ylabel("td [ms]")
    a.set_xlabel("frame index")
    a.set_ylabel("step")
    _legend(a, 7)
    a.grid(True, alpha=0.3)
    return _save(fig, path, f"frame_drops: {check.get('mismatches', check.get('td_steps_whole_period', 0))} "
                            f"stamp/counter disagreements")


def plot_time_offset(path, check, td_t_s, td_s, td_sigma_s, segments, fit) -> str:
    fig, (a, b) = _fig()
    if td_t_s is not None and len(td_t_s):
        t = np.asarray(td_t_s) - td_t_s[0]
        a.plot(t, np.asarray(td_s) * 1e3, lw=1.2, label="td online (probe)")
        a.fill_between(t, (td_s - td_sigma_s) * 1e3, (td_s + td_sigma_s) * 1e3, alpha=0.25, lw=0)
    a.axhline(check["td_fixed_s"] * 1e3, color="black", ls="--", label=f"fixed in this run {check['td_fixed_s'] * 1e3:+.2f} ms")
    _td_axes(a, "time since first frame [s]")
    _speed_panel(b, segments, fit, "this run: error vs speed (slope = a time offset)")
    title = "time_offset: td fixed"
    if check.get("td_difference_s") is not None:
        title += f", the data say {check['td_difference_s'] * 1e3:+.2f} ms more ({check['z']:.1f} sigma)"
    return _save(fig, path, title)
