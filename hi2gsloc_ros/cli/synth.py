"""hi2gsloc-synth: generate a synthetic aerial scene (map inputs) and a query flight bag with exact ground truth.

Example: ``hi2gsloc-synth --out /tmp/scene --seed 0 --area 400 --altitude 100 --num-train 64 --num-query 30``
See hi2gsloc_ros/synthetic/scene.py for the output layout.
"""

from __future__ import annotations

import argparse
import sys

from hi2gsloc_ros.formats.bags import BagError
from hi2gsloc_ros.synthetic.scene import SceneConfig, generate_scene

_D = SceneConfig()


def _floats(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers like -0.1,0.02, got {text!r}") from None
    if len(vals) > 5:
        raise argparse.ArgumentTypeError(f"at most 5 coefficients (k1,k2,p1,p2,k3), got {len(vals)}")
    return vals


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hi2gsloc-synth", description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", required=True, help="output folder (must not exist unless --force)")
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    p.add_argument("--texture", default=_D.texture,
                   help="'procedural' or the path of an orthomosaic image (PNG with alpha or JPEG)")
    p.add_argument("--seed", type=int, default=_D.seed)
    p.add_argument("--area", type=float, default=_D.area, help="side of the square area in metres "
                   "(orthomosaic: its longer side)")
    p.add_argument("--altitude", type=float, default=_D.altitude, help="training altitude above ground (m)")
    p.add_argument("--query-altitude", type=float, default=None, help="query altitude (default: --altitude)")
    p.add_argument("--tilt-deg", type=float, default=_D.tilt_deg, help="camera tilt from nadir (degrees)")
    p.add_argument("--query-tilt-deg", type=float, default=None, help="query tilt (default: --tilt-deg)")
    p.add_argument("--width", type=int, default=_D.width)
    p.add_argument("--height", type=int, default=_D.height)
    p.add_argument("--fx", type=float, default=None, help="focal length in pixels (default 0.8 * width)")
    p.add_argument("--fy", type=float, default=None, help="default: fx")
    p.add_argument("--cx", type=float, default=None, help="principal point x (default width / 2)")
    p.add_argument("--cy", type=float, default=None, help="principal point y (default height / 2)")
    p.add_argument("--distortion", type=_floats, default=(),
                   help="OpenCV k1,k2[,p1,p2[,k3]] for all images (write --distortion=-0.1,0.02 when k1 < 0)")
    p.add_argument("--num-train", type=int, default=_D.num_train, help="training views (lawnmower flight)")
    p.add_argument("--num-query", type=int, default=_D.num_query, help="held-out query views (flight bag)")
    p.add_argument("--query-pattern", choices=("between_lines", "random"), default=_D.query_pattern)
    p.add_argument("--yaw-mode", choices=("along_track", "fixed", "random"), default=_D.yaw_mode)
    p.add_argument("--photometric", action="store_true", help="random exposure/gamma/haze/blur/noise on queries")
    p.add_argument("--buildings", action="store_true", help="raise the layout's buildings as flat-roofed boxes")
    p.add_argument("--spacing", type=float, default=None, help="Gaussian spacing in metres (default: ~150k)")
    p.add_argument("--prior-noise-m", type=float, default=_D.prior_noise_m,
                   help="sigma of the /prior/pose position noise (m)")
    p.add_argument("--prior-noise-deg", type=float, default=_D.prior_noise_deg, help="prior rotation sigma")
    p.add_argument("--no-prior", action="store_true", help="write no /prior/pose topic")
    p.add_argument("--supersample", type=int, default=_D.supersample, help="rays per pixel per axis")
    p.add_argument("--rate-hz", type=float, default=_D.rate_hz, help="query frame rate in the bag")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default=_D.bag_storage, help="bag storage")
    p.add_argument("--texture-resolution", type=float, default=_D.texture_resolution,
                   help="metres per pixel of the baked procedural texture (finer for GSDs below ~5 cm; memory "
                        "grows with (area / resolution)^2)")
    p.add_argument("--hill-amplitude", type=float, default=_D.hill_amplitude, help="hill height range (m)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def config_from_args(a: argparse.Namespace) -> SceneConfig:
    return SceneConfig(
        seed=a.seed, texture=a.texture, area=a.area, altitude=a.altitude, query_altitude=a.query_altitude,
        tilt_deg=a.tilt_deg, query_tilt_deg=a.query_tilt_deg, width=a.width, height=a.height, fx=a.fx, fy=a.fy,
        cx=a.cx, cy=a.cy, distortion=a.distortion, num_train=a.num_train, num_query=a.num_query,
        query_pattern=a.query_pattern, yaw_mode=a.yaw_mode, photometric=a.photometric, buildings=a.buildings,
        spacing=a.spacing, prior_noise_m=None if a.no_prior else a.prior_noise_m, prior_noise_deg=a.prior_noise_deg,
        supersample=a.supersample, rate_hz=a.rate_hz, bag_storage=a.storage, hill_amplitude=a.hill_amplitude,
        texture_resolution=a.texture_resolution,
        progress=not a.quiet,
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = config_from_args(args)
        info = generate_scene(config, args.out, force=args.force)
    except (ValueError, OSError, BagError) as e:  # SceneError, CameraModelError, TextureError, ...: all name the input
        print(f"hi2gsloc-synth: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hi2gsloc-synth: interrupted; no output was left behind", file=sys.stderr)
        return 130
    print(f"wrote {info.out_dir}: {len(info.train)} training views, {len(info.queries)} queries, "
          f"{info.num_gaussians} Gaussians, {info.num_points3d} points3D, GSD {info.gsd_m * 100:.1f} cm/px")
    return 0


if __name__ == "__main__":
    sys.exit(main())
