"""Faults real recordings have (issue: survive what real recordings do): inputs that cannot
give a run fail with one line naming the file; an interrupted run leaves a valid, partial
run directory that `vio eval` reads."""
from __future__ import annotations

import json

import vio  # noqa: F401
import numpy as np
import pytest

from vio.pipeline import run_sequence
from vio.errors import VioError
from vio.datasets.sim import core as sim_core
from vio.datasets.sim import faults

NO_OUT = {"output": {"mcap": False, "progress": False}}


def test_summary_is_strict_json(tmp_path):
    # a motion initialisation whose near td search finds no shift has no sigma for it: that
    # was written as NaN, which jq, JavaScript and most JSON parsers refuse
    from vio.pipeline import _write_summary
    _write_summary(tmp_path, {"a": float("nan"), "b": [1.0, float("inf"), {"c": np.float64("nan")}],
                              "d": 2.5, "e": "text"})

    def refuse(c):
        raise ValueError(c)
    got = json.loads((tmp_path / "summary.json").read_text(), parse_constant=refuse)
    assert got == {"a": None, "b": [1.0, None, {"c": None}], "d": 2.5, "e": "text"}


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory):
    sim = sim_core.simulate(route="slalom", speed=2.0, duration=6.0, seed=11)
    return sim.write(tmp_path_factory.mktemp("faults") / "seq")


def _copy(src, dst):
    import shutil
    shutil.copytree(src, dst)
    return dst


def test_empty_tracks_file_names_the_file(seq_dir, tmp_path):
    d = _copy(seq_dir, tmp_path / "seq")
    tr = d / "mav0" / "cam0" / "tracks.csv"
    tr.write_text(tr.read_text().splitlines()[0] + "\n")        # header only
    with pytest.raises(VioError) as e:
        run_sequence(d, tmp_path / "run", progress=False, **NO_OUT)
    msg = str(e.value)
    assert "cam0/tracks.csv has no observations" in msg and "\n" not in msg


def test_camera_that_never_overlaps_the_imu(seq_dir, tmp_path):
    d = _copy(seq_dir, tmp_path / "seq")
    for name in ("data.csv", "tracks.csv", "exposure.csv", "sequence.csv"):
        p = d / "mav0" / "cam0" / name
        if not p.exists():
            continue
        out = []
        for line in p.read_text().splitlines():
            if line.startswith("#") or not line.strip():
                out.append(line)
                continue
            t, rest = line.split(",", 1)
            out.append(f"{int(t) + 3_600 * 10**9},{rest}")          # one hour later
        p.write_text("\n".join(out) + "\n")
    with pytest.raises(VioError) as e:
        run_sequence(d, tmp_path / "run", progress=False, **NO_OUT)
    assert "never overlaps the IMU" in str(e.value)


def test_interrupted_run_leaves_a_valid_partial_run(seq_dir, tmp_path, monkeypatch):
    from vio.estimator import Estimator
    from vio.eval.cli_eval import evaluate_run
    calls = {"n": 0}
    orig = Estimator.optimise

    def optimise(self):
        calls["n"] += 1
        if calls["n"] == 60:              # ~3 s into the run: Ctrl-C
            raise KeyboardInterrupt
        return orig(self)

    monkeypatch.setattr(Estimator, "optimise", optimise)
    run = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        run_sequence(seq_dir, run, progress=False, **NO_OUT)
    s = json.loads((run / "summary.json").read_text())
    assert s["complete"] is False and s["stopped_because"] == "interrupted"
    assert 2.0 < s["stopped_at_s"] < 4.0
    traj = np.loadtxt(run / "trajectory.tum", comments="#")
    td = np.loadtxt(run / "td.csv", delimiter=",", comments="#", usecols=(0, 1, 2))
    assert len(td) == 59 and len(traj) >= 50          # the window's poses are flushed too
    assert np.all(np.diff(traj[:, 0]) > 0)
    ev = evaluate_run(run)                              # vio eval reads a partial run
    assert ev["ate_rmse_m"] < 0.2


def test_complete_run_says_so(seq_dir, tmp_path):
    s = run_sequence(seq_dir, tmp_path / "run", progress=False, **NO_OUT)
    assert s["complete"] is True
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["complete"] is True


@pytest.fixture(scope="module")
def fast_slalom(tmp_path_factory):
    sim = sim_core.simulate(route="slalom", speed=3.4, duration=14.0, seed=12,
                            effects=["time_offset:td_ms=-12"])
    root = tmp_path_factory.mktemp("gap")
    d = sim.write(root / "seq")
    clean = run_sequence(d, root / "run", progress=False, **NO_OUT)
    from vio.eval.cli_eval import evaluate_run
    return sim, d, evaluate_run(root / "run")["ate_rmse_m"], clean


@pytest.mark.slow
@pytest.mark.parametrize("gap_s,factor", [(0.4, 2.0), (2.0, 5.0)])
def test_imu_gap_is_bridged(fast_slalom, tmp_path, gap_s, factor, capfd):
    from vio.eval.cli_eval import evaluate_run
    sim, d0, ate_clean, _ = fast_slalom
    d = _copy(d0, tmp_path / "seq")
    n = faults.drop_imu(d, 7.0, 7.0 + gap_s)
    assert n > 0.9 * gap_s * 200
    s = run_sequence(d, tmp_path / "run", progress=False, **NO_OUT)
    assert abs(s["counters"]["imu0:gap_seconds"] - gap_s) < 0.02
    assert "IMU gap" in capfd.readouterr().err
    ate = evaluate_run(tmp_path / "run")["ate_rmse_m"]
    # a 0.4 s gap costs at most 2x the clean ATE; a 2 s gap does not diverge
    assert ate <= factor * max(ate_clean, 0.02), (ate, ate_clean)
    assert abs(s["td_final_s"] + 0.012) < 1e-3


@pytest.mark.slow
def test_clock_step_is_detected_and_followed(fast_slalom, tmp_path):
    # a PTP/NTP correction: camera stamps from t = 7 s on are 40 ms later, so td drops from
    # -12 to -52 ms (t_imu = t_cam + td); the random walk alone never follows that
    _, d0, ate_clean, clean = fast_slalom
    assert clean["clock_steps"] == []                 # no false alarm on the clean run
    d = _copy(d0, tmp_path / "seq")
    faults.camera_step(d, 7.0, 40.0)
    s = run_sequence(d, tmp_path / "run", progress=False, **NO_OUT)
    assert len(s["clock_steps"]) == 1, s["clock_steps"]
    t_first = int((d / "mav0" / "imu0" / "data.csv").read_text().splitlines()[1].split(",")[0])
    step = s["clock_steps"][0]
    assert -0.5 < step["t_s"] - t_first * 1e-9 - 7.0 < 2.0
    assert abs(step["size_s"] + 0.040) < 5e-3, step
    # located at the first frame stamped after the step (or the next kept one), not at the
    # first of the newest frames that saw it, which can be pre-step frames
    cam = np.array([int(r.split(",")[0]) for r in
                    (d / "mav0" / "cam0" / "data.csv").read_text().splitlines()[1:] if r])
    first_shifted = cam[cam >= t_first + 7_040_000_000].min() * 1e-9
    assert -1e-6 <= step["onset_t_cam_s"] - first_shifted < 0.06, (step, first_shifted)
    assert abs(s["td_final_s"] + 0.052) < 1.5e-3, s["td_final_words"]
    st = np.genfromtxt(tmp_path / "run" / "td.csv", delimiter=",", dtype=str, comments="#")[:, 4]
    assert (st == "step").sum() == 1


def _aligned_errors(run: Path, seq: Path):
    """(t since the ground truth's start, position error after SE3 alignment) of a run."""
    from vio.eval import metrics
    from vio.eval.cli_eval import load_reference
    est = np.loadtxt(run / "trajectory.tum")
    gt = load_reference(seq).gt
    t, p = est[:, 0], est[:, 1:4]
    gp = np.stack([np.interp(t, gt.t_s, gt.p[:, i]) for i in range(3)], 1)
    al = metrics.umeyama(p, gp, False)
    return t - gt.t_s[0], np.linalg.norm((al.R @ p.T).T + al.t - gp, axis=1)


@pytest.mark.slow
def test_clock_step_is_applied_at_its_onset_not_where_it_was_found(tmp_path):
    # By the time a step is found (3-4 frames after it), those frames have bent the window:
    # applied where it was found, the pre-step keyframes were written stretched - the 2 s
    # before a +40 ms step at 9 s on this 3.4 m/s slalom up to 0.10 m off (clean run 0.03 m),
    # ATE 2.1x the clean run. Rolled back to a state from before its onset (the onset frame
    # read from the stamps' jump), the step costs nothing there and ATE stays ~1x.
    from vio.eval.cli_eval import evaluate_run
    sim = sim_core.simulate(route="slalom", speed=3.4, duration=16.0, seed=0, effects=["time_offset:td_ms=-12"])
    d0 = sim.write(tmp_path / "seq")
    run_sequence(d0, tmp_path / "run", progress=False, td_init_ms=0.0, **NO_OUT)
    d = _copy(d0, tmp_path / "seq_step")
    faults.camera_step(d, 9.0, 40.0)
    s = run_sequence(d, tmp_path / "run_step", progress=False, td_init_ms=0.0, **NO_OUT)
    assert len(s["clock_steps"]) == 1, s["clock_steps"]
    step = s["clock_steps"][0]
    cam = np.array([int(r.split(",")[0]) for r in
                    (d / "mav0" / "cam0" / "data.csv").read_text().splitlines()[1:] if r])
    jump = int(np.argmax(np.diff(cam))) + 1           # the first frame stamped 40 ms later
    assert abs(step["onset_t_cam_s"] - cam[jump] * 1e-9) < 1e-6, step
    t0, e0 = _aligned_errors(tmp_path / "run", d0)
    t1, e1 = _aligned_errors(tmp_path / "run_step", d0)
    around = lambda t: (t > 7.5) & (t < 9.5)   # noqa: E731
    assert e1[around(t1)].max() < 1.5 * e0[around(t0)].max() + 0.01, (e1[around(t1)].max(), e0[around(t0)].max())
    ate0 = evaluate_run(tmp_path / "run", plots=False)["ate_rmse_m"]
    ate1 = evaluate_run(tmp_path / "run_step", plots=False)["ate_rmse_m"]
    assert ate1 < 1.5 * ate0, (ate0, ate1)
    # td.csv: one step row, at the onset frame (the first solve with td re-opened), and rows
    # in time order (the rolled-back frames' rows were not written twice)
    t, td = np.loadtxt(tmp_path / "run_step" / "td.csv", delimiter=",", usecols=(0, 1), unpack=True)
    st = np.genfromtxt(tmp_path / "run_step" / "td.csv", delimiter=",", dtype=str, comments="#")[:, 4]
    assert (st == "step").sum() == 1
    assert np.unique(t).size == t.size
    assert abs(td[st == "step"][0] + 0.052) < 3e-3


@pytest.mark.slow
def test_bad_matches_raise_no_false_clock_step(tmp_path):
    # 30 % bad matches (displaced, or id switches that stay on the wrong feature for frames)
    # once pulled the newest frames' own td 18-51 ms away twice in a row: a false clock step
    # at 8 s, td 4.8 ms off and ATE 0.32 m on this sequence (30 s then; 16 s now, for CI time,
    # still past that 8 s). The step test now uses each frame's inliers against that frame's
    # own residual spread.
    sim = sim_core.simulate(route="slalom", speed=1.4, duration=16.0, still_start_s=0.0,
                            seed=1, outliers=0.3, effects=["time_offset:td_ms=-12"])
    d = sim.write(tmp_path / "seq")
    s = run_sequence(d, tmp_path / "run", progress=False, td_init_ms=0.0, **NO_OUT)
    assert s["clock_steps"] == [], s["clock_steps"]
    assert abs(s["td_final_s"] + 0.012) < max(1.5e-3, 3 * s["td_sigma_s"]), s["td_final_words"]
    # Nor does one frame's bad matches get one solve to pull td: before the newest frame's
    # gross mismatches (and landmarks that do not fit their own rays) were rejected ahead
    # of the solve, td jumped 8-25 ms in one frame at a 1-4 ms sigma (3-6 sigma), and back
    # in the next, again and again.
    t, td, sig, _, st = np.genfromtxt(tmp_path / "run" / "td.csv", delimiter=",", dtype=str,
                                   comments="#").T
    td, sig = td.astype(float), sig.astype(float)
    est = (st[1:] == "estimating") & (sig[:-1] < 10e-3)
    z = (np.abs(np.diff(td)) / np.maximum(sig[:-1], 1e-3))[est]
    assert z.max() < 2.0, z.max()


@pytest.mark.slow
def test_clock_step_onset_on_slow_motion_is_the_first_shifted_frame(tmp_path):
    # on a 1.2 m/s figure-8 the newest frames that first show a step straddle it: the onset
    # was put at the first of them, 0.14 s (2 frames) early, and those pre-step frames then
    # carried the new offset
    sim = sim_core.simulate(route="figure8", speed=1.2, duration=24.0, seed=0,
                            effects=["time_offset:td_ms=-12"])
    d = sim.write(tmp_path / "seq")
    faults.camera_step(d, 12.0, 40.0)
    s = run_sequence(d, tmp_path / "run", progress=False, td_init_ms=0.0, **NO_OUT)
    assert len(s["clock_steps"]) == 1, s["clock_steps"]
    step = s["clock_steps"][0]
    t_first = int((d / "mav0" / "imu0" / "data.csv").read_text().splitlines()[1].split(",")[0])
    cam = np.array([int(r.split(",")[0]) for r in
                    (d / "mav0" / "cam0" / "data.csv").read_text().splitlines()[1:] if r])
    first_shifted = cam[cam >= t_first + 12_040_000_000].min() * 1e-9
    assert -1e-6 <= step["onset_t_cam_s"] - first_shifted < 0.06, (step, first_shifted)
    # the pre-step frames keep the offset from before the step entered the window: frozen at
    # the td the straddling window had already pulled (-11.5 -> -6.5 ms), the new td ended
    # 3.4 ms short (-48.6 +- 0.43 ms for -52, 8 sigma); then -51.6 +- 0.43. Frozen, they
    # carry that offset's own error into the new td (the landmarks they place are where the
    # IMU was at their instants), which the new td's sigma does not count: the error is
    # held to the two sigmas together (windows solved at keyframes: the td before the step
    # +0.53 +- 0.62 ms off, the new one +0.60 +- 0.19 ms: that error, inherited)
    t, td, sg = np.loadtxt(tmp_path / "run" / "td.csv", delimiter=",", usecols=(0, 1, 2), unpack=True)
    sig_pre = sg[t < step["onset_t_cam_s"] - 0.1][-1]
    assert abs(s["td_final_s"] + 0.052) < min(1e-3, 3 * np.hypot(s["td_sigma_s"], sig_pre)), \
        (s["td_final_words"], sig_pre)
    assert abs(step["size_s"] + 0.040) < 1e-3, step
    after = (t > step["t_s"] + 2.0) & (t < step["t_s"] + 5.0)
    assert np.all(np.abs(td[after] + 0.052) < 1.5e-3)


def test_simulator_clock_step_effect():
    sim = sim_core.simulate(route="slalom", speed=2.0, duration=6.0, seed=13,
                            effects=["time_offset:td_ms=-12", "clock_step:t_s=3,ms=40"])
    td = np.array(sim.truth["td_true_per_frame_s"]) * 1e3
    ft = np.array(sim.truth["frames"]["t_true_ns"])
    t = (ft - ft[0]) * 1e-9
    np.testing.assert_allclose(td[t < 2.99], -12.0, atol=1e-6)
    np.testing.assert_allclose(td[t > 3.01], -52.0, atol=1e-6)
    assert sim.truth["td_true_s"] is None          # no longer one constant td


def test_diagnose_names_a_detected_clock_step():
    from vio.eval.diagnose_checks import clock_step_check
    steps = [{"t_s": 1700000012.1, "size_s": -0.0397, "sigma_s": 0.0005}]
    c = clock_step_check(steps, None, "online")
    assert c["testable"] and c["confidence"] == 1.0 and "-39.7 ms" in c["evidence"]
    c = clock_step_check([], None, "online")
    assert c["testable"] and c["confidence"] == 0.0
    assert not clock_step_check(None, None, "fixed")["testable"]


@pytest.mark.slow
def test_saturated_accelerometer_is_removed_and_bridged(fast_slalom, tmp_path, capfd):
    # an impact: accel x pinned at 16 g for 0.5 s. Integrated, it put 80 m/s into the
    # velocity (measured: ATE 346 m on a 24 s run); the samples are not measurements
    from vio.eval.cli_eval import evaluate_run
    _, d0, ate_clean, _ = fast_slalom
    d = _copy(d0, tmp_path / "seq")
    n = faults.imu_saturate(d, 7.0, 7.5)
    assert n == 100
    s = run_sequence(d, tmp_path / "run", progress=False, **NO_OUT)
    assert s["counters"]["imu0:saturated_samples_removed"] == n
    assert "100 saturated" in capfd.readouterr().err
    assert s["reinitialisations"] == []
    ate = evaluate_run(tmp_path / "run")["ate_rmse_m"]
    assert ate <= 2.0 * max(ate_clean, 0.02), (ate, ate_clean)
    assert abs(s["td_final_s"] + 0.012) < 1e-3


@pytest.mark.slow
def test_junk_imu_samples_are_removed_and_bridged(fast_slalom, tmp_path):
    # 0.5 s of junk on accel x (uniform +-16 g, no clipping to recognise): measured ATE 31 m
    # and td -62 ms on a 24 s run before; the local-median test finds it
    from vio.eval.cli_eval import evaluate_run
    _, d0, ate_clean, _ = fast_slalom
    d = _copy(d0, tmp_path / "seq")
    faults.imu_saturate(d, 7.0, 7.5, accel_m_s2=None)
    s = run_sequence(d, tmp_path / "run", progress=False, **NO_OUT)
    assert s["counters"]["imu0:junk_samples_removed"] >= 90
    ate = evaluate_run(tmp_path / "run")["ate_rmse_m"]
    assert ate <= 2.0 * max(ate_clean, 0.02), (ate, ate_clean)
    assert abs(s["td_final_s"] + 0.012) < 1e-3


@pytest.mark.slow
def test_a_diverged_estimate_is_detected_and_reinitialised(fast_slalom, tmp_path, capfd):
    # the saturated accelerometer again, now NOT removed on input: the velocity runs past
    # failure.max_speed_m_s within 0.3 s; without failure detection the run ends 346 m off
    # (measured, 24 s), with it the run re-initialises from motion once the impact is over,
    # re-anchored on the state from before it, and continues in the same frame
    from vio.eval.cli_eval import evaluate_run
    _, d0, ate_clean, clean = fast_slalom
    assert clean["reinitialisations"] == []               # no false alarm on the clean run
    d = _copy(d0, tmp_path / "seq")
    faults.imu_saturate(d, 7.0, 7.5)
    s = run_sequence(d, tmp_path / "run", progress=False, imu={"remove_bad_samples": False}, **NO_OUT)
    assert s["complete"] is True
    assert 1 <= len(s["reinitialisations"]) <= 2, s["reinitialisations"]
    r = s["reinitialisations"][0]
    assert 7.0 <= r["t_s"] <= 7.6 and "speed" in r["reason"], r   # s from the first IMU sample
    assert r["anchored_at_s"] is not None and r["anchored_at_s"] < 7.0, r
    assert r["resumed_at_s"] >= r["t_s"] + 0.9, r                   # failure.reinit_delay_s
    assert s["counters"]["reinitialisations"] == len(s["reinitialisations"])
    assert "re-initialising" in capfd.readouterr().err
    ate = evaluate_run(tmp_path / "run")["ate_rmse_m"]
    assert ate < 0.5, ate
    assert abs(s["td_final_s"] + 0.012) < 1.5e-3, s["td_final_words"]


def test_a_diverging_estimate_reports_no_clock_step(tmp_path):
    # a saturated accelerometer (kept) on a 2 m/s figure-8: the diverging estimate shifts its
    # residuals along the image velocity as a time offset would, and the step test fired
    # 0.24-0.27 s before the failure check (a false +71 ms step on the 24 s version). A step
    # found in an estimate that is then thrown away is retracted: not in clock_steps, not a
    # `step` row of td.csv, listed with the reason in clock_steps_retracted
    d = tmp_path / "seq"
    sim_core.simulate(route="figure8", speed=2.0, duration=14.0, seed=0,
                      effects=["time_offset:td_ms=-12"]).write(d)
    faults.imu_saturate(d, 7.0, 7.5)
    s = run_sequence(d, tmp_path / "run", progress=False, imu={"remove_bad_samples": False}, **NO_OUT)
    assert len(s["reinitialisations"]) >= 1
    assert s["clock_steps"] == []
    assert len(s["clock_steps_retracted"]) == 1, s["clock_steps_retracted"]
    r = s["clock_steps_retracted"][0]
    assert "failed" in r["why"] and s["reinitialisations"][0]["reason"] in r["why"], r
    status = np.loadtxt(tmp_path / "run" / "td.csv", delimiter=",", dtype=str, usecols=4, skiprows=1)
    assert "step" not in set(status)
