"""rosbag2 flight bags: round trips through rosbags and mcap_ros2, both storages, stamps, poses, camera info, and
clear errors for missing / corrupt / truncated bags and missing topics."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from hi2gsloc_ros.formats.bags import (
    BagError,
    FlightFrame,
    PriorPose,
    StampedPose,
    camera_info_from_camera,
    camera_model_from_info,
    open_bag,
    write_flight_bag,
    write_pose_bag,
)
from hi2gsloc_ros.geometry.camera import CameraModel, PinholeCamera
from hi2gsloc_ros.geometry.poses import axis_angle_to_rotmat, make_pose

W, H = 40, 30
T0 = 1_700_000_000 * 1_000_000_000


def _pose(i: int) -> np.ndarray:
    return make_pose(axis_angle_to_rotmat([0.1 * i, -0.2, 0.3 + 0.05 * i]), [10.0 * i, -3.0, 100.0 + i])


def _frames(n: int = 4, camera=None, prior: bool = True) -> list[FlightFrame]:
    rng = np.random.default_rng(0)
    cam = camera or CameraModel("OPENCV", W, H, [35.0, 36.0, 21.0, 14.5, -0.1, 0.02, 0.001, -0.002])
    out = []
    for i in range(n):
        img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        pr = None
        if prior:
            pr = PriorPose(_pose(i) @ make_pose(np.eye(3), [1.0, 0, 0]), np.diag([25.0] * 3 + [0.01] * 3))
        out.append(FlightFrame(T0 + i * 500_000_000, img, cam, _pose(i), pr))
    return out


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_flight_bag_round_trip(tmp_path: Path, storage: str) -> None:
    frames = _frames()
    path = write_flight_bag(tmp_path / "bag", frames, storage=storage)
    assert (path / "metadata.yaml").is_file()
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir()), "staging folder left behind"
    with open_bag(path) as bag:
        assert bag.storage == storage
        assert {t: (i.msgtype, i.count) for t, i in bag.topics.items()} == {
            "/camera/image_raw": ("sensor_msgs/msg/Image", 4),
            "/camera/camera_info": ("sensor_msgs/msg/CameraInfo", 4),
            "/ground_truth/pose": ("geometry_msgs/msg/PoseStamped", 4),
            "/prior/pose": ("geometry_msgs/msg/PoseWithCovarianceStamped", 4),
        }
        got = list(bag.frames(prior_topic="/prior/pose"))
    assert [f.stamp_ns for f in got] == [f.stamp_ns for f in frames]
    for f, g in zip(frames, got):
        np.testing.assert_array_equal(g.image_rgb, f.image_rgb)
        assert g.frame_id == "camera_optical"
        assert g.camera == f.camera  # CameraModel round trip through CameraInfo (principal point shift undone)
        assert g.ground_truth.stamp_ns == f.stamp_ns and g.ground_truth.frame_id == "map"
        np.testing.assert_allclose(g.ground_truth.T_world_cam, f.T_world_cam, atol=1e-12)
        np.testing.assert_allclose(g.prior.T_world_cam, f.prior.T_world_cam, atol=1e-12)
        np.testing.assert_array_equal(g.prior.covariance, f.prior.covariance)


# mcap_ros2.reader warns that it is deprecated in favour of make_reader + DecoderFactory; it is the reader the
# docs name (ROS_MAVLINK.md), so the test keeps it.
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_flight_bag_readable_by_mcap_ros2(tmp_path: Path) -> None:
    from mcap_ros2.reader import read_ros2_messages

    frames = _frames(3, prior=False)
    path = write_flight_bag(tmp_path / "bag", frames)
    mcap_file = next(path.glob("*.mcap"))
    stamps: dict[str, list[int]] = {}
    for m in read_ros2_messages(str(mcap_file)):
        hdr = m.ros_msg.header
        stamps.setdefault(m.channel.topic, []).append(hdr.stamp.sec * 1_000_000_000 + hdr.stamp.nanosec)
        assert m.log_time_ns == stamps[m.channel.topic][-1]  # log time = header stamp
        if m.channel.topic == "/camera/camera_info":
            assert m.ros_msg.distortion_model == "plumb_bob"
            assert list(m.ros_msg.k) == [35.0, 0.0, 20.5, 0.0, 36.0, 14.0, 0.0, 0.0, 1.0]  # ROS convention: -0.5
            assert list(m.ros_msg.d) == [-0.1, 0.02, 0.001, -0.002, 0.0]
        if m.channel.topic == "/camera/image_raw":
            assert (m.ros_msg.encoding, m.ros_msg.width, m.ros_msg.height, m.ros_msg.step) == ("rgb8", W, H, 3 * W)
    want = [f.stamp_ns for f in frames]
    assert stamps == {"/camera/image_raw": want, "/camera/camera_info": want, "/ground_truth/pose": want}


def test_camera_info_conversion_round_trips() -> None:
    pin = PinholeCamera(100.0, 101.0, 64.3, 47.9, 128, 96)
    info = camera_info_from_camera(pin)
    assert info.d == (0.0,) * 5 and info.k[2] == pytest.approx(63.8)
    assert camera_model_from_info(info).pinhole() == pin
    full = CameraModel("FULL_OPENCV", 128, 96, [100, 100, 64, 48, -0.1, 0.01, 0, 0, 0.001, 0, 0, 0])
    assert camera_model_from_info(camera_info_from_camera(full)) == full


def test_pose_bag_is_mcap_with_poses(tmp_path: Path) -> None:
    poses = [StampedPose(T0 + i, _pose(i), np.eye(6) * (i + 1)) for i in range(3)]
    gt = [(T0 + i, _pose(i) @ make_pose(np.eye(3), [0.5, 0, 0]), None) for i in range(3)]
    path = write_pose_bag(tmp_path / "poses", {"/hi2gsloc/pose": poses, "/ground_truth/pose": gt})
    with open_bag(path) as bag:
        assert bag.storage == "mcap"
        est = bag.poses("/hi2gsloc/pose")
        ref = bag.poses("/ground_truth/pose")
    assert [p.stamp_ns for p in est] == [T0, T0 + 1, T0 + 2]
    for p, q in zip(est, poses):
        np.testing.assert_allclose(p.T_world_cam, q.T_world_cam, atol=1e-12)
        np.testing.assert_array_equal(p.covariance, q.covariance)
    np.testing.assert_allclose(ref[1].T_world_cam, gt[1][1], atol=1e-12)
    assert np.all(ref[0].covariance == 0)


def test_ground_truth_from_odometry(tmp_path: Path) -> None:
    """Replay accepts nav_msgs/Odometry ground truth: write one with rosbags directly and read it back."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = _pose(2)
    from hi2gsloc_ros.geometry.poses import rotmat_to_quat

    q = rotmat_to_quat(T[:3, :3])
    m = ts.types
    msg = m["nav_msgs/msg/Odometry"](
        header=m["std_msgs/msg/Header"](stamp=m["builtin_interfaces/msg/Time"](sec=5, nanosec=7), frame_id="map"),
        child_frame_id="camera_optical",
        pose=m["geometry_msgs/msg/PoseWithCovariance"](
            pose=m["geometry_msgs/msg/Pose"](
                position=m["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                orientation=m["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0])),
            covariance=np.arange(36, dtype=np.float64)),
        twist=m["geometry_msgs/msg/TwistWithCovariance"](
            twist=m["geometry_msgs/msg/Twist"](linear=m["geometry_msgs/msg/Vector3"](x=0, y=0, z=0),
                                               angular=m["geometry_msgs/msg/Vector3"](x=0, y=0, z=0)),
            covariance=np.zeros(36)))
    with Writer(tmp_path / "odo", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        w.write(c, 5_000_000_007, bytes(ts.serialize_cdr(msg, "nav_msgs/msg/Odometry")))
    with open_bag(tmp_path / "odo") as bag:
        (p,) = bag.poses("/odom")
    assert p.stamp_ns == 5_000_000_007
    np.testing.assert_allclose(p.T_world_cam, T, atol=1e-12)
    assert p.covariance[1, 0] == 6.0


def test_frames_match_camera_info_published_once_and_gt_by_stamp(tmp_path: Path) -> None:
    """Camera info may arrive once; ground truth is matched by header stamp within the tolerance."""
    frames = _frames(3, prior=False)
    path = write_flight_bag(tmp_path / "bag", frames)
    with open_bag(path) as bag:
        got = list(bag.frames(tolerance_ns=0))
        assert all(g.ground_truth is not None and g.ground_truth.stamp_ns == g.stamp_ns for g in got)
        no_gt = list(bag.frames(gt_topic=None))
        assert all(g.ground_truth is None for g in no_gt)
        no_info = list(bag.frames(camera_info_topic=None))
        assert all(g.camera_info is None and g.camera is None for g in no_info)


def test_missing_topic_lists_the_bag_topics(tmp_path: Path) -> None:
    path = write_flight_bag(tmp_path / "bag", _frames(2, prior=False))
    with open_bag(path) as bag:
        with pytest.raises(BagError, match=r"no topic '/odom'.*/camera/image_raw \(sensor_msgs/msg/Image\)"):
            bag.poses("/odom")
        with pytest.raises(BagError, match="has type sensor_msgs/msg/Image, expected one of"):
            bag.poses("/camera/image_raw")


def test_missing_and_unfinished_bags(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="does not exist"):
        open_bag(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="no metadata.yaml"):
        open_bag(tmp_path / "empty")


def test_truncated_mcap_raises_bag_error(tmp_path: Path) -> None:
    path = write_flight_bag(tmp_path / "bag", _frames(3))
    f = next(path.glob("*.mcap"))
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match=r"cannot open bag .*bag"):
        open_bag(path)


def test_corrupt_chunk_raises_bag_error_while_reading(tmp_path: Path) -> None:
    path = write_flight_bag(tmp_path / "bag", _frames(3), storage="sqlite3")
    db = next(path.glob("*.db3"))
    import sqlite3

    con = sqlite3.connect(db)
    con.execute("UPDATE messages SET data = X'0001' WHERE id = 2")  # a CDR payload far too short for its type
    con.commit()
    con.close()
    with open_bag(path) as bag:
        with pytest.raises(BagError, match="corrupt or truncated"):
            list(bag.frames())


def test_corrupt_metadata_raises_bag_error(tmp_path: Path) -> None:
    path = write_flight_bag(tmp_path / "bag", _frames(1))
    (path / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed")
    with pytest.raises(BagError, match="cannot open bag"):
        open_bag(path)


def test_writer_refuses_bad_input_and_leaves_nothing(tmp_path: Path) -> None:
    fr = _frames(2, prior=False)
    with pytest.raises(BagError, match="strictly increase"):
        write_flight_bag(tmp_path / "b1", [fr[1], fr[0]])
    assert not (tmp_path / "b1").exists()
    assert list(tmp_path.iterdir()) == [], "staging folder left behind after a failed write"
    bad = FlightFrame(T0, np.zeros((H, W), np.uint8), fr[0].camera)
    with pytest.raises(BagError, match=r"RGB uint8 \[H, W, 3\]"):
        write_flight_bag(tmp_path / "b2", [bad])
    small = FlightFrame(T0, np.zeros((10, 10, 3), np.uint8), fr[0].camera)
    with pytest.raises(BagError, match="image is 10x10 but the camera is 40x30"):
        write_flight_bag(tmp_path / "b3", [small])
    with pytest.raises(BagError, match="storage must be one of"):
        write_flight_bag(tmp_path / "b4", fr, storage="rosbag1")
    with pytest.raises(BagError, match="prior must be a PriorPose or a"):
        write_flight_bag(tmp_path / "b6", [(T0, fr[0].image_rgb, fr[0].camera, None, "noisy")])
    write_flight_bag(tmp_path / "b5", [(T0, fr[0].image_rgb, fr[0].camera, None, (_pose(1), np.eye(6)))])
    with open_bag(tmp_path / "b5") as bag:
        (g,) = bag.frames(gt_topic=None, prior_topic="/prior/pose")
        np.testing.assert_allclose(g.prior.T_world_cam, _pose(1), atol=1e-12)
    shutil.rmtree(tmp_path / "b5")
    write_flight_bag(tmp_path / "b5", fr)
    with pytest.raises(BagError, match="already exists"):
        write_flight_bag(tmp_path / "b5", fr)
    write_flight_bag(tmp_path / "b5", fr[:1], overwrite=True)
    with open_bag(tmp_path / "b5") as bag:
        assert bag.topics["/camera/image_raw"].count == 1
    shutil.rmtree(tmp_path / "b5")
