"""A partitioned map localized under a memory budget of about one cell: the store pages cells by the current view
and the real Localizer still localizes a flight that crosses the cells, with resident memory within the budget at
every step.

The map: ``tiny_scene``'s feature Gaussians (64 m × 64 m terrain, a 3 × 3 grid of training views at 40 m),
partitioned with ``mapping.partition`` (VastGaussian plan over the training cameras, 3 × 2 cells; each cell keeps
the Gaussians of its owned rectangle, so the cells tile the map without duplicates) and written cell by cell with
the real
``MapWriter``; landmarks point into their cell's rows. Queries are rendered along a diagonal flight line from the
south-west to the north-east corner, so the first and the last views need different cells (each needs a
cell the other does not).

(A full ``build_map`` of a ``generate_scene`` scene would exercise more code, but takes ~8 minutes on the shared
2-core CI machine; the paging behaviour under test is the same.)
"""

import math

import numpy as np
import pytest
import torch

from hi2gsloc_ros.formats.colmap import ColmapImage, ColmapModel, Point3D
from hi2gsloc_ros.geometry.camera import CameraModel
from hi2gsloc_ros.geometry.poses import pose_errors, qvec_tvec_from_pose
from hi2gsloc_ros.localize.pipeline import Localizer, LocalizerConfig
from hi2gsloc_ros.map.store import Landmarks, MapStore, MapWriter
from hi2gsloc_ros.mapping.partition import merge_cells, owner_of, plan_partition

from .tiny_scene import ALTITUDE, GSD, TRAIN_CAM, build_tiny_map, render_rgb, view_pose

torch.set_num_threads(2)

# Accuracy asked of every valid pose: 5 GSD (0.77 m) and 1.5° — the tiny map's own localization accuracy on such
# views is 0.3–0.6 m / 0.4–0.9° (measured); and the paged map must give the same poses as the same map without
# partition or budget, to within half a GSD (0.08 m) and 0.1°.
MAX_TE_M, MAX_AE_DEG = 5.0 * GSD, 1.5
SAME_TE_M, SAME_AE_DEG = 0.5 * GSD, 0.1
# South-west to north-east at the training altitude and near the training yaw (the tiny map's views are all
# within ±5° of north; XFeat is not rotation invariant). At (±22, ±22) the 49 m × 37 m footprint (+ the
# store's 32 px margin) stays clear of the far strip, so the first and the last view need different cells.
FLIGHT = ((-22.0, -22.0), (0.0, 0.0), (22.0, 22.0))
MIN_VALID = 2


class CheckedStore(MapStore):
    """A MapStore that checks its resident bytes against the budget after every cell load."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.loads: list[int] = []
        self.max_resident = 0

    def _load(self, cell_id):  # every cell load goes through it (load_cell and gaussians_for_view)
        cell = super()._load(cell_id)
        self.loads.append(int(cell_id))
        resident = self.resident_bytes
        self.max_resident = max(self.max_resident, resident)
        assert resident <= self.budget_bytes, f"resident {resident} > budget {self.budget_bytes} after cell {cell_id}"
        return cell


def camera_model_of(poses) -> ColmapModel:
    """A COLMAP model of the training views (no 2D observations) and a few points, for plan_partition."""
    images = {}
    for k, T in enumerate(poses, start=1):
        q, t = qvec_tvec_from_pose(T)
        images[k] = ColmapImage(k, q, t, 1, f"train_{k:02d}.png")
    pts = {k: Point3D(k, [x, y, 0.0], [128, 128, 128], 0.5) for k, (x, y) in
           enumerate([(-32, -32), (32, 32), (-32, 32), (32, -32), (0, 0)], start=1)}
    return ColmapModel({1: CameraModel.from_pinhole(TRAIN_CAM)}, images, pts)


def write_partitioned_map(tiny, out_dir, grid=(3, 2)):
    """``tiny``'s single-cell map re-written as a VastGaussian partition of ``grid`` cells (each keeps the
    Gaussians of its owned rectangle, landmarks re-pointed into their cell's rows) -> the map directory."""
    single = MapStore(tiny.map_dir)
    lm = single.landmarks()
    plans = plan_partition(camera_model_of(tiny.train_poses), grid)
    cloud = tiny.cloud
    cells = merge_cells([cloud] * len(plans), plans)  # each cell keeps its owned rectangle
    owner = owner_of(cloud.means[:, :2], plans)
    row = np.zeros(len(cloud), np.int64)
    for p in plans:
        idx = np.flatnonzero(owner == p.id)
        row[idx] = np.arange(idx.size)
    gid = np.asarray(lm.gaussian_ids)  # rows of the single-cell map = indices into tiny.cloud
    landmarks = Landmarks(lm.positions, lm.features, row[gid], owner[gid], lm.scores)
    with MapWriter(out_dir) as w:
        for p, c in zip(plans, cells):
            w.add_cell(c, p.box_min, p.box_max)
        w.set_landmarks(landmarks)
        w.finalize(single.extractor_info, [TRAIN_CAM], built_by={"tool": "test_paging_localization"},
                   grid=list(grid))
    return out_dir


@pytest.fixture(scope="module")
def paged_map(tmp_path_factory):
    root = tmp_path_factory.mktemp("paging")
    tiny = build_tiny_map(root / "single")
    return tiny, write_partitioned_map(tiny, root / "map")


def test_partitioned_map_localizes_under_a_one_cell_budget(paged_map):
    tiny, map_dir = paged_map
    full = MapStore(map_dir)
    assert full.grid == (3, 2) and len(full.cell_ids) == 6
    cell_bytes = []
    for c in full.cell_ids:  # what each cell adds to the resident bytes the budget counts (arrays and ViewIndex)
        before = full.resident_bytes
        full.load_cell(c)
        cell_bytes.append(full.resident_bytes - before)
    assert sum(len(full.load_cell(c)) for c in full.cell_ids) == len(tiny.cloud)  # seamless: no dups, no gaps
    budget = int(1.05 * max(cell_bytes))  # about one cell (the largest); the whole map is ~6 cells
    assert budget < sum(cell_bytes) / 3
    del full

    store = CheckedStore(map_dir, budget_bytes=budget)
    loc = Localizer(store, LocalizerConfig())
    reference = Localizer(MapStore(tiny.map_dir), LocalizerConfig())  # the same Gaussians, one cell, no budget
    rng = np.random.default_rng(4)
    results, cells_per_query = [], []
    for k, (x, y) in enumerate(FLIGHT):
        T_gt = view_pose(x, y, ALTITUDE, yaw_deg=rng.uniform(-2, 2), tilt=rng.uniform(-1, 1, 2))
        img = render_rgb(tiny.cloud, TRAIN_CAM, T_gt)
        r = loc.localize(img, TRAIN_CAM)
        assert store.resident_bytes <= budget
        cells_per_query.append(tuple(store.cells_in_view(TRAIN_CAM, T_gt)))
        te, ae = pose_errors(r.T_cam_world, T_gt) if r.T_cam_world is not None else (math.inf, math.inf)
        results.append((k, r.status, round(te, 3), round(ae, 3)))
        ref = reference.localize(img, TRAIN_CAM)
        assert ref.status == r.status, (k, ref.status, r.status)
        if r.T_cam_world is not None:
            d_te, d_ae = pose_errors(r.T_cam_world, ref.T_cam_world)
            assert d_te <= SAME_TE_M and d_ae <= SAME_AE_DEG, (k, d_te, d_ae)
    # The flight crosses cells: different views need different cells, and cells were evicted and reloaded.
    first, last = set(cells_per_query[0]), set(cells_per_query[-1])
    assert first - last and last - first, (cells_per_query, results)
    assert len(set(store.loads)) == 6 and len(store.loads) > 6, store.loads
    assert store.max_resident <= budget
    valid = [(k, te, ae) for k, s, te, ae in results if s == "valid"]
    assert len(valid) >= MIN_VALID, results
    bad = [(k, te, ae) for k, te, ae in valid if not (te <= MAX_TE_M and ae <= MAX_AE_DEG)]
    assert not bad, f"valid poses beyond {MAX_TE_M:.3f} m / {MAX_AE_DEG}°: {bad} (all: {results})"
