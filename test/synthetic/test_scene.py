"""generate_scene / hi2gsloc-synth end to end on a tiny scene, checked with independent readers: plyfile for the
Gaussians, a small COLMAP text parser written here, cv2.projectPoints for the 2D observations, rosbags' Reader
and mcap_ros2 for the flight bag."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from hi2gsloc_ros.cli.synth import main as synth_main
from hi2gsloc_ros.geometry.poses import invert_pose, quat_to_rotmat
from hi2gsloc_ros.synthetic import scene as scene_mod
from hi2gsloc_ros.synthetic.scene import SceneConfig, SceneError, build_world, generate_scene, load_scene
from hi2gsloc_ros.synthetic.surface import cell_colors

SH_C0 = 0.28209479177387814
# A scene that generates in about a second: 80 m x 80 m, 160x120 images, 0.5 m Gaussian spacing (25.6k).
# depth_jitter 0: the PLY checks below compare the Gaussians with the exact surface (the jitter has its own test).
TINY = dict(seed=3, area=80.0, altitude=30.0, width=160, height=120, fx=120.0, cx=83.5, cy=57.0,
            distortion=(-0.08, 0.01, 0.0005, -0.0003), num_train=6, num_query=4, spacing=0.5, buildings=True,
            progress=False, texture_resolution=0.2, prior_noise_m=5.0, depth_jitter=0.0)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "scene"
    cfg = SceneConfig(**TINY)
    return cfg, generate_scene(cfg, out)


# --- an independent COLMAP text parser -----------------------------------------------------------------------
def _lines(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]


def parse_cameras(path: Path) -> dict[int, tuple[str, int, int, list[float]]]:
    out = {}
    for ln in _lines(path):
        if ln.strip():
            t = ln.split()
            out[int(t[0])] = (t[1], int(t[2]), int(t[3]), [float(v) for v in t[4:]])
    return out


def parse_images(path: Path) -> dict[int, dict]:
    lines = _lines(path)
    out = {}
    for head, pts in zip(lines[0::2], lines[1::2]):
        t = head.split()
        p = np.array(pts.split(), dtype=float).reshape(-1, 3) if pts.strip() else np.zeros((0, 3))
        out[int(t[0])] = {"q": np.array(t[1:5], float), "t": np.array(t[5:8], float), "camera_id": int(t[8]),
                          "name": t[9], "xy": p[:, :2], "ids": p[:, 2].astype(int)}
    return out


def parse_points(path: Path) -> dict[int, dict]:
    out = {}
    for ln in _lines(path):
        if ln.strip():
            t = ln.split()
            track = np.array(t[8:], int).reshape(-1, 2)
            out[int(t[0])] = {"xyz": np.array(t[1:4], float), "rgb": np.array(t[4:7], int), "track": track}
    return out


def _T_cam_world(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_to_rotmat(q)
    T[:3, 3] = t
    return T


# --- files ---------------------------------------------------------------------------------------------------
def test_output_tree_and_yaml(tiny) -> None:
    cfg, info = tiny
    out = info.out_dir
    for rel in ["scene.ply", "sparse/0/cameras.txt", "sparse/0/images.txt", "sparse/0/points3D.txt",
                "queries/cameras.txt", "queries/images.txt", "flight_bag/metadata.yaml", "scene.yaml"]:
        assert (out / rel).is_file(), rel
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"train_{i:04d}.png" for i in range(6)]
    assert sorted(p.name for p in (out / "queries" / "images").iterdir()) == [f"query_{i:04d}.png" for i in range(4)]
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")], "staging folder left behind"
    meta = yaml.safe_load((out / "scene.yaml").read_text())
    assert meta["seed"] == 3 and meta["counts"] == {"train": 6, "query": 4, "points3D": info.num_points3d,
                                                    "gaussians": info.num_gaussians}
    assert meta["flight"]["gsd_m"] == pytest.approx(30.0 / 120.0)
    assert meta["camera"]["model"] == "OPENCV" and meta["camera"]["params"][:4] == [120.0, 120.0, 83.5, 57.0]
    assert set(meta["files"]) >= {"scene.ply", "sparse/0", "images", "queries/images", "flight_bag"}
    again = load_scene(out)
    assert again.camera == info.camera and [n for n, _ in again.train] == [n for n, _ in info.train]
    for (n1, T1, s1), (n2, T2, s2) in zip(again.queries, info.queries):
        assert n1 == n2 and s1 == s2
        np.testing.assert_allclose(T1, T2, atol=1e-12)


def test_ply_gaussians_read_back_with_plyfile(tiny) -> None:
    from plyfile import PlyData

    cfg, info = tiny
    v = PlyData.read(str(info.paths["ply"]))["vertex"]
    names = [p.name for p in v.properties]
    assert names == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                     "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert v.count == info.num_gaussians
    world = build_world(cfg)
    # The ground grid (80 m / 0.5 m per axis) first, then vertical Gaussians on the raised buildings' walls.
    n_ground = 160 * 160
    walls_xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)[n_ground:]
    assert len(walls_xyz) > 0 if world.layout.buildings else len(walls_xyz) == 0
    wq = np.stack([v["rot_0"], v["rot_1"], v["rot_2"], v["rot_3"]], 1)[n_ground:]
    np.testing.assert_allclose(quat_to_rotmat(wq)[:, 2, 2], 0.0, atol=1e-6)  # wall normals are horizontal
    v = v.data[:n_ground]
    xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
    # On the surface, coloured by the texture over their cell, flat along the surface normal, opacity 0.95.
    np.testing.assert_allclose(xyz[:, 2], world.terrain.height(xyz[:, 0], xyz[:, 1]), atol=1e-3)
    rgb = 0.5 + SH_C0 * np.stack([v["f_dc_0"], v["f_dc_1"], v["f_dc_2"]], 1)
    normals = world.terrain.normal(xyz[:, 0], xyz[:, 1])
    np.testing.assert_allclose(rgb, cell_colors(world.texture, xyz[:, 0], xyz[:, 1], 0.5, 2, normals, xyz[:, 2]),
                               atol=2e-3)
    np.testing.assert_allclose(1 / (1 + np.exp(-v["opacity"])), 0.95, atol=1e-6)
    scales = np.exp(np.stack([v["scale_0"], v["scale_1"], v["scale_2"]], 1))
    assert np.all(scales[:, 2] < 0.02 * scales[:, 0]) and np.all(scales[:, 0] >= 0.3 - 1e-6)
    q = np.stack([v["rot_0"], v["rot_1"], v["rot_2"], v["rot_3"]], 1)
    local_z = quat_to_rotmat(q)[:, :, 2]
    np.testing.assert_allclose(local_z, normals, atol=1e-5)


def test_colmap_model_is_consistent(tiny) -> None:
    cfg, info = tiny
    sparse = info.paths["sparse"]
    cams = parse_cameras(sparse / "cameras.txt")
    assert cams == {1: ("OPENCV", 160, 120, [120.0, 120.0, 83.5, 57.0, -0.08, 0.01, 0.0005, -0.0003])}
    images = parse_images(sparse / "images.txt")
    points = parse_points(sparse / "points3D.txt")
    assert len(images) == 6 and len(points) == info.num_points3d > 100
    fx, fy, cx, cy, *dist = cams[1][3]
    # OpenCV's pixel centres are at integers, COLMAP's at +0.5: shift the principal point for cv2.
    K_cv = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]])
    for iid, im in images.items():
        assert im["name"] == f"train_{iid - 1:04d}.png" and im["camera_id"] == 1
        assert len(im["ids"]) > 0 and np.all(im["ids"] > 0)
        xyz = np.array([points[p]["xyz"] for p in im["ids"]])
        T = _T_cam_world(im["q"], im["t"])
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        proj, _ = cv2.projectPoints(xyz, rvec, T[:3, 3], K_cv, np.array(dist))
        np.testing.assert_allclose(proj.reshape(-1, 2) + 0.5, im["xy"], atol=1e-6)
        assert np.all((im["xy"] >= 0) & (im["xy"] < [160, 120]))
    for pid, p in points.items():
        assert len(p["track"]) >= 2
        for iid, j in p["track"]:
            assert images[iid]["ids"][j] == pid


def test_training_images_are_renders_at_the_colmap_poses(tiny) -> None:
    cfg, info = tiny
    world = build_world(cfg)
    images = parse_images(info.paths["sparse"] / "images.txt")
    im = images[2]
    png = cv2.imread(str(info.paths["images"] / im["name"]))[:, :, ::-1]
    r = world.render(info.camera, _T_cam_world(im["q"], im["t"]), supersample=cfg.supersample)
    np.testing.assert_array_equal(png, r.rgb)


def test_query_ground_truth_files(tiny) -> None:
    cfg, info = tiny
    q = info.paths["queries"]
    assert parse_cameras(q / "cameras.txt") == parse_cameras(info.paths["sparse"] / "cameras.txt")
    qimgs = parse_images(q / "images.txt")
    assert [im["name"] for im in qimgs.values()] == [f"query_{i:04d}.png" for i in range(4)]
    train = parse_images(info.paths["sparse"] / "images.txt")
    train_centres = np.array([camera_centre(im) for im in train.values()])
    for im, (_name, T, _) in zip(qimgs.values(), info.queries):
        np.testing.assert_allclose(_T_cam_world(im["q"], im["t"]), T, atol=1e-9)
        # Held out: no training view within 2 m of a query position.
        assert np.min(np.linalg.norm(train_centres - camera_centre(im), axis=1)) > 2.0
        qimg = cv2.imread(str(q / "images" / im["name"]))
        for t in train.values():
            assert not np.array_equal(qimg, cv2.imread(str(info.paths["images"] / t["name"])))


def camera_centre(im: dict) -> np.ndarray:
    R = quat_to_rotmat(im["q"])
    return -R.T @ im["t"]


def test_flight_bag_with_rosbags_reader(tiny) -> None:
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    cfg, info = tiny
    ts = get_typestore(Stores.ROS2_JAZZY)
    qimgs = parse_images(info.paths["queries"] / "images.txt")
    by_topic: dict[str, list] = {}
    with Reader(info.paths["bag"]) as reader:
        for conn, t_ns, raw in reader.messages():
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            assert stamp == t_ns
            by_topic.setdefault(conn.topic, []).append((stamp, msg))
    assert set(by_topic) == {"/camera/image_raw", "/camera/camera_info", "/ground_truth/pose", "/prior/pose"}
    stamps = [s for s, _ in by_topic["/camera/image_raw"]]
    assert stamps == [cfg.start_stamp_ns + i * 500_000_000 for i in range(4)]  # 2 Hz, time order
    for topic in by_topic:
        assert [s for s, _ in by_topic[topic]] == stamps, topic
    for k, ((_, img), (_, info_msg), (_, gt), (_, prior)) in enumerate(zip(
            by_topic["/camera/image_raw"], by_topic["/camera/camera_info"], by_topic["/ground_truth/pose"],
            by_topic["/prior/pose"])):
        assert img.encoding == "rgb8" and img.header.frame_id == "camera_optical"
        rgb = np.asarray(img.data).reshape(120, 160, 3)
        png = cv2.imread(str(info.paths["query_images"] / f"query_{k:04d}.png"))[:, :, ::-1]
        np.testing.assert_array_equal(rgb, png)
        assert info_msg.distortion_model == "plumb_bob"
        np.testing.assert_allclose(info_msg.k, [120, 0, 83.0, 0, 120, 56.5, 0, 0, 1])
        np.testing.assert_allclose(info_msg.d, [-0.08, 0.01, 0.0005, -0.0003, 0.0])
        assert gt.header.frame_id == "map"
        o, p = gt.pose.orientation, gt.pose.position
        T_wc = np.eye(4)
        T_wc[:3, :3] = quat_to_rotmat([o.w, o.x, o.y, o.z])
        T_wc[:3, 3] = [p.x, p.y, p.z]
        im = qimgs[k + 1]
        np.testing.assert_allclose(T_wc, invert_pose(_T_cam_world(im["q"], im["t"])), atol=1e-9)
        cov = np.asarray(prior.pose.covariance).reshape(6, 6)
        assert cov[0, 0] == pytest.approx(25.0) and cov[3, 3] == pytest.approx(math.radians(2.0) ** 2)
        pp = prior.pose.pose.position
        assert 0 < np.linalg.norm([pp.x - p.x, pp.y - p.y, pp.z - p.z]) < 30  # noisy, sigma 5 m


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # mcap_ros2.reader's own deprecation notice
def test_flight_bag_with_mcap_ros2(tiny) -> None:
    from mcap_ros2.reader import read_ros2_messages

    cfg, info = tiny
    mcap_file = next(info.paths["bag"].glob("*.mcap"))
    counts: dict[str, int] = {}
    for m in read_ros2_messages(str(mcap_file)):
        counts[m.channel.topic] = counts.get(m.channel.topic, 0) + 1
        assert m.log_time_ns == m.ros_msg.header.stamp.sec * 1_000_000_000 + m.ros_msg.header.stamp.nanosec
    assert counts == {"/camera/image_raw": 4, "/camera/camera_info": 4, "/ground_truth/pose": 4, "/prior/pose": 4}


def test_same_seed_same_files_other_seed_different(tmp_path: Path) -> None:
    small = dict(TINY, num_train=2, num_query=2, width=64, height=48, fx=48.0, cx=32.0, cy=24.0, spacing=1.0,
                 area=60.0, buildings=False, distortion=())
    a = generate_scene(SceneConfig(**small), tmp_path / "a")
    b = generate_scene(SceneConfig(**small), tmp_path / "b")
    c = generate_scene(SceneConfig(**dict(small, seed=4)), tmp_path / "c")
    for rel in ["scene.ply", "sparse/0/images.txt", "sparse/0/points3D.txt", "queries/images.txt",
                "images/train_0001.png", "queries/images/query_0001.png"]:
        assert (a.out_dir / rel).read_bytes() == (b.out_dir / rel).read_bytes(), rel
    assert (a.out_dir / "scene.ply").read_bytes() != (c.out_dir / "scene.ply").read_bytes()
    assert (a.out_dir / "images/train_0000.png").read_bytes() != (c.out_dir / "images/train_0000.png").read_bytes()


def test_photometric_queries_differ_from_clean_ones(tmp_path: Path) -> None:
    small = dict(TINY, num_train=2, num_query=2, width=64, height=48, fx=48.0, cx=32.0, cy=24.0, spacing=1.0,
                 area=60.0, buildings=False, distortion=())
    clean = generate_scene(SceneConfig(**small), tmp_path / "clean")
    photo = generate_scene(SceneConfig(**dict(small, photometric=True)), tmp_path / "photo")
    for (n1, T1, _), (n2, T2, _) in zip(clean.queries, photo.queries):
        np.testing.assert_array_equal(T1, T2)  # same geometry
        a = cv2.imread(str(clean.paths["query_images"] / f"{n1}.png")).astype(int)
        b = cv2.imread(str(photo.paths["query_images"] / f"{n2}.png")).astype(int)
        assert np.abs(a - b).mean() > 2.0


def test_existing_output_refused_and_interrupted_run_leaves_nothing(tmp_path: Path, monkeypatch) -> None:
    small = dict(TINY, num_train=2, num_query=2, width=64, height=48, fx=48.0, cx=32.0, cy=24.0, spacing=1.0,
                 area=60.0, buildings=False, distortion=())
    out = tmp_path / "s"
    generate_scene(SceneConfig(**small), out)
    with pytest.raises(SceneError, match="already exists"):
        generate_scene(SceneConfig(**small), out)

    calls = {"n": 0}
    real = scene_mod.render_view

    def failing_render(*a, **kw):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # like Ctrl-C in the middle of the query renders
        return real(*a, **kw)

    monkeypatch.setattr(scene_mod, "render_view", failing_render)
    with pytest.raises(KeyboardInterrupt):
        generate_scene(SceneConfig(**small), tmp_path / "t")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"], "an interrupted run left files behind"
    # --force replaces a complete scene only once the new one is complete; the old one survives a failure.
    calls["n"] = 0
    with pytest.raises(KeyboardInterrupt):
        generate_scene(SceneConfig(**dict(small, seed=9)), out, force=True)
    assert load_scene(out).config.seed == 3
    monkeypatch.setattr(scene_mod, "render_view", real)
    generate_scene(SceneConfig(**dict(small, seed=9)), out, force=True)
    assert load_scene(out).config.seed == 9
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]


def test_config_errors_name_the_parameter() -> None:
    with pytest.raises(SceneError, match="altitude"):
        SceneConfig(altitude=-1)
    with pytest.raises(SceneError, match="distortion"):
        SceneConfig(distortion=(0.1,) * 6)
    with pytest.raises(SceneError, match="tilt_deg"):
        SceneConfig(tilt_deg=85)
    cam = SceneConfig(distortion=(-0.1, 0.0, 0.0, 0.0, 0.01)).camera_model()
    assert cam.model == "FULL_OPENCV" and cam.params[8] == 0.01
    assert SceneConfig().camera_model().model == "PINHOLE"


def test_cli(tmp_path: Path, capsys) -> None:
    args = ["--out", str(tmp_path / "cli"), "--area", "60", "--altitude", "25", "--width", "64", "--height", "48",
            "--num-train", "2", "--num-query", "2", "--spacing", "1", "--seed", "5", "--distortion=-0.05,0.01",
            "--cx", "30.5", "--tilt-deg", "20", "--no-prior", "--quiet", "--storage", "sqlite3"]
    assert synth_main(args) == 0
    assert "2 training views, 2 queries" in capsys.readouterr().out
    info = load_scene(tmp_path / "cli")
    assert info.camera.model == "OPENCV" and info.camera.cx == 30.5 and info.config.tilt_deg == 20
    assert list((tmp_path / "cli" / "flight_bag").glob("*.db3"))
    meta = yaml.safe_load((tmp_path / "cli" / "flight_bag" / "metadata.yaml").read_text())
    topics = {t["topic_metadata"]["name"] for t in meta["rosbag2_bagfile_information"]["topics_with_message_count"]}
    assert "/prior/pose" not in topics and "/ground_truth/pose" in topics
    assert synth_main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hi2gsloc-synth: error:") and "already exists" in err and "\n" not in err
    assert synth_main(["--out", str(tmp_path / "x"), "--texture", str(tmp_path / "none.png"), "--quiet"]) == 2
    assert "none.png does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        synth_main(["--out", str(tmp_path / "y"), "--distortion", "a,b"])


def test_scene_gaussians_render_like_the_true_surface(tiny) -> None:
    """The PLY is a usable 3DGS of the scene: the project's rasterizer renders it close to the ray-cast image,
    fully opaque, with the true depth (checks quaternion order, scale and colour conventions end to end)."""
    from hi2gsloc_ros.geometry.camera import PinholeCamera
    from hi2gsloc_ros.map.gaussians import read_ply
    from hi2gsloc_ros.render.rasterizer import render_cloud

    cfg, info = tiny
    world = build_world(cfg)
    cloud = read_ply(info.paths["ply"])
    from hi2gsloc_ros.synthetic.flight import view_pose

    cam = PinholeCamera(60.0, 60.0, 40.0, 30.0, 80, 60)  # 0.5 m per pixel at 30 m: the Gaussian spacing
    # A central view (training views reach the area's edge, beyond which there are no Gaussians).
    T = view_pose(np.array([2.0, -3.0, float(world.terrain.height(np.array([2.0]), np.array([-3.0]))[0])]),
                  30.0, 40.0, 10.0)
    ref = world.render(cam, T, supersample=3)
    out = render_cloud(cloud, cam, T)
    rgb = out.rgb.detach().numpy()
    psnr = -10 * np.log10(np.mean((rgb - ref.rgb / 255.0) ** 2))
    assert psnr > 24.0, psnr
    assert out.alpha.detach().numpy().min() > 0.9
    assert np.median(np.abs(out.depth.detach().numpy() - ref.depth)) < 0.2


def test_depth_jitter_is_bounded_seeded_and_renders_on_the_surface() -> None:
    """Ground Gaussians move along their normal by U(-j, j) x spacing, lowered by jitter_front_offset (surface.py:
    the jitter removes the texture shift of overlapping opaque discs on slopes, the offset the height its front
    discs would add); walls are not moved; the same seed gives the same cloud."""
    from hi2gsloc_ros.synthetic.surface import jitter_front_offset, sample_surface_gaussians

    world = build_world(SceneConfig(**{**TINY, "buildings": False}))
    ext = (-20.0, -20.0, 20.0, 20.0)
    flat = sample_surface_gaussians(world.terrain, world.texture, ext, 0.5)
    a = sample_surface_gaussians(world.terrain, world.texture, ext, 0.5, depth_jitter=0.75, seed=4)
    b = sample_surface_gaussians(world.terrain, world.texture, ext, 0.5, depth_jitter=0.75, seed=4)
    np.testing.assert_array_equal(a.means, b.means)
    normals = world.terrain.normal(flat.means[:, 0], flat.means[:, 1])
    d = a.means - flat.means
    along = np.sum(d * normals, axis=1)
    np.testing.assert_allclose(d, along[:, None] * normals, atol=1e-5)  # only along the normal (float32 means)
    front = jitter_front_offset(0.75) * 0.5
    assert 0.1 < front < 0.25  # about 0.35 spacings (measured when it was introduced)
    assert np.abs(along + front).max() <= 0.375 + 1e-5 and abs(along.mean() + front) < 0.01
    assert abs(along.std() - 0.375 / np.sqrt(3)) < 0.01  # uniform on [-0.375, 0.375] - front
    np.testing.assert_array_equal(a.sh, flat.sh)  # colours stay those of the cell
    with pytest.raises(ValueError, match="depth_jitter"):
        sample_surface_gaussians(world.terrain, world.texture, ext, 0.5, depth_jitter=-1.0)
    assert jitter_front_offset(0.0) == 0.0


@pytest.mark.parametrize("tilt_deg", [0.0, 29.0])
def test_jittered_discs_render_on_their_plane(tilt_deg) -> None:
    """A plane of discs jittered and lowered as sample_surface_gaussians does (another seed than the one
    jitter_front_offset measured with) renders on the plane: within 0.03 spacings nadir, 0.06 at 29° off it (seen
    at an angle the front discs of a jittered stack are a little lower than from above: +0.04, three seeds);
    unlowered it renders 0.35 spacings above it."""
    from hi2gsloc_ros.render.rasterizer import render
    from hi2gsloc_ros.synthetic.surface import jitter_front_offset

    from ..render.test_rasterizer import _disc_plane

    tol = 0.03 if tilt_deg == 0.0 else 0.06
    for lowered, (lo, hi) in ((False, (-0.45, -0.25)), (True, (-tol, tol))):
        cloud, cam, V, truth = _disc_plane(math.radians(tilt_deg), jitter=0.75, seed=5)
        if lowered:
            cloud[0][:, 2] -= jitter_front_offset(0.75)
        out = render(*cloud, camera=cam, viewmat=V, backend="cpu")
        solid = out.alpha.numpy() > 0.85
        assert lo < float(np.median(out.depth.numpy()[solid] - truth[solid])) < hi
