"""Recordings (ROS1 bag, ROS2 bag, MCAP) in, Kalibr / TUM-VI calibration, RUN/vio.mcap out.

A short simulated sequence (with rendered images) is written as a folder and, with the same
libraries a recorder uses, as a ROS1 bag, a ROS2 bag (sqlite3 and mcap storage) and a plain
MCAP. Reading them back must give exactly the folder's IMU samples, stamps and images.
"""
from __future__ import annotations

import copy
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from vio.datasets.bag_write import write_recording
from vio.errors import VioError
from vio.datasets.io import load_sequence, write_sequence
from vio.datasets.kalibr import (is_tumvi, load_calibration, load_tumvi, read_tumvi_times,
                                 write_kalibr_camchain, write_kalibr_imu)
from vio.datasets.rosbag import (decode_image, is_recording, list_topics, load_recording,
                                 stream)
from vio.datasets.timefmt import td_words

FIXTURES = Path(__file__).parent / "fixtures" / "kalibr"
FORMATS = ("ros1", "ros2", "ros2-mcap", "mcap")
NAMES = {"ros1": "rec.bag", "ros2": "rec_ros2", "ros2-mcap": "rec_ros2_mcap", "mcap": "rec.mcap"}
IMU_LAT, IMG_LAT = 1_000_000, 15_000_000      # the writer's default transport latencies


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    # the recording PNG cache goes to the test's tmp folder, never to ~/.cache
    monkeypatch.setenv("VIO_CACHE_DIR", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from vio.datasets.sim.core import simulate
    r = simulate(route="slalom", duration=2.5, seed=7, images=True)
    root = tmp_path_factory.mktemp("sim") / "seq"
    write_sequence(r.seq, root, images=r.images)
    return root, load_sequence(root)


@pytest.fixture(scope="module")
def recordings(sim, tmp_path_factory):
    _, seq = sim
    d = tmp_path_factory.mktemp("recs")
    out = {fmt: write_recording(seq, d / NAMES[fmt], fmt=fmt) for fmt in FORMATS}
    return d, out


def _images_equal(paths_a, paths_b):
    assert len(paths_a) == len(paths_b)
    for a, b in zip(paths_a, paths_b):
        ia = cv2.imread(str(a), cv2.IMREAD_UNCHANGED)
        ib = cv2.imread(str(b), cv2.IMREAD_UNCHANGED)
        assert ia is not None and ib is not None
        assert ia.dtype == np.uint8 and ia.shape == ib.shape
        assert np.array_equal(ia, ib), f"{a} differs from {b}"


# ---------------------------------------------------------------------------------------------
# read back what a recorder wrote

@pytest.mark.parametrize("fmt", FORMATS)
def test_recording_reads_back_identical(sim, recordings, fmt, tmp_path):
    root, seq = sim
    rec = recordings[1][fmt]
    assert is_recording(rec) and not is_recording(root)
    got = load_recording(rec, calib=root, cache_dir=tmp_path / "c")
    assert np.array_equal(got.imu.t_ns, seq.imu.t_ns)
    np.testing.assert_allclose(got.imu.gyro, seq.imu.gyro, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.imu.accel, seq.imu.accel, rtol=0, atol=1e-9)
    assert np.array_equal(got.imu.gyro, seq.imu.gyro)          # float64 all the way: exact
    assert np.array_equal(got.frames.t_ns, seq.frames.t_ns)
    _images_equal(got.frames.paths, seq.frames.paths)
    assert got.counters == {}
    np.testing.assert_array_equal(got.cam.T_BS, seq.cam.T_BS)
    np.testing.assert_array_equal(got.cam.intrinsics, seq.cam.intrinsics)
    assert got.cam.resolution == seq.cam.resolution and got.cam.rate_hz == seq.cam.rate_hz
    np.testing.assert_array_equal(got.imu_calib.T_BS, seq.imu_calib.T_BS)
    assert got.imu_calib.gyroscope_noise_density == seq.imu_calib.gyroscope_noise_density
    assert got.topics == {"imu": "/imu0", "image": "/cam0/image_raw"}   # camera_info ignored


@pytest.mark.parametrize("fmt", ["ros1", "mcap"])
def test_measurement_time_is_header_stamp_not_log_time(sim, recordings, fmt):
    _, seq = sim
    n_imu = n_img = 0
    last_log = 0
    for m in stream(recordings[1][fmt]):            # a generator, in recording order
        assert m.log_ns >= last_log
        last_log = m.log_ns
        lat = m.log_ns - m.t_ns
        if hasattr(m, "gyro"):
            assert lat == IMU_LAT
            n_imu += 1
        else:
            assert lat == IMG_LAT
            assert m.grey().shape == (seq.cam.resolution[1], seq.cam.resolution[0])
            n_img += 1
    assert (n_imu, n_img) == (len(seq.imu), len(seq.frames))


def test_cache_is_reused_and_invalidated(sim, recordings, monkeypatch):
    root, seq = sim
    rec = recordings[1]["ros2"]
    first = load_recording(rec, calib=root)
    import vio.datasets.rosbag as rb

    def boom(*a, **k):
        raise AssertionError("decoded again although cached")
    monkeypatch.setattr(rb, "decode_image", boom)
    again = load_recording(rec, calib=root)
    assert again.frames.paths == first.frames.paths
    assert np.array_equal(again.imu.accel, seq.imu.accel)
    # a different topic choice is a different cache entry -> decodes -> boom
    with pytest.raises(AssertionError):
        load_recording(rec, calib=root, image_topic="/cam0/image_raw", imu_topic="/imu0")


def test_convert_cli_writes_the_same_folder(sim, recordings, tmp_path, capsys):
    from vio.cli import main
    root, seq = sim
    out = tmp_path / "conv"
    assert main(["convert", str(recordings[1]["ros1"]), "--out", str(out), "--calib", str(root)]) == 0
    assert f"{len(seq.imu)} IMU samples, {len(seq.frames)} frames" in capsys.readouterr().out
    back = load_sequence(out)
    assert np.array_equal(back.imu.t_ns, seq.imu.t_ns)
    assert np.array_equal(back.imu.gyro, seq.imu.gyro)
    assert np.array_equal(back.imu.accel, seq.imu.accel)
    assert np.array_equal(back.frames.t_ns, seq.frames.t_ns)
    _images_equal(back.frames.paths, seq.frames.paths)
    for f in ("cam0/sensor.yaml", "imu0/sensor.yaml"):
        assert (out / "mav0" / f).read_text() == (root / "mav0" / f).read_text()
    # an existing non-empty folder is refused
    assert main(["convert", str(recordings[1]["ros1"]), "--out", str(out), "--calib", str(root)]) == 1
    assert "exists" in capsys.readouterr().err


def test_convert_without_calibration_leaves_sensor_yaml_out(sim, recordings, tmp_path):
    from vio.cli import main
    out = tmp_path / "nocal"
    assert main(["convert", str(recordings[1]["mcap"]), "--out", str(out)]) == 0
    assert (out / "mav0" / "imu0" / "data.csv").is_file()
    assert not (out / "mav0" / "cam0" / "sensor.yaml").exists()
    assert len(list((out / "mav0" / "cam0" / "data").glob("*.png"))) == len(sim[1].frames)


def test_compressed_png_images_are_lossless(sim, tmp_path):
    root, seq = sim
    rec = write_recording(seq, tmp_path / "c.bag", fmt="ros1", compressed=True)
    assert {t.name: t.msgtype for t in list_topics(rec)}["/cam0/image_raw"] == \
        "sensor_msgs/msg/CompressedImage"
    got = load_recording(rec, calib=root)
    _images_equal(got.frames.paths, seq.frames.paths)


def test_kalibr_sidecar_next_to_the_recording(sim, tmp_path):
    _, seq = sim
    s = copy.deepcopy(seq)
    s.td_prior_s = -0.0123
    rec = write_recording(s, tmp_path / "r" / "x.mcap", fmt="mcap", kalibr_dir=tmp_path / "r")
    got = load_recording(rec)                      # no calib: camchain-imucam.yaml next to it
    assert got.td_prior_s == pytest.approx(-0.0123, abs=0)
    np.testing.assert_allclose(got.cam.T_BS, seq.cam.T_BS, atol=1e-12)
    assert got.imu_calib.gyroscope_noise_density == seq.imu_calib.gyroscope_noise_density
    assert got.cam.rate_hz == pytest.approx(seq.cam.rate_hz)  # Kalibr has none: from the stamps


# ---------------------------------------------------------------------------------------------
# bad recordings: one clear sentence each

def test_no_imu_topic(sim, tmp_path):
    root, seq = sim
    rec = write_recording(seq, tmp_path / "noimu.bag", fmt="ros1", imu_topic=None)
    with pytest.raises(VioError, match=r"no IMU topic \(sensor_msgs/msg/Imu\)"):
        load_recording(rec, calib=root)


def test_two_image_topics_need_image_topic(sim, tmp_path):
    root, seq = sim
    rec = write_recording(seq, tmp_path / "two", fmt="ros2",
                          image_topic=["/left/image_raw", "/right/image_raw"])
    with pytest.raises(VioError, match=r"2 image topics \(/left/image_raw, /right/image_raw\); "
                                       r"choose one with --image-topic"):
        load_recording(rec, calib=root)
    got = load_recording(rec, calib=root, image_topic="/right/image_raw")
    assert np.array_equal(got.frames.t_ns, seq.frames.t_ns)
    with pytest.raises(VioError, match="has no topic '/nope'"):
        load_recording(rec, calib=root, image_topic="/nope")
    with pytest.raises(VioError, match="--image-topic /imu0: it carries sensor_msgs/msg/Imu"):
        load_recording(rec, calib=root, image_topic="/imu0")


def test_image_transport_compressed_twin_is_one_camera(sim, tmp_path):
    root, seq = sim
    rec = write_recording(seq, tmp_path / "tw.mcap", fmt="mcap",
                          image_topic=["/cam0/image_raw", "/cam0/image_raw/compressed"],
                          camera_info=False)
    assert load_recording(rec, calib=root).topics["image"] == "/cam0/image_raw"


def test_zero_stamps(sim, tmp_path):
    root, seq = sim
    s = copy.deepcopy(seq)
    s.imu.t_ns = np.zeros_like(s.imu.t_ns)
    rec = write_recording(s, tmp_path / "zero.bag", fmt="ros1")
    with pytest.raises(VioError, match=r"all \d+ IMU messages on /imu0 have header.stamp = 0"):
        load_recording(rec, calib=root)
    # one zero-stamped frame among many is dropped and counted
    s = copy.deepcopy(seq)
    s.frames.t_ns = s.frames.t_ns.copy()
    s.frames.t_ns[5] = 0
    rec = write_recording(s, tmp_path / "zero1.mcap", fmt="mcap")
    got = load_recording(rec, calib=root)
    assert got.counters == {"/cam0/image_raw:zero_stamp_dropped": 1,
                            "/cam0/image_raw:gaps": 1}       # the dropped frame leaves a gap
    assert np.array_equal(got.frames.t_ns, np.delete(seq.frames.t_ns, 5))
    # many zero-stamped frames are refused
    s.frames.t_ns[:20] = 0
    rec = write_recording(s, tmp_path / "zero20.mcap", fmt="mcap")
    with pytest.raises(VioError, match=r"20 of \d+ image messages on /cam0/image_raw have "
                                       r"header.stamp = 0"):
        load_recording(rec, calib=root)


def test_non_monotonic_and_repeated_stamps_are_counted_and_sorted(sim, tmp_path):
    root, seq = sim
    s = copy.deepcopy(seq)
    order = np.arange(len(s.imu))
    order[[100, 101]] = [101, 100]                 # two samples recorded out of order
    order = np.insert(order, 200, 200)             # one sample delivered twice
    s.imu.t_ns, s.imu.gyro, s.imu.accel = s.imu.t_ns[order], s.imu.gyro[order], s.imu.accel[order]
    # they arrive (bag log time) in list order, 1 ms after the sample period
    arrival = seq.imu.t_ns[0] + 5_000_000 * np.arange(len(order)) + 1_000_000
    rec = write_recording(s, tmp_path / "nm.bag", fmt="ros1", imu_log_ns=arrival)
    got = load_recording(rec, calib=root)
    assert got.counters == {"/imu0:non_monotonic_stamps_sorted": 1,
                            "/imu0:duplicate_stamps_dropped": 1}
    assert np.array_equal(got.imu.t_ns, seq.imu.t_ns)
    assert np.array_equal(got.imu.gyro, seq.imu.gyro)


def test_calibration_required_and_checked(sim, recordings, tmp_path):
    rec = recordings[1]["ros2"]
    with pytest.raises(VioError, match="carries no camera-IMU calibration; pass --calib"):
        load_recording(rec)
    cal = load_calibration(FIXTURES / "camchain-imucam.yaml")
    cal.cam.resolution = (640, 480)
    with pytest.raises(VioError, match="images are 752x480 but the calibration"):
        load_recording(rec, calib=cal)
    with pytest.raises(VioError, match="is not a ROS1 .bag, ROS2 bag folder or .mcap file"):
        load_recording(tmp_path)


# ---------------------------------------------------------------------------------------------
# image encodings (cv_bridge's, by hand)

class _Img:
    def __init__(self, arr, encoding, step=None, big=0):
        self.height, self.width = arr.shape[:2]
        self.encoding, self.is_bigendian = encoding, big
        b = arr.tobytes()
        row = len(b) // self.height
        self.step = step or row
        pad = self.step - row
        self.data = b"".join(b[i * row:(i + 1) * row] + b"\0" * pad for i in range(self.height))


def test_decode_image_encodings():
    rng = np.random.default_rng(0)
    g = rng.integers(0, 256, (6, 5), dtype=np.uint8)
    assert np.array_equal(decode_image(_Img(g, "mono8")), g)
    assert np.array_equal(decode_image(_Img(g, "mono8", step=8)), g)          # padded rows
    g16 = rng.integers(0, 65536, (6, 5)).astype(np.uint16)
    assert np.array_equal(decode_image(_Img(g16.astype("<u2"), "mono16")), (g16 >> 8).astype(np.uint8))
    assert np.array_equal(decode_image(_Img(g16.astype(">u2"), "16UC1", big=1)), (g16 >> 8).astype(np.uint8))
    bgr = rng.integers(0, 256, (6, 5, 3), dtype=np.uint8)
    assert np.array_equal(decode_image(_Img(bgr, "bgr8")), cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    assert np.array_equal(decode_image(_Img(bgr[..., ::-1].copy(), "rgb8")),
                          cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    with pytest.raises(VioError, match="encoding '32FC1' is not supported"):
        decode_image(_Img(g, "32FC1"))


# ---------------------------------------------------------------------------------------------
# Kalibr and its EuRoC twin

def test_kalibr_camchain_equals_euroc_twin():
    k = load_calibration(FIXTURES / "camchain-imucam.yaml", FIXTURES / "imu.yaml")
    e = load_calibration(FIXTURES / "euroc")          # mav0/cam0 + imu0 sensor.yaml
    np.testing.assert_allclose(k.cam.T_BS, e.cam.T_BS, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(k.cam.intrinsics, e.cam.intrinsics)
    np.testing.assert_array_equal(k.cam.distortion, e.cam.distortion)
    assert k.cam.distortion_model == e.cam.distortion_model == "radial-tangential"
    assert k.cam.resolution == e.cam.resolution == (752, 480)
    for f in ("gyroscope_noise_density", "gyroscope_random_walk", "accelerometer_noise_density",
              "accelerometer_random_walk", "rate_hz"):
        assert getattr(k.imu, f) == getattr(e.imu, f), f
    np.testing.assert_array_equal(k.imu.T_BS, e.imu.T_BS)
    assert (k.image_topic, k.imu_topic) == ("/cam0/image_raw", "/imu0")
    # timeshift_cam_imu: Kalibr's t_imu = t_cam + shift is our td, unchanged in sign
    assert k.td_prior_s == -0.0123 and e.td_prior_s is None
    assert "camera stamps are 12.30 ms late" in td_words(k.td_prior_s)


def test_kalibr_timeshift_sign_on_data():
    """Kalibr's timeshift_cam_imu (-0.0123 s in the fixture: "t_imu = t_cam + shift") read as
    our td must undo what the simulator does to a camera whose stamps are 12.3 ms late
    (its own stamping model, independent of the Kalibr reader): every written camera stamp
    plus td lands on the simulator's true capture instant in the IMU clock, i.e. on the
    stamps the same simulation writes with no offset injected."""
    from vio.datasets.sim.core import simulate
    r = simulate(route="slalom", duration=2.0, seed=5, effects=["time_offset:td_ms=-12.3"])
    base = simulate(route="slalom", duration=2.0, seed=5)               # true instants
    td = load_calibration(FIXTURES / "camchain-imucam.yaml").td_prior_s
    assert td == -0.0123                                                 # the injected value
    assert np.all(r.seq.frames.t_ns - base.seq.frames.t_ns == 12_300_000)   # 12.3 ms late
    assert np.array_equal(r.seq.frames.t_ns + round(td * 1e9), base.seq.frames.t_ns)


def test_kalibr_write_read_roundtrip_equidistant(tmp_path):
    e = load_calibration(FIXTURES / "euroc")
    cam = copy.deepcopy(e.cam)
    cam.distortion_model, cam.distortion = "equidistant", np.array([0.01, -0.002, 0.0003, 1e-5])
    imu = copy.deepcopy(e.imu)
    write_kalibr_camchain(tmp_path / "camchain-imucam.yaml", cam, td_s=0.004)
    write_kalibr_imu(tmp_path / "imu.yaml", imu)
    k = load_calibration(tmp_path / "camchain-imucam.yaml", tmp_path / "imu.yaml")
    assert k.cam.distortion_model == "equidistant"
    np.testing.assert_array_equal(k.cam.distortion, cam.distortion)
    np.testing.assert_allclose(k.cam.T_BS, cam.T_BS, atol=1e-12)
    assert k.td_prior_s == 0.004 and k.imu.accelerometer_random_walk == imu.accelerometer_random_walk


def test_kalibr_errors(tmp_path):
    p = tmp_path / "camchain.yaml"
    p.write_text("cam0:\n  camera_model: pinhole\n  intrinsics: [1, 1, 0, 0]\n"
                 "  distortion_model: radtan\n  distortion_coeffs: [0, 0, 0, 0]\n"
                 "  resolution: [10, 10]\n")
    with pytest.raises(VioError, match="no T_cam_imu: this is a camera-only camchain"):
        load_calibration(p)
    p.write_text(p.read_text().replace("pinhole", "omni"))
    with pytest.raises(VioError, match="camera_model 'omni' is not supported"):
        load_calibration(p)


# ---------------------------------------------------------------------------------------------
# TUM-VI folders (dso/ + mav0/, 16-bit images, exposure in dso/cam0/times.txt)

def _make_tumvi(seq, images_paths, root: Path) -> None:
    mav0, dso = root / "mav0", root / "dso"
    (mav0 / "imu0").mkdir(parents=True)
    (mav0 / "cam0" / "data").mkdir(parents=True)
    (dso / "cam0").mkdir(parents=True)
    with open(mav0 / "imu0" / "data.csv", "w") as f:
        f.write("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
                "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n")
        for t, g, a in zip(seq.imu.t_ns, seq.imu.gyro, seq.imu.accel):
            f.write(f"{t},{','.join(repr(float(x)) for x in (*g, *a))}\n")
    with open(mav0 / "cam0" / "data.csv", "w") as f, open(dso / "cam0" / "times.txt", "w") as g:
        f.write("#timestamp [ns],filename\n")
        g.write("# timestamp [ns] timestamp [s] exposure [ms]\n")
        for t, p, e in zip(seq.frames.t_ns, images_paths, seq.frames.exposure_ns):
            img8 = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            cv2.imwrite(str(mav0 / "cam0" / "data" / f"{t}.png"), img8.astype(np.uint16) * 257)
            f.write(f"{t},{t}.png\n")
            g.write(f"{t} {t * 1e-9:.9f} {e * 1e-6:.6f}\n")
    write_kalibr_camchain(dso / "camchain.yaml", seq.cam, td_s=0.0)
    write_kalibr_imu(dso / "imu_config.yaml", seq.imu_calib)


def test_tumvi_folder_with_exposure(sim, tmp_path):
    from vio.cli import main
    root, seq = sim
    assert seq.frames.exposure_ns is not None
    tv = tmp_path / "dataset-room1_512_16"
    _make_tumvi(seq, seq.frames.paths, tv)
    assert is_tumvi(tv) and not is_tumvi(root)
    t, e = read_tumvi_times(tv / "dso" / "cam0" / "times.txt")
    assert np.array_equal(t, seq.frames.t_ns) and np.array_equal(e, seq.frames.exposure_ns)
    got = load_tumvi(tv)
    assert np.array_equal(got.frames.exposure_ns, seq.frames.exposure_ns)
    assert np.array_equal(got.imu.t_ns, seq.imu.t_ns) and np.array_equal(got.imu.accel, seq.imu.accel)
    np.testing.assert_allclose(got.cam.T_BS, seq.cam.T_BS, atol=1e-12)
    assert got.td_prior_s == 0.0
    # vio convert: 16-bit -> 8-bit grey PNGs, exposure.csv
    out = tmp_path / "conv"
    assert main(["convert", str(tv), "--out", str(out)]) == 0
    back = load_sequence(out)
    assert np.array_equal(back.frames.exposure_ns, seq.frames.exposure_ns)
    _images_equal(back.frames.paths, seq.frames.paths)        # (v * 257) >> 8 == v


# ---------------------------------------------------------------------------------------------
# RUN/vio.mcap

def _synthetic_run(run: Path, n: int = 40):
    from scipy.spatial.transform import Rotation
    run.mkdir(parents=True)
    t_ns = 1_700_000_000_000_000_000 + 50_000_000 * np.arange(n) + 123      # odd ns on purpose
    s = (t_ns - t_ns[0]) * 1e-9
    p = np.c_[2 * np.cos(s), 2 * np.sin(s), 0.1 * s]
    R = Rotation.from_euler("z", s[:, None] + np.pi / 2)
    q = R.as_quat()
    with open(run / "trajectory.tum", "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for i in range(n):
            f.write(f"{t_ns[i] // 10**9}.{t_ns[i] % 10**9:09d} "
                    + " ".join(f"{x:.9f}" for x in (*p[i], *q[i])) + "\n")
    status = ["held"] * 5 + ["estimating"] * (n - 5)
    td = -0.012 + 1e-4 * np.arange(n)
    with open(run / "td.csv", "w") as f:
        f.write("#t [s],td [s],sigma [s],excitation,status\n")
        for i in range(n):
            f.write(f"{t_ns[i] // 10**9}.{t_ns[i] % 10**9:09d},{td[i]:.9e},{1e-3 / (i + 1):.9e},"
                    f"{0.1 * i:.5g},{status[i]}\n")
    C = np.zeros((n, 6, 6))
    C[:, 0, 0], C[:, 3, 3], C[:, 4, 4] = 1e-4, 1e-2, 4e-2       # rot x; trans x, y (body)
    np.savez(run / "cov.npz", t_s=t_ns * 1e-9, pose_cov=C)
    (run / "summary.json").write_text(json.dumps({"sequence": "synthetic", "td_final_s": td[-1]}))
    return t_ns, p, q, td, status, R


def test_run_mcap_topics_counts_and_td(tmp_path):
    from vio.mcap_out import append_diagnostics, read_run_mcap, write_run_mcap
    run = tmp_path / "run"
    t_ns, p, q, td, status, R = _synthetic_run(run)
    out = write_run_mcap(run)
    assert out == run / "vio.mcap"
    m = read_run_mcap(out)
    assert {k: len(v) for k, v in m.items()} == {"/vio/odometry": 40, "/vio/td": 40, "/vio/path": 1}
    for i, (log, msg) in enumerate(m["/vio/td"]):
        assert log == t_ns[i]                                  # IMU-clock ns, exact
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == t_ns[i]
        assert msg.td_s == pytest.approx(td[i], abs=1e-12)
        assert msg.td_ms == pytest.approx(td[i] * 1e3, abs=1e-9)
        assert msg.sigma_s == pytest.approx(1e-3 / (i + 1), rel=1e-8)
        assert msg.status == status[i]
    for i, (log, o) in enumerate(m["/vio/odometry"]):
        assert log == t_ns[i] and o.header.frame_id == "world" and o.child_frame_id == "body"
        pp = o.pose.pose.position
        np.testing.assert_allclose([pp.x, pp.y, pp.z], p[i], atol=1e-9)
        # body-frame GTSAM (rot, trans) covariance -> ROS (trans, rot) in world axes
        Cw = np.asarray(o.pose.covariance).reshape(6, 6)
        Rm = R[i].as_matrix()
        np.testing.assert_allclose(Cw[:3, :3], Rm @ np.diag([1e-2, 4e-2, 0]) @ Rm.T, atol=1e-12)
        np.testing.assert_allclose(Cw[3:, 3:], Rm @ np.diag([1e-4, 0, 0]) @ Rm.T, atol=1e-12)
    # the finite-difference twist: the body moves forward (its x axis points along the circle)
    mid = m["/vio/odometry"][20][1].twist.twist
    assert mid.linear.x == pytest.approx(2.0, rel=1e-3) and abs(mid.linear.y) < 1e-2
    assert mid.angular.z == pytest.approx(1.0, rel=1e-3)
    path = m["/vio/path"][0][1]
    assert len(path.poses) == 40 and m["/vio/path"][0][0] == t_ns[-1]

    # diagnostics: appended once, replaced (not duplicated) by a second call
    diag = {"findings": [{"effect": "exposure", "confidence": 0.91,
                          "evidence": {"td_vs_exposure_slope": 0.48},
                          "fix": "vio run SEQ --model exposure"},
                         {"effect": "clock_drift", "confidence": 0.1, "evidence": "flat",
                          "fix": "vio run SEQ --model clock_drift"}]}
    append_diagnostics(run, diag)
    append_diagnostics(run, diag)
    m2 = read_run_mcap(out)
    assert {k: len(v) for k, v in m2.items()} == {"/vio/odometry": 40, "/vio/td": 40,
                                                  "/vio/path": 1, "/vio/diagnostics": 1}
    st = m2["/vio/diagnostics"][0][1].status
    assert [s.name for s in st] == ["vio/diagnose", "vio/diagnose/exposure", "vio/diagnose/clock_drift"]
    assert st[1].level == 1 and st[2].level == 0 and "exposure" in st[0].message
    assert {kv.key: kv.value for kv in st[1].values}["fix"] == "vio run SEQ --model exposure"
    assert [x[1].td_s for x in m2["/vio/td"]] == [x[1].td_s for x in m["/vio/td"]]
    from mcap.reader import make_reader
    with open(out, "rb") as f:
        meta = {x.name: x.metadata for x in make_reader(f).iter_metadata()}
    assert meta["vio"]["td_convention"] == "t_imu = t_cam + td"
    assert meta["vio"]["summary.sequence"] == "synthetic"


def test_run_mcap_needs_a_trajectory(tmp_path):
    from vio.mcap_out import write_run_mcap
    with pytest.raises(VioError, match="trajectory.tum does not exist"):
        write_run_mcap(tmp_path)


# ---------------------------------------------------------------------------------------------
# end to end: the folder and its four recordings give the same run (needs the estimator)

def _read_rows(path: Path) -> np.ndarray:
    rows = [ln.replace(",", " ").split() for ln in path.read_text().splitlines()
            if ln.strip() and not ln.startswith("#")]
    return np.array([[float(x) for x in r if x not in ("estimating", "held", "fixed")] for r in rows])


@pytest.mark.slow
def test_folder_and_recordings_run_identically(tmp_path):
    from vio import pipeline
    from vio.datasets.sim.core import simulate
    r = simulate(route="slalom", duration=2.5, seed=11, images=True)
    seq = r.seq
    # what a recording carries: IMU, images, calibration (no tracks/exposure/counter files)
    seq.tracks = None
    seq.frames.exposure_ns = None
    seq.frames.counter = None
    folder = tmp_path / "seq"
    write_sequence(seq, folder, images=r.images)
    recs = tmp_path / "recs"
    first = load_sequence(folder)
    paths = [folder]
    for i, fmt in enumerate(FORMATS):
        paths.append(write_recording(first, recs / NAMES[fmt], fmt=fmt,
                                     kalibr_dir=recs if i == 0 else None))
    cfg = {"window": {"size": 6, "max_iterations": 2, "lm_lambda0": 1e-4}}
    results = []
    for k, src in enumerate(paths):
        run = tmp_path / f"run{k}"
        pipeline.run_sequence(src, run, frontend="klt", progress=False, **cfg)
        results.append((_read_rows(run / "trajectory.tum"), _read_rows(run / "td.csv")))
        assert (run / "vio.mcap").is_file()
    ref_traj, ref_td = results[0]
    assert ref_traj.shape[0] > 10
    for (traj, tdr), src in zip(results[1:], paths[1:]):
        assert traj.shape == ref_traj.shape, src
        np.testing.assert_allclose(traj, ref_traj, rtol=0, atol=1e-9, err_msg=str(src))
        np.testing.assert_allclose(tdr, ref_td, rtol=0, atol=1e-9, err_msg=str(src))


def test_imu_bursts_are_kept_like_the_folder_reader_keeps_them(sim, tmp_path):
    """imu_batch: samples delivered in bursts of 4, all stamped at the burst's arrival (the
    last sample's time). They share a stamp but not their values: not duplicates."""
    root, seq = sim
    s = copy.deepcopy(seq)
    t = s.imu.t_ns.copy()
    last = np.minimum((np.arange(t.size) // 4) * 4 + 3, t.size - 1)
    s.imu.t_ns = t[last]
    folder = write_sequence(s, tmp_path / "burst_seq", images=None)
    for p in (root / "mav0" / "cam0" / "data").iterdir():          # same images
        (folder / "mav0" / "cam0" / "data" / p.name).write_bytes(p.read_bytes())
    via_io = load_sequence(folder)
    rec = write_recording(via_io, tmp_path / "burst.db", fmt="ros2")
    got = load_recording(rec, calib=folder)
    assert np.array_equal(got.imu.t_ns, via_io.imu.t_ns)
    assert np.array_equal(got.imu.gyro, via_io.imu.gyro)
    n_equal = via_io.counters["imu0/data.csv:equal_stamp_samples"]
    assert n_equal == np.count_nonzero(np.diff(s.imu.t_ns) == 0) > 0
    assert got.counters["/imu0:equal_stamp_samples"] == n_equal
    assert "/imu0:duplicate_stamps_dropped" not in got.counters


def test_plain_mcap_with_ros1_encoded_messages(sim, tmp_path):
    """An MCAP written with the ros1 profile (e.g. by `mcap convert` of a ROS1 bag) is decoded
    with a typestore built from the file's own ros1msg schemas."""
    from mcap.writer import Writer
    from rosbags.typesys import Stores, get_typestore
    from vio.datasets.bag_write import IMAGE_MSG, IMU_MSG, _Messages, _to_rosbags
    root, seq = sim
    ts = get_typestore(Stores.ROS1_NOETIC)
    build = _Messages(seq, "imu", "cam0")
    out = tmp_path / "ros1.mcap"
    with open(out, "wb") as f:
        w = Writer(f)
        w.start(profile="ros1")
        ch = {}
        for topic, typ in (("/imu0", IMU_MSG), ("/cam0/image_raw", IMAGE_MSG)):
            name = typ.replace("/msg/", "/")
            sid = w.register_schema(name, "ros1msg", ts.generate_msgdef(typ)[0].encode())
            ch[topic] = w.register_channel(topic, "ros1", sid)
        ev = [(int(t), 0, i) for i, t in enumerate(seq.imu.t_ns)]
        ev += [(int(t), 1, i) for i, t in enumerate(seq.frames.t_ns)]
        for t, kind, i in sorted(ev):
            if kind == 0:
                d, topic, typ = build.imu(i, True), "/imu0", IMU_MSG
            else:
                img = cv2.imread(str(seq.frames.paths[i]), cv2.IMREAD_GRAYSCALE)
                d, topic, typ = build.image(i, img, False, True), "/cam0/image_raw", IMAGE_MSG
            w.add_message(ch[topic], log_time=t, data=ts.serialize_ros1(_to_rosbags(ts, typ, d), typ),
                          publish_time=t)
        w.finish()
    got = load_recording(out, calib=root)
    assert np.array_equal(got.imu.t_ns, seq.imu.t_ns) and np.array_equal(got.imu.accel, seq.imu.accel)
    _images_equal(got.frames.paths, seq.frames.paths)


def test_run_mcap_messages_are_the_bytes_mcap_ros2_encodes(tmp_path):
    """vio.mcap_out encodes the run's messages by hand (Cdr, for speed): every message type it
    writes must be byte for byte what mcap_ros2's own encoder makes of the same message
    (alignment of each field, string lengths with their NUL, fixed arrays without a length,
    NaN sigmas, odd-length strings before doubles, the path's per-pose alignment)."""
    from mcap_ros2._dynamic import serialize_dynamic
    from vio import mcap_out as mo
    rng = np.random.default_rng(5)
    defs = mo._msgdefs()
    enc = {k: serialize_dynamic(k, v)[k] for k, v in defs.items()}
    t_ns = 1_700_000_000_123_456_789
    row = np.r_[t_ns * 1e-9, rng.normal(size=7)]
    cov, vel, omg = rng.normal(size=36), rng.normal(size=3), rng.normal(size=3)
    odom = {"header": {"stamp": mo._stamp(t_ns), "frame_id": mo.WORLD_FRAME}, "child_frame_id": mo.BODY_FRAME,
            "pose": {"pose": {"position": dict(zip("xyz", row[1:4])), "orientation": dict(zip("xyzw", row[4:8]))},
                     "covariance": cov.tolist()},
            "twist": {"twist": {"linear": dict(zip("xyz", vel)), "angular": dict(zip("xyz", omg))},
                      "covariance": [0.0] * 36}}
    assert mo._odometry_cdr(t_ns, row, cov, vel, omg) == enc["nav_msgs/msg/Odometry"](odom)
    for status, sigma in (("estimating", 2e-5), ("held", float("nan")), ("fixed", 0.0)):
        r = {"t": 1.7e9 + 0.25, "td_s": -0.012, "sigma_s": sigma, "excitation": 3.5, "status": status}
        msg = {"header": {"stamp": mo._stamp(t_ns), "frame_id": ""}, "t": r["t"], "td_s": r["td_s"],
               "sigma_s": sigma, "td_ms": r["td_s"] * 1e3, "sigma_ms": sigma * 1e3,
               "excitation": r["excitation"], "status": status}
        assert mo._td_cdr(t_ns, r) == enc[mo.TD_TYPE](msg)
    for n in (0, 1, 5):
        tt = t_ns + np.arange(n, dtype=np.int64) * 50_000_000
        traj = np.c_[tt * 1e-9, rng.normal(size=(n, 7))]
        msg = {"header": {"stamp": mo._stamp(t_ns), "frame_id": mo.WORLD_FRAME},
               "poses": [{"header": {"stamp": mo._stamp(int(t)), "frame_id": mo.WORLD_FRAME},
                          "pose": {"position": dict(zip("xyz", r[1:4])), "orientation": dict(zip("xyzw", r[4:8]))}}
                         for t, r in zip(tt, traj)]}
        assert mo._path_cdr(t_ns, tt, traj) == enc["nav_msgs/msg/Path"](msg)
    diag = mo._diag_message({"findings": [{"effect": "exposure", "confidence": 0.91, "fix": "vio run SEQ --model exposure",
                                           "evidence": {"slope": 0.48, "note": "odd"}},
                                          {"effect": "clock_drift", "confidence": 0.1, "evidence": "flat"}]}, t_ns)
    assert mo._diag_cdr(diag) == enc["diagnostic_msgs/msg/DiagnosticArray"](diag)
