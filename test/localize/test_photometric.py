"""Photometric refinement (localize.photometric) on a tiny synthetic scene, with real components: the ray-cast
world (synthetic.build_world) and flat Gaussians on its true surface (synthetic.surface, what generate_scene
writes as scene.ply) rendered by the real rasterizer (numba backend).

Two kinds of query:
- "self-consistent": the query is the map's own render at the true pose, then a photometric change. This
  isolates the method (flow + lift + PnP) from map fidelity: the target ≤ 0.3 GSD / ≤ 0.05° is tested here.
- "ray-cast truth": the query is the ray caster's image. The Gaussian-surface map renders the true scene with a
  systematic, view-dependent displacement (median flow between map render and truth *at the true pose*:
  0.3-0.8 px, ~0.75 px along v at 4-10° tilt, ±0.7 px locally on the hills). It comes from alpha compositing of
  overlapping, nearly opaque coplanar discs: the disc sorted in front (nearer the camera, or first in index
  order on a flat nadir view) dominates. It halves with opacity 0.3 and shrinks to ~0.5 px with scale_factor
  0.3-0.4; it is not an error of the ray caster (hits lie on the terrain to 1e-4 m) nor of the flow (pure-shift
  test). No render-matching method can beat ~1 GSD / ~0.1° against this map, so that test checks the achieved
  level (measured over 4-5 views: 0.4-1.5 GSD, 0.06-0.2°; with a photometric change up to 1.9 GSD, 0.28°).
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
import torch

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import axis_angle_to_rotmat, invert_pose, pose_errors
from hi2gsloc_ros.localize.photometric import (
    PhotometricConfig,
    PhotometricError,
    gaussian_footprint_px,
    min_counts,
    photometric_correspondences,
    refine_pose_photometric,
    working_reduction,
)
from hi2gsloc_ros.render.rasterizer import numba_available, render_cloud
from hi2gsloc_ros.synthetic import Photometric, SceneConfig, build_world
from hi2gsloc_ros.synthetic.flight import view_pose
from hi2gsloc_ros.synthetic.surface import sample_surface_gaussians

torch.set_num_threads(2)

CAM = PinholeCamera(256.0, 256.0, 160.0, 120.0, 320, 240)
ALT = 40.0
GSD = ALT / CAM.fx  # 0.156 m/px at nadir
BACKEND = "numba" if numba_available() else "cpu"


@pytest.fixture(scope="module")
def scene():
    cfg = SceneConfig(area=100.0, altitude=ALT, width=CAM.width, height=CAM.height, hill_amplitude=3.0,
                      hill_wavelength=60.0, progress=False)
    world = build_world(cfg)
    cloud = sample_surface_gaussians(world.terrain, world.texture, (-28.0, -24.0, 28.0, 24.0), 0.15)

    def render_fn(T):
        r = render_cloud(cloud, CAM, T, with_features=False, backend=BACKEND)
        return r.rgb.numpy(), r.depth.numpy(), r.alpha.numpy()

    return world, cloud, render_fn


def _pose(world, x, y, yaw, tilt):
    ground = float(world.terrain.height(np.array([x]), np.array([y]))[0])
    return view_pose(np.array([x, y, ground]), ALT, yaw, tilt)


def _perturb(T, rng, metres, degrees):
    """World-to-camera T -> the camera moved by `metres` in a random direction and rotated by `degrees`."""
    T_wc = invert_pose(T)
    d = rng.normal(size=3)
    a = rng.normal(size=3)
    T_wc[:3, 3] += d / np.linalg.norm(d) * metres
    T_wc[:3, :3] = axis_angle_to_rotmat(a / np.linalg.norm(a) * np.radians(degrees)) @ T_wc[:3, :3]
    return invert_pose(T_wc)


def _to_u8(rgb):
    return np.clip(np.round(np.clip(rgb, 0, 1) * 255.0), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("method", ["dis", "lk"])
def test_pure_shift_gives_flow_with_the_right_sign(scene, method):
    """Query = render translated by (+1.3, -0.7) px: content at render pixel x is at query pixel x + (1.3, -0.7),
    so query_uv - render_uv must be (+1.3, -0.7) to 0.1 px, and the 3D points must project onto render_uv."""
    world, _, render_fn = scene
    T = _pose(world, 0.0, 0.0, 0.0, 0.0)  # yaw 0 keeps the whole footprint on the map (no map-edge pixels)
    rgb, depth, alpha = render_fn(T)
    shift = np.array([1.3, -0.7])
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])  # warpAffine: dst(x + shift) = src(x)
    query = cv2.warpAffine(_to_u8(rgb), M, (CAM.width, CAM.height), flags=cv2.INTER_CUBIC,
                           borderMode=cv2.BORDER_REFLECT)
    m = photometric_correspondences(query, rgb, depth, alpha, CAM, T, PhotometricConfig(method=method))
    assert len(m) > 500, m.stats
    flow = m.query_uv - m.render_uv
    np.testing.assert_allclose(np.median(flow, axis=0), shift, atol=0.1)
    # Nearly every vector is right, not just the median. Measured error p50 / p90 / p99: LK 0.05 / 0.08 / 0.19 px,
    # DIS 0.04 / 0.09 / 0.51 px (its tail: small clusters where variational smoothing bridges weak texture).
    err = np.abs(flow - shift).max(axis=1)
    assert np.percentile(err, 95) < 0.2 and np.median(err) < 0.08
    # Lift convention: the world points reproject (at the render pose) exactly onto the render pixel centres.
    Xc = m.points3d @ T[:3, :3].T + T[:3, 3]
    uv = np.stack([CAM.fx * Xc[:, 0] / Xc[:, 2] + CAM.cx, CAM.fy * Xc[:, 1] / Xc[:, 2] + CAM.cy], 1)
    np.testing.assert_allclose(uv, m.render_uv, atol=1e-6)
    assert np.all((m.weights > 0) & (m.weights <= 1))


@pytest.mark.parametrize("method", ["dis", "lk"])
def test_refines_self_consistent_query_under_photometric_change(scene, method):
    """Map render as the query, with gain 1.4, gamma 0.8, noise sigma 3 grey levels; start 1.5 GSD / 0.5° off.
    Measured: this view LK 0.055 GSD / 0.011°, DIS 0.070 GSD / 0.015°; over 4 random views (0-10° tilt) at most
    0.07 GSD / 0.012° after 2 rounds, and still <= 0.07 GSD / 0.014° from 15 GSD / 4° off with 3 rounds."""
    world, _, render_fn = scene
    rng = np.random.default_rng(7)
    T_gt = _pose(world, 2.0, -1.0, 200.0, 6.0)
    rgb, depth, _ = render_fn(T_gt)
    query = _to_u8(Photometric(gain=1.4, gamma=0.8, noise_sigma=3 / 255, seed=1).apply(np.clip(rgb, 0, 1), depth))
    T0 = _perturb(T_gt, rng, 1.5 * GSD, 0.5)
    st, info = refine_pose_photometric(query, CAM, T0, render_fn=render_fn, config=PhotometricConfig(method=method))
    assert st.T_cam_world is not None, st.reason
    dt, dr = pose_errors(st.T_cam_world, T_gt)
    assert dt <= 0.3 * GSD and dr <= 0.05, (dt / GSD, dr, info["rounds"])
    assert st.num_inliers >= 500 and st.name == "photometric"
    assert info["inlier_points2d"].shape == (st.num_inliers, 2)
    assert info["inlier_points3d"].shape == (st.num_inliers, 3)
    assert len(info["rounds"]) == 2 and info["rounds"][0]["moved_px"] > 1.0


def _ray_cast_query_off(scene):
    """The ray-cast query of one nadir view and a start 1.5 GSD / 0.5° off its true pose.
    -> (query RGB, T_gt, T0, render_fn)."""
    world, _, render_fn = scene
    T_gt = _pose(world, -2.0, 1.0, 0.0, 0.0)
    return world.render(CAM, T_gt).rgb, T_gt, _perturb(T_gt, np.random.default_rng(3), 1.5 * GSD, 0.5), render_fn


def test_improves_on_ray_cast_query_to_map_fidelity_floor(scene):
    """Ray-cast truth as the query (the map is the Gaussian surface, nadir): start 1.5 GSD / 0.5° off.
    The map's own render displacement (module doc) floors the result at ~1 GSD; measured for this view:
    LK 1.19 GSD / 0.106°, DIS 1.13 GSD / 0.100° (starting from the *true* pose: 1.17 GSD / 0.091°, i.e. the
    floor is the map, not convergence). Rotation improves 5x; translation sits at the map's floor, so the bound
    is 1.6 GSD (no worse than the start beyond noise) and 0.2°."""
    query, T_gt, T0, render_fn = _ray_cast_query_off(scene)
    st, info = refine_pose_photometric(query, CAM, T0, render_fn=render_fn)
    assert st.T_cam_world is not None, st.reason
    dt, dr = pose_errors(st.T_cam_world, T_gt)
    dt0, dr0 = pose_errors(T0, T_gt)
    assert dt <= 1.6 * GSD and dr <= 0.2, (dt / GSD, dr, dt0 / GSD, dr0)
    assert dr < 0.5 * dr0
    assert st.num_inliers >= 0.8 * st.num_matches  # the floor is a smooth bias, not outliers


def test_a_deadline_leaves_out_later_rounds_never_the_first(scene):
    """deadline_s (the tracker's step budget): a round after the first starts only if a round as long as the first
    still ends before it; the first round always runs. From 1.5 GSD / 0.5° off, the stage takes 2 rounds without a
    deadline and 1 with one that has passed."""
    query, _, T0, render_fn = _ray_cast_query_off(scene)
    _, free = refine_pose_photometric(query, CAM, T0, render_fn=render_fn)
    st, late = refine_pose_photometric(query, CAM, T0, render_fn=render_fn, deadline_s=time.perf_counter())
    assert len(free["rounds"]) == 2 and not free.get("stopped_by_deadline")
    assert len(late["rounds"]) == 1 and late["stopped_by_deadline"]
    assert st.T_cam_world is not None, st.reason  # the first round's pose, not a refusal


def test_textureless_and_empty_renders_give_a_reason_not_an_exception():
    T = np.eye(4)
    T[2, 3] = 40.0
    h, w = CAM.height, CAM.width
    flat = np.full((h, w, 3), 0.5, np.float32)
    depth = np.full((h, w), 40.0, np.float32)
    alpha = np.ones((h, w), np.float32)
    query = np.full((h, w, 3), 128, np.uint8)
    st, info = refine_pose_photometric(query, CAM, T, rendered=(flat, depth, alpha))
    assert st.T_cam_world is None and "texture-less" in st.reason
    # Nothing rendered (alpha 0, depth 0).
    st, _ = refine_pose_photometric(query, CAM, T, rendered=(flat * 0, depth * 0, alpha * 0))
    assert st.T_cam_world is None and "render is empty" in st.reason
    # A render_fn that raises ends the stage with the reason.
    def broken(_T):
        raise RuntimeError("no map cell in view")
    st, _ = refine_pose_photometric(query, CAM, T, render_fn=broken)
    assert st.T_cam_world is None and "no map cell in view" in st.reason
    # Non-finite pose: a reason, no exception.
    st, _ = refine_pose_photometric(query, CAM, np.full((4, 4), np.nan), rendered=(flat, depth, alpha))
    assert st.T_cam_world is None and st.reason
    # Wrong shapes are a caller bug and do raise.
    with pytest.raises(PhotometricError):
        photometric_correspondences(query[:10], flat, depth, alpha, CAM, T)


def test_unrelated_query_is_rejected(scene):
    """A query of a different place: flow is inconsistent, so no pose (or far too few inliers), never a crash."""
    world, _, render_fn = scene
    T = _pose(world, 0.0, 0.0, 0.0, 0.0)
    query = world.render(CAM, _pose(world, 15.0, 12.0, 90.0, 0.0)).rgb
    st, _ = refine_pose_photometric(query, CAM, T, rendered=render_fn(T), config=PhotometricConfig(max_iterations=1))
    # Measured: 15 of ~1400 textured grid points pass the forward-backward check -> no pose, with the reason.
    assert st.T_cam_world is None and "photometric matches" in st.reason


def test_bad_config_raises_naming_the_field():
    for kw, field_name in (({"method": "farneback"}, "method"), ({"grid_step": 0}, "grid_step"),
                           ({"pnp_threshold_px": float("nan")}, "pnp_threshold_px")):
        with pytest.raises(PhotometricError, match=field_name):
            PhotometricConfig(**kw)
    with pytest.raises(PhotometricError, match="render_fn"):
        refine_pose_photometric(np.zeros((CAM.height, CAM.width, 3), np.uint8), CAM, np.eye(4))


@pytest.fixture(scope="module")
def coarse_map(scene):
    """The same surface mapped by Gaussians 4 GSD apart (σ 2.4 GSD, depths jittered as generate_scene does): a map
    trained at a quarter of the query's resolution. render_fn also gives the Gaussians' footprint in the view."""
    world = scene[0]
    cloud = sample_surface_gaussians(world.terrain, world.texture, (-28.0, -24.0, 28.0, 24.0), 4 * GSD,
                                     depth_jitter=0.75)

    def render_fn(T):
        r = render_cloud(cloud, CAM, T, with_features=False, backend=BACKEND)
        return r.rgb.numpy(), r.depth.numpy(), r.alpha.numpy(), gaussian_footprint_px(cloud, CAM, T)

    return cloud, render_fn


def test_gaussian_footprint_is_the_projected_size_of_the_maps_gaussians(scene, coarse_map):
    """σ = 0.6 × spacing on the surface, seen from 40 m with fx 256: 0.15 m spacing -> 0.58 px, 4 GSD -> 2.4 px
    (the hills and the jitter change the distance by a few per cent)."""
    world, cloud, _ = scene
    T = _pose(world, 0.0, 0.0, 0.0, 0.0)
    assert gaussian_footprint_px(cloud, CAM, T) == pytest.approx(0.6 * 0.15 * CAM.fx / ALT, rel=0.1)
    assert gaussian_footprint_px(coarse_map[0], CAM, T) == pytest.approx(0.6 * 4 * GSD * CAM.fx / ALT, rel=0.1)
    behind = np.diag([1.0, -1.0, -1.0, 1.0])  # looking up: nothing in view
    behind[2, 3] = -ALT
    assert gaussian_footprint_px(cloud, CAM, behind) == 0.0


def test_working_grid_and_counts_follow_the_map_resolution():
    assert working_reduction(2.4, PhotometricConfig()) == 1.0  # the default: the camera's grid for every map
    cfg = PhotometricConfig(max_reduction=4.0)
    assert working_reduction(0.0, cfg) == 1.0 and working_reduction(1.1, cfg) == 1.0  # fine maps: camera grid
    assert working_reduction(2.4, cfg) == pytest.approx(2.4) and working_reduction(9.0, cfg) == cfg.max_reduction
    assert min_counts(4800, cfg) == (cfg.min_matches, cfg.min_inliers)  # a 320x240 grid: the configured counts
    assert min_counts(19200, cfg) == (cfg.min_matches, cfg.min_inliers)  # larger images never ask for more
    assert min_counts(800, cfg) == (cfg.min_count_floor, cfg.min_count_floor)  # a 160x120 image at step 4: the floor


def test_coarse_map_is_aligned_at_its_own_resolution(scene, coarse_map):
    """Ray-cast query against the 4 GSD map, 3 GSD / 0.5° off. The flow runs on the camera's grid (the default)
    with the texture threshold lowered to the map's blur (its Gaussians are ~2.4 px wide), so the stage keeps
    ~650 of ~700 points and gives a pose. Measured over 3 views (2026-12-22): 0.53-2.47 GSD / 0.08-0.47°, 89-93 %
    of the matches inliers at the 2 px threshold (on a grid reduced 2.4x, max_reduction 4: 0.70-2.02 GSD /
    0.17-0.39°, 100 %; with the unscaled threshold the camera's grid kept ~190 matches and ended 1.5-3.4 GSD
    off); the floor is this map's own displacement against the truth (module doc: it grows with the discs'
    size)."""
    world = scene[0]
    T_gt = _pose(world, -2.0, 1.0, 0.0, 0.0)
    query = world.render(CAM, T_gt).rgb
    T0 = _perturb(T_gt, np.random.default_rng(0), 3 * GSD, 0.5)
    st, info = refine_pose_photometric(query, CAM, T0, render_fn=coarse_map[1])
    assert st.T_cam_world is not None, st.reason
    assert all(r["reduction"] == 1.0 and r["after_texture"] >= 500 for r in info["rounds"]), info["rounds"]
    dt, dr = pose_errors(st.T_cam_world, T_gt)
    assert dt <= 1.5 * GSD and dr <= 0.25, (dt / GSD, dr)
    assert st.num_inliers >= 0.85 * st.num_matches
    reduced, info = refine_pose_photometric(query, CAM, T0, render_fn=coarse_map[1],
                                            config=PhotometricConfig(max_reduction=4.0))
    assert reduced.T_cam_world is not None, reduced.reason
    assert all(r["reduction"] == pytest.approx(2.4, abs=0.2) for r in info["rounds"])
    dt, dr = pose_errors(reduced.T_cam_world, T_gt)
    assert dt <= 1.5 * GSD and dr <= 0.25, (dt / GSD, dr)


def test_a_render_that_does_not_follow_the_pose_is_refused_not_accepted(scene):
    """Converge or refuse: a render_fn that always renders the view 4 GSD away, whatever pose it is asked for,
    makes every round find the same motion again (measured: 1.36 px twice, the pose would end 5.8 GSD / 1.0° off
    from a 4 GSD / 0.2° start); the last round does not contract, so the
    stage gives no pose (and says why) instead of a pose that walked away from its start."""
    world, _, render_fn = scene
    T_gt = _pose(world, 1.0, 2.0, 30.0, 0.0)
    query = world.render(CAM, T_gt).rgb
    T_off = _perturb(T_gt, np.random.default_rng(4), 4 * GSD, 0.2)
    st, info = refine_pose_photometric(query, CAM, T_off, render_fn=lambda _T: render_fn(T_off))
    assert st.T_cam_world is None and "did not converge" in st.reason, (st.reason, info["rounds"])
    assert len(info["rounds"]) == 2 and info["rounds"][-1]["moved_px"] > 0.5


def test_partly_covered_render_keeps_its_colour(scene):
    """Alpha 0.9 everywhere (a coarse map's cover between its Gaussians): the colour is premultiplied, so it is
    divided by alpha and the pixels stay usable: the pure shift is recovered as with full cover."""
    world, _, render_fn = scene
    T = _pose(world, 0.0, 0.0, 0.0, 0.0)
    rgb, depth, alpha = render_fn(T)
    shift = np.array([1.3, -0.7])
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    query = cv2.warpAffine(_to_u8(rgb), M, (CAM.width, CAM.height), flags=cv2.INTER_CUBIC,
                           borderMode=cv2.BORDER_REFLECT)
    m = photometric_correspondences(query, rgb * 0.9, depth, alpha * 0.9, CAM, T)
    assert len(m) > 500, m.stats
    np.testing.assert_allclose(np.median(m.query_uv - m.render_uv, axis=0), shift, atol=0.1)
