"""Tracking benchmark: synthetic flights streamed in real time through the node graph (map_server, tracker,
mavlink_bridge in one process) with a pymavlink stand-in autopilot on loopback (hi2gsloc_ros/evaluation/stream.py).

Scenes (bench_localizer's, same maps): procedural_150m_nadir, aukerman_150m_tilt30, seneca_150m_nadir (the 150 m
scenes cover 375 m, room for a 200 m kidnap). Each flight: a racetrack at 8 m/s, heading along track, with a
fast 90° yaw turn (2 s), 3 s over-exposed, and a 200 m kidnap; images ray cast from the scene (not the map),
320×240 at 10 Hz (and 30 Hz, and a 640×480 camera, on the procedural scene), stamped with the wall clock at
publication as a camera driver does. A soak loops the procedural flight for ``--soak-s`` to watch memory.

Reported against the targets of the tracking issue (met or not met): pose output rate, p90 interval between the
poses the autopilot received, share of intervals < 200 ms (PX4 EKF2 fuses) and < 250 ms (ArduPilot EKF3),
capture -> MAVLink latency p90, accuracy of the valid poses (GSD, deg), valid-but-wrong poses (> 20 GSD or 5°),
re-acquisition after the kidnap and the blind segment (cold relocalizations until the first right pose),
confidence vs error (Spearman ρ; negative = higher confidence, lower error), RSS at the start and end.

Usage: .venv/bin/python benchmarks/bench_tracking.py (all runs and the soak). Recorded: tracking.md from
``--soak-s 0``, the soak (its own file, tracking_soak.md) from the invocation before it with the same settings.
Quick check: --duration-s 20 --scenes procedural_150m_nadir --no-30hz --no-640 --soak-s 0
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import datetime as dt
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.bench_localizer import get_map, get_scene, log, machine_info, scene_specs  # noqa: E402
from hi2gsloc_ros.evaluation.stream import (  # noqa: E402
    continuous_flight,
    render_flight,
    stream_flight,
    summarize_stream,
)

SCENES = ("procedural_150m_nadir", "aukerman_150m_tilt30", "seneca_150m_nadir")
TARGETS = {  # the tracking issue's figures at 320x240 on this CPU
    "sustained_rate_hz": (">=", 5.0), "interval_ms_p90": ("<=", 200.0), "latency_ms_p90": ("<=", 250.0),
    "median_te_gsd": ("<=", 0.5), "valid_but_wrong": ("==", 0),
}
TARGET_640_HZ = 2.0


def _met(value, op, limit) -> str:
    if value is None:
        return "not measured"
    ok = {">=": value >= limit, "<=": value <= limit, "==": value == limit}[op]
    return "met" if ok else "NOT met"


def run_one(work: Path, spec: dict, rate_hz: float, duration_s: float, width: int, height: int,
            domain: int, loops: int = 1, label: str = "") -> dict:
    from hi2gsloc_ros.geometry.camera import PinholeCamera
    from hi2gsloc_ros.synthetic.scene import build_world

    info, _ = get_scene(work, spec, 50)
    map_dir, _, _ = get_map(work, spec, info)
    world = build_world(info.config)
    base = info.pinhole
    s = width / base.width
    cam = PinholeCamera(base.fx * s, base.fy * s, base.cx * s, base.cy * s, width, height)
    flight = continuous_flight(world.terrain, world.extent, info.config.altitude, spec["tilt"], rate_hz, duration_s)
    cache = work / "tracking_frames" / f"{spec['name']}_{width}x{height}_{rate_hz:g}hz_{duration_s:g}s.npy"
    t = time.perf_counter()
    images = render_flight(world, cam, flight, cache, supersample=2 if width <= 320 else 1)
    log(f"{label or spec['name']}: {len(images)} frames ready in {time.perf_counter() - t:.0f} s; streaming "
        f"{loops * len(images) / rate_hz:.0f} s at {rate_hz:g} Hz")
    res = stream_flight(map_dir, cam, images, rate_hz, domain_id=domain, loops=loops,
                        rss_every_s=30.0 if loops > 1 else None)
    # GSD of the scene's 320 px camera: the map's fine grid, on which a 640 px image is aligned too
    summary = summarize_stream(res, flight, info.gsd_m, loops)
    summary.update(scene=spec["name"], camera=f"{width}x{height}", label=label or spec["name"], gsd_m=info.gsd_m)
    log(f"{summary['label']}: {summary['pose_rate_hz']} Hz to the autopilot ({summary['sustained_rate_hz']} Hz "
        f"sustained), interval p90 "
        f"{summary['interval_ms_p90']} ms, latency p90 {summary['latency_ms_p90']} ms, median TE "
        f"{summary['median_te_gsd']} GSD, valid-but-wrong {summary['valid_but_wrong']}")
    return summary


def render_md(doc: dict) -> str:
    runs = doc["runs"]
    lines = [
        "# Tracking benchmark",
        "",
        f"Command: `{doc['command']}`  ",
        f"Machine: {doc['machine']}  ",
        f"Run: {doc['started_utc']} – {doc['finished_utc']} UTC",
        "",
        "Flights streamed in real time through map_server + tracker + mavlink_bridge (one process), images ray cast "
        "from the scene, stamped at publication; a pymavlink listener on loopback is the autopilot. Intervals and "
        "latency are those of the ODOMETRY messages the listener received (capture stamp = time_usec). 'all' = "
        "poses over the whole flight (cold start, blind segment and kidnap recovery included); 'sustained' = median "
        "poses per 1 s window over the windows the tracker was tracking throughout. GSD = ground sampling distance "
        "of the map's fine grid at the flight altitude.",
        "",
        "| run | camera | Hz | frames | valid / unrel. / failed | to autopilot Hz (all / sustained) | "
        "interval p50 / p90 ms | "
        "< 200 ms | < 250 ms | latency p50 / p90 ms | median TE GSD / AE ° | valid-but-wrong | re-acquired "
        "(cold relocs, s) | ρ(conf, err) | mean conf / share ≤ 1 GSD, 0.25° | RSS MB start → end |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        st = r["statuses"]
        reacq = "; ".join(f"{a['event']}: {a['cold_relocalizations']}, {a['after_s']} s" if a["reacquired"]
                          else f"{a['event']}: no" for a in r["reacquisition"] if a["loop"] == 0)
        lines.append(
            f"| {r['label']} | {r['camera']} | {r['camera_hz']:g} | {r['frames']} | {st['valid']} / {st['unreliable']}"
            f" / {st['failed']} | {r['pose_rate_hz']} / {r['sustained_rate_hz']} | {r['interval_ms_p50']} / "
            f"{r['interval_ms_p90']} | "
            f"{r['share_intervals_lt_200ms']} | {r['share_intervals_lt_250ms']} | {r['latency_ms_p50']} / "
            f"{r['latency_ms_p90']} | {r['median_te_gsd']} / {r['median_ae_deg']} | {r['valid_but_wrong']} | "
            f"{reacq} | {r['confidence_error_spearman']} | {r.get('confidence_mean')} / "
            f"{r.get('share_within_confidence_radius')} | {r['rss_mb_start']} → {r['rss_mb_end']} |")
    lines += ["", "## Targets (320×240, this 2-core CPU)", ""]
    main = [r for r in runs if r["camera"] == "320x240" and r["camera_hz"] == 10 and not r["label"].endswith("soak")]
    for key, (op, limit) in TARGETS.items():
        vals = [r[key] for r in main]
        worst = None
        if vals and all(v is not None for v in vals):
            worst = min(vals) if op == ">=" else max(vals)
        lines.append(f"- {key} {op} {limit:g}: worst over the 10 Hz runs {worst} — **{_met(worst, op, limit)}**")
    r640 = [r for r in runs if r["camera"] == "640x480"]
    if r640:
        v = r640[0]["sustained_rate_hz"]
        lines.append(f"- 640×480 camera ≥ {TARGET_640_HZ:g} Hz: {v} Hz — **{_met(v, '>=', TARGET_640_HZ)}** (the map's "
                     "fine grid is 320 px: the image is resampled onto it)")
    r30 = [r for r in runs if r["camera_hz"] == 30]
    for group, rs in (("10 Hz runs (first pass of each flight)", main), ("30 Hz run", r30), ("640×480 run", r640)):
        reacq = [a for r in rs for a in r["reacquisition"] if a["loop"] == 0]
        if not reacq:
            continue
        ok = all(a["reacquired"] and a["cold_relocalizations"] <= 2 for a in reacq)
        n_ok = sum(a["reacquired"] for a in reacq)
        lines.append(f"- re-acquisition within 2 cold relocalizations after the kidnap and the blind segment, {group}: "
                     f"**{'met' if ok else 'NOT met'}** ({n_ok} of {len(reacq)} events re-acquired)")
    total_frames = sum(r["frames"] for r in runs)
    wrong = sum(r["valid_but_wrong"] for r in runs)
    verdict = "met" if wrong == 0 else "NOT met"
    lines.append(f"- zero valid-but-wrong poses over all {total_frames} frames: **{verdict}** ({wrong})")
    soak = [r for r in runs if r["label"].endswith("soak")]
    if soak:
        r = soak[0]
        lines.append(f"- memory over a {r['duration_s']:.0f} s stream: RSS {r['rss_mb_start']} → {r['rss_mb_end']} MB "
                     f"(trace every 30 s: {r['rss_trace_mb']})")
    lines.append("- with CUDA (gsplat) ≥ 30 Hz at 640×480: **not measured** (no GPU was lent to this run)")
    lines += ["", "## Per-run details", ""]
    for r in runs:
        lines.append(f"- {r['label']}: records by stage {r['modes']}; cold relocalization latency (s) "
                     f"{r['cold_latency_s'][:8]}; bridge {r['bridge']}"
                     + (f"; wrong {r['wrong']}" if r["wrong"] else ""))
        for ts, state, why in r["tracker_transitions"][:10]:
            lines.append(f"  - {ts:.1f} s → {state}: {why}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/hi2gsloc_bench"))
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--duration-s", type=float, default=40.0, help="flight length per 10 Hz run")
    ap.add_argument("--no-30hz", action="store_true")
    ap.add_argument("--no-640", action="store_true")
    ap.add_argument("--soak-s", type=float, default=600.0, help="loop the procedural flight this long (0: skip)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "tracking")
    a = ap.parse_args(argv)
    specs = {s["name"]: s for s in scene_specs()}
    names = [n for n in a.scenes.split(",") if n]
    doc = {"started_utc": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M"),
           "command": "cd /work/main && .venv/bin/python benchmarks/bench_tracking.py "
                      + " ".join(argv or sys.argv[1:]),
           "machine": machine_info(), "runs": []}
    domain = 90
    for name in names:
        spec = specs[name]
        if spec.get("skip"):
            log(f"{name}: skipped ({spec['skip']})")
            continue
        doc["runs"].append(run_one(a.work, spec, 10.0, a.duration_s, 320, 240, domain))
        domain += 1
    first = specs[names[0]]
    if not a.no_30hz:
        doc["runs"].append(run_one(a.work, first, 30.0, 20.0, 320, 240, domain, label=f"{first['name']} 30 Hz"))
        domain += 1
    if not a.no_640:
        doc["runs"].append(run_one(a.work, first, 10.0, 20.0, 640, 480, domain, label=f"{first['name']} 640"))
        domain += 1
    if a.soak_s > 0:
        loops = max(1, round(a.soak_s / a.duration_s))
        doc["runs"].append(run_one(a.work, first, 10.0, a.duration_s, 320, 240, domain, loops=loops,
                                   label=f"{first['name']} soak"))
    doc["finished_utc"] = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps(doc, default=str))
    a.out.with_suffix(".md").write_text(render_md(doc))
    print(render_md(doc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
