"""ate_rmse_m must equal what evo reports (`evo_ape tum GT EST --align`: SE3 Umeyama, no
scale) to 1e-6 relative, for the same TUM files. evo associates by nearest stamp, so the GT
file is written at exactly the estimate's stamps (our interpolation is then the identity);
a second test compares against evo's own interpolating sync on a 200 Hz GT."""
import json
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from vio.eval import metrics as M
from vio.eval.tum import read_tum, write_tum
from test_eval_synth import camera_stamps, estimate, gt_stamps, slalom

from evo.tools import file_interface as evo_file  # noqa: E402  (evo is a test dependency: missing must fail)
from evo.core import metrics as evo_metrics, sync as evo_sync  # noqa: E402
from evo.core.sync_method import SyncMethod  # noqa: E402


def _evo_ape_rmse(gt_path, est_path, sync_method=SyncMethod.nearest_time):
    ref = evo_file.read_tum_trajectory_file(str(gt_path))
    est = evo_file.read_tum_trajectory_file(str(est_path))
    ref, est = evo_sync.associate_trajectories(ref, est, max_diff=0.01, sync_method=sync_method)
    est.align(ref, correct_scale=False)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return ape.get_statistic(evo_metrics.StatisticsType.rmse), est.num_poses


@pytest.fixture
def files(tmp_path):
    t = camera_stamps(20.0, start=0.5013)   # between the 200 Hz GT samples
    est = estimate(t, td_err_s=-0.012, noise_m=0.003, seed=5, yaw_deg=35.0, rp_deg=(2.0, -1.0), shift=(4.0, -7.0, 0.5))
    write_tum(tmp_path / "est.tum", est)
    write_tum(tmp_path / "gt_at_est.tum", slalom(t))
    write_tum(tmp_path / "gt_200hz.tum", slalom(gt_stamps(21.0)))
    return tmp_path


def test_ate_equals_evo_api(files):
    ours = M.evaluate(read_tum(files / "est.tum"), read_tum(files / "gt_at_est.tum")).to_dict()
    theirs, n = _evo_ape_rmse(files / "gt_at_est.tum", files / "est.tum")
    assert ours["ate_alignment"] == "se3"
    assert n == ours["association"]["n_used"]
    assert ours["ate_rmse_m"] > 0.005                         # a non-trivial error
    assert ours["ate_rmse_m"] == pytest.approx(theirs, rel=1e-6)


def test_ate_equals_evo_interpolating_sync(files):
    ours = M.evaluate(read_tum(files / "est.tum"), read_tum(files / "gt_200hz.tum")).to_dict()
    theirs, n = _evo_ape_rmse(files / "gt_200hz.tum", files / "est.tum", SyncMethod.interpolation)
    assert n == ours["association"]["n_used"]
    exact = M.evaluate(read_tum(files / "est.tum"), read_tum(files / "gt_at_est.tum")).to_dict()["ate_rmse_m"]
    assert ours["ate_rmse_m"] != exact                        # interpolation really happened
    assert ours["ate_rmse_m"] == pytest.approx(theirs, rel=1e-6)


def test_ate_equals_evo_ape_cli(files):
    exe = shutil.which("evo_ape") or str(Path(sys.executable).with_name("evo_ape"))
    if not Path(exe).exists():
        pytest.skip("evo_ape command not installed")
    res = files / "evo_result.zip"
    out = subprocess.run([exe, "tum", str(files / "gt_at_est.tum"), str(files / "est.tum"), "--align",
                          "--save_results", str(res), "--no_warnings"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    printed = float(re.search(r"rmse\s+([0-9.eE+-]+)", out.stdout).group(1))
    with zipfile.ZipFile(res) as z:
        stats = json.loads(z.read("stats.json"))
    ours = M.evaluate(read_tum(files / "est.tum"), read_tum(files / "gt_at_est.tum")).to_dict()
    assert ours["ate_rmse_m"] == pytest.approx(stats["rmse"], rel=1e-6)
    assert ours["ate_rmse_m"] == pytest.approx(printed, abs=1e-6)    # the 6 decimals it prints


def test_umeyama_equals_evo_geometry():
    from evo.core.geometry import umeyama_alignment
    rng = np.random.default_rng(9)
    x = rng.normal(size=(100, 3)) * [4, 2, 1]
    y = 1.3 * x @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]).T + rng.normal(scale=0.05, size=(100, 3))
    for scale in (False, True):
        r, t, c = umeyama_alignment(x.T, y.T, scale)
        A = M.umeyama(x, y, with_scale=scale)
        assert np.allclose(A.R, r, atol=1e-12) and np.allclose(A.t, t, atol=1e-12) and A.s == pytest.approx(c, rel=1e-12)
