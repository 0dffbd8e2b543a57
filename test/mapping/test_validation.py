import cv2
import numpy as np
import pytest

from hi2gsloc_ros.formats.colmap import ColmapModel, write_model_text
from hi2gsloc_ros.geometry.camera import CameraModel
from hi2gsloc_ros.map.gaussians import GaussianCloud, write_ply
from hi2gsloc_ros.mapping.validation import (
    InputValidationError,
    check_camera_models,
    check_images_present,
    check_model_not_empty,
    check_ply_matches_model,
    load_model_checked,
    validate_build_inputs,
)

from .test_partition import grid_model


def one_line(excinfo) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg
    return msg


@pytest.fixture
def scene(tmp_path):
    """A 3 × 2 camera model written as text, with 64 × 64 images (the camera's size)."""
    model = grid_model(nx=3, ny=2)
    model.cameras[1] = CameraModel("SIMPLE_RADIAL", 64, 64, [32.0, 32.0, 32.0, -0.01])
    sparse, images = tmp_path / "sparse", tmp_path / "images"
    write_model_text(model, sparse)
    images.mkdir()
    for im in model.images.values():
        cv2.imwrite(str(images / im.name), np.full((64, 64, 3), 128, np.uint8))
    return model, sparse, images


def cloud_at(xyz):
    n = len(xyz)
    return GaussianCloud(means=xyz, quats=np.tile([1.0, 0, 0, 0], (n, 1)), log_scales=np.zeros((n, 3)),
                         opacity_logits=np.zeros(n), sh=np.zeros((n, 1, 3)))


def test_valid_inputs_pass(scene, tmp_path):
    model, sparse, images = scene
    ply = write_ply(tmp_path / "scene.ply", cloud_at(model.points_xyz() + 0.01))
    loaded = validate_build_inputs(sparse, images, ply)
    assert len(loaded.images) == len(model.images)


def test_missing_images_listed(scene):
    model, sparse, images = scene
    names = sorted(im.name for im in model.images.values())
    for n in names[:4]:
        (images / n).unlink()
    with pytest.raises(InputValidationError, match=r"4 of 6 images .* missing from .*img_001.png, img_002.png, "
                                                  r"img_003.png, \.\.\.") as e:
        check_images_present(model, images)
    one_line(e)
    with pytest.raises(InputValidationError, match="does not exist"):
        check_images_present(model, images / "nope")


def test_image_size_mismatch(scene):
    model, sparse, images = scene
    first = next(iter(model.images.values())).name
    cv2.imwrite(str(images / first), np.zeros((32, 32, 3), np.uint8))
    with pytest.raises(InputValidationError, match=r"image is 32x32 but its camera 1 is 64x64"):
        check_images_present(model, images)


def test_unsupported_camera_model(scene):
    model, sparse, images = scene
    text = (sparse / "cameras.txt").read_text().replace("SIMPLE_RADIAL", "OPENCV_FISHEYE")
    text = text.replace("32.0 32.0 32.0 -0.01", "32.0 32.0 32.0 32.0 0.0 0.0 0.0 0.0")
    (sparse / "cameras.txt").write_text(text)
    with pytest.raises(InputValidationError, match="OPENCV_FISHEYE is not supported") as e:
        load_model_checked(sparse)
    one_line(e)


def test_camera_reference_checked():
    model = grid_model(nx=2, ny=1)
    next(iter(model.images.values())).camera_id = 7
    with pytest.raises(InputValidationError, match="refers to camera 7"):
        check_camera_models(model)


def test_empty_model(scene):
    model, sparse, images = scene
    with pytest.raises(InputValidationError, match="no 3D points"):
        check_model_not_empty(ColmapModel(model.cameras, model.images, {}))
    with pytest.raises(InputValidationError, match="no registered images"):
        check_model_not_empty(ColmapModel(model.cameras, {}, {}))
    # An images.txt with no images: read_model's own error, as one line.
    (sparse / "images.txt").write_text("# no images\n")
    with pytest.raises(InputValidationError, match="no registered images") as e:
        load_model_checked(sparse)
    one_line(e)
    with pytest.raises(InputValidationError, match="model folder does not exist"):
        load_model_checked(sparse.parent / "missing")


def test_ply_in_other_units_or_frame():
    model = grid_model(nx=3, ny=2)
    xyz = model.points_xyz()
    stats = check_ply_matches_model(cloud_at(xyz * 1.1 + 0.3), model)
    assert stats["scale_ratio"] == pytest.approx(1.1, rel=0.02) and stats["offset"] < 0.1
    with pytest.raises(InputValidationError, match=r"different units: .*ratio of 100") as e:
        check_ply_matches_model(cloud_at(xyz * 100.0), model)  # centimetres vs metres
    one_line(e)
    with pytest.raises(InputValidationError, match=r"different units: .*ratio of 0.0254"):
        check_ply_matches_model(cloud_at(xyz * 0.0254), model)
    with pytest.raises(InputValidationError, match="different frames"):
        check_ply_matches_model(cloud_at(xyz + np.array([500.0, -200.0, 0.0])), model)  # e.g. UTM vs local
    # Floaters in a trained 3DGS do not trip the robust statistics.
    floaters = np.random.default_rng(0).uniform(-1e4, 1e4, (20, 3))
    check_ply_matches_model(cloud_at(np.r_[xyz, floaters]), model)


def test_unreadable_ply(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"not a ply")
    with pytest.raises(InputValidationError, match="3DGS PLY") as e:
        check_ply_matches_model(bad, grid_model(nx=2, ny=1))
    one_line(e)
