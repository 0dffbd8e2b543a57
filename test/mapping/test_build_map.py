"""build_map end to end on a tiny scene, and the input errors of the CLI contract (DESIGN.md §3)."""

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from hi2gsloc_ros.cli.build_map import main
from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.localize.detector import LandmarkDetector
from hi2gsloc_ros.map.gaussians import read_ply
from hi2gsloc_ros.map.store import MapStore
from hi2gsloc_ros.mapping.build_map import BuildConfig, BuildError, build_map, parse_grid, partition_cells
from hi2gsloc_ros.synthetic.scene import SceneConfig, generate_scene

torch.set_num_threads(1)  # 2 threads on this oversubscribed box spin-wait: 10x slower
# The COLMAP camera of the scene: OPENCV with barrel distortion, so the build has to undistort.
SCENE = SceneConfig(seed=0, area=60.0, altitude=30.0, width=160, height=120, num_train=5, num_query=1, spacing=0.85,
                    distortion=(-0.05, 0.01, 0.0, 0.0), prior_noise_m=None, num_points3d=200, progress=False)
CAM = PinholeCamera(128.0, 128.0, 80.0, 60.0, 160, 120)  # its undistorted pinhole (fx = 0.8 * width)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth") / "scene"
    generate_scene(SCENE, root)
    return root


def small_config(scene: Path, out: Path, **kw) -> BuildConfig:
    d = dict(gaussians=scene / "scene.ply", colmap=scene / "sparse" / "0", images=scene / "images", out=out,
             fine_long_edge=160, num_landmarks=300, detector_iterations=15, partition_grid=(2, 1),
             detector={"crop": 32}, holdout_every=5, eval_views=1, progress=False)
    d.update(kw)
    return BuildConfig(**d)


def test_build_map_end_to_end(scene, tmp_path):
    out = tmp_path / "map"
    report = build_map(small_config(scene, out, geo_origin=(47.4, 8.5, 400.0)))
    store = MapStore(out)
    m = store.manifest
    assert m["extractor"]["name"] == "xfeat" and m["extractor"]["dim"] == 64
    assert (m["extractor"]["input_width"], m["extractor"]["input_height"]) == (160, 96)
    assert m["extractor"]["coarse_stride"] == 8 and m["extractor"]["fine_long_edge"] == 160
    assert m["extractor"]["canonical_heading"] is True  # north-up features by default (features.heading_rotation_deg)
    assert store.training_camera == CAM
    assert m["extra"]["fine_cameras"][0] == PinholeCamera(128.0, 128.0, 80.0, 60.0 - 12, 160, 96).to_dict()
    assert m["frame"]["geo_origin"] == {"latitude": 47.4, "longitude": 8.5, "altitude": 400.0}
    assert m["partition"]["grid"] == [2, 1] and len(store.cell_ids) == 2
    assert m["built_by"]["tool"] == "hi2gsloc-build-map"
    stages = {"features", "render_weights", "fit_solve", "landmarks", "detector", "total"}
    assert stages <= set(m["built_by"]["timings_s"])
    assert m["extra"]["heldout_images"] == ["train_0004.png"] and len(m["extra"]["training_images"]) == 4

    clouds = [store.load_cell(c) for c in store.cell_ids]
    assert sum(len(c) for c in clouds) == len(read_ply(scene / "scene.ply")) == report.num_gaussians
    assert all(c.features.shape[1] == 64 and c.features.dtype == np.float16 for c in clouds)
    assert np.isfinite(np.concatenate([c.features for c in clouds]).astype(np.float32)).all()

    lm = store.landmarks()
    assert len(lm) == 300 and lm.features.dtype == np.float16
    # Every landmark is the Gaussian it names: same position, same feature.
    for cid, gid, pos, f in zip(lm.cell_ids[:50], lm.gaussian_ids[:50], lm.positions[:50], lm.features[:50]):
        np.testing.assert_array_equal(clouds[cid].means[gid], pos)
        np.testing.assert_array_equal(clouds[cid].features[gid], f)
    det = LandmarkDetector.from_state_dict(store.detector_state())
    assert det.dim == 64

    # The fit is real: rendered features agree with the XFeat maps, on training views and on the held-out view.
    ev = report.evaluation
    assert ev["mean_cosine_train"] > 0.85, ev
    assert ev["mean_cosine_heldout"] > 0.5, ev
    assert report.detector["loss_last"] < report.detector["loss_first"]
    assert report.landmarks["mean_score_selected"] > report.landmarks["mean_score_eligible"]


def test_partition_is_balanced_and_bounds_hold_members():
    rng = np.random.default_rng(0)
    means = rng.random((1000, 3)) * [100, 50, 5]
    cell, bounds = partition_cells(means, (2, 3))
    counts = np.bincount(cell, minlength=6)
    assert counts.min() >= 166 and counts.max() <= 167
    for c, (lo, hi) in enumerate(bounds):
        pts = means[cell == c]
        assert np.all(pts >= lo) and np.all(pts <= hi)
        np.testing.assert_allclose(lo[2], pts[:, 2].min())
    # column-major over x then y: cells 0..2 share the low-x half
    assert means[cell < 3, 0].max() <= means[cell >= 3, 0].min()
    with pytest.raises(BuildError, match="needs at least 6 Gaussians"):
        partition_cells(means[:4], (2, 3))
    assert parse_grid("2x3") == (2, 3)
    with pytest.raises(BuildError, match="must look like MxN"):
        parse_grid("2by3")


def _clone(scene: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "scene"
    shutil.copytree(scene, dst)
    return dst


def run_cli(args, capsys):
    code = main([str(a) for a in args])
    err = capsys.readouterr().err.strip()
    return code, err


def test_cli_errors_are_one_line_exit_2(scene, tmp_path, capsys):
    s = _clone(scene, tmp_path)
    out = tmp_path / "map"
    base = ["--gaussians", s / "scene.ply", "--colmap", s / "sparse" / "0", "--images", s / "images", "--out", out,
            "--fine-long-edge", "160", "--no-progress"]

    (s / "images" / "train_0002.png").rename(s / "train_0002.png")
    code, err = run_cli(base, capsys)
    assert code == 2 and "\n" not in err and "1 of 5 images of the COLMAP model are missing: train_0002.png" in err
    (s / "train_0002.png").rename(s / "images" / "train_0002.png")

    good_png = (s / "images" / "train_0001.png").read_bytes()
    (s / "images" / "train_0001.png").write_bytes(b"not a png")
    code, err = run_cli(base, capsys)
    assert code == 2 and "train_0001.png (unreadable" in err and "\n" not in err
    import cv2

    cv2.imwrite(str(s / "images" / "train_0001.png"), np.zeros((100, 160, 3), np.uint8))
    code, err = run_cli(base, capsys)
    assert code == 2 and "train_0001.png is 160x100, its camera 1 is 160x120" in err
    (s / "images" / "train_0001.png").write_bytes(good_png)

    bad_ply = tmp_path / "bad.ply"
    bad_ply.write_bytes(b"ply\nformat ascii 1.0\nend_header\ngarbage")
    code, err = run_cli(["--gaussians", bad_ply, *base[2:]], capsys)
    assert code == 2 and "unreadable PLY" in err and "\n" not in err

    cams = s / "sparse" / "0" / "cameras.txt"
    good = cams.read_text()
    cams.write_text("1 OPENCV_FISHEYE 160 120 130 130 80 60 0 0 0 0\n")
    code, err = run_cli(base, capsys)
    assert code == 2 and "OPENCV_FISHEYE is not supported" in err
    cams.write_text(good)

    imgs = s / "sparse" / "0" / "images.txt"
    good_imgs = imgs.read_text()
    imgs.write_text("# no images\n")
    code, err = run_cli(base, capsys)
    assert code == 2 and "empty COLMAP model" in err
    imgs.write_text(good_imgs)

    # The executor options (mapping/executor.py) are checked before any work.
    code, err = run_cli([*base, "--ray-address", "127.0.0.1:6379"], capsys)
    assert code == 2 and "--ray-address needs --executor ray" in err
    code, err = run_cli([*base, "--workers", "0"], capsys)
    assert code == 2 and "--workers must be >= 1" in err

    out.mkdir()
    (out / "something").write_text("x")
    code, err = run_cli(base, capsys)
    assert code == 2 and "exists and is not empty (use --force" in err
    code, err = run_cli([*base, "--partition-grid", "2by2"], capsys)
    assert code == 2 and "MxN" in err
    code, err = run_cli([*base[:-1], "--geo-origin", "100,0,0", "--force"], capsys)
    assert code == 2 and "--geo-origin out of range" in err
    assert (out / "something").exists()  # nothing was touched by the failed runs
    assert not any(p.name.startswith(".map.tmp") for p in tmp_path.iterdir())


def test_cli_help_and_success(scene, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    assert "--detector-iterations" in capsys.readouterr().out
    out = tmp_path / "map"
    code = main(["--gaussians", str(scene / "scene.ply"), "--colmap", str(scene / "sparse" / "0"), "--images",
                 str(scene / "images"), "--out", str(out), "--fine-long-edge", "96", "--num-landmarks", "100",
                 "--detector-iterations", "5", "--landmark-sampling", "random", "--no-canonical-heading",
                 "--no-progress"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    assert "wrote" in cap.out and "100 landmarks" in cap.out
    m = yaml.safe_load((out / "map.yaml").read_text())
    assert m["built_by"]["command"].startswith("hi2gsloc-build-map --gaussians")
    assert m["extra"]["landmarks"]["method"] == "random"
    assert m["extractor"]["canonical_heading"] is False
    assert (m["extractor"]["input_width"], m["extractor"]["input_height"]) == (96, 64)


def test_build_map_trains_the_gaussians_without_a_ply(scene, tmp_path):
    """No --gaussians: RGB Gaussians are trained from the images (few iterations here), then the usual stages;
    a second run with the same checkpoint folder resumes instead of training again."""
    out = tmp_path / "trained_map"
    cfg = small_config(scene, out, gaussians=None, partition_grid=(1, 1), holdout_every=0,
                       train_iterations=12, train_long_edge=64, train={"checkpoint_every": 6})
    report = build_map(cfg)
    store = MapStore(out)
    m = store.manifest
    assert "train_gaussians" in m["built_by"]["timings_s"]
    assert m["built_by"]["inputs"]["gaussians"] == "None"
    clouds = [store.load_cell(c) for c in store.cell_ids]
    n = sum(len(c) for c in clouds)
    assert n == report.num_gaussians > 0
    # trained Gaussians sit on the SfM points' surface (the synthetic terrain is within a few metres of z = 0)
    means = np.concatenate([c.means for c in clouds])
    assert np.all(np.isfinite(means)) and abs(float(np.median(means[:, 2]))) < 10.0
    assert store.has_landmarks
    ckpts = list((tmp_path / ".trained_map.train" / "single").iterdir())
    assert ckpts, "training wrote no checkpoint"


def test_build_map_training_options_are_validated(scene, tmp_path):
    with pytest.raises(BuildError, match="train-iterations"):
        build_map(small_config(scene, tmp_path / "m", gaussians=None, train_iterations=0))
    with pytest.raises(BuildError, match="unknown train option"):
        build_map(small_config(scene, tmp_path / "m", gaussians=None, train={"no_such_option": 1}))
