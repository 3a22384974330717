"""Tests of the image front end (vio.frontend) against exact truth.

Two sources of images: (1) vio.datasets.sim.plane, a textured plane seen by a moving camera, where
the true position of ANY tracked point follows from where its track started (so KLT drift and
velocity errors are measured exactly, with both camera models); (2) the project's simulator
(vio.datasets.sim, images=True), where each tracked id is associated with the nearest true
landmark projection in its first frame and then checked along the whole track.
"""
from __future__ import annotations

import numpy as np
import pytest

from vio.errors import VioError
from vio.datasets.types import CameraFrames, ImuCalib, ImuData, Sequence
from vio.factors.camera import CameraModel
from vio.configs.loader import load_config
from vio.frontend import (FrameTracks, KltFrontend, frontend_config, track_sequence,
                          velocities_from_tracks, write_tracks_csv)
from vio.datasets.sim.plane import PlaneScene, default_calib

DEFAULTS = load_config(None)["frontend"]      # configs/default.yaml: the front end has no defaults of its own

RATE_HZ = 20.0


# ----------------------------------------------------------------------------- plane scene
@pytest.fixture(scope="module")
def radtan_scene():
    cam = CameraModel(default_calib("radial-tangential"))
    return PlaneScene(cam, seed=3)


@pytest.fixture(scope="module")
def equi_scene():
    cam = CameraModel(default_calib("equidistant"))
    return PlaneScene(cam, seed=4)


def render_run(scene, n=30, speed=1.5, gain=None, blur_px=0.0, seed=0):
    """Render n frames: list of (t_ns, image, R, C)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        t = k / RATE_HZ
        R, C = scene.pose(t, speed=speed)
        g = 1.0 if gain is None else gain(k)
        out.append((int(round(t * 1e9)), scene.render(R, C, gain=g, blur_px=blur_px, rng=rng), R, C))
    return out


def track_and_score(scene, frames, config=None):
    """Run the front end; compare every observation with the truth of its track's start point.
    Returns dict with per-observation pixel errors, velocity errors and the frame outputs."""
    fe = KltFrontend(scene.camera, config or {})
    start = {}                        # track id -> plane point
    errs, vel_err, vel_true, outs = [], [], [], []
    prev_pose = None
    for t_ns, img, R, C in frames:
        ft = fe.process(t_ns, img)
        outs.append(ft)
        for i, tid in enumerate(ft.track_id.tolist()):
            if tid not in start:
                start[tid] = scene.plane_point(R, C, ft.uv[i:i + 1])[0]
        XY = np.array([start[i] for i in ft.track_id.tolist()]).reshape(-1, 2)
        uv_t, xy_t = scene.project(R, C, XY)
        old = ft.age > 1
        errs.append(np.linalg.norm(uv_t - ft.uv, axis=1)[old])
        if prev_pose is not None and old.any():
            _, xy_p = scene.project(*prev_pose, XY[old])
            v = (xy_t[old] - xy_p) / ((t_ns - outs[-2].t_ns) * 1e-9)
            vel_true.append(v)
            vel_err.append(ft.vel_xy[old] - v)
        prev_pose = (R, C)
    return {"err": np.concatenate(errs), "vel_err": np.concatenate(vel_err),
            "vel_true": np.concatenate(vel_true), "frames": outs, "fe": fe}


@pytest.fixture(scope="module")
def radtan_result(radtan_scene):
    return track_and_score(radtan_scene, render_run(radtan_scene, n=30))


def test_tracks_follow_the_true_points(radtan_result):
    err = radtan_result["err"]
    assert err.size > 2000
    assert np.median(err) < 0.5, np.median(err)
    assert np.percentile(err, 90) < 1.5


def test_velocity_matches_true_image_velocity(radtan_result):
    vt = np.linalg.norm(radtan_result["vel_true"], axis=1)
    ve = np.linalg.norm(radtan_result["vel_err"], axis=1)
    big = vt > 0.05                    # > ~1.1 px per frame
    assert big.sum() > 1000
    assert np.median(ve[big] / vt[big]) < 0.10


def test_new_tracks_have_zero_velocity_and_age_one(radtan_result):
    frames = radtan_result["frames"]
    assert np.all(frames[0].age == 1)
    seen = set()
    for ft in frames:
        assert isinstance(ft, FrameTracks)
        assert ft.track_id.dtype == np.int64 and ft.age.dtype == np.int64
        assert len(np.unique(ft.track_id)) == len(ft)          # one row per id per frame
        new = np.array([i not in seen for i in ft.track_id.tolist()], bool)
        np.testing.assert_array_equal(new, ft.age == 1)          # a lost id never comes back
        assert np.all(ft.vel_xy[new] == 0.0)
        assert np.all(np.linalg.norm(ft.vel_xy[~new], axis=1) > 0)
        seen.update(ft.track_id.tolist())


def test_features_are_well_spread_and_replenished(radtan_result, radtan_scene):
    cam = radtan_scene.camera
    r = DEFAULTS["min_distance_px"]
    for ft in radtan_result["frames"][1:]:
        assert len(ft) >= 0.9 * DEFAULTS["max_features"]
        d = np.linalg.norm(ft.uv[:, None] - ft.uv[None], axis=2)
        d[np.diag_indices(len(ft))] = np.inf
        assert d.min() >= 0.8 * r
        cells = set(zip((4 * ft.uv[:, 0] // cam.width).astype(int).tolist(),
                        (4 * ft.uv[:, 1] // cam.height).astype(int).tolist()))
        assert len(cells) >= 14            # of a 4x4 grid
    # tracks live long enough to be useful, and lost ones are replaced by new ids
    frames = radtan_result["frames"]
    assert np.median(frames[-1].age) >= 10
    assert frames[-1].track_id.max() >= DEFAULTS["max_features"]


def test_fisheye_camera(equi_scene):
    res = track_and_score(equi_scene, render_run(equi_scene, n=25, speed=1.5, seed=1))
    assert np.median(res["err"]) < 0.5
    vt = np.linalg.norm(res["vel_true"], axis=1)
    ve = np.linalg.norm(res["vel_err"], axis=1)
    big = vt > 0.05
    assert big.sum() > 500
    assert np.median(ve[big] / vt[big]) < 0.10


def _survival(frames, k):
    before, after = set(frames[k - 1].track_id.tolist()), set(frames[k].track_id.tolist())
    return len(before & after) / len(before)


@pytest.mark.parametrize("step", [0.35, 1.6])
def test_exposure_swing(radtan_scene, step):
    """A sudden brightness change at frame 10 (auto-exposure step) plus a slow swing: tracks
    survive the step and stay accurate. Without photometric normalisation they do not."""
    def gain(k):
        return (1.0 if k < 10 else step) * (0.85 + 0.15 * np.sin(0.5 * k))
    frames = render_run(radtan_scene, n=16, gain=gain, seed=2)
    res = track_and_score(radtan_scene, frames)
    assert _survival(res["frames"], 10) > 0.85
    assert np.median(res["err"]) < 0.5
    raw = track_and_score(radtan_scene, frames, {"normalize": False, "clahe": False})
    assert _survival(raw["frames"], 10) < 0.3


def test_motion_blur_degrades_gracefully(radtan_scene):
    res = track_and_score(radtan_scene, render_run(radtan_scene, n=16, blur_px=9.0, seed=5))
    assert min(len(ft) for ft in res["frames"]) >= 0.8 * DEFAULTS["max_features"]
    assert np.median(res["err"]) < 1.0
    assert _survival(res["frames"], 15) > 0.8


def test_noise_frame_loses_tracks_instead_of_corrupting_them(radtan_scene):
    """A frame of pure noise (a glitch): the tracks are lost rather than moved onto noise, no
    noise 'corners' are taken as features, and the next good frame restarts tracking."""
    frames = render_run(radtan_scene, n=7)
    fe = KltFrontend(radtan_scene.camera, {})
    for t_ns, img, _, _ in frames[:5]:
        fe.process(t_ns, img)
    noise = np.random.default_rng(7).normal(128, 20, img.shape).clip(0, 255).astype(np.uint8)
    ft = fe.process(frames[5][0], noise)
    assert len(ft) < 0.1 * DEFAULTS["max_features"]
    ft = fe.process(frames[6][0], frames[6][1])
    assert len(ft) >= 0.9 * DEFAULTS["max_features"]


def test_ransac_rejects_wrong_matches(radtan_scene):
    """Two views of random 3D points with 20% of the matches replaced by wrong ones."""
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-3, 3, 150), rng.uniform(-2, 2, 150), rng.uniform(3, 12, 150)])
    xy0 = X[:, :2] / X[:, 2:]
    R, t = np.eye(3), np.array([0.3, 0.05, 0.1])
    X1 = X @ R.T + t
    xy1 = X1[:, :2] / X1[:, 2:]
    bad = rng.random(150) < 0.2
    xy1[bad] += rng.normal(0, 20, (bad.sum(), 2)) / radtan_scene.camera.focal
    inl = KltFrontend(radtan_scene.camera, {})._ransac(xy0, xy1)
    assert inl[~bad].mean() > 0.95
    assert (~inl[bad]).mean() > 0.9


def test_config_is_checked():
    with pytest.raises(VioError, match="max_feature"):
        frontend_config({"max_feature": 100})
    assert frontend_config({"frontend": {"max_features": 80}})["max_features"] == 80
    assert frontend_config(None) == load_config(None)["frontend"]


def test_bad_input_is_an_error(radtan_scene):
    fe = KltFrontend(radtan_scene.camera, {})
    img = np.zeros((radtan_scene.camera.height, radtan_scene.camera.width), np.uint8)
    fe.process(1000, img)
    with pytest.raises(VioError, match="not after"):
        fe.process(1000, img)
    with pytest.raises(VioError, match="752x480"):
        fe.process(2000, img[:100])
    with pytest.raises(VioError, match="8-bit"):
        fe.process(2000, img.astype(np.uint16))


def _sequence(cam_calib, t_ns, paths):
    imu = ImuData(t_ns=np.zeros(0, np.int64), gyro=np.zeros((0, 3)), accel=np.zeros((0, 3)))
    return Sequence(root=None, imu=imu, frames=CameraFrames(t_ns=np.asarray(t_ns, np.int64), paths=paths),
                    cam=cam_calib, imu_calib=ImuCalib())


def test_track_sequence_from_pngs_writes_tracks_csv_and_debug_frames(radtan_scene, tmp_path):
    import cv2
    from vio.datasets.io import load_tracks_csv

    frames = render_run(radtan_scene, n=12)
    paths = []
    for t_ns, img, _, _ in frames:
        p = tmp_path / "data" / f"{t_ns}.png"
        p.parent.mkdir(exist_ok=True)
        cv2.imwrite(str(p), img)
        paths.append(p)
    seq = _sequence(radtan_scene.camera.calib, [f[0] for f in frames], paths)
    tracks, outs = track_sequence(seq, {}, progress=False, debug_dir=tmp_path / "debug",
                                  debug_every=5, tracks_csv=tmp_path / "tracks.csv",
                                  return_frames=True)
    # the table is exactly the frame-by-frame output
    ref = KltFrontend(radtan_scene.camera, {})
    rows = [ref.process(t, img) for t, img, _, _ in frames]
    assert len(tracks) == sum(len(r) for r in rows)
    np.testing.assert_array_equal(tracks.track_id, np.concatenate([r.track_id for r in rows]))
    np.testing.assert_allclose(tracks.uv, np.vstack([r.uv for r in rows]))
    # tracks.csv reads back with the project's reader
    back = load_tracks_csv(tmp_path / "tracks.csv", frame_t_ns=seq.frames.t_ns)
    assert (tmp_path / "tracks.csv").read_text().startswith("#timestamp [ns],track_id,u [px],v [px]\n")
    order = np.lexsort((tracks.track_id, tracks.t_ns))
    np.testing.assert_array_equal(back.t_ns, tracks.t_ns[order])
    np.testing.assert_array_equal(back.track_id, tracks.track_id[order])
    np.testing.assert_allclose(back.uv, tracks.uv[order], atol=1e-4)
    assert write_tracks_csv(tmp_path / "again.csv", tracks).read_text() == (tmp_path / "tracks.csv").read_text()
    # velocities recomputed from the table match the front end's own
    xy, vel = velocities_from_tracks(tracks, radtan_scene.camera)
    np.testing.assert_allclose(vel, np.vstack([o.vel_xy for o in outs]), atol=1e-9)
    np.testing.assert_allclose(xy, np.vstack([o.xy for o in outs]), atol=1e-9)
    # debug frames 0, 5, 10 as colour PNGs
    pngs = sorted((tmp_path / "debug").glob("*.png"))
    assert [p.name for p in pngs] == ["frame_000000.png", "frame_000005.png", "frame_000010.png"]
    vis = cv2.imread(str(pngs[1]), cv2.IMREAD_UNCHANGED)
    assert vis.shape == (radtan_scene.camera.height, radtan_scene.camera.width, 3)
    assert np.any(vis[..., 0] != vis[..., 1])          # something was drawn in colour


def test_missing_image_is_a_clear_error(radtan_scene, tmp_path):
    seq = _sequence(radtan_scene.camera.calib, [0, 50_000_000], [tmp_path / "nope.png", None])
    with pytest.raises(VioError, match="nope.png"):
        track_sequence(seq, {}, progress=False)


def test_subpixel_refinement_finds_blob_centres_and_corners():
    from vio.frontend import refine_subpixel
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:41, 0:41].astype(float)
    for sigma in (1.2, 2.0, 3.5):                  # the simulator's blob sizes
        for _ in range(5):
            c = rng.uniform(18, 22, 2)
            img = 90 + 60 * np.exp(-((x - c[0]) ** 2 + (y - c[1]) ** 2) / (2 * sigma ** 2))
            img = np.clip(img + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8)
            uv, fit = refine_subpixel(img, np.round(c)[None] + rng.uniform(-1, 1, 2), max_shift=3)
            assert np.linalg.norm(uv[0] - c) < 0.2
            assert fit[0] < 1.0
    # an axis-aligned corner at a known sub-pixel position (area-sampled), blurred
    import cv2
    c = np.array([20.3, 19.6])
    up = ((np.mgrid[0:41 * 8, 0:41 * 8] + 0.5) / 8 - 0.5)
    sq = ((up[1] > c[0]) & (up[0] > c[1])).astype(np.float32)
    img = cv2.GaussianBlur(cv2.resize(sq, (41, 41), interpolation=cv2.INTER_AREA), (0, 0), 0.8)
    img = np.clip(60 + 120 * img, 0, 255).astype(np.uint8)
    uv, fit = refine_subpixel(img, np.array([[21.0, 19.0]]), radius=4, max_shift=3)
    ocv = cv2.cornerSubPix(img, np.array([[[21.0, 19.0]]], np.float32), (4, 4), (-1, -1),
                           (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-3)).ravel()
    assert np.linalg.norm(uv[0] - ocv) < 0.05       # the same corner model as OpenCV's
    assert np.linalg.norm(uv[0] - c) < 0.3          # (both carry the blurred-corner bias)


def test_noise_sigma_estimate():
    from vio.frontend import noise_sigma
    rng = np.random.default_rng(1)
    for s in (1.0, 3.0, 8.0):
        img = np.clip(np.rint(120 + s * rng.standard_normal((240, 320))), 0, 255).astype(np.uint8)
        assert abs(noise_sigma(img) - s) < 0.1 * s + 0.15


# ----------------------------------------------------------------------------- simulator
def _simulate(**kw):
    from vio.datasets.sim import core
    return core.simulate(seed=1, images=True, duration=4.0, still_start_s=0.3, **kw)


def _run_on_sim(sim, config=None):
    from vio.eval.frontend_eval import score_against_simulation
    fe = KltFrontend(CameraModel(sim.seq.cam), config or {})
    frames = [fe.process(int(sim.seq.frames.t_ns[k]), sim.images[k]) for k in range(len(sim.seq.frames))]
    return fe, score_against_simulation(frames, sim)


@pytest.fixture(scope="module")
def sim_slalom():
    """Ground robot weaving at 2 m/s under auto-exposure (1 -> 20 -> 1 ms within 3.6 s)."""
    return _simulate(route="slalom", speed=2.0, exposure="auto")


@pytest.fixture(scope="module")
def sim_figure8():
    return _simulate(route="figure8", speed=1.5, exposure="auto")


@pytest.fixture(scope="module")
def sim_scores(sim_slalom, sim_figure8):
    return {"slalom": _run_on_sim(sim_slalom), "figure8": _run_on_sim(sim_figure8)}


@pytest.mark.parametrize("route", ["slalom", "figure8"])
def test_sim_tracks_match_true_projections(sim_scores, route):
    s = sim_scores[route][1]
    assert s["obs_associated"] > 0.8, s          # tracked observations tied to a landmark
    assert s["px_err_median"] < 0.5, s
    assert s["px_err_p90"] < 2.5, s


@pytest.mark.parametrize("route", ["slalom", "figure8"])
def test_sim_velocity_matches_true_image_velocity(sim_scores, route):
    s = sim_scores[route][1]
    assert s["n_vel"] > 1000
    assert s["vel_rel_err_median"] < 0.10, s


@pytest.mark.parametrize("route", ["slalom", "figure8"])
def test_sim_ids_are_stable(sim_scores, route):
    s = sim_scores[route][1]
    assert s["id_switch_rate"] < 0.03, s         # an id does not jump to another landmark
    assert s["off_track_rate"] < 0.15, s         # ... nor drift off its own
    assert s["duplicate_rate"] < 0.01, s         # a landmark is not tracked twice
    assert s["features_per_frame"] > 90, s


@pytest.mark.parametrize("route", ["slalom", "figure8"])
def test_sim_front_end_adds_no_time_offset(sim_scores, route):
    """Tracking lag would look like a td of its own: the pixel errors projected on the true
    image motion must not amount to a time shift (|bias| well below a millisecond)."""
    s = sim_scores[route][1]
    assert abs(s["time_bias_ms"]) < 0.3, s
    # nor one that moves with exposure (motion blur), which would fake the 'exposure' effect
    assert len(s["time_bias_by_exposure"]) >= 3, s
    assert all(abs(b) < 0.8 for b in s["time_bias_by_exposure"].values()), s


def test_sim_auto_exposure_needs_the_gain_normalisation(sim_slalom, sim_scores):
    """Under the simulator's auto-exposure swing the default front end keeps its tracks; the
    same tracker without gain normalisation loses them (forward-backward failures, re-detected
    under new ids), so the normalisation is doing the work."""
    fe_raw, raw = _run_on_sim(sim_slalom, {"normalize": False})
    fe, s = sim_scores["slalom"]
    assert fe.counters["lost_fb"] < 0.5 * fe_raw.counters["lost_fb"], (fe.counters, fe_raw.counters)
    assert fe.counters["detected"] < 0.7 * fe_raw.counters["detected"]
    assert s["track_len_median"] > 2 * raw["track_len_median"], (s, raw)


@pytest.mark.slow
def test_full_run_with_klt_recovers_injected_td_sign(tmp_path):
    """simulate (td = -12 ms: camera stamps 12 ms late) -> write images -> vio run with the KLT
    front end -> td has the right sign and size."""
    from vio import pipeline
    from vio.datasets.sim import core
    sim = core.simulate(route="figure8", speed=2.0, duration=8.0, seed=0, images=True,
                        exposure="auto", effects=["time_offset:td_ms=-12"])
    root = sim.write(tmp_path / "seq")
    summary = pipeline.run_sequence(root, tmp_path / "run", frontend="klt", progress=False)
    td = summary["td_final_s"]
    assert -0.018 < td < -0.006, summary.get("td_final_words", td)
