"""`vio eval` and `vio compare` end to end on a fake run with a known injected offset error
(v * td): eval.json has the FORMATS.md keys, the error-vs-speed slope recovers the offset,
the figures exist, and compare prints one table with td in words."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import vio.eval.cli_eval as CE
from vio.cli import main as vio_main
from vio.eval.compare import compare
from vio.eval.metrics import poses_from_groundtruth
from vio.eval.tum import write_tum
from test_eval_synth import fake_load_sequence, fake_run_sequence, slalom, gt_stamps, write_fake_sequence


@pytest.fixture
def fake_seq(tmp_path, monkeypatch):
    monkeypatch.setattr(CE, "_load_sequence", fake_load_sequence)
    return write_fake_sequence(tmp_path / "slalom_v2", v0=2.0, td_true_ms=-12.0, duration=30.0, exposure=True)


def test_vio_eval_writes_eval_json_and_figures(fake_seq, tmp_path, capsys):
    run = tmp_path / "run"
    fake_run_sequence(fake_seq, run, td_mode="fixed", td_init_ms=0.0)
    assert vio_main(["eval", str(run)]) == 0            # --gt defaults to summary["sequence"]
    d = json.loads((run / "eval.json").read_text())
    for k in ("ate_rmse_m", "ate_alignment", "rpe", "error_vs_speed", "ate_4dof_rmse_m", "td"):
        assert k in d
    assert d["ate_alignment"] == "se3" and d["ate_rmse_m"] == d["ate_se3_rmse_m"]
    evs = d["error_vs_speed"]
    assert set(("slope_s", "intercept_m", "r2")) <= set(evs)
    # the fake run's pose lags the truth by 12 ms: the slope is a time close to 12 ms
    assert 0.009 < evs["slope_s"] < 0.013
    assert d["rpe"]["lengths_mode"] in ("metres", "percent_of_length") and d["rpe"]["per_length"]
    assert d["td"]["td_final_s"] == 0.0 and d["td"]["n_fixed"] == d["td"]["n_rows"]
    assert d["association"]["n_outside_gt_span"] == 0
    for f in ("trajectory.png", "error_over_time.png", "error_vs_speed.png", "td_over_time.png", "td_vs_exposure.png"):
        assert (run / f).stat().st_size > 10_000, f
    out = capsys.readouterr().out
    assert "ATE RMSE" in out and "error vs speed" in out and "camera" in out


def test_vio_eval_with_tum_gt_and_4dof(tmp_path, fake_seq):
    run = tmp_path / "run"
    fake_run_sequence(fake_seq, run, td_mode="online", td_init_ms=0.0)
    gt = write_tum(tmp_path / "gt.tum", slalom(gt_stamps(31.0)))
    assert vio_main(["eval", str(run), "--gt", str(gt), "--align", "4dof", "--no-plots"]) == 0
    d = json.loads((run / "eval.json").read_text())
    assert d["ate_alignment"] == "4dof" and d["ate_rmse_m"] == d["ate_4dof_rmse_m"]
    assert d["ate_se3_rmse_m"] <= d["ate_4dof_rmse_m"] + 1e-12      # SE3 has more freedom
    assert d["ate_rmse_m"] < 0.004                                 # td converged: noise only
    assert abs(d["error_vs_speed"]["slope_s"]) < 0.002
    assert not (run / "trajectory.png").exists()


def test_vio_eval_refuses_gt_that_does_not_cover_the_run(tmp_path, fake_seq, capsys):
    run = tmp_path / "run"
    fake_run_sequence(fake_seq, run, td_mode="online")
    gt = write_tum(tmp_path / "gt.tum", slalom(gt_stamps(31.0)[:20]))   # 0.1 s of GT only
    assert vio_main(["eval", str(run), "--gt", str(gt)]) == 1
    assert "ground-truth span" in capsys.readouterr().err


def test_eval_counts_poses_outside_gt(tmp_path, fake_seq):
    run = tmp_path / "run"
    fake_run_sequence(fake_seq, run, td_mode="online")
    gt = write_tum(tmp_path / "gt.tum", slalom(gt_stamps(31.0)[1000:]))   # GT starts 5 s late
    d = CE.evaluate_run(run, gt, plots=False)
    a = d["association"]
    assert a["n_outside_gt_span"] == 90 and a["n_used"] == a["n_estimate"] - 90   # 4.5 s of 20 Hz frames


def test_compare_fixed_vs_online(fake_seq, tmp_path):
    out = tmp_path / "cmp"
    res = compare(fake_seq, out, td_init_ms=0.0, run_fn=fake_run_sequence)
    fx, on = res["modes"]["fixed"], res["modes"]["online"]
    assert fx["td_mode"] == "fixed" and on["td_mode"] == "online"
    assert 0.009 < fx["evs_slope_s"] < 0.013 and abs(on["evs_slope_s"]) < 0.002
    assert fx["ate_rmse_m"] > 5 * on["ate_rmse_m"]
    assert fx["pose_lag_s"] == pytest.approx(0.012, abs=5e-4) and abs(on["pose_lag_s"]) < 5e-4
    t = res["table"]
    assert "camera stamps are 11.80 ms late" in t          # online final td = -11.8 ms
    assert "camera and IMU stamps agree" in t              # fixed at 0
    assert "injected  td = -12.00 ms (camera stamps are 12.00 ms late)" in t
    for k in ("ATE RMSE", "RPE trans", "td final +- sigma", "slope [ms]", "intercept [mm]", "wall time"):
        assert k in t
    assert json.loads((out / "compare.json").read_text())["modes"]["online"]["td_final_s"] == pytest.approx(-0.0118)
    assert (out / "compare.png").stat().st_size > 20_000
    assert (out / "fixed" / "eval.json").is_file() and (out / "online" / "eval.json").is_file()


def test_compare_cli_dispatch(fake_seq, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("vio.pipeline.run_sequence", fake_run_sequence)
    assert vio_main(["compare", str(fake_seq), "--td-init-ms", "-5", "--out", str(tmp_path / "c2")]) == 0
    out = capsys.readouterr().out
    assert "td fixed at -5.00 ms" in out and "camera stamps are 5.00 ms late" in out


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    """The real contract: simulator -> sequence folder -> vio.datasets.io, with a stand-in run
    whose poses lag the truth by 12 ms and whose td.csv rows are stamped in the IMU clock at each
    frame. Returns (sequence folder, loaded sequence, run folder, pose stamps)."""
    from vio.datasets import io
    from vio.datasets.sim import core as sim
    from vio.eval.metrics import interpolate_poses, poses_from_groundtruth
    tmp = tmp_path_factory.mktemp("sim")
    seq_dir = tmp / "slalom"
    sim.simulate(route="slalom", speed=2.2, duration=8.0, seed=0, effects=["time_offset:td_ms=-12"]).write(seq_dir)
    seq = io.load_sequence(seq_dir)
    gt = poses_from_groundtruth(seq.gt)
    td_true = -0.012
    t_frames = seq.frames.t_ns.astype(float) * 1e-9 + td_true          # frame instants, IMU clock
    t = t_frames[(t_frames - 0.012 > gt.t_s[0]) & (t_frames < gt.t_s[-1])]
    est = interpolate_poses(gt, t - 0.012)                               # 12 ms behind the truth
    run = tmp / "run"
    write_tum(run / "trajectory.tum", type(est)(t, est.p, est.q))
    with open(run / "td.csv", "w") as fh:
        fh.write("#t [s],td [s],sigma [s],excitation,status\n")
        for x in t:
            fh.write(f"{x:.9f},0.0,0.0,1.0,fixed\n")
    (run / "summary.json").write_text(json.dumps({"sequence": str(seq_dir), "td_mode": "fixed", "td_final_s": 0.0}))
    return seq_dir, seq, run, t


def test_eval_on_a_simulated_sequence_folder(sim_run):
    seq_dir, seq, run, t = sim_run
    d = CE.evaluate_run(run, plots=False)
    assert d["association"]["n_used"] == len(t) and d["association"]["n_outside_gt_span"] == 0
    # SE3 alignment absorbs much of a pure lag on this forward-moving route (the slope is not
    # asserted); the lag search recovers it exactly
    assert d["pose_lag"]["lag_s"] == pytest.approx(0.012, abs=1e-4)
    assert d["ate_mean_m"] < 0.8 * 0.012 * d["speed_mean_mps"]
    # every td row found its frame (stamped t_cam + td), exposure came from cam0/exposure.csv
    if seq.frames.exposure_ns is not None:
        assert d["td"]["vs_exposure"]["n"] == len(t)


GT_CSV = Path("mav0", "state_groundtruth_estimate0", "data.csv")


def _write_gt(kind, seq_dir, seq, tmp):
    """Ground truth as users have it, written from the simulated sequence's data.csv."""
    src = seq_dir / GT_CSV
    if kind == "tum":
        return write_tum(tmp / "gt.tum", poses_from_groundtruth(seq.gt))
    if kind == "8-column csv":                                       # t, p, q only, no header
        rows = [ln for ln in src.read_text().splitlines() if not ln.startswith("#")]
        (tmp / "gt8.csv").write_text("".join(",".join(r.split(",")[:8]) + "\n" for r in rows))
        return tmp / "gt8.csv"
    if kind == "bare csv":                                           # any name, anywhere
        (tmp / "elsewhere").mkdir()
        return Path(shutil.copy(src, tmp / "elsewhere" / "truth_export.txt"))
    only = tmp / "gt_only"                                           # no imu0/, cam0/, sensor.yaml
    (only / GT_CSV).parent.mkdir(parents=True)
    shutil.copy(src, only / GT_CSV)
    return {"gt-only parent": only, "gt-only mav0": only / "mav0", "gt-only estimate folder": (only / GT_CSV).parent}[kind]


@pytest.mark.parametrize("kind", ["bare csv", "8-column csv", "gt-only parent", "gt-only mav0",
                                  "gt-only estimate folder", "tum"])
def test_eval_gt_as_users_have_it_gives_the_sequence_ate(sim_run, tmp_path, capsys, kind):
    """A bare EuRoC data.csv (any name, with or without velocity/biases and header), a folder
    holding only mav0/state_groundtruth_estimate0/data.csv and a TUM file all give the ATE of the
    whole sequence; a EuRoC csv is not read as TUM (ns stamps, q_w first)."""
    seq_dir, seq, run, _ = sim_run
    ref = CE.evaluate_run(run, seq_dir, plots=False)
    gt = _write_gt(kind, seq_dir, seq, tmp_path)
    assert vio_main(["eval", str(run), "--gt", str(gt), "--no-plots"]) == 0, capsys.readouterr().err
    d = json.loads((run / "eval.json").read_text())
    assert d["ground_truth"] == str(gt) and d["association"] == ref["association"]
    for k in ("ate_se3_rmse_m", "ate_4dof_rmse_m", "ate_sim3_rmse_m"):
        assert d[k] == pytest.approx(ref[k], abs=1e-6 if kind == "tum" else 0), k


@pytest.mark.parametrize("line,bad,why", [(5, "abc", "column 3 (p_y) is not a number: 'abc'"),
                                          (7, "nan", "contain NaN or inf"),
                                          (9, "1700000000000000000", "go backwards (first at line 9)")])
def test_eval_bad_euroc_gt_names_file_and_line(sim_run, tmp_path, capsys, line, bad, why):
    seq_dir, _, run, _ = sim_run
    lines = (seq_dir / GT_CSV).read_text().splitlines(keepends=True)
    f = lines[line - 1].split(",")
    f[0 if bad.isdigit() else 2] = bad
    lines[line - 1] = ",".join(f)
    gt = tmp_path / "bad_gt.csv"
    gt.write_text("".join(lines))
    assert vio_main(["eval", str(run), "--gt", str(gt), "--no-plots"]) == 1
    err = capsys.readouterr().err
    assert f"{gt}:{line}:" in err and why in err and "Traceback" not in err


def test_eval_refuses_a_recording_as_ground_truth(tmp_path, fake_seq):
    run = tmp_path / "run"
    fake_run_sequence(fake_seq, run, td_mode="online")
    (tmp_path / "x.mcap").write_bytes(b"\x89MCAP0\r\n")
    with pytest.raises(CE.VioError, match="recording"):
        CE.evaluate_run(run, tmp_path / "x.mcap", plots=False)


def test_eval_binary_gt_is_one_sentence(sim_run, tmp_path, capsys):
    gt = tmp_path / "gt.csv"
    gt.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    assert vio_main(["eval", str(sim_run[2]), "--gt", str(gt), "--no-plots"]) == 1
    assert f"{gt}:1: is not text" in capsys.readouterr().err      # the line of the first bad byte
