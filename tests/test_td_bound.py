"""The Cramer-Rao bound of td (vio.eval.td_bound) against what must hold for it: no image
motion, no td information; more data, a smaller bound; and an honest estimator's own sigma
on the same data is never below it (the estimator uses a subset of the measurements the
batch uses, with the same noise model, priors and gauge), yet not wildly above it."""
import json

import numpy as np
import pytest

from vio.configs.loader import load_config
from vio.datasets.io import load_sequence
from vio.datasets.sim import simulate
from vio.errors import VioError
from vio.eval.td_bound import td_bound
from vio.pipeline import run_sequence

TD = -0.012          # t_imu = t_cam + td: camera stamps 12 ms late


@pytest.fixture(scope="module")
def figure8(tmp_path_factory):
    d = tmp_path_factory.mktemp("tdb") / "seq"
    simulate(route="figure8", speed=2.0, duration=8.0, seed=3, still_start_s=0.0,
             effects=[f"time_offset:td_ms={TD * 1e3:g}"]).write(d)
    return d


@pytest.fixture(scope="module")
def figure8_run(figure8):
    run = figure8.parent / "run"
    return run, run_sequence(figure8, run, td_mode="online", td_init_ms=0.0, progress=False)


def test_estimators_sigma_is_not_below_the_bound(figure8, figure8_run):
    cfg = load_config(None)
    b = td_bound(load_sequence(figure8), cfg, TD, at_s=(2.0, 4.0, 6.0))
    s = figure8_run[1]
    sig = s["td_sigma_s"]
    bound = b["sigma_td_bound_s"]
    assert b["tracks_used"] > 0.8 * (b["tracks_used"] + b["tracks_refused"]), b
    assert 0 < bound <= sig, (bound, sig)
    # ... and the window keeps a real share of the information (measured 8 s: ~40 %)
    assert (bound / sig) ** 2 > 0.1, (bound, sig)
    # more data, less uncertainty: the bound shrinks with the span
    seq_bounds = [a["sigma_td_bound_s"] for a in b["at"]] + [bound]
    assert len(seq_bounds) == 4 and all(np.diff(seq_bounds) < 0), seq_bounds
    # with noise the batch's own td error is a draw of about the bound (measured -0.13 / 0.20 ms)
    assert 1e-6 < abs(b["td_batch_error_s"]) < 4 * bound, b
    # the estimator's error is a draw of about its sigma, not of the bound's
    assert abs(s["td_final_s"] - TD) < 4 * sig


def test_batch_step_finds_the_true_td_on_noise_free_data(tmp_path):
    """Noise-free measurements: the batch's own td (one Gauss-Newton step from the states cut
    at td_s) is the truth, from the truth (0) and from 1 ms off (+1 ms back): the td column
    and the cut agree."""
    seq = tmp_path / "clean"
    simulate(route="figure8", speed=2.0, duration=8.0, seed=3, still_start_s=0.0, pixel_noise_px=0.0,
             imu_noise=False, effects=[f"time_offset:td_ms={TD * 1e3:g}"]).write(seq)
    cfg = load_config(None)
    at = td_bound(load_sequence(seq), cfg, TD)
    assert abs(at["td_batch_error_s"]) < 2e-6, at                    # measured 0.4 us
    off = td_bound(load_sequence(seq), cfg, TD - 1e-3)
    assert off["td_batch_error_s"] == pytest.approx(1e-3, abs=1e-5), off   # measured +1.0006 ms


def test_parked_recording_has_no_td_information(tmp_path):
    seq = tmp_path / "parked"
    simulate(route="figure8", speed=2.0, duration=7.0, seed=1, still_start_s=5.0,
             effects=[f"time_offset:td_ms={TD * 1e3:g}"]).write(seq)
    cfg = load_config(None)
    parked = td_bound(load_sequence(seq), cfg, TD, span_s=4.0)
    moving = td_bound(load_sequence(seq), cfg, TD)
    # no image motion: d r / d td (the image velocity) is ~0, td is unobservable
    assert parked["sigma_td_bound_s"] > 0.1, parked        # > 100 ms: nothing
    assert moving["sigma_td_bound_s"] < 0.01 * parked["sigma_td_bound_s"], moving


def test_noise_and_missing_inputs(figure8, tmp_path):
    cfg = load_config(None)
    lo = td_bound(load_sequence(figure8), cfg, TD, pixel_sigma_px=0.5)["sigma_td_bound_s"]
    hi = td_bound(load_sequence(figure8), cfg, TD, pixel_sigma_px=2.0)["sigma_td_bound_s"]
    # noisier pixels, less information; at most proportionally less (the IMU's share stays)
    assert lo < hi <= 4.0 * lo * (1 + 1e-9), (lo, hi)
    seq = load_sequence(figure8)
    seq.gt = None
    with pytest.raises(VioError, match="ground truth"):
        td_bound(seq, cfg, TD)


def test_command_compares_the_run_and_writes_json_and_png(figure8, figure8_run, tmp_path, capsys):
    from vio.cli import main
    run, s = figure8_run
    assert main(["bound", str(figure8), "--run", str(run), "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "td_bound.json").read_text())
    assert (tmp_path / "td_bound.png").stat().st_size > 10_000
    assert res["td_s"] == s["td_final_s"] and res["td_from"] == "the run's final estimate"
    eff = (res["sigma_td_bound_s"] / s["td_sigma_s"]) ** 2
    assert res["run"]["efficiency"] == pytest.approx(eff) and 0.1 < eff <= 1.0
    assert len(res["at"]) >= 8                       # the bound over the span, for the figure
    out = capsys.readouterr().out
    assert f"keeps {100 * eff:.0f} % of" in out and "camera stamps are" in out and "late" in out
    # no td to cut the states at: a clear error, not a traceback
    assert main(["bound", str(tmp_path / "nowhere")]) == 1
    assert "--td-ms" in capsys.readouterr().err


def test_ground_truth_without_biases_or_velocity(tmp_path):
    """A ground truth of poses only (a TUM file, OpenVINS's vicon2gt): the velocities come from
    its positions and the IMU biases from its motion against the IMU; the bound is the same."""
    seq = tmp_path / "biased"
    simulate(route="figure8", speed=2.0, duration=8.0, seed=3, still_start_s=0.0, gyro_bias=0.08,
             accel_bias=0.2, effects=[f"time_offset:td_ms={TD * 1e3:g}"]).write(seq)
    cfg = load_config(None)
    full = td_bound(load_sequence(seq), cfg, TD)
    s = load_sequence(seq)
    bg, ba = s.gt.bg.mean(0), s.gt.ba.mean(0)
    assert np.linalg.norm(bg) > 0.05 and np.linalg.norm(ba) > 0.1       # a MEMS-sized bias
    s.gt.bg = s.gt.ba = s.gt.v = None
    poses = td_bound(s, cfg, TD)
    assert poses["bias_from"].startswith("the ground truth's motion") and full["bias_from"] == "ground truth"
    assert np.allclose(poses["bias_gyro_rad_s"], bg, atol=2e-3), (poses["bias_gyro_rad_s"], bg)   # measured 2e-4
    assert np.allclose(poses["bias_accel_m_s2"], ba, atol=2e-2), (poses["bias_accel_m_s2"], ba)   # measured 1e-3
    assert poses["sigma_td_bound_s"] == pytest.approx(full["sigma_td_bound_s"], rel=0.02)
