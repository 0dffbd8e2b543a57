import struct

import numpy as np
import pytest

from hi2gsloc_ros.formats.colmap import (
    ColmapError,
    ColmapImage,
    ColmapModel,
    Point3D,
    detect_model_format,
    read_cameras_text,
    read_model,
    write_model_binary,
    write_model_text,
)
from hi2gsloc_ros.geometry.camera import CameraModel
from hi2gsloc_ros.geometry.poses import look_at, qvec_tvec_from_pose


def small_model():
    cams = {
        1: CameraModel("SIMPLE_RADIAL", 100, 80, [90.0, 50.0, 40.0, -0.01]),
        3: CameraModel("OPENCV", 120, 90, [100.0, 101.0, 60.5, 45.25, -0.1, 0.01, 0.001, -0.002]),
        4: CameraModel("PINHOLE", 64, 48, [50, 50, 32, 24]),
    }
    q1, t1 = qvec_tvec_from_pose(look_at([0, 0, 10], [0, 0, 0], up=[0, 1, 0]))
    q2, t2 = qvec_tvec_from_pose(look_at([1, 2, 9], [0.5, 0, 0]))
    imgs = {
        5: ColmapImage(5, q1, t1, 1, "a/img_5.jpg", [[10.5, 20.25], [30.0, 40.0]], [7, -1]),
        9: ColmapImage(9, q2, t2, 3, "img_9.png"),  # no 2D points: an empty POINTS2D line
        10: ColmapImage(10, q1, t1 + 0.1, 4, "img_10.png", [[1.0, 2.0]], [8]),
    }
    pts = {
        7: Point3D(7, [0.1, 0.2, 0.3], [255, 0, 10], 0.5, [5], [0]),
        8: Point3D(8, [-1.0, 2.0, 1e-3], [1, 2, 3], 1.25, [10, 5], [0, 1]),
    }
    return ColmapModel(cams, imgs, pts)


def assert_models_equal(a, b):
    assert list(a.cameras) == list(b.cameras)
    for cid in a.cameras:
        assert a.cameras[cid] == b.cameras[cid]
    assert list(a.images) == list(b.images)
    for iid, im in a.images.items():
        other = b.images[iid]
        assert (im.name, im.camera_id) == (other.name, other.camera_id)
        np.testing.assert_array_equal(im.qvec, other.qvec)
        np.testing.assert_array_equal(im.tvec, other.tvec)
        np.testing.assert_array_equal(im.xys, other.xys)
        np.testing.assert_array_equal(im.point3D_ids, other.point3D_ids)
    assert list(a.points3D) == list(b.points3D)
    # Stacked comparisons: one np.testing call per field keeps the 28k-point real model fast.
    pa, pb = list(a.points3D.values()), list(b.points3D.values())
    np.testing.assert_array_equal(a.points_xyz(), b.points_xyz())
    np.testing.assert_array_equal(a.points_rgb(), b.points_rgb())
    assert [p.error for p in pa] == [p.error for p in pb]
    for field in ("image_ids", "point2D_idxs"):
        assert [len(getattr(p, field)) for p in pa] == [len(getattr(p, field)) for p in pb]
        if pa:
            np.testing.assert_array_equal(np.concatenate([getattr(p, field) for p in pa]),
                                          np.concatenate([getattr(p, field) for p in pb]))


@pytest.mark.parametrize("writer, ext", [(write_model_text, ".txt"), (write_model_binary, ".bin")])
def test_roundtrip(tmp_path, writer, ext):
    model = small_model()
    writer(model, tmp_path)
    assert detect_model_format(tmp_path) == ext
    back = read_model(tmp_path)
    assert_models_equal(model, back)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{n}{ext}" for n in ("cameras", "images", "points3D"))


def test_text_to_binary_to_text(tmp_path):
    model = small_model()
    write_model_binary(read_model(write_model_text(model, tmp_path / "t")), tmp_path / "b")
    write_model_text(read_model(tmp_path / "b"), tmp_path / "t2")
    assert (tmp_path / "t" / "images.txt").read_text() == (tmp_path / "t2" / "images.txt").read_text()
    assert_models_equal(model, read_model(tmp_path / "t2"))


def test_binary_reader_against_hand_packed_bytes(tmp_path):
    # One PINHOLE camera (model id 1), one image with one observation, one point: COLMAP's byte layout.
    (tmp_path / "cameras.bin").write_bytes(
        struct.pack("<Q", 1) + struct.pack("<iiQQ", 2, 1, 640, 480) + struct.pack("<4d", 500, 510, 320, 240)
    )
    (tmp_path / "images.bin").write_bytes(
        struct.pack("<Q", 1)
        + struct.pack("<i", 11) + struct.pack("<4d", 1, 0, 0, 0) + struct.pack("<3d", 1, 2, 3) + struct.pack("<i", 2)
        + b"frame.jpg\0" + struct.pack("<Q", 1) + struct.pack("<ddq", 12.5, 7.25, 99)
    )
    (tmp_path / "points3D.bin").write_bytes(
        struct.pack("<Q", 1) + struct.pack("<Q", 99) + struct.pack("<3d", 4, 5, 6) + bytes([10, 20, 30])
        + struct.pack("<d", 0.75) + struct.pack("<Q", 1) + struct.pack("<ii", 11, 0)
    )
    m = read_model(tmp_path)
    assert m.cameras[2] == CameraModel("PINHOLE", 640, 480, [500, 510, 320, 240])
    im = m.images[11]
    assert im.name == "frame.jpg" and im.camera_id == 2
    np.testing.assert_array_equal(im.T_cam_world[:3, 3], [1, 2, 3])
    np.testing.assert_array_equal(im.xys, [[12.5, 7.25]])
    assert im.point3D_ids.tolist() == [99]
    p = m.points3D[99]
    assert p.rgb.tolist() == [10, 20, 30] and p.error == 0.75 and p.image_ids.tolist() == [11]
    # And our writer produces exactly these bytes.
    write_model_binary(m, tmp_path / "w")
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (tmp_path / "w" / name).read_bytes() == (tmp_path / name).read_bytes(), name


def test_real_caliterra_model(shared_data, tmp_path):
    path = shared_data / "caliterra" / "sparse" / "0"
    model = read_model(path)
    assert len(model.images) == 60 and len(model.cameras) == 1
    cam = model.cameras[1]
    assert (cam.model, cam.width, cam.height) == ("SIMPLE_RADIAL", 1000, 750)
    assert len(model.points3D) == 28332
    # Reprojection of each observed point agrees with COLMAP's own mean error: checks poses, the camera model
    # and the pixel convention together.
    errs = []
    for p in list(model.points3D.values())[::50]:
        for iid, idx in zip(p.image_ids, p.point2D_idxs):
            im = model.images[iid]
            assert im.point3D_ids[idx] == p.id
            X = im.T_cam_world @ np.append(p.xyz, 1.0)
            errs.append(np.linalg.norm(cam.project(X[None, :3])[0] - im.xys[idx]))
    assert np.mean(errs) < 2.0 and np.median(errs) < 1.5
    # Undistorting the model keeps reprojections consistent with the pinhole camera.
    und = model.undistorted()
    assert und.cameras[1].model == "PINHOLE" and und.cameras[1].pinhole() == cam.pinhole()
    p = next(iter(model.points3D.values()))
    for iid, idx in zip(p.image_ids, p.point2D_idxs):
        im, im_u = model.images[iid], und.images[iid]
        X = (im.T_cam_world @ np.append(p.xyz, 1.0))[:3]
        d_dist = cam.project(X[None])[0] - im.xys[idx]
        d_pin = und.cameras[1].project(X[None])[0] - im_u.xys[idx]
        np.testing.assert_allclose(d_pin, d_dist, atol=0.05)  # same residual, ~px-level distortion removed
    # Text -> binary -> text keeps every bit.
    write_model_binary(model, tmp_path / "bin")
    assert_models_equal(model, read_model(tmp_path / "bin"))
    write_model_text(model, tmp_path / "txt")
    assert_models_equal(model, read_model(tmp_path / "txt"))


def write_text_model(tmp_path, cameras=None, images=None, points=None):
    model = small_model()
    write_model_text(model, tmp_path)
    for name, text in (("cameras.txt", cameras), ("images.txt", images), ("points3D.txt", points)):
        if text is not None:
            (tmp_path / name).write_text(text)
    return tmp_path


def test_missing_files(tmp_path):
    with pytest.raises(ColmapError, match=r"COLMAP model folder does not exist"):
        read_model(tmp_path / "nope")
    write_text_model(tmp_path)
    (tmp_path / "points3D.txt").unlink()
    with pytest.raises(ColmapError, match=r"no complete COLMAP model .*points3D\.txt"):
        read_model(tmp_path)
    with pytest.raises(ColmapError, match=r"points3D\.txt: missing COLMAP model file"):
        read_model(tmp_path, ext=".txt")


@pytest.mark.parametrize(
    "which, text, match",
    [
        ("cameras", "# c\n1 PINHOLE 100 80 50 50 40\n", r"cameras\.txt:2: camera 1: params: PINHOLE takes 4"),
        ("cameras", "1 OPENCV_FISHEYE 100 80 1 1 1 1 0 0 0 0\n",
         r"cameras\.txt:1: camera 1: model: COLMAP camera model OPENCV_FISHEYE is not supported"),
        ("cameras", "1 PINHOLE 100 eighty 50 50 40 40\n", r"cameras\.txt:1: malformed camera width/height"),
        ("images", "# h\n# h\n5 1 0 0 0 0 0 0 1 a.jpg\n1.0 2.0\n",
         r"images\.txt:4: POINTS2D line of image 5 has 2 values"),
        ("images", "5 1 0 0 0 0 0 1 a.jpg\n\n", r"images\.txt:1: image line needs"),
        ("images", "5 1 0 0 x 0 0 0 1 a.jpg\n\n", r"images\.txt:1: malformed image pose"),
        ("points", "7 0.1 0.2 0.3 255 0 10 0.5 5\n", r"points3D\.txt:1: point line needs"),
        ("points", "7 0.1 0.2 0.3 256 0 10 0.5 5 0\n",
         r"points3D\.txt:1: point 7 colour \[256, 0, 10\] is outside 0\.\.255"),
    ],
)
def test_malformed_text(tmp_path, which, text, match):
    write_text_model(tmp_path, **{which: text})
    with pytest.raises(ColmapError, match=match):
        read_model(tmp_path)


def test_empty_points2d_line_at_end_without_newline(tmp_path):
    write_text_model(tmp_path, cameras="1 PINHOLE 10 10 5 5 5 5\n", images="5 1 0 0 0 0 0 0 1 a.jpg\n", points="")
    model = read_model(tmp_path)
    assert model.images[5].xys.shape == (0, 2) and model.points3D == {}


def test_empty_model_and_dangling_camera(tmp_path):
    write_text_model(tmp_path, images="# nothing registered\n")
    with pytest.raises(ColmapError, match=r"empty COLMAP model \(no registered images\)"):
        read_model(tmp_path)
    write_text_model(tmp_path, images="5 1 0 0 0 0 0 0 42 a.jpg\n\n")
    with pytest.raises(ColmapError, match=r"image 5 \(a\.jpg\) refers to camera 42"):
        read_model(tmp_path)


def test_binary_errors(tmp_path):
    write_model_binary(small_model(), tmp_path)
    data = (tmp_path / "images.bin").read_bytes()
    (tmp_path / "images.bin").write_bytes(data[:-5])
    with pytest.raises(ColmapError, match=r"images\.bin: truncated at byte \d+ while reading the points of image 10"):
        read_model(tmp_path)
    (tmp_path / "images.bin").write_bytes(data + b"xx")
    with pytest.raises(ColmapError, match=r"images\.bin: 2 unexpected trailing bytes"):
        read_model(tmp_path)
    (tmp_path / "images.bin").write_bytes(data)
    (tmp_path / "cameras.bin").write_bytes(struct.pack("<Q", 1) + struct.pack("<iiQQ", 1, 5, 10, 10) + bytes(64))
    with pytest.raises(ColmapError,
                       match=r"cameras\.bin: camera 1: COLMAP camera model OPENCV_FISHEYE is not supported"):
        read_model(tmp_path)
    (tmp_path / "cameras.bin").write_bytes(struct.pack("<Q", 1) + struct.pack("<iiQQ", 1, 77, 10, 10))
    with pytest.raises(ColmapError, match=r"cameras\.bin: camera 1 has unknown model id 77"):
        read_model(tmp_path)


def test_read_cameras_text_alone(tmp_path):
    (tmp_path / "cameras.txt").write_text("1 SIMPLE_PINHOLE 64 48 50 32 24\n2 PINHOLE 64 48 50 51 32 24\n")
    cams = read_cameras_text(tmp_path / "cameras.txt")
    assert cams[1].pinhole().fy == 50 and cams[2].pinhole().fy == 51
    with pytest.raises(ColmapError, match=r"cams\.txt: missing COLMAP model file"):
        read_cameras_text(tmp_path / "cams.txt")
