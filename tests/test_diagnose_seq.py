"""`vio diagnose SEQ` (vio.eval.diagnose_seq): the input-side diagnosis of a sequence without a
run, against the simulator's known truth, and the hint `vio run` adds to its error.

Truth: the effects injected (imu_batch bursts of 8, frame drops with the sensor counter
written, fixed or auto exposure), the still start (--still-start), and the analytic route
(sim.route: body rate and acceleration at any instant) for the excitation numbers; the
noise-free pixel positions of the tracks (sim.extras['uv_true']) for the image speed.
Sequences are short (4-8 s) and simulated once per module.
"""
from __future__ import annotations

import copy
import json
import re
import shlex

import numpy as np
import pytest

from vio.errors import VioError
from vio.datasets.sim import simulate
from vio.datasets.sim.routes import G_W
from vio.datasets.types import Tracks
from vio.eval import diagnose_seq as DS

SIMS = {
    # the sequence whose run cannot initialise: burst-stamped IMU and a shaking start
    # 32-sample FIFO bursts (160 ms at 200 Hz): the run cannot initialise without the model (with
    # 8-sample bursts it now does, and td absorbs their mean latency, +17 ms)
    "burst": dict(route="shake", speed=2.0, duration=4.0, seed=3, still_start_s=0.0, effects=["imu_batch:size=32"]),
    "clean_shake": dict(route="shake", speed=2.0, duration=6.0, seed=1, still_start_s=1.0),
    "drops": dict(route="figure8", speed=2.0, duration=8.0, seed=2, still_start_s=1.0,
                  effects=["frame_drops:rate=0.05"], exposure="fixed"),
    "slalom": dict(route="slalom", speed=2.0, duration=6.0, seed=1, still_start_s=1.0),
    "corridor": dict(route="corridor", speed=1.5, duration=5.0, seed=1, still_start_s=0.0),
}
_SIM: dict = {}
_DIAG: dict = {}


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("diagnose_seq")


def _sim(work, name):
    if name not in _SIM:
        sim = simulate(**SIMS[name])
        sim.write(work / name)
        _SIM[name] = sim
    return work / name, _SIM[name]


def _diag(work, name):
    if name not in _DIAG:
        seq, _ = _sim(work, name)
        _DIAG[name] = DS.diagnose_sequence(seq)
    return _DIAG[name]


def _finding(d, effect):
    return next(f for f in d["findings"] if f["effect"] == effect)


# ------------------------------------------------------------------ input-side effects
def test_imu_bursts_present_on_the_burst_sequence_absent_on_a_clean_one(work):
    _, sim = _sim(work, "burst")
    d = _diag(work, "burst")
    f = _finding(d, "imu_batch")
    assert f["status"] == "present" and f["confidence"] > 0.9
    n_samples = len(sim.seq.imu)
    # bursts of 32 share one stamp: one burst per 32 samples (the last may be cut short)
    assert re.search(rf"\b{n_samples // 32}\b bursts of ~32 samples", f["summary"]), f["summary"]
    assert f["fix"].endswith("--model imu_batch") and "vio run" in f["fix"]
    clean = _finding(_diag(work, "clean_shake"), "imu_batch")
    assert clean["status"] == "absent" and clean["confidence"] < 0.1 and clean["fix"] is None


def test_frame_drops_present_with_a_counter_not_testable_without(work):
    seq, sim = _sim(work, "drops")
    f = _finding(_diag(work, "drops"), "frame_drops")
    c = np.asarray(sim.truth["frames"]["counter"])
    dropped_inside = [k for k in sim.truth["frames_dropped"] if c[0] < k < c[-1]]
    assert dropped_inside, "the simulation dropped no frame inside the sequence"
    assert f["status"] == "present" and f["confidence"] > 0.9
    assert f"({len(dropped_inside)} frames lost)" in f["evidence"], f["evidence"]
    assert "--model frame_drops" in f["fix"]
    assert _finding(_diag(work, "clean_shake"), "frame_drops")["status"] == "absent"
    # without cam0/sequence.csv the stamps alone cannot show drops they count over
    loaded = copy.copy(sim.seq)
    loaded.frames = copy.copy(sim.seq.frames)
    loaded.frames.counter = None
    g = _finding(DS.diagnose_sequence(seq, seq=loaded), "frame_drops")
    assert g["status"] == "not testable" and "sequence.csv" in g["needs"]


def test_exposure_not_testable_when_fixed_testable_when_auto(work):
    fixed = _finding(_diag(work, "drops"), "exposure")
    assert fixed["status"] == "not testable"
    assert "5.00 to 5.00 ms" in fixed["evidence"] and "1 ms" in fixed["needs"]
    auto = _diag(work, "clean_shake")
    assert _finding(auto, "exposure")["status"] == "testable"
    t = auto["testability"]["exposure"]
    assert t["exposure_p95_s"] - t["exposure_p5_s"] > 10e-3      # the simulator's 1 -> 20 -> 1 ms swing


# ------------------------------------------------------------------ start and still periods
def test_still_start_and_moving_start(work):
    still = _diag(work, "clean_shake")
    assert still["starts_still"] is True and still["initialisation_expected"] == "static"
    a, b = still["excitation"]["still_periods_s"][0]
    # the body is still for the first 1.0 s of the IMU; the camera starts 0.2 s later
    t_still_end = (SIMS["clean_shake"]["still_start_s"] - 0.2)
    assert a == pytest.approx(0.0) and b == pytest.approx(t_still_end, abs=0.25)
    moving = _diag(work, "burst")
    assert moving["starts_still"] is False and moving["initialisation_expected"] == "motion"
    assert moving["excitation"]["still_periods_s"] == []
    # a constant-velocity corridor reads still to the IMU; the features moving decide it
    corr = _diag(work, "corridor")
    assert corr["starts_still"] is False and "features move" in corr["start"]["start_reason"]


# ------------------------------------------------------------------ excitation against the truth
def test_excitation_numbers_match_the_simulated_motion(work):
    _, sim = _sim(work, "clean_shake")
    seq = sim.seq
    exc = _diag(work, "clean_shake")["excitation"]
    t0 = int(seq.frames.t_ns[0])
    for w in exc["windows"]:
        a, b = t0 + w["t_start_s"] * 1e9, t0 + w["t_end_s"] * 1e9
        it = seq.imu.t_ns[(seq.imu.t_ns >= a) & (seq.imu.t_ns < b)]
        st = sim.route((it - sim.truth["t0_ns"]) * 1e-9)
        gyro_true = np.sqrt(np.mean(np.sum(st.omega_b ** 2, axis=1)))
        f_b = np.einsum("nji,nj->ni", st.R, st.a - G_W)          # specific force, body frame
        acc_true = np.sqrt(np.mean((np.linalg.norm(f_b, axis=1) - 9.81) ** 2))
        assert w["gyro_rms_rad_s"] == pytest.approx(gyro_true, rel=0.02, abs=0.01), w
        assert w["accel_rms_m_s2"] == pytest.approx(acc_true, rel=0.05, abs=0.05), w
    moving = [w for w in exc["windows"] if w["t_start_s"] > 2.0]
    assert moving and all(w["gyro_rms_rad_s"] > 1.0 for w in moving)     # shake at vigour 2: ~2 rad/s

    # image speed: the noisy tracks read what the noise-free pixels give, and about focal x the
    # rotation rate across the optical axis (the shake is mostly rotation, the room metres away)
    noise_free = copy.copy(seq)
    noise_free.tracks = Tracks(seq.tracks.t_ns, seq.tracks.track_id, sim.extras["uv_true"])
    no_tracks = copy.copy(seq)
    no_tracks.tracks = None
    e_true = DS.excitation_windows(noise_free, 9.81)
    e_gyro = DS.excitation_windows(no_tracks, 9.81)
    assert e_gyro["image_velocity_source"] == "gyro" and exc["image_velocity_source"] == "tracks"
    for w, wt, wg in zip(exc["windows"], e_true["windows"], e_gyro["windows"]):
        for key in ("image_speed_px_s", "image_vertical_speed_px_s"):
            assert w[key] == pytest.approx(wt[key], rel=0.1, abs=10.0), (key, w, wt)
        if w["gyro_rms_rad_s"] > 1.0:
            assert 0.6 < w["image_speed_px_s"] / wg["image_speed_px_s"] < 1.5, (w, wg)
    # on the still camera the 0.7 px track noise reads below the td threshold
    tv, tid, vel = DS._track_velocities(seq.tracks, seq.frames.t_ns)
    a, b = exc["still_periods_s"][0]
    m = (tv >= t0 + a * 1e9) & (tv < t0 + b * 1e9)
    assert m.sum() > 1000
    still_speed = DS._median_over_tracks(tid[m], np.linalg.norm(vel[m], axis=1))
    assert still_speed < DS.IMAGE_SPEED_TD_MIN_PX_S, still_speed


def test_testability_follows_the_motion(work):
    shake = _diag(work, "clean_shake")["testability"]
    assert shake["time_offset"]["testable"] and shake["rolling_shutter"]["testable"]
    assert shake["extrinsics"]["testable"]
    # 6 s cannot show a 100 ppm drift (1 ms needs 10 s)
    assert not shake["clock_drift"]["testable"] and "10 s" in shake["clock_drift"]["needs"]
    slalom = _diag(work, "slalom")
    # a ground robot turns about one axis and barely moves the image across the rows
    assert slalom["testability"]["time_offset"]["testable"]
    assert _finding(slalom, "extrinsics")["status"] == "not testable"
    assert _finding(slalom, "rolling_shutter")["status"] == "not testable"
    pr = slalom["excitation"]["principal_rates_rad_s"]
    assert pr[1] < DS.EXTRINSICS_SECOND_AXIS_MIN_RAD_S < pr[0]
    corridor = _diag(work, "corridor")
    for effect in ("time_offset", "exposure", "clock_drift", "rolling_shutter", "extrinsics"):
        assert _finding(corridor, effect)["status"] == "not testable", effect


# ------------------------------------------------------------------ command line
def test_cli_diagnose_sequence_prints_findings_and_writes_json_and_png(work, capsys, tmp_path):
    from vio.cli import main
    seq, _ = _sim(work, "burst")
    assert main(["diagnose", str(seq)]) == 0
    out = capsys.readouterr().out
    assert "imu_batch        present" in out and "--model imu_batch" in out
    assert "start      in motion" in out
    default = DS.default_out_dir(seq)
    assert default.parent == seq.resolve().parent          # beside the sequence, not inside it
    d = json.loads((default / "diagnosis.json").read_text())
    assert set(d) >= {"sequence", "findings", "testability", "excitation", "starts_still"}
    assert {f["effect"] for f in d["findings"]} == set(DS.EFFECTS)
    assert all(f["status"] in ("present", "absent", "testable", "not testable") for f in d["findings"])
    assert (default / DS.PLOT_NAME).stat().st_size > 10_000
    assert main(["diagnose", str(seq), "--out", str(tmp_path / "d"), "--json", "--no-plots"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["findings"][0]["effect"] == "imu_batch"
    assert (tmp_path / "d" / "diagnosis.json").is_file() and not (tmp_path / "d" / DS.PLOT_NAME).exists()
    assert main(["diagnose", str(tmp_path)]) == 1
    assert "neither a run directory" in capsys.readouterr().err


@pytest.mark.slow
def test_failed_run_names_the_input_finding_and_the_command_that_works(work, capsys, tmp_path):
    from vio.cli import main
    seq, _ = _sim(work, "burst")
    rc = main(["run", str(seq), "--out", str(tmp_path / "run"), "--no-mcap", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1, "the burst-stamped shaking sequence initialised: pick one that does not"
    assert "could not initialise" in err
    assert "IMU burst stamping (" in err and "bursts of ~32 samples" in err
    assert "starts in motion" in err and "cannot test: clock_drift" in err
    assert len(err.strip().splitlines()) <= 3
    cmd = re.search(r"try `([^`]+)`", err).group(1)
    argv = shlex.split(cmd)
    assert argv[:3] == ["vio", "run", str(seq)] and argv[-2:] == ["--model", "imu_batch"]
    # the suggested command runs
    assert main(argv[1:] + ["--no-mcap", "--no-progress"]) == 0, capsys.readouterr().err


def test_run_error_unchanged_when_the_input_diagnosis_fails(work, monkeypatch):
    from vio import pipeline
    from vio import run as run_cli
    seq, _ = _sim(work, "burst")

    def fail(*a, **k):
        raise VioError("the estimate diverged")
    monkeypatch.setattr(pipeline, "run_sequence", fail)
    args = _run_args(seq, work / "unused")
    with pytest.raises(VioError) as e:
        run_cli.main(args)
    assert str(e.value).startswith("the estimate diverged; the input shows IMU burst stamping")

    def broken(*a, **k):
        raise RuntimeError("a bug in the diagnosis")
    monkeypatch.setattr(DS, "diagnose_sequence", broken)
    with pytest.raises(VioError) as e:
        run_cli.main(args)
    assert str(e.value) == "the estimate diverged"


def _run_args(seq, out):
    from vio.cli import build_parser
    parser, _ = build_parser()
    return parser.parse_args(["run", str(seq), "--out", str(out), "--no-mcap", "--no-progress"])
