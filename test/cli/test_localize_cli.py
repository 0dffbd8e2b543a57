import json

import cv2
import pytest
import torch

from hi2gsloc_ros.cli.localize import main
from hi2gsloc_ros.geometry.poses import camera_center, pose_errors, pose_from_qvec_tvec, qvec_tvec_from_pose

from ..localize.tiny_scene import GSD, TRAIN_CAM, build_tiny_map, render_rgb, view_pose

torch.set_num_threads(2)

CAM_LINE = "1 PINHOLE 320 240 260 260 160 120\n"


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    tm = build_tiny_map(root / "map")
    images = root / "images"
    (images / "sub").mkdir(parents=True)
    poses = {"a.png": view_pose(2.0, -3.0, 40.0, 2.0, (1.0, -2.0)),
             "sub/b.jpg": view_pose(-6.0, 4.0, 39.0, -3.0, (0.0, 3.0))}
    for name, T in poses.items():
        img = render_rgb(tm.cloud, TRAIN_CAM, T)
        cv2.imwrite(str(images / name), img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 98])
    (images / "broken.png").write_bytes(b"not an image at all")
    (root / "cameras.txt").write_text("# one camera for all\n" + CAM_LINE)
    (root / "fast.yaml").write_text("localizer:\n  sparse:\n    detector: xfeat\n  dense:\n    num_iterations: 1\n")
    return root, tm, images, poses


def _run(root, *extra, out="res.jsonl", cameras="cameras.txt"):
    args = ["--map", str(root / "map"), "--images", str(root / "images"), "--cameras", str(root / cameras),
            "--out", str(root / out), "--config", str(root / "fast.yaml"), "--no-progress", *extra]
    return main(args)


def _lines(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


def test_writes_one_line_per_image(setup, capsys):
    root, _, _, poses = setup
    assert _run(root) == 0
    recs = {r["name"]: r for r in _lines(root / "res.jsonl")}
    assert sorted(recs) == ["a.png", "broken.png", "sub/b.jpg"]
    assert recs["broken.png"]["status"] == "failed" and "cannot read image" in recs["broken.png"]["reason"]
    assert "qvec" not in recs["broken.png"]
    for name, T in poses.items():
        r = recs[name]
        assert r["status"] == "valid", r["reason"]
        assert set(r) >= {"name", "status", "reason", "qvec", "tvec", "stages", "timings_ms"}
        assert set(r["timings_ms"]) >= {"features", "sparse", "dense", "total"}
        assert r["stages"]["sparse"]["num_inliers"] > 0 and len(r["stages"]["dense"]) == 1
        te, ae = pose_errors(pose_from_qvec_tvec(r["qvec"], r["tvec"]), T)
        assert te < 4 * GSD and ae < 1.0, (name, te, ae)  # one dense iteration only (fast.yaml), JPEG input
    assert not list(root.glob(".res.jsonl.*"))  # the temporary file was renamed
    assert "3 images: 2 valid, 0 unreliable, 1 failed" in capsys.readouterr().err


def test_several_cameras_need_a_mapping(setup, capsys):
    root, _, _, _ = setup
    (root / "cams2.txt").write_text(CAM_LINE + "2 SIMPLE_RADIAL 320 240 260 160 120 0.0\n")
    assert _run(root, out="r2.jsonl", cameras="cams2.txt") == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "defines 2 cameras: pass --image-cameras" in err
    assert not (root / "r2.jsonl").exists()
    # Plain NAME CAMERA_ID list: b.jpg has no camera -> a failed line, the run goes on.
    (root / "map.txt").write_text("# name camera\na.png 2\nbroken.png 1\n")
    assert _run(root, "--image-cameras", str(root / "map.txt"), out="r2.jsonl", cameras="cams2.txt") == 0
    recs = {r["name"]: r for r in _lines(root / "r2.jsonl")}
    assert recs["a.png"]["status"] == "valid"
    assert recs["sub/b.jpg"]["status"] == "failed" and "no camera" in recs["sub/b.jpg"]["reason"]
    # COLMAP images.txt works as the mapping too (poses ignored).
    (root / "images.txt").write_text("1 1 0 0 0 0 0 0 2 a.png\n\n2 1 0 0 0 0 0 0 1 sub/b.jpg\n\n")
    assert _run(root, "--image-cameras", str(root / "images.txt"), out="r3.jsonl", cameras="cams2.txt") == 0
    recs = {r["name"]: r for r in _lines(root / "r3.jsonl")}
    assert recs["a.png"]["status"] == "valid" and recs["sub/b.jpg"]["status"] == "valid"
    (root / "bad_ids.txt").write_text("a.png 7\n")
    assert _run(root, "--image-cameras", str(root / "bad_ids.txt"), out="r4.jsonl", cameras="cams2.txt") == 2
    assert "camera id(s) [7]" in capsys.readouterr().err


def test_priors(setup):
    root, _, _, poses = setup
    C = camera_center(poses["a.png"])
    q, t = qvec_tvec_from_pose(poses["sub/b.jpg"])
    (root / "priors.txt").write_text(
        f"a.png {C[0]} {C[1]} {C[2]}\nsub/b.jpg {' '.join(map(str, q))} {' '.join(map(str, t))}\n")
    assert _run(root, "--prior", str(root / "priors.txt"), "--prior-radius", "30", out="rp.jsonl") == 0
    recs = {r["name"]: r for r in _lines(root / "rp.jsonl")}
    assert recs["a.png"]["status"] == "valid" and recs["sub/b.jpg"]["status"] == "valid"
    # A prior far from the truth restricts matching to landmarks that are not in view: failed, with the reason.
    (root / "far.txt").write_text("a.png 900 900 40\n")
    assert _run(root, "--prior", str(root / "far.txt"), "--prior-radius", "20", out="rf.jsonl") == 0
    recs = {r["name"]: r for r in _lines(root / "rf.jsonl")}
    assert recs["a.png"]["status"] == "failed" and "landmarks within 20 m" in recs["a.png"]["reason"]
    (root / "bad_prior.txt").write_text("a.png 1 2\n")
    assert _run(root, "--prior", str(root / "bad_prior.txt"), out="rb.jsonl") == 2


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda root: ["--map", str(root / "nope")], "--map"),
        (lambda root: ["--map", str(root / "images")], "--map"),
        (lambda root: ["--images", str(root / "missing")], "not a directory"),
        (lambda root: ["--cameras", str(root / "missing.txt")], "no such file"),
        (lambda root: ["--config", str(root / "badcfg.yaml")], "unknown LocalizerConfig key"),
    ],
)
def test_bad_inputs_exit_2_with_one_line(setup, capsys, mutate, message):
    root, _, _, _ = setup
    (root / "badcfg.yaml").write_text("num_dense_iterationz: 2\n")
    base = {"--map": str(root / "map"), "--images": str(root / "images"), "--cameras": str(root / "cameras.txt"),
            "--out": str(root / "bad.jsonl"), "--config": str(root / "fast.yaml")}
    m = mutate(root)
    base[m[0]] = m[1]
    argv = [x for kv in base.items() for x in kv] + ["--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hi2gsloc-localize: error:") and err.count("\n") == 0 and message in err
    assert not (root / "bad.jsonl").exists()


def test_map_without_landmarks_exits_2(setup, tmp_path, capsys):
    import shutil

    import yaml

    root, _, _, _ = setup
    m = tmp_path / "map"
    shutil.copytree(root / "map", m)
    manifest = yaml.safe_load((m / "map.yaml").read_text())
    manifest["landmarks"] = None
    (m / "map.yaml").write_text(yaml.safe_dump(manifest))
    argv = ["--map", str(m), "--images", str(root / "images"), "--cameras", str(root / "cameras.txt"),
            "--out", str(tmp_path / "x.jsonl"), "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "no landmarks" in err
    assert not (tmp_path / "x.jsonl").exists()


def test_help_exits_zero(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    assert "--image-cameras" in capsys.readouterr().out
