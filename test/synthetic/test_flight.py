"""Flight planning: view geometry (nadir / tilted, yaw = image-top heading), lawnmower coverage and held-out
query views."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import camera_center
from hi2gsloc_ros.synthetic.flight import (
    FlightError,
    footprint_offsets,
    lawnmower_overlap,
    lawnmower_views,
    query_views,
    random_waypoint_views,
    view_pose,
)
from hi2gsloc_ros.synthetic.terrain import flat_terrain

CAM = PinholeCamera(128.0, 128.0, 80.0, 60.0, 160, 120)
EXTENT = (-100.0, -100.0, 100.0, 100.0)


@pytest.mark.parametrize("yaw", [0.0, 90.0, -135.0])
def test_nadir_view_looks_down_with_image_top_at_the_heading(yaw: float) -> None:
    T = view_pose(np.array([5.0, -2.0, 3.0]), 50.0, yaw, 0.0)
    R = T[:3, :3]  # rows: camera axes in world
    np.testing.assert_allclose(R[2], [0, 0, -1], atol=1e-12)  # optical axis down
    heading = np.array([math.cos(math.radians(yaw)), math.sin(math.radians(yaw)), 0])
    np.testing.assert_allclose(-R[1], heading, atol=1e-12)  # image up (-y) points along the heading
    np.testing.assert_allclose(camera_center(T), [5.0, -2.0, 53.0], atol=1e-12)


def test_tilted_view_keeps_target_on_axis_and_altitude() -> None:
    target = np.array([10.0, 20.0, 1.0])
    T = view_pose(target, 80.0, 30.0, 25.0)
    c = camera_center(T)
    assert c[2] - target[2] == pytest.approx(80.0)
    axis = T[2, :3]
    assert math.degrees(math.acos(-axis[2])) == pytest.approx(25.0)
    pc = T[:3, :3] @ target + T[:3, 3]
    np.testing.assert_allclose(pc[:2], 0, atol=1e-9)  # the target is on the optical axis
    # The camera sits behind the target, i.e. it looks forward along the heading.
    back = target[:2] - c[:2]
    assert math.degrees(math.atan2(back[1], back[0])) == pytest.approx(30.0)


def test_view_pose_errors() -> None:
    with pytest.raises(FlightError, match="tilt_deg"):
        view_pose(np.zeros(3), 50.0, 0.0, 85.0)
    with pytest.raises(FlightError, match="altitude"):
        view_pose(np.zeros(3), -5.0, 0.0, 0.0)
    with pytest.raises(FlightError, match="above the horizon"):
        footprint_offsets(PinholeCamera(40, 40, 80, 60, 160, 120), 50.0, 0.0, 70.0)


def test_lawnmower_covers_the_area_in_serpentine_order() -> None:
    terrain = flat_terrain(200, 200)
    views = lawnmower_views(terrain, CAM, EXTENT, 60, 40.0)
    assert len(views) == 60 and [v.name for v in views][:2] == ["train_0000", "train_0001"]
    c = np.array([v.position for v in views])
    np.testing.assert_allclose(c[:, 2], 40.0)
    # The footprint (50 m across x 37.5 m along track at 40 m; yaw 0/180 puts the image height along x) stays
    # inside the area: centres are at least half of it from the edges.
    assert np.all(np.abs(c[:, 0]) <= 100 - 18.75 + 1e-9) and np.all(np.abs(c[:, 1]) <= 100 - 25 + 1e-9)
    ys = sorted(set(np.round(c[:, 1], 6)))
    assert len(ys) >= 3
    first_line = [v for v in views if abs(v.position[1] - ys[0]) < 1e-6]
    second_line = [v for v in views if abs(v.position[1] - ys[1]) < 1e-6]
    assert all(v.yaw_deg == 0.0 for v in first_line) and all(abs(v.yaw_deg) == 180.0 for v in second_line)
    # Consecutive views and neighbouring lines overlap by about half a footprint (37.5 m along, 50 m across).
    step = np.diff([v.position[0] for v in first_line])
    assert np.all(step > 0) and np.all(step < 0.6 * 37.5)
    assert ys[1] - ys[0] < 0.7 * 50
    along, across = lawnmower_overlap(CAM, EXTENT, 60, 40.0)
    assert along == pytest.approx(1 - step[0] / 37.5) and across == pytest.approx(1 - (ys[1] - ys[0]) / 50)


def test_queries_lie_between_training_lines() -> None:
    terrain = flat_terrain(200, 200)
    train = lawnmower_views(terrain, CAM, EXTENT, 24, 40.0)
    queries = query_views(terrain, CAM, EXTENT, 24, 7, 40.0, rng=np.random.default_rng(0))
    assert len(queries) == 7 and queries[0].name == "query_0000"
    tc = np.array([v.position for v in train])
    train_ys = sorted(set(np.round(tc[:, 1], 6)))
    for q in queries:
        assert min(abs(q.target[1] - y) for y in train_ys) > 5.0  # between lines
        assert np.min(np.linalg.norm(tc[:, :2] - q.position[:2], axis=1)) > 5.0
        assert 40.0 * 0.95 - 1e-9 <= q.altitude <= 40.0 * 1.05 + 1e-9
        assert min(abs(q.yaw_deg), abs(abs(q.yaw_deg) - 180)) < 30  # along track with jitter


def test_random_waypoint_views_follow_a_path() -> None:
    terrain = flat_terrain(200, 200)
    views = random_waypoint_views(terrain, CAM, EXTENT, 12, 40.0, rng=np.random.default_rng(1))
    c = np.array([v.target[:2] for v in views])
    steps = np.linalg.norm(np.diff(c, axis=0), axis=1)
    assert np.all(steps < 0.5 * np.ptp(c, axis=0).max())  # neighbours in time are neighbours in space
    random_yaw = random_waypoint_views(terrain, CAM, EXTENT, 12, 40.0, yaw_mode="random", rng=np.random.default_rng(1))
    assert np.ptp([v.yaw_deg for v in random_yaw]) > 90
    with pytest.raises(FlightError, match="yaw_mode"):
        random_waypoint_views(terrain, CAM, EXTENT, 3, 40.0, yaw_mode="spin")
    with pytest.raises(FlightError, match="query pattern"):
        query_views(terrain, CAM, EXTENT, 4, 3, 40.0, pattern="spiral")
