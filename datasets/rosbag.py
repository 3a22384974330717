"""Recordings as users have them: ROS1 ``.bag`` files, ROS2 bag folders (``metadata.yaml`` +
sqlite3 ``.db3`` or ``.mcap`` storage) and plain ``.mcap`` files, read without a ROS
installation (``rosbags`` for ROS1/ROS2 bags, ``mcap`` + ``mcap_ros2`` for plain MCAP).

What is taken from a recording:

* one ``sensor_msgs/Imu`` topic and one ``sensor_msgs/Image`` or ``CompressedImage`` topic,
  auto-detected or named (``imu_topic`` / ``image_topic``);
* the measurement time of every message is its ``header.stamp`` - NOT the time the recorder
  wrote it (the bag "log time"), which includes transport delays. Messages whose header stamp
  is zero are dropped and counted; stamps that go backwards are counted and the stream
  re-sorted by header stamp; exact repeats are dropped; IMU samples sharing a stamp with
  different values (a burst stamped at arrival, the imu_batch effect) are kept in arrival
  order, as vio.datasets.io keeps them (``Sequence.counters`` names each kind);
* images are decoded to 8-bit grey (mono8, mono16 >> 8, bgr8/rgb8/bgra8/rgba8, bayer, yuv422,
  and CompressedImage via cv2.imdecode).

Streaming: ``stream()`` is a generator over the two topics in recording order; nothing is held
in memory but the current message. ``load_recording()`` consumes it and keeps only the IMU
arrays in memory (56 bytes/sample); every image is written as a PNG as soon as it is decoded,
into a cache folder (default ``$VIO_CACHE_DIR`` or ``~/.cache/td-vio/recordings/<name>-<key>``;
the key hashes the recording's path, size, mtime and topics, so a rerun reuses it). The
returned Sequence's ``frames.paths`` point at those PNGs, like a sequence folder's.

This module reads recordings; it does not estimate, and it never invents a calibration: a
recording carries none, so load_recording needs ``calib`` (Kalibr camchain-imucam.yaml, EuRoC
sensor.yaml or a sequence folder) or Kalibr files next to the recording (one
``*camchain-imucam*.yaml`` and one ``imu*.yaml``, see find_sidecar_calibration).
"""
from __future__ import annotations

import copy
import hashlib
import json
import os
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from vio.errors import VioError
from .types import CameraCalib, CameraFrames, ImuCalib, ImuData, Sequence

IMU_TYPES = {"sensor_msgs/msg/Imu"}
IMAGE_TYPES = {"sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"}
CACHE_VERSION = 1
# a topic with more than this fraction of zero header stamps is refused rather than repaired
MAX_ZERO_STAMP_FRACTION = 0.05

STAMP_HELP = ("The measurement time of a message is its header.stamp (not the bag's receive "
              "time); messages with a zero stamp are dropped, backward stamps re-sorted, exact "
              "repeats dropped, each counted (summary.json counters)")


def add_recording_arguments(p) -> None:
    """The options of a command that reads recordings (vio run, vio convert): --calib,
    --imu-calib, --imu-topic, --image-topic. Their values go to load_recording(calib=...,
    imu_calib=..., imu_topic=..., image_topic=...)."""
    import textwrap
    g = p.add_argument_group("recordings (ROS1 .bag, ROS2 bag folder, .mcap)",
                             textwrap.fill(STAMP_HELP + ".", 76))
    g.add_argument("--calib", metavar="YAML",
                   help="Kalibr camchain-imucam.yaml (its timeshift_cam_imu is the td prior; "
                        "Kalibr's sign is ours: t_imu = t_cam + td), a EuRoC cam0/sensor.yaml "
                        "or a sequence folder. Default: one *camchain-imucam*.yaml next to the "
                        "recording")
    g.add_argument("--imu-calib", metavar="YAML",
                   help="Kalibr imu.yaml (noise densities, update_rate) or EuRoC imu0/sensor.yaml")
    g.add_argument("--imu-topic", metavar="T",
                   help="sensor_msgs/Imu topic (default: the only one in the recording)")
    g.add_argument("--image-topic", metavar="T",
                   help="sensor_msgs/Image or CompressedImage topic (default: the only one; "
                        "an image_transport <topic>/compressed twin is the same camera)")


# ---------------------------------------------------------------------------------------------
# what is in a recording

@dataclass
class Topic:
    name: str
    msgtype: str          # ROS2-style, e.g. "sensor_msgs/msg/Imu" (rosbags normalises ROS1 too)
    count: int


@dataclass
class ImuSample:
    t_ns: int             # header.stamp
    log_ns: int           # when the recorder wrote it
    gyro: tuple           # rad/s
    accel: tuple          # m/s^2


@dataclass
class FrameMsg:
    t_ns: int             # header.stamp
    log_ns: int
    msg: object           # the decoded Image / CompressedImage
    compressed: bool

    def grey(self) -> np.ndarray:
        """The image as 8-bit grey (H, W) uint8."""
        return decode_compressed(self.msg) if self.compressed else decode_image(self.msg)


def _kind(path: Path) -> str | None:
    """'rosbags' (ROS1 bag, ROS2 folder or lone .db3), 'mcap' (plain MCAP file) or None."""
    if path.is_dir():
        return "rosbags" if (path / "metadata.yaml").is_file() else None
    if path.suffix == ".bag" and path.is_file():
        return "rosbags"
    if path.suffix in (".mcap", ".db3") and path.is_file():
        if (path.parent / "metadata.yaml").is_file():   # a storage file inside a ROS2 bag
            return "rosbags"
        return "mcap" if path.suffix == ".mcap" else "rosbags"
    return None


def _bag_path(path: Path) -> Path:
    """A storage file inside a ROS2 bag folder is read through its folder (metadata.yaml)."""
    if path.is_file() and path.suffix in (".mcap", ".db3") and (path.parent / "metadata.yaml").is_file():
        return path.parent
    return path


def is_recording(path: str | Path) -> bool:
    """True for a ROS1 .bag, a ROS2 bag folder (has metadata.yaml) or a .mcap/.db3 file; False
    for a sequence folder (has mav0/) and anything else."""
    p = Path(path)
    if p.is_dir() and (p / "mav0").is_dir():
        return False
    return _kind(p) is not None


# ---------------------------------------------------------------------------------------------
# backends: both yield (topic, log_ns, decoded message) in recording (log time) order

class _RosbagsSource:
    def __init__(self, path: Path):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
        self.path = path
        store = Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE
        try:
            self.reader = AnyReader([path], default_typestore=get_typestore(store))
            self.reader.open()
        except Exception as exc:   # rosbags raises several types; all mean "cannot read"
            raise VioError(f"cannot read {path} as a ROS bag: {exc}") from None

    def topics(self) -> list[Topic]:
        out = []
        for name, info in self.reader.topics.items():
            out.append(Topic(name, info.msgtype or "?", int(info.msgcount)))
        return out

    def messages(self, names: list[str]) -> Iterator[tuple[str, int, object]]:
        conns = [c for c in self.reader.connections if c.topic in names]
        for conn, log_ns, raw in self.reader.messages(connections=conns):
            try:
                msg = self.reader.deserialize(raw, conn.msgtype)
            except Exception as exc:
                raise VioError(f"{self.path}: cannot decode a {conn.msgtype} message on "
                               f"{conn.topic}: {exc}") from None
            yield conn.topic, int(log_ns), msg

    def close(self) -> None:
        self.reader.close()


class _McapSource:
    """A plain MCAP file. ROS2 (cdr + ros2msg schema) messages are decoded by mcap_ros2;
    ROS1-encoded channels (``ros1`` + ``ros1msg``) by a rosbags typestore built from the
    file's own schema text."""

    def __init__(self, path: Path):
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory
        self.path = path
        self.file = open(path, "rb")
        try:
            self.reader = make_reader(self.file, decoder_factories=[DecoderFactory()])
            self.summary = self.reader.get_summary()
        except Exception as exc:
            self.file.close()
            raise VioError(f"cannot read {path} as MCAP: {exc}") from None
        self._ros1 = {}
        if self.summary is None:     # unfinished file: one scan for channels and counts
            self._channels, self._schemas, self._counts = {}, {}, {}
            for schema, channel, _ in self.reader.iter_messages(log_time_order=False):
                self._channels[channel.id] = channel
                if schema is not None:
                    self._schemas[schema.id] = schema
                self._counts[channel.id] = self._counts.get(channel.id, 0) + 1
            self.file.seek(0)
            self.reader = make_reader(self.file, decoder_factories=[DecoderFactory()])
        else:
            self._channels, self._schemas = self.summary.channels, self.summary.schemas
            st = self.summary.statistics
            self._counts = dict(st.channel_message_counts) if st else {}

    @staticmethod
    def _msgtype(name: str) -> str:
        # schema names are "sensor_msgs/msg/Imu" (ROS2) or "sensor_msgs/Imu" (ROS1)
        parts = name.split("/")
        return f"{parts[0]}/msg/{parts[-1]}" if len(parts) == 2 else name

    def topics(self) -> list[Topic]:
        by_topic: dict[str, Topic] = {}
        for cid, ch in self._channels.items():
            schema = self._schemas.get(ch.schema_id)
            mt = self._msgtype(schema.name) if schema else "?"
            t = by_topic.setdefault(ch.topic, Topic(ch.topic, mt, 0))
            t.count += int(self._counts.get(cid, 0))
        return list(by_topic.values())

    def _decode_ros1(self, schema, data: bytes):
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
        ts = self._ros1.get(schema.id)
        if ts is None:
            ts = get_typestore(Stores.EMPTY)
            ts.register(get_types_from_msg(schema.data.decode(), self._msgtype(schema.name)))
            self._ros1[schema.id] = ts
        return ts.deserialize_ros1(data, self._msgtype(schema.name))

    def messages(self, names: list[str]) -> Iterator[tuple[str, int, object]]:
        from mcap_ros2.decoder import DecoderFactory
        factory = DecoderFactory()
        decoders = {}
        for schema, channel, message in self.reader.iter_messages(topics=names, log_time_order=True):
            try:
                if channel.message_encoding == "ros1":
                    msg = self._decode_ros1(schema, message.data)
                else:
                    dec = decoders.get(channel.id)
                    if dec is None:
                        dec = factory.decoder_for(channel.message_encoding, schema)
                        if dec is None:
                            raise VioError(f"{self.path}: topic {channel.topic} is encoded as "
                                           f"{channel.message_encoding!r}; only ROS2 (cdr) and "
                                           f"ROS1 messages are supported")
                        decoders[channel.id] = dec
                    msg = dec(message.data)
            except VioError:
                raise
            except Exception as exc:
                raise VioError(f"{self.path}: cannot decode a message on {channel.topic}: {exc}") from None
            yield channel.topic, int(message.log_time), msg

    def close(self) -> None:
        self.file.close()


def _open(path: str | Path):
    p = Path(path)
    if not p.exists():
        raise VioError(f"{p} does not exist")
    kind = _kind(p)
    if kind is None:
        raise VioError(f"{p} is not a recording: expected a ROS1 .bag, a ROS2 bag folder "
                       f"(with metadata.yaml) or an .mcap file")
    return _McapSource(p) if kind == "mcap" else _RosbagsSource(_bag_path(p))


def list_topics(path: str | Path) -> list[Topic]:
    src = _open(path)
    try:
        return src.topics()
    finally:
        src.close()


def select_topics(topics: list[Topic], imu_topic: str | None = None,
                  image_topic: str | None = None, where: str = "recording",
                  hints: tuple = (None, None)) -> tuple[Topic, Topic]:
    """Choose the IMU and the image topic. Named topics must exist with the right type; else
    exactly one candidate must exist. ``hints`` are topics a calibration file names (Kalibr
    rostopic), used only to break a tie. An image topic with an image_transport
    ``<topic>/compressed`` twin counts as one camera (the raw one is taken)."""
    by_name = {t.name: t for t in topics}
    listing = ", ".join(f"{t.name} [{t.msgtype}]" for t in sorted(topics, key=lambda t: t.name)) or "none"

    def pick(kind: str, types: set, given: str | None, hint: str | None, flag: str) -> Topic:
        if given is not None:
            t = by_name.get(given)
            if t is None:
                raise VioError(f"{where} has no topic {given!r} (topics: {listing})")
            if t.msgtype not in types:
                raise VioError(f"{flag} {given}: it carries {t.msgtype}, not "
                               f"{' or '.join(sorted(types))}")
            return t
        cands = [t for t in topics if t.msgtype in types and t.count > 0]
        if len(cands) > 1 and hint in {t.name for t in cands}:
            return by_name[hint]
        if kind == "image" and len(cands) == 2:
            a, b = sorted(cands, key=lambda t: len(t.name))
            if b.name == a.name + "/compressed":
                return a
        if not cands:
            raise VioError(f"{where} has no {kind} topic ({' or '.join(sorted(types))}) with "
                           f"messages; topics: {listing}")
        if len(cands) > 1:
            names = ", ".join(t.name for t in cands)
            raise VioError(f"{where} has {len(cands)} {kind} topics ({names}); choose one "
                           f"with {flag}")
        return cands[0]

    return (pick("IMU", IMU_TYPES, imu_topic, hints[0], "--imu-topic"),
            pick("image", IMAGE_TYPES, image_topic, hints[1], "--image-topic"))


def _stamp_ns(msg) -> int:
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


class Recording:
    """An open recording with its two chosen topics; iterating yields ImuSample and FrameMsg
    objects in recording order, one message at a time (an image is decoded only when
    FrameMsg.grey() is called). Use as a context manager."""

    def __init__(self, path: str | Path, imu_topic: str | None = None,
                 image_topic: str | None = None, hints: tuple = (None, None)):
        self.path = Path(path)
        self._src = _open(self.path)
        try:
            self.topics = self._src.topics()
            self.imu, self.image = select_topics(self.topics, imu_topic, image_topic,
                                                 where=str(self.path), hints=hints)
        except BaseException:
            self._src.close()
            raise
        self.compressed = self.image.msgtype.endswith("CompressedImage")

    def __iter__(self) -> Iterator[ImuSample | FrameMsg]:
        imu_name = self.imu.name
        for topic, log_ns, msg in self._src.messages([imu_name, self.image.name]):
            if topic == imu_name:
                w, a = msg.angular_velocity, msg.linear_acceleration
                yield ImuSample(_stamp_ns(msg), log_ns, (float(w.x), float(w.y), float(w.z)),
                                (float(a.x), float(a.y), float(a.z)))
            else:
                yield FrameMsg(_stamp_ns(msg), log_ns, msg, self.compressed)

    def close(self) -> None:
        self._src.close()

    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def stream(path: str | Path, imu_topic: str | None = None, image_topic: str | None = None,
           ) -> Iterator[ImuSample | FrameMsg]:
    """Generator over the IMU and image messages of a recording, in recording order."""
    with Recording(path, imu_topic, image_topic) as rec:
        yield from rec


# ---------------------------------------------------------------------------------------------
# image decoding (cv_bridge's encodings, by hand because cv_bridge needs ROS)

_BAYER = {"bayer_rggb8": cv2.COLOR_BayerBG2GRAY, "bayer_bggr8": cv2.COLOR_BayerRG2GRAY,
          "bayer_gbrg8": cv2.COLOR_BayerGR2GRAY, "bayer_grbg8": cv2.COLOR_BayerGB2GRAY}
_COLOUR = {"bgr8": (3, cv2.COLOR_BGR2GRAY), "rgb8": (3, cv2.COLOR_RGB2GRAY),
           "bgra8": (4, cv2.COLOR_BGRA2GRAY), "rgba8": (4, cv2.COLOR_RGBA2GRAY),
           "8uc3": (3, cv2.COLOR_BGR2GRAY), "8uc4": (4, cv2.COLOR_BGRA2GRAY)}


def decode_image(msg) -> np.ndarray:
    """sensor_msgs/Image -> (H, W) uint8. 16-bit images keep their high byte (v >> 8), as
    OpenCV does when it reads a 16-bit PNG as 8-bit grey."""
    enc = str(msg.encoding).lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    buf = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    if h <= 0 or w <= 0 or buf.size < h * step:
        raise VioError(f"image message of {buf.size} bytes cannot hold {w}x{h} (step {step})")
    rows = buf[: h * step].reshape(h, step)
    if enc in ("mono8", "8uc1"):
        return np.ascontiguousarray(rows[:, :w])
    if enc in ("mono16", "16uc1"):
        dt = np.dtype(">u2" if int(msg.is_bigendian) else "<u2")
        img = rows[:, : 2 * w].copy().view(dt).reshape(h, w)
        return (img >> 8).astype(np.uint8)
    if enc in _COLOUR:
        ch, code = _COLOUR[enc]
        return cv2.cvtColor(np.ascontiguousarray(rows[:, : ch * w]).reshape(h, w, ch), code)
    if enc in _BAYER:
        return cv2.cvtColor(np.ascontiguousarray(rows[:, :w]), _BAYER[enc])
    if enc in ("yuv422", "uyvy"):
        return cv2.cvtColor(np.ascontiguousarray(rows[:, : 2 * w]).reshape(h, w, 2), cv2.COLOR_YUV2GRAY_UYVY)
    if enc in ("yuv422_yuy2", "yuyv"):
        return cv2.cvtColor(np.ascontiguousarray(rows[:, : 2 * w]).reshape(h, w, 2), cv2.COLOR_YUV2GRAY_YUY2)
    raise VioError(f"image encoding {msg.encoding!r} is not supported (supported: mono8, mono16, "
                   f"bgr8, rgb8, bgra8, rgba8, bayer_*8, yuv422; or CompressedImage)")


def decode_compressed(msg) -> np.ndarray | None:
    """sensor_msgs/CompressedImage (jpeg/png) -> (H, W) uint8, or None if undecodable."""
    buf = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    if buf.size == 0:
        return None
    return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)


# ---------------------------------------------------------------------------------------------
# recording -> Sequence

def _recording_key(path: Path, imu_topic: str | None, image_topic: str | None,
                   hints: tuple = (None, None)) -> str:
    p = path.resolve()
    files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
    h = hashlib.sha1(f"v{CACHE_VERSION}|{p}|{imu_topic}|{image_topic}|{hints}".encode())
    for f in files:
        st = f.stat()
        h.update(f"|{f.name}|{st.st_size}|{st.st_mtime_ns}".encode())
    return h.hexdigest()[:12]


def default_cache_dir(path: str | Path, imu_topic=None, image_topic=None,
                      hints: tuple = (None, None)) -> Path:
    base = os.environ.get("VIO_CACHE_DIR") or (Path.home() / ".cache" / "td-vio" / "recordings")
    p = Path(path)
    return Path(base) / f"{p.stem or p.name}-{_recording_key(p, imu_topic, image_topic, hints)}"


def _read_cache(cache: Path, key: str) -> _Ingested | None:
    done = cache / "recording.npz"
    if not done.is_file():
        return None
    try:
        with np.load(done, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if meta.get("version") != CACHE_VERSION or meta.get("key") != key:
                return None
            ing = _Ingested(imu_t=z["imu_t"], gyro=z["gyro"], accel=z["accel"],
                            frame_t=z["frame_t"], frame_files=list(meta["files"]),
                            counters=meta["counters"], imu_topic=meta["imu_topic"],
                            image_topic=meta["image_topic"],
                            shape=tuple(meta["shape"]) if meta.get("shape") else None)
    except (OSError, ValueError, KeyError):
        return None
    data_dir = cache / "mav0" / "cam0" / "data"
    return ing if all((data_dir / f).is_file() for f in ing.frame_files) else None


@dataclass
class _Ingested:
    imu_t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    frame_t: np.ndarray
    frame_files: list
    counters: dict = field(default_factory=dict)
    imu_topic: str = ""
    image_topic: str = ""
    shape: tuple | None = None


def _check_zero(topic: str, n_zero: int, n_total: int, what: str) -> None:
    if n_total and n_zero == n_total:
        raise VioError(f"all {n_total} {what} messages on {topic} have header.stamp = 0: the "
                       f"driver does not stamp its messages, so their measurement times are "
                       f"unknown (fix the driver; the bag receive time is not a measurement time)")
    if n_zero > MAX_ZERO_STAMP_FRACTION * n_total:
        raise VioError(f"{n_zero} of {n_total} {what} messages on {topic} have header.stamp = 0 "
                       f"(more than {MAX_ZERO_STAMP_FRACTION:.0%}); refusing to guess their times")


def _order(t: np.ndarray, topic: str, counters: dict, values: np.ndarray | None = None,
           gap_factor: float | None = None) -> np.ndarray:
    """Indices that sort by header stamp (stable: arrival order kept among equal stamps) and
    drop repeats; counts both. With ``values`` (IMU), messages sharing a stamp but not their
    values are a burst stamped at arrival (the imu_batch effect): kept and counted as
    ``<topic>:equal_stamp_samples``, as vio.datasets.io does for imu0/data.csv; only a
    repeat of both stamp and values is a duplicate. Steps longer than gap_factor nominal
    periods are counted as ``<topic>:gaps`` (io's rule)."""
    def count(key, n):
        if n:
            counters[f"{topic}:{key}"] = counters.get(f"{topic}:{key}", 0) + int(n)

    if t.size > 1:
        count("non_monotonic_stamps_sorted", np.count_nonzero(np.diff(t) < 0))
    idx = np.argsort(t, kind="stable")
    if idx.size > 1:
        st = t[idx]
        same_t = np.diff(st) == 0
        if values is not None:
            v = values[idx].reshape(idx.size, -1)
            same_v = (v[1:] == v[:-1]).all(axis=1)
        else:
            same_v = np.ones_like(same_t)
        dup = same_t & same_v
        count("duplicate_stamps_dropped", np.count_nonzero(dup))
        count("equal_stamp_samples", np.count_nonzero(same_t & ~same_v))
        idx = idx[np.concatenate([[True], ~dup])]
        if gap_factor:
            d = np.diff(t[idx])
            d = d[d > 0]
            if d.size > 1:
                count("gaps", np.count_nonzero(d > gap_factor * float(np.median(d))))
    return idx


class _PngWriter:
    """PNG encoding in a worker thread (cv2 releases the GIL), at most `depth` images queued,
    so decoding the next message overlaps with writing the last one and memory stays bounded."""

    def __init__(self, compression: int, depth: int = 8):
        from concurrent.futures import ThreadPoolExecutor
        self.params = [cv2.IMWRITE_PNG_COMPRESSION, int(compression)]
        self.pool = ThreadPoolExecutor(max_workers=1)
        self.pending: list = []
        self.depth = depth

    def _write(self, path: Path, img: np.ndarray) -> None:
        if not cv2.imwrite(str(path), img, self.params):
            raise VioError(f"cannot write {path}")

    def put(self, path: Path, img: np.ndarray) -> None:
        self.pending.append(self.pool.submit(self._write, path, img))
        while len(self.pending) > self.depth:
            self.pending.pop(0).result()

    def close(self) -> None:
        for f in self.pending:
            f.result()
        self.pending.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        try:
            if exc[0] is None:
                self.close()
        finally:
            self.pool.shutdown(wait=True, cancel_futures=True)


def ingest(path: str | Path, data_dir: str | Path, imu_topic: str | None = None,
           image_topic: str | None = None, hints: tuple = (None, None),
           progress: bool = True, png_compression: int = 1) -> _Ingested:
    """Stream a recording once: IMU samples into arrays, each image decoded and written as
    ``data_dir/<stamp ns>.png`` immediately. Zero-stamp messages are dropped and counted;
    the result is sorted by header stamp."""
    from tqdm import tqdm

    path = Path(path)
    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    counters: dict = {}
    writer = _PngWriter(png_compression)
    with Recording(path, imu_topic, image_topic, hints=hints) as rec, writer:
        imu_t, img_t = rec.imu, rec.image
        dup_key = f"{img_t.name}:duplicate_stamps_dropped"
        it, gy, ac = array("q"), array("d"), array("d")      # 56 bytes per IMU sample
        ft, files = [], []
        seen_frames: set = set()
        n_imu_zero = n_img_zero = n_img = n_bad = 0
        shape = None
        bar = tqdm(total=imu_t.count + img_t.count, desc=f"reading {path.name}", unit="msg",
                   disable=None if progress else True, leave=False)
        for m in rec:
            bar.update(1)
            t = m.t_ns
            if isinstance(m, ImuSample):
                if t == 0:
                    n_imu_zero += 1
                    continue
                it.append(t)
                gy.extend(m.gyro)
                ac.extend(m.accel)
                continue
            n_img += 1
            if t == 0:
                n_img_zero += 1
                continue
            if t in seen_frames:            # a repeated stamp: the same frame sent twice
                counters[dup_key] = counters.get(dup_key, 0) + 1
                continue
            img = m.grey()
            if img is None:
                n_bad += 1
                continue
            if shape is None:
                shape = img.shape
            elif img.shape != shape:
                raise VioError(f"{img_t.name}: image size changed from {shape[1]}x{shape[0]} to "
                               f"{img.shape[1]}x{img.shape[0]} at stamp {t} ns")
            name = f"{t}.png"
            writer.put(data_dir / name, img)
            seen_frames.add(t)
            ft.append(t)
            files.append(name)
        writer.close()
        bar.close()
    n_imu = len(it) + n_imu_zero
    if n_imu == 0:
        raise VioError(f"{path}: IMU topic {imu_t.name} has no messages")
    _check_zero(imu_t.name, n_imu_zero, n_imu, "IMU")
    _check_zero(img_t.name, n_img_zero, n_img, "image")
    if n_imu_zero:
        counters[f"{imu_t.name}:zero_stamp_dropped"] = n_imu_zero
    if n_img_zero:
        counters[f"{img_t.name}:zero_stamp_dropped"] = n_img_zero
    if n_bad:
        counters[f"{img_t.name}:undecodable_dropped"] = n_bad
    if not ft:
        raise VioError(f"{path}: no decodable image on {img_t.name}")
    from .io import CAM_GAP_FACTOR, IMU_GAP_FACTOR
    t_imu = np.frombuffer(it, np.int64).copy() if len(it) else np.zeros(0, np.int64)
    gyro = np.frombuffer(gy, np.float64).reshape(-1, 3).copy() if len(gy) else np.zeros((0, 3))
    accel = np.frombuffer(ac, np.float64).reshape(-1, 3).copy() if len(ac) else np.zeros((0, 3))
    idx = _order(t_imu, imu_t.name, counters, np.hstack([gyro, accel]), IMU_GAP_FACTOR)
    t_fr = np.asarray(ft, np.int64)
    fidx = _order(t_fr, img_t.name, counters, gap_factor=CAM_GAP_FACTOR)
    return _Ingested(imu_t=t_imu[idx], gyro=gyro[idx], accel=accel[idx], frame_t=t_fr[fidx],
                     frame_files=[files[i] for i in fidx], counters=counters,
                     imu_topic=imu_t.name, image_topic=img_t.name, shape=shape)


def find_sidecar_calibration(path: str | Path) -> tuple[Path | None, Path | None]:
    """Kalibr files kept next to a recording: exactly one ``*camchain-imucam*.yaml`` and
    (optionally) exactly one ``imu*.yaml`` in the folder holding the bag/.mcap (for a ROS2
    bag folder: the folder itself, then its parent). (None, None) when absent or ambiguous."""
    p = Path(path)
    dirs = [p, p.parent] if p.is_dir() else [p.parent]
    for d in dirs:
        chains = sorted(d.glob("*camchain-imucam*.yaml"))
        if len(chains) == 1:
            imus = [f for f in sorted(d.glob("imu*.yaml")) if f != chains[0]]
            return chains[0], (imus[0] if len(imus) == 1 else None)
        if chains:
            return None, None
    return None, None


def _resolve_calibration(calib, imu_calib, path: Path):
    """``calib`` / ``imu_calib`` as given by a caller -> kalibr.Calibration. Without calib,
    Kalibr files next to the recording are used (find_sidecar_calibration)."""
    from .kalibr import Calibration, load_calibration
    if calib is None:
        calib, side_imu = find_sidecar_calibration(path)
        if imu_calib is None:
            imu_calib = side_imu
    if calib is None:
        raise VioError(f"{path.name}: a recording carries no camera-IMU calibration; pass "
                       f"--calib with a Kalibr camchain-imucam.yaml, a EuRoC cam0/sensor.yaml "
                       f"or a sequence folder (and --imu-calib with a Kalibr imu.yaml), or put "
                       f"camchain-imucam.yaml and imu.yaml next to the recording")
    if isinstance(calib, Calibration):
        cal = calib
    elif isinstance(calib, CameraCalib):
        cal = Calibration(cam=calib)
    else:
        cal = load_calibration(calib, None if isinstance(imu_calib, ImuCalib) else imu_calib)
    if isinstance(imu_calib, ImuCalib):
        cal.imu = imu_calib
    return cal


def _build_sequence(path: Path, ing: _Ingested, data_dir: Path, cal) -> Sequence:
    cam = copy.deepcopy(cal.cam)
    if ing.shape is not None:
        h, w = ing.shape
        if (int(cam.resolution[0]), int(cam.resolution[1])) != (w, h):
            raise VioError(f"{ing.image_topic} images are {w}x{h} but the calibration "
                           f"({', '.join(cal.sources) or 'given'}) is for "
                           f"{cam.resolution[0]}x{cam.resolution[1]}")
    counters = dict(ing.counters)
    if not cal.cam_rate_known and ing.frame_t.size > 1:
        cam.rate_hz = float(round(1e9 / float(np.median(np.diff(ing.frame_t))), 3))
    imu_cal = copy.deepcopy(cal.imu)
    if imu_cal is None:
        imu_cal = ImuCalib()
        counters["calib:imu_noise_defaults_used"] = 1
        if ing.imu_t.size > 1:
            imu_cal.rate_hz = float(round(1e9 / float(np.median(np.diff(ing.imu_t))), 3))
    t_lo, t_hi = max(ing.imu_t[0], ing.frame_t[0]), min(ing.imu_t[-1], ing.frame_t[-1])
    if t_lo >= t_hi:
        raise VioError(f"camera stamps [{ing.frame_t[0] * 1e-9:.3f}, {ing.frame_t[-1] * 1e-9:.3f}] s "
                       f"and IMU stamps [{ing.imu_t[0] * 1e-9:.3f}, {ing.imu_t[-1] * 1e-9:.3f}] s "
                       f"do not overlap: the two drivers stamp with different clocks")
    frames = CameraFrames(t_ns=ing.frame_t, paths=[(data_dir / f).resolve() for f in ing.frame_files])
    seq = Sequence(root=path, imu=ImuData(t_ns=ing.imu_t, gyro=ing.gyro, accel=ing.accel),
                   frames=frames, cam=cam, imu_calib=imu_cal, name=path.stem or path.name,
                   counters=counters)
    seq.td_prior_s = cal.td_prior_s        # Kalibr timeshift_cam_imu; see kalibr._set_td_prior
    seq.topics = {"imu": ing.imu_topic, "image": ing.image_topic}
    return seq


def load_recording(path: str | Path, calib=None, imu_calib=None, imu_topic: str | None = None,
                   image_topic: str | None = None, cache_dir: str | Path | None = None,
                   progress: bool = True) -> Sequence:
    """A recording as a Sequence (the same objects as io.load_sequence gives for a folder).

    calib: Kalibr camchain-imucam.yaml, EuRoC cam0/sensor.yaml, a sequence folder, or a
    CameraCalib / kalibr.Calibration. imu_calib: Kalibr imu.yaml, EuRoC imu0/sensor.yaml or
    ImuCalib (default: EuRoC-like noise, counted as ``calib:imu_noise_defaults_used``).
    Images are decoded once into ``cache_dir`` (see the module docstring) and reused."""
    path = Path(path)
    if not is_recording(path):
        raise VioError(f"{path} is not a ROS1 .bag, ROS2 bag folder or .mcap file")
    cal = _resolve_calibration(calib, imu_calib, path)
    hints = (cal.imu_topic, cal.image_topic)
    key = _recording_key(path, imu_topic, image_topic, hints)
    cache = (Path(cache_dir) if cache_dir is not None
             else default_cache_dir(path, imu_topic, image_topic, hints))
    ing = _read_cache(cache, key)
    if ing is None:
        ing = _fill_cache(path, cache, key, imu_topic, image_topic, hints, progress)
    return _build_sequence(path, ing, cache / "mav0" / "cam0" / "data", cal)


def _fill_cache(path: Path, cache: Path, key: str, imu_topic, image_topic, hints,
                progress: bool) -> _Ingested:
    """Decode into a private sibling folder, then rename it into place, so that processes
    reading the same recording at once (a sweep) never see each other's half-written PNGs.
    A stale cache (another key) is replaced; a non-empty folder that is not a recording
    cache is refused."""
    import shutil
    import uuid
    if cache.exists() and any(cache.iterdir()) and not (cache / "recording.npz").is_file():
        raise VioError(f"cache folder {cache} exists and is not a recording cache")
    cache.parent.mkdir(parents=True, exist_ok=True)
    part = cache.with_name(f".{cache.name}.partial-{os.getpid()}-{uuid.uuid4().hex[:6]}")
    try:
        ing = ingest(path, part / "mav0" / "cam0" / "data", imu_topic, image_topic, hints=hints,
                     progress=progress)
        meta = {"version": CACHE_VERSION, "key": key, "files": ing.frame_files,
                "counters": ing.counters, "imu_topic": ing.imu_topic,
                "image_topic": ing.image_topic, "shape": list(ing.shape) if ing.shape else None,
                "source": str(path.resolve())}
        np.savez(part / "recording.npz", imu_t=ing.imu_t, gyro=ing.gyro, accel=ing.accel,
                 frame_t=ing.frame_t, meta=np.array(json.dumps(meta)))
        won = _read_cache(cache, key)
        if won is not None:                 # another process finished first: use its copy
            return won
        if cache.exists():                  # stale (other key) or empty
            shutil.rmtree(cache)
        try:
            os.rename(part, cache)
        except OSError:                     # lost a race to a concurrent rename
            won = _read_cache(cache, key)
            if won is None:
                raise
            return won
        return ing
    finally:
        if part.exists():
            shutil.rmtree(part, ignore_errors=True)
