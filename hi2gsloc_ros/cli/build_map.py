"""hi2gsloc-build-map: build a feature Gaussian map directory (DESIGN.md §3, §4).

    hi2gsloc-build-map --gaussians SCENE.ply --colmap SPARSE_DIR --images IMAGE_DIR --out MAP_DIR [options]
    hi2gsloc-build-map ... --executor ray [--ray-address ADDR] [--workers N]

Exit status: 0 on success, 2 for a bad input (one line on stderr naming it, before any long work), 1 when the
build fails later (one line on stderr); in both failure cases nothing appears at MAP_DIR.
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys

import torch

PROG = "hi2gsloc-build-map"


def make_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Build a Hi2-GSLoc feature Gaussian map from a COLMAP model and its images (training the RGB "
        "Gaussians, or keeping a given Inria 3DGS PLY): fits a 64-D XFeat feature per Gaussian, samples C.R-A.S "
        "landmarks, trains the L-G.D detector and writes a partitioned map directory.",
    )
    p.add_argument("--gaussians", metavar="SCENE.ply",
                   help="Inria-format 3DGS PLY in the COLMAP model's frame; without it the Gaussians are trained "
                   "from the images")
    p.add_argument("--colmap", required=True, metavar="SPARSE_DIR", help="COLMAP model folder (text or binary)")
    p.add_argument("--images", required=True, metavar="IMAGE_DIR", help="folder with the model's images (by name)")
    p.add_argument("--out", required=True, metavar="MAP_DIR", help="map directory to write")
    p.add_argument("--extractor", default="xfeat", help="dense feature extractor (default: xfeat)")
    p.add_argument("--fine-long-edge", type=int, default=640,
                   help="long edge of the fine feature grid in px (default 640)")
    p.add_argument("--num-landmarks", type=int, default=16384, help="landmarks to sample (default 16384)")
    p.add_argument("--landmark-sampling", choices=("cras", "random"), default="cras",
                   help="C.R-A.S or random (ablation)")
    p.add_argument("--no-canonical-heading", action="store_true",
                   help="extract features as the images are, not north-up (ablation; the localizer follows the map)")
    p.add_argument("--detector-iterations", type=int, default=300, help="L-G.D optimizer steps (default 300)")
    p.add_argument("--partition-grid", default="1x1", metavar="MxN", help="cells along x and y (default 1x1)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu or cuda")
    p.add_argument("--seed", type=int, default=0, help="random seed (landmarks, detector)")
    p.add_argument("--geo-origin", metavar="LAT,LON,ALT", help="geodetic position of the map origin (optional)")
    p.add_argument("--holdout-every", type=int, default=0, metavar="K",
                   help="keep every K-th image out, to evaluate the fit")
    p.add_argument("--fit-pixel-stride", type=int, default=None, metavar="S",
                   help="fit features on every S-th fine pixel (default: 1 for --gaussians; for Gaussians trained "
                   "here, --fine-long-edge // --train-long-edge: no finer than they were trained)")
    p.add_argument("--train-iterations", type=int, default=600,
                   help="Gaussian training iterations without --gaussians (default 600)")
    p.add_argument("--train-long-edge", type=int, default=256,
                   help="training resolution, long image edge in px (default 256)")
    p.add_argument("--train-max-gaussians", type=int, default=200_000,
                   help="cap on the trained Gaussians (default 200000)")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="where the per-cell training, per-view feature and per-cell fitting tasks run: local "
                   "(this machine) or ray (a local Ray instance, or the cluster at --ray-address; pip install "
                   "'hi2gsloc_ros[ray]'); default local")
    p.add_argument("--ray-address", metavar="ADDR",
                   help="Ray cluster to run the tasks on (auto or HOST:PORT; needs --executor ray; every node must "
                   "see the input files and the output's parent folder)")
    p.add_argument("--workers", "--train-workers", dest="workers", type=int, default=1,
                   help="local: worker processes (1 = in this process); ray without --ray-address: CPUs of the "
                   "local Ray instance (default 1; --train-workers is the older name)")
    p.add_argument("--force", action="store_true", help="replace MAP_DIR if it exists")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("-v", "--verbose", action="store_true", help="log every stage")
    return p


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    from hi2gsloc_ros.mapping.build_map import BuildConfig, BuildError, build_map, parse_geo_origin, parse_grid

    argv_list = sys.argv[1:] if argv is None else list(argv)
    try:
        cfg = BuildConfig(
            gaussians=args.gaussians,
            colmap=args.colmap,
            images=args.images,
            out=args.out,
            extractor=args.extractor,
            fine_long_edge=args.fine_long_edge,
            num_landmarks=args.num_landmarks,
            landmark_sampling=args.landmark_sampling,
            canonical_heading=not args.no_canonical_heading,
            detector_iterations=args.detector_iterations,
            partition_grid=parse_grid(args.partition_grid),
            train_iterations=args.train_iterations,
            train_long_edge=args.train_long_edge,
            executor=args.executor,
            workers=args.workers,
            ray_address=args.ray_address,
            train={"max_gaussians": args.train_max_gaussians},
            device=args.device,
            seed=args.seed,
            force=args.force,
            geo_origin=parse_geo_origin(args.geo_origin) if args.geo_origin else None,
            holdout_every=args.holdout_every,
            feature_fit={} if args.fit_pixel_stride is None else {"pixel_stride": args.fit_pixel_stride},
            progress=not args.no_progress,
            command=" ".join([PROG, *map(shlex.quote, argv_list)]),
        )
        report = build_map(cfg)
    except BuildError as e:
        print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; no map was written", file=sys.stderr)
        return 130
    except (ValueError, RuntimeError, OSError) as e:  # stage errors (MapError, FeatureFittingError, ...)
        print(f"{PROG}: error: {type(e).__name__}: {' '.join(str(e).split())}", file=sys.stderr)
        return 1
    ev = report.evaluation
    print(
        f"wrote {report.out}: {report.num_gaussians} Gaussians, {report.num_views} views, "
        f"{report.landmarks['selected']} landmarks, detector recall@2px {report.detector['train_recall_2px']:.2f}, "
        f"fit cosine train {ev.get('mean_cosine_train')}, held-out {ev.get('mean_cosine_heldout')}, "
        f"{report.timings_s['total']:.1f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
