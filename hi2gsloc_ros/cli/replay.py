"""hi2gsloc-replay: replay a rosbag2 flight through the localizer (in-process or through the ROS graph) and write a
report folder (poses, metrics, plots, report.md, an MCAP of the estimates). See evaluation/replay.py."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EXIT_BAD_INPUT = 2


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hi2gsloc-replay",
        description="Replay a recorded flight (rosbag2, MCAP or sqlite3) against a hi2gsloc map and write a report "
                    "folder: poses.tum, poses.jsonl, metrics.json, PNG plots, report.md, estimated_poses.mcap.",
    )
    p.add_argument("--map", required=True, type=Path, help="map directory (with map.yaml)")
    p.add_argument("--bag", required=True, type=Path, help="rosbag2 folder or .mcap/.db3 file")
    p.add_argument("--out", required=True, type=Path, help="report folder to create")
    p.add_argument("--force", action="store_true", help="replace --out if it exists")
    p.add_argument("--through-ros", action="store_true",
                   help="publish the bag into a live ROS 2 graph (with /clock) and collect /hi2gsloc/validity and "
                        "/hi2gsloc/pose, instead of calling the localizer in-process")
    p.add_argument("--external-graph", action="store_true",
                   help="with --through-ros: use a graph that is already running (same ROS_DOMAIN_ID) instead of "
                        "starting the node stack in this process")
    p.add_argument("--rate", type=float, default=1.0,
                   help="with --through-ros: at most this many times the bag's speed (0 = no pacing); the replay "
                        "still waits for each image's result unless --no-wait (default 1.0)")
    p.add_argument("--no-wait", action="store_true",
                   help="with --through-ros: publish at --rate without waiting for results (frames the graph "
                        "cannot keep up with are dropped, as with a live camera)")
    p.add_argument("--result-timeout", type=float, default=120.0,
                   help="with --through-ros: seconds to wait for one image's validity record (default 120)")
    p.add_argument("--image-topic", default="/camera/image_raw")
    p.add_argument("--camera-info-topic", default="/camera/camera_info")
    p.add_argument("--gt-topic", default=None,
                   help="ground truth topic (PoseStamped, PoseWithCovarianceStamped or Odometry: camera optical "
                        "frame pose in map); default /ground_truth/pose when the bag has it")
    p.add_argument("--gt-tum", type=Path, default=None, help="ground truth TUM file (camera-to-map) instead")
    p.add_argument("--gt-tolerance", type=float, default=0.005,
                   help="max stamp difference in seconds between an image and its ground truth (default 0.005)")
    p.add_argument("--gsd", type=float, default=None,
                   help="ground sampling distance in metres (default: from the map manifest or scene.yaml)")
    p.add_argument("--wrong-gsd", type=float, default=20.0, help="valid-but-wrong above this many GSD (20)")
    p.add_argument("--wrong-m", type=float, default=1.0, help="... or metres when the GSD is unknown (1.0)")
    p.add_argument("--wrong-deg", type=float, default=5.0, help="... or above this many degrees (5)")
    p.add_argument("--max-frames", type=int, default=None, help="replay only the first N images")
    p.add_argument("--device", default="cpu", help="torch device for the localizer (cpu, cuda)")
    p.add_argument("--localizer-config", type=Path, default=None, help="YAML of LocalizerConfig overrides")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _error(msg: str) -> int:
    # One line, naming the bad input: the contract of every hi2gsloc command.
    print(f"hi2gsloc-replay: error: {' '.join(str(msg).split())}", file=sys.stderr)
    return EXIT_BAD_INPUT


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from hi2gsloc_ros.evaluation.replay import ReplayConfig, ReplayError, run_replay
    from hi2gsloc_ros.formats.bags import BagError

    try:
        loc_cfg = None
        if args.localizer_config is not None:
            import yaml

            if not args.localizer_config.is_file():
                return _error(f"--localizer-config {args.localizer_config} does not exist")
            loc_cfg = yaml.safe_load(args.localizer_config.read_text()) or {}
            if not isinstance(loc_cfg, dict):
                return _error(f"--localizer-config {args.localizer_config} is not a YAML mapping")
        cfg = ReplayConfig(
            map_dir=args.map, bag_path=args.bag, out_dir=args.out, through_ros=args.through_ros, rate=args.rate,
            image_topic=args.image_topic, camera_info_topic=args.camera_info_topic, gt_topic=args.gt_topic,
            gt_tum=args.gt_tum, gt_tolerance_s=args.gt_tolerance, gsd_m=args.gsd, force=args.force,
            max_frames=args.max_frames, device=args.device, localizer_config=loc_cfg,
            wrong_te_gsd=args.wrong_gsd, wrong_te_m=args.wrong_m, wrong_ae_deg=args.wrong_deg,
            progress=not args.no_progress, start_stack=not args.external_graph,
            wait_for_results=not args.no_wait, result_timeout_s=args.result_timeout,
        )
        outcome = run_replay(cfg)
    except (ReplayError, BagError) as e:
        return _error(str(e))
    except KeyboardInterrupt:
        print("hi2gsloc-replay: interrupted (no report written)", file=sys.stderr)
        return 130
    print(outcome.summary())
    print(f"report: {outcome.out_dir / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
