"""Large-map benchmark: a km² partitioned map paged under the memory budget while the tracker flies over it.

The map (``hi2gsloc_ros/synthetic/large_area.py``): 2.4 km x 2.4 km, one Gaussian every 0.75 m (10.24M Gaussians,
SH degree 1, 64-D float16 features), 4 x 4 VastGaussian cells of 600 m, generated directly as Gaussians and
written in the map-directory format with the real MapWriter; opened with the real MapStore under the budget
(default 2 GB, the map_server's). The flight (``survey_flight``): 5.1 km at 120 m, two legs along the borders
between cell rows (each sees two rows of cells, so the flight needs all 16 cells, more than the budget holds) and
a half-circle turn, nadir camera 320 x 240 (f = 260 px, GSD 0.46 m), images rendered from the map's Gaussians.

Each run is a fresh process (its own peak RSS, a cold store): the real Tracker (``localize.tracking``, default
LocalizerConfig) starts from the known take-off pose (``Tracker.start_from_pose``: the map's features are
synthetic, so a cold relocalization is not meaningful here). The camera (10 Hz) streams in real time: each frame
comes out at its flight-time stamp on the wall clock and the tracker takes the newest frame when it is free (as the
tracker node does; ``--back-to-back``: every frame, one after the other, flight time faster than the wall clock).
Runs: background prefetch on (``PrefetchConfig()`` defaults) and off (cells loaded on demand by the render path).
Per frame: tracking latency, resident map bytes, RSS, the cell loads that overlapped the frame.

Usage: .venv/bin/python benchmarks/bench_scale.py            (recorded: benchmarks/results/scale.md / .json)
       .venv/bin/python benchmarks/bench_scale.py --quick    (600 m map, 0.64M Gaussians, ~1 km flight)
Generated data is cached under /tmp/hi2gsloc_bench_scale (map directory and frames, ~2.3 GB for the full map);
--quick writes its table there too (scale_quick.md), not into benchmarks/results.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import bisect
import datetime as dt
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.bench_localizer import log, machine_info  # noqa: E402
from hi2gsloc_ros.geometry.poses import pose_errors  # noqa: E402
from hi2gsloc_ros.synthetic.large_area import LargeAreaConfig, generate_large_area, render_frames, survey_flight  # noqa: E402

ALTITUDE_M = 120.0
TARGET_RSS_MB = 2.5 * 1024
TARGET_PAGING_DELAY_MS = 50.0


def _pct(v, q):
    return None if len(v) == 0 else round(float(np.percentile(np.asarray(v, dtype=np.float64), q)), 1)


def _dir_bytes(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class FrameFile:
    """The rendered frames ([F, H, W, 3] uint8 .npy), one frame per ``read`` with pread: not memory-mapped, so
    the frames the flight has shown do not stay resident in this process and count in the peak RSS the benchmark
    reports for the tracker (a mapped 10 Hz flight is 0.6 GB)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self._fd = os.open(path, os.O_RDONLY)
        with open(path, "rb") as f:
            major, _ = np.lib.format.read_magic(f)
            read_header = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read_header(f)
            self._offset = f.tell()
        if fortran or dtype != np.uint8 or len(shape) != 4:
            raise ValueError(f"{path}: expected C-order uint8 [F, H, W, 3] frames, got {dtype} {shape}")
        self.shape = shape

    def read(self, k: int) -> np.ndarray:
        size = int(np.prod(self.shape[1:]))
        buf = os.pread(self._fd, size, self._offset + k * size)
        return np.frombuffer(buf, dtype=np.uint8).reshape(self.shape[1:]).copy()


def config_for(quick: bool) -> LargeAreaConfig:
    return LargeAreaConfig(size_m=600.0, grid=4) if quick else LargeAreaConfig()


def prepare(work: Path, quick: bool, speed: float, rate: float) -> dict:
    """Generate (or reuse) the map and the flight's frames; -> what the runs need and the generation figures."""
    cfg = config_for(quick)
    tag = f"{'quick' if quick else 'full'}_{cfg.size_m:g}m_{cfg.spacing_m:g}_{cfg.grid}x{cfg.grid}_sh{cfg.sh_degree}"
    map_dir = work / f"map_{tag}"
    meta_path = work / f"map_{tag}.json"
    if not (map_dir / "map.yaml").is_file() or not meta_path.is_file():
        log(f"generating {cfg.num_gaussians / 1e6:.2f}M Gaussians in {cfg.grid ** 2} cells -> {map_dir}")
        work.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        generate_large_area(cfg, map_dir, progress=lambda i, n: log(f"  cell {i}/{n}"))
        meta_path.write_text(json.dumps({"generation_s": round(time.perf_counter() - t0, 1)}))
    meta = json.loads(meta_path.read_text())
    frames, length = survey_flight(cfg, ALTITUDE_M, speed, rate)
    frames_path = work / f"frames_{tag}_{speed:g}mps_{rate:g}hz.npy"
    if not frames_path.is_file():
        log(f"rendering {len(frames)} frames of the {length / 1000:.2f} km flight")
        t0 = time.perf_counter()
        images = render_frames(map_dir, cfg.camera, [T for _, T in frames], budget_bytes=1 << 30)
        tmp = frames_path.with_suffix(".tmp.npy")
        np.save(tmp, images)
        tmp.replace(frames_path)
        meta["frames_render_s"] = round(time.perf_counter() - t0, 1)
        meta_path.write_text(json.dumps(meta))
    return {"config": cfg.to_dict(), "map_dir": str(map_dir), "frames_path": str(frames_path),
            "num_frames": len(frames), "flight_m": round(length, 1), "speed_mps": speed, "rate_hz": rate,
            "generation_s": meta["generation_s"], "frames_render_s": meta.get("frames_render_s"),
            "disk_bytes": _dir_bytes(map_dir), "num_gaussians": cfg.num_gaussians, "num_cells": cfg.grid ** 2}


def run_one(prep: dict, prefetch: bool, budget_bytes: int, horizon_s: float, stride: int, realtime: bool) -> dict:
    """One flight in this process -> per-frame records and summary. realtime: frames come at their stamps on the
    wall clock and the tracker takes the newest one when it is free (the others are dropped, as the tracker node
    does); otherwise back to back (flight time runs faster than the wall clock, the prefetch horizon with it)."""
    import torch

    from hi2gsloc_ros.localize.pipeline import Localizer, LocalizerConfig
    from hi2gsloc_ros.localize.tracking import TRACKING, PrefetchConfig, Tracker
    from hi2gsloc_ros.map.store import MapStore
    from hi2gsloc_ros.nodes.common import shorten_gil_switch_interval

    torch.set_num_threads(2)
    # as in the tracker node's process: the prefetch thread's Python work must not hold the GIL for 5 ms slices
    shorten_gil_switch_interval()
    cfg = LargeAreaConfig(**{**prep["config"], "camera": config_for(False).camera})
    cam = cfg.camera
    frames, _ = survey_flight(cfg, ALTITUDE_M, prep["speed_mps"], prep["rate_hz"])
    images = FrameFile(prep["frames_path"])
    rss_start = _rss_mb()
    t0 = time.perf_counter()
    store = MapStore(prep["map_dir"], budget_bytes=budget_bytes, crop_views=True)
    open_s = time.perf_counter() - t0
    loc = Localizer(store, LocalizerConfig())
    tracker = Tracker(loc, PrefetchConfig(enabled=prefetch, horizon_s=horizon_s))
    frames = frames[::stride]

    def start(k: int, why: str) -> None:
        # the known pose and velocity at take-off: the true poses of frames k - 1 and k seed the motion model
        tracker.start_from_pose(frames[k - 1][0], frames[k - 1][1], cam, why=why)
        tracker.motion.update(frames[k][0], frames[k][1])

    start(1, "take-off pose")
    recs, restarts, dropped = [], 0, 0
    stamps = [stamp for stamp, _ in frames]
    wall0 = time.perf_counter()
    i = 2
    while i < len(frames):
        if realtime:  # the camera's clock is the wall clock: wait for frame i, or take the newest one already out
            now_ns = stamps[2] + (time.perf_counter() - wall0) * 1e9
            if now_ns < stamps[i]:
                time.sleep((stamps[i] - now_ns) / 1e9)
            newest = bisect.bisect_right(stamps, stamps[2] + (time.perf_counter() - wall0) * 1e9) - 1
            dropped += max(newest, i) - i
            i = max(newest, i)
        stamp, T_gt = frames[i]
        # the cold path cannot work on synthetic features (and costs minutes and GBs on this map): restart from the
        # true pose instead, and count it, when the tracker is LOST or its last pose is too old to predict from
        restarted = tracker.state != TRACKING or tracker.motion.predict(stamp) is None
        if restarted:
            restarts += 1
            start(i - 1, "benchmark restart from the true pose")
        image = images.read(i * stride)
        ts = time.perf_counter()
        f = tracker.process(image, cam, stamp)
        te = time.perf_counter()
        err = pose_errors(f.result.T_cam_world, T_gt) if f.result.T_cam_world is not None else (None, None)
        recs.append({"i": i, "t0": ts, "t1": te, "ms": (te - ts) * 1000.0, "status": f.result.status,
                     "mode": f.mode, "te_m": None if err[0] is None else float(err[0]),
                     "ae_deg": None if err[1] is None else float(err[1]),
                     "resident": store.resident_bytes, "rss_mb": _rss_mb(), "reason": f.result.reason[:120],
                     "after_restart": restarted})
        i += 1
    wall = time.perf_counter() - wall0
    tracker.close()
    store.close()
    loads = list(store.load_log)
    for r in recs:  # the loads (either path) whose read overlapped the frame
        r["loads"] = [(ld.cell_id, ld.source) for ld in loads if ld.started < r["t1"] and ld.finished > r["t0"]]
    # paging delay: a tracked frame's latency above the median of its neighbours that had no load. Like with like:
    # frames that failed tracking (their dense fallback costs more) or followed a restart are compared with none
    for r in recs:
        r["normal"] = r["mode"] == "track" and r["status"] == "valid" and not r["after_restart"]
    for k, r in enumerate(recs):
        near = [q["ms"] for q in recs[max(1, k - 5):k + 6] if not q["loads"] and q["normal"] and q is not r]
        r["delay_ms"] = r["ms"] - float(np.median(near)) if near and r["normal"] else None
    delays = [r["delay_ms"] for r in recs[1:] if r["loads"] and r["delay_ms"] is not None]
    abnormal_with_load = [r for r in recs[1:] if r["loads"] and not r["normal"]]
    lat = [r["ms"] for r in recs[1:]]  # frame 0: the first view's cells load on demand in both runs
    with_load = [r["ms"] for r in recs[1:] if r["loads"]]
    without_load = [r["ms"] for r in recs[1:] if not r["loads"]]
    demand = [ld for ld in loads if ld.source == "demand"]
    valid = [r for r in recs if r["status"] == "valid"]
    te = [r["te_m"] for r in valid]
    return {
        "prefetch": prefetch, "horizon_s": horizon_s, "budget_bytes": budget_bytes, "open_s": round(open_s, 3),
        "realtime": realtime, "frames": len(recs), "dropped": dropped, "wall_s": round(wall, 1), "valid": len(valid),
        "restarts": restarts,
        "latency_ms_p50": _pct(lat, 50), "latency_ms_p99": _pct(lat, 99), "latency_ms_max": _pct(lat, 100),
        "frames_with_load": len(with_load), "latency_ms_p50_with_load": _pct(with_load, 50),
        "latency_ms_p99_with_load": _pct(with_load, 99), "latency_ms_max_with_load": _pct(with_load, 100),
        "latency_ms_p99_without_load": _pct(without_load, 99),
        "paging_delay_ms_p50": _pct(delays, 50), "paging_delay_ms_p99": _pct(delays, 99),
        "paging_delay_ms_max": _pct(delays, 100), "paging_delay_frames": len(delays),
        "not_tracked_with_load": [(r["i"], round(r["ms"]), r["status"]) for r in abnormal_with_load],
        "frames_with_demand_load": sum(any(s == "demand" for _, s in r["loads"]) for r in recs[1:]),
        "cell_loads": len(loads), "demand_loads": len(demand), "prefetch_loads": len(loads) - len(demand),
        "failed_loads": sum(1 for ld in loads if ld.error), "prefetch_skipped": store.prefetch_skipped,
        "cell_load_s_p50": _pct([ld.seconds for ld in loads if not ld.error], 50),
        "cell_load_s_max": _pct([ld.seconds for ld in loads if not ld.error], 100),
        "cell_mb": round(float(np.median([ld.nbytes for ld in loads if not ld.error])) / 2**20, 1) if loads else None,
        "resident_mb_max": round(max(r["resident"] for r in recs) / 2**20, 1),
        "store_peak_resident_mb": round(store.peak_resident_bytes / 2**20, 1),
        "resident_over_budget_frames": sum(r["resident"] > budget_bytes for r in recs),
        "rss_mb_start": round(rss_start, 1), "rss_mb_max_sampled": round(max(r["rss_mb"] for r in recs), 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "median_te_m": _pct(te, 50), "max_te_m": _pct(te, 100),
        "median_ae_deg": _pct([r["ae_deg"] for r in valid], 50),
        "statuses": {s: sum(r["status"] == s for r in recs) for s in ("valid", "unreliable", "failed")},
        "unreliable_reasons": sorted({r["reason"] for r in recs if r["status"] != "valid"})[:5],
        "cells_loaded": sorted({ld.cell_id for ld in loads}),
        "slowest_frames": [{"i": r["i"], "ms": round(r["ms"]), "mode": r["mode"], "status": r["status"],
                            "loads": r["loads"], "delay_ms": None if r["delay_ms"] is None else round(r["delay_ms"]),
                            "after_restart": r["after_restart"], "reason": r["reason"][:80]}
                           for r in sorted(recs[1:], key=lambda q: -q["ms"])[:6]],
        "latency_trace_ms": [round(r["ms"]) for r in recs],
        "resident_trace_mb": [round(r["resident"] / 2**20) for r in recs],
    }


def _met(ok: bool) -> str:
    return "**met**" if ok else "**NOT met**"


def render_md(doc: dict) -> str:
    p, runs = doc["prep"], doc["runs"]
    on = next(r for r in runs if r["prefetch"])
    off = next(r for r in runs if not r["prefetch"])
    budget_mb = on["budget_bytes"] / 2**20
    lines = [
        "# Large-map benchmark (paging under the budget while tracking)", "",
        f"Command: `{doc['command']}`  ", f"Machine: {doc['machine']}  ",
        f"Run: {doc['started_utc']} – {doc['finished_utc']} UTC (load average at the start in the machine line: "
        "above 2 the cores were shared with other jobs, whose load the latencies include).", "",
        f"Map: {p['num_gaussians'] / 1e6:.2f}M Gaussians, {p['num_cells']} cells, "
        f"{p['config']['size_m'] / 1000:g} km x {p['config']['size_m'] / 1000:g} km, "
        f"spacing {p['config']['spacing_m']} m, "
        f"SH degree {p['config']['sh_degree']}, {p['config']['feature_dim']}-D float16 features (synthetic, "
        f"hi2gsloc_ros/synthetic/large_area.py); disk {p['disk_bytes'] / 2**30:.2f} GiB; generation "
        f"{p['generation_s']} s; flight frames rendered in {p['frames_render_s']} s.  ",
        f"Flight: {p['flight_m'] / 1000:.2f} km at {ALTITUDE_M:g} m, {p['speed_mps']:g} m/s, frames at "
        f"{p['rate_hz'] / p['stride']:g} Hz, 320 x 240, " + (
            "streamed in real time: each frame comes out at its flight-time stamp on the wall clock and the tracker "
            "takes the newest one when it is free (the frames it was too busy for are dropped, as the tracker node "
            "does). " if on["realtime"] else
            "processed back to back (flight time runs faster than the wall clock: the prefetch horizon is shorter "
            "in wall time than in flight). ") + "The motion model is "
        "seeded with the true poses of the first two frames (take-off pose and velocity).  ",
        f"Budget: {budget_mb:.0f} MiB; prefetch horizon {on['horizon_s']:g} s of flight time.", "",
        "| run | frames tracked | dropped | valid | restarts | latency p50 / p99 / max ms | frames with a cell load "
        "(p50 / p99 / max ms) | frames with a demand load | cell loads (demand / prefetch / skipped) | "
        "cell load s p50 / max | resident MiB max | peak RSS MiB | map open s | median TE m / AE ° | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        lines.append(
            f"| prefetch {'on' if r['prefetch'] else 'off'} | {r['frames']} | {r.get('dropped')} | {r['valid']} | "
            f"{r['restarts']} | "
            f"{r['latency_ms_p50']} / {r['latency_ms_p99']} / {r['latency_ms_max']} | {r['frames_with_load']} "
            f"({r['latency_ms_p50_with_load']} / {r['latency_ms_p99_with_load']} / {r['latency_ms_max_with_load']}) | "
            f"{r['frames_with_demand_load']} | {r['demand_loads']} / {r['prefetch_loads']} / {r['prefetch_skipped']} | "
            f"{r['cell_load_s_p50']} / {r['cell_load_s_max']} | {r['resident_mb_max']} | {r['peak_rss_mb']} | "
            f"{r['open_s']} | {r['median_te_m']} / {r['median_ae_deg']} | {r['wall_s']} |")
    delay = on["paging_delay_ms_p99"]
    lines += [
        "", "Latency = one `Tracker.process` call (the first tracked frame excluded: its cells load on demand in both "
        "runs). "
        "'With a cell load' = frames during which a cell's read (either path) was in progress; a frame's paging "
        "delay = its latency minus the median latency of the frames within ±5 of it that had no load, over the "
        "frames tracked valid (not after a restart) on both sides: a frame that failed tracking is slower by "
        "its dense fallback, loads or not (those that overlapped a load are listed in the details). Cell load = read "
        "+ SHA-256 check + PLY parse of one cell (~" + f"{on['cell_mb']} MiB). Restarts: frames after which the "
        "tracker was LOST and the benchmark restarted it from the true pose (the cold path needs XFeat features).",
        "", "## Targets", "",
        f"- resident map bytes ≤ budget at every frame: max {on['resident_mb_max']} / {off['resident_mb_max']} MiB "
        f"(on / off; store's own peak incl. reads in flight {on['store_peak_resident_mb']} / "
        f"{off['store_peak_resident_mb']}) vs {budget_mb:.0f} MiB — "
        f"{_met(on['resident_over_budget_frames'] == 0 and off['resident_over_budget_frames'] == 0)}",
        f"- peak RSS ≤ {TARGET_RSS_MB:.0f} MiB on the {p['num_gaussians'] / 1e6:.1f}M map (tracker process, one "
        f"process = the node stack's memory minus rclpy): {on['peak_rss_mb']} MiB with prefetch, "
        f"{off['peak_rss_mb']} without — {_met(max(on['peak_rss_mb'], off['peak_rss_mb']) <= TARGET_RSS_MB)}",
        f"- no frame delayed > {TARGET_PAGING_DELAY_MS:g} ms by paging (p99 with prefetch): frames with a demand "
        f"load {on['frames_with_demand_load']}; paging delay of the {on['paging_delay_frames']} tracked frames "
        f"during a (background) load p50 / p99 / max {on['paging_delay_ms_p50']} / {delay} / "
        f"{on['paging_delay_ms_max']} ms — "
        f"{_met(on['frames_with_demand_load'] == 0 and delay is not None and delay <= TARGET_PAGING_DELAY_MS)}",
        f"- for comparison without prefetch: {off['frames_with_demand_load']} frames waited for a demand load; "
        f"their paging delay p50 / p99 / max {off['paging_delay_ms_p50']} / {off['paging_delay_ms_p99']} / "
        f"{off['paging_delay_ms_max']} ms",
        "", "## Per-run details", ""]
    for r in runs:
        lines.append(f"- prefetch {'on' if r['prefetch'] else 'off'}: statuses {r['statuses']}; cells loaded "
                     f"{r['cells_loaded']}; failed loads {r['failed_loads']}; RSS at start {r['rss_mb_start']} MiB, "
                     f"max sampled per frame {r['rss_mb_max_sampled']} MiB; not valid: {r['unreliable_reasons']}; "
                     f"frames not tracked valid during a load (frame, ms, status): {r['not_tracked_with_load']}; "
                     f"slowest frames: {r['slowest_frames']}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/hi2gsloc_bench_scale"))
    ap.add_argument("--quick", action="store_true", help="600 m map (0.64M Gaussians), ~1 km flight")
    ap.add_argument("--budget-mb", type=float, default=None,
                    help="store budget (default 2048 MiB; --quick: 60 %% of the map's bytes)")
    ap.add_argument("--speed", type=float, default=20.0, help="flight speed m/s")
    ap.add_argument("--rate", type=float, default=10.0, help="camera frames per second of flight time")
    ap.add_argument("--horizon-s", type=float, default=4.0, help="prefetch horizon (PrefetchConfig default)")
    ap.add_argument("--stride", type=int, default=1, help="track every stride-th rendered frame (rate / stride Hz)")
    ap.add_argument("--back-to-back", action="store_true",
                    help="process every frame at once after the last instead of at the camera's rate in real time")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--run-one", choices=("on", "off"), help=argparse.SUPPRESS)  # one run in a child process
    ap.add_argument("--prep", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.run_one:
        prep = json.loads(a.prep.read_text())
        res = run_one(prep, a.run_one == "on", int(prep["budget_bytes"]), a.horizon_s, a.stride, not a.back_to_back)
        a.prep.with_name(f"run_{a.run_one}.json").write_text(json.dumps(res))
        return 0
    started = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M")
    machine = machine_info()
    prep = prepare(a.work, a.quick, a.speed, a.rate)
    c = prep["config"]
    map_bytes = prep["num_gaussians"] * (4 * (3 + 4 + 3 + 1 + 3 * (c["sh_degree"] + 1) ** 2) + 2 * c["feature_dim"])
    budget = int(a.budget_mb * 2**20) if a.budget_mb else (int(0.6 * map_bytes) if a.quick else 2 << 30)
    prep["budget_bytes"], prep["map_bytes"], prep["stride"] = budget, map_bytes, a.stride
    prep_path = a.work / "prep.json"
    prep_path.write_text(json.dumps(prep))
    runs = []
    for mode in ("on", "off"):
        log(f"run: prefetch {mode} ({prep['num_frames']} frames, budget {budget / 2**20:.0f} MiB, map "
            f"{map_bytes / 2**20:.0f} MiB)")
        subprocess.run([sys.executable, __file__, "--run-one", mode, "--prep", str(prep_path),
                        "--horizon-s", str(a.horizon_s), "--stride", str(a.stride)]
                       + (["--back-to-back"] if a.back_to_back else []), check=True)
        r = json.loads((a.work / f"run_{mode}.json").read_text())
        log(f"  latency p50/p99 {r['latency_ms_p50']}/{r['latency_ms_p99']} ms, demand-load frames "
            f"{r['frames_with_demand_load']}, resident max {r['resident_mb_max']} MiB, "
            f"peak RSS {r['peak_rss_mb']} MiB, "
            f"valid {r['valid']}/{r['frames']}, restarts {r['restarts']}")
        runs.append(r)
    doc = {"started_utc": started, "finished_utc": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M"),
           "command": "cd /work/main && .venv/bin/python benchmarks/bench_scale.py " + " ".join(argv or sys.argv[1:]),
           "machine": machine, "prep": prep, "runs": runs}
    out = a.out or (a.work / "scale_quick" if a.quick else REPO / "benchmarks" / "results" / "scale")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(doc, default=str))
    md = render_md(doc)
    out.with_suffix(".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
