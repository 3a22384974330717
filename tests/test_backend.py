"""The back end on short simulated sequences with known truth: an injected td is recovered
with the right sign (t_imu = t_cam + td), fixed mode leaves td alone, a park is `held`
without td or position drifting, and a straight corridor (td unobservable) never yields a
confident td. Sequences are short to keep CI fast; the long figures are in bench/."""
import json
import subprocess
import sys

import re

import numpy as np
import pytest

from vio.pipeline import run_sequence
from vio.datasets.io import load_sequence
from vio.datasets.sim import simulate


def _td_csv(run):
    rows = [l.strip().split(",") for l in open(run / "td.csv") if not l.startswith("#")]
    t = np.array([float(r[0]) for r in rows])
    td = np.array([float(r[1]) for r in rows])
    sig = np.array([float(r[2]) for r in rows])
    st = np.array([r[4] for r in rows])
    return t, td, sig, st


@pytest.fixture(scope="module")
def slalom_late(tmp_path_factory):
    """Camera stamps 30 ms late: td = -30 ms, found from td_init = 0 (needs re-cutting)."""
    d = tmp_path_factory.mktemp("slalom") / "seq"
    simulate(route="slalom", speed=3.4, duration=12.0, seed=3,
             effects=["time_offset:td_ms=-30"]).write(d)
    return d


def test_injected_td_recovered_with_right_sign(slalom_late, tmp_path):
    s = run_sequence(slalom_late, tmp_path / "run", td_mode="online", td_init_ms=0.0, progress=False)
    assert s["td_final_s"] < 0, "camera stamps are late: td must be negative"
    assert abs(s["td_final_s"] - (-0.030)) < 1.5e-3
    assert s["td_sigma_s"] < 1e-3
    assert s["status_counts"]["estimating"] > 0.6 * s["frames"]
    # 150 tracks a frame: no kept landmarks (window.kept_landmarks_max_tracks)
    assert s["kept_landmarks"] == 0 and s["median_tracks_per_frame"] > 60
    assert s["counters"]["landmarks_kept"] == 0
    # (default) the window is solved at keyframes: a frame the next one drops is propagated,
    # not solved, and its observations stay as a satellite's
    assert s["counters"]["frames_propagated"] > 0.25 * s["frames"], s["counters"]
    assert s["counters"]["satellites"] > 0.25 * s["frames"], s["counters"]
    c = s["counters"]                     # no floor (default): the flying points' refusals
    assert c["lm_tries_refused"] > 0.5 * c["lm_iterations"], c
    # the words: the signed td, its sigma, and "late" by the same number (about the 30 ms
    # injected), exactly as printed
    td_ms, sig_ms = 1e3 * s["td_final_s"], 1e3 * s["td_sigma_s"]
    assert s["td_final_words"] == (f"td = -{-td_ms:.2f} ± {sig_ms:.2f} ms "
                                   f"(camera stamps are {-td_ms:.2f} ms late)"), s["td_final_words"]
    m = re.fullmatch(r"td = -(\d+\.\d\d) ± \d+\.\d\d ms \(camera stamps are (\d+\.\d\d) ms late\)",
                     s["td_final_words"])
    assert m and m.group(1) == m.group(2) and abs(float(m.group(2)) - 30.0) < 1.5, s["td_final_words"]
    t, td, sig, st = _td_csv(tmp_path / "run")
    assert set(st) <= {"estimating", "held"}
    assert len(t) == s["frames"]
    traj = np.loadtxt(tmp_path / "run" / "trajectory.tum")
    assert traj.shape == (s["frames"], 8)
    # cov.npz: each frame's pose covariance with the pose it belongs to (the estimate at that
    # frame); the newest frame's is the trajectory's last pose (nothing refined it since)
    from scipy.spatial.transform import Rotation
    z = np.load(tmp_path / "run" / "cov.npz")
    T = z["pose"]
    assert T.shape == (len(z["t_s"]), 3, 4) and len(z["t_s"]) > 0.9 * s["frames"]
    assert np.abs(T[:, :, :3] @ np.transpose(T[:, :, :3], (0, 2, 1)) - np.eye(3)).max() < 1e-9
    np.testing.assert_allclose(T[-1, :, 3], traj[-1, 1:4], atol=1e-6)
    np.testing.assert_allclose(Rotation.from_quat(traj[-1, 4:8]).as_matrix(), T[-1, :, :3], atol=1e-6)


@pytest.mark.parametrize("td_s, sigma_s, words", [
    # t_imu = t_cam + td: a negative td is a camera whose stamps are late, a positive one early
    (-0.012, None, "td = -12.00 ms (camera stamps are 12.00 ms late)"),
    (0.008, 0.0001, "td = +8.00 ± 0.10 ms (camera stamps are 8.00 ms early)"),
    (-0.0123, 0.00024, "td = -12.30 ± 0.24 ms (camera stamps are 12.30 ms late)"),
    (0.000001, None, "td = +0.00 ms (camera and IMU stamps agree)"),
    (None, None, "td unknown"),
])
def test_td_words_say_late_for_negative_and_early_for_positive(td_s, sigma_s, words):
    from vio.datasets.timefmt import td_words
    assert td_words(td_s, sigma_s) == words


def test_landmark_damping_floor_stops_refused_lm_tries(slalom_late, tmp_path):
    """window.landmark_damping_floor: points with almost no depth information get a damped
    step, and the LM tries that a flying point made fail mostly go (without the floor, the
    default, 384 refused tries for 516 iterations on this sequence; with 1e-2, 34)."""
    s = run_sequence(slalom_late, tmp_path / "run", td_mode="online", td_init_ms=0.0, progress=False,
                     window={"landmark_damping_floor": 1e-2})
    c = s["counters"]
    print("LM iterations", c["lm_iterations"], "refused tries", c["lm_tries_refused"])
    assert c["lm_tries_refused"] < 0.15 * c["lm_iterations"], c
    assert abs(s["td_final_s"] - (-0.030)) < 1.5e-3


def test_parked_tilt_is_as_uncertain_as_the_accelerometer_bias_makes_it(tmp_path):
    """While still, roll/pitch and the horizontal accelerometer bias are one unknown (the
    accelerometer measures their sum): the parked keyframes' tilt sigma must be the analytic
    combination of the tilt prior and the bias prior through gravity,
    1/sqrt(1/s_rp^2 + g^2/s_ba^2) (8.97 mrad with the defaults). Holding the parked frames
    to a constant copy of an estimate instead claimed 0.5 mrad (1 mrad/sqrt(N))."""
    from vio.configs.loader import load_config
    from vio.estimator.core import GAUGE_SIGMA_ROLL_PITCH_STATIC
    cfg = load_config(None)
    s_ba, g = cfg["init"]["bias_accel_sigma"], cfg["imu"]["gravity"]
    expect = 1.0 / np.sqrt(GAUGE_SIGMA_ROLL_PITCH_STATIC ** -2 + (g / s_ba) ** 2)
    sim = simulate(route="figure8", speed=2.0, duration=2.0, seed=1, effects=["time_offset:td_ms=-12"])
    sim.write(tmp_path / "seq")
    (p0, p1) = sim.truth["still_intervals_ns"][0]            # the still start
    run_sequence(tmp_path / "seq", tmp_path / "run", td_mode="online", td_init_ms=0.0, progress=False)
    z = np.load(tmp_path / "run" / "cov.npz")
    still = (z["t_s"] > p0 * 1e-9 + 0.2) & (z["t_s"] < p1 * 1e-9)
    assert still.sum() >= 5
    sig = np.sqrt(z["pose_cov"][still][:, [0, 1], [0, 1]])      # body x/y: level while parked
    print("parked tilt sigma [mrad]", np.round(sig * 1e3, 2).tolist(), "analytic", round(expect * 1e3, 2))
    # never more confident than the analytic value, and it once the IMU has related the
    # parked frames (the first ones still carry the tilt prior alone: 10 mrad)
    assert np.all(sig > 0.97 * expect), (sig, expect)
    assert np.all(np.abs(sig[-5:] / expect - 1) < 0.03), (sig, expect)


def test_frame_left_unsolved_is_the_imu_prediction_with_gtsam_marginal_covariance(tmp_path, monkeypatch):
    """window.max_iterations_not_keyframe = 0: a frame the next one drops as no keyframe is
    not solved. Its pose must be the IMU prediction from the keyframe before it, and its
    pose covariance GTSAM's own marginal (gtsam.Marginals) of a graph holding that
    keyframe's joint Gaussian [pose, velocity, bias] and the IMU factor between them; its
    td is the last solve's."""
    import gtsam
    from gtsam.symbol_shorthand import B, V, X
    from vio.estimator import core
    orig = core.Estimator._propagated
    checks = []

    def checked(self):
        a, b = self.window[-2], self.window[-1]
        res = orig(self)
        if res is None or len(checks) >= 4:
            return res
        f = next(f for f, k, t in self.factors.items if t == "imu" and k == {a.id, b.id})
        keys = [X(a.id), V(a.id), B(a.id)]
        U = np.linalg.cholesky(np.linalg.inv(self._newest_cov[1])).T      # info = U'U
        gauss = gtsam.JacobianFactor(keys[0], U[:, :6], keys[1], U[:, 6:9], keys[2], U[:, 9:],
                                     np.zeros(15), gtsam.noiseModel.Unit.Create(15))
        graph = gtsam.NonlinearFactorGraph()
        graph.push_back(gtsam.LinearContainerFactor(gauss, self.values))
        graph.push_back(f)
        ref_cov = gtsam.Marginals(graph, self.values).marginalCovariance(X(b.id))
        pim = f.preintegratedMeasurements()
        pred = pim.predict(gtsam.NavState(self.values.atPose3(X(a.id)), self.values.atVector(V(a.id))),
                           self.values.atConstantBias(B(a.id))).pose()
        checks.append((res, ref_cov, pred.matrix(), float(self.theta()[0])))
        return res

    monkeypatch.setattr(core.Estimator, "_propagated", checked)
    sim = simulate(route="figure8", speed=2.0, duration=6.0, seed=2, effects=["time_offset:td_ms=-12"])
    sim.write(tmp_path / "seq")
    cfg = {"window": {"max_iterations_not_keyframe": 0}}
    # td fixed (at its true value): every passing frame can be propagated
    s = run_sequence(tmp_path / "seq", tmp_path / "run", config=cfg, td_mode="fixed", td_init_ms=-12.0,
                     progress=False)
    assert s["counters"]["frames_propagated"] > 0.2 * s["frames"], s["counters"]
    assert s["counters"]["frames_propagated"] <= s["counters"]["frames_dropped_not_keyframe"] + 1
    assert len(checks) == 4
    for res, ref_cov, pred, td in checks:
        np.testing.assert_allclose(res.pose_cov, ref_cov, rtol=1e-6, atol=1e-14)
        # the two preintegrations (a -> dropped frame -> b, and a -> b) cut the same samples
        np.testing.assert_allclose(res.pose[:3, 3], pred[:3, 3], atol=1e-5)
        np.testing.assert_allclose(res.pose[:3, :3], pred[:3, :3], atol=1e-6)
        assert res.td == td == -0.012 and res.status == "fixed"
    # td online: only once td is known to PROPAGATE_MAX_TD_SIGMA_S (not in these 6 s' first
    # seconds), and td is still found (the default, 1, never propagates: every other test)
    so = run_sequence(tmp_path / "seq", tmp_path / "run_on", config=cfg, td_mode="online", td_init_ms=0.0,
                      progress=False)
    assert so["counters"]["frames_propagated"] < 0.5 * s["counters"]["frames_propagated"]
    assert abs(so["td_final_s"] + 0.012) < 1.5e-3, so["td_final_words"]


def test_fixed_mode_leaves_td_at_its_value(slalom_late, tmp_path):
    s = run_sequence(slalom_late, tmp_path / "run", td_mode="fixed", td_init_ms=-7.5, progress=False)
    t, td, sig, st = _td_csv(tmp_path / "run")
    assert np.all(td == pytest.approx(-7.5e-3, abs=1e-12))
    assert set(st) == {"fixed"}
    assert s["td_final_s"] == pytest.approx(-7.5e-3, abs=1e-12)


def test_park_is_held_and_does_not_drift(tmp_path):
    seq = tmp_path / "dpd"
    sim = simulate(route="drive_park_drive", speed=2.5, duration=18.0, seed=2,
                   effects=["time_offset:td_ms=-10"])
    sim.write(seq)
    run_sequence(seq, tmp_path / "run", progress=False)
    t, td, sig, st = _td_csv(tmp_path / "run")
    (a, b), = [iv for iv in sim.truth["still_intervals_ns"] if iv[1] - iv[0] > 4e9 and iv[0] > sim.truth["t0_ns"] + 2e9]
    # frames well inside the park (td.csv stamps are in the IMU clock)
    m = (t > a * 1e-9 + 0.5) & (t < b * 1e-9 - 0.5)
    assert m.sum() > 40
    assert np.mean(st[m] == "held") > 0.95
    assert np.ptp(td[m]) < 1e-4
    # the held sigma grows (random walk), it is not frozen
    assert sig[m][-1] > sig[m][0]
    traj = np.loadtxt(tmp_path / "run" / "trajectory.tum")
    mt = (traj[:, 0] > a * 1e-9 + 0.5) & (traj[:, 0] < b * 1e-9 - 0.5)
    drift = np.linalg.norm(traj[mt, 1:4] - traj[mt][0, 1:4], axis=1).max()
    assert drift < 0.05


def test_corridor_never_confident_and_wrong(tmp_path):
    """A 3 m/s straight drive at constant speed: a time shift there is exactly a shift along
    the track, so td is unobservable. The window's own information still said otherwise from
    the estimate's small velocity and bias errors: on a 60 s drive (bench/backend_bench.py)
    it fell from 95 to 9 ms and td went to -30 ms for -12 at sigma 4.5 ms (4 sigma). The
    IMU sees the constant velocity (td.excitation_imu_spread): td is held, whatever the
    window claims. Default gate: held at its initial value with its 30 ms prior sigma in
    every frame after the start's 2 s ramp, with and without satellites. A window-sigma gate
    of 100 ms (which this short drive's windows pass, as the long drive's pass 12 ms) opens
    on the ramp, as it should, and must close once the ramp has left the window (~5 s of
    keyframes): held over the last 1.5 s (before the IMU test it estimated to the end). And
    no frame is ever confident and wrong."""
    seq = tmp_path / "corr"
    simulate(route="corridor", speed=3.0, duration=10.0, seed=4, effects=["time_offset:td_ms=-12"]).write(seq)
    # (a window-sigma gate of 100 ms, which this 10 s drive's windows pass, stands for the
    # longer drive's: held by the IMU all the same)
    for sat, gate in ((False, 12.0), (True, 12.0), (True, 100.0)):
        run = tmp_path / f"run_{sat}_{gate}"
        run_sequence(seq, run, config={"window": {"satellites": sat}, "td": {"gate_sigma_ms": gate}},
                     progress=False)
        t, td, sig, st = _td_csv(run)
        if gate == 12.0:
            cruise = t - t[0] > 3.5                 # 1 s still start + 2 s ramp, + a frame
            assert np.all(st[cruise] == "held"), sat
            np.testing.assert_allclose(td[cruise], 0.0, atol=1e-9)
            assert np.all(sig[cruise] >= 0.029), sat   # the 30 ms prior, not claimed smaller
        else:
            late = t - t[0] > 8.5
            assert np.all(st[late] == "held")
            assert np.ptp(td[late]) == 0.0
            # and the summary says why: solves the IMU alone held
            c = json.loads((run / "summary.json").read_text())["counters"]
            assert c["td_held_constant_velocity"] > 0, c
        err = np.abs(td - (-0.012))
        stays = np.abs(td - 0.0) < 0.5e-3
        assert np.all(stays | (err < 3 * sig)), (sat, np.max(err / sig))
        assert np.all(sig[~stays] > 1e-3), sat


def test_malformed_input_is_a_clear_error_not_a_traceback(slalom_late, tmp_path):
    import shutil
    bad = tmp_path / "bad"
    shutil.copytree(slalom_late, bad)
    p = bad / "mav0" / "imu0" / "data.csv"
    lines = p.read_text().splitlines()
    lines[5] = lines[5].replace(",", ",x", 1)
    p.write_text("\n".join(lines) + "\n")
    r = subprocess.run([sys.executable, "-m", "vio.cli", "run", str(bad), "--out", str(tmp_path / "r"), "--no-progress"],
                       capture_output=True, text=True)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    assert "data.csv" in r.stderr and ":6" in r.stderr


def test_kept_landmarks_end_to_end(tmp_path, monkeypatch):
    """window.kept_landmarks on a sparse-track figure-8 (30 tracks a frame): points are kept
    and retired along the run (the landmark table compacted under them every 64 slots, as a
    long run does every 4096), and td is found as honestly as without them, with a smaller
    sigma (measured 0.54 -> 0.38 ms: a long track stays one point)."""
    import vio.estimator.landmarks as landmarks_mod
    monkeypatch.setattr(landmarks_mod, "COMPACT_MIN_SLOTS", 64)
    seq = tmp_path / "f8"
    simulate(route="figure8", speed=2.0, duration=12.0, seed=5, max_tracks=30,
             effects=["time_offset:td_ms=-12"]).write(seq)
    runs = {k: run_sequence(seq, tmp_path / f"run{k}", progress=False, td_init_ms=0.0,
                            output={"mcap": False, "progress": False}, window={"kept_landmarks": k})
            for k in (0, 40)}
    kept = runs[40]
    assert kept["kept_landmarks"] == 40 and kept["median_tracks_per_frame"] <= 30
    # the same, with kept points allowed only up to 20 tracks a frame: none kept
    few = run_sequence(seq, tmp_path / "run_few", progress=False, td_init_ms=0.0,
                       output={"mcap": False, "progress": False},
                       window={"kept_landmarks": 40, "kept_landmarks_max_tracks": 20})
    assert few["kept_landmarks"] == 0 and few["counters"]["landmarks_kept"] == 0
    c = kept["counters"]
    assert c["landmarks_kept"] > 20 and c["landmarks_retired"] > 10
    assert runs[0]["counters"]["landmarks_kept"] == 0
    for s in runs.values():
        err = abs(s["td_final_s"] + 0.012)
        assert err < 3 * s["td_sigma_s"] and err < 2e-3, s["td_final_words"]
    assert kept["td_sigma_s"] < runs[0]["td_sigma_s"] * 0.85
