"""A tiny feature-Gaussian map built in a few seconds, for the localizer and localize-CLI tests.

Terrain 64 m x 64 m with up to ±3 m relief, one flat-ish Gaussian every 0.4 m coloured by multi-scale value
noise plus a few saturated blocks (buildings). Training views: a 3 x 3 grid of slightly tilted cameras at 40 m,
320 x 240 px, f = 260 px (GSD ≈ 0.15 m/px). Per-Gaussian features are fitted by least squares through the
blending weights (mapping.feature_fitting, the map builder's method) to the XFeat fine maps of the training views.
Training views share one heading (±5°) by default: XFeat descriptors are not rotation invariant, and
view-independent Gaussian features average over headings; ``survey_headings`` flies the rows in alternating
directions as a survey does, and ``canonical_heading`` extracts north-up features as build_map does.
Landmarks = 3000 random visible Gaussians. Written with the real MapWriter, read with the real MapStore. Query
images are rendered from the same Gaussians (RGB).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import axis_angle_to_rotmat, look_at, make_pose
from hi2gsloc_ros.localize.features import create_extractor, heading_rotation_deg
from hi2gsloc_ros.map.gaussians import GaussianCloud
from hi2gsloc_ros.map.store import Landmarks, MapWriter
from hi2gsloc_ros.mapping.feature_fitting import FeatureFitConfig, FitView, fit_features
from hi2gsloc_ros.render.rasterizer import render
from hi2gsloc_ros.synthetic.noise import fbm

SIZE = 64.0
SPACING = 0.4
ALTITUDE = 40.0
TRAIN_CAM = PinholeCamera(260.0, 260.0, 160.0, 120.0, 320, 240)
FINE_LONG_EDGE = 320
GSD = ALTITUDE / TRAIN_CAM.fx  # metres per fine pixel at nadir (the fine grid has the training camera's scale)


def terrain_height(x, y):
    return 3.0 * fbm(x, y, 40.0, 2, seed=5)


def make_cloud(seed: int = 0, fine_texture: bool = False) -> GaussianCloud:
    """fine_texture: add texture at 1-2 m (a few pixels) and make the Gaussians nearly opaque, as a trained map
    of real ground is: what the photometric stage (and so tracking) needs; the default map is smooth below
    ~1.5 m and 95 % opaque, which leaves that stage almost no usable pixels."""
    xs = np.arange(-SIZE / 2, SIZE / 2, SPACING) + SPACING / 2
    X, Y = np.meshgrid(xs, xs)
    x, y = X.ravel(), Y.ravel()
    n = x.size
    z = terrain_height(x, y)
    grey = 0.5 + 0.35 * fbm(x, y, 12.0, 4, seed=seed + 1)
    if fine_texture:
        grey = grey + 0.25 * fbm(x, y, 2.0, 2, seed=seed + 4)
    rgb = np.stack([grey + 0.1 * fbm(x, y, 20.0, 2, seed=seed + 2), grey,
                    grey - 0.1 * fbm(x, y, 20.0, 2, seed=seed + 3)], 1)
    rng = np.random.default_rng(seed)
    for _ in range(24):  # "buildings": saturated rectangles give distinctive texture
        cx, cy = rng.uniform(-SIZE / 2, SIZE / 2, 2)
        w, h = rng.uniform(2.0, 6.0, 2)
        m = (np.abs(x - cx) < w / 2) & (np.abs(y - cy) < h / 2)
        rgb[m] = rng.uniform(0.0, 1.0, 3)
    rgb = np.clip(rgb, 0.02, 0.98)
    sh = ((rgb - 0.5) / 0.28209479177387814)[:, None, :]
    return GaussianCloud(
        means=np.stack([x, y, z], 1),
        quats=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
        log_scales=np.log(np.tile([0.6 * SPACING, 0.6 * SPACING, 0.05], (n, 1))),
        opacity_logits=np.full(n, 6.0 if fine_texture else 3.0),
        sh=sh,
    )


def view_pose(x, y, altitude, yaw_deg=0.0, tilt=(0.0, 0.0)):
    """Nadir camera above (x, y) at altitude over the local terrain, rotated by yaw about the view axis and
    tilted by (rx, ry) degrees about the camera's x / y axes."""
    ground = float(terrain_height(np.array([x]), np.array([y]))[0])
    yaw = math.radians(yaw_deg)
    up = np.array([math.sin(yaw), math.cos(yaw), 0.0])
    T = look_at(np.array([x, y, ground + altitude]), np.array([x, y, ground]), up=up)
    R_tilt = axis_angle_to_rotmat(np.radians([tilt[0], tilt[1], 0.0]))
    return make_pose(R_tilt @ T[:3, :3], R_tilt @ T[:3, 3])


def render_rgb(cloud: GaussianCloud, camera: PinholeCamera, T: np.ndarray) -> np.ndarray:
    out = render(
        torch.from_numpy(cloud.means), torch.from_numpy(cloud.quats), torch.from_numpy(cloud.scales()),
        torch.from_numpy(cloud.opacities()), camera=camera, viewmat=T.astype(np.float32),
        colors=torch.from_numpy(cloud.colors()), depth=False, backend="cpu",
    )
    return (out.rgb.clamp(0, 1) * 255).round().to(torch.uint8).numpy()


@dataclass
class TinyMap:
    map_dir: Path
    cloud: GaussianCloud  # with features
    train_poses: list


def build_tiny_map(out_dir: Path, seed: int = 0, num_landmarks: int = 3000, detector_state: dict | None = None,
                   survey_headings: bool = False, canonical_heading: bool = False,
                   fine_texture: bool = False) -> TinyMap:
    """survey_headings: the grid's rows are flown in alternating directions (headings 0° and 180°, as a
    lawnmower survey) instead of one; canonical_heading: features extracted north-up, as build_map does;
    fine_texture: see make_cloud (the tracking tests)."""
    torch.manual_seed(seed)
    cloud = make_cloud(seed, fine_texture)
    ext = create_extractor("xfeat", fine_long_edge=FINE_LONG_EDGE)
    poses, views = [], []
    rng = np.random.default_rng(seed + 10)
    for row, gx in enumerate(np.linspace(-20, 20, 3)):
        for gy in np.linspace(-20, 20, 3):
            heading = 180.0 * (row % 2) if survey_headings else 0.0
            T = view_pose(gx, gy, ALTITUDE, heading + rng.uniform(-5, 5), rng.uniform(-5, 5, 2))
            poses.append(T)
            rotation = heading_rotation_deg(T) if canonical_heading else None
            f = ext.extract(render_rgb(cloud, TRAIN_CAM, T), TRAIN_CAM, rotation)
            views.append(FitView(f.camera_fine, T, f.fine))
    # Least squares through the blending weights (mapping.feature_fitting, what build_map does): the render at a
    # training pose then reproduces that view's features, including the blending's own asymmetries.
    fit = fit_features(cloud, views, FeatureFitConfig(max_iterations=100, pixel_stride=2), backend="cpu")
    cloud.features = fit.features
    seen = torch.from_numpy(fit.fitted)
    seen_idx = np.flatnonzero(seen.numpy())
    lm_idx = np.sort(rng.choice(seen_idx, min(num_landmarks, len(seen_idx)), replace=False))
    lms = Landmarks(cloud.means[lm_idx], cloud.features[lm_idx], lm_idx, np.zeros(len(lm_idx)), np.ones(len(lm_idx)))
    with MapWriter(out_dir) as w:
        w.add_cell(cloud, cloud.means.min(0), cloud.means.max(0))
        w.set_landmarks(lms)
        if detector_state is not None:
            w.set_detector(detector_state, {"name": "lgd"})
        w.finalize({**ext.info(TRAIN_CAM), "canonical_heading": canonical_heading}, [TRAIN_CAM],
                   built_by={"tool": "test/localize/tiny_scene.py"})
    return TinyMap(Path(out_dir), cloud, poses)
