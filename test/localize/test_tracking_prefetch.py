"""The tracker pages a partitioned map ahead of its motion (``PrefetchConfig``): on the tiny map re-written as 16
north-south strips of cells under a budget of one strip more than a view needs, a constant-velocity flight west
to east over all of them is
tracked with the cells ahead loaded by the store's thread (no frame after the first waits for a cell) and gives
the same poses as the same tracker without prefetch; resident bytes stay within the budget at every frame.

(The VastGaussian plan of the tiny map's 3 x 3 training views allows at most 3 x 3 cells, whose views at a
flyable altitude overlap so much that a flight needs no more than the budget; the strips are cut by position,
as the map builder's cells are, and written with the real MapWriter.)"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from hi2gsloc_ros.geometry.poses import pose_errors
from hi2gsloc_ros.localize.pipeline import Localizer, LocalizerConfig
from hi2gsloc_ros.localize.result import VALID
from hi2gsloc_ros.localize.tracking import TRACKING, PrefetchConfig, Tracker
from hi2gsloc_ros.map.store import Landmarks, MapStore, MapWriter
from hi2gsloc_ros.synthetic.large_area import nadir_pose

from .tiny_scene import SIZE, TRAIN_CAM, build_tiny_map, render_rgb

NS = 1_000_000_000
STRIPS = 16
ALTITUDE = 28.0  # footprint ~48 m x 37 m with the store's margin: 12-13 strips of 4 m in view
GSD = ALTITUDE / TRAIN_CAM.fx
# 8 m/s east at 10 Hz over 32 m, constant altitude, image top to the north (the map's training heading): the
# constant-velocity prediction is exact. The ends see strips 0 and 7; farther east the footprint leaves the map
# and tracking drifts off it (measured: from x = 17 m)
FLIGHT = [(k * NS // 10, nadir_pose(-18.0 + 0.8 * k, 0.0, ALTITUDE, math.pi / 2)) for k in range(41)]


def write_strip_map(tiny, out_dir):
    """tiny's Gaussians cut into STRIPS cells by x (each Gaussian in one strip), landmarks re-pointed."""
    single = MapStore(tiny.map_dir)
    lm = single.landmarks()
    cloud = tiny.cloud
    width = SIZE / STRIPS
    owner = np.clip(((cloud.means[:, 0] + SIZE / 2) // width).astype(np.int64), 0, STRIPS - 1)
    row = np.zeros(len(cloud), np.int64)
    with MapWriter(out_dir) as w:
        for c in range(STRIPS):
            idx = np.flatnonzero(owner == c)
            row[idx] = np.arange(idx.size)
            lo = [-SIZE / 2 + c * width, -SIZE / 2, float(cloud.means[:, 2].min())]
            hi = [-SIZE / 2 + (c + 1) * width, SIZE / 2, float(cloud.means[:, 2].max())]
            w.add_cell(cloud.subset(idx), lo, hi)
        gid = np.asarray(lm.gaussian_ids)
        w.set_landmarks(Landmarks(lm.positions, lm.features, row[gid], owner[gid], lm.scores))
        w.finalize(single.extractor_info, [TRAIN_CAM], built_by={"tool": "test_tracking_prefetch"}, grid=[STRIPS, 1])
    return out_dir


def _budget_bytes(store, cell_id):
    """What loading the cell adds to the store's resident bytes (its arrays and ViewIndex)."""
    before = store.resident_bytes
    store.load_cell(cell_id)
    return store.resident_bytes - before


@pytest.fixture(scope="module")
def paged(tmp_path_factory):
    root = tmp_path_factory.mktemp("tracking_prefetch")
    tiny = build_tiny_map(root / "single", fine_texture=True)
    map_dir = write_strip_map(tiny, root / "map")
    store = MapStore(map_dir)
    cell_bytes = sorted(_budget_bytes(store, c) for c in store.cell_ids)
    max_view = max(len(store.cells_in_view(TRAIN_CAM, T)) for _, T in FLIGHT)
    images = [render_rgb(tiny.cloud, TRAIN_CAM, T) for _, T in FLIGHT]
    # room for a view and the strip ahead (the prefetch horizon's), not for the whole flight
    return map_dir, int(sum(cell_bytes[-(max_view + 1):]) * 1.01), images, max_view


def _fly(map_dir, budget, images, prefetch: PrefetchConfig):
    store = MapStore(map_dir, budget_bytes=budget)
    # step_budget_ms 0: both flights must run the same photometric rounds (with a budget, whether a second round
    # fits depends on this machine's speed at that moment)
    loc = Localizer(store, LocalizerConfig.from_dict({"sparse": {"detector": "xfeat"},
                                                      "tracking": {"step_budget_ms": 0.0}}))
    tracker = Tracker(loc, prefetch)
    tracker.start_from_pose(FLIGHT[0][0], FLIGHT[0][1], TRAIN_CAM)
    poses, starts, in_view = [], [], []
    for (stamp, _), image in zip(FLIGHT, images):
        starts.append(time.perf_counter())
        f = tracker.process(image, TRAIN_CAM, stamp)
        assert f.result.status == VALID and f.state == TRACKING, f.result.reason
        assert store.resident_bytes <= budget
        poses.append(f.result.T_cam_world)
        in_view.append(store.cells_in_view(TRAIN_CAM, f.result.T_cam_world))
    tracker.close()
    store.close()
    assert store.peak_resident_bytes <= budget
    return poses, list(store.load_log), starts, in_view


def test_tracker_prefetches_the_cells_ahead_and_tracks_as_without(paged):
    map_dir, budget, images, max_view = paged
    ref, ref_loads, _, in_view = _fly(map_dir, budget, images, PrefetchConfig(enabled=False))
    poses, loads, starts, _ = _fly(map_dir, budget, images, PrefetchConfig(horizon_s=0.3))
    # the flight needed more cells than the budget holds: cells were evicted and loaded again along the way
    needed = {c for v in in_view for c in v}
    assert len(needed) == STRIPS > max_view + 1, (max_view, in_view)
    assert {ld.source for ld in ref_loads} == {"demand"}  # prefetch off: only the render path loads
    # prefetch on: after the first frame, no frame waited for a cell: every load came from the background thread
    late_demand = [ld for ld in loads if ld.source == "demand" and ld.started > starts[1]]
    assert not late_demand, late_demand
    assert sum(ld.source == "prefetch" for ld in loads) >= 2
    assert not [ld for ld in loads if ld.error]
    for k, (a, b) in enumerate(zip(poses, ref)):  # the same Gaussians rendered: the same poses
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9, err_msg=f"frame {k}")
    errs = [pose_errors(T, T_gt) for T, (_, T_gt) in zip(poses, FLIGHT)]
    # a sanity bound, as test_paging_localization's (this test is about paging, not accuracy): the tiny map's
    # features and texture were made for 40 m; at 28 m the tracked poses were measured within 2.1 GSD / 0.35°
    assert max(e[0] for e in errs) < 5.0 * GSD and max(e[1] for e in errs) < 1.0, errs


def test_predicted_cells_follow_the_motion(paged):
    map_dir = paged[0]
    # prefetch threads of stores other tests left open idle until those stores close: only new ones count
    before = {t for t in threading.enumerate() if t.name == "map-prefetch"}
    store = MapStore(map_dir)
    tracker = Tracker(Localizer(store, LocalizerConfig.from_dict({"sparse": {"detector": "xfeat"}})),
                      PrefetchConfig(enabled=False, horizon_s=2.0, steps=4))
    assert tracker.predicted_cells(0, TRAIN_CAM) == []  # no pose yet
    tracker.start_from_pose(0, FLIGHT[0][1])
    here = store.cells_in_view(TRAIN_CAM, FLIGHT[0][1])
    assert tracker.predicted_cells(0, TRAIN_CAM) == here  # one pose, no velocity: the current view
    tracker.motion.update(NS // 10, FLIGHT[1][1])  # 8 m/s east: 16 m ahead in 2 s
    ahead = tracker.predicted_cells(NS // 10, TRAIN_CAM)
    far_east = store.cells_in_view(TRAIN_CAM, nadir_pose(-18.0 + 0.8 + 16.0, 0.0, ALTITUDE, math.pi / 2))
    assert ahead[:len(here)] == here  # nearest in time first
    assert set(far_east) <= set(ahead) and set(far_east) - set(here), (here, ahead, far_east)
    assert not {t for t in threading.enumerate() if t.name == "map-prefetch"} - before  # off: no thread
    with pytest.raises(ValueError, match="prefetch.steps must be >= 1"):
        PrefetchConfig(steps=0)
    np.testing.assert_allclose(tracker.motion.predict(NS // 10), FLIGHT[1][1], atol=1e-9)
