"""Real data: gtsam's eqvio_processed_30s.csv (EuRoC V1_01_easy, 30 s) through
vio.datasets.eqvio: parse counts, exact stamps, the folder round trip, `vio convert eqvio`
(with --delay-cam-ms), bad input (file and 1-based line in every message, counted repairs),
and the direction of the file's T_ci checked against the data: the camera rotation fitted
from the tracks between frames 0.5 s apart must match the gyro-integrated rotation (and the
ground truth's) under the written camera-to-body T_BS, and clearly not under its inverse.
No full VIO run here."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from vio.calib.camrot import fit_rotation
from vio.datasets.eqvio import (EUROC_IMU_NOISE, gtsam_eqvio_path, is_eqvio_csv, load_eqvio,
                                read_eqvio, stamp_text_to_ns, to_sequence, write_eqvio_sequence)
from vio.errors import SequenceError, VioError
from vio.datasets.io import load_sequence
from vio.factors.camera import CameraModel

GT_TUM = Path(__file__).resolve().parents[1] / "bench" / "data" / "V1_01_easy_gt_30s.tum"
T0_NS = 1_403_715_273_262_143_000          # t0_abs 1403715273.2621431 s, to the microsecond
EUROC_T_BS_CAM0 = np.array([               # EuRoC V1_01_easy mav0/cam0/sensor.yaml
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def data():
    return read_eqvio()


@pytest.fixture(scope="module")
def seq(data):
    return to_sequence(data)


# --------------------------------------------------------------------------------------------
# parsing

def test_parse_counts_and_calibration(data, seq):
    assert len(data.imu_t_ns) == 6001
    assert len(data.frame_t_ns) == 601 and data.frame_idx.tolist() == list(range(601))
    assert len(data.obs_t_ns) == 13316 and np.unique(data.landmark_id).size == 307
    per_frame = np.bincount(data.obs_frame)
    assert 20 < per_frame.mean() < 25 and per_frame.min() >= 10
    assert data.counters == {}
    assert data.imu_t_ns[0] == T0_NS == data.frame_t_ns[0]
    assert data.frame_t_ns[-1] - data.frame_t_ns[0] == 30_000_000_000
    # EuRoC stamps a frame at every 10th IMU sample; still true after the conversion
    assert np.isin(data.frame_t_ns, data.imu_t_ns).all()
    assert (data.imu_t_ns % 1000 == 0).all()                     # whole microseconds
    assert seq.imu_calib.rate_hz == 200 and seq.cam.rate_hz == 20
    assert np.allclose(seq.cam.intrinsics, [458.654, 457.296, 367.215, 248.375])
    assert seq.cam.resolution == (752, 480) and not seq.cam.distortion.any()
    assert np.allclose(seq.cam.T_BS, EUROC_T_BS_CAM0, atol=1e-9)
    np.testing.assert_allclose(seq.cam.T_BS[:3, 3], [-0.0216, -0.0647, 0.0098], atol=1e-4)
    assert np.array_equal(seq.imu_calib.T_BS, np.eye(4))
    for k, v in EUROC_IMU_NOISE.items():
        assert getattr(seq.imu_calib, k) == v
    # pixels = the file's normalised coordinates through the zero-distortion pinhole
    np.testing.assert_allclose(CameraModel(seq.cam).undistort(seq.tracks.uv), data.xy,
                               atol=1e-12)
    assert is_eqvio_csv(gtsam_eqvio_path()) and not is_eqvio_csv(GT_TUM)


def test_stamp_text_to_ns():
    assert stamp_text_to_ns("1403715273.2621431") == T0_NS
    assert stamp_text_to_ns("1403715273.267143") == 1_403_715_273_267_143_000
    assert stamp_text_to_ns("1403715303.25714300001") == 1_403_715_303_257_143_000
    assert stamp_text_to_ns("1.0000015") == 1_000_002_000            # half to even
    assert stamp_text_to_ns("1.0000025") == 1_000_002_000
    assert stamp_text_to_ns("1e3") == 1_000_000_000_000
    for bad in ("nan", "inf", "", "1.2.3"):
        with pytest.raises(ValueError):
            stamp_text_to_ns(bad)


# --------------------------------------------------------------------------------------------
# folder round trip and the CLI

def test_folder_round_trip(tmp_path, seq):
    out = tmp_path / "V101"
    written = write_eqvio_sequence(out)
    back = load_sequence(out)                                   # no repair needed
    assert back.counters == {"cam0/data.csv:missing_images": 601}   # tracks only, no images
    assert np.array_equal(back.imu.t_ns, seq.imu.t_ns)
    assert np.array_equal(back.imu.gyro, seq.imu.gyro)
    assert np.array_equal(back.imu.accel, seq.imu.accel)
    assert np.array_equal(back.frames.t_ns, seq.frames.t_ns)
    assert np.array_equal(back.tracks.t_ns, written.tracks.t_ns)
    assert np.array_equal(back.tracks.track_id, written.tracks.track_id)
    assert np.array_equal(back.tracks.uv, written.tracks.uv)
    assert np.array_equal(back.cam.T_BS, seq.cam.T_BS)
    assert back.cam.distortion_model == "radial-tangential" and not back.cam.distortion.any()
    assert back.imu_calib.gyroscope_noise_density == 1.6968e-4
    assert back.imu_calib.accelerometer_random_walk == 3.0e-3
    assert back.frames.exposure_ns is None and back.gt is None
    assert not (out / "mav0" / "cam0" / "exposure.csv").exists()
    assert "EuRoC's official" in (out / "mav0" / "imu0" / "sensor.yaml").read_text()
    notes = (out / "NOTES.txt").read_text()
    assert "no delay" in notes and "t_imu = t_cam + td" in notes


def test_delay_cam_ms(tmp_path, seq):
    out = tmp_path / "late15"
    write_eqvio_sequence(out, delay_cam_ms=15)
    back = load_sequence(out)
    assert np.array_equal(back.frames.t_ns, seq.frames.t_ns + 15_000_000)
    assert np.array_equal(back.tracks.t_ns, seq.tracks.t_ns + 15_000_000)
    assert np.array_equal(back.imu.t_ns, seq.imu.t_ns)
    assert "camera stamps are 15.00 ms late" in (out / "NOTES.txt").read_text()
    s = load_eqvio(delay_cam_ms=-2.5)                        # early camera: any sign
    assert np.array_equal(s.frames.t_ns, seq.frames.t_ns - 2_500_000)
    with pytest.raises(VioError):
        load_eqvio(delay_cam_ms=float("nan"))


def test_convert_cli(tmp_path, capsys):
    from vio.cli import main
    out = tmp_path / "seq"
    assert main(["convert", "eqvio", "--out", str(out), "--delay-cam-ms", "15"]) == 0
    text = capsys.readouterr().out
    assert "6001 IMU samples, 601 frames" in text
    assert "td = -15.00 ms (camera stamps are 15.00 ms late)" in text
    assert load_sequence(out).frames.t_ns[0] == T0_NS + 15_000_000
    out2 = tmp_path / "seq2"
    assert main(["convert", str(gtsam_eqvio_path()), "--out", str(out2)]) == 0
    assert load_sequence(out2).frames.t_ns[0] == T0_NS
    capsys.readouterr()
    assert main(["convert", "eqvio", "--out", str(tmp_path / "s3"), "--calib", "x.yaml"]) == 1
    assert "--calib" in capsys.readouterr().err
    tum = tmp_path / "not_a_bag.tum"
    tum.write_text("0 0 0 0 0 0 0 1\n")
    assert main(["convert", str(tum), "--out", str(tmp_path / "s4"), "--delay-cam-ms", "5"]) == 1
    assert "only supported for EqVIO" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# bad input: a small excerpt of the real file, then one defect at a time

@pytest.fixture(scope="module")
def excerpt_lines():
    """header + meta + the first 0.5 s of imu and vision rows (file order kept)."""
    lines = gtsam_eqvio_path().read_text().splitlines()
    out = [lines[0]]
    for ln in lines[1:]:
        kind, t = ln.split(",", 2)[:2]
        if kind == "meta" or float(t) < 1403715273.76:
            out.append(ln)
    return out


def _write(tmp_path, lines, end="\n", name="ex.csv"):
    p = tmp_path / name
    p.write_text("\n".join(lines) + end)
    return p


def _line_of(lines, kind, k=0):
    """1-based line of the k-th row of this row_type."""
    idx = [i for i, s in enumerate(lines) if s.startswith(kind + ",")]
    return idx[k] + 1


def _set(lines, line, col, value):
    f = lines[line - 1].split(",")
    f[col] = value
    lines[line - 1] = ",".join(f)


def test_excerpt_parses(tmp_path, excerpt_lines):
    d = read_eqvio(_write(tmp_path, excerpt_lines))
    assert len(d.imu_t_ns) == 100 and len(d.frame_t_ns) == 10 and d.counters == {}


def test_truncated_last_line(tmp_path, excerpt_lines):
    lines = list(excerpt_lines)
    lines[-1] = lines[-1][: len(lines[-1]) // 2]
    p = _write(tmp_path, lines, end="")
    with pytest.raises(SequenceError) as e:
        read_eqvio(p)
    assert e.value.line == len(lines) and "truncated last line" in str(e.value)
    assert str(p) in str(e.value)
    d = read_eqvio(p, repair=True)
    assert d.counters == {"ex.csv:truncated_line_dropped": 1}
    # the same short line with a newline after it is a plain column-count error
    with pytest.raises(SequenceError, match=r"ex\.csv:%d: has \d+ columns, expected 22"
                       % len(lines)):
        read_eqvio(_write(tmp_path, lines), repair=True)


def test_nan_values(tmp_path, excerpt_lines):
    lines = list(excerpt_lines)
    ln = _line_of(lines, "imu", 7)
    _set(lines, ln, 6, "nan")                                   # gx
    lv = _line_of(lines, "vision_feature", 3)
    assert lv < ln
    _set(lines, lv, 19, "inf")                                  # v_norm
    p = _write(tmp_path, lines)
    with pytest.raises(SequenceError, match=rf"ex\.csv:{lv}: vision_feature row contains NaN "
                                            r"or inf; load with repair=True"):
        read_eqvio(p)
    with pytest.raises(SequenceError, match=rf"ex2\.csv:{ln}: imu row contains NaN or inf"):
        read_eqvio(_write(tmp_path, lines[:lv - 1] + [excerpt_lines[lv - 1]] + lines[lv:],
                          name="ex2.csv"))
    d = read_eqvio(p, repair=True)
    assert d.counters == {"ex.csv:imu_nonfinite_rows_dropped": 1,
                          "ex.csv:vision_feature_nonfinite_rows_dropped": 1}
    assert len(d.imu_t_ns) == 99 and ln not in d.imu_line.tolist()
    lines = list(excerpt_lines)
    _set(lines, _line_of(lines, "imu", 2), 1, "nan")            # t_abs
    assert read_eqvio(_write(tmp_path, lines), repair=True).counters == {
        "ex.csv:imu_nonfinite_rows_dropped": 1}


def test_non_numeric_is_an_error_even_with_repair(tmp_path, excerpt_lines):
    lines = list(excerpt_lines)
    ln = _line_of(lines, "imu", 4)
    _set(lines, ln, 9, "9.08x")                                 # ax
    with pytest.raises(SequenceError, match=rf"ex\.csv:{ln}: column 10 \(ax\) is not a number: "
                                            r"'9\.08x'"):
        read_eqvio(_write(tmp_path, lines), repair=True)
    lines = list(excerpt_lines)
    lv = _line_of(lines, "vision_feature", 5)
    _set(lines, lv, 5, "7.5")                                   # landmark_id
    with pytest.raises(SequenceError, match=rf":{lv}: column 6 \(landmark_id\) is not an "
                                            r"integer"):
        read_eqvio(_write(tmp_path, lines))


def test_non_monotonic_and_duplicate_imu(tmp_path, excerpt_lines):
    lines = list(excerpt_lines)
    a, b = _line_of(lines, "imu", 20), _line_of(lines, "imu", 21)
    lines[a - 1], lines[b - 1] = lines[b - 1], lines[a - 1]
    p = _write(tmp_path, lines)
    with pytest.raises(SequenceError, match=rf"ex\.csv:{b}: 1 imu stamp\(s\) go backwards "
                                            rf"\(first at line {b}\)"):
        read_eqvio(p)
    d = read_eqvio(p, repair=True)
    assert d.counters == {"ex.csv:imu_non_monotonic_sorted": 1}
    assert (np.diff(d.imu_t_ns) > 0).all() and len(d.imu_t_ns) == 100
    lines = list(excerpt_lines)
    c = _line_of(lines, "imu", 30)
    lines.insert(c, lines[c - 1])                                # the row again, next line
    p = _write(tmp_path, lines)
    with pytest.raises(SequenceError, match=rf":{c + 1}: 1 duplicate imu stamp"):
        read_eqvio(p)
    d = read_eqvio(p, repair=True)
    assert d.counters == {"ex.csv:imu_duplicate_stamps_dropped": 1} and len(d.imu_t_ns) == 100


def test_vision_defects(tmp_path, excerpt_lines):
    # one observation of frame 3 stamped differently from the frame's other rows
    lines = list(excerpt_lines)
    rows = [i + 1 for i, s in enumerate(lines) if s.startswith("vision_feature,")
            and s.split(",")[4] == "3"]
    _set(lines, rows[4], 1, "1403715273.4131431")
    p = _write(tmp_path, lines)
    with pytest.raises(SequenceError, match=rf":{rows[4]}: 1 vision_feature row\(s\) have a "
                                            rf"t_abs different.*line {rows[0]}"):
        read_eqvio(p)
    assert read_eqvio(p, repair=True).counters == {
        "ex.csv:vision_feature_frame_stamp_mismatch_dropped": 1}
    # a duplicate observation
    lines = list(excerpt_lines)
    lv = _line_of(lines, "vision_feature", 8)
    lines.insert(lv, lines[lv - 1])
    p = _write(tmp_path, lines)
    with pytest.raises(SequenceError, match=rf":{lv + 1}: 1 duplicate \(frame, landmark_id\)"):
        read_eqvio(p)
    d = read_eqvio(p, repair=True)
    assert d.counters == {"ex.csv:vision_feature_duplicate_observations_dropped": 1}
    # frame 5 stamped before frame 4
    lines = list(excerpt_lines)
    rows5 = [i + 1 for i, s in enumerate(lines) if s.startswith("vision_feature,")
             and s.split(",")[4] == "5"]
    for r in rows5:
        _set(lines, r, 1, "1403715273.4521431")                 # between frames 3 and 4
    p = _write(tmp_path, lines)
    with pytest.raises(SequenceError, match=rf":{rows5[0]}: 1 frame\(s\) are stamped at or "
                                            r"before the previous frame_idx \(first: frame_idx 5"):
        read_eqvio(p)
    d = read_eqvio(p, repair=True)
    assert d.counters == {"ex.csv:vision_feature_non_monotonic_frames_sorted": 1}
    assert d.frame_idx.tolist() == [0, 1, 2, 3, 5, 4, 6, 7, 8, 9]
    assert (np.diff(d.frame_t_ns) > 0).all()


def test_header_meta_and_row_type_defects(tmp_path, excerpt_lines):
    lines = list(excerpt_lines)
    lines[0] = lines[0].replace(",u_norm,", ",u,")
    with pytest.raises(SequenceError, match=r"ex\.csv:1: .*lacks column\(s\) u_norm"):
        read_eqvio(_write(tmp_path, lines))
    lines = [s for s in excerpt_lines if s.split(",")[20] != "camera_fx"]
    with pytest.raises(SequenceError, match=r"ex\.csv: missing meta key 'camera_fx'"):
        read_eqvio(_write(tmp_path, lines))
    lines = list(excerpt_lines)
    lines.append(lines[1].replace("format_version,1", "format_version,2"))
    with pytest.raises(SequenceError, match=rf":{len(lines)}: meta 'format_version' = '2' "
                                            r"contradicts line 2"):
        read_eqvio(_write(tmp_path, lines))
    lines = list(excerpt_lines)
    ln = _line_of(lines, "imu", 3)
    lines[ln - 1] = "gps" + lines[ln - 1][3:]
    p = _write(tmp_path, lines)
    with pytest.raises(SequenceError, match=rf":{ln}: unknown row_type 'gps'"):
        read_eqvio(p)
    assert read_eqvio(p, repair=True).counters == {"ex.csv:unknown_row_type_dropped": 1}
    with pytest.raises(SequenceError, match="file not found"):
        read_eqvio(tmp_path / "nope.csv")


# --------------------------------------------------------------------------------------------
# the direction of T_ci, from the data

STEP = 10            # frames per interval: 0.5 s at 20 Hz


def _visual_rotations(seq, step=STEP):
    """(t1_s, t2_s, R_c1c2) for frames step apart: the camera's rotation over the interval
    (camera-1 coordinates of camera 2's axes), fitted on the tracks (pixels -> normalised
    through cam0's model, as the estimator does). Times in seconds since the first IMU sample
    (absolute epoch seconds as floats resolve only ~0.24 us: a td step would vanish)."""
    model = CameraModel(seq.cam)
    xy = model.undistort(seq.tracks.uv)
    t, ids = seq.tracks.t_ns, seq.tracks.track_id
    ft = seq.frames.t_ns
    out = []
    for k in range(0, len(ft) - step, step):
        a, b = t == ft[k], t == ft[k + step]
        _, ia, ib = np.intersect1d(ids[a], ids[b], return_indices=True)
        R, _n, _m = fit_rotation(xy[a][ia], xy[b][ib], model.focal)      # X2 = R X1
        if R is not None:
            t0 = seq.imu.t_ns[0]
            out.append(((ft[k] - t0) * 1e-9, (ft[k + step] - t0) * 1e-9, R.T))
    t1, t2, R = (np.array(v) for v in zip(*out))
    return t1, t2, Rotation.from_matrix(R)


def _gyro_rotations(seq, t1, t2, bias, td=0.0, substeps=100):
    """IMU rotation over [t1 + td, t2 + td] (camera stamps into the IMU clock), gyro minus
    bias, midpoint rule on linearly interpolated rates."""
    ti = (seq.imu.t_ns - seq.imu.t_ns[0]) * 1e-9
    w = seq.imu.gyro
    h = (t2 - t1) / substeps
    R = Rotation.identity(len(t1))
    for k in range(substeps):
        tm = t1 + td + (k + 0.5) * h
        om = np.column_stack([np.interp(tm, ti, w[:, j]) for j in range(3)]) - bias
        R = R * Rotation.from_rotvec(om * h[:, None])
    return R


def _disagreement_deg(seq, vis, R_ic, fit_td=False):
    """Per-interval angle (deg) between the visual rotation and the gyro's conjugated by R_ic
    (camera-to-IMU rotation hypothesis), with the gyro bias (and td) fitted for THIS
    hypothesis (robust least squares). Returns (angles, bias, td)."""
    t1, t2, Rc = vis
    Ric = Rotation.from_matrix(R_ic)

    def res(x):
        Ri = _gyro_rotations(seq, t1, t2, x[:3], x[3] if fit_td else 0.0)
        return ((Ric.inv() * Ri * Ric).inv() * Rc).as_rotvec().ravel()

    x0 = np.zeros(4 if fit_td else 3)
    sol = least_squares(res, x0, loss="soft_l1", f_scale=np.radians(0.5),
                        x_scale=[0.01] * 3 + ([0.005] if fit_td else []))
    ang = np.degrees(np.linalg.norm(sol.fun.reshape(-1, 3), axis=1))
    return ang, sol.x[:3], (sol.x[3] if fit_td else 0.0)


def test_t_ci_is_camera_to_imu(seq):
    """The written T_BS (the file's T_ci read as the camera's pose in the IMU frame) makes the
    gyro and the camera agree to a fraction of a degree per 0.5 s; the inverse reading is off
    by tens of degrees wherever the rig turns. Measured (36 intervals): median 0.10 deg (90 %
    0.37, max 1.1) against 4.3 deg (23 deg median on the 6 intervals turning > 10 deg)."""
    vis = _visual_rotations(seq)
    assert len(vis[0]) >= 30                       # ~36 intervals of 0.5 s over 30 s
    R_BC = seq.cam.T_BS[:3, :3]
    turn = np.degrees(_gyro_rotations(seq, vis[0], vis[1], np.zeros(3)).magnitude()) > 10
    assert turn.sum() >= 4
    ang_ok, bias, _ = _disagreement_deg(seq, vis, R_BC)
    ang_inv, _, _ = _disagreement_deg(seq, vis, R_BC.T)
    assert np.median(ang_ok) < 1.0 and np.percentile(ang_ok, 90) < 1.0
    assert np.median(ang_ok[turn]) < 1.0
    assert np.median(ang_inv[turn]) > 5.0 and np.median(ang_inv) > 2.0
    # the fitted bias is V1_01_easy's gyro bias (OpenVINS's ground truth: -0.0022, 0.0215, 0.0770)
    np.testing.assert_allclose(bias, [-0.0022, 0.0215, 0.0770], atol=0.006)


@pytest.mark.skipif(not GT_TUM.is_file(), reason="bench/data ground truth slice not present")
def test_t_ci_direction_against_ground_truth(seq):
    """The same check with the ground-truth orientation instead of the gyro (no bias to fit)."""
    from vio.eval.tum import read_tum
    gt = read_tum(GT_TUM)
    t1, t2, Rc = _visual_rotations(seq)
    Rg = Rotation.from_quat(gt.q[:, [1, 2, 3, 0]])
    t1, t2 = t1 + seq.imu.t_ns[0] * 1e-9, t2 + seq.imu.t_ns[0] * 1e-9      # epoch s, 1 us ok
    i1, i2 = np.searchsorted(gt.t_s, t1 - 1e-3), np.searchsorted(gt.t_s, t2 - 1e-3)
    assert np.abs(gt.t_s[i1] - t1).max() < 1e-6 and np.abs(gt.t_s[i2] - t2).max() < 1e-6
    Rb = Rg[i1].inv() * Rg[i2]
    R_BC = seq.cam.T_BS[:3, :3]
    out = {}
    for name, R in (("ok", R_BC), ("inv", R_BC.T)):
        Ric = Rotation.from_matrix(R)
        out[name] = np.degrees(((Ric.inv() * Rb * Ric).inv() * Rc).magnitude())
    turn = np.degrees(Rb.magnitude()) > 10
    assert np.median(out["ok"]) < 0.5 and np.median(out["ok"][turn]) < 1.0
    assert np.median(out["inv"][turn]) > 5.0


@pytest.mark.skipif(not GT_TUM.is_file(), reason="bench/data ground truth slice not present")
def test_ground_truth_slice():
    from vio.eval.tum import read_tum
    gt = read_tum(GT_TUM)
    assert len(gt.t_s) == 603
    assert abs(gt.t_s[0] - T0_NS * 1e-9) < 1e-6 and gt.t_s[-1] >= T0_NS * 1e-9 + 30.0
    head = GT_TUM.read_text().split("\n", 3)[:3]
    assert any("rpng/open_vins" in h and "V1_01_easy.csv" in h for h in head)
    assert GT_TUM.stat().st_size < 500_000


@pytest.mark.parametrize("delay_ms", [0.0, 15.0])
def test_td_from_rotation_fit(delay_ms):
    """td (t_imu = t_cam + td) fitted with the bias on 0.2 s intervals: ~0 for the recording
    (EuRoC is hardware-synchronised; measured -0.9 ms, sigma ~0.6 ms), and the written delay
    with the right sign: camera stamps 15 ms late -> td = -15 ms."""
    s = load_eqvio(delay_cam_ms=delay_ms)
    vis = _visual_rotations(s, step=4)
    ang, _, td = _disagreement_deg(s, vis, s.cam.T_BS[:3, :3], fit_td=True)
    assert np.median(ang) < 0.5
    assert abs(td - (-delay_ms * 1e-3)) < 3e-3, td
