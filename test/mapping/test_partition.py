import importlib.util
from pathlib import Path

import numpy as np
import pytest

from hi2gsloc_ros.formats.colmap import ColmapImage, ColmapModel, Point3D
from hi2gsloc_ros.geometry.camera import CameraModel, PinholeCamera
from hi2gsloc_ros.geometry.poses import look_at, qvec_tvec_from_pose
from hi2gsloc_ros.map.gaussians import GaussianCloud
from hi2gsloc_ros.mapping.partition import (
    PartitionError,
    box_coverage,
    merge_cells,
    owner_of,
    plan_partition,
    split_equal_counts,
    subset_model,
)

CAM = CameraModel("PINHOLE", 200, 200, [100.0, 100.0, 100.0, 100.0])


def nadir(x, y, z=50.0):
    return look_at(np.array([x, y, z]), np.array([x, y, 0.0]), up=np.array([0.0, 1.0, 0.0]))


def grid_model(nx=6, ny=4, spacing=10.0, points_per_axis=30, seed=0, extra_poses=()):
    """Nadir cameras on an nx × ny grid (jittered so no two share a coordinate) over a flat point field.

    Each camera observes the points below it (within 8 m); extra_poses are appended as further images."""
    rng = np.random.default_rng(seed)
    poses = []
    for i in range(nx):
        for j in range(ny):
            poses.append(nadir(i * spacing + rng.uniform(-1, 1), j * spacing + rng.uniform(-1, 1)))
    poses += list(extra_poses)
    xs = np.linspace(-5, (nx - 1) * spacing + 5, points_per_axis)
    ys = np.linspace(-5, (ny - 1) * spacing + 5, points_per_axis)
    P = np.array([[x, y, rng.uniform(-0.5, 0.5)] for x in xs for y in ys])
    images, tracks = {}, {pid: [] for pid in range(1, len(P) + 1)}
    for k, T in enumerate(poses, start=1):
        c = -T[:3, :3].T @ T[:3, 3]
        near = np.flatnonzero(np.linalg.norm(P[:, :2] - c[:2], axis=1) < 8.0)
        pc = P[near] @ T[:3, :3].T + T[:3, 3]
        uv = pc[:, :2] / pc[:, 2:] * 100.0 + 100.0
        q, t = qvec_tvec_from_pose(T)
        images[k] = ColmapImage(k, q, t, 1, f"img_{k:03d}.png", uv, near + 1)
        for idx, pid in enumerate(near + 1):
            tracks[int(pid)].append((k, idx))
    points = {}
    for pid, tr in tracks.items():
        tr = np.array(tr, dtype=np.int64).reshape(-1, 2)
        points[pid] = Point3D(pid, P[pid - 1], [100, 100, 100], 0.5, tr[:, 0], tr[:, 1])
    return ColmapModel({1: CAM}, images, points)


# --- splitting --------------------------------------------------------------------------------------------
def test_split_equal_counts_midpoints_and_open_ends():
    b = split_equal_counts(np.array([5.0, 1.0, 3.0, 7.0, 2.0, 9.0]), 3)
    np.testing.assert_allclose(b, [-np.inf, 2.5, 6.0, np.inf])  # sorted 1 2 | 3 5 | 7 9
    with pytest.raises(PartitionError, match="cannot split 2 cameras into 3"):
        split_equal_counts(np.array([1.0, 2.0]), 3)
    # Ties (a grid flight): the cut moves to the nearest change of value.
    np.testing.assert_allclose(split_equal_counts(np.array([0.0, 0, 0, 1, 1, 1, 2, 2, 2]), 2), [-np.inf, 0.5, np.inf])
    np.testing.assert_allclose(split_equal_counts(np.array([0.0, 0, 0, 1, 1, 1, 2, 2, 2]), 3),
                               [-np.inf, 0.5, 1.5, np.inf])
    with pytest.raises(PartitionError, match="too many share the same coordinate"):
        split_equal_counts(np.array([1.0, 2.0, 2.0, 2.0]), 3)


def test_plan_equal_counts_x_then_y():
    model = grid_model(nx=6, ny=4)  # 24 cameras
    plans = plan_partition(model, (2, 3), visibility_threshold=None)  # no visibility additions
    assert [p.id for p in plans] == list(range(6))
    assert [p.index for p in plans] == [(i, j) for i in range(2) for j in range(3)]
    centres = np.array([im.center for im in model.images.values()])
    ids = np.array(list(model.images))
    owner = owner_of(centres[:, :2], plans)
    assert np.all(np.bincount(owner, minlength=6) == 4)  # 24 cameras / 6 cells, each centre owned once
    # x strips first: every camera of strip 0 is west of every camera of strip 1.
    strip = np.array([plans[o].index[0] for o in owner])
    assert centres[strip == 0, 0].max() < centres[strip == 1, 0].min()
    for p in plans:
        own = ids[owner == p.id]
        assert set(own.tolist()) <= set(p.camera_ids)  # a cell trains at least on the cameras it owns
        assert np.all(p.box_min <= p.box_max)
    # Outer sides of the owned rectangles are open, inner ones shared: they tile the plane.
    assert plans[0].own_min[0] == -np.inf and plans[-1].own_max[0] == np.inf
    assert plans[0].own_max[0] == plans[3].own_min[0]


def test_growth_20_percent_and_position_based_selection():
    model = grid_model(nx=6, ny=4)
    plans = plan_partition(model, (2, 2), growth=0.2, visibility_threshold=None)
    xyz = model.points_xyz()
    pid = np.array(list(model.points3D))
    centres = np.array([im.center for im in model.images.values()])
    ids = np.array(list(model.images))
    for p in plans:
        size = p.box_max[:2] - p.box_min[:2]
        np.testing.assert_allclose(p.grown_min[:2], p.box_min[:2] - 0.2 * size)
        np.testing.assert_allclose(p.grown_max[:2], p.box_max[:2] + 0.2 * size)
        assert p.grown_min[2] == p.box_min[2] and p.grown_max[2] == p.box_max[2]
        inside = lambda a: np.all((a[:, :2] >= p.grown_min[:2]) & (a[:, :2] <= p.grown_max[:2]), axis=1)  # noqa
        assert set(p.camera_ids) == set(ids[inside(centres)].tolist())
        assert set(p.point_ids) == set(pid[inside(xyz)].tolist())
        # The grown box really reaches into the neighbours: more cameras than the 6 the cell owns.
        assert len(p.camera_ids) > 6


# --- visibility-based camera selection ---------------------------------------------------------------------
def test_box_coverage_hand_made_camera():
    cam = PinholeCamera(100.0, 100.0, 100.0, 100.0, 200, 200)  # 90° field of view
    T = nadir(0.0, 0.0, 10.0)  # sees the ground z = 0 over x, y in [-10, 10]
    assert box_coverage(cam, T, [-10, -10, 0], [10, 10, 0]) == pytest.approx(1.0, abs=1e-4)
    assert box_coverage(cam, T, [0, -10, 0], [10, 10, 0]) == pytest.approx(0.5, abs=1e-4)
    assert box_coverage(cam, T, [5, -10, 0], [10, 10, 0]) == pytest.approx(0.25, abs=1e-4)
    assert box_coverage(cam, T, [-100, -100, -1], [100, 100, 0]) == pytest.approx(1.0, abs=1e-4)  # clipped
    assert box_coverage(cam, T, [20, 20, 0], [30, 30, 0]) == 0.0  # beside the view
    assert box_coverage(cam, T, [-5, -5, 20], [5, 5, 30]) == 0.0  # behind the camera
    # A box straddling the camera plane: clipped by the near plane, the part in front fills the view.
    assert box_coverage(cam, T, [-50, -50, -5], [50, 50, 50]) == pytest.approx(1.0, abs=1e-4)


def test_visibility_rule_adds_outside_cameras_that_see_the_cell():
    # Two cameras east of the western cell's grown box: one oblique, looking back west at it; one at the same
    # place looking east and up, away from it.
    looking = look_at(np.array([45.0, 15.0, 30.0]), np.array([8.0, 15.0, 0.0]), up=np.array([0.0, 0.0, 1.0]))
    away = look_at(np.array([45.0, 15.0, 30.0]), np.array([145.0, 15.0, 60.0]), up=np.array([0.0, 0.0, 1.0]))
    model = grid_model(nx=6, ny=4, extra_poses=[looking, away])
    n = len(model.images)
    look_id, away_id = n - 1, n
    plans = plan_partition(model, (2, 1), growth=0.2, visibility_threshold=0.25)
    west = plans[0]
    cov = box_coverage(CAM.pinhole(), model.images[look_id].T_cam_world, west.grown_min, west.grown_max)
    assert cov >= 0.25
    assert not west.owns(model.images[look_id].center[None])[0] and model.images[look_id].center[0] > west.grown_max[0]
    assert look_id in west.added_camera_ids and look_id in west.camera_ids
    assert away_id not in west.camera_ids
    # The added camera brings its observed points (coverage-based point selection).
    seen = model.images[look_id].point3D_ids
    assert set(seen[seen >= 0].tolist()) <= set(west.point_ids)
    # A stricter threshold than its coverage leaves it out.
    strict = plan_partition(model, (2, 1), growth=0.2, visibility_threshold=min(cov + 0.05, 1.0))
    assert look_id not in strict[0].added_camera_ids


# --- merge ----------------------------------------------------------------------------------------------------
def _cloud(xyz):
    n = len(xyz)
    return GaussianCloud(means=xyz, quats=np.tile([1.0, 0, 0, 0], (n, 1)), log_scales=np.zeros((n, 3)),
                         opacity_logits=np.arange(n, dtype=np.float32), sh=np.zeros((n, 1, 3)))


def test_merge_is_seamless_no_duplicates_no_gaps():
    model = grid_model(nx=6, ny=4)
    plans = plan_partition(model, (3, 2))
    rng = np.random.default_rng(3)
    # "Trained" cells: every cell has every Gaussian of its grown box — overlaps between neighbours — plus
    # Gaussians beyond the scene (densification can push them out); ids ride along in opacity_logits.
    xyz = np.c_[rng.uniform(-40, 90, (5000, 2)), rng.normal(0, 1, 5000)]
    full = _cloud(xyz)
    cells = []
    for p in plans:
        lo, hi = p.grown_min[:2], p.grown_max[:2]
        outer_lo = np.where(np.isinf(p.own_min), -np.inf, lo)  # outer cells also trained what lies beyond
        outer_hi = np.where(np.isinf(p.own_max), np.inf, hi)
        m = np.all((xyz[:, :2] >= outer_lo) & (xyz[:, :2] <= outer_hi), axis=1)
        cells.append(full.subset(m))
    assert sum(len(c) for c in cells) > len(full)  # overlapping before the merge
    merged = merge_cells(cells, plans)
    ids = np.concatenate([c.opacity_logits for c in merged]).astype(np.int64)
    assert len(ids) == len(np.unique(ids)) == len(full)  # each Gaussian exactly once
    # And each kept Gaussian sits in the cell that owns its ground position.
    for p, c in zip(plans, merged):
        assert np.all(owner_of(c.means[:, :2], plans) == p.id)
    with pytest.raises(PartitionError, match="2 clouds for 6 cell plans"):
        merge_cells(cells[:2], plans)


def test_every_ground_point_owned_exactly_once():
    plans = plan_partition(grid_model(nx=6, ny=4), (2, 3))
    xs, ys = np.meshgrid(np.linspace(-1e4, 1e4, 201), np.linspace(-1e4, 1e4, 201))
    xy = np.c_[xs.ravel(), ys.ravel()]
    # include points exactly on the inner boundaries
    xy = np.r_[xy, [[p.own_min[0], p.own_min[1]] for p in plans if np.all(np.isfinite(p.own_min))]]
    counts = sum(p.owns(xy).astype(int) for p in plans)
    assert np.all(counts == 1)


# --- model subsets ---------------------------------------------------------------------------------------------
def test_subset_model_drops_observations_of_removed_images():
    model = grid_model(nx=3, ny=2)
    keep = [1, 2, 3, 4]
    sub = subset_model(model, keep)
    assert list(sub.images) == keep
    for p in sub.points3D.values():
        assert set(p.image_ids.tolist()) <= set(keep) and len(p.image_ids) > 0
    for iid in keep:
        ids = sub.images[iid].point3D_ids
        assert np.all((ids == -1) | np.isin(ids, list(sub.points3D)))
        assert len(ids) == len(model.images[iid].point3D_ids)  # POINT2D_IDX stays valid
    # Points seen only by removed images are gone.
    only_removed = [pid for pid, p in model.points3D.items() if not set(p.image_ids.tolist()) & set(keep)]
    assert only_removed and not set(only_removed) & set(sub.points3D)
    with pytest.raises(PartitionError, match="not in the model"):
        subset_model(model, [1, 99])


def test_plan_errors():
    model = grid_model(nx=2, ny=2)
    with pytest.raises(PartitionError, match="needs at least 9 cameras"):
        plan_partition(model, (3, 3))
    with pytest.raises(PartitionError, match="grid must be two positive"):
        plan_partition(model, (0, 2))
    with pytest.raises(PartitionError, match="without images"):
        plan_partition(ColmapModel({1: CAM}, {}, model.points3D), (1, 1))


# --- training cells in worker processes ------------------------------------------------------------------------
def test_train_partitioned_in_worker_processes_and_merge(tmp_path):
    from hi2gsloc_ros.map.gaussians import read_ply
    from hi2gsloc_ros.mapping.partition import CellTrainConfig, train_partitioned
    from hi2gsloc_ros.mapping.train_gaussians import TrainConfig

    from .test_train_gaussians import write_training_scene

    model = write_training_scene(tmp_path / "scene")
    plans = plan_partition(model, (2, 1))
    cfg = CellTrainConfig(sparse_dir=str(tmp_path / "scene" / "sparse"), image_dir=str(tmp_path / "scene" / "images"),
                          out_dir=str(tmp_path / "cells"),
                          train=TrainConfig(iterations=3, long_edge=32, densify_from=10 ** 6, progress=False),
                          num_threads=1)
    paths = train_partitioned(plans, cfg, max_workers=2, engine="process")
    assert [Path(p).name for p in paths] == ["cell_000.ply", "cell_001.ply"]
    clouds = [read_ply(p) for p in paths]
    for p, c in zip(plans, clouds):
        assert len(c) == len(p.point_ids)  # initialised from the cell's own points (no densification here)
    merged = merge_cells(clouds, plans)
    total = GaussianCloud.concat(merged)
    assert np.all(np.isfinite(total.means)) and len(total) <= sum(len(c) for c in clouds)
    for p, c in zip(plans, merged):
        assert np.all(owner_of(c.means[:, :2], plans) == p.id)
    # A finished cell is not trained again.
    mtimes = [Path(p).stat().st_mtime_ns for p in paths]
    assert train_partitioned(plans, cfg, max_workers=1, engine="serial") == paths
    assert [Path(p).stat().st_mtime_ns for p in paths] == mtimes


def test_train_partitioned_engine_errors(tmp_path):
    from hi2gsloc_ros.mapping.partition import CellTrainConfig, train_partitioned

    cfg = CellTrainConfig(sparse_dir=".", image_dir=".", out_dir=str(tmp_path))
    with pytest.raises(PartitionError, match="engine must be one of"):
        train_partitioned([], cfg, engine="dask")
    with pytest.raises(PartitionError, match="max_workers must be >= 1"):
        train_partitioned([], cfg, max_workers=0)


@pytest.mark.skipif(importlib.util.find_spec("ray") is not None,
                    reason="ray is installed: the error for a missing ray cannot be made here")
def test_train_partitioned_ray_engine_without_ray_names_the_package(tmp_path):
    # ray is optional (not in requirements-dev.txt): without it the "ray" engine must say what is missing
    from hi2gsloc_ros.mapping.partition import CellTrainConfig, train_partitioned

    cfg = CellTrainConfig(sparse_dir=".", image_dir=".", out_dir=str(tmp_path))
    with pytest.raises(PartitionError, match="needs the ray package"):
        train_partitioned([], cfg, engine="ray")
