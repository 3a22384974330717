"""Write a Sequence as a recording, the way a ROS recorder would: a ROS1 ``.bag``, a ROS2 bag
folder (sqlite3 or mcap storage) or a plain ROS2 ``.mcap`` file, with ``rosbags`` and
``mcap_ros2`` (no ROS installation). Used by the tests and by users who want to feed a
simulated or edited sequence to their own ROS pipeline.

What is written, per the ROS conventions:

* ``sensor_msgs/Imu`` on ``imu_topic``: header.stamp = the IMU stamp, orientation unknown
  (orientation_covariance[0] = -1), angular_velocity, linear_acceleration;
* ``sensor_msgs/Image`` (mono8) or ``CompressedImage`` (png, lossless) on ``image_topic``
  (a list of topics writes the same camera to each, e.g. to test topic selection);
* ``sensor_msgs/CameraInfo`` on ``<image namespace>/camera_info`` with the intrinsics
  (plumb_bob or equidistant), when ``camera_info`` is True.

Header stamps are the Sequence's stamps, exactly. The bag's own log (receive) time is the
stamp plus a transport latency (``imu_latency_ns``, ``image_latency_ns``), as in a real
recording, so readers that wrongly use the log time are caught by the tests. Messages are
written in log-time order, streaming: one image is in memory at a time.

This module writes recordings only; reading is rosbag.py.
"""
from __future__ import annotations

import heapq
from pathlib import Path

import cv2
import numpy as np

from vio.errors import VioError
from .types import Sequence

FORMATS = ("ros1", "ros2", "ros2-mcap", "mcap")
IMU_MSG, IMAGE_MSG = "sensor_msgs/msg/Imu", "sensor_msgs/msg/Image"
COMPRESSED_MSG, INFO_MSG = "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo"


def _typestore(ros1: bool):
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def _split_ns(t: int) -> tuple[int, int]:
    return int(t) // 1_000_000_000, int(t) % 1_000_000_000


class _Messages:
    """Builds the messages as plain dicts (field name -> value), then as rosbags objects."""

    def __init__(self, seq: Sequence, frame_id_imu: str, frame_id_cam: str):
        self.seq = seq
        self.fid_imu, self.fid_cam = frame_id_imu, frame_id_cam

    @staticmethod
    def header(t_ns: int, frame_id: str, seq_no: int, ros1: bool) -> dict:
        sec, nsec = _split_ns(t_ns)
        h = {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame_id}
        if ros1:
            h["seq"] = seq_no
        return h

    def imu(self, i: int, ros1: bool) -> dict:
        s = self.seq.imu
        g, a = s.gyro[i], s.accel[i]
        no_orientation = [-1.0] + [0.0] * 8
        return {"header": self.header(int(s.t_ns[i]), self.fid_imu, i, ros1),
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                "orientation_covariance": no_orientation,
                "angular_velocity": {"x": float(g[0]), "y": float(g[1]), "z": float(g[2])},
                "angular_velocity_covariance": [0.0] * 9,
                "linear_acceleration": {"x": float(a[0]), "y": float(a[1]), "z": float(a[2])},
                "linear_acceleration_covariance": [0.0] * 9}

    def image(self, i: int, img: np.ndarray, compressed: bool, ros1: bool) -> dict:
        h = self.header(int(self.seq.frames.t_ns[i]), self.fid_cam, i, ros1)
        if compressed:
            ok, buf = cv2.imencode(".png", img)
            if not ok:
                raise VioError(f"cannot PNG-encode frame {i}")
            return {"header": h, "format": "mono8; png compressed", "data": buf.tobytes()}
        img = np.ascontiguousarray(img)
        return {"header": h, "height": int(img.shape[0]), "width": int(img.shape[1]),
                "encoding": "mono8", "is_bigendian": 0, "step": int(img.shape[1]),
                "data": img.tobytes()}

    def camera_info(self, i: int, ros1: bool) -> dict:
        c = self.seq.cam
        fu, fv, cu, cv = (float(x) for x in c.intrinsics)
        equi = str(c.distortion_model).lower() in ("equidistant", "equi", "fisheye")
        d = [float(x) for x in c.distortion]
        if not equi:
            d = (d + [0.0] * 5)[:5]          # plumb_bob: k1, k2, p1, p2, k3
        K = [fu, 0.0, cu, 0.0, fv, cv, 0.0, 0.0, 1.0]
        R = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        P = [fu, 0.0, cu, 0.0, 0.0, fv, cv, 0.0, 0.0, 0.0, 1.0, 0.0]
        names = ("D", "K", "R", "P") if ros1 else ("d", "k", "r", "p")
        msg = {"header": self.header(int(self.seq.frames.t_ns[i]), self.fid_cam, i, ros1),
               "height": int(c.resolution[1]), "width": int(c.resolution[0]),
               "distortion_model": "equidistant" if equi else "plumb_bob",
               "binning_x": 0, "binning_y": 0,
               "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}
        msg.update(dict(zip(names, (d, K, R, P))))
        return msg


def _to_rosbags(ts, typename: str, d: dict):
    """A dict tree -> a rosbags message object of `typename` (numeric arrays as numpy), using
    the typestore's field definitions: (1, (base, _)) base type, (2, name) nested message,
    (3|4, (element, n)) fixed array | sequence."""
    cls = ts.types[typename]
    kwargs = {}
    for name, (kind, spec) in ts.fielddefs[typename][1]:
        v = d[name]
        if kind == 2:
            kwargs[name] = _to_rosbags(ts, spec, v)
        elif kind in (3, 4):
            ekind, espec = spec[0]
            if ekind == 2:
                kwargs[name] = [_to_rosbags(ts, espec, x) for x in v]
            elif espec[0] in ("string", "wstring"):
                kwargs[name] = list(v)
            elif isinstance(v, (bytes, bytearray, memoryview)):
                kwargs[name] = np.frombuffer(v, np.dtype(espec[0])).copy()
            else:
                kwargs[name] = np.asarray(v, dtype=np.dtype("bool" if espec[0] == "bool" else espec[0]))
        else:
            kwargs[name] = v
    return cls(**kwargs)


def _frames(seq: Sequence, images: dict | None):
    """(index, uint8 grey image) for every frame, read lazily."""
    for i in range(len(seq.frames)):
        if images is not None and i in images:
            img = np.asarray(images[i])
            if img.ndim == 3:
                img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        else:
            p = seq.frames.paths[i] if seq.frames.paths is not None else None
            if p is None:
                raise VioError(f"frame {i} has no image (paths[{i}] is None and no images[{i}]); "
                               f"a recording needs every image")
            img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise VioError(f"cannot read image {p}")
        if img.dtype != np.uint8:
            raise VioError(f"frame {i}: images must be uint8, got {img.dtype}")
        yield i, img


def _log_times(stamps, latency_ns: int, given, what: str) -> np.ndarray:
    if given is None:
        return np.asarray(stamps, np.int64) + int(latency_ns)
    log = np.asarray(given, np.int64)
    if log.shape != np.shape(stamps):
        raise VioError(f"{what}: {log.size} log times for {np.size(stamps)} messages")
    if log.size > 1 and (np.diff(log) < 0).any():
        raise VioError(f"{what}: log (arrival) times must be non-decreasing")
    return log


def _events(seq: Sequence, images, imu_log: np.ndarray, cam_log: np.ndarray, with_imu: bool):
    """(log_ns, kind, index, image) in log-time order, merged lazily."""
    imu_ev = ((int(t), 0, i, None) for i, t in enumerate(imu_log)) if with_imu else iter(())
    cam_ev = ((int(cam_log[i]), 1, i, img) for i, img in _frames(seq, images))
    return heapq.merge(imu_ev, cam_ev, key=lambda e: (e[0], e[1], e[2]))


def _camera_info_topic(image_topic: str) -> str:
    ns = image_topic.rsplit("/", 1)[0] if "/" in image_topic.strip("/") else ""
    return f"{ns}/camera_info" if ns else "/camera_info"


def write_recording(seq: Sequence, out: str | Path, fmt: str = "ros2", images: dict | None = None,
                    imu_topic: str | None = "/imu0", image_topic: str | list = "/cam0/image_raw",
                    compressed: bool = False, camera_info: bool = True,
                    imu_latency_ns: int = 1_000_000, image_latency_ns: int = 15_000_000,
                    frame_id_imu: str = "imu", frame_id_cam: str = "cam0",
                    kalibr_dir: str | Path | None = None, imu_log_ns=None,
                    image_log_ns=None) -> Path:
    """Write ``seq`` as a recording at ``out`` and return its path.

    fmt: "ros1" (.bag file), "ros2" (bag folder, sqlite3), "ros2-mcap" (bag folder, mcap
    storage) or "mcap" (a plain ROS2 .mcap file). images: frame index -> uint8 image, else
    the images are read from seq.frames.paths. imu_topic=None writes no IMU (a bad
    recording, for tests). kalibr_dir: also write camchain-imucam.yaml and imu.yaml there
    (seq.td_prior_s, if set, as timeshift_cam_imu). imu_log_ns / image_log_ns: explicit
    arrival (log) times, non-decreasing, to record messages whose stamps arrive out of
    order; default stamp + latency."""
    if fmt not in FORMATS:
        raise VioError(f"unknown recording format {fmt!r} (choose from {', '.join(FORMATS)})")
    out = Path(out)
    if out.exists():
        raise VioError(f"{out} exists already; a recording is never overwritten")
    topics = [image_topic] if isinstance(image_topic, str) else list(image_topic)
    if not topics:
        raise VioError("at least one image topic is needed")
    img_type = COMPRESSED_MSG if compressed else IMAGE_MSG
    plan = ([(imu_topic, IMU_MSG)] if imu_topic else []) + [(t, img_type) for t in topics]
    if camera_info:
        plan += [(_camera_info_topic(t), INFO_MSG) for t in topics]
    build = _Messages(seq, frame_id_imu, frame_id_cam)
    ros1 = fmt == "ros1"
    imu_log = _log_times(seq.imu.t_ns, imu_latency_ns, imu_log_ns, "imu_log_ns")
    cam_log = _log_times(seq.frames.t_ns, image_latency_ns, image_log_ns, "image_log_ns")
    events = _events(seq, images, imu_log, cam_log, bool(imu_topic))
    out.parent.mkdir(parents=True, exist_ok=True)

    def messages():
        """(topic, typename, log_ns, dict) in log-time order."""
        for log_ns, kind, i, img in events:
            if kind == 0:
                yield imu_topic, IMU_MSG, log_ns, build.imu(i, ros1)
                continue
            msg = build.image(i, img, compressed, ros1)
            for t in topics:
                yield t, img_type, log_ns, msg
            if camera_info:
                info = build.camera_info(i, ros1)
                for t in topics:
                    yield _camera_info_topic(t), INFO_MSG, log_ns, info

    if fmt == "mcap":
        _write_mcap(out, plan, messages(), _typestore(False))
    else:
        _write_rosbags(out, fmt, plan, messages())
    if kalibr_dir is not None:
        from .kalibr import write_kalibr_camchain, write_kalibr_imu
        kd = Path(kalibr_dir)
        write_kalibr_camchain(kd / "camchain-imucam.yaml", seq.cam,
                              td_s=float(getattr(seq, "td_prior_s", None) or 0.0),
                              rostopic=topics[0], imu_T_BS=seq.imu_calib.T_BS)
        write_kalibr_imu(kd / "imu.yaml", seq.imu_calib, rostopic=imu_topic or "/imu0")
    return out


def _write_rosbags(out: Path, fmt: str, plan, messages) -> None:
    ts = _typestore(fmt == "ros1")
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer
        writer = Writer(out)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        plugin = StoragePlugin.MCAP if fmt == "ros2-mcap" else StoragePlugin.SQLITE3
        writer = Writer(out, version=9, storage_plugin=plugin)
    ser = ts.serialize_ros1 if fmt == "ros1" else ts.serialize_cdr
    with writer:
        conns = {topic: writer.add_connection(topic, typ, typestore=ts) for topic, typ in plan}
        for topic, typ, log_ns, d in messages:
            writer.write(conns[topic], log_ns, ser(_to_rosbags(ts, typ, d), typ))


def _write_mcap(out: Path, plan, messages, ts) -> None:
    from mcap_ros2.writer import Writer
    with open(out, "wb") as f:
        w = Writer(f)
        schemas = {}
        for _topic, typ in plan:
            if typ not in schemas:
                text, _ = ts.generate_msgdef(typ, ros_version=2)
                schemas[typ] = w.register_msgdef(typ, text)
        seqno: dict = {}
        for topic, typ, log_ns, d in messages:
            n = seqno.get(topic, 0)
            seqno[topic] = n + 1
            w.write_message(topic, schemas[typ], d, log_time=log_ns, publish_time=log_ns, sequence=n)
        w.finish()
