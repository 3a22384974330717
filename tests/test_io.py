"""Sequence reader/writer (vio.datasets.io): exact round trip, the EuRoC-shaped fixture, and one
test per kind of bad input, each checking the file and the 1-based line in the message, plus the
repair mode's counters."""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from vio.errors import SequenceError
from vio.datasets.io import (load_cam_yaml, load_sequence, load_tracks_csv, resolve_inside,
                             write_sequence)
from vio.datasets.types import (CameraCalib, CameraFrames, GroundTruth, ImuCalib, ImuData,
                                Sequence, Tracks)

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "euroc_mini"
T0 = 1_403_636_579_758_555_392


def synth(n_imu=200, n_cam=10, gt=True, tracks=True, exposure=True, counter=True,
          t0=T0) -> Sequence:
    rng = np.random.default_rng(7)
    t_imu = t0 + np.arange(n_imu, dtype=np.int64) * 5_000_000
    gyro = rng.standard_normal((n_imu, 3))
    accel = rng.standard_normal((n_imu, 3)) * 3 + [0, 0, 9.81]
    gyro[0] = [0.1, -0.0, 1e-300]            # values whose text form is tricky
    accel[0] = [9.80665, 1 / 3, 2.0 ** -30]
    t_cam = t0 + 2_500_000 + np.arange(n_cam, dtype=np.int64) * 50_000_000
    frames = CameraFrames(t_ns=t_cam, paths=[None] * n_cam,
                          exposure_ns=rng.integers(1_000_000, 20_000_000, n_cam) if exposure
                          else None,
                          counter=np.arange(n_cam, dtype=np.int64) + 7 if counter else None)
    R, _ = cv2.Rodrigues(np.array([0.1, -0.2, 1.5]))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.01, -0.065, 0.0098]
    cam = CameraCalib(T_BS=T, resolution=(752, 480), intrinsics=np.array([458.654, 457.296,
                      367.215, 248.375]), distortion=np.array([-0.28, 0.074, 1.9e-4, 1e-05]),
                      rate_hz=20.0)
    Ti = np.eye(4)
    Ti[:3, 3] = [0.1, 0.2, 0.3]
    imu_calib = ImuCalib(T_BS=Ti, rate_hz=200.0, gyroscope_noise_density=1.6968e-4,
                         gyroscope_random_walk=1e-05, accelerometer_noise_density=2.0e-3,
                         accelerometer_random_walk=3.0e-3)
    tr = None
    if tracks:
        tt = np.repeat(t_cam, 5)
        ids = np.tile(np.arange(5), n_cam) + np.repeat(np.arange(n_cam), 5) // 3
        tr = Tracks(t_ns=tt, track_id=ids.astype(np.int64), uv=rng.random((tt.size, 2)) * 700)
    g = None
    if gt:
        q = rng.standard_normal((n_imu // 2, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        g = GroundTruth(t_ns=t_imu[::2].copy(), p=rng.standard_normal((n_imu // 2, 3)), q=q,
                        v=rng.standard_normal((n_imu // 2, 3)),
                        bg=rng.standard_normal((n_imu // 2, 3)) * 1e-3,
                        ba=rng.standard_normal((n_imu // 2, 3)) * 1e-2)
    return Sequence(root=None, imu=ImuData(t_imu, gyro, accel), frames=frames, cam=cam,
                    imu_calib=imu_calib, tracks=tr, gt=g, name="synth")


@pytest.fixture
def seqdir(tmp_path) -> Path:
    """A valid sequence written by write_sequence (data row k is on line k + 2)."""
    return write_sequence(synth(), tmp_path / "seq")


def lines_of(path: Path) -> list:
    return path.read_text().split("\n")


def set_line(path: Path, lineno: int, text: str) -> None:
    ls = lines_of(path)
    ls[lineno - 1] = text
    path.write_text("\n".join(ls))


def expect_error(root, file_part: str, line, *words, **kw) -> SequenceError:
    with pytest.raises(SequenceError) as ei:
        load_sequence(root, **kw)
    err = ei.value
    msg = str(err)
    assert file_part in err.file and file_part in msg, msg
    assert err.line == line, msg
    if line is not None:
        assert f":{line}:" in msg
    for w in words:
        assert w in msg, msg
    return err


# --------------------------------------------------------------------------------------------
# Round trip and the EuRoC-shaped fixture
# --------------------------------------------------------------------------------------------

def test_round_trip_is_exact(tmp_path):
    seq = synth()
    img0 = (np.arange(480 * 752) % 251).astype(np.uint8).reshape(480, 752)
    outside = tmp_path / "elsewhere" / "frame_three.png"
    outside.parent.mkdir()
    img3 = np.full((480, 752), 77, np.uint8)
    cv2.imwrite(str(outside), img3)
    seq.frames.paths[3] = outside
    root = write_sequence(seq, tmp_path / "seq", images={0: img0})
    assert root == tmp_path / "seq"
    back = load_sequence(root)

    for a, b in [(seq.imu.t_ns, back.imu.t_ns), (seq.imu.gyro, back.imu.gyro),
                 (seq.imu.accel, back.imu.accel), (seq.frames.t_ns, back.frames.t_ns),
                 (seq.frames.exposure_ns, back.frames.exposure_ns),
                 (seq.frames.counter, back.frames.counter),
                 (seq.tracks.t_ns, back.tracks.t_ns), (seq.tracks.track_id, back.tracks.track_id),
                 (seq.tracks.uv, back.tracks.uv), (seq.gt.t_ns, back.gt.t_ns),
                 (seq.gt.p, back.gt.p), (seq.gt.q, back.gt.q), (seq.gt.v, back.gt.v),
                 (seq.gt.bg, back.gt.bg), (seq.gt.ba, back.gt.ba)]:
        assert a.shape == b.shape and a.dtype.kind == b.dtype.kind
        assert np.array_equal(a, b)                        # bit-exact, not approximately
    assert back.imu.t_ns.dtype == np.int64 and back.frames.exposure_ns.dtype == np.int64
    assert back.imu.gyro[0, 2] == 1e-300 and back.imu.accel[0, 1] == 1 / 3
    for f in ("T_BS", "intrinsics", "distortion"):
        assert np.array_equal(getattr(seq.cam, f), getattr(back.cam, f))
    assert (back.cam.resolution, back.cam.rate_hz, back.cam.distortion_model,
            back.cam.camera_model) == ((752, 480), 20.0, "radial-tangential", "pinhole")
    assert np.array_equal(seq.imu_calib.T_BS, back.imu_calib.T_BS)
    for f in ("rate_hz", "gyroscope_noise_density", "gyroscope_random_walk",
              "accelerometer_noise_density", "accelerometer_random_walk"):
        assert getattr(seq.imu_calib, f) == getattr(back.imu_calib, f)
    # images: frame 0 from the array, frame 3 copied in, the rest absent (tracks.csv exists)
    p0, p3 = back.frames.paths[0], back.frames.paths[3]
    assert p0.is_absolute() and p0.name == f"{seq.frames.t_ns[0]}.png"
    assert np.array_equal(cv2.imread(str(p0), cv2.IMREAD_UNCHANGED), img0)
    assert p3.parent == (root / "mav0/cam0/data").resolve()
    assert np.array_equal(cv2.imread(str(p3), cv2.IMREAD_UNCHANGED), img3)
    assert [p is None for p in back.frames.paths].count(True) == 8
    assert back.counters == {"cam0/data.csv:missing_images": 8}
    assert back.name == "seq" and back.root == root.absolute()
    # headers exactly as FORMATS.md
    mav = root / "mav0"
    assert lines_of(mav / "imu0/data.csv")[0] == (
        "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
        "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
    assert lines_of(mav / "cam0/data.csv")[0] == "#timestamp [ns],filename"
    assert lines_of(mav / "cam0/exposure.csv")[0] == "#timestamp [ns],exposure [ns]"
    assert lines_of(mav / "cam0/tracks.csv")[0] == "#timestamp [ns],track_id,u [px],v [px]"
    assert lines_of(mav / "cam0/sequence.csv")[0] == "#timestamp [ns],frame_counter"
    gt_head = lines_of(mav / "state_groundtruth_estimate0/data.csv")[0]
    assert gt_head.startswith("#timestamp, p_RS_R_x [m]") and gt_head.count(",") == 16
    # writing what was read gives the same files again (data and images)
    root2 = write_sequence(back, tmp_path / "seq2")
    for f in ("imu0/data.csv", "cam0/data.csv", "cam0/tracks.csv", "cam0/exposure.csv",
              "state_groundtruth_estimate0/data.csv", "imu0/sensor.yaml", "cam0/sensor.yaml"):
        assert (root2 / "mav0" / f).read_bytes() == (mav / f).read_bytes(), f
    # the sequence itself (writing into the folder it was read from keeps the images)
    write_sequence(back, root)
    assert load_sequence(root).frames.paths[0] == p0


def test_round_trip_optional_parts_absent(tmp_path):
    seq = synth(gt=False, tracks=False, exposure=False, counter=False)
    root = write_sequence(seq, tmp_path / "s")
    mav = root / "mav0"
    for f in ("cam0/exposure.csv", "cam0/tracks.csv", "cam0/sequence.csv",
              "state_groundtruth_estimate0/data.csv"):
        assert not (mav / f).exists()
    back = load_sequence(mav, progress=True)       # mav0 itself is accepted as the path
    assert back.tracks is None and back.gt is None
    assert back.frames.exposure_ns is None and back.frames.counter is None
    assert np.array_equal(back.imu.gyro, seq.imu.gyro)
    with pytest.raises(SequenceError, match="10 of 10 image files are missing"):
        load_sequence(root, require_images=True)


def test_rewrite_removes_optional_files_no_longer_present(tmp_path):
    root = write_sequence(synth(), tmp_path / "s")
    write_sequence(synth(gt=False, tracks=False, exposure=False, counter=False), root)
    back = load_sequence(root)
    assert back.tracks is None and back.gt is None and back.frames.exposure_ns is None
    assert back.frames.counter is None


def test_ground_truth_without_biases_round_trips(tmp_path):
    seq = synth()
    seq.gt.bg = seq.gt.ba = None
    root = write_sequence(seq, tmp_path / "s")
    assert lines_of(root / "mav0/state_groundtruth_estimate0/data.csv")[1].count(",") == 10
    back = load_sequence(root)
    assert np.array_equal(back.gt.v, seq.gt.v) and back.gt.bg is None and back.gt.ba is None
    seq.gt.v = None
    root = write_sequence(seq, tmp_path / "s2")
    back = load_sequence(root)
    assert back.gt.v is None and np.array_equal(back.gt.q, seq.gt.q)
    # 8 columns, repaired: a NaN row and a repeated row are dropped, absent groups stay None
    p = root / "mav0/state_groundtruth_estimate0/data.csv"
    ls = lines_of(p)
    assert ls[1].count(",") == 7
    ls[5] = ls[5].replace(ls[5].split(",")[2], "nan")
    ls.insert(20, ls[19])
    p.write_text("\n".join(ls))
    expect_error(root, "state_groundtruth_estimate0/data.csv", 6, "NaN or inf")
    back = load_sequence(root, repair=True)
    assert len(back.gt) == len(seq.gt) - 1 and back.gt.v is None and back.gt.ba is None
    assert back.counters["state_groundtruth_estimate0/data.csv:nonfinite_rows_dropped"] == 1
    assert back.counters["state_groundtruth_estimate0/data.csv:duplicate_stamps_dropped"] == 1


def test_euroc_fixture_loads_unchanged():
    seq = load_sequence(FIXTURE)
    mav = FIXTURE / "mav0"
    assert (len(seq.imu), len(seq.frames), len(seq.gt)) == (300, 20, 250)
    assert seq.imu.gyro.shape == seq.imu.accel.shape == (300, 3)
    assert seq.gt.q.shape == (250, 4) and seq.gt.ba.shape == (250, 3)
    assert seq.tracks is None and seq.frames.exposure_ns is None
    assert seq.name == "euroc_mini"

    # first and last values, exactly as the text says (imu0/data.csv has CRLF line ends)
    raw = (mav / "imu0/data.csv").read_bytes()
    assert b"\r\n" in raw
    rows = [r for r in raw.decode().splitlines() if r and not r.startswith("#")]
    for k in (0, -1):
        f = rows[k].split(",")
        assert seq.imu.t_ns[k] == int(f[0])
        assert seq.imu.gyro[k].tolist() == [float(x) for x in f[1:4]]
        assert seq.imu.accel[k].tolist() == [float(x) for x in f[4:7]]
    assert seq.imu.t_ns[0] == 1403636579758555392 and seq.frames.t_ns[0] == 1403636579763555584
    gt_rows = lines_of(mav / "state_groundtruth_estimate0/data.csv")
    assert gt_rows[0].startswith("#timestamp, p_RS_R_x [m], p_RS_R_y [m]")
    f = [x.strip() for x in gt_rows[1].split(",")]
    assert len(f) == 17
    assert seq.gt.t_ns[0] == int(f[0]) and seq.gt.p[0].tolist() == [float(x) for x in f[1:4]]
    assert seq.gt.ba[-1].tolist() == [-0.025266, 0.136696, 0.075593]
    assert seq.gt.t_ns[-1] == int(gt_rows[-2].split(",")[0])

    # sensor.yaml: cam0 starts with %YAML:1.0; EuRoC's numbers
    assert (mav / "cam0/sensor.yaml").read_text().startswith("%YAML:1.0\n")
    assert seq.cam.intrinsics.tolist() == [458.654, 457.296, 367.215, 248.375]
    assert seq.cam.distortion.tolist() == [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
    assert seq.cam.T_BS[0, 1] == -0.999880929698 and seq.cam.resolution == (752, 480)
    assert seq.cam.rate_hz == 20.0 and seq.imu_calib.rate_hz == 200.0
    assert seq.imu_calib.gyroscope_noise_density == 1.6968e-04
    assert seq.imu_calib.accelerometer_random_walk == 3.0e-3
    assert np.array_equal(seq.imu_calib.T_BS, np.eye(4))

    # 3 of 20 images exist (frames 0, 9, 19): absolute paths, the rest None and counted
    present = [i for i, p in enumerate(seq.frames.paths) if p is not None]
    assert present == [0, 9, 19]
    assert all(p.is_absolute() and p.is_file() for p in seq.frames.paths if p is not None)
    assert seq.counters == {"cam0/data.csv:missing_images": 17}
    # no tracks.csv: with require_images the first missing image (frame 1, line 3) is an error
    err = expect_error(FIXTURE, "cam0/data.csv", 3, "17 of 20 image files are missing",
                       require_images=True)
    assert "1403636579813555456.png" in str(err)


# --------------------------------------------------------------------------------------------
# Bad input: file and line in the message
# --------------------------------------------------------------------------------------------

def test_wrong_column_count(seqdir):
    p = seqdir / "mav0/imu0/data.csv"
    ls = lines_of(p)
    set_line(p, 10, ",".join(ls[9].split(",")[:6]))
    expect_error(seqdir, "imu0/data.csv", 10, "has 6 columns, expected 7")
    expect_error(seqdir, "imu0/data.csv", 10, repair=True)   # not repairable mid-file


def test_wrong_column_count_in_ground_truth(seqdir):
    p = seqdir / "mav0/state_groundtruth_estimate0/data.csv"
    ls = lines_of(p)
    set_line(p, 2, ",".join(ls[1].split(",")[:9]))           # first row decides: 9 is no layout
    expect_error(seqdir, "state_groundtruth_estimate0/data.csv", 2,
                 "has 9 columns, expected 8 or 11 or 14 or 17")


def test_non_numeric_field(seqdir):
    p = seqdir / "mav0/imu0/data.csv"
    f = lines_of(p)[6].split(",")
    f[3] = "abc"
    set_line(p, 7, ",".join(f))
    expect_error(seqdir, "imu0/data.csv", 7, "column 4", "not a number", "'abc'")


def test_non_integer_track_id(seqdir):
    p = seqdir / "mav0/cam0/tracks.csv"
    f = lines_of(p)[20].split(",")
    f[1] = "3.5"
    set_line(p, 21, ",".join(f))
    expect_error(seqdir, "cam0/tracks.csv", 21, "track_id", "not an integer")


@pytest.mark.parametrize("bad", ["nan", "inf", "-Infinity"])
def test_nan_inf_rejected_then_repaired(seqdir, bad):
    p = seqdir / "mav0/imu0/data.csv"
    for ln in (12, 40):
        f = lines_of(p)[ln - 1].split(",")
        f[5] = bad
        set_line(p, ln, ",".join(f))
    expect_error(seqdir, "imu0/data.csv", 12, "2 row(s) contain NaN or inf", "first at line 12")
    seq = load_sequence(seqdir, repair=True)
    assert len(seq.imu) == 198 and np.isfinite(seq.imu.accel).all()
    assert seq.counters["imu0/data.csv:nonfinite_rows_dropped"] == 2


def test_nan_in_ground_truth(seqdir):
    p = seqdir / "mav0/state_groundtruth_estimate0/data.csv"
    f = lines_of(p)[30].split(",")
    f[2] = "NaN"
    set_line(p, 31, ",".join(f))
    expect_error(seqdir, "state_groundtruth_estimate0/data.csv", 31, "NaN or inf")


def _rewrite_first_column(path: Path, fn):
    ls = lines_of(path)
    out = [ls[0]]
    for s in ls[1:]:
        if s:
            t, rest = s.split(",", 1)
            s = f"{fn(int(t))},{rest}"
        out.append(s)
    path.write_text("\n".join(out))


def test_seconds_instead_of_nanoseconds(seqdir):
    p = seqdir / "mav0/imu0/data.csv"
    _rewrite_first_column(p, lambda t: f"{t / 1e9:.9f}")
    expect_error(seqdir, "imu0/data.csv", 2, "timestamps look like seconds, expected nanoseconds")


def test_seconds_detected_in_ground_truth_and_cam(tmp_path):
    root = write_sequence(synth(), tmp_path / "a")
    _rewrite_first_column(root / "mav0/state_groundtruth_estimate0/data.csv",
                          lambda t: f"{t / 1e9:.6f}")
    expect_error(root, "state_groundtruth_estimate0/data.csv", 2, "look like seconds")
    root = write_sequence(synth(t0=0), tmp_path / "b")         # stamps from 0: step decides
    _rewrite_first_column(root / "mav0/cam0/data.csv", lambda t: f"{t / 1e9:.4f}")
    expect_error(root, "cam0/data.csv", 2, "look like seconds")


def test_integer_microseconds_detected(seqdir):
    _rewrite_first_column(seqdir / "mav0/cam0/data.csv", lambda t: t // 1000)
    expect_error(seqdir, "cam0/data.csv", 2, "timestamps look like microseconds")
    root = seqdir
    write_sequence(synth(), root)
    _rewrite_first_column(root / "mav0/state_groundtruth_estimate0/data.csv",
                          lambda t: t // 1000_000)
    expect_error(root, "state_groundtruth_estimate0/data.csv", 2, "look like milliseconds")


def test_truncated_last_line(seqdir):
    p = seqdir / "mav0/imu0/data.csv"
    text = p.read_text()
    p.write_text(text[: text.rstrip("\n").rfind(",") - 3])     # cut inside the last row
    last = len(lines_of(p))
    assert last == 201
    expect_error(seqdir, "imu0/data.csv", last, "truncated last line")
    seq = load_sequence(seqdir, repair=True)
    assert len(seq.imu) == 199
    assert seq.counters["imu0/data.csv:truncated_line_dropped"] == 1
    # the same bad row WITH a newline after it is an ordinary column-count error, not repaired
    p.write_text(p.read_text() + "\n")
    expect_error(seqdir, "imu0/data.csv", last, "has 6 columns", repair=True)


def test_truncated_line_cut_inside_a_number(seqdir):
    p = seqdir / "mav0/cam0/tracks.csv"
    text = p.read_text().rstrip("\n")
    p.write_text(text[:-1] + "e")                               # "123.45e": not a number
    n = len(lines_of(p))
    expect_error(seqdir, "cam0/tracks.csv", n, "truncated last line", "not a number")
    seq = load_sequence(seqdir, repair=True)
    assert seq.counters["cam0/tracks.csv:truncated_line_dropped"] == 1
    assert len(seq.tracks) == 49


def test_non_monotonic_stamps(seqdir):
    p = seqdir / "mav0/imu0/data.csv"
    ls = lines_of(p)
    ls[50], ls[51] = ls[51], ls[50]                            # lines 51 and 52 swapped
    ls[120], ls[121] = ls[121], ls[120]
    p.write_text("\n".join(ls))
    expect_error(seqdir, "imu0/data.csv", 52, "2 timestamp(s) go backwards (first at line 52)")
    seq = load_sequence(seqdir, repair=True)
    ref = synth()
    assert np.array_equal(seq.imu.t_ns, ref.imu.t_ns)          # sorted back, rows move together
    assert np.array_equal(seq.imu.gyro, ref.imu.gyro)
    assert seq.counters["imu0/data.csv:non_monotonic_sorted"] == 2


def test_duplicate_stamps_count_and_first_line(seqdir):
    p = seqdir / "mav0/cam0/data.csv"
    ls = lines_of(p)
    ls.insert(5, ls[4])          # line 6 repeats line 5
    ls.insert(9, ls[8])          # line 10 repeats line 9
    ls.insert(10, ls[8])         # line 11 too
    p.write_text("\n".join(ls))
    expect_error(seqdir, "cam0/data.csv", 6, "3 duplicate timestamp(s) (first at line 6)")
    seq = load_sequence(seqdir, repair=True)
    assert np.array_equal(seq.frames.t_ns, synth().frames.t_ns)
    assert seq.counters["cam0/data.csv:duplicate_stamps_dropped"] == 3


def test_backwards_and_duplicates_reported_together(seqdir):
    p = seqdir / "mav0/imu0/data.csv"
    ls = lines_of(p)
    ls[30], ls[31] = ls[31], ls[30]          # backwards at line 32
    ls.insert(20, ls[19])                    # duplicate at line 21
    p.write_text("\n".join(ls))
    err = expect_error(seqdir, "imu0/data.csv", 21, "1 timestamp(s) go backwards",
                       "1 duplicate row(s) (same stamp and values; first at line 21)")
    assert "first at line 33" in str(err)    # the swap moved down one line by the insert
    seq = load_sequence(seqdir, repair=True)
    assert seq.counters["imu0/data.csv:non_monotonic_sorted"] == 1
    assert seq.counters["imu0/data.csv:duplicate_stamps_dropped"] == 1
    assert np.array_equal(seq.imu.t_ns, synth().imu.t_ns)


def test_imu_bursts_with_equal_stamps_are_kept_in_file_order(tmp_path):
    """imu_batch: samples delivered in bursts of 4, all stamped at the burst's last sample.
    Equal stamps with different values are data, not duplicates (both modes); an exact repeat
    of a row is still a duplicate."""
    seq = synth(n_imu=200)
    t_true = seq.imu.t_ns.copy()
    seq.imu.t_ns = t_true[np.arange(200) // 4 * 4 + 3]
    root = write_sequence(seq, tmp_path / "b")
    for repair in (False, True):
        back = load_sequence(root, repair=repair)
        assert np.array_equal(back.imu.t_ns, seq.imu.t_ns)
        assert np.array_equal(back.imu.gyro, seq.imu.gyro)        # order within bursts kept
        assert back.counters["imu0/data.csv:equal_stamp_samples"] == 150
        assert "imu0/data.csv:gaps" not in back.counters           # bursts are not gaps
    p = root / "mav0/imu0/data.csv"
    ls = lines_of(p)
    ls.insert(11, ls[10])                                           # exact repeat at line 12
    p.write_text("\n".join(ls))
    expect_error(root, "imu0/data.csv", 12, "1 duplicate row(s) (same stamp and values")
    back = load_sequence(root, repair=True)
    assert np.array_equal(back.imu.gyro, seq.imu.gyro)
    assert back.counters["imu0/data.csv:duplicate_stamps_dropped"] == 1
    assert back.counters["imu0/data.csv:equal_stamp_samples"] == 150


def test_gaps_are_counted_not_errors(seqdir):
    p = seqdir / "mav0/imu0/data.csv"
    ls = lines_of(p)
    del ls[100:106]                          # 7 periods: > 5 -> one gap
    del ls[50:53]                            # 4 periods: not a gap
    p.write_text("\n".join(ls))
    c = seqdir / "mav0/cam0/data.csv"
    ls = lines_of(c)
    del ls[4]                                # 2 frame periods: > 1.5 -> one gap
    c.write_text("\n".join(ls))
    seq = load_sequence(seqdir, repair=True)
    assert seq.counters["imu0/data.csv:gaps"] == 1
    assert seq.counters["cam0/data.csv:gaps"] == 1
    # without repair the missing frame still mismatches exposure.csv, so check that error too
    expect_error(seqdir, "cam0/exposure.csv", 5, "1 stamp(s) are not frames of cam0/data.csv")


def test_comments_blank_lines_crlf_spaces_accepted(seqdir):
    ref = load_sequence(seqdir)
    p = seqdir / "mav0/imu0/data.csv"
    ls = lines_of(p)
    out = [ls[0], "", "# a comment", "   "]
    out += [", ".join(s.split(",")) + "  " for s in ls[1:60] if s]
    out += ["  # indented comment", ""]
    out += [s for s in ls[60:] if s]
    p.write_bytes(("\r\n".join(out) + "\r\n").encode())
    seq = load_sequence(seqdir)
    assert np.array_equal(seq.imu.t_ns, ref.imu.t_ns)
    assert np.array_equal(seq.imu.gyro, ref.imu.gyro)
    # line numbers still count every physical line (CRLF, blanks, comments)
    bad = out[:]
    bad[100] = bad[100].replace(",", ";", 1)
    p.write_bytes(("\r\n".join(bad) + "\r\n").encode())
    expect_error(seqdir, "imu0/data.csv", 101, "has 6 columns")


def test_header_without_hash_is_accepted(seqdir):
    p = seqdir / "mav0/cam0/data.csv"
    set_line(p, 1, "timestamp [ns],filename")
    assert len(load_sequence(seqdir).frames) == 10


@pytest.mark.parametrize("name", ["../x.png", "../../etc/passwd", "/etc/passwd",
                                  "sub/../../x.png", "C:\\Windows\\x.png", "\\\\server\\x.png"])
def test_image_path_escaping_is_always_an_error(seqdir, name):
    p = seqdir / "mav0/cam0/data.csv"
    t = lines_of(p)[3].split(",")[0]
    set_line(p, 4, f"{t},{name}")
    expect_error(seqdir, "cam0/data.csv", 4, repr(name))
    expect_error(seqdir, "cam0/data.csv", 4, repr(name), repair=True)


def test_symlink_resolving_outside_is_an_error(seqdir, tmp_path):
    secret = tmp_path / "secret.png"
    secret.write_bytes(b"x")
    data = seqdir / "mav0/cam0/data"
    t = int(synth().frames.t_ns[2])
    os.symlink(secret, data / f"{t}.png")
    expect_error(seqdir, "cam0/data.csv", 4, "resolves outside", repair=True)
    # a symlink that stays inside cam0/data is fine; a symlinked cam0/data folder is fine too
    os.unlink(data / f"{t}.png")
    (data / "real.png").write_bytes(b"x")
    os.symlink(data / "real.png", data / f"{t}.png")
    assert load_sequence(seqdir).frames.paths[2] is not None
    moved = tmp_path / "images_elsewhere"
    shutil.move(str(data), str(moved))
    os.symlink(moved, data)
    assert load_sequence(seqdir).frames.paths[2] is not None


def test_resolve_inside(tmp_path):
    base = tmp_path / "data"
    base.mkdir()
    assert resolve_inside(base, "a.png", "f.csv", 3) == base.resolve() / "a.png"
    assert resolve_inside(base, "./sub/a.png", "f.csv", 3) == base.resolve() / "sub" / "a.png"
    with pytest.raises(SequenceError, match="'..'"):
        resolve_inside(base, "sub/../a.png", "f.csv", 3)     # '..' is refused even if inside
    for bad in ("../a.png", "/etc/passwd", "", "a/../../b"):
        with pytest.raises(SequenceError) as ei:
            resolve_inside(base, bad, "f.csv", 3)
        assert ei.value.file == "f.csv" and ei.value.line == 3


def test_missing_required_files(seqdir):
    (seqdir / "mav0/imu0/data.csv").unlink()
    expect_error(seqdir, "imu0/data.csv", None, "file not found")
    with pytest.raises(SequenceError, match="no mav0"):
        load_sequence(seqdir / "mav0" / "imu0")
    with pytest.raises(SequenceError, match="no such folder"):
        load_sequence(seqdir / "nope")


def test_empty_file_and_binary_file(seqdir):
    (seqdir / "mav0/cam0/data.csv").write_text("#timestamp [ns],filename\n")
    expect_error(seqdir, "cam0/data.csv", None, "no data rows")
    (seqdir / "mav0/cam0/data.csv").write_bytes(b"#t\n1,a\n\xff\xfe\x00garbage")
    expect_error(seqdir, "cam0/data.csv", 3, "not UTF-8")


def test_sensor_yaml_missing_key_and_bad_values(seqdir):
    y = seqdir / "mav0/cam0/sensor.yaml"
    good = y.read_text()
    y.write_text("\n".join(s for s in good.split("\n") if not s.startswith("rate_hz")))
    expect_error(seqdir, "cam0/sensor.yaml", None, "missing required key 'rate_hz'")
    y.write_text(good.replace("intrinsics: [458.654, ", "intrinsics: ["))
    ln = 1 + [i for i, s in enumerate(good.split("\n")) if s.startswith("intrinsics")][0]
    expect_error(seqdir, "cam0/sensor.yaml", ln, "key 'intrinsics'", "list of 4 numbers")
    y.write_text(good.replace("distortion_model: radial-tangential", "distortion_model: cubic"))
    expect_error(seqdir, "cam0/sensor.yaml", ln + 1, "unsupported 'cubic'")
    y.write_text(good.replace("rows: 4", "rows: 3", 1))
    expect_error(seqdir, "cam0/sensor.yaml", 6, "key 'T_BS'", "rows: 4")
    y.write_text(good + "bad: [1, 2\n")
    err = expect_error(seqdir, "cam0/sensor.yaml", good.count("\n") + 2, "not valid YAML")
    assert err.line is not None
    y.write_text(good)
    i = seqdir / "mav0/imu0/sensor.yaml"
    txt = i.read_text()
    i.write_text("\n".join(s for s in txt.split("\n") if "gyroscope_random_walk" not in s))
    expect_error(seqdir, "imu0/sensor.yaml", None, "'gyroscope_random_walk'")


def test_sensor_yaml_opencv_style_is_accepted(tmp_path):
    """%YAML:1.0 + '---', !!opencv-matrix, and '1e-3' (a string to PyYAML) all read."""
    p = tmp_path / "sensor.yaml"
    p.write_text("%YAML:1.0\n---\nT_BS: !!opencv-matrix\n  rows: 4\n  cols: 4\n  dt: d\n"
                 "  data: [1, 0, 0, 0.5, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]\n"
                 "rate_hz: 30\nresolution: [640, 480]\nintrinsics: [400, 401, 320, 240]\n"
                 "distortion_model: equidistant\ndistortion_coefficients: [1e-3, 0, 0, 0]\n")
    c = load_cam_yaml(p)
    assert c.T_BS[0, 3] == 0.5 and c.rate_hz == 30.0 and c.distortion[0] == 1e-3
    assert c.distortion_model == "equidistant" and c.camera_model == "pinhole"


def test_exposure_and_sequence_must_match_frames(seqdir):
    e = seqdir / "mav0/cam0/exposure.csv"
    good = e.read_text()
    f = lines_of(e)[5].split(",")
    set_line(e, 6, f"{int(f[0]) + 1},{f[1]}")                 # stamp off by 1 ns
    err = expect_error(seqdir, "cam0/exposure.csv", 6, "1 stamp(s) are not frames",
                       "1 frame(s) of cam0/data.csv have no row")
    assert str(int(f[0])) in str(err)
    seq = load_sequence(seqdir, repair=True)
    assert len(seq.frames) == 9 and int(f[0]) not in seq.frames.t_ns.tolist()
    assert seq.counters["cam0/exposure.csv:not_frame_stamp_dropped"] == 1
    assert seq.counters["cam0/exposure.csv:frames_without_row_dropped"] == 1
    # the other per-frame arrays and the tracks stay aligned with the remaining frames
    ref = synth()
    keep = ref.frames.t_ns != int(f[0])
    assert np.array_equal(seq.frames.exposure_ns, ref.frames.exposure_ns[keep])
    assert np.array_equal(seq.frames.counter, ref.frames.counter[keep])
    assert seq.counters["cam0/tracks.csv:not_frame_stamp_dropped"] == 5
    e.write_text(good)
    s = seqdir / "mav0/cam0/sequence.csv"
    ls = lines_of(s)
    del ls[3]
    s.write_text("\n".join(ls))
    expect_error(seqdir, "cam0/sequence.csv", None, "1 frame(s) of cam0/data.csv have no row")


def test_exposure_units(seqdir):
    e = seqdir / "mav0/cam0/exposure.csv"
    ls = lines_of(e)
    rows = [s.split(",") for s in ls[1:] if s]
    ms = [int(r[1]) // 10**6 for r in rows]                    # exposure written in ms
    e.write_text("\n".join([ls[0]] + [f"{r[0]},{m}" for r, m in zip(rows, ms)]) + "\n")
    expect_error(seqdir, "cam0/exposure.csv", 2 + int(np.argmax(ms)), "look like milliseconds")
    e.write_text("\n".join([ls[0]] + [f"{r[0]},{int(r[1]) / 1e9}" for r in rows]) + "\n")
    expect_error(seqdir, "cam0/exposure.csv", 2, "exposure [ns]", "not an integer")


def test_tracks_at_non_frame_stamps(seqdir):
    p = seqdir / "mav0/cam0/tracks.csv"
    f = lines_of(p)[11].split(",")
    set_line(p, 12, ",".join([str(int(f[0]) + 20_000_000)] + f[1:]))
    expect_error(seqdir, "cam0/tracks.csv", 12, "1 observation(s) at stamps that are not frames")
    seq = load_sequence(seqdir, repair=True)
    assert len(seq.tracks) == 49
    assert seq.counters["cam0/tracks.csv:not_frame_stamp_dropped"] == 1


def test_duplicate_track_observations(seqdir):
    p = seqdir / "mav0/cam0/tracks.csv"
    ls = lines_of(p)
    dup = ls[7].split(",")
    ls.insert(30, ",".join(dup[:2] + ["1.0", "2.0"]))         # same (t, id) again at line 31
    p.write_text("\n".join(ls))
    expect_error(seqdir, "cam0/tracks.csv", 31, "1 duplicate (timestamp, track_id)")
    seq = load_sequence(seqdir, repair=True)
    ref = synth().tracks
    assert np.array_equal(seq.tracks.uv, ref.uv)               # the first one is kept
    assert seq.counters["cam0/tracks.csv:duplicate_observations_dropped"] == 1


def test_tracks_in_any_order_come_back_sorted_by_time(seqdir):
    p = seqdir / "mav0/cam0/tracks.csv"
    ls = lines_of(p)
    rows = [s for s in ls[1:] if s]
    p.write_text("\n".join([ls[0]] + rows[::-1]) + "\n")
    tr = load_sequence(seqdir).tracks
    assert (np.diff(tr.t_ns) >= 0).all()
    ref = synth().tracks
    order = np.lexsort((-np.arange(len(ref)), ref.t_ns))       # reversed within each frame
    assert np.array_equal(tr.uv, ref.uv[order]) and np.array_equal(tr.track_id,
                                                                    ref.track_id[order])


def test_require_images_is_satisfied_by_tracks(seqdir):
    seq = load_sequence(seqdir, require_images=True)          # tracks.csv exists
    assert seq.counters["cam0/data.csv:missing_images"] == 10
    (seqdir / "mav0/cam0/tracks.csv").unlink()
    expect_error(seqdir, "cam0/data.csv", 2, "10 of 10 image files are missing",
                 require_images=True)


def test_quaternion_norm_checked(seqdir):
    p = seqdir / "mav0/state_groundtruth_estimate0/data.csv"
    f = lines_of(p)[9].split(",")
    f[4:8] = ["0.5", "0.5", "0.5", "0.1"]
    set_line(p, 10, ",".join(f))
    expect_error(seqdir, "state_groundtruth_estimate0/data.csv", 10, "not unit length")


def test_big_tracks_file_is_fast_and_names_deep_lines(tmp_path):
    """100k observations: the vectorised path; an error deep inside still names its line."""
    n_cam, per = 1000, 100
    seq = synth(n_imu=20, n_cam=n_cam, gt=False)
    rng = np.random.default_rng(3)
    t = np.repeat(seq.frames.t_ns, per)
    seq.tracks = Tracks(t_ns=t, track_id=np.tile(np.arange(per, dtype=np.int64), n_cam),
                        uv=rng.random((t.size, 2)) * 700)
    seq.imu = ImuData(T0 + np.arange(20_001, dtype=np.int64) * 5_000_000,
                      np.zeros((20_001, 3)), np.zeros((20_001, 3)))
    root = write_sequence(seq, tmp_path / "big")
    t0 = time.perf_counter()
    back = load_sequence(root)
    dt = time.perf_counter() - t0
    assert np.array_equal(back.tracks.uv, seq.tracks.uv)
    assert dt < 5.0, f"loading 100k track rows took {dt:.1f} s"
    p = root / "mav0/cam0/tracks.csv"
    text = p.read_text().split("\n")
    text[90_000] = text[90_000].replace(",", ",x", 1)
    p.write_text("\n".join(text))
    with pytest.raises(SequenceError) as ei:
        load_tracks_csv(p, back.frames.t_ns)
    assert ei.value.line == 90_001 and "not an integer" in str(ei.value)
