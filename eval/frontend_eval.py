"""Scores the front end's tracks (vio.frontend.FrameTracks per frame) against the simulator's
truth (vio.datasets.sim.core.SimResult): pixel error along each track, velocity error, id
stability. Used by tests/test_frontend.py and bench/frontend_bench.py.

Association: each tracked id is tied to the landmark whose TRUE projection is nearest to the
track's first observation (within ``assoc_px``); every later observation of the id is then
compared with that landmark's true projection. All landmarks are re-projected here (not only
the simulator's own 150 tracks), at the frames' true capture instants.
This module does not track or estimate anything.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def true_projections(sim) -> tuple[list, list]:
    """Per written frame: (uv (L,2) with NaN where not visible, visible (L,) bool), every landmark."""
    from vio.datasets.sim.camera import Projector, project_frame
    from vio.datasets.sim.core import T0_NS

    proj = Projector(sim.extras["calib_true"])
    X = np.asarray(sim.landmarks, float)
    line_time = float(sim.truth.get("line_time_s", 0.0) or 0.0)
    uvs, oks = [], []
    for t_ns in np.asarray(sim.extras["t_true_ns"]):
        uv, ok, _, _ = project_frame(proj, sim.route, X, (int(t_ns) - T0_NS) * 1e-9, line_time)
        uv = uv.copy()
        uv[~ok] = np.nan
        uvs.append(uv)
        oks.append(ok)
    return uvs, oks


def _bias_by_exposure(sim, ks, num, den) -> dict:
    """Apparent time bias [ms] per exposure band: a front end whose bias moves with exposure
    (e.g. through motion blur) would fake the 'exposure' timing effect."""
    exp = getattr(sim.seq.frames, "exposure_ns", None)
    if exp is None or not ks:
        return {}
    e_ms = np.asarray(exp, float)[np.asarray(ks)] * 1e-6
    num, den = np.asarray(num), np.asarray(den)
    out = {}
    for lo, hi in ((0, 2), (2, 5), (5, 10), (10, 1e9)):
        m = (e_ms >= lo) & (e_ms < hi)
        if m.sum() > 50:
            out[f"{lo:g}-{hi:g} ms" if hi < 1e9 else f">{lo:g} ms"] = round(float(1e3 * num[m].sum() / den[m].sum()), 3)
    return out


def score_against_simulation(frames: list, sim, assoc_px: float = 2.0,
                             min_vel: float = 0.05, min_vel_px: float = 40.0) -> dict:
    """frames[k] = FrameTracks of written frame k. Returns median/p90 pixel error [px], median
    relative velocity error (true |v| > min_vel [1/s]), fraction of ids associated, id-switch
    rate (observations more than assoc_px from their own landmark and within it of another
    one), off-track rate (more than assoc_px from their own landmark, or it is out of view),
    duplicate rate (two live ids on one landmark), track lengths, and the
    apparent time bias [ms]: the least-squares time shift that best explains the pixel errors
    along the true image motion (|v| > min_vel_px [px/s]); positive = the tracks show the
    scene later than the frame's capture instant. A front end must not add a td of its own."""
    from vio.factors.camera import CameraModel

    cam = CameraModel(sim.extras["calib_true"])
    uvs, oks = true_projections(sim)
    xys = []
    for uv, ok in zip(uvs, oks):
        xy = np.full_like(uv, np.nan)
        if ok.any():
            xy[ok] = cam.undistort(uv[ok])
        xys.append(xy)
    lm_of: dict = {}           # track id -> landmark index, or -1 (not associated)
    length: dict = {}
    errs, ages, vrel, switches, off, n_old = [], [], [], 0, 0, 0
    tb_num = tb_den = 0.0
    tb_k, tb_n, tb_d = [], [], []
    dup = 0
    for k, ft in enumerate(frames):
        lms_here = [lm_of[t] for t in ft.track_id.tolist() if lm_of.get(t, -1) >= 0]
        dup += len(lms_here) - len(set(lms_here))
        vis = np.flatnonzero(oks[k])
        tree = cKDTree(uvs[k][vis]) if vis.size else None
        if tree is not None and len(ft):
            dist, nn = tree.query(ft.uv)
            nearest = vis[nn]
        else:
            dist, nearest = np.full(len(ft), np.inf), np.full(len(ft), -1)
        for i, tid in enumerate(ft.track_id.tolist()):
            length[tid] = length.get(tid, 0) + 1
            if tid not in lm_of:
                lm_of[tid] = int(nearest[i]) if dist[i] <= assoc_px else -1
                continue
            lm = lm_of[tid]
            if lm < 0:
                continue
            n_old += 1
            ages.append(int(ft.age[i]))
            if not oks[k][lm]:
                errs.append(np.inf)                # tracked a landmark that is out of view
                off += 1
                continue
            err_vec = ft.uv[i] - uvs[k][lm]
            errs.append(float(np.linalg.norm(err_vec)))
            if 0 < k < len(frames) - 1 and oks[k - 1][lm] and oks[k + 1][lm]:
                # true pixel velocity (central difference): the error along it is a time shift
                v_px = (uvs[k + 1][lm] - uvs[k - 1][lm]) / ((frames[k + 1].t_ns - frames[k - 1].t_ns) * 1e-9)
                if np.linalg.norm(v_px) > min_vel_px and errs[-1] < 1.5:   # not id switches
                    tb_num += float(err_vec @ v_px)
                    tb_den += float(v_px @ v_px)
                    tb_k.append(k)
                    tb_n.append(float(err_vec @ v_px))
                    tb_d.append(float(v_px @ v_px))
            if errs[-1] > assoc_px:
                off += 1
                if int(nearest[i]) != lm and dist[i] <= assoc_px:
                    switches += 1                  # left its landmark for another one
            if k > 0 and oks[k - 1][lm] and ft.age[i] > 1:
                v = (xys[k][lm] - xys[k - 1][lm]) / ((ft.t_ns - frames[k - 1].t_ns) * 1e-9)
                nv = float(np.linalg.norm(v))
                if nv > min_vel:
                    vrel.append(float(np.linalg.norm(ft.vel_xy[i] - v)) / nv)
    e = np.array(errs) if errs else np.array([np.inf])
    a = np.array(ages) if ages else np.zeros(1, int)
    by_age = {}
    for lo, hi in ((2, 5), (5, 10), (10, 20), (20, 40), (40, 10 ** 9)):
        m = (a >= lo) & (a < hi)
        if m.any():
            by_age[f"{lo}-{hi - 1 if hi < 10 ** 9 else ''}"] = round(float(np.median(e[m])), 3)
    assoc = np.array([v >= 0 for v in lm_of.values()]) if lm_of else np.zeros(1, bool)
    lens = np.array(list(length.values())) if length else np.zeros(1)
    return {"px_err_median": float(np.median(e)), "px_err_p90": float(np.percentile(e, 90)),
            "vel_rel_err_median": float(np.median(vrel)) if vrel else float("nan"),
            "n_vel": len(vrel), "associated": float(assoc.mean()),
            "id_switch_rate": switches / max(n_old, 1), "n_obs": n_old,
            "off_track_rate": off / max(n_old, 1),
            "duplicate_rate": dup / max(n_old, 1),
            "obs_associated": n_old / max(sum(len(f) - int((f.age == 1).sum()) for f in frames), 1),
            "px_err_median_by_age": by_age,
            "time_bias_ms": 1e3 * tb_num / tb_den if tb_den > 0 else float("nan"),
            "time_bias_by_exposure": _bias_by_exposure(sim, tb_k, tb_n, tb_d),
            "track_len_median": float(np.median(lens)),
            "features_per_frame": float(np.mean([len(f) for f in frames])) if frames else 0.0}
