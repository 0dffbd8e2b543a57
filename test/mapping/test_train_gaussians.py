"""3DGS training on a tiny rendered scene: it learns, it densifies and prunes, and it resumes from checkpoints."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from hi2gsloc_ros.formats.colmap import ColmapImage, ColmapModel, Point3D, write_model_text
from hi2gsloc_ros.geometry.camera import CameraModel
from hi2gsloc_ros.geometry.poses import look_at, qvec_tvec_from_pose
from hi2gsloc_ros.map.gaussians import GaussianCloud
from hi2gsloc_ros.mapping.train_gaussians import (
    GaussianParams,
    TrainConfig,
    TrainError,
    evaluate_views,
    init_from_points,
    latest_checkpoint,
    load_view,
    scene_extent,
    train,
)
from hi2gsloc_ros.render.rasterizer import render, sh_to_rgb
from hi2gsloc_ros.render.types import SH_C0

torch.set_num_threads(2)
CAMERA = CameraModel("SIMPLE_RADIAL", 64, 48, [56.0, 32.5, 23.5, -0.02])


def ground_truth_cloud(seed=0, side=40, extent=24.0):
    """side² flat Gaussians on z ≈ 0 with a blocky random texture (what the training images show)."""
    rng = np.random.default_rng(seed)
    xs = np.linspace(-extent / 2, extent / 2, side)
    gx, gy = np.meshgrid(xs, xs)
    tex = cv2.resize(rng.random((6, 6, 3)).astype(np.float32), (side, side), interpolation=cv2.INTER_NEAREST)
    n = side * side
    spacing = extent / (side - 1)
    return GaussianCloud(
        means=np.stack([gx.ravel(), gy.ravel(), 0.2 * np.sin(gx.ravel() / 3)], 1),
        quats=np.tile([1.0, 0, 0, 0], (n, 1)),
        log_scales=np.log(np.tile([0.7 * spacing, 0.7 * spacing, 0.05], (n, 1))),
        opacity_logits=np.full(n, 4.0),
        sh=((tex.reshape(n, 1, 3) - 0.5) / SH_C0),
    )


def write_training_scene(root: Path, n_views=6, seed=0, num_points=300):
    """Images rendered from the ground-truth cloud (pinhole render, then distorted by CAMERA's lens), a COLMAP
    model with their poses and a sparse, noisy, grey-ish subset of the centres as SfM points."""
    gt = ground_truth_cloud(seed)
    rng = np.random.default_rng(seed + 1)
    (root / "images").mkdir(parents=True)
    pin = CAMERA.pinhole()
    map_x, map_y = _distort_maps(CAMERA)
    images = {}
    for i in range(n_views):
        a = 2 * np.pi * i / n_views
        eye = np.array([5 * np.cos(a), 5 * np.sin(a), 16.0])
        T = look_at(eye, np.array([eye[0] * 0.3, eye[1] * 0.3, 0.0]), up=np.array([0.0, 1.0, 0.0]))
        out = render(torch.from_numpy(gt.means), torch.from_numpy(gt.quats), torch.from_numpy(gt.scales()),
                     torch.from_numpy(gt.opacities()), camera=pin, viewmat=T, colors=torch.from_numpy(gt.colors()),
                     depth=False, backend="cpu")
        rgb = (out.rgb.clamp(0, 1).numpy() * 255).round().astype(np.uint8)
        rgb = cv2.remap(rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        name = f"view_{i:02d}.png"
        cv2.imwrite(str(root / "images" / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        q, t = qvec_tvec_from_pose(T)
        images[i + 1] = ColmapImage(i + 1, q, t, 1, name)
    pick = rng.choice(len(gt), num_points, replace=False)
    xyz = gt.means[pick] + rng.normal(0, 0.05, (num_points, 3))
    # Observations: every point in every view whose image it projects into (consistent tracks and POINTS2D).
    tracks = {k: [] for k in range(1, num_points + 1)}
    for iid, im in images.items():
        pc = xyz @ im.T_cam_world[:3, :3].T + im.T_cam_world[:3, 3]
        uv = CAMERA.distort_points(pc[:, :2] / pc[:, 2:] * [CAMERA.fx, CAMERA.fy] + [CAMERA.cx, CAMERA.cy])
        inside = np.flatnonzero((uv[:, 0] >= 0) & (uv[:, 0] < CAMERA.width)
                                & (uv[:, 1] >= 0) & (uv[:, 1] < CAMERA.height))
        images[iid] = ColmapImage(iid, im.qvec, im.tvec, 1, im.name, uv[inside], inside + 1)
        for idx, j in enumerate(inside):
            tracks[int(j) + 1].append((iid, idx))
    points = {}
    for k in range(1, num_points + 1):
        rgb = np.clip(gt.colors()[pick[k - 1]] * 0.5 + 0.25, 0, 1) * 255  # washed out: training must fix it
        tr = np.array(tracks[k], dtype=np.int64).reshape(-1, 2)
        points[k] = Point3D(k, xyz[k - 1], rgb.astype(np.uint8), 0.5, tr[:, 0], tr[:, 1])
    model = ColmapModel({1: CAMERA}, images, points)
    write_model_text(model, root / "sparse")
    return model


def _distort_maps(cam: CameraModel):
    """remap tables that turn a pinhole image into what the distorted camera sees (inverse of undistort)."""
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    uv = np.stack([u.ravel() + 0.5, v.ravel() + 0.5], 1)
    und = cam.undistort_points(uv) - 0.5  # OpenCV grid: pixel centres at integers
    shape = (cam.height, cam.width)
    return und[:, 0].reshape(shape).astype(np.float32), und[:, 1].reshape(shape).astype(np.float32)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("train_scene")
    return write_training_scene(root), root


def small_config(**kw):
    d = dict(iterations=60, long_edge=0, densify_from=20, densify_until=50, densify_every=10,
             densify_grad_threshold=5e-5, opacity_reset_every=1000, checkpoint_every=1000, progress=False)
    d.update(kw)
    return TrainConfig(**d)


def test_training_learns_the_images(scene):
    model, root = scene
    ids = list(model.images)
    init = init_from_points(model, 0, 0.1)
    before = evaluate_views(init, model, root / "images", ids, long_edge=0, backend="cpu")["psnr"]
    result = train(model, root / "images", small_config(), image_ids=ids[:-1])
    assert result.start_iteration == 0 and result.iteration == 60
    assert result.train_psnr > before + 3.0, (before, result.train_psnr)
    held_out = evaluate_views(result.cloud, model, root / "images", ids[-1:], long_edge=0, backend="cpu")
    assert held_out["psnr"] > before + 2.0 and 0 < held_out["ssim"] <= 1
    # Density control ran: the count changed and the history records it.
    counts = {h["num_gaussians"] for h in result.history}
    assert len(counts) > 1
    assert result.cloud.features is None and result.cloud.sh_degree == 0
    assert np.all(np.isfinite(result.cloud.means))


def test_resume_continues_from_checkpoint(scene, tmp_path):
    model, root = scene
    ck = tmp_path / "ckpt"
    cfg = small_config(iterations=12, densify_from=4, densify_until=10, densify_every=4, checkpoint_every=2,
                       checkpoint_dir=str(ck))
    first = train(model, root / "images", cfg.replace(stop_after=6))
    assert first.iteration == 6 and first.start_iteration == 0
    assert latest_checkpoint(ck).name == "ckpt_0000006.pt"
    assert len(list(ck.glob("ckpt_*.pt"))) == 2  # only the two newest are kept
    resumed = train(model, root / "images", cfg)
    assert resumed.start_iteration == 6 and resumed.iteration == 12  # continued from 6, not from 0
    # The resumed run follows the same schedule and random stream as one uninterrupted run.
    straight = train(model, root / "images", cfg.replace(checkpoint_dir=None))
    assert len(straight.cloud) == len(resumed.cloud)
    np.testing.assert_allclose(resumed.cloud.means, straight.cloud.means, atol=1e-4)
    np.testing.assert_allclose(resumed.cloud.sh, straight.cloud.sh, atol=1e-3)
    # A finished run re-run with the same folder does nothing more.
    again = train(model, root / "images", cfg)
    assert again.start_iteration == again.iteration == 12


def test_checkpoint_for_other_images_is_refused(scene, tmp_path):
    model, root = scene
    ck = tmp_path / "ckpt"
    cfg = small_config(iterations=4, checkpoint_every=2, checkpoint_dir=str(ck))
    train(model, root / "images", cfg, image_ids=[1, 2, 3])
    with pytest.raises(TrainError, match="checkpoint was made for other training images"):
        train(model, root / "images", cfg, image_ids=[1, 2, 4])


def test_densify_clone_split_prune_keeps_adam_state_aligned(scene):
    model, _ = scene
    cloud = init_from_points(model, 0, 0.1)
    n = len(cloud)
    extent = scene_extent(model)
    cfg = small_config(densify_grad_threshold=1.0, percent_dense=0.01, max_gaussians=10 ** 6)
    params = GaussianParams(cloud, cfg, extent, "cpu")
    # One optimizer step so that Adam has state to carry.
    loss = sum(v.sum() for v in params.p.values())
    loss.backward()
    params.opt.step()
    with torch.no_grad():
        params.p["log_scales"][:10] = np.log(0.001 * extent)  # small -> cloned
        params.p["log_scales"][10:20] = np.log(0.05 * extent)  # large -> split
        params.p["opacity_logits"][20:25] = -10.0  # transparent -> pruned
    params.grad_accum[:20] = 5.0
    params.grad_count[:20] = 1.0
    stats = params.densify_and_prune(prune_big=False)
    assert stats["cloned"] == 10 and stats["split"] == 10 and stats["pruned"] >= 5
    assert len(params) == n + 10 + 20 - 10 - stats["pruned"]
    for group in params.opt.param_groups:
        p = group["params"][0]
        st = params.opt.state[p]
        assert st["exp_avg"].shape == p.shape and st["exp_avg_sq"].shape == p.shape
    # Split children are 1.6x smaller than their parent.
    assert torch.isclose(params.p["log_scales"].exp().max(1).values, torch.tensor(0.05 * extent / 1.6)).sum() == 20
    assert params.grad_accum.shape == (len(params),) and float(params.grad_accum.sum()) == 0.0


def test_max_gaussians_caps_densification(scene):
    model, _ = scene
    cloud = init_from_points(model, 0, 0.1)
    params = GaussianParams(cloud, small_config(densify_grad_threshold=1.0, max_gaussians=len(cloud) + 7),
                            scene_extent(model), "cpu")
    params.grad_accum[:] = 5.0
    params.grad_count[:] = 1.0
    params.densify_and_prune(prune_big=False)
    assert len(params) <= len(cloud) + 7


def test_undistortion_mask_and_training_size(scene):
    model, root = scene
    view = load_view(model, 1, root / "images", long_edge=32)
    assert tuple(view.image.shape) == (24, 32, 3) and view.camera.width == 32
    assert view.camera.fx == pytest.approx(56.0 / 2)
    assert bool(view.mask.all())  # barrel distortion (k < 0): every undistorted pixel has a source
    # Pincushion (k > 0): the undistorted corners come from beyond the frame and are masked out of the loss.
    pincushion = CameraModel("SIMPLE_RADIAL", 64, 48, [56.0, 32.5, 23.5, 0.1])
    view = load_view(ColmapModel({1: pincushion}, model.images, model.points3D), 1, root / "images", long_edge=32)
    assert not view.mask[0, 0] and not view.mask[-1, -1] and view.mask[12, 16]


def test_sh_evaluation_degree_zero_and_one():
    sh = torch.zeros(2, 4, 3)
    sh[:, 0] = torch.tensor([[0.5, -0.5, 0.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(sh_to_rgb(sh, d, 0).numpy(), np.clip(SH_C0 * sh[:, 0].numpy() + 0.5, 0, None))
    sh[:, 2] = 1.0  # the z coefficient: only the view along z changes colour
    c = sh_to_rgb(sh, d, 1)
    assert torch.allclose(c[1], sh_to_rgb(sh, d, 0)[1]) and not torch.allclose(c[0], sh_to_rgb(sh, d, 0)[0])


def test_training_with_sh_degree_one(scene):
    model, root = scene
    r = train(model, root / "images", small_config(iterations=4, sh_degree=1, sh_degree_interval=2))
    assert r.cloud.sh_degree == 1 and np.isfinite(r.train_psnr)


def test_input_errors(scene, tmp_path):
    model, root = scene
    with pytest.raises(TrainError, match="image missing or unreadable"):
        train(model, tmp_path, small_config(iterations=1))
    with pytest.raises(TrainError, match="iterations must be >= 1"):
        TrainConfig(iterations=0)
    with pytest.raises(TrainError, match="at least 4 are needed"):
        init_from_points(ColmapModel(model.cameras, model.images, dict(list(model.points3D.items())[:3])), 0, 0.1)


def test_isolated_sfm_points_dropped_and_scales_capped(scene):
    model, _ = scene
    pts = dict(model.points3D)
    far = max(pts) + 1
    pts[far] = Point3D(far, [0.0, 0.0, -250.0], [0, 0, 0], 0.5)  # an SfM outlier far below the ground
    noisy = ColmapModel(model.cameras, model.images, pts)
    plain = init_from_points(noisy, 0, 0.1)
    assert len(plain) == len(pts) and plain.scales().max() > 100.0  # its kNN size: a huge Gaussian
    cleaned = init_from_points(noisy, 0, 0.1, drop_isolated=10.0)
    assert len(cleaned) == len(pts) - 1 and cleaned.means[:, 2].min() > -10.0
    capped = init_from_points(noisy, 0, 0.1, scale_cap=3.0)
    median = np.median(plain.scales()[:, 0])
    assert len(capped) == len(pts) and capped.scales().max() <= 3.0 * median * (1 + 1e-5)


def test_prune_big_from(scene):
    model, root = scene
    cfg = small_config(iterations=12, densify_from=5, densify_until=12, densify_every=5, prune_scale=1e-4,
                       densify_grad_threshold=1e9)
    kept = train(model, root / "images", cfg)  # size pruning waits for the (never reached) opacity reset
    assert len(kept.cloud) == len(model.points3D)
    pruned = train(model, root / "images", cfg.replace(prune_big_from=0))
    assert len(pruned.cloud) < len(model.points3D)


def test_budget_schedule_scales_with_the_iterations():
    """build-map without --gaussians trains with TrainConfig.for_budget: densification inside the run, whatever
    its length (3DGS's defaults would densify from iteration 500 of 3000 and reset opacity at 3000)."""
    for n in (12, 200, 600, 3000):
        c = TrainConfig.for_budget(n)
        assert c.iterations == n
        assert 0 <= c.densify_from < c.densify_until <= n and c.densify_every >= 25
        assert c.opacity_reset_every > n and c.prune_big_from == 0
    c = TrainConfig.for_budget(600, long_edge=128, densify_every=50)
    assert (c.long_edge, c.densify_every, c.densify_from, c.densify_until) == (128, 50, 100, 420)
