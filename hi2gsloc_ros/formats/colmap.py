"""COLMAP sparse models: reading (text or binary, autodetected) and writing.

Layouts are COLMAP's own (src/colmap/scene/reconstruction_io.cc):
- cameras.txt   ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``
- images.txt    two lines per image: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` (world-to-camera), then
                the POINTS2D line ``X Y POINT3D_ID ...`` (may be empty; POINT3D_ID -1 = not triangulated)
- points3D.txt  ``POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...``
- cameras.bin   u64 count; per camera: i32 id, i32 model id, u64 width, u64 height, f64 params[P]
- images.bin    u64 count; per image: i32 id, f64 qvec[4], f64 tvec[3], i32 camera id, NUL-terminated name,
                u64 num_points2D, (f64 x, f64 y, i64 point3D_id) per point
- points3D.bin  u64 count; per point: u64 id, f64 xyz[3], u8 rgb[3], f64 error, u64 track length,
                (i32 image id, i32 point2D idx) per element
All little-endian. Pixel coordinates are COLMAP's (pixel centre at +0.5), like the rest of the project.
"""

from __future__ import annotations

import os
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hi2gsloc_ros.geometry.camera import COLMAP_CAMERA_MODELS, COLMAP_MODEL_NAMES_BY_ID, CameraModel, CameraModelError
from hi2gsloc_ros.geometry.poses import camera_center, pose_from_qvec_tvec

MODEL_FILES = ("cameras", "images", "points3D")


class ColmapError(ValueError):
    """A COLMAP model is missing, malformed or unsupported; the message names the file (and line)."""


@dataclass
class ColmapImage:
    """A registered image. qvec [4] wxyz and tvec [3] are world-to-camera; xys [M, 2] float64 pixels;
    point3D_ids [M] int64 (-1 where the keypoint has no 3D point)."""

    id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point3D_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        self.qvec = np.asarray(self.qvec, dtype=np.float64).reshape(4)
        self.tvec = np.asarray(self.tvec, dtype=np.float64).reshape(3)
        self.xys = np.asarray(self.xys, dtype=np.float64).reshape(-1, 2)
        self.point3D_ids = np.asarray(self.point3D_ids, dtype=np.int64).reshape(-1)
        if self.xys.shape[0] != self.point3D_ids.shape[0]:
            raise ColmapError(f"image {self.id} ({self.name}): {self.xys.shape[0]} xys but "
                              f"{self.point3D_ids.shape[0]} point3D_ids")

    @property
    def T_cam_world(self) -> np.ndarray:
        """[4, 4] world-to-camera pose."""
        return pose_from_qvec_tvec(self.qvec, self.tvec)

    @property
    def center(self) -> np.ndarray:
        """[3] camera centre in world coordinates."""
        return camera_center(self.T_cam_world)


@dataclass
class Point3D:
    """A triangulated point: xyz [3] float64, rgb [3] uint8, reprojection error, track (image_ids [T] int64,
    point2D_idxs [T] int64)."""

    id: int
    xyz: np.ndarray
    rgb: np.ndarray
    error: float
    image_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    point2D_idxs: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        self.xyz = np.asarray(self.xyz, dtype=np.float64).reshape(3)
        self.rgb = np.asarray(self.rgb, dtype=np.uint8).reshape(3)
        self.error = float(self.error)
        self.image_ids = np.asarray(self.image_ids, dtype=np.int64).reshape(-1)
        self.point2D_idxs = np.asarray(self.point2D_idxs, dtype=np.int64).reshape(-1)
        if self.image_ids.shape != self.point2D_idxs.shape:
            raise ColmapError(f"point {self.id}: track has {self.image_ids.size} image ids but "
                              f"{self.point2D_idxs.size} point2D indices")


@dataclass
class ColmapModel:
    cameras: dict[int, CameraModel]
    images: dict[int, ColmapImage]
    points3D: dict[int, Point3D]

    def image_by_name(self, name: str) -> ColmapImage:
        for im in self.images.values():
            if im.name == name:
                return im
        raise KeyError(f"no image named {name!r} in the model")

    def camera_of(self, image: ColmapImage) -> CameraModel:
        return self.cameras[image.camera_id]

    def undistorted(self) -> ColmapModel:
        """The same model with every camera replaced by its undistorted PINHOLE camera (same K) and keypoints
        moved accordingly: what matches images undistorted with ``CameraModel.undistort_image``."""
        cameras = {cid: CameraModel.from_pinhole(cam.pinhole()) for cid, cam in self.cameras.items()}
        images = {}
        for iid, im in self.images.items():
            xys = self.cameras[im.camera_id].undistort_points(im.xys) if len(im.xys) else im.xys.copy()
            images[iid] = ColmapImage(im.id, im.qvec.copy(), im.tvec.copy(), im.camera_id, im.name, xys,
                                      im.point3D_ids.copy())
        return ColmapModel(cameras, images, dict(self.points3D))

    def points_xyz(self) -> np.ndarray:
        """[P, 3] float64, in the order of ``points3D`` (insertion order)."""
        return np.array([p.xyz for p in self.points3D.values()], dtype=np.float64).reshape(-1, 3)

    def points_rgb(self) -> np.ndarray:
        """[P, 3] uint8, same order as points_xyz()."""
        return np.array([p.rgb for p in self.points3D.values()], dtype=np.uint8).reshape(-1, 3)


# ------------------------------------------------------------------------------------------------------------
# Detection and validation
# ------------------------------------------------------------------------------------------------------------
def detect_model_format(path: str | os.PathLike) -> str:
    """'.bin' or '.txt' for the model in folder ``path`` (binary wins when both are complete, as in COLMAP)."""
    path = Path(path)
    if not path.is_dir():
        raise ColmapError(f"{path}: COLMAP model folder does not exist")
    for ext in (".bin", ".txt"):
        if all((path / f"{name}{ext}").is_file() for name in MODEL_FILES):
            return ext
    present = sorted(p.name for p in path.iterdir() if p.stem in MODEL_FILES)
    missing = [f"{n}{e}" for e in (".bin", ".txt") for n in MODEL_FILES if not (path / f"{n}{e}").is_file()]
    raise ColmapError(f"{path}: no complete COLMAP model (found {present or 'nothing'}; missing {missing})")


def read_model(path: str | os.PathLike, ext: str | None = None) -> ColmapModel:
    """Read the model in folder ``path``; ext '.txt' / '.bin' forces a format, None autodetects."""
    path = Path(path)
    ext = ext or detect_model_format(path)
    if ext not in (".txt", ".bin"):
        raise ColmapError(f"ext must be '.txt' or '.bin', got {ext!r}")
    for name in MODEL_FILES:
        if not (path / f"{name}{ext}").is_file():
            raise ColmapError(f"{path / (name + ext)}: missing COLMAP model file")
    if ext == ".txt":
        cameras = read_cameras_text(path / "cameras.txt")
        images = read_images_text(path / "images.txt")
        points = read_points3D_text(path / "points3D.txt")
    else:
        cameras = read_cameras_binary(path / "cameras.bin")
        images = read_images_binary(path / "images.bin")
        points = read_points3D_binary(path / "points3D.bin")
    model = ColmapModel(cameras, images, points)
    _validate(model, path)
    return model


def _validate(model: ColmapModel, path: Path) -> None:
    if not model.cameras:
        raise ColmapError(f"{path}: empty COLMAP model (no cameras)")
    if not model.images:
        raise ColmapError(f"{path}: empty COLMAP model (no registered images)")
    for im in model.images.values():
        if im.camera_id not in model.cameras:
            raise ColmapError(f"{path}: image {im.id} ({im.name}) refers to camera {im.camera_id}, "
                              f"which is not in cameras")


# ------------------------------------------------------------------------------------------------------------
# Text format
# ------------------------------------------------------------------------------------------------------------
def _data_lines(path: Path):
    """(line number, stripped line) of every non-comment, non-empty line."""
    try:
        with open(path, encoding="utf-8") as f:
            for lineno, line in enumerate(f, start=1):
                line = line.strip()
                if line and not line.startswith("#"):
                    yield lineno, line
    except FileNotFoundError:
        raise ColmapError(f"{path}: missing COLMAP model file") from None
    except UnicodeDecodeError as e:
        raise ColmapError(f"{path}: not a text file ({e})") from None


def _numbers(tokens, dtype, path: Path, lineno: int, what: str) -> np.ndarray:
    try:
        return np.array(tokens, dtype=dtype)
    except (ValueError, OverflowError):
        raise ColmapError(f"{path}:{lineno}: malformed {what}: {' '.join(tokens)[:120]!r}") from None


def _parse_camera(tokens, path: Path, lineno: int) -> tuple[int, CameraModel]:
    if len(tokens) < 4:
        raise ColmapError(f"{path}:{lineno}: camera line needs CAMERA_ID MODEL WIDTH HEIGHT PARAMS...")
    cid = _numbers(tokens[:1], np.int64, path, lineno, "camera id")[0]
    wh = _numbers(tokens[2:4], np.int64, path, lineno, "camera width/height")
    params = _numbers(tokens[4:], np.float64, path, lineno, "camera parameters")
    try:
        return int(cid), CameraModel(tokens[1], int(wh[0]), int(wh[1]), params)
    except CameraModelError as e:
        raise ColmapError(f"{path}:{lineno}: camera {int(cid)}: {e}") from None


def read_cameras_text(path: str | os.PathLike) -> dict[int, CameraModel]:
    """cameras.txt -> {camera_id: CameraModel}. Also what ``hi2gsloc-localize --cameras`` reads."""
    path = Path(path)
    cameras: dict[int, CameraModel] = {}
    for lineno, line in _data_lines(path):
        cid, cam = _parse_camera(line.split(), path, lineno)
        if cid in cameras:
            raise ColmapError(f"{path}:{lineno}: duplicate camera id {cid}")
        cameras[cid] = cam
    return cameras


def read_images_text(path: str | os.PathLike) -> dict[int, ColmapImage]:
    path = Path(path)
    images: dict[int, ColmapImage] = {}
    try:
        f = open(path, encoding="utf-8")
    except FileNotFoundError:
        raise ColmapError(f"{path}: missing COLMAP model file") from None
    with f:
        lineno = 0
        while True:
            line = f.readline()
            if not line:
                break
            lineno += 1
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            tokens = line.split()
            if len(tokens) < 10:
                raise ColmapError(f"{path}:{lineno}: image line needs IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                                  f"got {len(tokens)} fields")
            iid = int(_numbers(tokens[:1], np.int64, path, lineno, "image id")[0])
            pose = _numbers(tokens[1:8], np.float64, path, lineno, "image pose")
            cam_id = int(_numbers(tokens[8:9], np.int64, path, lineno, "camera id")[0])
            name = " ".join(tokens[9:])
            if not np.all(np.isfinite(pose)) or not np.any(pose[:4]):
                raise ColmapError(f"{path}:{lineno}: image {iid} has a non-finite or zero pose")
            # The POINTS2D line always follows the image line, even when empty (COLMAP's own reader does this).
            points_line = f.readline()
            lineno += 1
            tokens = points_line.split()
            if len(tokens) % 3 != 0:
                raise ColmapError(f"{path}:{lineno}: POINTS2D line of image {iid} has {len(tokens)} values, "
                                  f"not a multiple of 3 (X Y POINT3D_ID)")
            vals = _numbers(tokens, np.float64, path, lineno, "POINTS2D").reshape(-1, 3)
            if iid in images:
                raise ColmapError(f"{path}:{lineno - 1}: duplicate image id {iid}")
            images[iid] = ColmapImage(iid, pose[:4], pose[4:], cam_id, name, vals[:, :2], vals[:, 2].astype(np.int64))
    return images


def read_points3D_text(path: str | os.PathLike) -> dict[int, Point3D]:
    path = Path(path)
    points: dict[int, Point3D] = {}
    for lineno, line in _data_lines(path):
        tokens = line.split()
        if len(tokens) < 8 or (len(tokens) - 8) % 2 != 0:
            raise ColmapError(f"{path}:{lineno}: point line needs POINT3D_ID X Y Z R G B ERROR and "
                              f"(IMAGE_ID POINT2D_IDX) pairs, got {len(tokens)} fields")
        pid = int(_numbers(tokens[:1], np.int64, path, lineno, "point id")[0])
        xyz = _numbers(tokens[1:4], np.float64, path, lineno, "point xyz")
        rgb = _numbers(tokens[4:7], np.int64, path, lineno, "point colour")
        if np.any((rgb < 0) | (rgb > 255)):
            raise ColmapError(f"{path}:{lineno}: point {pid} colour {rgb.tolist()} is outside 0..255")
        err = _numbers(tokens[7:8], np.float64, path, lineno, "point error")[0]
        track = _numbers(tokens[8:], np.int64, path, lineno, "point track").reshape(-1, 2)
        if pid in points:
            raise ColmapError(f"{path}:{lineno}: duplicate point id {pid}")
        points[pid] = Point3D(pid, xyz, rgb, err, track[:, 0], track[:, 1])
    return points


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _r(v) -> str:
    return repr(float(v))  # shortest string that round-trips the float64 exactly


def cameras_text(cameras: dict[int, CameraModel]) -> str:
    lines = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(cameras)}",
    ]
    lines += [cam.to_colmap_line(cid) for cid, cam in cameras.items()]
    return "\n".join(lines) + "\n"


def write_cameras_text(cameras: dict[int, CameraModel], path: str | os.PathLike) -> None:
    _atomic_write_text(Path(path), cameras_text(cameras))


def write_model_text(model: ColmapModel, path: str | os.PathLike) -> Path:
    """Write cameras.txt, images.txt, points3D.txt into folder ``path`` (each file atomically)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    write_cameras_text(model.cameras, path / "cameras.txt")

    n_obs = sum(len(im.point3D_ids) for im in model.images.values())
    mean_obs = n_obs / len(model.images) if model.images else 0
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(model.images)}, mean observations per image: {mean_obs}",
    ]
    for iid, im in model.images.items():
        lines.append(" ".join([str(iid), *map(_r, im.qvec), *map(_r, im.tvec), str(im.camera_id), im.name]))
        lines.append(" ".join(f"{_r(x)} {_r(y)} {int(p)}" for (x, y), p in zip(im.xys, im.point3D_ids)))
    _atomic_write_text(path / "images.txt", "\n".join(lines) + "\n")

    track_total = sum(len(p.image_ids) for p in model.points3D.values())
    mean_track = track_total / len(model.points3D) if model.points3D else 0
    lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(model.points3D)}, mean track length: {mean_track}",
    ]
    for pid, p in model.points3D.items():
        head = [str(pid), *map(_r, p.xyz), *(str(int(c)) for c in p.rgb), _r(p.error)]
        track = [f"{int(i)} {int(j)}" for i, j in zip(p.image_ids, p.point2D_idxs)]
        lines.append(" ".join(head + track))
    _atomic_write_text(path / "points3D.txt", "\n".join(lines) + "\n")
    return path


# ------------------------------------------------------------------------------------------------------------
# Binary format
# ------------------------------------------------------------------------------------------------------------
_POINT2D_DTYPE = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
_TRACK_DTYPE = np.dtype([("image_id", "<i4"), ("point2D_idx", "<i4")])


class _Cursor:
    """Sequential little-endian reads over a file's bytes; running out names the file and the byte offset."""

    def __init__(self, path: Path) -> None:
        try:
            self.data = path.read_bytes()
        except FileNotFoundError:
            raise ColmapError(f"{path}: missing COLMAP model file") from None
        self.path = path
        self.pos = 0

    def _need(self, n: int, what: str) -> None:
        if self.pos + n > len(self.data):
            raise ColmapError(f"{self.path}: truncated at byte {self.pos} while reading {what} "
                              f"(file has {len(self.data)} bytes)")

    def unpack(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        self._need(size, what)
        vals = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return vals

    def array(self, dtype: np.dtype, count: int, what: str) -> np.ndarray:
        self._need(dtype.itemsize * count, what)
        arr = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos).copy()
        self.pos += dtype.itemsize * count
        return arr

    def cstring(self, what: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise ColmapError(f"{self.path}: truncated at byte {self.pos} while reading {what} (no NUL terminator)")
        s = self.data[self.pos : end].decode("utf-8")
        self.pos = end + 1
        return s

    def finish(self) -> None:
        if self.pos != len(self.data):
            raise ColmapError(f"{self.path}: {len(self.data) - self.pos} unexpected trailing bytes after byte "
                              f"{self.pos}")


def read_cameras_binary(path: str | os.PathLike) -> dict[int, CameraModel]:
    path = Path(path)
    cur = _Cursor(path)
    (count,) = cur.unpack("Q", "the camera count")
    cameras: dict[int, CameraModel] = {}
    for i in range(count):
        cid, model_id, width, height = cur.unpack("iiQQ", f"camera {i}")
        name = COLMAP_MODEL_NAMES_BY_ID.get(model_id)
        if name is None:
            raise ColmapError(f"{path}: camera {cid} has unknown model id {model_id}")
        if name not in COLMAP_CAMERA_MODELS:
            raise ColmapError(f"{path}: camera {cid}: COLMAP camera model {name} is not supported")
        n_params = len(COLMAP_CAMERA_MODELS[name][1])
        params = cur.array(np.dtype("<f8"), n_params, f"camera {cid} parameters")
        try:
            cameras[cid] = CameraModel(name, width, height, params)
        except CameraModelError as e:
            raise ColmapError(f"{path}: camera {cid}: {e}") from None
    cur.finish()
    return cameras


def read_images_binary(path: str | os.PathLike) -> dict[int, ColmapImage]:
    path = Path(path)
    cur = _Cursor(path)
    (count,) = cur.unpack("Q", "the image count")
    images: dict[int, ColmapImage] = {}
    for i in range(count):
        vals = cur.unpack("i7di", f"image {i}")
        iid, pose, cam_id = vals[0], np.array(vals[1:8]), vals[8]
        name = cur.cstring(f"the name of image {iid}")
        (n_pts,) = cur.unpack("Q", f"the point count of image {iid}")
        pts = cur.array(_POINT2D_DTYPE, n_pts, f"the points of image {iid}")
        images[iid] = ColmapImage(iid, pose[:4], pose[4:], cam_id, name,
                                  np.column_stack([pts["x"], pts["y"]]), pts["id"])
    cur.finish()
    return images


def read_points3D_binary(path: str | os.PathLike) -> dict[int, Point3D]:
    path = Path(path)
    cur = _Cursor(path)
    (count,) = cur.unpack("Q", "the point count")
    points: dict[int, Point3D] = {}
    for i in range(count):
        vals = cur.unpack("Q3d3BdQ", f"point {i}")
        pid, xyz, rgb, err, n_track = vals[0], vals[1:4], vals[4:7], vals[7], vals[8]
        track = cur.array(_TRACK_DTYPE, n_track, f"the track of point {pid}")
        points[pid] = Point3D(pid, np.array(xyz), np.array(rgb), err, track["image_id"], track["point2D_idx"])
    cur.finish()
    return points


def write_model_binary(model: ColmapModel, path: str | os.PathLike) -> Path:
    """Write cameras.bin, images.bin, points3D.bin into folder ``path`` (each file atomically)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    out = [struct.pack("<Q", len(model.cameras))]
    for cid, cam in model.cameras.items():
        out.append(struct.pack("<iiQQ", cid, cam.model_id, cam.width, cam.height))
        out.append(np.asarray(cam.params, dtype="<f8").tobytes())
    _atomic_write_bytes(path / "cameras.bin", b"".join(out))

    out = [struct.pack("<Q", len(model.images))]
    for iid, im in model.images.items():
        out.append(struct.pack("<i7di", iid, *im.qvec, *im.tvec, im.camera_id))
        out.append(im.name.encode("utf-8") + b"\0")
        pts = np.zeros(len(im.point3D_ids), dtype=_POINT2D_DTYPE)
        pts["x"], pts["y"], pts["id"] = im.xys[:, 0], im.xys[:, 1], im.point3D_ids
        out.append(struct.pack("<Q", len(pts)) + pts.tobytes())
    _atomic_write_bytes(path / "images.bin", b"".join(out))

    out = [struct.pack("<Q", len(model.points3D))]
    for pid, p in model.points3D.items():
        out.append(struct.pack("<Q3d3BdQ", pid, *p.xyz, *(int(c) for c in p.rgb), p.error, len(p.image_ids)))
        track = np.zeros(len(p.image_ids), dtype=_TRACK_DTYPE)
        track["image_id"], track["point2D_idx"] = p.image_ids, p.point2D_idxs
        out.append(track.tobytes())
    _atomic_write_bytes(path / "points3D.bin", b"".join(out))
    return path
