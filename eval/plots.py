"""PNG figures for evaluation (matplotlib, Agg canvas, no display needed): trajectory vs
ground truth (top view), error over time, error vs speed with the fitted line, td over time
with its sigma band and held periods shaded, td vs exposure, the fixed-vs-online overlay and
the sweep's error-vs-speed figure.

Uses matplotlib's object API (Figure + Agg canvas, never pyplot) so that figures can be drawn
from several threads of a dask worker. Must not compute metrics: every number drawn is passed
in. Titles and axes carry units; td figures state the sign convention in words.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from vio.eval.tdreport import held_intervals

TD_SIGN = "t_imu = t_cam + td;  td < 0: camera stamps are late"
_COLORS = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive"]


def _new(nrows=1, ncols=1, size=(7.0, 5.0)):
    fig = Figure(figsize=size, dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    return path


def _fit_label(fit: dict, prefix: str = "fit") -> str:
    if not fit or fit.get("slope_s") is None:
        return f"{prefix}: no fit ({(fit or {}).get('reason', 'not enough data')})"
    return (f"{prefix}: e = {fit['slope_s'] * 1e3:.2f} ms * v + {fit['intercept_m'] * 1e3:.2f} mm"
            f"  (r\u00b2 = {fit['r2']:.3f})")


def plot_trajectory_top(gt_p, curves, path, title="Trajectory vs ground truth (top view)"):
    """curves: [(label, (N,3) aligned estimate positions), ...]."""
    fig, ax = _new()
    ax = ax[0, 0]
    ax.plot(gt_p[:, 0], gt_p[:, 1], color="black", lw=2.0, alpha=0.6, label="ground truth")
    for k, (label, p) in enumerate(curves):
        ax.plot(p[:, 0], p[:, 1], color=_COLORS[k % len(_COLORS)], lw=1.0, label=label)
    ax.plot(gt_p[0, 0], gt_p[0, 1], "ko", ms=5, label="start")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    return _save(fig, path)


def plot_error_over_time(t_s, err_m, path, title="Position error over time", rmse_m=None, label=None):
    fig, ax = _new(size=(8.0, 4.0))
    ax = ax[0, 0]
    t = np.asarray(t_s) - t_s[0]
    ax.plot(t, np.asarray(err_m) * 1e3, lw=1.0, label=label or "aligned position error")
    if rmse_m is not None:
        ax.axhline(rmse_m * 1e3, color="tab:red", ls="--", lw=1.0, label=f"RMSE {rmse_m * 1e3:.1f} mm")
    ax.set_xlabel("time since first pose [s]")
    ax.set_ylabel("position error [mm]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    return _save(fig, path)


def plot_error_vs_speed(speed_mps, error_m, fit, path, title="Error vs speed (per segment)"):
    fig, ax = _new()
    ax = ax[0, 0]
    v = np.asarray(speed_mps)
    e = np.asarray(error_m)
    ax.plot(v, e * 1e3, "o", ms=5, label="segments")
    if fit and fit.get("slope_s") is not None and v.size:
        vv = np.linspace(0.0, max(v.max(), 1e-3) * 1.05, 50)
        ax.plot(vv, (fit["slope_s"] * vv + fit["intercept_m"]) * 1e3, "-", color="tab:red", label=_fit_label(fit))
    else:
        ax.plot([], [], " ", label=_fit_label(fit))
    ax.set_xlabel("mean ground-truth speed of the segment [m/s]")
    ax.set_ylabel("mean aligned position error [mm]")
    ax.set_xlim(left=0.0)
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title + "\nslope = a time offset (ms), intercept = a static error (mm)", fontsize=10)
    return _save(fig, path)


def _draw_td(ax, series_list, td_true_s=None):
    for k, (label, s) in enumerate(series_list):
        c = _COLORS[k % len(_COLORS)]
        t = s.t_s - series_list[0][1].t_s[0]
        td = s.td_s * 1e3
        sg = s.sigma_s * 1e3
        ax.plot(t, td, color=c, lw=1.2, label=f"{label}: td (final {td[-1]:+.2f} ms)")
        ax.fill_between(t, td - sg, td + sg, color=c, alpha=0.2, lw=0, label=f"{label}: \u00b11 sigma")
        t0 = series_list[0][1].t_s[0]
        for n, (a, b) in enumerate(held_intervals(s)):
            ax.axvspan(a - t0, b - t0, color="grey", alpha=0.25, lw=0,
                       label="held (low excitation)" if n == 0 and k == 0 else None)
        for n, ts in enumerate(s.t_s[s.status == "step"]):
            ax.axvline(ts - t0, color="red", ls=":", lw=1.2,
                       label="clock step detected (td re-opened)" if n == 0 and k == 0 else None)
    if td_true_s is not None:
        ax.axhline(td_true_s * 1e3, color="black", ls="--", lw=1.0, label=f"injected {td_true_s * 1e3:+.2f} ms")
    ax.set_xlabel("time since first frame [s]")
    ax.set_ylabel("td [ms]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=7)


def plot_td_over_time(series_list, path, title="td over time", td_true_s=None):
    """series_list: [(label, TdSeries), ...]."""
    fig, ax = _new(size=(8.0, 4.5))
    _draw_td(ax[0, 0], series_list, td_true_s)
    ax[0, 0].set_title(f"{title}\n{TD_SIGN}", fontsize=10)
    return _save(fig, path)


def plot_td_vs_exposure(exposure_s, td_s, used, fit, path, title="td vs exposure time"):
    """used: which frames entered the fit (converged, estimating); the others are grey."""
    fig, ax = _new()
    ax = ax[0, 0]
    ex = np.asarray(exposure_s) * 1e3
    td = np.asarray(td_s) * 1e3
    est = np.asarray(used, bool)
    ax.plot(ex[est], td[est], ".", ms=4, label="frames in the fit (estimating, converged)")
    if (~est).any():
        ax.plot(ex[~est], td[~est], ".", ms=4, color="grey", alpha=0.5, label="other frames (converging, held or fixed)")
    if fit.get("slope") is not None:
        xx = np.linspace(ex.min(), ex.max(), 20)
        ax.plot(xx, (fit["intercept_s"] + fit["slope"] * xx * 1e-3) * 1e3, color="tab:red",
                label=f"fit: slope {fit['slope']:+.3f} ms/ms, rho = {fit['rho']:+.2f}")
    else:
        ax.plot([], [], " ", label=f"no fit: {fit.get('reason', '')}")
    ax.set_xlabel("exposure time [ms]")
    ax.set_ylabel("td [ms]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{title}\n{TD_SIGN}", fontsize=10)
    return _save(fig, path)


def plot_compare(gt_p, curves, td_series, path, title="td fixed vs online", td_true_s=None):
    """Left: top view of ground truth and each aligned estimate; right: td over time of each."""
    fig, ax = _new(1, 2, size=(13.0, 5.0))
    a = ax[0, 0]
    a.plot(gt_p[:, 0], gt_p[:, 1], color="black", lw=2.0, alpha=0.6, label="ground truth")
    for k, (label, p) in enumerate(curves):
        a.plot(p[:, 0], p[:, 1], color=_COLORS[k % len(_COLORS)], lw=1.0, label=label)
    a.set_xlabel("x [m]")
    a.set_ylabel("y [m]")
    a.set_aspect("equal", adjustable="datalim")
    a.grid(True, alpha=0.3)
    a.legend(loc="best", fontsize=8)
    a.set_title("trajectories vs ground truth (top view, SE3-aligned)", fontsize=10)
    if td_series:
        _draw_td(ax[0, 1], td_series, td_true_s)
    ax[0, 1].set_title(f"td over time\n{TD_SIGN}", fontsize=10)
    fig.suptitle(title)
    return _save(fig, path)


def plot_sweep(groups, path, title="Sweep: error vs speed across runs"):
    """groups: [(label, speeds (n,), errors (n,), fit dict), ...]; one colour per group."""
    fig, ax = _new(size=(8.0, 5.5))
    ax = ax[0, 0]
    vmax = max([float(np.max(g[1])) for g in groups if len(g[1])] + [1.0])
    for k, (label, v, e, fit) in enumerate(groups):
        c = _COLORS[k % len(_COLORS)]
        v = np.asarray(v)
        e = np.asarray(e)
        ax.plot(v, e * 1e3, "o", color=c, ms=6)
        if fit and fit.get("slope_s") is not None:
            vv = np.linspace(0.0, vmax * 1.05, 50)
            ax.plot(vv, (fit["slope_s"] * vv + fit["intercept_m"]) * 1e3, "-", color=c,
                    label=f"{label}: slope {fit['slope_s'] * 1e3:.2f} ms, b {fit['intercept_m'] * 1e3:.1f} mm, r\u00b2 {fit['r2']:.2f}")
        else:
            ax.plot([], [], "o", color=c, label=f"{label}: no fit")
    ax.set_xlabel("mean ground-truth speed of the run [m/s]")
    ax.set_ylabel("mean aligned position error (ATE mean) [mm]")
    ax.set_xlim(left=0.0)
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title + "\nslope of e = m*v + b is a time offset; " + TD_SIGN, fontsize=9)
    return _save(fig, path)


def td_bound_figure(path, t_s: np.ndarray, sigma_s: np.ndarray, bound_pts) -> Path:
    """The run's td sigma over time against the Cramer-Rao bound of the data up to each
    instant (vio.eval.td_bound): the gap is the information the window did not keep."""
    fig, ax = _new()
    a = ax[0, 0]
    a.semilogy(t_s, np.where(sigma_s > 0, sigma_s, np.nan) * 1e3, color=_COLORS[0], label="run: td sigma")
    tb, sb = np.array(bound_pts, float).T
    a.semilogy(tb, sb * 1e3, "o-", color=_COLORS[3], label="Cramer-Rao bound (batch, every frame, whole tracks)")
    a.set_xlabel("time since the first frame [s]")
    a.set_ylabel("td sigma [ms]")
    a.set_title("How much of the recording's td information the run keeps\n" + TD_SIGN, fontsize=9)
    a.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=8)
    return _save(fig, path)
