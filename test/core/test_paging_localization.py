"""A partitioned map localized under a memory budget of about one cell: it pages cells by the current view and
still localizes a flight that crosses the cells, with resident memory within the budget at every step.

The map is built the real way: a synthetic scene (``synthetic.generate_scene``: Gaussians on a true surface,
COLMAP model, training images, a query flight) -> ``mapping.build_map`` with a 2 × 2 partition grid (features,
landmarks, detector, MapWriter) -> ``MapStore`` with a budget -> the real ``Localizer``.
"""

import math

import cv2
import numpy as np
import pytest
import torch

from hi2gsloc_ros.core.geometry import pose_errors
from hi2gsloc_ros.core.localizer import Localizer, LocalizerConfig
from hi2gsloc_ros.core.map_store import MapStore
from hi2gsloc_ros.mapping.build_map import BuildConfig, build_map
from hi2gsloc_ros.synthetic.scene import SceneConfig, generate_scene

torch.set_num_threads(2)

# 120 m × 120 m at 40 m altitude, 320 × 240 px (GSD ≈ 0.16 m), ~20k Gaussians; queries fly between the
# training lines, so consecutive queries see different cells.
SCENE = dict(seed=7, area=120.0, altitude=40.0, width=320, height=240, num_train=16, num_query=8, spacing=0.8,
             buildings=True, progress=False, prior_noise_m=None, texture_resolution=0.2)
# Accuracy asked of every valid pose (the GSD is 0.16 m; the dense stage is sub-pixel on synthetic data).
MAX_TE_M, MAX_AE_DEG = 1.0, 1.0
MIN_VALID = 6  # of 8 queries


class CheckedStore(MapStore):
    """A MapStore that checks its resident bytes against the budget after every cell load."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.loads: list[int] = []
        self.max_resident = 0

    def load_cell(self, cell_id):
        cloud = super().load_cell(cell_id)
        self.loads.append(int(cell_id))
        resident = self.resident_bytes
        self.max_resident = max(self.max_resident, resident)
        assert resident <= self.budget_bytes, f"resident {resident} > budget {self.budget_bytes} after cell {cell_id}"
        return cloud


@pytest.fixture(scope="module")
def paged_map(tmp_path_factory):
    root = tmp_path_factory.mktemp("paging")
    info = generate_scene(SceneConfig(**SCENE), root / "scene")
    cfg = BuildConfig(colmap=info.paths["sparse"], images=info.paths["images"], out=root / "map",
                      gaussians=info.paths["ply"], fine_long_edge=320, num_landmarks=3000, detector_iterations=150,
                      partition_grid=(2, 2), eval_views=1, progress=False)
    build_map(cfg)
    return info, root / "map"


def test_partitioned_map_localizes_under_a_one_cell_budget(paged_map):
    info, map_dir = paged_map
    full = MapStore(map_dir)
    assert full.grid == (2, 2) and len(full.cell_ids) == 4
    cell_bytes = [full.load_cell(c).nbytes for c in full.cell_ids]
    budget = max(cell_bytes)  # about one cell: never two of them at once
    assert budget < sum(cell_bytes) / 2
    del full

    store = CheckedStore(map_dir, budget_bytes=budget)
    loc = Localizer(store, LocalizerConfig())
    camera = info.camera
    results, cells_per_query = [], []
    for name, T_gt, _ in info.queries:
        bgr = cv2.imread(str(info.paths["query_images"] / f"{name}.png"), cv2.IMREAD_COLOR)
        r = loc.localize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), camera)
        assert store.resident_bytes <= budget
        cells_per_query.append(tuple(store.cells_in_view(camera.pinhole(), T_gt)))
        te, ae = pose_errors(r.T_cam_world, T_gt) if r.T_cam_world is not None else (math.inf, math.inf)
        results.append((name, r.status, te, ae))
    # The flight crosses cells: the views need different cells and cells were evicted and reloaded.
    assert len(set(cells_per_query)) >= 2, cells_per_query
    assert len(set(store.loads)) == 4 and len(store.loads) > 4, store.loads
    assert store.max_resident <= budget
    valid = [(n, te, ae) for n, s, te, ae in results if s == "valid"]
    assert len(valid) >= MIN_VALID, results
    bad = [(n, te, ae) for n, te, ae in valid if not (te <= MAX_TE_M and ae <= MAX_AE_DEG)]
    assert not bad, f"valid poses beyond {MAX_TE_M} m / {MAX_AE_DEG}°: {bad} (all: {results})"
    med_te = float(np.median([te for _, te, _ in valid]))
    assert med_te < 0.5, results
