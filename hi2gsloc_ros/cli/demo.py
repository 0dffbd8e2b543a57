"""`make demo`: the whole product on an embedded default, end to end, on a CPU.

    python -m hi2gsloc_ros.cli.demo --out demo_out [--fresh]

1. generate the default procedural aerial scene (hi2gsloc_ros.synthetic, fixed seed): the map inputs (COLMAP
   model, images, reference 3DGS PLY);
2. build its feature Gaussian map (mapping.build_map);
3. render a 30 s flight over it at 10 Hz (a racetrack at 8 m/s with a fast 90° yaw turn, 3 s over-exposed, a
   100 m kidnap; images ray cast from the scene, not the map);
4. stream that flight in real time, as a camera driver does (wall-clock stamps), into the node graph of
   ``hi2gsloc-stack`` (map_server, tracker, mavlink_bridge in one process, over DDS) while the MAVLink bridge
   sends ODOMETRY over UDP to a pymavlink listener on 127.0.0.1 standing in for the autopilot;
5. print what the autopilot got (rate, interval and latency percentiles, the share of intervals PX4 and
   ArduPilot fuse, accuracy, state transitions) and write demo_out/report/tracking.md with a timeline plot.

Steps 1 to 3 are reused when their outputs exist, are complete and were made with the same settings (a second
`make demo` only streams); --fresh redoes everything. Measured numbers: README.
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

import numpy as np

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


DEMO_FLIGHT = {"rate_hz": 10.0, "duration_s": 30.0, "speed_mps": 8.0, "kidnap_m": 100.0}


def make_flight(out: Path, state: dict, fresh: bool):
    """The demo flight and its images (cached in out/flight_frames.npy)."""
    from hi2gsloc_ros.evaluation.stream import continuous_flight, render_flight
    from hi2gsloc_ros.synthetic.scene import build_world

    cfg = scene_config()
    world = build_world(cfg)
    cam = cfg.camera_model().pinhole()
    flight = continuous_flight(world.terrain, world.extent, cfg.altitude, cfg.tilt_deg, DEMO_FLIGHT["rate_hz"],
                               DEMO_FLIGHT["duration_s"], speed_mps=DEMO_FLIGHT["speed_mps"],
                               kidnap_m=DEMO_FLIGHT["kidnap_m"], seed=SEED)
    cache = out / "flight_frames.npy"
    key = _digest([cfg, DEMO_FLIGHT])
    if (fresh or state.get("flight") != key) and cache.exists():
        cache.unlink()
    images = render_flight(world, cam, flight, cache, supersample=1)
    state["flight"] = key
    _save_state(out, state)
    return flight, images, cam, cfg.gsd_m


def stream(out: Path, map_dir: Path, flight, images, cam, gsd_m: float, device: str) -> dict:
    from hi2gsloc_ros.evaluation.plots import plot_stream_timeline
    from hi2gsloc_ros.evaluation.stream import stream_flight, summarize_stream

    res = stream_flight(map_dir, cam, images, flight.rate_hz, domain_id=int(os.environ.get("ROS_DOMAIN_ID", 42)),
                        localizer={"device": device})
    s = summarize_stream(res, flight, gsd_m)
    report = out / "report"
    report.mkdir(parents=True, exist_ok=True)
    t0 = res.stamps_ns[0] if res.stamps_ns else 0
    od = sorted(res.odometry, key=lambda m: m["arrival_ns"])
    cap = np.array([(m["time_usec"] * 1000 - t0) / 1e9 for m in od])
    arr = np.array([(m["arrival_ns"] - t0) / 1e9 for m in od])
    plot_stream_timeline(report / "tracking_timeline.png", cap, arr, [(a, b) for a, b, _ in s["tracker_transitions"]],
                         [(e.kind, e.start_s, e.end_s) for e in flight.events], flight.times_s[-1])
    s["report"] = str(report / "tracking.md")
    (report / "tracking.md").write_text(_report_md(s))
    (report / "tracking.json").write_text(json.dumps(s, indent=1, default=str))
    return s


def _table(s: dict) -> str:
    st = s["statuses"]
    reacq = "; ".join(f"{a['event']} after {a['cold_relocalizations']} cold relocalization(s), {a['after_s']} s"
                      if a["reacquired"] else f"{a['event']}: not re-acquired" for a in s["reacquisition"])
    rows = [
        ("frames", f"{s['frames']} at {s['camera_hz']:g} Hz: valid {st['valid']}, unreliable {st['unreliable']}, "
                   f"failed {st['failed']} (by mode: {s['modes']})"),
        ("poses to the autopilot", f"{s['odometry_received']} ODOMETRY, {s['pose_rate_hz']} Hz"),
        ("interval between poses", f"p50 {s['interval_ms_p50']} ms, p90 {s['interval_ms_p90']} ms; "
                                   f"< 200 ms (PX4 fuses): {s['share_intervals_lt_200ms']}, "
                                   f"< 250 ms (ArduPilot): {s['share_intervals_lt_250ms']}"),
        ("capture -> MAVLink", f"p50 {s['latency_ms_p50']} ms, p90 {s['latency_ms_p90']} ms "
                               f"(bridge age limit {s['bridge'].get('max_age_ms')} ms)"),
        ("accuracy (valid)", f"median {s['median_te_gsd']} GSD / {s['median_ae_deg']} deg, p90 {s['p90_te_gsd']} "
                             f"GSD; valid-but-wrong {s['valid_but_wrong']}"),
        ("re-acquisition", reacq or "-"),
        ("tracker states", ", ".join(f"{t:g} s {state}" for t, state, _why in s["tracker_transitions"][:12])),
        ("confidence vs error", f"Spearman rho {s['confidence_error_spearman']} (negative: higher confidence, lower "
                                f"error); mean confidence {s['confidence_mean']}, share within 1 GSD / 0.25 deg "
                                f"{s['share_within_confidence_radius']}"),
    ]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def _report_md(s: dict) -> str:
    return ("# hi2gsloc demo: tracking report\n\n```\n" + _table(s) + "\n```\n\n"
            "![interval, latency and tracker state over the flight](tracking_timeline.png)\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="hi2gsloc-demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (default demo_out)")
    ap.add_argument("--fresh", action="store_true", help="regenerate the scene and rebuild the map")
    ap.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    args = ap.parse_args(argv)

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
        with _Step(1, 4, f"generate the procedural aerial scene (seed {SEED})") as s:
            scene_dir = make_scene(out, state, args.fresh)
        timings["scene"] = s.seconds
        with _Step(2, 4, "build the feature Gaussian map") as s:
            map_dir = make_map(out, scene_dir, state, args.fresh)
        timings["map"] = s.seconds
        with _Step(3, 4, "render a 30 s flight at 10 Hz (yaw turn, blind segment, kidnap)") as s:
            flight, images, cam, gsd_m = make_flight(out, state, args.fresh)
        timings["flight"] = s.seconds
        with _Step(4, 4, "stream it in real time through map_server + tracker + mavlink_bridge (DDS, UDP)") as s:
            summary = stream(out, map_dir, flight, images, cam, gsd_m, args.device)
        timings["stream"] = s.seconds
    except DemoError as e:
        # Anything else is a bug in the embedded default and keeps its traceback.
        print(f"hi2gsloc-demo: error: {e}", file=sys.stderr)
        return 1
    total = time.perf_counter() - t_all
    print()
    print("=" * 72)
    print("hi2gsloc demo: what the autopilot got")
    print("=" * 72)
    print(_table(summary))
    print("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()) + f", total {total:.1f} s")
    print(f"report: {summary['report']}")
    (out / "demo_summary.json").write_text(json.dumps({"timings_s": timings, "total_s": total, **summary},
                                                      indent=2, default=str))
    if summary["statuses"]["valid"] and summary["odometry_received"] == 0:
        print("hi2gsloc-demo: error: valid poses were produced but no ODOMETRY reached the listener",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
