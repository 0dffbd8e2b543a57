"""rosbag2 flight bags without ROS: writing (synthetic flights, estimated poses) and reading (replay).

Size: the one owner of the bag format, both directions (writer and reader share the topic/type tables and
the camera-info conventions).

Everything goes through ``rosbags`` (pure Python) with the ROS 2 Jazzy type store, so the files are real rosbag2
bags (MCAP or sqlite3) that ``ros2 bag``, Foxglove and ``mcap_ros2`` read.

Bag contents written by :func:`write_flight_bag` (DESIGN.md §3 "Frames and stamps"):

| topic | type | notes |
|---|---|---|
| /camera/image_raw | sensor_msgs/Image | rgb8, frame_id ``camera_optical``, stamp = capture time |
| /camera/camera_info | sensor_msgs/CameraInfo | plumb_bob with the real K and distortion, same stamp |
| /ground_truth/pose | geometry_msgs/PoseStamped | camera optical frame's pose in ``map`` (camera-to-map) |
| /prior/pose | geometry_msgs/PoseWithCovarianceStamped | optional noisy prior, same convention |

The bag's log time of every message equals its header stamp, so "time order" and "stamp order" agree.

Poses in this module are ``T_world_cam`` (camera-to-map, what ROS pose messages carry), not the COLMAP
``T_cam_world``; the names say which.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hi2gsloc_ros.formats.stamps import header_stamp_ns, sec_nanosec
from hi2gsloc_ros.geometry.camera import CameraModel, CameraModelError, PinholeCamera
from hi2gsloc_ros.geometry.poses import make_pose, quat_to_rotmat, rotmat_to_quat

if TYPE_CHECKING:
    from rosbags.interfaces import Connection

IMAGE_TOPIC = "/camera/image_raw"
CAMERA_INFO_TOPIC = "/camera/camera_info"
GT_TOPIC = "/ground_truth/pose"
PRIOR_TOPIC = "/prior/pose"
POSE_TOPIC = "/hi2gsloc/pose"
CAMERA_FRAME = "camera_optical"
MAP_FRAME = "map"

IMAGE_TYPE = "sensor_msgs/msg/Image"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED_TYPE = "geometry_msgs/msg/PoseStamped"
POSE_COV_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
POSE_TYPES = (POSE_STAMPED_TYPE, POSE_COV_TYPE, ODOMETRY_TYPE)

STORAGES = ("mcap", "sqlite3")


class BagError(RuntimeError):
    """A bag is missing, corrupt, truncated, or lacks what was asked for; the message names the bag and topic."""


# --------------------------------------------------------------------------------------------------------------
# Plain data
# --------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraInfoFields:
    """The calibration part of a sensor_msgs/CameraInfo.

    k: [9] row-major 3x3 intrinsics in ROS/OpenCV pixel coordinates (principal point = the project's - 0.5, see
    geometry.camera); d: distortion coefficients in ``distortion_model`` order (plumb_bob: k1 k2 t1 t2 k3).
    """

    width: int
    height: int
    distortion_model: str
    d: tuple[float, ...]
    k: tuple[float, ...]

    @property
    def K(self) -> np.ndarray:
        return np.asarray(self.k, dtype=np.float64).reshape(3, 3)


@dataclass
class PriorPose:
    """A pose prior for one frame: camera-to-map pose [4, 4] and 6x6 covariance over (x, y, z, rot x, y, z)."""

    T_world_cam: np.ndarray
    covariance: np.ndarray


@dataclass
class FlightFrame:
    """One frame to write: ``image_rgb`` [H, W, 3] uint8; ``camera`` a CameraModel, PinholeCamera or
    CameraInfoFields; ``T_world_cam`` the ground truth camera-to-map pose [4, 4] or None; ``prior`` or None."""

    stamp_ns: int
    image_rgb: np.ndarray
    camera: object
    T_world_cam: np.ndarray | None = None
    prior: PriorPose | None = None


@dataclass
class StampedPose:
    """A pose read from (or written to) a bag: camera-to-map [4, 4], covariance [6, 6] or None."""

    stamp_ns: int
    T_world_cam: np.ndarray
    covariance: np.ndarray | None = None
    frame_id: str = MAP_FRAME


@dataclass
class BagFrame:
    """One image read back from a bag with what matched it by stamp."""

    stamp_ns: int
    image_rgb: np.ndarray  # [H, W, 3] uint8
    frame_id: str
    camera_info: CameraInfoFields | None
    ground_truth: StampedPose | None = None
    prior: StampedPose | None = None

    @property
    def camera(self):
        """The CameraModel of the matched camera info (None when the bag has no camera info)."""
        return None if self.camera_info is None else camera_model_from_info(self.camera_info)


@dataclass
class TopicInfo:
    topic: str
    msgtype: str
    count: int


# --------------------------------------------------------------------------------------------------------------
# Conversions
# --------------------------------------------------------------------------------------------------------------
def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def camera_info_from_camera(camera) -> CameraInfoFields:
    """CameraModel, PinholeCamera or CameraInfoFields -> CameraInfoFields.

    Uses ``CameraModel.to_camera_info`` (plumb_bob, or rational_polynomial for FULL_OPENCV), so K's principal
    point is in ROS/OpenCV pixel coordinates (ours - 0.5) and ``camera_model_from_info`` inverts it exactly.
    """
    if isinstance(camera, CameraInfoFields):
        return camera
    if isinstance(camera, PinholeCamera):
        camera = CameraModel.from_pinhole(camera)
    if not isinstance(camera, CameraModel):
        raise BagError(f"cannot make a CameraInfo from {type(camera).__name__}; pass a CameraModel or PinholeCamera")
    model, d, k = camera.to_camera_info()
    return CameraInfoFields(camera.width, camera.height, model, tuple(float(v) for v in d),
                            tuple(float(v) for v in k))


def camera_model_from_info(info: CameraInfoFields) -> CameraModel:
    """CameraInfoFields -> CameraModel (principal point shifted back to the project's pixel convention)."""
    try:
        return CameraModel.from_camera_info(info.width, info.height, info.distortion_model, list(info.d),
                                            list(info.k))
    except CameraModelError as e:
        raise BagError(f"camera info is unusable: {e}") from e


def _pose_msg(ts, T_world_cam: np.ndarray):
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise BagError(f"a pose must be a finite 4x4 matrix, got shape {T.shape}")
    q = rotmat_to_quat(T[:3, :3])  # (w, x, y, z)
    Pose = ts.types["geometry_msgs/msg/Pose"]
    Point = ts.types["geometry_msgs/msg/Point"]
    Quaternion = ts.types["geometry_msgs/msg/Quaternion"]
    return Pose(
        position=Point(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        orientation=Quaternion(x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])),
    )


def _pose_from_msg(pose) -> np.ndarray:
    p, o = pose.position, pose.orientation
    return make_pose(quat_to_rotmat(np.array([o.w, o.x, o.y, o.z])), np.array([p.x, p.y, p.z]))


def _header(ts, stamp_ns: int, frame_id: str):
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise BagError(f"stamps must be non-negative nanoseconds, got {stamp_ns}")
    sec, nanosec = sec_nanosec(stamp_ns)
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id)


def _covariance(cov: np.ndarray | None) -> np.ndarray:
    if cov is None:
        return np.zeros(36, dtype=np.float64)
    c = np.asarray(cov, dtype=np.float64)
    if c.shape not in ((6, 6), (36,)) or not np.all(np.isfinite(c)):
        raise BagError(f"pose covariance must be a finite 6x6 matrix, got shape {c.shape}")
    return c.reshape(36).copy()


def _image_msg(ts, stamp_ns: int, img: np.ndarray, frame_id: str):
    img = np.asarray(img)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise BagError(f"images must be RGB uint8 [H, W, 3], got dtype {img.dtype} shape {img.shape}")
    h, w = img.shape[:2]
    Image = ts.types[IMAGE_TYPE]
    return Image(
        header=_header(ts, stamp_ns, frame_id), height=h, width=w, encoding="rgb8", is_bigendian=0, step=3 * w,
        data=np.ascontiguousarray(img).reshape(-1),
    )


def _camera_info_msg(ts, stamp_ns: int, info: CameraInfoFields, frame_id: str):
    CameraInfo = ts.types[CAMERA_INFO_TYPE]
    Roi = ts.types["sensor_msgs/msg/RegionOfInterest"]
    K = info.K
    P = np.zeros((3, 4))
    P[:3, :3] = K  # monocular: P = [K | 0], the rectified camera keeps K (what the localizer undistorts to)
    return CameraInfo(
        header=_header(ts, stamp_ns, frame_id), height=info.height, width=info.width,
        distortion_model=info.distortion_model, d=np.asarray(info.d, dtype=np.float64),
        k=K.reshape(9).copy(), r=np.eye(3).reshape(9), p=P.reshape(12),
        binning_x=0, binning_y=0, roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )


def _pose_stamped_msg(ts, stamp_ns: int, T_world_cam: np.ndarray, frame_id: str):
    return ts.types[POSE_STAMPED_TYPE](header=_header(ts, stamp_ns, frame_id), pose=_pose_msg(ts, T_world_cam))


def _pose_cov_msg(ts, stamp_ns: int, T_world_cam: np.ndarray, cov, frame_id: str):
    PoseWithCovariance = ts.types["geometry_msgs/msg/PoseWithCovariance"]
    return ts.types[POSE_COV_TYPE](
        header=_header(ts, stamp_ns, frame_id),
        pose=PoseWithCovariance(pose=_pose_msg(ts, T_world_cam), covariance=_covariance(cov)),
    )


# --------------------------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------------------------
def _storage_plugin(storage: str):
    from rosbags.rosbag2 import StoragePlugin

    if storage not in STORAGES:
        raise BagError(f"storage must be one of {STORAGES}, got {storage!r}")
    return StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3


class _AtomicBagWriter:
    """rosbags Writer into a hidden staging folder moved to ``path`` on success, so an interrupted write never
    leaves a bag folder that looks complete (and rosbags refuses to write into an existing folder anyway)."""

    def __init__(self, path: str | os.PathLike, storage: str, overwrite: bool):
        from rosbags.rosbag2 import Writer

        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise BagError(f"bag output {self.path} already exists (pass overwrite=True to replace it)")
        # rosbags names the storage file after the bag folder, so the bag is written under its final name inside
        # a hidden staging folder and moved into place at the end.
        self.stage = self.path.parent / f".{self.path.name}.partial"
        if self.stage.exists():
            shutil.rmtree(self.stage)
        self.stage.mkdir(parents=True)
        self.tmp = self.stage / self.path.name
        self.ts = _typestore()
        self.writer = Writer(self.tmp, version=9, storage_plugin=_storage_plugin(storage))
        self.conns: dict[str, Connection] = {}

    def __enter__(self) -> _AtomicBagWriter:
        self.writer.open()
        return self

    def write(self, topic: str, msgtype: str, stamp_ns: int, msg) -> None:
        conn = self.conns.get(topic)
        if conn is None:
            conn = self.writer.add_connection(topic, msgtype, typestore=self.ts)
            self.conns[topic] = conn
        self.writer.write(conn, int(stamp_ns), bytes(self.ts.serialize_cdr(msg, msgtype)))

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.writer.close()
        finally:
            if exc_type is not None:
                shutil.rmtree(self.stage, ignore_errors=True)
        if exc_type is None:
            if self.path.exists():
                shutil.rmtree(self.path) if self.path.is_dir() else self.path.unlink()
            os.replace(self.tmp, self.path)
            self.stage.rmdir()


def _as_frame(item) -> FlightFrame:
    if isinstance(item, (tuple, list)) and len(item) in (3, 4, 5):
        item = FlightFrame(*item)
    if isinstance(item, FlightFrame):
        if item.prior is not None and not isinstance(item.prior, PriorPose):
            try:  # a (T_world_cam, covariance) pair
                T, cov = item.prior
            except (TypeError, ValueError):
                raise BagError(f"frame at {item.stamp_ns}: prior must be a PriorPose or a (T_world_cam [4, 4], "
                               f"covariance [6, 6]) pair, got {type(item.prior).__name__}") from None
            item = FlightFrame(item.stamp_ns, item.image_rgb, item.camera, item.T_world_cam, PriorPose(T, cov))
        return item
    raise BagError(
        "frames must be FlightFrame or (stamp_ns, image_rgb, camera, T_world_cam | None, prior | None) tuples, "
        f"got {type(item).__name__}"
    )


def write_flight_bag(
    path: str | os.PathLike,
    frames: Iterable[FlightFrame | tuple],
    storage: str = "mcap",
    *,
    image_topic: str = IMAGE_TOPIC,
    camera_info_topic: str = CAMERA_INFO_TOPIC,
    gt_topic: str = GT_TOPIC,
    prior_topic: str = PRIOR_TOPIC,
    camera_frame: str = CAMERA_FRAME,
    map_frame: str = MAP_FRAME,
    overwrite: bool = False,
) -> Path:
    """Write a camera flight as a rosbag2 folder at ``path``; returns the path.

    Per frame: an rgb8 Image, a CameraInfo (every frame, so a reader can start anywhere), the ground-truth
    PoseStamped when ``T_world_cam`` is given and the prior PoseWithCovarianceStamped when ``prior`` is given,
    all with header.stamp = log time = ``stamp_ns``. Stamps must strictly increase.
    """
    last = -1
    with _AtomicBagWriter(path, storage, overwrite) as w:
        for item in frames:
            f = _as_frame(item)
            stamp = int(f.stamp_ns)
            if stamp <= last:
                raise BagError(f"frame stamps must strictly increase, got {stamp} after {last}")
            last = stamp
            info = camera_info_from_camera(f.camera)
            if (info.width, info.height) != (f.image_rgb.shape[1], f.image_rgb.shape[0]):
                raise BagError(
                    f"frame at {stamp}: image is {f.image_rgb.shape[1]}x{f.image_rgb.shape[0]} but the camera is "
                    f"{info.width}x{info.height}"
                )
            w.write(image_topic, IMAGE_TYPE, stamp, _image_msg(w.ts, stamp, f.image_rgb, camera_frame))
            w.write(camera_info_topic, CAMERA_INFO_TYPE, stamp, _camera_info_msg(w.ts, stamp, info, camera_frame))
            if f.T_world_cam is not None:
                w.write(gt_topic, POSE_STAMPED_TYPE, stamp, _pose_stamped_msg(w.ts, stamp, f.T_world_cam, map_frame))
            if f.prior is not None:
                msg = _pose_cov_msg(w.ts, stamp, f.prior.T_world_cam, f.prior.covariance, map_frame)
                w.write(prior_topic, POSE_COV_TYPE, stamp, msg)
        if last < 0:
            raise BagError(f"no frames to write into {path}")
    return Path(path)


def write_pose_bag(
    path: str | os.PathLike,
    poses: Sequence[StampedPose | tuple] | Mapping[str, Sequence[StampedPose | tuple]],
    *,
    topic: str = POSE_TOPIC,
    msgtype: str = POSE_COV_TYPE,
    storage: str = "mcap",
    overwrite: bool = False,
) -> Path:
    """Write estimated poses (camera-to-map) as a bag that Foxglove opens.

    ``poses``: a sequence of StampedPose or (stamp_ns, T_world_cam [4, 4], covariance [6, 6] | None) tuples
    written to ``topic``, or a mapping topic -> such a sequence (e.g. estimates and ground truth side by side).
    ``msgtype``: PoseWithCovarianceStamped (default) or PoseStamped. Messages are written in stamp order.
    """
    if msgtype not in (POSE_COV_TYPE, POSE_STAMPED_TYPE):
        raise BagError(f"pose bags hold {POSE_COV_TYPE} or {POSE_STAMPED_TYPE}, got {msgtype!r}")
    by_topic = dict(poses) if isinstance(poses, Mapping) else {topic: poses}
    records = []
    for t, seq in by_topic.items():
        for p in seq:
            sp = p if isinstance(p, StampedPose) else StampedPose(int(p[0]), p[1], p[2] if len(p) > 2 else None)
            records.append((int(sp.stamp_ns), t, sp))
    records.sort(key=lambda r: (r[0], r[1]))
    with _AtomicBagWriter(path, storage, overwrite) as w:
        for stamp, t, sp in records:
            if msgtype == POSE_COV_TYPE:
                msg = _pose_cov_msg(w.ts, stamp, sp.T_world_cam, sp.covariance, sp.frame_id)
            else:
                msg = _pose_stamped_msg(w.ts, stamp, sp.T_world_cam, sp.frame_id)
            w.write(t, msgtype, stamp, msg)
        for t in by_topic:  # an empty sequence still gets its topic, so readers see what was expected
            if t not in w.conns:
                w.conns[t] = w.writer.add_connection(t, msgtype, typestore=w.ts)
    return Path(path)


# --------------------------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------------------------
def _decode_image(msg) -> np.ndarray:
    """sensor_msgs/Image -> RGB uint8 [H, W, 3] with the nodes' decoder (one code path for live and replay)."""
    from hi2gsloc_ros.formats.image_codec import ImageDecodeError, decode_image

    try:
        return decode_image(msg.encoding, int(msg.width), int(msg.height), int(msg.step),
                            np.asarray(msg.data, dtype=np.uint8).tobytes(), int(msg.is_bigendian))
    except ImageDecodeError as e:
        raise BagError(f"image at stamp {header_stamp_ns(msg.header)}: {e}") from e


def _pose_record(msgtype: str, msg) -> StampedPose:
    if msgtype == POSE_STAMPED_TYPE:
        return StampedPose(header_stamp_ns(msg.header), _pose_from_msg(msg.pose), None, msg.header.frame_id)
    if msgtype in (POSE_COV_TYPE, ODOMETRY_TYPE):
        cov = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)
        return StampedPose(header_stamp_ns(msg.header), _pose_from_msg(msg.pose.pose), cov, msg.header.frame_id)
    raise BagError(f"topic type {msgtype} is not a pose type (expected one of {POSE_TYPES})")


def _info_fields(msg) -> CameraInfoFields:
    return CameraInfoFields(int(msg.width), int(msg.height), str(msg.distortion_model),
                            tuple(float(v) for v in msg.d), tuple(float(v) for v in msg.k))


class FlightBag:
    """An open rosbag2 bag (MCAP or sqlite3). Use :func:`open_bag`; a context manager.

    ``topics``: {topic: TopicInfo}; ``storage``: "mcap" | "sqlite3"; ``start_ns`` / ``end_ns`` log times.
    """

    def __init__(self, path: str | os.PathLike):
        from rosbags.rosbag2 import Reader

        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f"bag {self.path} does not exist")
        if self.path.is_dir() and not (self.path / "metadata.yaml").exists():
            raise BagError(f"bag {self.path} has no metadata.yaml (not a rosbag2 folder, or an unfinished write)")
        self._ts = _typestore()
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except Exception as e:  # rosbags raises ReaderError, but a broken file can surface as anything
            raise BagError(f"cannot open bag {self.path}: {e}") from e
        files = list(self.path.iterdir()) if self.path.is_dir() else [self.path]
        self.storage = "mcap" if any(f.suffix == ".mcap" for f in files) else "sqlite3"
        self.topics: dict[str, TopicInfo] = {}
        for conn in self._reader.connections:
            prev = self.topics.get(conn.topic)
            count = conn.msgcount + (prev.count if prev else 0)
            self.topics[conn.topic] = TopicInfo(conn.topic, conn.msgtype, count)
        self.start_ns = int(self._reader.start_time) if self._reader.message_count else 0
        self.end_ns = int(self._reader.end_time) if self._reader.message_count else 0

    # --- context manager ---
    def close(self) -> None:
        self._reader.close()

    def __enter__(self) -> FlightBag:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        topics = ", ".join(f"{t.topic} [{t.msgtype}] x{t.count}" for t in self.topics.values())
        return f"FlightBag({self.path}, {self.storage}: {topics})"

    # --- low level ---
    def _check_topic(self, topic: str, types: Sequence[str] | None = None) -> str:
        if topic not in self.topics:
            have = ", ".join(f"{t.topic} ({t.msgtype})" for t in self.topics.values()) or "none"
            raise BagError(f"bag {self.path} has no topic {topic!r}; its topics: {have}")
        msgtype = self.topics[topic].msgtype
        if types is not None and msgtype not in types:
            raise BagError(f"bag {self.path}: topic {topic} has type {msgtype}, expected one of {list(types)}")
        return msgtype

    def messages(self, topics: Sequence[str]) -> Iterator[tuple[str, str, int, Any]]:
        """Yield (topic, msgtype, log_time_ns, deserialized message) in log-time order (the messages are rosbags'
        dataclasses, one class per msgtype, hence Any)."""
        for t in topics:
            self._check_topic(t)
        conns = [c for c in self._reader.connections if c.topic in set(topics)]
        try:
            for conn, t_ns, raw in self._reader.messages(connections=conns):
                yield conn.topic, conn.msgtype, int(t_ns), self._ts.deserialize_cdr(raw, conn.msgtype)
        except BagError:
            raise
        except Exception as e:  # truncated chunks / bad CDR surface from deep inside rosbags
            raise BagError(f"bag {self.path} is corrupt or truncated while reading {list(topics)}: {e}") from e

    # --- typed readers ---
    def poses(self, topic: str = GT_TOPIC) -> list[StampedPose]:
        """All poses of a PoseStamped / PoseWithCovarianceStamped / Odometry topic, sorted by header stamp."""
        msgtype = self._check_topic(topic, POSE_TYPES)
        out = [_pose_record(msgtype, msg) for _, _, _, msg in self.messages([topic])]
        out.sort(key=lambda p: p.stamp_ns)
        return out

    def camera_infos(self, topic: str = CAMERA_INFO_TOPIC) -> list[tuple[int, CameraInfoFields]]:
        self._check_topic(topic, (CAMERA_INFO_TYPE,))
        out = [(header_stamp_ns(m.header), _info_fields(m)) for _, _, _, m in self.messages([topic])]
        out.sort(key=lambda r: r[0])
        return out

    def frames(
        self,
        image_topic: str = IMAGE_TOPIC,
        camera_info_topic: str | None = CAMERA_INFO_TOPIC,
        gt_topic: str | None = GT_TOPIC,
        prior_topic: str | None = None,
        tolerance_ns: int = 1_000_000,
    ) -> Iterator[BagFrame]:
        """Yield the images of ``image_topic`` in log order with their matches by header stamp.

        Camera info: the latest one stamped at or before the image (camera info may be published once), else the
        first one. Ground truth and prior: the pose nearest in stamp within ``tolerance_ns`` (default 1 ms), else
        None. Pass None for a topic to skip it; a named topic the bag lacks raises BagError listing the topics.
        """
        self._check_topic(image_topic, (IMAGE_TYPE,))
        infos = self.camera_infos(camera_info_topic) if camera_info_topic else []
        gts = self.poses(gt_topic) if gt_topic else []
        priors = self.poses(prior_topic) if prior_topic else []
        info_stamps = np.array([s for s, _ in infos], dtype=np.int64)
        for _, _, _, msg in self.messages([image_topic]):
            stamp = header_stamp_ns(msg.header)
            info = None
            if infos:
                i = int(np.searchsorted(info_stamps, stamp, side="right")) - 1
                info = infos[max(i, 0)][1]
                if (info.width, info.height) != (int(msg.width), int(msg.height)):
                    raise BagError(f"bag {self.path}: image at {stamp} is {msg.width}x{msg.height} but its camera "
                                   f"info says {info.width}x{info.height}")
            yield BagFrame(stamp, _decode_image(msg), msg.header.frame_id, info,
                           _nearest(gts, stamp, tolerance_ns), _nearest(priors, stamp, tolerance_ns))


def _nearest(poses: list[StampedPose], stamp: int, tol: int) -> StampedPose | None:
    if not poses:
        return None
    stamps = [p.stamp_ns for p in poses]
    i = int(np.searchsorted(stamps, stamp))
    best = None
    for j in (i - 1, i):
        if 0 <= j < len(poses) and abs(stamps[j] - stamp) <= tol:
            if best is None or abs(stamps[j] - stamp) < abs(best.stamp_ns - stamp):
                best = poses[j]
    return best


def open_bag(path: str | os.PathLike) -> FlightBag:
    """Open a rosbag2 bag folder (or a single .mcap / .db3 file rosbags can read); BagError on failure."""
    return FlightBag(path)


__all__ = [
    "BagError", "BagFrame", "CameraInfoFields", "FlightBag", "FlightFrame", "PriorPose", "StampedPose", "TopicInfo",
    "camera_info_from_camera", "camera_model_from_info", "open_bag", "write_flight_bag", "write_pose_bag",
    "IMAGE_TOPIC", "CAMERA_INFO_TOPIC", "GT_TOPIC", "PRIOR_TOPIC", "POSE_TOPIC",
]
