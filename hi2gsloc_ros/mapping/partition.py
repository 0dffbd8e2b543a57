"""Progressive partitioning of large scenes (VastGaussian, METHOD.md §1) and seamless merging.

Plan (``plan_partition``), on the ground plane of the map frame (ENU: x east, y north, z up):

1. Camera-position-based division: the camera centres are split into ``m`` strips along x with equal camera
   counts, then each strip into ``n`` cells along y with equal counts (x then y, as VastGaussian). A boundary
   between two groups lies half-way between the last camera of one and the first of the next; the outermost
   boundaries are open (±inf), so the m×n cells tile the whole ground plane: every ground point is *owned* by
   exactly one cell (half-open intervals ``[lo, hi)``). ``CellPlan.own_min / own_max`` hold these intervals.
2. The cell's finite box (``box_min / box_max``) is the owned rectangle clipped to the scene's extent (camera
   centres and SfM points, robust to outliers via ``extent_quantile``), with z from the SfM points inside it.
   The box is grown by ``growth`` (20 %) of its size on each side (``grown_min / grown_max``, z kept);
   position-based data selection takes the cameras whose centre and the points whose position lie inside the
   grown box on the ground plane.
3. Visibility-based camera selection: a camera from outside joins the cell when its view of the grown 3D box
   covers at least ``visibility_threshold`` (25 %) of its image (``box_coverage``: the box clipped by the near
   plane, projected, its convex hull clipped by the image rectangle). Coverage-based point selection: the
   points those added cameras observe (their POINTS2D tracks) join the cell's points.

Training (``train_cell`` / ``train_partitioned``): every cell is trained independently from its own cameras and
points. ``train_cell(plan, config) -> Path`` is a pure function of files (it reads the COLMAP model and images
from disk and writes ``cell_XXX.ply``; a re-run resumes from its checkpoints or returns the finished file), so
any executor of ``mapping.executor`` runs it: in this process or a pool of processes (``LocalExecutor``), or as
Ray tasks on a local instance or a cluster whose nodes see the same files (``RayExecutor``), which is what
``hi2gsloc-build-map --executor ray`` and ``train_partitioned(..., engine="ray")`` use.

Merging (``merge_cells``): each cell keeps only the Gaussians whose centre lies in its owned rectangle on the
ground plane, so the merged map has no duplicates in the overlap zones and no gaps between cells (seamless
merging). The merged cells are what ``MapWriter.add_cell`` takes, with ``box_min / box_max`` as bounds.
"""

from __future__ import annotations

import functools
import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hi2gsloc_ros.formats.colmap import ColmapImage, ColmapModel, Point3D
from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.map.gaussians import GaussianCloud

log = logging.getLogger(__name__)

ENGINES = ("serial", "process", "ray")


class PartitionError(ValueError):
    """A partition cannot be planned, trained or merged as asked; the message says which input and why."""


@dataclass(frozen=True)
class CellPlan:
    """One cell of an m×n partition.

    id: row-major cell number (i * n + j); index: (i, j) = (x strip, y cell within the strip).
    own_min / own_max [2]: the owned ground rectangle [x, y) (outer sides ±inf) — who keeps which Gaussians.
    box_min / box_max [3]: the un-grown cell box, finite (the owned rectangle clipped to the scene extent;
    z from the SfM points inside). grown_min / grown_max [3]: the box grown by ``growth`` on x and y.
    camera_ids: image ids of the model used to train the cell (sorted); added_camera_ids: the subset that joined
    by visibility. point_ids: SfM point ids used to initialise the cell (sorted).
    """

    id: int
    index: tuple[int, int]
    own_min: np.ndarray
    own_max: np.ndarray
    box_min: np.ndarray
    box_max: np.ndarray
    grown_min: np.ndarray
    grown_max: np.ndarray
    camera_ids: tuple[int, ...]
    added_camera_ids: tuple[int, ...] = ()
    point_ids: tuple[int, ...] = field(default=(), repr=False)

    def owns(self, xy: np.ndarray) -> np.ndarray:
        """xy [N, 2] (or [N, >=2], only x and y are used) -> [N] bool, inside the owned half-open rectangle."""
        xy = np.asarray(xy, dtype=np.float64)
        x, y = xy[:, 0], xy[:, 1]
        return (x >= self.own_min[0]) & (x < self.own_max[0]) & (y >= self.own_min[1]) & (y < self.own_max[1])

    def to_dict(self) -> dict:
        """Plain JSON/YAML types (infinite owned sides as None): for logs, manifests and remote workers."""

        def plain(a):
            return [None if not math.isfinite(v) else float(v) for v in np.asarray(a).tolist()]

        return {
            "id": self.id, "index": list(self.index), "own_min": plain(self.own_min), "own_max": plain(self.own_max),
            "box_min": plain(self.box_min), "box_max": plain(self.box_max), "grown_min": plain(self.grown_min),
            "grown_max": plain(self.grown_max), "num_cameras": len(self.camera_ids),
            "num_added_cameras": len(self.added_camera_ids), "num_points": len(self.point_ids),
        }


# ------------------------------------------------------------------------------------------------------------
# Planning
# ------------------------------------------------------------------------------------------------------------
def split_equal_counts(values: np.ndarray, parts: int) -> np.ndarray:
    """Boundaries [parts + 1] that split ``values`` [K] into ``parts`` groups of equal count (±1, or ± a group
    of equal values).

    The first boundary is -inf, the last +inf; inner boundaries lie half-way between the neighbouring sorted
    values of two groups, so a value v belongs to group g when b[g] <= v < b[g + 1].
    """
    values = np.sort(np.asarray(values, dtype=np.float64).reshape(-1))
    if parts < 1:
        raise PartitionError(f"the number of parts must be >= 1, got {parts}")
    if values.size < parts:
        raise PartitionError(f"cannot split {values.size} cameras into {parts} groups along one axis")
    # A cut can only fall between two different values; with ties (cameras on one flight line share x exactly
    # in planned surveys) it moves to the nearest index where the value changes, so counts are equal up to the
    # size of a tie group.
    valid_cuts = np.flatnonzero(values[1:] > values[:-1]) + 1  # index c: values[c - 1] < values[c]
    bounds = np.empty(parts + 1)
    bounds[0], bounds[-1] = -np.inf, np.inf
    prev = 0
    for g in range(1, parts):
        ideal = g * values.size / parts
        options = valid_cuts[(valid_cuts > prev) & (valid_cuts <= values.size - (parts - g))]
        if options.size == 0:
            raise PartitionError(f"cannot split {values.size} cameras into {parts} groups: too many share the "
                                 f"same coordinate (distinct values: {np.unique(values).size})")
        c = int(options[np.argmin(np.abs(options - ideal))])
        bounds[g] = 0.5 * (values[c - 1] + values[c])
        prev = c
    return bounds


def _pinhole_and_pose(model: ColmapModel, image: ColmapImage) -> tuple[PinholeCamera, np.ndarray]:
    return model.cameras[image.camera_id].pinhole(), image.T_cam_world


def box_coverage(camera: PinholeCamera, T_cam_world: np.ndarray, box_min, box_max, near: float = 1e-3) -> float:
    """Fraction of the image [0, 1] covered by the projection of the axis-aligned 3D box.

    The box (a convex polyhedron) is clipped by the plane z_cam = near: its corners in front plus the
    intersections of its 12 edges with that plane. The projection of a convex body is the convex hull of its
    projected vertices; that hull is intersected with the image rectangle (cv2.intersectConvexConvex) and its
    area divided by width·height. Lens distortion is ignored (a selection heuristic, not a measurement).
    """
    import cv2

    bmin, bmax = np.asarray(box_min, np.float64), np.asarray(box_max, np.float64)
    sel = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=bool)
    corners = np.where(sel, bmax, bmin)  # [8, 3]
    T = np.asarray(T_cam_world, np.float64)
    pc = corners @ T[:3, :3].T + T[:3, 3]
    verts = [p for p in pc if p[2] >= near]
    for a in range(8):
        for b in range(a + 1, 8):
            if np.count_nonzero(sel[a] != sel[b]) != 1:
                continue  # not an edge of the box
            za, zb = pc[a, 2] - near, pc[b, 2] - near
            if za * zb < 0:  # the edge crosses the near plane
                t = za / (za - zb)
                verts.append(pc[a] + t * (pc[b] - pc[a]))
    if len(verts) < 3:
        return 0.0
    v = np.array(verts)
    uv = np.stack([camera.fx * v[:, 0] / v[:, 2] + camera.cx, camera.fy * v[:, 1] / v[:, 2] + camera.cy], 1)
    # Keep the hull in a numerically sane range: far beyond the image it only needs to stay convex and outside.
    lim = 1e6 * max(camera.width, camera.height)
    uv = np.clip(uv, -lim, lim).astype(np.float32)
    hull = cv2.convexHull(uv)
    rect = np.array([[0, 0], [camera.width, 0], [camera.width, camera.height], [0, camera.height]], np.float32)
    area, _ = cv2.intersectConvexConvex(hull, rect.reshape(-1, 1, 2))
    return float(max(area, 0.0)) / float(camera.width * camera.height)


def _inside_xy(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Mask [N] of the points p [N, >=2] whose x, y lie in the closed rectangle lo[:2]..hi[:2]."""
    return (p[:, 0] >= lo[0]) & (p[:, 0] <= hi[0]) & (p[:, 1] >= lo[1]) & (p[:, 1] <= hi[1])


def plan_partition(
    model: ColmapModel,
    grid: Sequence[int] = (2, 2),
    growth: float = 0.2,
    visibility_threshold: float | None = 0.25,
    extent_quantile: float = 0.01,
) -> list[CellPlan]:
    """Plan an m×n progressive partition of ``model`` (grid = (m, n): m strips along x, n cells along y).

    growth: each side of a cell box is moved out by growth × the box's size on that axis. visibility_threshold:
    minimum image fraction covered by the grown box for an outside camera to join (None: no camera joins by
    visibility). extent_quantile: the scene's
    finite extent and each cell's z range use the [q, 1 - q] quantiles of the SfM points (isolated SfM outliers
    far below or beside the scene would otherwise blow up the boxes). Returns m·n CellPlans, row-major.
    """
    m, n = (int(g) for g in grid)
    if len(tuple(grid)) != 2 or m < 1 or n < 1:
        raise PartitionError(f"grid must be two positive integers (m, n), got {tuple(grid)}")
    if not model.images:
        raise PartitionError("cannot partition a COLMAP model without images")
    if not model.points3D:
        raise PartitionError("cannot partition a COLMAP model without 3D points")
    vis_ok = visibility_threshold is None or 0 <= visibility_threshold <= 1
    if growth < 0 or not vis_ok or not 0 <= extent_quantile < 0.5:
        raise PartitionError(f"need growth >= 0, 0 <= visibility_threshold <= 1, 0 <= extent_quantile < 0.5; got "
                             f"{growth}, {visibility_threshold}, {extent_quantile}")
    image_ids = np.array(list(model.images), dtype=np.int64)
    centres = np.array([model.images[i].center for i in image_ids])  # [K, 3]
    point_ids = np.array(list(model.points3D), dtype=np.int64)
    xyz = model.points_xyz()  # [P, 3]
    if m * n > len(image_ids):
        raise PartitionError(f"grid {m}x{n} needs at least {m * n} cameras, the model has {len(image_ids)}")

    q = extent_quantile
    lo_pts, hi_pts = np.quantile(xyz, q, axis=0), np.quantile(xyz, 1 - q, axis=0)
    scene_min = np.minimum(centres[:, :2].min(0), lo_pts[:2])
    scene_max = np.maximum(centres[:, :2].max(0), hi_pts[:2])

    xb = split_equal_counts(centres[:, 0], m)
    plans: list[CellPlan] = []
    for i in range(m):
        in_strip = (centres[:, 0] >= xb[i]) & (centres[:, 0] < xb[i + 1])
        try:
            yb = split_equal_counts(centres[in_strip, 1], n)
        except PartitionError as e:
            raise PartitionError(f"x strip {i} of grid {m}x{n}: {e}") from None
        for j in range(n):
            own_min, own_max = np.array([xb[i], yb[j]]), np.array([xb[i + 1], yb[j + 1]])
            fmin = np.maximum(own_min, scene_min)
            fmax = np.minimum(own_max, scene_max)
            foot = ((xyz[:, 0] >= fmin[0]) & (xyz[:, 0] < fmax[0]) & (xyz[:, 1] >= fmin[1]) & (xyz[:, 1] < fmax[1]))
            zs = xyz[foot, 2] if np.any(foot) else xyz[:, 2]
            z_lo, z_hi = float(np.quantile(zs, q)), float(np.quantile(zs, 1 - q))
            box_min, box_max = np.array([*fmin, z_lo]), np.array([*fmax, z_hi])
            size = box_max[:2] - box_min[:2]
            grown_min = np.array([*(box_min[:2] - growth * size), z_lo])
            grown_max = np.array([*(box_max[:2] + growth * size), z_hi])

            cams = set(image_ids[_inside_xy(centres, grown_min, grown_max)].tolist())
            added = []
            outside = ([] if visibility_threshold is None
                       else image_ids[~_inside_xy(centres, grown_min, grown_max)].tolist())
            for iid in outside:
                cam, T = _pinhole_and_pose(model, model.images[iid])
                if box_coverage(cam, T, grown_min, grown_max) >= visibility_threshold:
                    added.append(iid)
            pts = set(point_ids[_inside_xy(xyz, grown_min, grown_max)].tolist())
            for iid in added:
                seen = model.images[iid].point3D_ids
                pts.update(int(p) for p in seen[seen >= 0] if int(p) in model.points3D)
            plans.append(CellPlan(
                id=i * n + j, index=(i, j), own_min=own_min, own_max=own_max, box_min=box_min, box_max=box_max,
                grown_min=grown_min, grown_max=grown_max, camera_ids=tuple(sorted(cams | set(added))),
                added_camera_ids=tuple(sorted(added)), point_ids=tuple(sorted(pts)),
            ))
    for p in plans:
        if not p.camera_ids:
            raise PartitionError(f"cell {p.id} {p.index} has no cameras")  # cannot happen with equal counts >= 1
        log.info("cell %d %s: %d cameras (%d by visibility), %d points", p.id, p.index, len(p.camera_ids),
                 len(p.added_camera_ids), len(p.point_ids))
    return plans


def owner_of(xy: np.ndarray, plans: Sequence[CellPlan]) -> np.ndarray:
    """xy [N, 2] ground positions -> [N] int64 id of the owning cell (-1 never happens for a full plan)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    owner = np.full(len(xy), -1, dtype=np.int64)
    for p in plans:
        owner[p.owns(xy)] = p.id
    return owner


# ------------------------------------------------------------------------------------------------------------
# Model subsets (per cell, and for hold-out benchmarks)
# ------------------------------------------------------------------------------------------------------------
def subset_model(model: ColmapModel, image_ids: Sequence[int], point_ids: Sequence[int] | None = None) -> ColmapModel:
    """The model restricted to ``image_ids`` and ``point_ids``.

    Tracks lose the observations of removed images. With point_ids None, every point still observed by a kept
    image is kept and a point left with no observation is dropped (it was only triangulated from removed images,
    e.g. held-out queries); with point_ids given, exactly those points are kept, observed or not (a cell's points
    inside its box). 2D keypoints of kept images keep their place in POINTS2D but point to -1
    when their 3D point is gone, so POINT2D_IDX references stay valid.
    """
    keep_imgs = [int(i) for i in image_ids]
    missing = [i for i in keep_imgs if i not in model.images]
    if missing:
        raise PartitionError(f"subset_model: image ids not in the model: {missing[:5]}")
    keep_arr = np.array(sorted(set(keep_imgs)), dtype=np.int64)
    wanted = None if point_ids is None else {int(p) for p in point_ids}
    points: dict[int, Point3D] = {}
    for pid, p in model.points3D.items():
        if wanted is not None and pid not in wanted:
            continue
        mask = np.isin(p.image_ids, keep_arr)
        if wanted is None and not mask.any():
            continue  # only triangulated from removed images
        points[pid] = Point3D(pid, p.xyz.copy(), p.rgb.copy(), p.error, p.image_ids[mask], p.point2D_idxs[mask])
    kept_points = np.fromiter(points.keys(), dtype=np.int64, count=len(points))
    images = {}
    for iid in keep_imgs:
        im = model.images[iid]
        p3d = im.point3D_ids.copy()
        gone = (p3d >= 0) & ~np.isin(p3d, kept_points)
        p3d[gone] = -1
        images[iid] = ColmapImage(im.id, im.qvec.copy(), im.tvec.copy(), im.camera_id, im.name, im.xys.copy(), p3d)
    cam_ids = {im.camera_id for im in images.values()}
    cameras = {cid: cam for cid, cam in model.cameras.items() if cid in cam_ids}
    return ColmapModel(cameras, images, points)


def cell_model(model: ColmapModel, plan: CellPlan) -> ColmapModel:
    """The part of ``model`` a cell trains on: its cameras and its points."""
    return subset_model(model, plan.camera_ids, plan.point_ids)


# ------------------------------------------------------------------------------------------------------------
# Merging
# ------------------------------------------------------------------------------------------------------------
def crop_to_cell(cloud: GaussianCloud, plan: CellPlan) -> GaussianCloud:
    """The Gaussians of a cell's trained cloud that the cell owns (centre in its un-grown ground rectangle)."""
    return cloud.subset(plan.owns(cloud.means[:, :2]))


def merge_cells(clouds: Sequence[GaussianCloud], plans: Sequence[CellPlan]) -> list[GaussianCloud]:
    """Crop every cell's cloud to its owned rectangle; returns the cropped clouds in plan order.

    Because the owned rectangles tile the ground plane, concatenating the result (``GaussianCloud.concat``)
    gives a seamless map: each Gaussian comes from exactly the cell whose region it lies in.
    """
    if len(clouds) != len(plans):
        raise PartitionError(f"merge_cells: {len(clouds)} clouds for {len(plans)} cell plans")
    return [crop_to_cell(c, p) for c, p in zip(clouds, plans)]


# ------------------------------------------------------------------------------------------------------------
# Training cells (pure functions of files, so any executor can run them)
# ------------------------------------------------------------------------------------------------------------
@dataclass
class CellTrainConfig:
    """Where a cell worker reads and writes. sparse_dir: COLMAP model (the full one; the worker takes its cell's
    part); image_dir: the images; out_dir: cell_XXX.ply and cell_XXX.ckpt/ go here; train: a TrainConfig."""

    sparse_dir: str
    image_dir: str
    out_dir: str
    train: object = None  # mapping.train_gaussians.TrainConfig (kept untyped to avoid an import cycle)
    num_threads: int = 1  # torch threads per worker: workers × threads should not exceed the cores


def cell_ply_path(config: CellTrainConfig, plan: CellPlan) -> Path:
    return Path(config.out_dir) / f"cell_{plan.id:03d}.ply"


def train_cell(plan: CellPlan, config: CellTrainConfig) -> str:
    """Train one cell's Gaussians; returns the path of its (un-cropped) PLY.

    Reads only files and writes only ``out_dir/cell_XXX.ply`` (atomically) and its checkpoint folder, so it can
    run in any process or on any machine that sees the same paths. A finished cell is not retrained; an
    interrupted one resumes from its last checkpoint.
    """
    import torch

    from hi2gsloc_ros.formats.colmap import read_model
    from hi2gsloc_ros.map.gaussians import write_ply
    from hi2gsloc_ros.mapping.train_gaussians import TrainConfig, train

    out = cell_ply_path(config, plan)
    if out.is_file():
        return str(out)
    torch.set_num_threads(max(1, int(config.num_threads)))
    model = cell_model(read_model(config.sparse_dir), plan)
    tc = config.train if config.train is not None else TrainConfig()
    tc = tc.replace(checkpoint_dir=str(Path(config.out_dir) / f"cell_{plan.id:03d}.ckpt"),
                    progress_desc=f"cell {plan.id}")
    result = train(model, config.image_dir, tc)
    os.makedirs(config.out_dir, exist_ok=True)
    write_ply(out, result.cloud)  # atomic: a killed task leaves no PLY that looks finished
    return str(out)


def train_partitioned(plans: Sequence[CellPlan], config: CellTrainConfig, max_workers: int = 1,
                      engine: str = "process") -> list[str]:
    """Train every cell; returns the PLY paths in plan order.

    engine "process": ``LocalExecutor`` with max_workers spawned processes (one machine); "serial": in this
    process; "ray": ``RayExecutor`` tasks (the instance ``ray.init`` already started, e.g. on a cluster, or a local
    one with max_workers CPUs; needs the ``ray`` package).
    """
    if engine not in ENGINES:
        raise PartitionError(f"engine must be one of {ENGINES}, got {engine!r}")
    if max_workers < 1:
        raise PartitionError(f"max_workers must be >= 1, got {max_workers}")
    os.makedirs(config.out_dir, exist_ok=True)
    from hi2gsloc_ros.mapping.executor import ExecutorError, LocalExecutor, RayExecutor

    try:
        executor = (RayExecutor(num_cpus=max_workers, cpus_per_task=max(1, int(config.num_threads)))
                    if engine == "ray" else LocalExecutor(1 if engine == "serial" else max_workers))
    except ExecutorError as e:
        raise PartitionError(f"engine 'ray': {e}") from e
    with executor:
        return executor.map(functools.partial(train_cell, config=config), list(plans), desc="train cells",
                            unit="cell", progress=False)
