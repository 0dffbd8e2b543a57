"""The map directory (DESIGN.md §4): writing it (``MapWriter``) and serving it (``MapStore``).

Size: the one owner of the map-directory format: the writer and the reader (manifest, checksums, cell paging
under a byte budget) must agree field by field, so they live together.

Layout::

    MAP_DIR/map.yaml                       manifest, format_version 1
    MAP_DIR/cells/cell_XXX.ply             Inria PLY (geometry + colour) of partition cell XXX; any 3DGS viewer
    MAP_DIR/cells/cell_XXX_features.npy    float16 [N_cell, D], row i = PLY vertex i
    MAP_DIR/landmarks.npz                  positions [L,3] f32, features [L,D] f16, gaussian_ids [L] i64
                                           (row in the landmark's cell PLY), cell_ids [L] i64, scores [L] f32
    MAP_DIR/detector.pt                    landmark-guided detector state dict (torch.save)

Manifest (YAML)::

    format_version: 1
    frame: {name: map, convention: ENU, units: m, geo_origin: {latitude, longitude, altitude} | null}
    extractor: {name, dim, input_width, input_height, [coarse_stride, ...]}
    cameras: [{fx, fy, cx, cy, width, height}, ...]        # training cameras, undistorted pinhole
    partition: {grid: [m, n], cells: [{id, bounds_min, bounds_max, num_gaussians, sh_degree,
                                       ply: {file, bytes, sha256}, features: {file, bytes, sha256}}, ...]}
    landmarks: {file, bytes, sha256, count} | null
    detector: {file, bytes, sha256, ...info} | null
    built_by: {...}
    extra: {...}

Integrity: sizes are checked when the store opens (a truncated file fails at once), SHA-256 when a file is first
loaded (hashing a multi-GB map at start-up would delay the nodes for nothing). Cells are loaded on demand and kept
in an LRU cache under a byte budget so a large map can be paged by the current pose.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import hashlib
import logging
import math
import os
import shutil
import sys
import tempfile
import threading
import time
import warnings
from collections import OrderedDict, deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from hi2gsloc_ros.geometry.camera import CameraModel, PinholeCamera
from hi2gsloc_ros.map.gaussians import GaussianCloud, GaussianFormatError, read_ply, write_ply

FORMAT_VERSION = 1
MANIFEST = "map.yaml"
REQUIRED_KEYS = ("format_version", "frame", "extractor", "cameras", "partition", "landmarks", "detector", "built_by")
REQUIRED_EXTRACTOR_KEYS = ("name", "dim", "input_width", "input_height")
DEFAULT_FRAME = {"name": "map", "convention": "ENU", "units": "m", "geo_origin": None}
LOAD_LOG_LENGTH = 10_000  # cell loads remembered in MapStore.load_log
# The prefetch thread's nice value. A cell read (hash, PLY parse, ViewIndex: ~0.3 s of CPU for 640k Gaussians) at
# the tracker's priority takes one of its cores for that long; niced, it runs on the time the tracker leaves.
# Linux gives every thread its own nice value. A caller that needs the very cell being prefetched waits for the
# niced read, but while it waits its cores are free for it.
PREFETCH_NICE = 19

log = logging.getLogger(__name__)


def _load_malloc_trim():
    """glibc's malloc_trim, or None (another C library, or none found)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        fn = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
    return fn


_MALLOC_TRIM = _load_malloc_trim()


def _lower_this_threads_priority(nice: int) -> None:
    """Set the calling thread's nice value (Linux: per thread; elsewhere the call may act on the whole process,
    so it is made only on Linux). A failure is logged, not raised: paging still works, only at full priority."""
    if not sys.platform.startswith("linux"):
        return
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except OSError as e:
        log.warning("map prefetch thread: could not set its nice value to %d (%s); it reads at full priority", nice, e)


def release_freed_heap() -> None:
    """Give the heap pages freed since the last call back to the OS (glibc's malloc_trim(0); a no-op elsewhere).

    Why: a cell's arrays (8-31 MB each on a 640k-Gaussian cell) are below glibc's mmap threshold once it has grown
    past them (it rises to 32 MiB after the first large block is freed), so they live in the heap, and an evicted
    cell's pages stay in the process until trimmed. Measured on bench_scale's 10M-Gaussian map with a 2048 MiB
    budget: peak RSS 2692 MiB without, see benchmarks/results/scale.md for with. Called after evictions, before the
    next cell is read; costs a few ms, a cell read ~0.3-0.7 s."""
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


class MapError(ValueError):
    """The map directory is missing, malformed, truncated or corrupt; the message names the file."""


class MapBudgetWarning(UserWarning):
    """A single cell is larger than the store's memory budget (it is loaded anyway, alone)."""


@dataclass(frozen=True)
class CellLoad:
    """One read of a cell from disk. source: "demand" (a caller needed it now) or "prefetch" (the background
    thread); started / finished: time.perf_counter() seconds; nbytes: the cell's bytes, cloud and ViewIndex (0
    when it failed); error: "" when the cell loaded, else why not."""

    cell_id: int
    source: str
    started: float
    finished: float
    nbytes: int
    error: str = ""

    @property
    def seconds(self) -> float:
        return self.finished - self.started


@dataclass
class Landmarks:
    """Sampled 3D landmarks (C.R-A.S) with their features.

    positions [L, 3] float32 (map frame); features [L, D] float16; gaussian_ids [L] int64 = row of the landmark's
    Gaussian in its cell's PLY; cell_ids [L] int64; scores [L] float32 (sampling score, higher = better).
    """

    positions: np.ndarray
    features: np.ndarray
    gaussian_ids: np.ndarray
    cell_ids: np.ndarray
    scores: np.ndarray

    def __post_init__(self) -> None:
        self.positions = np.ascontiguousarray(self.positions, dtype=np.float32)
        self.features = np.ascontiguousarray(self.features, dtype=np.float16)
        self.gaussian_ids = np.ascontiguousarray(self.gaussian_ids, dtype=np.int64)
        self.cell_ids = np.ascontiguousarray(self.cell_ids, dtype=np.int64)
        self.scores = np.ascontiguousarray(self.scores, dtype=np.float32)
        n = self.positions.shape[0] if self.positions.ndim == 2 else -1
        if self.positions.shape != (n, 3):
            raise MapError(f"Landmarks.positions must have shape [L, 3], got {self.positions.shape}")
        if self.features.ndim != 2 or self.features.shape[0] != n:
            raise MapError(f"Landmarks.features must have shape [L={n}, D], got {self.features.shape}")
        for name in ("gaussian_ids", "cell_ids", "scores"):
            if getattr(self, name).shape != (n,):
                raise MapError(f"Landmarks.{name} must have shape [L={n}], got {getattr(self, name).shape}")
        if not (np.all(np.isfinite(self.positions)) and np.all(np.isfinite(self.features))):
            raise MapError("Landmarks.positions/features must be finite")

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    @property
    def dim(self) -> int:
        return int(self.features.shape[1])

    def subset(self, idx) -> Landmarks:
        return Landmarks(self.positions[idx], self.features[idx], self.gaussian_ids[idx], self.cell_ids[idx],
                         self.scores[idx])


# ------------------------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------------------------
def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _file_entry(root: Path, rel: str) -> dict:
    p = root / rel
    return {"file": rel, "bytes": p.stat().st_size, "sha256": sha256_file(p)}


def _plain(obj: Any) -> Any:
    """numpy scalars/arrays and tuples -> plain Python, so yaml.safe_dump writes portable YAML."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _bounds(values, name: str) -> np.ndarray:
    b = np.asarray(values, dtype=np.float64).reshape(-1)
    if b.shape != (3,) or not np.all(np.isfinite(b)):
        raise MapError(f"{name} must be 3 finite numbers, got {values!r}")
    return b


def _pinhole(camera) -> PinholeCamera:
    if isinstance(camera, CameraModel):
        return camera.pinhole()
    if isinstance(camera, PinholeCamera):
        return camera
    raise TypeError(f"camera must be a PinholeCamera or CameraModel, got {type(camera).__name__}")


def _validate_geo_origin(geo: Any, where: str) -> None:
    if geo is None:
        return
    if not isinstance(geo, dict):
        raise MapError(f"{where}: frame.geo_origin must be a mapping or null, got {geo!r}")
    for key in ("latitude", "longitude", "altitude"):
        v = geo.get(key)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise MapError(f"{where}: frame.geo_origin.{key} must be a finite number, got {v!r}")
    if not -90 <= geo["latitude"] <= 90 or not -180 <= geo["longitude"] <= 180:
        raise MapError(f"{where}: frame.geo_origin latitude/longitude out of range: {geo!r}")


def _cell_nbytes(num_gaussians: int, sh_degree: int, feature_dim: int) -> int:
    """Bytes a loaded cell holds at most: float32 means/quats/log_scales/opacity/SH, float16 features and its
    ``ViewIndex``."""
    k = (sh_degree + 1) ** 2
    return num_gaussians * (4 * (3 + 4 + 3 + 1 + 3 * k) + 2 * feature_dim) + ViewIndex.max_nbytes(num_gaussians)


VIEW_TILE_GAUSSIANS = 2048  # Gaussians per tile of a ViewIndex, on average
VIEW_TILES_MAX_SIDE = 64


@dataclass(frozen=True, eq=False)
class ViewIndex:
    """A cell's Gaussians grouped in tiles, so a view is cropped by testing the tiles first and then only the
    Gaussians of the tiles that reach into it (a view sees a few percent of a cell hundreds of metres wide).

    radius [N] float32: 3.5 σ_max of each Gaussian (the sphere the crop tests); order [N] int32: the Gaussians'
    indices tile by tile; starts / ends [T] int64: each non-empty tile's range in ``order``; box_lo / box_hi
    [T, 3] float32: the box that holds the tile's spheres. Tiles split the cell's two widest axes (the ground of
    an aerial map, whatever its up axis) into up to 64 x 64 squares."""

    radius: np.ndarray
    order: np.ndarray
    starts: np.ndarray
    ends: np.ndarray
    box_lo: np.ndarray
    box_hi: np.ndarray

    @staticmethod
    def tiles_per_side(num_gaussians: int) -> int:
        return int(min(VIEW_TILES_MAX_SIDE, max(1, math.ceil(math.sqrt(num_gaussians / VIEW_TILE_GAUSSIANS)))))

    @staticmethod
    def max_nbytes(num_gaussians: int) -> int:
        return 8 * num_gaussians + 40 * ViewIndex.tiles_per_side(num_gaussians) ** 2

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in (self.radius, self.order, self.starts, self.ends, self.box_lo, self.box_hi)))

    @staticmethod
    def build(means: np.ndarray, log_scales: np.ndarray) -> ViewIndex:
        """means, log_scales [N, 3] float32 -> the index (~50 ms for 640k Gaussians, done when a cell is read)."""
        n = len(means)
        radius = (np.float32(3.5) * np.exp(log_scales.max(axis=1, initial=-np.inf))).astype(np.float32)
        side = ViewIndex.tiles_per_side(n)
        if n == 0:
            empty3 = np.zeros((0, 3), np.float32)
            return ViewIndex(radius, np.zeros(0, np.int32), np.zeros(0, np.int64), np.zeros(0, np.int64),
                             empty3, empty3)
        lo, hi = means.min(axis=0), means.max(axis=0)
        axes = np.argsort(hi - lo)[-2:]  # the two widest axes
        span = np.maximum(hi[axes] - lo[axes], np.float32(1e-6))
        ij = np.minimum(((means[:, axes] - lo[axes]) / span * side).astype(np.int64), side - 1)  # [N, 2]
        tile = ij[:, 0] * side + ij[:, 1]
        order = np.argsort(tile, kind="stable").astype(np.int32)
        counts = np.bincount(tile, minlength=side * side)
        ends_all = np.cumsum(counts)
        used = counts > 0
        starts, ends = (ends_all - counts)[used], ends_all[used]
        r = radius[order, None]
        box_lo = np.minimum.reduceat(means[order] - r, starts, axis=0).astype(np.float32)
        box_hi = np.maximum.reduceat(means[order] + r, starts, axis=0).astype(np.float32)
        return ViewIndex(radius, order, starts.astype(np.int64), ends.astype(np.int64), box_lo, box_hi)


@dataclass(frozen=True, eq=False)
class _CachedCell:
    """A cached cell: its Gaussians and the index that crops its views."""

    cloud: GaussianCloud
    index: ViewIndex

    @property
    def nbytes(self) -> int:
        return self.cloud.nbytes + self.index.nbytes


def _frustum_planes(cam: PinholeCamera, margin_px: float) -> np.ndarray:
    """[5, 3] unit normals, pointing inside, of the planes through the camera centre that bound the view (the image
    grown by margin_px; the camera's z = 0 plane first): a point p (camera frame) is inside where all n · p >= 0."""
    a_l = (-margin_px - cam.cx) / cam.fx
    a_r = (cam.width + margin_px - cam.cx) / cam.fx
    b_t = (-margin_px - cam.cy) / cam.fy
    b_b = (cam.height + margin_px - cam.cy) / cam.fy
    planes = [(0.0, 0.0, 1.0)]
    for sx, sy, a in ((1.0, 0.0, -a_l), (-1.0, 0.0, a_r), (0.0, 1.0, -b_t), (0.0, -1.0, b_b)):
        planes.append((sx / math.sqrt(1.0 + a * a), sy / math.sqrt(1.0 + a * a), a / math.sqrt(1.0 + a * a)))
    return np.array(planes, dtype=np.float64)


def _crop_to_view(cell: _CachedCell, cam: PinholeCamera, T_cam_world: np.ndarray, margin_px: float) -> GaussianCloud:
    """The Gaussians of the cell whose sphere of 3.5 σ_max reaches into the frustum (the image grown by margin_px,
    in front of the camera), in row order: a sphere wholly behind one plane of it cannot touch a pixel. The
    tiles whose box lies wholly behind one plane are left out first (all 8 corners outside it)."""
    cloud, index = cell.cloud, cell.index
    T = np.asarray(T_cam_world, dtype=np.float64)
    planes = _frustum_planes(cam, margin_px)  # [5, 3]
    # tiles: plane distances of the 8 corners of each box [T, 8, 5]
    sel = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=bool)
    corners = np.where(sel[None], index.box_hi[:, None, :], index.box_lo[:, None, :]).astype(np.float64)
    dist = (corners @ T[:3, :3].T + T[:3, 3]) @ planes.T
    tiles = np.flatnonzero(~np.any(np.all(dist < 0, axis=1), axis=1))
    if len(tiles) == 0:
        return cloud.subset(np.zeros(0, dtype=np.int64))
    if len(tiles) == len(index.starts):
        cand = None  # every tile: test every Gaussian
        means, radius = cloud.means, index.radius
    else:
        cand = np.concatenate([index.order[index.starts[t]:index.ends[t]] for t in tiles])
        means, radius = cloud.means[cand], index.radius[cand]
    pc = means @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)  # [M, 3] camera frame
    keep = np.ones(len(pc), dtype=bool)
    for n in planes.astype(np.float32):
        keep &= pc @ n > -radius
    if cand is None:
        if keep.all():
            return cloud
        return cloud.subset(np.flatnonzero(keep))
    return cloud.subset(np.sort(cand[keep]))


# ------------------------------------------------------------------------------------------------------------
# Writer
# ------------------------------------------------------------------------------------------------------------
class MapWriter:
    """Builds a map directory in a hidden temporary sibling and renames it into place at ``finalize``.

    Use it as a context manager: an exception inside the ``with`` block (or in finalize) removes the temporary
    folder, so nothing that looks like a map ever exists at ``out_dir`` unless it is complete.
    """

    def __init__(self, out_dir: str | os.PathLike, overwrite: bool = False) -> None:
        self.out_dir = Path(out_dir).absolute()
        if self.out_dir.exists():
            if not self.out_dir.is_dir():
                raise MapError(f"{self.out_dir}: exists and is not a directory")
            if any(self.out_dir.iterdir()) and not overwrite:
                raise MapError(f"{self.out_dir}: exists and is not empty (pass overwrite=True to replace it)")
        self.out_dir.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = Path(tempfile.mkdtemp(prefix=f".{self.out_dir.name}.tmp-", dir=self.out_dir.parent))
        (self._tmp / "cells").mkdir()
        self._cells: list[dict] = []
        self._feature_dim: int | None = None
        self._sh_degree: int | None = None
        self._landmarks: dict | None = None
        self._landmark_obj: Landmarks | None = None
        self._detector: dict | None = None
        self._done = False

    def __enter__(self) -> MapWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None or not self._done:
            self.abort()

    def _check_open(self) -> None:
        if self._done:
            raise MapError(f"{self.out_dir}: MapWriter is already finalized or aborted")

    def abort(self) -> None:
        """Discard everything written so far."""
        self._done = True
        shutil.rmtree(self._tmp, ignore_errors=True)

    def add_cell(self, cloud: GaussianCloud, bounds_min, bounds_max) -> int:
        """Write one partition cell; returns its id (0, 1, 2, ... in call order).

        cloud must carry features [N, D] (stored as float16). The recorded bounds are grown to contain every
        Gaussian centre, so view queries built on them never miss a Gaussian of the cell.
        """
        self._check_open()
        if cloud.features is None:
            raise MapError("add_cell: the cloud has no features (a map cell needs features [N, D])")
        if self._feature_dim is not None and cloud.feature_dim != self._feature_dim:
            raise MapError(f"add_cell: cell {len(self._cells)} has feature dim {cloud.feature_dim}, "
                           f"earlier cells have {self._feature_dim}")
        if self._sh_degree is not None and cloud.sh_degree != self._sh_degree:
            raise MapError(f"add_cell: cell {len(self._cells)} has SH degree {cloud.sh_degree}, "
                           f"earlier cells have {self._sh_degree}")
        feats16 = cloud.features.astype(np.float16)
        if not np.all(np.isfinite(feats16)):
            raise MapError(f"add_cell: cell {len(self._cells)} features are not finite in float16 "
                           f"(|values| must stay below 65504)")
        bmin, bmax = _bounds(bounds_min, "bounds_min"), _bounds(bounds_max, "bounds_max")
        if np.any(bmin > bmax):
            raise MapError(f"add_cell: bounds_min {bmin.tolist()} exceeds bounds_max {bmax.tolist()}")
        if len(cloud):
            bmin = np.minimum(bmin, cloud.means.min(axis=0).astype(np.float64))
            bmax = np.maximum(bmax, cloud.means.max(axis=0).astype(np.float64))
        cid = len(self._cells)
        ply_rel, feat_rel = f"cells/cell_{cid:03d}.ply", f"cells/cell_{cid:03d}_features.npy"
        try:
            write_ply(self._tmp / ply_rel, cloud, include_features=False)
        except GaussianFormatError as e:
            raise MapError(f"add_cell: cell {cid}: {e}") from e
        np.save(self._tmp / feat_rel, feats16, allow_pickle=False)
        self._feature_dim, self._sh_degree = cloud.feature_dim, cloud.sh_degree
        self._cells.append({
            "id": cid,
            "bounds_min": bmin.tolist(),
            "bounds_max": bmax.tolist(),
            "num_gaussians": len(cloud),
            "sh_degree": cloud.sh_degree,
            "ply": _file_entry(self._tmp, ply_rel),
            "features": _file_entry(self._tmp, feat_rel),
        })
        return cid

    def set_landmarks(self, landmarks: Landmarks) -> None:
        self._check_open()
        rel = "landmarks.npz"
        np.savez(self._tmp / rel, positions=landmarks.positions, features=landmarks.features,
                 gaussian_ids=landmarks.gaussian_ids, cell_ids=landmarks.cell_ids, scores=landmarks.scores)
        self._landmark_obj = landmarks
        self._landmarks = {**_file_entry(self._tmp, rel), "count": len(landmarks)}

    def set_detector(self, state_dict: dict, info: dict | None = None) -> None:
        """Store the detector's state dict (tensors only, so MapStore can load it with weights_only=True)."""
        self._check_open()
        import torch  # only detector storage needs torch

        info = dict(info or {})
        clash = {"file", "bytes", "sha256"} & set(info)
        if clash:
            raise MapError(f"set_detector: info may not define {sorted(clash)} (reserved manifest keys)")
        rel = "detector.pt"
        torch.save(state_dict, self._tmp / rel)
        self._detector = {**_file_entry(self._tmp, rel), **_plain(info)}

    def finalize(
        self,
        extractor: dict,
        cameras: Sequence[PinholeCamera],
        frame: dict | None = None,
        built_by: dict | None = None,
        extra: dict | None = None,
        grid: Sequence[int] | None = None,
    ) -> Path:
        """Write map.yaml and move the map into ``out_dir``; returns out_dir.

        extractor needs name, dim (= the cells' feature dim), input_width, input_height. frame defaults to
        {name: map, convention: ENU, units: m, geo_origin: null}; keys given override. grid [m, n] defaults to
        [1, number of cells] and must satisfy m * n == number of cells.
        """
        self._check_open()
        try:
            return self._finalize(extractor, cameras, frame, built_by, extra, grid)
        except BaseException:
            self.abort()
            raise

    def _finalize(self, extractor, cameras, frame, built_by, extra, grid) -> Path:
        if not self._cells:
            raise MapError(f"{self.out_dir}: a map needs at least one cell")
        extractor = _plain(dict(extractor))
        for key in REQUIRED_EXTRACTOR_KEYS:
            if key not in extractor:
                raise MapError(f"finalize: extractor.{key} is required")
        if int(extractor["dim"]) != self._feature_dim:
            raise MapError(f"finalize: extractor.dim {extractor['dim']} != cell feature dim {self._feature_dim}")
        if self._landmark_obj is not None:
            lm = self._landmark_obj
            if lm.dim != self._feature_dim:
                raise MapError(f"finalize: landmark feature dim {lm.dim} != cell feature dim {self._feature_dim}")
            if len(lm) and (lm.cell_ids.min() < 0 or lm.cell_ids.max() >= len(self._cells)):
                raise MapError(f"finalize: landmark cell_ids outside 0..{len(self._cells) - 1}")
            sizes = np.array([c["num_gaussians"] for c in self._cells])
            if len(lm) and np.any((lm.gaussian_ids < 0) | (lm.gaussian_ids >= sizes[lm.cell_ids])):
                raise MapError("finalize: landmark gaussian_ids outside their cell's Gaussians")
        cameras = list(cameras)
        if not cameras or not all(isinstance(c, PinholeCamera) for c in cameras):
            raise MapError("finalize: cameras must be a non-empty list of PinholeCamera")
        frame_d = {**DEFAULT_FRAME, **_plain(dict(frame or {}))}
        _validate_geo_origin(frame_d["geo_origin"], "finalize")
        grid = [1, len(self._cells)] if grid is None else [int(g) for g in grid]
        if len(grid) != 2 or grid[0] * grid[1] != len(self._cells):
            raise MapError(f"finalize: grid {grid} does not hold {len(self._cells)} cells")
        manifest = {
            "format_version": FORMAT_VERSION,
            "frame": frame_d,
            "extractor": extractor,
            "cameras": [_plain(c.to_dict()) for c in cameras],
            "partition": {"grid": grid, "cells": self._cells},
            "landmarks": self._landmarks,
            "detector": self._detector,
            "built_by": _plain(dict(built_by or {})),
            "extra": _plain(dict(extra or {})),
        }
        with open(self._tmp / MANIFEST, "w", encoding="utf-8") as f:
            yaml.safe_dump(manifest, f, sort_keys=False, default_flow_style=None)
            f.flush()
            os.fsync(f.fileno())
        # Directories cannot be swapped atomically on every filesystem: move the old map aside first, then rename
        # the new one in; out_dir is only ever absent (briefly) or complete, never half-written.
        old = None
        if self.out_dir.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{self.out_dir.name}.old-", dir=self.out_dir.parent))
            os.rmdir(old)
            os.replace(self.out_dir, old)
        try:
            os.replace(self._tmp, self.out_dir)
        except BaseException:
            if old is not None:
                os.replace(old, self.out_dir)  # put the previous map back rather than lose it
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        self._done = True
        return self.out_dir


# ------------------------------------------------------------------------------------------------------------
# Store
# ------------------------------------------------------------------------------------------------------------
class MapStore:
    """Read access to a map directory, shared safely between threads (ROS nodes in one process).

    Loaded clouds are cached and shared: their arrays are read-only (copy before modifying). ``budget_bytes``
    (None = unlimited) bounds the bytes of the cached cells' arrays (``GaussianCloud.nbytes`` and their
    ``ViewIndex``) plus those being read. ``prefetch(cell_ids)`` loads cells ahead of need in a background
    thread; ``close()`` (or leaving a ``with`` block) stops it.
    """

    def __init__(self, map_dir: str | os.PathLike, budget_bytes: int | None = None, crop_views: bool = False) -> None:
        """crop_views: the default of ``gaussians_for_view(crop=...)`` (the localizer's stages call it without):
        True serves a view only the Gaussians that can touch it, what a map of large cells needs (see there)."""
        self.map_dir = Path(map_dir)
        self.crop_views = crop_views
        if budget_bytes is not None and budget_bytes <= 0:
            raise MapError(f"budget_bytes must be positive or None, got {budget_bytes}")
        self.budget_bytes = budget_bytes
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)  # signalled whenever a load starts or ends
        self._cache: OrderedDict[int, _CachedCell] = OrderedDict()
        self._reserved: dict[int, int] = {}  # cell -> bytes, cells being read now
        self._failed: dict[int, str] = {}  # cell -> error of its last load
        self._in_view: set[int] = set()  # cells of the last gaussians_for_view (never evicted by the prefetcher)
        self._wanted: list[int] = []  # prefetch queue, most urgent first
        self._protected: set[int] = set()  # the whole current prefetch request
        self._prefetching: int | None = None  # the cell the prefetch thread reads now
        self._worker: threading.Thread | None = None
        self._closed = False
        self.prefetch_skipped = 0  # requested cells that did not fit in the budget without evicting needed ones
        self.peak_resident_bytes = 0
        self.load_log: deque[CellLoad] = deque(maxlen=LOAD_LOG_LENGTH)
        self._verified: set[str] = set()
        self._evicted_since_trim = False  # a cell left the cache: release_freed_heap before the next read
        self._landmarks: Landmarks | None = None
        self.manifest = self._read_manifest()
        self._cells = {int(c["id"]): c for c in self.manifest["partition"]["cells"]}
        self._cell_order = [int(c["id"]) for c in self.manifest["partition"]["cells"]]
        self._bmin = np.array([self._cells[i]["bounds_min"] for i in self._cell_order], dtype=np.float64)
        self._bmax = np.array([self._cells[i]["bounds_max"] for i in self._cell_order], dtype=np.float64)
        self.training_cameras = [PinholeCamera.from_dict(c) for c in self.manifest["cameras"]]

    # --- manifest validation --------------------------------------------------------------------------------
    def _read_manifest(self) -> dict:
        path = self.map_dir / MANIFEST
        if not self.map_dir.is_dir():
            raise MapError(f"{self.map_dir}: map directory does not exist")
        if not path.is_file():
            raise MapError(f"{path}: missing map manifest")
        try:
            with open(path, encoding="utf-8") as f:
                m = yaml.safe_load(f)
        except yaml.YAMLError as e:
            raise MapError(f"{path}: not valid YAML ({e})") from None
        if not isinstance(m, dict):
            raise MapError(f"{path}: manifest is not a mapping")
        for key in REQUIRED_KEYS:
            if key not in m:
                raise MapError(f"{path}: manifest key '{key}' is missing")
        if m["format_version"] != FORMAT_VERSION:
            raise MapError(f"{path}: unsupported format_version {m['format_version']!r} "
                           f"(this reader supports {FORMAT_VERSION})")
        frame = m["frame"]
        if not isinstance(frame, dict) or frame.get("convention") != "ENU" or frame.get("units") != "m":
            raise MapError(f"{path}: frame must be local ENU in metres, got {frame!r}")
        _validate_geo_origin(frame.get("geo_origin"), str(path))
        ext = m["extractor"]
        if not isinstance(ext, dict):
            raise MapError(f"{path}: extractor must be a mapping")
        for key in REQUIRED_EXTRACTOR_KEYS:
            if key not in ext:
                raise MapError(f"{path}: manifest key 'extractor.{key}' is missing")
        if not isinstance(m["cameras"], list) or not m["cameras"]:
            raise MapError(f"{path}: cameras must be a non-empty list")
        for i, c in enumerate(m["cameras"]):
            try:
                PinholeCamera.from_dict(c)
            except (KeyError, TypeError, ValueError) as e:
                raise MapError(f"{path}: cameras[{i}] is not a valid pinhole camera "
                               f"({type(e).__name__}: {e})") from None
        part = m["partition"]
        if not isinstance(part, dict) or "cells" not in part or "grid" not in part:
            raise MapError(f"{path}: manifest key 'partition' needs 'grid' and 'cells'")
        cells = part["cells"]
        if not isinstance(cells, list) or not cells:
            raise MapError(f"{path}: partition.cells must be a non-empty list")
        seen = set()
        for i, c in enumerate(cells):
            where = f"partition.cells[{i}]"
            for key in ("id", "bounds_min", "bounds_max", "num_gaussians", "sh_degree", "ply", "features"):
                if not isinstance(c, dict) or key not in c:
                    raise MapError(f"{path}: manifest key '{where}.{key}' is missing")
            if c["id"] in seen:
                raise MapError(f"{path}: {where}: duplicate cell id {c['id']}")
            seen.add(c["id"])
            try:
                bmin, bmax = _bounds(c["bounds_min"], "bounds_min"), _bounds(c["bounds_max"], "bounds_max")
            except MapError as e:
                raise MapError(f"{path}: {where}: {e}") from None
            if np.any(bmin > bmax):
                raise MapError(f"{path}: {where}: bounds_min exceeds bounds_max")
            self._check_file_entry(c["ply"], f"{where}.ply")
            self._check_file_entry(c["features"], f"{where}.features")
        for key in ("landmarks", "detector"):
            if m[key] is not None:
                self._check_file_entry(m[key], key)
        return m

    def _check_file_entry(self, entry: Any, where: str) -> None:
        path = self.map_dir / MANIFEST
        if not isinstance(entry, dict) or not all(k in entry for k in ("file", "bytes", "sha256")):
            raise MapError(f"{path}: {where} needs file, bytes and sha256")
        rel = Path(str(entry["file"]))
        if rel.is_absolute() or ".." in rel.parts:
            raise MapError(f"{path}: {where}.file {entry['file']!r} must be a path inside the map directory")
        f = self.map_dir / rel
        if not f.is_file():
            raise MapError(f"{f}: file listed in the manifest ({where}) is missing")
        size = f.stat().st_size
        if size != entry["bytes"]:
            raise MapError(f"{f}: size {size} bytes, manifest records {entry['bytes']} (truncated or replaced?)")

    def _verified_path(self, entry: dict) -> Path:
        """The file of a manifest entry, its SHA-256 checked the first time it is used."""
        f = self.map_dir / entry["file"]
        key = str(entry["file"])
        if key not in self._verified:
            try:
                size = f.stat().st_size
            except FileNotFoundError:
                raise MapError(f"{f}: file listed in the manifest disappeared") from None
            if size != entry["bytes"]:
                raise MapError(f"{f}: size {size} bytes, manifest records {entry['bytes']} (truncated or replaced?)")
            digest = sha256_file(f)
            if digest != entry["sha256"]:
                raise MapError(f"{f}: SHA-256 mismatch (file {digest[:12]}..., "
                               f"manifest {str(entry['sha256'])[:12]}...)")
            self._verified.add(key)
        return f

    # --- metadata -------------------------------------------------------------------------------------------
    @property
    def cell_ids(self) -> list[int]:
        return list(self._cell_order)

    @property
    def training_camera(self) -> PinholeCamera:
        return self.training_cameras[0]

    @property
    def extractor_info(self) -> dict:
        return dict(self.manifest["extractor"])

    @property
    def feature_dim(self) -> int:
        return int(self.manifest["extractor"]["dim"])

    @property
    def frame(self) -> dict:
        return dict(self.manifest["frame"])

    @property
    def geo_origin(self) -> dict | None:
        geo = self.manifest["frame"].get("geo_origin")
        return None if geo is None else dict(geo)

    @property
    def grid(self) -> tuple[int, int]:
        g = self.manifest["partition"]["grid"]
        return int(g[0]), int(g[1])

    @property
    def num_gaussians(self) -> int:
        return int(sum(int(c["num_gaussians"]) for c in self._cells.values()))

    @property
    def has_landmarks(self) -> bool:
        return self.manifest["landmarks"] is not None

    def cell_info(self, cell_id: int) -> dict:
        return dict(self._cell_entry(cell_id))

    def cell_bounds(self, cell_id: int) -> tuple[np.ndarray, np.ndarray]:
        c = self._cell_entry(cell_id)
        return np.array(c["bounds_min"], dtype=np.float64), np.array(c["bounds_max"], dtype=np.float64)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """([3], [3]) AABB of the whole map."""
        return self._bmin.min(axis=0), self._bmax.max(axis=0)

    def summary(self) -> dict:
        """A JSON-able description (for /hi2gsloc/map_info and diagnostics)."""
        bmin, bmax = self.bounds
        with self._lock:
            loaded = list(self._cache)
        return {
            "map_dir": str(self.map_dir),
            "format_version": self.manifest["format_version"],
            "frame": self.frame,
            "extractor": self.extractor_info,
            "training_camera": self.training_camera.to_dict(),
            "grid": list(self.grid),
            "num_cells": len(self._cells),
            "num_gaussians": self.num_gaussians,
            "num_landmarks": 0 if self.manifest["landmarks"] is None else int(self.manifest["landmarks"]["count"]),
            "has_detector": self.manifest["detector"] is not None,
            "bounds_min": bmin.tolist(),
            "bounds_max": bmax.tolist(),
            "loaded_cells": loaded,
            "resident_bytes": self.resident_bytes,
            "budget_bytes": self.budget_bytes,
            "failed_cells": {str(k): v for k, v in self.failed_cells.items()},
            "built_by": self.manifest["built_by"],
        }

    def _cell_entry(self, cell_id: int) -> dict:
        try:
            return self._cells[int(cell_id)]
        except KeyError:
            raise MapError(f"{self.map_dir}: no cell {cell_id} (cells: {self._cell_order})") from None

    # --- cells ----------------------------------------------------------------------------------------------
    # Paging. Both paths read a cell the same way (``_read_and_insert``): room is made and the cell's bytes are
    # reserved under the lock, the file is read and checked outside it (the render path must not wait for another
    # thread's disk read), and the finished cloud enters the cache under the lock in one step, so no caller ever
    # sees a half-loaded cell. Reserved bytes count as resident: cached + in-flight bytes never exceed the budget
    # (except for a single cell larger than the budget, loaded alone with a MapBudgetWarning).
    @property
    def resident_bytes(self) -> int:
        """Bytes of the cached cells plus the cells being read now (what the budget bounds)."""
        with self._lock:
            return self._resident()

    def _resident(self) -> int:
        return int(sum(c.nbytes for c in self._cache.values()) + sum(self._reserved.values()))

    @property
    def loaded_cell_ids(self) -> list[int]:
        """Cached cells, least recently used first."""
        with self._lock:
            return list(self._cache)

    @property
    def failed_cells(self) -> dict[int, str]:
        """Cells whose last load failed -> the error (left out of ``gaussians_for_view``; ``load_cell`` retries)."""
        with self._lock:
            return dict(self._failed)

    def clear_cache(self) -> None:
        with self._lock:
            self._cache.clear()

    def load_cell(self, cell_id: int) -> GaussianCloud:
        """The cell's Gaussians with float16 features [N, D] (read-only arrays, shared with other callers).

        Waits for a load of the same cell already in flight (the prefetch thread) instead of reading it twice.
        Raises MapError when the cell's files are corrupt or unreadable."""
        return self._load(cell_id).cloud

    def _load(self, cell_id: int) -> _CachedCell:
        cell_id = int(cell_id)
        entry = self._cell_entry(cell_id)
        need = _cell_nbytes(int(entry["num_gaussians"]), int(entry["sh_degree"]), self.feature_dim)
        with self._cond:
            while True:
                if cell_id in self._reserved:  # being read by another thread
                    self._cond.wait()
                    continue
                if cell_id in self._cache:
                    self._cache.move_to_end(cell_id)
                    return self._cache[cell_id]
                if self._make_room(need, cell_id):
                    break
                # _make_room waited (the lock was released): another thread may have loaded or reserved the cell
            self._reserved[cell_id] = need
            self._note_peak()
        return self._read_and_insert(cell_id, entry, "demand")

    def _make_room(self, need: int, cell_id: int) -> bool:
        """Evict LRU cells until ``need`` more bytes fit (caller holds the lock). -> True when they fit now; False
        after waiting once for an in-flight load (only such loads held the budget): the caller looks again."""
        if self.budget_bytes is None:
            return True
        if need > self.budget_bytes:
            if self._reserved:
                self._cond.wait()
                return False
            warnings.warn(f"{self.map_dir}: cell {cell_id} needs {need} bytes, more than the budget of "
                          f"{self.budget_bytes}; loading it alone", MapBudgetWarning, stacklevel=4)
            self._cache.clear()
            self._evicted_since_trim = True
            return True
        while self._cache and self._resident() + need > self.budget_bytes:
            self._cache.popitem(last=False)
            self._evicted_since_trim = True
        if self._resident() + need <= self.budget_bytes:
            return True
        self._cond.wait()  # in-flight loads hold the rest of the budget: once cached they can be evicted
        return False

    def _read_and_insert(self, cell_id: int, entry: dict, source: str) -> _CachedCell:
        """Read a cell whose bytes the caller reserved; cache it (or record the failure) and wake the waiters."""
        t0 = time.perf_counter()
        with self._lock:
            trim, self._evicted_since_trim = self._evicted_since_trim, False
        if trim:
            release_freed_heap()
        try:
            cell = self._read_cell(entry)
        except BaseException as e:
            why = f"{type(e).__name__}: {e}" if not isinstance(e, MapError) else str(e)
            with self._cond:
                del self._reserved[cell_id]
                self._failed[cell_id] = why
                self.load_log.append(CellLoad(cell_id, source, t0, time.perf_counter(), 0, why))
                self._cond.notify_all()
            log.error("%s: cell %d could not be loaded (%s load): %s", self.map_dir, cell_id, source, why)
            raise
        with self._cond:
            del self._reserved[cell_id]
            self._failed.pop(cell_id, None)
            self._cache[cell_id] = cell
            self._cache.move_to_end(cell_id)
            self.load_log.append(CellLoad(cell_id, source, t0, time.perf_counter(), cell.nbytes))
            self._cond.notify_all()
        return cell

    def _note_peak(self) -> None:
        self.peak_resident_bytes = max(self.peak_resident_bytes, self._resident())

    # --- background prefetch ----------------------------------------------------------------------------------
    def prefetch(self, cell_ids: Sequence[int]) -> None:
        """Load these cells in a background thread, ahead of need (most urgent first); returns at once.

        Each call replaces the previous request. To make room the thread evicts only least-recently-used cells
        outside the request and outside the last view (``gaussians_for_view``); a cell that does not fit so is
        skipped (counted in ``prefetch_skipped``), never loaded over the budget. A failed load is logged, recorded
        in ``load_log`` and ``failed_cells`` and not retried by the thread. ``close()`` stops the thread."""
        ids = list(dict.fromkeys(int(c) for c in cell_ids))
        for cid in ids:
            self._cell_entry(cid)  # MapError naming an unknown cell
        with self._cond:
            if self._closed:
                raise MapError(f"{self.map_dir}: prefetch on a closed MapStore")
            self._wanted, self._protected = ids, set(ids)
            if ids and self._worker is None:
                self._worker = threading.Thread(target=self._prefetch_loop, name="map-prefetch", daemon=True)
                self._worker.start()
            self._cond.notify_all()

    def wait_prefetch(self, timeout: float | None = None) -> bool:
        """Block until the prefetch request is done (loaded, skipped or failed); False on timeout."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._wanted or self._prefetching is not None:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def close(self) -> None:
        """Stop the prefetch thread (a load in progress finishes first) and join it. The store stays readable."""
        with self._cond:
            self._closed = True
            self._wanted = []
            worker, self._worker = self._worker, None
            self._cond.notify_all()
        if worker is not None:
            worker.join()

    def __enter__(self) -> MapStore:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    def _next_prefetch(self) -> tuple[int, dict] | None:
        """The next requested cell to read, its bytes reserved (caller holds the lock), or None."""
        while self._wanted:
            cid = self._wanted.pop(0)
            if cid in self._cache or cid in self._reserved or cid in self._failed:
                continue
            entry = self._cells[cid]
            need = _cell_nbytes(int(entry["num_gaussians"]), int(entry["sh_degree"]), self.feature_dim)
            if self.budget_bytes is not None:
                keep = self._protected | self._in_view
                free = self.budget_bytes - self._resident()
                evictable = [c for c in self._cache if c not in keep]  # LRU first
                if free + sum(self._cache[c].nbytes for c in evictable) < need:
                    self.prefetch_skipped += 1
                    continue
                for c in evictable:
                    if free >= need:
                        break
                    free += self._cache.pop(c).nbytes
                    self._evicted_since_trim = True
            self._reserved[cid] = need
            self._note_peak()
            return cid, entry
        return None

    def _prefetch_loop(self) -> None:
        _lower_this_threads_priority(PREFETCH_NICE)
        while True:
            with self._cond:
                job = None
                while job is None:
                    if self._closed:
                        return
                    job = self._next_prefetch()
                    if job is None:
                        self._cond.notify_all()  # wait_prefetch: the request is done
                        self._cond.wait()
                self._prefetching = job[0]
            try:
                self._read_and_insert(job[0], job[1], "prefetch")
            except Exception:  # reported by _read_and_insert (log, load_log, failed_cells); the thread goes on
                pass
            finally:
                with self._cond:
                    self._prefetching = None
                    self._cond.notify_all()

    def _read_cell(self, entry: dict) -> _CachedCell:
        ply_path = self._verified_path(entry["ply"])
        feat_path = self._verified_path(entry["features"])
        try:
            cloud = read_ply(ply_path)
        except GaussianFormatError as e:
            raise MapError(str(e)) from e
        try:
            # mmap: the OS pages features in as they are touched; the hash check above already read the file once.
            feats = np.load(feat_path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError) as e:
            raise MapError(f"{feat_path}: not a readable .npy file ({e})") from None
        n = int(entry["num_gaussians"])
        if len(cloud) != n:
            raise MapError(f"{ply_path}: {len(cloud)} Gaussians, manifest records {n}")
        if cloud.sh_degree != int(entry["sh_degree"]):
            raise MapError(f"{ply_path}: SH degree {cloud.sh_degree}, manifest records {entry['sh_degree']}")
        if feats.dtype != np.float16 or feats.shape != (n, self.feature_dim):
            raise MapError(f"{feat_path}: features are {feats.dtype} {feats.shape}, expected float16 "
                           f"({n}, {self.feature_dim})")
        cloud.features = feats
        # A column the PLY reader returns as a view keeps the whole vertex record buffer alive (all properties of
        # every Gaussian, uncounted by nbytes): own copies let it go, so the budget counts what is held.
        for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
            arr = getattr(cloud, name)
            if arr.base is not None:
                arr = np.array(arr)
                setattr(cloud, name, arr)
            arr.setflags(write=False)  # the cache shares these arrays between callers
        return _CachedCell(cloud, ViewIndex.build(cloud.means, cloud.log_scales))

    # --- spatial queries ------------------------------------------------------------------------------------
    def cells_in_view(
        self,
        camera: PinholeCamera | CameraModel,
        T_cam_world: np.ndarray,
        max_distance: float | None = None,
        margin_px: float = 32.0,
    ) -> list[int]:
        """Cells whose bounds may be seen by the camera (T_cam_world [4, 4] world-to-camera).

        Conservative frustum test: a cell is dropped only when all 8 corners of its box lie outside one plane
        of the view frustum (image borders grown by margin_px, and the camera's z = 0 plane). Such a test can
        keep a few invisible cells near frustum edges but never drops a visible one. With max_distance, cells
        whose box is farther than that from the camera centre are dropped too.
        """
        cam = _pinhole(camera)
        T = np.asarray(T_cam_world, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise MapError(f"T_cam_world must be a finite 4x4 matrix, got shape {T.shape}")
        corners = self._corners()  # [C, 8, 3]
        pc = corners @ T[:3, :3].T + T[:3, 3]  # camera frame
        x, y, z = pc[..., 0], pc[..., 1], pc[..., 2]
        # Half-spaces of the frustum cone in the camera frame: u >= -m  <=>  x - a_l z >= 0, etc.
        a_l = (-margin_px - cam.cx) / cam.fx
        a_r = (cam.width + margin_px - cam.cx) / cam.fx
        b_t = (-margin_px - cam.cy) / cam.fy
        b_b = (cam.height + margin_px - cam.cy) / cam.fy
        inside = [z, x - a_l * z, a_r * z - x, y - b_t * z, b_b * z - y]
        culled = np.zeros(len(corners), dtype=bool)
        for s in inside:
            culled |= np.all(s < 0, axis=1)
        if max_distance is not None:
            centre = -T[:3, :3].T @ T[:3, 3]
            culled |= self._box_distance(centre) > max_distance
        return [cid for cid, c in zip(self._cell_order, culled) if not c]

    def cells_near(self, position, radius: float) -> list[int]:
        """Cells whose box lies within ``radius`` metres of position ([3], or [2] for horizontal distance)."""
        p = np.asarray(position, dtype=np.float64).reshape(-1)
        if p.shape not in ((2,), (3,)) or not np.all(np.isfinite(p)):
            raise MapError(f"position must be 2 or 3 finite numbers, got {position!r}")
        d = self._box_distance(p)
        return [cid for cid, di in zip(self._cell_order, d) if di <= radius]

    def _box_distance(self, p: np.ndarray) -> np.ndarray:
        """[C] Euclidean distance from point p ([2] or [3]) to each cell box (0 inside)."""
        k = p.shape[0]
        gap = np.maximum(np.maximum(self._bmin[:, :k] - p, p - self._bmax[:, :k]), 0.0)
        return np.linalg.norm(gap, axis=1)

    def _corners(self) -> np.ndarray:
        sel = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=bool)  # [8, 3]
        return np.where(sel[None], self._bmax[:, None, :], self._bmin[:, None, :])

    def gaussians_for_view(
        self,
        camera: PinholeCamera | CameraModel,
        T_cam_world: np.ndarray,
        max_distance: float | None = None,
        margin_px: float = 32.0,
        crop: bool | None = None,
    ) -> GaussianCloud:
        """The Gaussians that can touch the view (T_cam_world [4, 4]), in cell order then row order (float16
        features). Several cells: a copy; one cell, uncropped: the cached cell itself (callers read it, never
        write it).

        crop (None: the store's ``crop_views``, off by default): keep only the Gaussians whose 3.5 σ sphere (beyond
        the rasterizer's α ≥ 1/255 box) reaches into the frustum grown by margin_px — a render of them is the render
        of the whole cells, at a fraction of the copying and projection on a large map (cells hundreds of metres
        wide, a view a few hundred pixels); crop=False: every Gaussian of the cells in view. (Not the default yet:
        the photometric stage estimates the Gaussians' footprint from an evenly thinned sample of the cloud it gets,
        so a cropped cloud changes its estimate a little, and the poses with it.)

        A cell whose load fails is left out (logged, in ``failed_cells``; not retried here, so a corrupt cell does
        not cost a hash of its files on every frame): the view is served from the cells that load. When none of the
        cells in view loads, the MapError of the first is raised."""
        crop = self.crop_views if crop is None else crop
        ids = self.cells_in_view(camera, T_cam_world, max_distance=max_distance, margin_px=margin_px)
        with self._lock:
            self._in_view = set(ids)
            failed = {i: self._failed[i] for i in ids if i in self._failed}
        clouds = []
        first_error: MapError | None = None
        for i in ids:
            if i in failed:
                continue
            try:
                cell = self._load(i)
            except MapError as e:  # logged and recorded by the load
                first_error = first_error or e
                continue
            clouds.append(_crop_to_view(cell, _pinhole(camera), T_cam_world, margin_px) if crop else cell.cloud)
        if not clouds:
            if first_error is not None:
                raise first_error
            if failed:
                raise MapError(f"{self.map_dir}: every cell in view failed to load: {failed}")
            degree = int(self._cells[self._cell_order[0]]["sh_degree"])
            return GaussianCloud.empty(degree, self.feature_dim, np.float16)
        # one cell: its own arrays, not a copy (read them, do not write them; ~4 ms per view for 200k Gaussians)
        return clouds[0] if len(clouds) == 1 else GaussianCloud.concat(clouds)

    # --- landmarks and detector -----------------------------------------------------------------------------
    def landmarks(self) -> Landmarks:
        """The map's landmarks (loaded and verified on the first call, then cached)."""
        with self._lock:
            if self._landmarks is not None:
                return self._landmarks
            entry = self.manifest["landmarks"]
            if entry is None:
                raise MapError(f"{self.map_dir / MANIFEST}: the map has no landmarks")
            path = self._verified_path(entry)
            try:
                with np.load(path, allow_pickle=False) as z:
                    missing = [k for k in ("positions", "features", "gaussian_ids", "cell_ids", "scores") if k not in z]
                    if missing:
                        raise MapError(f"{path}: landmark arrays {missing} are missing")
                    lm = Landmarks(z["positions"], z["features"], z["gaussian_ids"], z["cell_ids"], z["scores"])
            except (ValueError, OSError) as e:
                if isinstance(e, MapError):
                    raise
                raise MapError(f"{path}: not a readable landmark file ({e})") from None
            if len(lm) != int(entry["count"]):
                raise MapError(f"{path}: {len(lm)} landmarks, manifest records {entry['count']}")
            if lm.dim != self.feature_dim:
                raise MapError(f"{path}: landmark feature dim {lm.dim}, extractor dim {self.feature_dim}")
            if len(lm) and not np.all(np.isin(lm.cell_ids, self._cell_order)):
                raise MapError(f"{path}: landmark cell_ids refer to cells not in the map")
            for arr in (lm.positions, lm.features, lm.gaussian_ids, lm.cell_ids, lm.scores):
                arr.setflags(write=False)
            self._landmarks = lm
            return lm

    def detector_state(self) -> dict | None:
        """The detector's state dict (CPU tensors), or None when the map has no detector."""
        with self._lock:
            entry = self.manifest["detector"]
            if entry is None:
                return None
            path = self._verified_path(entry)
        import torch

        try:
            return torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # torch raises UnpicklingError, RuntimeError, EOFError... for bad files
            raise MapError(f"{path}: cannot load detector weights ({type(e).__name__}: {e})") from None

    @property
    def detector_info(self) -> dict | None:
        entry = self.manifest["detector"]
        if entry is None:
            return None
        return {k: v for k, v in entry.items() if k not in ("file", "bytes", "sha256")}
