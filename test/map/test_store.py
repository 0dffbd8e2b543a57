import threading

import numpy as np
import pytest
import torch
import yaml

from hi2gsloc_ros.geometry.camera import CameraModel, PinholeCamera
from hi2gsloc_ros.geometry.poses import look_at
from hi2gsloc_ros.map.gaussians import GaussianCloud, read_ply
from hi2gsloc_ros.map.store import (
    Landmarks,
    MapBudgetWarning,
    MapError,
    MapStore,
    MapWriter,
)
from hi2gsloc_ros.render.rasterizer import render_cloud

D = 8
CELL = 10.0  # 2 x 2 grid of 10 m cells over [0, 20] x [0, 20], ground z in [0, 1]
CAM = PinholeCamera(100.0, 100.0, 50.0, 50.0, 100, 100)
EXTRACTOR = {"name": "xfeat", "dim": D, "input_width": 100, "input_height": 100, "coarse_stride": 8}


def cell_cloud(ix, iy, n=40, seed=0):
    rng = np.random.default_rng(seed)
    lo = np.array([ix * CELL, iy * CELL, 0.0])
    means = lo + rng.uniform([0.5, 0.5, 0], [CELL - 0.5, CELL - 0.5, 1.0], size=(n, 3))
    return GaussianCloud(
        means=means,
        quats=rng.normal(size=(n, 4)),
        log_scales=rng.normal(size=(n, 3)) - 2,
        opacity_logits=rng.normal(size=n),
        sh=rng.normal(size=(n, 4, 3)),
        features=rng.normal(size=(n, D)).astype(np.float32),
    )


def build_map(out, overwrite=False, geo=None):
    clouds = {}
    with MapWriter(out, overwrite=overwrite) as w:
        for ix in range(2):
            for iy in range(2):
                cloud = cell_cloud(ix, iy, seed=10 * ix + iy)
                cid = w.add_cell(cloud, [ix * CELL, iy * CELL, 0.0], [(ix + 1) * CELL, (iy + 1) * CELL, 1.0])
                clouds[cid] = cloud
        lm = Landmarks(
            positions=clouds[1].means[:5],
            features=clouds[1].features[:5],
            gaussian_ids=np.arange(5),
            cell_ids=np.full(5, 1),
            scores=np.linspace(1, 0, 5),
        )
        w.set_landmarks(lm)
        w.set_detector({"conv.weight": torch.arange(12.0).reshape(3, 4), "conv.bias": torch.zeros(3)},
                       {"iterations": 100, "arch": "lgd-v1"})
        path = w.finalize(EXTRACTOR, [CAM], frame={"geo_origin": geo}, built_by={"tool": "test"},
                          extra={"note": "four cells"}, grid=[2, 2])
    return path, clouds, lm


def cell_bytes(path, cell_id=0):
    """What one cell counts against the budget once loaded (its arrays and its ViewIndex)."""
    store = MapStore(path)
    store.load_cell(cell_id)
    return store.resident_bytes


@pytest.fixture
def map_dir(tmp_path):
    path, clouds, lm = build_map(tmp_path / "map", geo={"latitude": 47.1, "longitude": 8.5, "altitude": 420.0})
    return path, clouds, lm


def test_write_and_reopen(map_dir):
    path, clouds, lm = map_dir
    store = MapStore(path)
    assert store.cell_ids == [0, 1, 2, 3] and store.grid == (2, 2)
    assert store.training_camera == CAM
    assert store.extractor_info == EXTRACTOR
    assert store.geo_origin == {"latitude": 47.1, "longitude": 8.5, "altitude": 420.0}
    assert store.frame["convention"] == "ENU" and store.frame["name"] == "map"
    assert store.num_gaussians == 160
    m = store.manifest
    assert m["format_version"] == 1 and m["built_by"] == {"tool": "test"} and m["extra"] == {"note": "four cells"}
    assert m["partition"]["cells"][3]["ply"]["file"] == "cells/cell_003.ply"
    assert m["detector"]["iterations"] == 100 and store.detector_info == {"iterations": 100, "arch": "lgd-v1"}
    for cid, cloud in clouds.items():
        got = store.load_cell(cid)
        for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
            np.testing.assert_array_equal(getattr(got, name), getattr(cloud, name), err_msg=name)
    # The cell PLY alone is a plain Inria file a 3DGS viewer opens (features live in the .npy next to it).
    plain = read_ply(path / "cells" / "cell_000.ply")
    assert plain.features is None and len(plain) == 40
    summary = store.summary()
    assert summary["num_cells"] == 4 and summary["num_landmarks"] == 5 and summary["has_detector"]
    # No temporary folders left next to the map.
    assert [p.name for p in path.parent.iterdir()] == ["map"]


def test_half_precision_features(map_dir):
    path, clouds, _ = map_dir
    store = MapStore(path)
    got = store.load_cell(2)
    assert got.features.dtype == np.float16 and got.features.shape == (40, D)
    np.testing.assert_array_equal(got.features, clouds[2].features.astype(np.float16))
    np.testing.assert_allclose(got.features.astype(np.float32), clouds[2].features, rtol=1e-3, atol=1e-4)
    assert (path / "cells" / "cell_002_features.npy").stat().st_size < 40 * D * 2 + 200
    with pytest.raises(ValueError):
        got.means[0, 0] = 1.0  # cached arrays are shared between callers, so they are read-only


def test_landmarks_and_detector(map_dir):
    path, _, lm = map_dir
    store = MapStore(path)
    got = store.landmarks()
    assert got is store.landmarks()  # cached
    np.testing.assert_array_equal(got.positions, lm.positions)
    np.testing.assert_array_equal(got.features, lm.features)
    assert got.features.dtype == np.float16 and got.cell_ids.tolist() == [1] * 5
    np.testing.assert_allclose(got.scores, np.linspace(1, 0, 5), atol=1e-7)
    state = store.detector_state()
    assert torch.equal(state["conv.weight"], torch.arange(12.0).reshape(3, 4))
    assert set(state) == {"conv.weight", "conv.bias"}


def test_lru_eviction_under_budget(map_dir):
    path, _, _ = map_dir
    one = cell_bytes(path)
    store = MapStore(path, budget_bytes=int(2.5 * one))
    for cid in (0, 1, 2):
        store.load_cell(cid)
        assert store.resident_bytes <= store.budget_bytes
    assert store.loaded_cell_ids == [1, 2]  # 0 was least recently used
    store.load_cell(1)  # hit: 1 becomes most recent
    store.load_cell(3)
    assert store.loaded_cell_ids == [1, 3]
    assert store.resident_bytes == 2 * one <= store.budget_bytes
    for cid in [0, 1, 2, 3] * 3:  # iterating over all cells never exceeds the budget
        store.load_cell(cid)
        assert store.resident_bytes <= store.budget_bytes


def test_freed_heap_is_released_after_an_eviction_before_the_next_read(map_dir, monkeypatch):
    """An evicted cell's arrays live in glibc's heap; the store hands the freed pages back (malloc_trim) once
    after evictions, before it reads the next cell, and not on reads that evicted nothing."""
    import hi2gsloc_ros.map.store as store_module

    path, _, _ = map_dir
    one = cell_bytes(path)
    calls = []
    monkeypatch.setattr(store_module, "release_freed_heap", lambda: calls.append(1))
    store = MapStore(path, budget_bytes=int(2.5 * one))
    store.load_cell(0), store.load_cell(1)
    assert calls == []  # two cells fit: nothing evicted
    store.load_cell(2)  # evicts 0 before reading 2
    assert len(calls) == 1 and store.loaded_cell_ids == [1, 2]
    store.load_cell(2)  # a hit reads nothing
    assert len(calls) == 1
    store.load_cell(0)
    assert len(calls) == 2


def test_release_freed_heap_runs_here():
    from hi2gsloc_ros.map.store import release_freed_heap

    release_freed_heap()  # glibc's malloc_trim on this machine, a no-op where there is none; must never raise


def test_cell_larger_than_budget_loads_alone(map_dir):
    path, _, _ = map_dir
    store = MapStore(path, budget_bytes=100)
    with pytest.warns(MapBudgetWarning, match=r"cell 0 needs \d+ bytes, more than the budget of 100"):
        store.load_cell(0)
    with pytest.warns(MapBudgetWarning):
        store.load_cell(1)
    assert store.loaded_cell_ids == [1]


def test_concurrent_loads_respect_budget(map_dir):
    path, _, _ = map_dir
    one = cell_bytes(path)
    store = MapStore(path, budget_bytes=2 * one)
    errors, over = [], []

    def worker(seed):
        rng = np.random.default_rng(seed)
        try:
            for cid in rng.integers(0, 4, 20):
                assert len(store.load_cell(int(cid))) == 40
                if store.resident_bytes > store.budget_bytes:
                    over.append(store.resident_bytes)
        except Exception as e:  # collected: exceptions in threads would otherwise be lost
            errors.append(e)

    threads = [threading.Thread(target=worker, args=(s,)) for s in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and over == []


def nadir(x, y, h):
    return look_at([x, y, h], [x, y, 0.0], up=[0, 1, 0])


@pytest.mark.parametrize(
    "pose, expected",
    [
        (nadir(5, 5, 4), [0]),  # footprint [1.7, 8.3]^2 incl. margin: inside cell (0, 0)
        (nadir(15, 5, 4), [2]),
        (nadir(5, 15, 4), [1]),
        (nadir(5, 10, 4), [0, 1]),  # over the border between two cells
        (nadir(10, 10, 4), [0, 1, 2, 3]),  # over the common corner
        (nadir(5, 5, 60), [0, 1, 2, 3]),  # high: sees everything
        (nadir(50, 50, 4), []),  # far away
        (look_at([5, 5, 4], [5, 5, 10], up=[0, 1, 0]), []),  # looking at the sky
    ],
)
def test_cells_in_view_nadir(map_dir, pose, expected):
    store = MapStore(map_dir[0])
    assert store.cells_in_view(CAM, pose) == expected


def test_cells_in_view_max_distance_and_camera_model(map_dir):
    store = MapStore(map_dir[0])
    pose = nadir(5, 5, 20)  # box tops at z = 1: cell 0 is 19 m away, cells 1 and 2 19.65 m, cell 3 20.27 m
    assert store.cells_in_view(CAM, pose) == [0, 1, 2, 3]
    assert store.cells_in_view(CAM, pose, max_distance=19.3) == [0]
    assert store.cells_in_view(CAM, pose, max_distance=19.9) == [0, 1, 2]
    distorted = CameraModel("SIMPLE_RADIAL", 100, 100, [100.0, 50.0, 50.0, -0.05])
    assert store.cells_in_view(distorted, nadir(5, 5, 4)) == [0]


def test_cells_in_view_never_misses_a_visible_gaussian(map_dir):
    path, clouds, _ = map_dir
    store = MapStore(path)
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(200):
        eye = rng.uniform([-10, -10, 2], [30, 30, 15])
        target = np.append(rng.uniform(-5, 25, 2), 0.0)
        oblique = abs(eye[0] - target[0]) + abs(eye[1] - target[1]) > 1e-3
        pose = look_at(eye, target, up=[0, 1, 0]) if oblique else nadir(*eye)
        view = set(store.cells_in_view(CAM, pose, margin_px=0.0))
        for cid, cloud in clouds.items():
            pc = cloud.means @ pose[:3, :3].T + pose[:3, 3]
            z = pc[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = CAM.fx * pc[:, 0] / z + CAM.cx
                v = CAM.fy * pc[:, 1] / z + CAM.cy
            seen = (z > 0) & (u >= 0) & (u < CAM.width) & (v >= 0) & (v < CAM.height)
            if seen.any():
                checked += 1
                assert cid in view, (eye, target, cid)
    assert checked > 50  # the random poses did see plenty of cells


def test_cells_near(map_dir):
    store = MapStore(map_dir[0])
    assert store.cells_near([5, 5, 0.5], 1.0) == [0]
    assert store.cells_near([5, 5], 6.0) == [0, 1, 2]  # horizontal distance; cell 3's corner is 7.07 m away
    assert store.cells_near([10, 10, 0.5], 0.0) == [0, 1, 2, 3]
    assert store.cells_near([5, 5, 100], 1.0) == []
    with pytest.raises(MapError, match=r"position must be 2 or 3 finite numbers"):
        store.cells_near([1, 2, 3, 4], 1.0)


def test_gaussians_for_view(map_dir):
    path, clouds, _ = map_dir
    store = MapStore(path)
    T = nadir(5, 10, 4)
    whole = store.gaussians_for_view(CAM, T, crop=False)
    assert len(whole) == 80 and whole.features.dtype == np.float16
    np.testing.assert_array_equal(whole.means, np.concatenate([clouds[0].means, clouds[1].means]))
    assert len(store.gaussians_for_view(CAM, T)) == 80  # whole cells by default
    g = store.gaussians_for_view(CAM, T, crop=True)  # cropped to what can touch the view: a subset, in order
    assert 0 < len(g) < 80
    assert len(MapStore(path, crop_views=True).gaussians_for_view(CAM, T)) == len(g)
    rows = [int(np.flatnonzero((whole.means == m).all(axis=1))[0]) for m in g.means]
    assert rows == sorted(rows)
    np.testing.assert_array_equal(g.features, whole.features[rows])
    empty = store.gaussians_for_view(CAM, nadir(50, 50, 4))
    assert len(empty) == 0 and empty.feature_dim == D and empty.sh_degree == 1


def test_cropped_view_renders_like_the_whole_cells(map_dir):
    """The crop keeps every Gaussian that reaches a pixel: rendering it gives the render of the whole cells."""
    path, _, _ = map_dir
    store = MapStore(path)
    rng = np.random.default_rng(3)
    cropped_any = 0
    for _ in range(25):
        eye = rng.uniform([0, 0, 2], [20, 20, 8])
        target = np.append(eye[:2] + rng.uniform(-4, 4, 2), 0.0)
        T = look_at(eye, target, up=[0, 1, 0])
        whole = store.gaussians_for_view(CAM, T, crop=False)
        crop = store.gaussians_for_view(CAM, T, crop=True)
        if len(whole) == 0:
            continue
        cropped_any += len(crop) < len(whole)
        a = render_cloud(whole, CAM, T, with_rgb=True, with_features=True, backend="numba")
        b = render_cloud(crop, CAM, T, with_rgb=True, with_features=True, backend="numba")
        for name in ("rgb", "features", "depth", "alpha"):
            np.testing.assert_allclose(getattr(b, name).numpy(), getattr(a, name).numpy(), atol=1e-5, err_msg=name)
    assert cropped_any >= 10  # the poses did leave Gaussians out


def _sphere_margin(cloud, T):
    """[N] by how much each Gaussian's 3.5 σ_max sphere reaches into the 32 px-grown frustum of CAM at T (> 0:
    it reaches in), from the planes' definition, independent of the store's code."""
    pc = cloud.means.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    r = 3.5 * np.exp(cloud.log_scales.astype(np.float64).max(axis=1))
    m = 32.0
    dist = [pc[:, 2]]
    for a, sx in (((-m - CAM.cx) / CAM.fx, 1.0), ((CAM.width + m - CAM.cx) / CAM.fx, -1.0)):
        dist.append(sx * (pc[:, 0] - a * pc[:, 2]) / np.hypot(1.0, a))
    for b, sy in (((-m - CAM.cy) / CAM.fy, 1.0), ((CAM.height + m - CAM.cy) / CAM.fy, -1.0)):
        dist.append(sy * (pc[:, 1] - b * pc[:, 2]) / np.hypot(1.0, b))
    return np.min(dist, axis=0) + r


def test_tiled_crop_keeps_exactly_the_gaussians_that_reach_the_view(tmp_path):
    """A cell of 40k Gaussians (its ViewIndex: 5 x 5 tiles): the crop through the tiles keeps exactly the Gaussians
    whose sphere reaches into the frustum (up to float rounding at the sphere's edge), in row order, from nadir,
    oblique and far views, and the cell's bytes count the index."""
    cloud = cell_cloud(0, 0, n=40_000, seed=5)
    with MapWriter(tmp_path / "big") as w:
        w.add_cell(cloud, [0, 0, 0], [CELL, CELL, 1.0])
        path = w.finalize(EXTRACTOR, [CAM], built_by={"tool": "test"}, grid=[1, 1])
    store = MapStore(path, crop_views=True)
    whole = store.load_cell(0)
    cell = store._cache[0]
    assert len(cell.index.starts) == 25 and sorted(cell.index.order.tolist()) == list(range(40_000))
    assert store.resident_bytes == whole.nbytes + cell.index.nbytes and cell.index.nbytes == 8 * 40_000 + 40 * 25
    rng = np.random.default_rng(1)
    partial = 0
    for k in range(30):
        eye = rng.uniform([0, 0, 1.5], [CELL, CELL, 12])
        target = np.append(eye[:2] + rng.uniform(-6, 6, 2) * (k % 2), 0.0)  # nadir and oblique
        T = look_at(eye, target, up=[0, 1, 0])
        g = store.gaussians_for_view(CAM, T)
        margin = _sphere_margin(whole, T)
        rows = [int(i) for i in np.flatnonzero(np.isin(whole.means.view("V12"), g.means.view("V12")).ravel())]
        assert len(rows) == len(g)
        np.testing.assert_array_equal(g.means, whole.means[rows])  # row order, the features with them
        np.testing.assert_array_equal(g.features, whole.features[rows])
        kept = np.zeros(len(whole), dtype=bool)
        kept[rows] = True
        assert kept[margin > 1e-4].all() and not kept[margin < -1e-4].any(), k
        partial += 0 < len(g) < len(whole)
    assert partial >= 15


def test_truncated_file(map_dir):
    path = map_dir[0]
    f = path / "cells" / "cell_001.ply"
    f.write_bytes(f.read_bytes()[:-7])
    with pytest.raises(MapError, match=r"cell_001\.ply: size \d+ bytes, manifest records \d+"):
        MapStore(path)


def test_checksum_mismatch_loads_nothing(map_dir):
    path = map_dir[0]
    f = path / "cells" / "cell_002_features.npy"
    data = bytearray(f.read_bytes())
    data[-1] ^= 0xFF  # same size, different content: only the hash can tell
    f.write_bytes(bytes(data))
    store = MapStore(path)
    store.load_cell(0)
    before = store.resident_bytes
    with pytest.raises(MapError, match=r"cell_002_features\.npy: SHA-256 mismatch"):
        store.load_cell(2)
    assert store.loaded_cell_ids == [0] and store.resident_bytes == before
    with pytest.raises(MapError, match=r"cell_002_features\.npy: SHA-256 mismatch"):
        store.load_cell(2)  # still refused on a second try


def test_missing_file(map_dir):
    path = map_dir[0]
    (path / "landmarks.npz").unlink()
    with pytest.raises(MapError, match=r"landmarks\.npz: file listed in the manifest \(landmarks\) is missing"):
        MapStore(path)


def edit_manifest(path, fn):
    m = yaml.safe_load((path / "map.yaml").read_text())
    fn(m)
    (path / "map.yaml").write_text(yaml.safe_dump(m, sort_keys=False))


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda m: m.pop("extractor"), r"map\.yaml: manifest key 'extractor' is missing"),
        (lambda m: m["extractor"].pop("dim"), r"map\.yaml: manifest key 'extractor\.dim' is missing"),
        (lambda m: m["partition"]["cells"][1].pop("features"),
         r"manifest key 'partition\.cells\[1\]\.features' is missing"),
        (lambda m: m.update(format_version=2), r"map\.yaml: unsupported format_version 2 \(this reader supports 1\)"),
        (lambda m: m["frame"].update(convention="NED"), r"map\.yaml: frame must be local ENU in metres"),
        (lambda m: m["partition"]["cells"][0]["ply"].update(file="../x.ply"),
         r"must be a path inside the map directory"),
        (lambda m: m["frame"].update(geo_origin={"latitude": 95, "longitude": 0, "altitude": 0}),
         r"latitude/longitude out of range"),
        (lambda m: m.update(cameras=[{"fx": 1}]), r"cameras\[0\] is not a valid pinhole camera"),
    ],
)
def test_manifest_errors(map_dir, edit, match):
    path = map_dir[0]
    edit_manifest(path, edit)
    with pytest.raises(MapError, match=match):
        MapStore(path)


def test_missing_manifest_and_dir(tmp_path):
    with pytest.raises(MapError, match=r"map directory does not exist"):
        MapStore(tmp_path / "nope")
    with pytest.raises(MapError, match=r"map\.yaml: missing map manifest"):
        MapStore(tmp_path)
    (tmp_path / "map.yaml").write_text("format_version: [1\n")
    with pytest.raises(MapError, match=r"map\.yaml: not valid YAML"):
        MapStore(tmp_path)


def test_no_half_written_map_after_exception(tmp_path):
    out = tmp_path / "map"
    with pytest.raises(RuntimeError, match="boom"):
        with MapWriter(out) as w:
            w.add_cell(cell_cloud(0, 0), [0, 0, 0], [10, 10, 1])
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []  # neither the map nor the temporary folder
    # A failure inside finalize (bad extractor) cleans up too.
    with pytest.raises(MapError, match=r"extractor\.dim 3 != cell feature dim 8"):
        with MapWriter(out) as w:
            w.add_cell(cell_cloud(0, 0), [0, 0, 0], [10, 10, 1])
            w.finalize({**EXTRACTOR, "dim": 3}, [CAM])
    assert list(tmp_path.iterdir()) == []


def test_overwrite(tmp_path):
    out = tmp_path / "map"
    build_map(out)
    with pytest.raises(MapError, match=r"map: exists and is not empty \(pass overwrite=True"):
        MapWriter(out)
    (out / "stale.txt").write_text("old")
    build_map(out, overwrite=True)
    assert not (out / "stale.txt").exists()
    assert MapStore(out).cell_ids == [0, 1, 2, 3]
    assert [p.name for p in tmp_path.iterdir()] == ["map"]


def test_writer_validation(tmp_path):
    with MapWriter(tmp_path / "m") as w:
        no_feats = cell_cloud(0, 0)
        no_feats.features = None
        with pytest.raises(MapError, match=r"add_cell: the cloud has no features"):
            w.add_cell(no_feats, [0, 0, 0], [1, 1, 1])
        with pytest.raises(MapError, match=r"bounds_min \[2\.0, 0\.0, 0\.0\] exceeds bounds_max"):
            w.add_cell(cell_cloud(0, 0), [2, 0, 0], [1, 1, 1])
        w.add_cell(cell_cloud(0, 0), [0, 0, 0], [1, 1, 1])  # bounds grow to contain the means
        other = cell_cloud(1, 0)
        other.features = other.features[:, :4]
        with pytest.raises(MapError, match=r"cell 1 has feature dim 4, earlier cells have 8"):
            w.add_cell(other, [0, 0, 0], [1, 1, 1])
        with pytest.raises(MapError, match=r"grid \[2, 2\] does not hold 1 cells"):
            w.finalize(EXTRACTOR, [CAM], grid=[2, 2])
    assert list(tmp_path.iterdir()) == []


def test_bounds_grow_to_contain_means(tmp_path):
    cloud = cell_cloud(0, 0)
    with MapWriter(tmp_path / "m") as w:
        w.add_cell(cloud, [1, 1, 0], [2, 2, 0.5])
        w.finalize(EXTRACTOR, [CAM])
    bmin, bmax = MapStore(tmp_path / "m").cell_bounds(0)
    np.testing.assert_allclose(bmin, np.minimum([1, 1, 0], cloud.means.min(0)), atol=1e-6)
    np.testing.assert_allclose(bmax, np.maximum([2, 2, 0.5], cloud.means.max(0)), atol=1e-6)


def test_map_without_landmarks_or_detector(tmp_path):
    with MapWriter(tmp_path / "m") as w:
        w.add_cell(cell_cloud(0, 0), [0, 0, 0], [10, 10, 1])
        w.finalize(EXTRACTOR, [CAM])
    store = MapStore(tmp_path / "m")
    assert store.detector_state() is None and not store.has_landmarks and store.geo_origin is None
    with pytest.raises(MapError, match=r"the map has no landmarks"):
        store.landmarks()
    with pytest.raises(MapError, match=r"no cell 7 \(cells: \[0\]\)"):
        store.load_cell(7)
