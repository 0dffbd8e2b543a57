"""`make demo`: the whole product on an embedded default, end to end, on a CPU.

    python -m hi2gsloc_ros.cli.demo --out demo_out [--fresh]

1. generate the default procedural aerial scene and flight (hi2gsloc_ros.synthetic, fixed seed): the map inputs
   (COLMAP model, images, reference 3DGS PLY) and a rosbag2 flight with exact ground truth;
2. build its feature Gaussian map (mapping.build_map);
3. replay the flight through the real node graph (map_server, sparse_localizer, dense_refiner, mavlink_bridge in
   one process, over DDS, /clock sim time) while the MAVLink bridge sends ODOMETRY over UDP to a pymavlink
   listener on 127.0.0.1 standing in for the autopilot;
4. print the accuracy / reliability / latency table and where the report is (demo_out/report/report.md).

Steps 1 and 2 are reused when their outputs exist, are complete and were made with the same settings (a second
`make demo` only replays); --fresh redoes everything. The sizes below are chosen so that the whole demo, map
building included, finishes well within 20 minutes on a 2-core CPU (measured numbers in the README).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, is_dataclass
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported anywhere: ODOMETRY is MAVLink 2 only

SEED = 7
STATE_FILE = "demo_state.json"


class DemoError(RuntimeError):
    pass


def _say(msg: str) -> None:
    print(f"[demo] {msg}", flush=True)


class _Step:
    """Prints what a step does, then how long it took."""

    def __init__(self, number: int, total: int, what: str):
        self.label = f"step {number}/{total}: {what}"

    def __enter__(self):
        _say(self.label + " ...")
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, exc_type, exc, tb):
        dt = time.perf_counter() - self.t0
        _say(f"{self.label}: {'done' if exc_type is None else 'FAILED'} in {dt:.1f} s")
        self.seconds = dt
        return False


# ------------------------------------------------------------------------------------------------ settings
def _plain(obj):
    if is_dataclass(obj):
        return {k: _plain(v) for k, v in asdict(obj).items()}
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(_plain(obj), sort_keys=True, default=str).encode()).hexdigest()[:16]


def scene_config():
    """The embedded default scene and flight, sized for a 2-core CPU."""
    from hi2gsloc_ros.synthetic import SceneConfig

    return SceneConfig(seed=SEED, **DEMO_SCENE)


def build_config(scene_dir: Path, map_dir: Path):
    from hi2gsloc_ros.mapping.build_map import BuildConfig

    return BuildConfig(colmap=scene_dir / "sparse" / "0", images=scene_dir / "images", out=map_dir,
                       gaussians=scene_dir / "scene.ply", **DEMO_BUILD)


# Overrides of the synthetic / build defaults for the demo (the rest keeps the library defaults). Sized for a
# 2-core CPU: 320 x 240 px at 100 m (GSD ~0.4 m), 16 survey views for the map, a 20-image query flight between
# the survey lines, features at the image resolution (fine_long_edge 320: 4x fewer pixels than 640).
DEMO_SCENE: dict = {"area": 200.0, "width": 320, "height": 240, "num_train": 16, "num_query": 20}
DEMO_BUILD: dict = {"fine_long_edge": 320, "num_landmarks": 4096, "detector_iterations": 100, "seed": SEED}


# ------------------------------------------------------------------------------------------------ state
def _load_state(out: Path) -> dict:
    p = out / STATE_FILE
    try:
        return json.loads(p.read_text()) if p.is_file() else {}
    except (OSError, json.JSONDecodeError):
        return {}


def _save_state(out: Path, state: dict) -> None:
    tmp = out / (STATE_FILE + ".tmp")
    tmp.write_text(json.dumps(state, indent=2))
    os.replace(tmp, out / STATE_FILE)


def _scene_ok(scene_dir: Path) -> bool:
    return ((scene_dir / "scene.yaml").is_file() and (scene_dir / "flight_bag" / "metadata.yaml").is_file()
            and (scene_dir / "sparse" / "0").is_dir() and (scene_dir / "images").is_dir())


def _map_ok(map_dir: Path) -> bool:
    if not (map_dir / "map.yaml").is_file():
        return False
    try:
        from hi2gsloc_ros.map.store import MapStore

        MapStore(map_dir)  # validates the manifest and every file's size
        return True
    except Exception:  # noqa: BLE001 - any problem means: rebuild
        return False


# ------------------------------------------------------------------------------------------------ MAVLink
# ------------------------------------------------------------------------------------------------ steps
def make_scene(out: Path, state: dict, fresh: bool) -> Path:
    from hi2gsloc_ros.synthetic import generate_scene

    scene_dir = out / "scene"
    cfg = scene_config()
    key = _digest(cfg)
    if not fresh and state.get("scene") == key and _scene_ok(scene_dir):
        _say(f"  reusing {scene_dir} (same settings; --fresh to regenerate)")
        return scene_dir
    if scene_dir.exists():
        shutil.rmtree(scene_dir)
    state.pop("scene", None)
    state.pop("map", None)  # a new scene invalidates the map
    _save_state(out, state)
    generate_scene(cfg, scene_dir)
    if not _scene_ok(scene_dir):
        raise DemoError(f"scene generation did not produce a complete scene in {scene_dir}")
    state["scene"] = key
    _save_state(out, state)
    return scene_dir


def make_map(out: Path, scene_dir: Path, state: dict, fresh: bool) -> Path:
    from hi2gsloc_ros.mapping.build_map import build_map

    map_dir = out / "map"
    cfg = build_config(scene_dir, map_dir)
    key = _digest([cfg, state.get("scene")])
    if not fresh and state.get("map") == key and _map_ok(map_dir):
        _say(f"  reusing {map_dir} (same settings; --fresh to rebuild)")
        return map_dir
    if map_dir.exists():
        shutil.rmtree(map_dir)
    state.pop("map", None)
    _save_state(out, state)
    build_map(cfg)
    if not _map_ok(map_dir):
        raise DemoError(f"map building did not produce a valid map in {map_dir}")
    state["map"] = key
    _save_state(out, state)
    return map_dir


class _StackKeepingBridgeStats:
    """The replay's in-process stack, reading the MAVLink bridge's counters (sent, dropped by reason) just before
    the stack shuts down, so the demo can account for every valid pose."""

    def __init__(self, cfg, context):
        from hi2gsloc_ros.evaluation.replay import start_stack_in_process

        self.handle = start_stack_in_process(cfg, context)
        self.bridge_stats = None

    def shutdown(self) -> None:
        node = self.handle.stack.nodes.get("mavlink_bridge")
        bridge = getattr(node, "_bridge", None)
        if bridge is not None:
            try:
                self.bridge_stats = bridge.stats()
            except Exception:  # noqa: BLE001 - counters are informative only
                pass
        self.handle.shutdown()


def replay(out: Path, scene_dir: Path, map_dir: Path, device: str, max_frames: int | None):
    from hi2gsloc_ros.evaluation.replay import ReplayConfig, run_replay
    from hi2gsloc_ros.evaluation.stream import MavlinkListener

    listener = MavlinkListener()
    _say(f"  MAVLink: pymavlink listener (stand-in autopilot) on udp 127.0.0.1:{listener.port}")
    # The synthetic query flight covers ~21 m between images (2 Hz): above the bridge's default 3 m jump threshold
    # every pose would count as a reset; 60 m still flags a real relocalization jump.
    bridge = {"connection": f"udpout:127.0.0.1:{listener.port}", "profile": "px4", "message": "odometry",
              "jump_threshold_m": 60.0}
    cfg = ReplayConfig(
        map_dir=map_dir, bag_path=scene_dir / "flight_bag", out_dir=out / "report", through_ros=True, rate=1.0,
        force=True, device=device, max_frames=max_frames,
        stack_params={"nodes": ["map_server", "sparse_localizer", "dense_refiner", "mavlink_bridge"],
                      "mavlink_bridge": bridge},
    )
    stacks: list[_StackKeepingBridgeStats] = []

    def factory(c, context):
        stacks.append(_StackKeepingBridgeStats(c, context))
        return stacks[-1]

    try:
        outcome = run_replay(cfg, stack_factory=factory)
        # The last ODOMETRY may still be in flight on the loopback: wait (up to 3 s) until the listener has as
        # many as the bridge wrote, instead of a fixed pause (one run in four of an earlier 0.5 s pause came up
        # one short; whether that one was late or lost is not known).
        sent = stacks[0].bridge_stats.poses_sent if stacks and stacks[0].bridge_stats is not None else None
        deadline = time.monotonic() + (3.0 if sent else 0.5)
        while time.monotonic() < deadline and not (sent and listener.counts.get("ODOMETRY", 0) >= sent):
            time.sleep(0.05)
    finally:
        listener.close()
    return outcome, listener, (stacks[0].bridge_stats if stacks else None)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="hi2gsloc-demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (default demo_out)")
    ap.add_argument("--fresh", action="store_true", help="regenerate the scene and rebuild the map")
    ap.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    ap.add_argument("--max-frames", type=int, default=None, help="replay only the first N images")
    args = ap.parse_args(argv)
    from hi2gsloc_ros.evaluation.replay import ReplayError

    # Keep DDS on this machine (the Makefile sets the same); a demo must not talk to other robots' graphs.
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    t_all = time.perf_counter()
    out: Path = args.out
    if args.fresh and out.exists():
        _say(f"--fresh: removing {out}")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    state = _load_state(out)
    timings: dict[str, float] = {}
    try:
        with _Step(1, 3, f"generate the procedural aerial scene and flight (seed {SEED})") as s:
            scene_dir = make_scene(out, state, args.fresh)
        timings["scene"] = s.seconds
        with _Step(2, 3, "build the feature Gaussian map") as s:
            map_dir = make_map(out, scene_dir, state, args.fresh)
        timings["map"] = s.seconds
        with _Step(3, 3, "replay the flight through the node graph (DDS, /clock) with the MAVLink bridge") as s:
            outcome, listener, bridge_stats = replay(out, scene_dir, map_dir, args.device, args.max_frames)
        timings["replay"] = s.seconds
    except (DemoError, ReplayError) as e:
        # Anything else is a bug in the embedded default and keeps its traceback.
        print(f"hi2gsloc-demo: error: {e}", file=sys.stderr)
        return 1
    total = time.perf_counter() - t_all
    m = outcome.metrics
    n_valid = m["counts"]["valid"]
    odo = listener.counts.get("ODOMETRY", 0)
    print()
    print("=" * 72)
    print("hi2gsloc demo: results")
    print("=" * 72)
    print(outcome.summary())
    print(f"MAVLink: {odo} ODOMETRY messages received by the listener for {n_valid} valid poses "
          f"({listener.counts.get('HEARTBEAT', 0)} HEARTBEATs; all: {dict(sorted(listener.counts.items()))})")
    if bridge_stats is not None:
        print(f"MAVLink bridge: {bridge_stats.poses_received} poses in, {bridge_stats.poses_sent} sent, dropped "
              f"{dict(bridge_stats.dropped) or 'none'}, reset_counter {bridge_stats.reset_counter}")
    print("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()) + f", total {total:.1f} s")
    print(f"report: {outcome.out_dir / 'report.md'}")
    summary = {"timings_s": timings, "total_s": total, "mavlink_counts": listener.counts,
               "odometry_received": odo, "valid_poses": n_valid, "report": str(outcome.out_dir / "report.md")}
    (out / "demo_summary.json").write_text(json.dumps(summary, indent=2))
    if n_valid and odo == 0:
        print("hi2gsloc-demo: error: valid poses were produced but no ODOMETRY reached the listener",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
