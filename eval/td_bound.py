"""`vio bound SEQ [--run RUN] [--td-ms TD]`: how well can a recording pin td at all? The Cramer-Rao bound of td from a batch over the
whole recording, linearised at the ground truth.

The batch is what no sliding window can beat: every frame a state (pose, velocity, bias),
every track ONE landmark over its whole life (no chunks cut at marginalisation), the IMU
between consecutive frames (GTSAM CombinedImuFactors, the estimator's own noise model and
preintegration, bias random walk included), the estimator's priors on the first state
(position and yaw fixed: the gauge; roll/pitch and bias as vio.estimator.core sets them), and
the td-aware reprojection of every observation (vio.factors.reprojection: d r / d td is the
feature's image velocity, predicted from the true motion as `vision.velocity: predicted`
does). Its Fisher information, at the truth and with Gaussian noise (no robust weights, no
outliers rejected), gives

    sigma_td^2 >= 1 / (H_tt - h^T H_ss^-1 h)        (s: every other variable)

for any unbiased estimator that uses the same measurements with the same noise model.
td_batch_error_s is that batch's own estimate less td_s (one Gauss-Newton step from the
truth): with td_s the truth, the td error an efficient estimator makes on this very noise
draw, to hold a run's error against (is it the data or the estimator?). So the
estimator's own final sigma over this bound is its information efficiency: (bound / sigma)^2
is the share of the recording's td information the window keeps (the rest is lost to
marginalisation with linearised, cut landmarks, to dropped non-keyframes and to rejected
observations). It also says whether a target is reachable: the mean |td error| of even an
efficient estimator is ~0.8 x the bound.

Only td is a time parameter here (no exposure slope, drift or line time), the extrinsic is
known, and only tracks whose point is triangulated consistently from the ground-truth camera
poses are used (min_parallax_deg, depth and a reprojection gate: a bad match is not
information). Points are triangulated, not taken from a simulator's truth, so that real
recordings (EuRoC with its ground truth) are treated alike.

The command prints the bound (and, with --run, the run's own final sigma and its efficiency)
and writes td_bound.json, and with --run td_bound.png: the bound over the recording's span
against the run's sigma over time. --gt gives the ground truth of a sequence that has none (real
EuRoC from `vio convert eqvio` with bench/data's V1_01 ground truth); IMU biases the ground
truth lacks are taken as constants from its motion against the IMU. td is the one the states
are cut at: --td-ms, else the
run's final estimate (the truth is unknown on a real recording; the bound hardly depends
on it), else the simulator's truth.json.

Why by hand and not a GTSAM marginal: a gtsam.Marginals of this graph (thousands of states,
one CustomFactor per observation) would evaluate ~10^5 Python callbacks and factor the
whole graph for one scalar; here the vision rows are the estimator's vectorised Jacobians and
td's marginal is one sparse LU solve (scipy.sparse.linalg.splu) on the assembled information.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

import gtsam
from gtsam.symbol_shorthand import B, V, X

from vio.errors import VioError
from vio.eval import metrics as M
from vio.estimator.imu_term import ImuTerm
from vio.estimator.vision import predicted_image_velocity
from vio.factors.camera import CameraModel
from vio.factors.imu import ImuBuffer, make_params
from vio.factors.reprojection import reprojection
from vio.pipeline import _frame_observations

STATE = 15                  # per frame: pose 6 (GTSAM tangent [rot, trans]), velocity 3, bias 6
# the gauge of the first state: position and yaw fixed (VIO cannot observe them); roll and
# pitch and the bias get the estimator's own priors (vio.estimator.core.initialise)
GAUGE_SIGMA = 1e-4
ROLL_PITCH_SIGMA = 0.01
# an observation is used when the track's point (triangulated from the ground-truth camera
# poses) fits it within this chi-square (2 dof, 99.9 %) at the pixel sigma; a track is
# refused when fewer than TRACK_MIN_FIT of its observations do (then it is not one point);
# the point is triangulated ROBUST_ROUNDS times, each from the observations the last fitted
TRACK_GATE_CHI2 = 13.8
TRACK_MIN_FIT = 0.5
ROBUST_ROUNDS = 3
# Gauss-Newton iterations refining each midpoint triangulation to the least-squares point
POINT_ITERATIONS = 3
# observations per chunk of the vision assembly (bounds the triplet arrays' memory)
ASSEMBLY_CHUNK = 200_000


def _interp_gt(gt, t_ns: np.ndarray):
    """Ground-truth body rotation, position, velocity and bias at t_ns (IMU clock, inside the
    ground truth's span): poses as `vio eval` interpolates them (vio.eval.metrics), a missing
    velocity from central differences of the positions, biases linear (zero when missing)."""
    ref = M.poses_from_groundtruth(gt)
    if ref.v is None:
        ref.v = np.gradient(ref.p, ref.t_s, axis=0)
    at = M.interpolate_poses(ref, t_ns.astype(np.float64) * 1e-9)
    tg = gt.t_ns.astype(np.float64) * 1e-9

    def lin(x):
        return np.zeros((t_ns.size, 3)) if x is None else np.column_stack(
            [np.interp(at.t_s, tg, x[:, k]) for k in range(3)])
    return at.R.as_matrix(), at.p, at.v, lin(gt.bg), lin(gt.ba)


def _triangulate(Rwc, pwc, xy, order_tracks, wt):
    """Midpoint triangulation per track (rows grouped by track: (starts, counts)) from camera
    rotations Rwc (n,3,3), centres pwc (n,3) and normalised observations xy (n,2), of the rows
    with weight wt (n,) 1. Returns the points (T,3) and the largest angle between two rays of
    each track [rad]."""
    starts, counts = order_tracks
    h = np.column_stack([xy, np.ones(xy.shape[0])])
    d = np.einsum("nij,nj->ni", Rwc, h)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    A = (np.eye(3)[None] - d[:, :, None] * d[:, None, :]) * wt[:, None, None]
    As = np.add.reduceat(A, starts, axis=0)
    bs = np.add.reduceat(np.einsum("nij,nj->ni", A, pwc), starts, axis=0)
    ok = np.isfinite(As).all((1, 2))
    ok[ok] = np.linalg.cond(As[ok]) < 1e8
    P = np.full((starts.size, 3), np.nan)
    P[ok] = np.linalg.solve(As[ok], bs[ok][:, :, None])[:, :, 0]
    # parallax: the angle between each ray and its track's mean ray, doubled (cheap, close to
    # the largest pairwise angle for the short arcs of a track)
    m = np.add.reduceat(d, starts, axis=0)
    m /= np.linalg.norm(m, axis=1, keepdims=True)
    ci = np.repeat(np.arange(starts.size), counts)
    ang = np.arccos(np.clip((d * m[ci]).sum(1), -1.0, 1.0))
    par = 2.0 * np.maximum.reduceat(ang, starts)
    return P, par


def _constant_bias(imu: ImuBuffer, ts: np.ndarray, R: np.ndarray, v: np.ndarray, gravity: float):
    """(gyro, accel) biases of a ground truth that has none (a TUM file, OpenVINS's vicon2gt):
    the median over consecutive frame pairs of the IMU mean minus what the ground truth's
    motion says it should read (rotation rate from the orientations, specific force from the
    velocity change less gravity). A real MEMS gyro bias (0.08 rad/s on V1_01) would otherwise
    put ~f x 0.08 px/s of false image velocity into every td Jacobian."""
    dg, da = [], []
    g = np.array([0.0, 0.0, -gravity])
    for k in range(ts.size - 1):
        gy, ac = imu.window(ts[k], ts[k + 1])
        dt = ts[k + 1] - ts[k]
        if not gy.shape[0] or dt <= 0:
            continue
        w_gt = gtsam.Rot3.Logmap(gtsam.Rot3(R[k].T @ R[k + 1])) / dt
        Rm = R[k] @ gtsam.Rot3.Expmap(0.5 * dt * w_gt).matrix()        # mid-interval attitude
        f_gt = Rm.T @ ((v[k + 1] - v[k]) / dt - g)
        dg.append(gy.mean(0) - w_gt)
        da.append(ac.mean(0) - f_gt)
    if not dg:
        return np.zeros(3), np.zeros(3)
    return np.median(dg, axis=0), np.median(da, axis=0)


def _refine_points(P, Rwc, pwc, xy, ci, starts, wt):
    """Gauss-Newton on each point's reprojection error over its observations of weight wt 1
    (rows grouped by point: ci the point of each row, starts the first row of each point); a
    point whose system is singular keeps its previous value."""
    for _ in range(POINT_ITERATIONS):
        Pc = np.einsum("nji,nj->ni", Rwc, P[ci] - pwc)
        z = Pc[:, 2:3]
        with np.errstate(invalid="ignore", divide="ignore"):
            r = Pc[:, :2] / z - xy
            Jc = np.zeros((ci.size, 2, 3))
            Jc[:, 0, 0] = Jc[:, 1, 1] = 1.0 / z[:, 0]
            Jc[:, :, 2] = -Pc[:, :2] / (z * z)
        J = np.einsum("nkj,nij->nki", Jc, Rwc) * wt[:, None, None]   # d r / d P_w = Jc Rwc^T
        r = r * wt[:, None]
        Hs = np.add.reduceat(np.einsum("nki,nkj->nij", J, J), starts, axis=0)
        gs = np.add.reduceat(np.einsum("nki,nk->ni", J, r), starts, axis=0)
        ok = np.isfinite(Hs).all((1, 2)) & np.isfinite(gs).all(1)
        ok[ok] = np.linalg.cond(Hs[ok]) < 1e12
        if not ok.any():
            break
        P = P.copy()
        P[ok] -= np.linalg.solve(Hs[ok], gs[ok][:, :, None])[:, :, 0]
    return P


def td_bound(seq, cfg: dict, td_s: float, pixel_sigma_px: float | None = None,
             span_s: float | None = None, at_s=(), progress: bool = False,
             frame_stride: int = 1, track_cut_s: float | None = None) -> dict:
    """The Cramer-Rao bound of td for `seq` (a loaded vio.datasets Sequence with ground truth
    and cam0/tracks.csv), its states at t_cam + td_s (the true td, t_imu = t_cam + td).
    pixel_sigma_px: the observation noise (default: the configuration's, the estimator's own
    assumption); span_s: only the first span_s seconds of frames; at_s: also the bound with
    the data up to each of these seconds after the first frame. Returns a dict (seconds).
    What a sliding window gives up, measured on the batch: frame_stride k keeps every k-th
    frame only (its observations and state; the IMU still spans the gaps), as keyframes
    ~k frames apart do; track_cut_s cuts every track into independent landmarks at
    multiples of that many seconds, as chunks marginalised with their first keyframe do."""
    from tqdm import tqdm
    if seq.gt is None:
        raise VioError("the td bound needs the sequence's ground truth (mav0/state_groundtruth_estimate0, or vio bound --gt)")
    if seq.tracks is None:
        raise VioError("the td bound needs cam0/tracks.csv (feature tracks), which this sequence does not have")
    sigma_px = float(cfg["vision"]["pixel_sigma_px"] if pixel_sigma_px is None else pixel_sigma_px)
    cam = CameraModel(seq.cam)
    focal = cam.focal
    sigma_n = sigma_px / focal
    t_ref = int(seq.imu.t_ns[0])
    imu = ImuBuffer((seq.imu.t_ns - t_ref) * 1e-9, seq.imu.gyro, seq.imu.accel,
                    gap_periods=cfg["imu"]["gap_periods"])
    frame_t_ns = seq.frames.t_ns.copy()
    tracks = seq.tracks
    obs = _frame_observations(seq, cam, "tracks", cfg, False)
    seq.tracks = tracks              # (the run's reader lets them go; the caller's seq keeps them)
    # frames whose state instant lies within the ground truth and the IMU
    t_state_ns = frame_t_ns + int(round(td_s * 1e9))
    inside = ((t_state_ns > seq.gt.t_ns[0]) & (t_state_ns < seq.gt.t_ns[-1])
              & (t_state_ns > seq.imu.t_ns[0]) & (t_state_ns < seq.imu.t_ns[-1]))
    fr = np.nonzero(inside)[0]
    if span_s is not None:
        fr = fr[(frame_t_ns[fr] - frame_t_ns[fr[0]]) * 1e-9 <= span_s + 1e-9]
    fr = fr[::max(1, int(frame_stride))]
    if fr.size < 3:
        raise VioError("the td bound needs at least 3 frames inside the ground truth and the IMU")
    F = fr.size
    R, p, v, bg, ba = _interp_gt(seq.gt, t_state_ns[fr])
    ts = (t_state_ns[fr] - t_ref) * 1e-9
    bias_from = "ground truth"
    if seq.gt.bg is None or seq.gt.ba is None:
        bg_c, ba_c = _constant_bias(imu, ts, R, v, float(cfg["imu"]["gravity"]))
        bg[:], ba[:] = bg_c, ba_c
        bias_from = "the ground truth's motion against the IMU (constant)"
    T_bc = gtsam.Pose3(np.asarray(seq.cam.T_BS, float))
    Rbc, tbc = T_bc.rotation().matrix(), T_bc.translation()
    Rwc = R @ Rbc
    pwc = p + R @ tbc

    # ---- observations: (frame slot, track, xy) of the frames used
    ws, tids, xys = [], [], []
    for k, f in enumerate(fr):
        ids, xy = obs[f][0], obs[f][1]
        ws.append(np.full(ids.size, k))
        tids.append(ids)
        xys.append(xy)
    w = np.concatenate(ws)
    tid = np.concatenate(tids)
    xy = np.concatenate(xys)
    if track_cut_s:
        t_rel = (frame_t_ns[fr] - frame_t_ns[fr[0]]) * 1e-9
        tid = tid * 1_000_000 + np.floor(t_rel[w] / float(track_cut_s)).astype(np.int64)
    order = np.lexsort((w, tid))
    w, tid, xy = w[order], tid[order], xy[order]
    uniq, starts, counts = np.unique(tid, return_index=True, return_counts=True)
    multi = counts >= 2
    ci = np.repeat(np.arange(uniq.size), counts)
    fits = np.ones(w.size, bool)
    # robust: triangulated from the observations that fit it, again (a bad match - an id
    # switch stays on the wrong feature for frames - pulls the first point)
    for _ in range(ROBUST_ROUNDS):
        wt = fits.astype(float)
        P, par = _triangulate(Rwc[w], pwc[w], xy, (starts, counts), wt)
        P = _refine_points(P, Rwc[w], pwc[w], xy, ci, starts, wt)
        Pc = np.einsum("nji,nj->ni", Rwc[w], P[ci] - pwc[w])
        with np.errstate(invalid="ignore", divide="ignore"):
            e2 = (((Pc[:, :2] / Pc[:, 2:3] - xy) / sigma_n) ** 2).sum(1)
        fits = e2 <= TRACK_GATE_CHI2
    vc = cfg["vision"]
    # an observation beyond the gate is left out (a bad match); a track with a point behind or
    # too near a camera that sees it, or with fewer than TRACK_MIN_FIT of its observations
    # fitting, is refused (not one point)
    in_depth = (Pc[:, 2] >= vc["min_depth_m"]) & (Pc[:, 2] <= vc["max_depth_m"])
    depth_bad = np.zeros(uniq.size, bool)
    np.logical_or.at(depth_bad, ci, ~in_depth & fits)
    frac_fit = np.bincount(ci, weights=fits, minlength=uniq.size) / counts
    good = (multi & ~depth_bad & (frac_fit >= TRACK_MIN_FIT) & np.isfinite(P).all(1)
            & (par >= np.deg2rad(vc["min_parallax_deg"])))
    use = good[ci] & fits
    good &= np.bincount(ci[use], minlength=uniq.size) >= 2
    use &= good[ci]
    w, xy, li = w[use], xy[use], ci[use]
    remap = -np.ones(uniq.size, np.int64)
    remap[good] = np.arange(int(good.sum()))
    li = remap[li]
    P = P[good]
    nL = P.shape[0]

    # image velocities of the td Jacobian: predicted from the true motion (no pixel noise)
    imu_term = ImuTerm(cfg["imu"], imu, seq.imu_calib)
    om = np.zeros((F, 3))
    for k in range(F):
        rates = imu_term.body_rates(ts[k], gtsam.imuBias.ConstantBias(ba[k], bg[k]))
        if rates is not None:
            om[k] = rates[0]
    vel = predicted_image_velocity(w, P[li], R, p, v, om, T_bc)

    # ---- the information matrix over [states (15 F), td (1), points (3 nL)]
    n_td = STATE * F
    N = n_td + 1 + 3 * nL

    def block(idx, Hb):
        """Hb (m, k, k) at the variables idx (m, k) as a sparse (N, N) matrix (sums repeats)."""
        k = idx.shape[1]
        return scipy.sparse.csr_matrix((Hb.ravel(), (np.repeat(idx, k, axis=1).ravel(),
                                                     np.tile(idx, (1, k)).ravel())), shape=(N, N))

    params = make_params(seq.imu_calib, cfg["imu"]["gravity"], cfg["imu"]["noise_scale"],
                         cfg["imu"]["integration_sigma"])
    vals = gtsam.Values()
    for k in range(F):
        vals.insert(X(k), gtsam.Pose3(gtsam.Rot3(R[k]), p[k]))
        vals.insert(V(k), v[k])
        vals.insert(B(k), gtsam.imuBias.ConstantBias(ba[k], bg[k]))
    cols = lambda k: np.arange(STATE * k, STATE * k + 15)       # noqa: E731  [X 6, V 3, B 6]
    imu_idx, imu_H, imu_g = [], [], []
    for k in tqdm(range(F - 1), desc="td bound: IMU", unit="frame", disable=not progress, leave=False):
        gap = imu.gap_within(ts[k], ts[k + 1])
        prm = params if gap <= 0 else imu_term.gap_params(gap)
        pim = imu.preintegrate(prm, gtsam.imuBias.ConstantBias(ba[k], bg[k]), ts[k], ts[k + 1])
        fct = gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim)
        A, b_ = fct.linearize(vals).jacobian()
        # the factor's keys in its own order, each the matching part of its state's 15 rows
        part = {X(j): slice(0, 6) for j in (k, k + 1)} | {V(j): slice(6, 9) for j in (k, k + 1)} \
            | {B(j): slice(9, 15) for j in (k, k + 1)}
        frame = {X(k): k, V(k): k, B(k): k, X(k + 1): k + 1, V(k + 1): k + 1, B(k + 1): k + 1}
        imu_idx.append(np.concatenate([cols(frame[key])[part[key]] for key in fct.keys()]))
        imu_H.append(A.T @ A)
        imu_g.append(A.T @ b_)           # GTSAM's linear factor is |A dx - b|^2: dx = H^-1 A'b
    imu_idx, imu_H, imu_g = np.array(imu_idx), np.array(imu_H), np.array(imu_g)
    # priors of the first state: gauge (position, and yaw: the rotation about the world z,
    # along R0^T z in the body tangent), roll/pitch, bias (the estimator's init sigmas)
    Hp = np.zeros((STATE, STATE))
    zb = R[0].T @ np.array([0.0, 0.0, 1.0])
    Hp[:3, :3] = (np.eye(3) - np.outer(zb, zb)) / ROLL_PITCH_SIGMA ** 2 + np.outer(zb, zb) / GAUGE_SIGMA ** 2
    Hp[3:6, 3:6] = np.eye(3) / GAUGE_SIGMA ** 2
    ic = cfg["init"]
    Hp[9:12, 9:12] = np.eye(3) / ic["bias_accel_sigma"] ** 2   # ConstantBias vector: [accel, gyro]
    Hp[12:15, 12:15] = np.eye(3) / ic["bias_gyro_sigma"] ** 2
    H_prior = block(np.arange(STATE)[None], Hp[None])

    def vision(sel):
        """The information of the observations sel (whitened rows [pose 6 | td | point 3])
        and its gradient -J' r at the truth."""
        out = scipy.sparse.csr_matrix((N, N))
        grad = np.zeros(N)
        for a0 in range(0, sel.size, ASSEMBLY_CHUNK):
            o = sel[a0:a0 + ASSEMBLY_CHUNK]
            ww, ll, n = w[o], li[o], o.size
            lin = reprojection(R[ww], p[ww], Rbc, tbc, P[ll], xy[o], vel[o], np.ones((n, 1)),
                               np.full(n, td_s), np.array([td_s]))
            J = np.concatenate([lin.J_pose, lin.J_theta, lin.J_point], axis=2) / sigma_n   # (n, 2, 10)
            idx = np.concatenate([STATE * ww[:, None] + np.arange(6)[None], np.full((n, 1), n_td),
                                  n_td + 1 + 3 * ll[:, None] + np.arange(3)[None]], axis=1)
            out = out + block(idx, np.einsum("nki,nkj->nij", J, J))
            np.add.at(grad, idx, -np.einsum("nki,nk->ni", J, lin.r / sigma_n))
        return out, grad

    def sigma_up_to(nf: int):
        """td's bound from the first nf frames: their states, IMU and observations of the
        points they see at least twice (a point seen once there has a rank-2 block: no
        information, and a singular system)."""
        early = w < nf
        early &= np.bincount(li[early], minlength=nL)[li] >= 2
        Hv, g = vision(np.nonzero(early)[0])
        H = H_prior + block(imu_idx[:nf - 1], imu_H[:nf - 1]) + Hv
        np.add.at(g, imu_idx[:nf - 1], imu_g[:nf - 1])
        seen = np.unique(li[early])
        rest = np.r_[np.arange(STATE * nf), n_td + 1 + (3 * seen[:, None] + np.arange(3)[None]).ravel()]
        H = H.tocsc()
        Hss = H[rest][:, rest].tocsc()
        h = H[rest, n_td].toarray().ravel()
        try:
            lu = scipy.sparse.linalg.splu(Hss)
        except RuntimeError as exc:      # singular: a direction no measurement pins
            raise VioError(f"the td bound's information matrix is singular ({exc}): too few frames or tracks") from exc
        info = float(H[n_td, n_td]) - float(h @ lu.solve(h))
        # the batch's own td: one Gauss-Newton step from the truth, td's part by the same
        # Schur complement (the error an efficient estimator makes on THIS noise draw)
        step = (float(g[n_td]) - float(h @ lu.solve(g[rest]))) / info if info > 0 else float("nan")
        return (float(1.0 / np.sqrt(info)) if info > 0 else float("inf")), info, step

    span = (frame_t_ns[fr] - frame_t_ns[fr[0]]) * 1e-9
    sig, info, step = sigma_up_to(F)
    out = {"sigma_td_bound_s": sig, "td_information_per_s2": info, "td_s": float(td_s),
           "td_batch_error_s": step, "bias_from": bias_from,
           "bias_gyro_rad_s": bg.mean(0).tolist(), "bias_accel_m_s2": ba.mean(0).tolist(),
           "pixel_sigma_px": sigma_px, "frames": int(F), "span_s": float(span[-1]),
           "tracks_used": int(nL), "tracks_refused": int(multi.sum() - nL),
           "observations": int(w.size), "at": []}
    for t in at_s:
        nf = int(np.searchsorted(span, t, side="right"))
        if 3 <= nf < F:
            out["at"].append({"t_s": float(span[nf - 1]), "sigma_td_bound_s": sigma_up_to(nf)[0]})
    return out


# the bound is drawn at this many instants of the span (one sparse factorisation each)
PLOT_POINTS = 10


def add_arguments(p):
    p.add_argument("sequence", help="sequence folder with ground truth and cam0/tracks.csv")
    p.add_argument("--gt", default=None, help="ground truth when the sequence has none: a EuRoC data.csv, a TUM file or a folder (as `vio eval --gt`)")
    p.add_argument("--run", default=None, help="a `vio run` of it: its final sigma is compared, td taken from it")
    p.add_argument("--td-ms", type=float, default=None, help="td the states are cut at [ms] (default: the run's final, else the simulator's truth)")
    p.add_argument("--pixel-sigma-px", type=float, default=None, help="observation noise [px] (default: the configuration's)")
    p.add_argument("--span-s", type=float, default=None, help="only the first seconds of frames")
    p.add_argument("--config", default=None, help="YAML overlaid on the default configuration (the run's noise model)")
    p.add_argument("--out", default=None, help="folder for td_bound.json/png (default: RUN, else the current folder)")


def _td_from(args, seq_dir: Path, summary):
    if args.td_ms is not None:
        return args.td_ms * 1e-3, "--td-ms"
    if summary is not None and summary.get("td_final_s") is not None:
        return float(summary["td_final_s"]), "the run's final estimate"
    truth = seq_dir.with_name(seq_dir.name + ".truth.json")
    if truth.is_file():
        return float(json.loads(truth.read_text())["td_true_s"]), truth.name
    raise VioError("say at which td to cut the states: --td-ms, or --run RUN (its final estimate)")


def main(args) -> int:
    from vio.configs.loader import load_config
    from vio.datasets.io import load_sequence
    from vio.eval.plots import td_bound_figure
    from vio.datasets.timefmt import td_words

    seq_dir = Path(args.sequence)
    summary = None
    if args.run is not None:
        sp = Path(args.run) / "summary.json"
        if not sp.is_file():
            raise VioError(f"{sp}: not found (is {args.run} a `vio run` output folder?)")
        summary = json.loads(sp.read_text())
    td_s, td_from = _td_from(args, seq_dir, summary)
    cfg = load_config(args.config)
    seq = load_sequence(seq_dir, repair=True)
    if args.gt is not None:
        from vio.datasets.types import GroundTruth
        from vio.eval.cli_eval import load_reference
        ref = load_reference(args.gt).gt
        seq.gt = GroundTruth(np.round(ref.t_s * 1e9).astype(np.int64), ref.p, ref.q, ref.v)
    rows = None
    at = ()
    if args.run is not None:
        rows = np.loadtxt(Path(args.run) / "td.csv", delimiter=",", comments="#", ndmin=2, usecols=(0, 1, 2))
        at = tuple(np.linspace(0, (seq.frames.t_ns[-1] - seq.frames.t_ns[0]) * 1e-9, PLOT_POINTS + 1)[1:-1])
    res = td_bound(seq, cfg, td_s, args.pixel_sigma_px, args.span_s, at_s=at, progress=True)
    res["td_from"] = td_from
    b = res["sigma_td_bound_s"]
    print(f"td bound (Cramer-Rao: a batch of every frame and whole tracks at the ground truth, "
          f"{res['pixel_sigma_px']:g} px): +-{b * 1e3:.3f} ms over {res['span_s']:.1f} s, "
          f"{res['tracks_used']} tracks; at {td_words(td_s)} ({td_from}); the batch's own td "
          f"from there: {res['td_batch_error_s'] * 1e3:+.3f} ms")
    if summary is not None:
        sig = float(summary["td_sigma_s"])
        res["run"] = {"td_sigma_s": sig, "efficiency": (b / sig) ** 2 if sig > 0 else None}
        if sig > 0:
            print(f"the run's final sigma {sig * 1e3:.3f} ms keeps {100 * (b / sig) ** 2:.0f} % of "
                  f"that information (an efficient estimator's mean |td error| ~ {0.8 * b * 1e3:.2f} ms)")
    out = Path(args.out) if args.out else Path(args.run) if args.run else Path(".")
    out.mkdir(parents=True, exist_ok=True)
    (out / "td_bound.json").write_text(json.dumps(res, indent=2, allow_nan=True))
    written = [out / "td_bound.json"]
    if rows is not None and rows.size:
        t0 = rows[0, 0]
        pts = [(a["t_s"], a["sigma_td_bound_s"]) for a in res["at"]] + [(res["span_s"], b)]
        written.append(td_bound_figure(out / "td_bound.png", rows[:, 0] - t0, rows[:, 2], pts))
    print("wrote " + ", ".join(str(p) for p in written))
    return 0
