"""Generate a complete synthetic scene: the map inputs (Gaussians, COLMAP model, training images) and a query
flight (images, ground-truth poses, rosbag2) with exact ground truth.

Output layout of ``generate_scene(config, out_dir)`` (and of ``hi2gsloc-synth``):

    OUT/scene.ply                  Inria 3DGS PLY of flat Gaussians on the true surface (SH degree 0): the ground
                                   grid first, then vertical ones on the walls of raised buildings
    OUT/sparse/0/{cameras,images,points3D}.txt   COLMAP text model of the training views (world-to-camera),
                                   points3D = surface samples seen by >= 2 views, with tracks and 2D points
    OUT/images/train_XXXX.png      training images (ray-cast renders of the true surface)
    OUT/queries/images/query_XXXX.png   held-out query images (optionally with photometric changes)
    OUT/queries/{cameras,images}.txt    their camera and ground-truth poses (COLMAP text; points3D.txt empty)
    OUT/flight_bag/                rosbag2 (MCAP) of the queries in time order (see formats/bags.py)
    OUT/scene.yaml                 what was generated: parameters, GSD, camera, counts, files

The whole tree is written into a hidden sibling folder and renamed at the end, so an interrupted run leaves
nothing that looks like a finished scene.
"""

from __future__ import annotations

import math
import os
import shutil
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import yaml

from hi2gsloc_ros.formats.bags import (
    CAMERA_INFO_TOPIC,
    GT_TOPIC,
    IMAGE_TOPIC,
    PRIOR_TOPIC,
    FlightFrame,
    PriorPose,
    write_flight_bag,
)
from hi2gsloc_ros.formats.colmap import ColmapImage, ColmapModel, Point3D, read_model, write_model_text
from hi2gsloc_ros.geometry.camera import CameraModel, PinholeCamera
from hi2gsloc_ros.geometry.poses import axis_angle_to_rotmat, invert_pose, make_pose, qvec_tvec_from_pose
from hi2gsloc_ros.map.gaussians import write_ply
from hi2gsloc_ros.synthetic.flight import FlightError, View, lawnmower_overlap, lawnmower_views, query_views
from hi2gsloc_ros.synthetic.layout import generate_layout
from hi2gsloc_ros.synthetic.render import Photometric, render_view
from hi2gsloc_ros.synthetic.surface import default_spacing, jitter_front_offset, sample_surface_gaussians
from hi2gsloc_ros.synthetic.terrain import HeightField, TerrainConfig, make_terrain
from hi2gsloc_ros.synthetic.texture import Texture, image_extent, procedural_texture, texture_from_image

FORMAT_VERSION = 1
DEFAULT_START_STAMP_NS = 1_700_000_000 * 1_000_000_000  # fixed epoch so identical seeds give identical bags


class SceneError(ValueError):
    """Bad scene parameters or output location; the message names the parameter or path."""


@dataclass
class SceneConfig:
    """Everything that defines a synthetic scene; the same config and seed give the same files.

    Lengths in metres, angles in degrees. ``area``: side of the square area (for an orthomosaic texture, its
    longer side; the other follows the image's aspect). ``altitude``: height above the ground at the image
    centre. fx/fy/cx/cy default to fx = fy = 0.8 * width and the image centre. ``distortion``: OpenCV
    (k1, k2, p1, p2[, k3]) applied to every image (training and query). ``spacing``: Gaussian spacing, default
    for ~150k Gaussians on the area. ``prior_noise_m``: sigma of the /prior/pose position noise (None: no prior).
    """

    seed: int = 0
    texture: str = "procedural"
    area: float = 400.0
    altitude: float = 100.0
    query_altitude: float | None = None
    tilt_deg: float = 0.0
    query_tilt_deg: float | None = None
    width: int = 640
    height: int = 480
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    distortion: tuple[float, ...] = ()
    num_train: int = 64
    num_query: int = 30
    photometric: bool = False
    buildings: bool = False
    spacing: float | None = None
    prior_noise_m: float | None = 5.0
    prior_noise_deg: float = 2.0
    supersample: int = 2
    texture_resolution: float = 0.2
    terrain_resolution: float = 0.25
    hill_amplitude: float = 12.0
    hill_wavelength: float = 180.0
    yaw_mode: str = "along_track"
    query_pattern: str = "between_lines"
    query_yaw_jitter_deg: float = 8.0
    query_altitude_jitter: float = 0.05
    rate_hz: float = 2.0
    start_stamp_ns: int = DEFAULT_START_STAMP_NS
    bag_storage: str = "mcap"
    num_points3d: int = 20_000
    opacity: float = 0.95
    depth_jitter: float = 0.75  # ground Gaussians' random offset along the normal, × spacing (surface.py: why)
    min_opaque: float = 0.9
    progress: bool = True

    def __post_init__(self) -> None:
        self.distortion = tuple(float(v) for v in self.distortion)
        checks = [
            ("area", self.area > 0), ("altitude", self.altitude > 0), ("width", self.width > 0),
            ("height", self.height > 0), ("num_train", self.num_train >= 1), ("num_query", self.num_query >= 1),
            ("supersample", self.supersample >= 1), ("rate_hz", self.rate_hz > 0),
            ("texture_resolution", self.texture_resolution > 0), ("terrain_resolution", self.terrain_resolution > 0),
            ("spacing", self.spacing is None or self.spacing > 0), ("depth_jitter", self.depth_jitter >= 0),
            ("query_altitude", self.query_altitude is None or self.query_altitude > 0),
            ("prior_noise_m", self.prior_noise_m is None or self.prior_noise_m >= 0),
            ("distortion", len(self.distortion) <= 5), ("start_stamp_ns", self.start_stamp_ns >= 0),
            ("tilt_deg", 0 <= self.tilt_deg < 80),
        ]
        for name, ok in checks:
            if not ok:
                raise SceneError(f"{name}: invalid value {getattr(self, name)!r}")

    # --- derived ---------------------------------------------------------------------------------------------
    def camera_model(self) -> CameraModel:
        fx = float(self.fx) if self.fx is not None else 0.8 * self.width
        fy = float(self.fy) if self.fy is not None else fx
        cx = float(self.cx) if self.cx is not None else self.width / 2
        cy = float(self.cy) if self.cy is not None else self.height / 2
        d = list(self.distortion) + [0.0] * (5 - len(self.distortion))
        if not any(d):
            return CameraModel("PINHOLE", self.width, self.height, [fx, fy, cx, cy])
        if d[4] == 0:
            return CameraModel("OPENCV", self.width, self.height, [fx, fy, cx, cy, *d[:4]])
        return CameraModel("FULL_OPENCV", self.width, self.height, [fx, fy, cx, cy, *d, 0.0, 0.0, 0.0])

    @property
    def gsd_m(self) -> float:
        """Metres per pixel at the image centre of a nadir view from ``altitude``."""
        return self.altitude / self.camera_model().fx

    def to_dict(self) -> dict:
        d = asdict(self)
        d["distortion"] = list(self.distortion)
        return d


@dataclass
class SceneInfo:
    """What generate_scene produced. Poses are world-to-camera [4, 4] (COLMAP convention)."""

    out_dir: Path
    config: SceneConfig
    camera: CameraModel
    train: list[tuple[str, np.ndarray]]
    queries: list[tuple[str, np.ndarray, int]]  # (name, T_cam_world, stamp_ns)
    num_gaussians: int
    num_points3d: int
    extent: tuple[float, float, float, float]
    gsd_m: float
    spacing: float
    paths: dict[str, Path] = field(default_factory=dict)

    @property
    def pinhole(self) -> PinholeCamera:
        return self.camera.pinhole()


@dataclass
class SceneWorld:
    """The in-memory scene (what the files are made from): height field, texture and area extent."""

    terrain: HeightField
    texture: Texture
    extent: tuple[float, float, float, float]
    layout: object = None

    def render(self, camera, T_cam_world, **kw):
        return render_view(self.terrain, self.texture, camera, T_cam_world, **kw)


def build_world(config: SceneConfig) -> SceneWorld:
    """Layout, terrain and texture for a config (no files)."""
    if config.texture == "procedural":
        sx = sy = float(config.area)
    else:
        sx, sy = image_extent(config.texture, config.area)
    layout = generate_layout(sx, sy, config.seed)
    terrain = make_terrain(layout, TerrainConfig(hill_amplitude=config.hill_amplitude,
                                                 hill_wavelength=config.hill_wavelength,
                                                 resolution=config.terrain_resolution, buildings=config.buildings))
    if config.texture == "procedural":
        texture = procedural_texture(layout, config.texture_resolution)
    else:
        texture = texture_from_image(config.texture, layout.extent, seed=config.seed)
    return SceneWorld(terrain, texture, layout.extent, layout)


def _opaque_fraction(world: SceneWorld, camera, view: View) -> float:
    from hi2gsloc_ros.synthetic.render import cast_rays, pixel_rays

    pin = camera.pinhole()
    uv = np.stack(np.meshgrid(np.linspace(0.5, pin.width - 0.5, 7), np.linspace(0.5, pin.height - 0.5, 7)),
                  -1).reshape(-1, 2)
    origin, dirs, _ = pixel_rays(camera, view.T_cam_world, uv)
    t = cast_rays(world.terrain, origin, dirs)
    p = origin + np.where(np.isfinite(t), t, 0)[:, None] * dirs
    x0, y0, x1, y1 = world.extent
    inside = (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1) & np.isfinite(t)
    return float(np.mean(inside & world.texture.is_opaque(p[:, 0], p[:, 1])))


def _plan_views(world: SceneWorld, config: SceneConfig, camera: CameraModel, make, n: int) -> list[View]:
    """Views from ``make(n_request)``; with a partly transparent orthomosaic, drop views that see less than
    ``min_opaque`` real imagery and ask for more until n remain (the flight stays over the imagery)."""
    if world.texture.opaque is None:
        return make(n)
    request = n
    for _ in range(8):
        views = [v for v in make(request) if _opaque_fraction(world, camera, v) >= config.min_opaque]
        if len(views) >= n:
            idx = np.round(np.linspace(0, len(views) - 1, n)).astype(int)
            return [views[i] for i in idx]
        request = int(math.ceil(request * 1.6)) + 1
    raise SceneError(f"texture {config.texture}: could not place {n} views over >= {config.min_opaque:.0%} opaque "
                     f"imagery; lower min_opaque or the altitude")


def _points3d(world: SceneWorld, camera: CameraModel, views: list[View], depths: list[np.ndarray],
              candidates: np.ndarray, rng: np.random.Generator, max_points: int, gsd: float):
    """COLMAP points3D from surface samples seen (unoccluded, in the image) by >= 2 training views.

    Returns (points dict, per-image (xys [M, 2], point3D_ids [M]))."""
    if len(candidates) > max_points:
        candidates = candidates[rng.choice(len(candidates), max_points, replace=False)]
    n = len(candidates)
    obs: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    per_image = []
    tol = max(0.3, 3 * gsd)  # depth agreement for "visible": well above the one-pixel sampling offset on slopes
    for k, (view, depth) in enumerate(zip(views, depths)):
        T = view.T_cam_world
        pc = candidates @ T[:3, :3].T + T[:3, 3]
        uv = camera.project(pc)
        ok = np.all(np.isfinite(uv), axis=1) & (pc[:, 2] > 0)
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
        idx = np.flatnonzero(ok)
        ui = np.clip(uv[idx, 0].astype(int), 0, camera.width - 1)
        vi = np.clip(uv[idx, 1].astype(int), 0, camera.height - 1)
        vis = np.abs(depth[vi, ui] - pc[idx, 2]) < tol
        idx = idx[vis]
        per_image.append((idx, uv[idx]))
        for j, pid in enumerate(idx):
            obs[pid].append((k, j))
    keep = [i for i in range(n) if len(obs[i]) >= 2]
    new_id = {old: i + 1 for i, old in enumerate(keep)}
    # Each image lists only observations of kept points (no untracked keypoints); tracks index those lists.
    xys: list[list[np.ndarray]] = [[] for _ in views]
    ids: list[list[int]] = [[] for _ in views]
    new_index: list[dict[int, int]] = [{} for _ in views]
    for k, (idx, uv) in enumerate(per_image):
        for j, cand in enumerate(idx):
            pid = new_id.get(int(cand))
            if pid is not None:
                new_index[k][j] = len(ids[k])
                xys[k].append(uv[j])
                ids[k].append(pid)
    rgb = np.clip(np.round(world.texture.sample(candidates[keep, 0], candidates[keep, 1]) * 255), 0, 255)
    points = {}
    for i, old in enumerate(keep):
        track = obs[old]
        points[i + 1] = Point3D(i + 1, candidates[old], rgb[i].astype(np.uint8), 0.0, [k + 1 for k, _ in track],
                                [new_index[k][j] for k, j in track])
    images_2d = [(np.array(xys[k], np.float64).reshape(-1, 2), np.array(ids[k], np.int64)) for k in range(len(views))]
    return points, images_2d


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1])):
        raise SceneError(f"cannot write image {path}")


def _prior(T_world_cam: np.ndarray, sigma_m: float, sigma_deg: float, rng: np.random.Generator) -> PriorPose:
    """A noisy pose prior: position + N(0, sigma_m^2) per axis, rotation perturbed by N(0, sigma_deg^2) per axis."""
    dR = axis_angle_to_rotmat(rng.normal(0, math.radians(sigma_deg), 3)) if sigma_deg > 0 else np.eye(3)
    dp = rng.normal(0, sigma_m, 3) if sigma_m > 0 else np.zeros(3)
    T = make_pose(dR @ T_world_cam[:3, :3], T_world_cam[:3, 3] + dp)
    var_p = max(sigma_m, 1e-3) ** 2  # a prior always carries a positive variance (PX4 refuses zero)
    var_r = max(math.radians(sigma_deg), 1e-4) ** 2
    return PriorPose(T, np.diag([var_p] * 3 + [var_r] * 3))


def _progress(config: SceneConfig, total: int):
    from tqdm import tqdm

    return tqdm(total=total, desc="hi2gsloc-synth", unit="step", disable=not config.progress, file=sys.stderr,
                dynamic_ncols=True)


def generate_scene(config: SceneConfig, out_dir: str | os.PathLike, force: bool = False) -> SceneInfo:
    """Generate the scene described by ``config`` into ``out_dir`` (see the module docstring for the layout).

    Refuses an existing ``out_dir`` unless ``force``. Returns a SceneInfo with poses, camera and paths.
    """
    out = Path(out_dir)
    if out.exists() and not force:
        raise SceneError(f"output {out} already exists (use --force / force=True to replace it)")
    if config.query_pattern not in ("between_lines", "random"):
        raise SceneError(f"query_pattern: must be 'between_lines' or 'random', got {config.query_pattern!r}")
    camera = config.camera_model()
    stage = out.parent / f".{out.name}.partial-{os.getpid()}"
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    try:
        info = _generate_into(config, camera, stage)
        if out.exists():
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, old)
            os.replace(stage, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    info.out_dir = out
    info.paths = {k: out / v.relative_to(stage) for k, v in info.paths.items()}
    return info


def _generate_into(config: SceneConfig, camera: CameraModel, root: Path) -> SceneInfo:
    rng = np.random.default_rng(np.random.SeedSequence([int(config.seed), 0x5A7]))
    bar = _progress(config, config.num_train + config.num_query + 4)
    try:
        bar.set_postfix_str("terrain + texture")
        world = build_world(config)
        bar.update(1)

        # Map Gaussians.
        sx, sy = world.extent[2] - world.extent[0], world.extent[3] - world.extent[1]
        spacing = float(config.spacing) if config.spacing is not None else default_spacing(sx, sy)
        bar.set_postfix_str("gaussians")
        cloud = sample_surface_gaussians(world.terrain, world.texture, world.extent, spacing, opacity=config.opacity,
                                         buildings=world.layout.buildings if config.buildings else None,
                                         depth_jitter=config.depth_jitter, seed=config.seed)
        write_ply(root / "scene.ply", cloud)
        bar.update(1)

        # Flights.
        q_alt = config.query_altitude or config.altitude
        q_tilt = config.tilt_deg if config.query_tilt_deg is None else config.query_tilt_deg
        try:
            train_views = _plan_views(world, config, camera, lambda n: lawnmower_views(
                world.terrain, camera, world.extent, n, config.altitude, config.tilt_deg, config.yaw_mode,
                np.random.default_rng(rng.integers(2**63))), config.num_train)
            q_rng = np.random.default_rng(rng.integers(2**63))
            query_list = _plan_views(world, config, camera, lambda n: query_views(
                world.terrain, camera, world.extent, config.num_train, n, q_alt, q_tilt, config.query_pattern,
                config.yaw_mode, q_rng, config.query_yaw_jitter_deg, config.query_altitude_jitter), config.num_query)
        except FlightError as e:
            raise SceneError(str(e)) from e
        for k, v in enumerate(train_views):  # names follow the flight order after any opaque-area filtering
            v.name = f"train_{k:04d}"
        for k, v in enumerate(query_list):
            v.name = f"query_{k:04d}"

        # Training images.
        (root / "images").mkdir()
        depths = []
        for v in train_views:
            bar.set_postfix_str(f"train {v.name}")
            r = render_view(world.terrain, world.texture, camera, v.T_cam_world, supersample=config.supersample)
            _write_png(root / "images" / f"{v.name}.png", r.rgb)
            depths.append(r.depth)
            bar.update(1)

        # COLMAP model of the training views.
        bar.set_postfix_str("colmap model")
        points, obs = _points3d(world, camera, train_views, depths, cloud.means.astype(np.float64), rng,
                                config.num_points3d, config.gsd_m)
        images = {}
        for k, (v, (xys, pids)) in enumerate(zip(train_views, obs)):
            q, t = qvec_tvec_from_pose(v.T_cam_world)
            images[k + 1] = ColmapImage(k + 1, q, t, 1, f"{v.name}.png", xys, pids)
        write_model_text(ColmapModel({1: camera}, images, points), root / "sparse" / "0")
        bar.update(1)

        # Query images, their ground truth and the flight bag.
        (root / "queries" / "images").mkdir(parents=True)
        period_ns = int(round(1e9 / config.rate_hz))
        frames, queries = [], []
        q_images = {}
        prior_rng = np.random.default_rng(rng.integers(2**63))
        photo_rng = np.random.default_rng(rng.integers(2**63))
        for k, v in enumerate(query_list):
            bar.set_postfix_str(f"query {v.name}")
            photo = Photometric.random(photo_rng) if config.photometric else None
            r = render_view(world.terrain, world.texture, camera, v.T_cam_world, supersample=config.supersample,
                            photometric=photo)
            _write_png(root / "queries" / "images" / f"{v.name}.png", r.rgb)
            stamp = int(config.start_stamp_ns) + k * period_ns
            T_wc = invert_pose(v.T_cam_world)
            prior = None
            if config.prior_noise_m is not None:
                prior = _prior(T_wc, config.prior_noise_m, config.prior_noise_deg, prior_rng)
            frames.append(FlightFrame(stamp, r.rgb, camera, T_wc, prior))
            queries.append((v.name, v.T_cam_world, stamp))
            q, t = qvec_tvec_from_pose(v.T_cam_world)
            q_images[k + 1] = ColmapImage(k + 1, q, t, 1, f"{v.name}.png")
            bar.update(1)
        write_model_text(ColmapModel({1: camera}, q_images, {}), root / "queries")
        bar.set_postfix_str("flight bag")
        write_flight_bag(root / "flight_bag", frames, storage=config.bag_storage)
        bar.update(1)
    finally:
        bar.close()

    gsd = config.gsd_m
    paths = {
        "ply": root / "scene.ply", "sparse": root / "sparse" / "0", "images": root / "images",
        "queries": root / "queries", "query_images": root / "queries" / "images",
        "query_cameras": root / "queries" / "cameras.txt", "query_poses": root / "queries" / "images.txt",
        "bag": root / "flight_bag", "yaml": root / "scene.yaml",
    }
    info = SceneInfo(root, config, camera, [(v.name, v.T_cam_world) for v in train_views], queries, len(cloud),
                     len(points), tuple(world.extent), gsd, spacing, paths)
    _write_yaml(root / "scene.yaml", info, world, config)
    return info


def _write_yaml(path: Path, info: SceneInfo, world: SceneWorld, config: SceneConfig) -> None:
    layout = world.layout
    doc = {
        "format_version": FORMAT_VERSION,
        "generator": "hi2gsloc-synth",
        "seed": int(config.seed),
        "texture": {"source": config.texture, "resolution_m": float(world.texture.resolution)},
        "area": {"size_x_m": float(info.extent[2] - info.extent[0]), "size_y_m": float(info.extent[3] - info.extent[1]),
                 "extent": [float(v) for v in info.extent]},
        "frame": {"name": "map",
                  "convention": "local ENU metres, z up; camera optical frame x right, y down, z forward"},
        "terrain": {"hill_amplitude_m": config.hill_amplitude, "hill_wavelength_m": config.hill_wavelength,
                    "resolution_m": config.terrain_resolution, "buildings": bool(config.buildings),
                    "height_min_m": world.terrain.hmin, "height_max_m": world.terrain.hmax},
        "layout": {"roads": len(layout.roads), "buildings": len(layout.buildings), "trees": int(len(layout.trees)),
                   "cars": int(len(layout.cars))},
        "flight": {"altitude_m": config.altitude, "query_altitude_m": config.query_altitude or config.altitude,
                   "tilt_deg": config.tilt_deg,
                   "query_tilt_deg": config.tilt_deg if config.query_tilt_deg is None else config.query_tilt_deg,
                   "yaw_mode": config.yaw_mode, "query_pattern": config.query_pattern,
                   "train_overlap_along_across": [round(v, 3) for v in lawnmower_overlap(
                       info.camera, info.extent, config.num_train, config.altitude, config.tilt_deg,
                       config.yaw_mode)],
                   "gsd_m": float(info.gsd_m)},
        "camera": {**info.camera.to_dict(), "pinhole": info.pinhole.to_dict()},
        "gaussians": {"count": int(info.num_gaussians), "spacing_m": float(info.spacing), "sh_degree": 0,
                      "opacity": config.opacity, "depth_jitter": config.depth_jitter,
                      # what the jittered ground discs were lowered by, in spacings (surface.jitter_front_offset)
                      "jitter_front_offset": round(jitter_front_offset(config.depth_jitter), 4)},
        "counts": {"train": len(info.train), "query": len(info.queries), "points3D": int(info.num_points3d),
                   "gaussians": int(info.num_gaussians)},
        "render": {"supersample": config.supersample, "photometric_queries": bool(config.photometric)},
        "bag": {"path": "flight_bag", "storage": config.bag_storage, "rate_hz": config.rate_hz,
                "start_stamp_ns": int(config.start_stamp_ns),
                "topics": {IMAGE_TOPIC: "sensor_msgs/Image rgb8, frame_id camera_optical",
                           CAMERA_INFO_TOPIC: "sensor_msgs/CameraInfo (plumb_bob / rational_polynomial)",
                           GT_TOPIC: "geometry_msgs/PoseStamped, camera optical pose in map (camera-to-map)",
                           **({PRIOR_TOPIC: f"geometry_msgs/PoseWithCovarianceStamped, position noise sigma "
                                            f"{config.prior_noise_m} m, rotation sigma {config.prior_noise_deg} deg"}
                              if config.prior_noise_m is not None else {})}},
        "files": {
            "scene.ply": "Inria 3DGS PLY: flat Gaussians sampled on the true surface (map geometry input)",
            "sparse/0": "COLMAP text model of the training views (world-to-camera poses, points3D with tracks)",
            "images": "training images (ray-cast renders of the true textured surface)",
            "queries/images": "held-out query images",
            "queries/cameras.txt": "COLMAP cameras.txt of the query camera",
            "queries/images.txt": "ground-truth query poses, COLMAP images.txt (world-to-camera)",
            "flight_bag": "rosbag2 of the queries in time order with ground truth (and prior)",
        },
        "config": config.to_dict(),
    }
    tmp = path.with_suffix(".yaml.tmp")
    tmp.write_text(yaml.safe_dump(doc, sort_keys=False))
    os.replace(tmp, path)


def load_scene(out_dir: str | os.PathLike) -> SceneInfo:
    """Read back a generated scene's SceneInfo (config, camera, poses, paths) from its files."""
    out = Path(out_dir)
    meta_path = out / "scene.yaml"
    if not meta_path.is_file():
        raise SceneError(f"{out} is not a generated scene (no scene.yaml)")
    doc = yaml.safe_load(meta_path.read_text())
    if doc.get("format_version") != FORMAT_VERSION:
        raise SceneError(f"{meta_path}: unsupported format_version {doc.get('format_version')!r}")
    cfg = doc["config"]
    cfg["distortion"] = tuple(cfg.get("distortion", ()))
    config = SceneConfig(**cfg)
    train = read_model(out / "sparse" / "0")
    qmodel = read_model(out / "queries")
    period = int(round(1e9 / config.rate_hz))
    queries = [(im.name[:-4], im.T_cam_world, int(config.start_stamp_ns) + k * period)
               for k, im in enumerate(sorted(qmodel.images.values(), key=lambda im: im.id))]
    paths = {
        "ply": out / "scene.ply", "sparse": out / "sparse" / "0", "images": out / "images", "queries": out / "queries",
        "query_images": out / "queries" / "images", "query_cameras": out / "queries" / "cameras.txt",
        "query_poses": out / "queries" / "images.txt", "bag": out / "flight_bag", "yaml": meta_path,
    }
    return SceneInfo(out, config, train.cameras[1],
                     [(im.name[:-4], im.T_cam_world) for im in sorted(train.images.values(), key=lambda im: im.id)],
                     queries, int(doc["gaussians"]["count"]), len(train.points3D), tuple(doc["area"]["extent"]),
                     float(doc["flight"]["gsd_m"]), float(doc["gaussians"]["spacing_m"]), paths)
