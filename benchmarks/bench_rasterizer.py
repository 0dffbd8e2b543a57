"""Benchmark of the CPU Gaussian rasterizers (pure torch "cpu" and compiled forward-only "numba") against
DESIGN.md §6.

Scene: random flat Gaussians on a ground plane seen by a nadir camera 100 m up (like an aerial map); their
size is chosen so that about 20 Gaussians overlap a pixel at 640x480 (the 1M set is at the eps2d blur floor,
~30). The same world is rendered at 320x240 (camera scaled), where the blur floor raises the overlap; the
table reports the measured Gaussian-pixel pairs per pixel of each case.

Modes: RGB + depth and 64-channel features + depth, forward only (no autograd) and forward + backward
(loss = weighted sum of the outputs, gradients w.r.t. means, quats, scales, opacities and colours/features);
"weights+vis fwd" is map building's call (visibility + sparse blend weights, no images, no depth), run for the
``--weights-cases``. The numba backend is forward-only: its backward cells are n/a. Each case: one warm-up, then
the median of ``--repeats`` timed runs (wall clock), with its process CPU time. The numba cold compile time
(empty cache, in a subprocess) and its cached first-call time are measured too.

    .venv/bin/python benchmarks/bench_rasterizer.py                 # full table -> benchmarks/results/rasterizer.md
    .venv/bin/python benchmarks/bench_rasterizer.py --quick         # small smoke run, prints only
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hi2gsloc_ros.geometry.camera import PinholeCamera  # noqa: E402
from hi2gsloc_ros.render.backend_torch import generate_pairs, project_gaussians  # noqa: E402
from hi2gsloc_ros.render.rasterizer import render  # noqa: E402

ALTITUDE = 100.0
OVERLAP = 20.0
MODES = ("rgb_fwd", "feat_fwd", "rgb_bwd", "feat_bwd", "bw_fwd")
MODE_TITLES = {
    "rgb_fwd": "RGB+D fwd",
    "feat_fwd": "64ch+D fwd",
    "rgb_bwd": "RGB+D fwd+bwd",
    "feat_bwd": "64ch+D fwd+bwd",
    "bw_fwd": "weights+vis fwd",
}
BACKEND_MODES = {"cpu": MODES, "numba": ("rgb_fwd", "feat_fwd", "bw_fwd")}


NOTES = """Notes:

- Contention: the CPU column is the process CPU time of the run (both threads), which depends far less on
  the other work on the machine than the wall time; on an otherwise idle machine expect a wall time of about
  the CPU time divided by 1.5-2 (most passes run on both cores; the pixel sort does not).
- OpenMP waiting: with torch's default (spinning) OpenMP wait policy and the cores taken by other processes,
  every parallel region waits for a descheduled thread. Measured on this machine on 2026-12-12 (50k Gaussians, 640x480,
  RGB + depth forward, load average ~10): default policy 6-10 s wall / 1.9-3.4 s CPU, `OMP_WAIT_POLICY=PASSIVE`
  1.8-2.1 s wall / 0.73 s CPU, one thread 2.4-2.7 s wall / 0.75 s CPU. A node sharing its CPU should be
  started with `OMP_WAIT_POLICY=PASSIVE` (it must be in the environment before torch is imported).
- Backends: `cpu` is the pure-torch, differentiable backend; `numba` the compiled forward-only tile kernel
  (render/backend_numba.py: per-Gaussian projection, 16x16 tile binning, per-tile stable depth sort, one pass
  over the tiles that blends front to back per pixel with the exact α / early-stop rules; blend weights by a
  second pass into per-pixel slots). `render(backend="auto")` uses numba on the CPU whenever no gradient is
  needed. Both produce the same outputs (test/render/test_rasterizer_numba.py).
- Where the torch forward time goes (torch profiler, 200k Gaussians, 640x480, RGB + depth, ~6.6 M pairs): the
  stable int32 sort of the pair pixel ids and the two random gathers through its permutation about 40 %,
  some 35 streaming passes over the pair arrays (span expansion, α polynomial, exp, log1p, float64 running
  sum, masks) about 45 %, the CSR products about 5 %, projection and culling about 10 %. The pair count is set
  by the semantics (every pixel with α >= 1/255), so the gap of the torch backend to the §6 targets is closed
  by fused pair-stage kernels, not by torch-level restructuring: that is the numba backend, used for everything
  without a gradient. Training (fwd+bwd) runs on the torch backend.
- numba timings: at 1M Gaussians the blending is bound by memory latency (random per-Gaussian reads); the
  per-tile gathered copy of the sorted entries halves it. A map stored in spatial (e.g. Morton) order of its
  Gaussians would make the remaining per-Gaussian reads (projection, colour/feature rows) cache-friendly too.
"""


def nadir_scene(n: int, seed: int = 0):
    """n flat Gaussians on z = 0 filling the view of a 640x480 nadir camera at ALTITUDE (float32).
    Returns (camera 640x480, viewmat [4, 4], means, quats, scales, opacities, colors [n, 3], features [n, 64])."""
    g = torch.Generator().manual_seed(seed)
    width, height = 640, 480
    f = 0.8 * width
    cam = PinholeCamera(f, f, width / 2, height / 2, width, height)
    ground_w = 1.1 * ALTITUDE * width / f
    ground_h = 1.1 * ALTITUDE * height / f
    # Footprint of one Gaussian (α >= 1/255 region) ≈ 2π ln(255 o) (σ_px² + eps2d) pixels, with o ≈ 0.6.
    area_px = OVERLAP * width * height * 1.21 / n
    sigma_px2 = max(area_px / (2 * math.pi * math.log(255 * 0.6)) - 0.3, 0.05)
    sigma_world = math.sqrt(sigma_px2) * ALTITUDE / f
    means = torch.stack(
        [
            (torch.rand(n, generator=g) - 0.5) * ground_w,
            (torch.rand(n, generator=g) - 0.5) * ground_h,
            0.02 * torch.randn(n, generator=g),
        ],
        dim=1,
    )
    angle = torch.rand(n, generator=g) * math.pi  # flat: rotated about the plane normal only
    quats = torch.stack([torch.cos(angle / 2), torch.zeros(n), torch.zeros(n), torch.sin(angle / 2)], dim=1)
    s = sigma_world * torch.exp(0.3 * torch.randn(n, 2, generator=g))
    scales = torch.cat([s, 0.02 * s[:, :1]], dim=1)
    opacities = 0.3 + 0.6 * torch.rand(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    features = torch.nn.functional.normalize(torch.randn(n, 64, generator=g), dim=1)
    # Camera above the origin looking down: camera x = world x, camera y = -world y, camera z = -world z.
    viewmat = torch.tensor([[1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, -1.0, ALTITUDE], [0, 0, 0, 1.0]])
    return cam, viewmat, means, quats, scales, opacities, colors, features


def pairs_per_pixel(scene, cam) -> float:
    _, viewmat, means, quats, scales, opac, _, _ = scene
    with torch.no_grad():
        proj = project_gaussians(means, quats, scales, opac, viewmat, cam.fx, cam.fy, cam.cx, cam.cy, cam.width,
                                 cam.height, 0.01, 1e10, 0.3, False)
        pairs = generate_pairs(proj, cam.width, cam.height)
    return pairs.pair_row.shape[0] / (cam.width * cam.height)


def run_once(scene, cam, mode: str, backend: str = "cpu") -> tuple[float, float]:
    """One render (and backward) -> (wall seconds, process CPU seconds)."""
    _, viewmat, means, quats, scales, opac, colors, feats = scene
    params = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac)]
    values = (colors if mode.startswith("rgb") else feats).clone().requires_grad_(True)
    t0, c0 = time.perf_counter(), time.process_time()
    if mode.endswith("_fwd"):
        with torch.no_grad():
            if mode == "rgb_fwd":
                render(means, quats, scales, opac, camera=cam, viewmat=viewmat, colors=colors, backend=backend)
            elif mode == "feat_fwd":
                render(means, quats, scales, opac, camera=cam, viewmat=viewmat, features=feats, backend=backend)
            else:  # what map building asks for (mapping.feature_fitting.render_weights)
                render(means, quats, scales, opac, camera=cam, viewmat=viewmat, depth=False, visibility=True,
                       blend_weights=True, backend=backend)
        return time.perf_counter() - t0, time.process_time() - c0
    if mode == "rgb_bwd":
        out = render(*params, camera=cam, viewmat=viewmat, colors=values, backend=backend)
        loss = out.rgb.sum() + 0.01 * out.depth.sum()
    else:
        out = render(*params, camera=cam, viewmat=viewmat, features=values, backend=backend)
        loss = out.features.sum() + 0.01 * out.depth.sum()
    loss.backward()
    return time.perf_counter() - t0, time.process_time() - c0


_COMPILE_PROBE = """
import sys, time
sys.path.insert(0, sys.argv[1])
import torch
from hi2gsloc_ros.render.rasterizer import render
from hi2gsloc_ros.geometry.camera import PinholeCamera
g = torch.Generator().manual_seed(0)
n = 50
args = (torch.cat([torch.rand(n, 2, generator=g) - 0.5, 4 + torch.rand(n, 1, generator=g)], 1),
        torch.randn(n, 4, generator=g), 0.1 + 0.1 * torch.rand(n, 3, generator=g), torch.rand(n, generator=g))
cam = PinholeCamera(40.0, 40.0, 20.0, 15.0, 40, 30)
t0, c0 = time.perf_counter(), time.process_time()
render(*args, camera=cam, viewmat=torch.eye(4), colors=torch.rand(n, 3), visibility=True, blend_weights=True,
       backend="numba")
print(time.perf_counter() - t0, time.process_time() - c0)
"""


def numba_first_call(cache_dir: str | None) -> tuple[float, float] | None:
    """(wall, CPU) seconds of the first float32 numba render in a fresh process: every kernel compiled when
    ``cache_dir`` is a new empty NUMBA_CACHE_DIR, loaded from numba's cache when None. None if numba fails."""
    env = dict(os.environ)
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    r = subprocess.run([sys.executable, "-c", _COMPILE_PROBE, str(ROOT)], capture_output=True, text=True, env=env,
                       check=False)
    if r.returncode != 0:
        print(r.stderr, file=sys.stderr)
        return None
    wall, cpu = (float(x) for x in r.stdout.split()[-2:])
    return wall, cpu


def machine_description() -> list[str]:
    lines = []
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        for line in lscpu.splitlines():
            key = line.split(":")[0].strip()
            if key in ("Model name", "CPU(s)", "Thread(s) per core", "Core(s) per socket", "L2 cache", "L3 cache"):
                lines.append(f"- lscpu {key}: {line.split(':', 1)[1].strip()}")
    except OSError:
        pass
    lines.append(f"- nproc: {os.cpu_count()}; torch {torch.__version__}, torch.get_num_threads() = "
                 f"{torch.get_num_threads()}; OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(unset)')}; "
                 f"Python {platform.python_version()}")
    return lines


def load_average() -> str:
    try:
        return " / ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="10k/50k Gaussians, 1 repeat, no file written")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "rasterizer.md")
    ap.add_argument("--skip", default="1000000:640:feat_bwd",
                    help="comma-separated N:width:mode cases to skip (default: 1M 64-channel fwd+bwd at 640x480)")
    ap.add_argument("--backends", default="cpu,numba", help="comma-separated backends to time (cpu, numba)")
    ap.add_argument("--weights-cases", default="200000:640",
                    help="comma-separated N:width cases that also time the weights+vis mode")
    args = ap.parse_args(argv)
    backends = [b for b in args.backends.split(",") if b]
    for b in backends:
        if b not in BACKEND_MODES:
            ap.error(f"unknown backend {b!r}")
    weights_cases = {s for s in args.weights_cases.split(",") if s}

    counts = (10_000, 50_000) if args.quick else (50_000, 200_000, 1_000_000)
    repeats = 1 if args.quick else args.repeats
    skip = {s for s in args.skip.split(",") if s}
    started = _dt.datetime.now(_dt.timezone.utc)
    load_start = load_average()
    compile_cold = compile_cached = None
    if "numba" in backends:
        import tempfile

        with tempfile.TemporaryDirectory(prefix="numba-cache-") as d:
            compile_cold = numba_first_call(d)
        compile_cached = numba_first_call(None)
        print(f"numba first render: cold compile {compile_cold}, cached {compile_cached} (wall s, CPU s)", flush=True)
    rows = []
    t_all = time.perf_counter()
    for n in counts:
        scene = nadir_scene(n)
        for width, height in ((640, 480), (320, 240)):
            cam = scene[0].scaled(width, height)
            ppp = pairs_per_pixel(scene, cam)
            for backend in backends:
                times = {}
                for mode in MODES:
                    if (mode not in BACKEND_MODES[backend] or f"{n}:{width}:{mode}" in skip
                            or (mode == "bw_fwd" and f"{n}:{width}" not in weights_cases)):
                        times[mode] = None
                        continue
                    # The torch 1M cases run once without warm-up (nothing is compiled or cached; it only saves
                    # minutes); numba always warms up (its first call in a process loads the compiled kernels).
                    big = n >= 1_000_000 and backend == "cpu"
                    if not big:
                        run_once(scene, cam, mode, backend)  # warm-up
                    samples = sorted(run_once(scene, cam, mode, backend) for _ in range(1 if big else repeats))
                    times[mode] = samples[len(samples) // 2]  # (wall, cpu) of the median-wall run
                    print(f"{width}x{height} N={n:>8} pairs/px={ppp:5.1f} {backend:>5} {MODE_TITLES[mode]:>15}: "
                          f"{times[mode][0]:.3f} s wall, {times[mode][1]:.3f} s CPU  "
                          f"({1 / times[mode][0]:.2f} renders/s)", flush=True)
                rows.append((width, height, n, ppp, backend, times))
    total = time.perf_counter() - t_all
    load_end = load_average()

    def cell(t, backend, mode, n, width):
        if t is not None:
            return f"{t[0]:.3f} s ({1 / t[0]:.1f}/s; CPU {t[1]:.2f} s)"
        if mode not in BACKEND_MODES[backend]:
            return "n/a"
        return "skipped" if f"{n}:{width}:{mode}" in skip else "-"

    table = ["| resolution | Gaussians | pairs/pixel | backend | " + " | ".join(MODE_TITLES[m] for m in MODES) + " |",
             "|---|---|---|---|" + "---|" * len(MODES)]
    for width, height, n, ppp, backend, times in rows:
        table.append(f"| {width}x{height} | {n:,} | {ppp:.1f} | {backend} | "
                     + " | ".join(cell(times[m], backend, m, n, width) for m in MODES) + " |")
    print("\n".join(table))
    print(f"total {total:.0f} s; load average at start {load_start}, at end {load_end}")
    if args.quick:
        return 0

    def find(width, n, mode, backend):
        for w, _, nn, _, b, times in rows:
            if w == width and nn == n and b == backend:
                return times[mode]
        return None

    target_defs = [
        ("640x480, 200k, RGB + depth, forward", 0.3, 640, "rgb_fwd"),
        ("640x480, 200k, 64-channel features + depth, forward", 1.0, 640, "feat_fwd"),
        ("320x240, 200k, 64-channel features + depth, forward (about a quarter of 1 s)", 0.25, 320, "feat_fwd"),
        ("320x240, 200k, RGB, forward + backward", 1.0, 320, "rgb_bwd"),
    ]
    targets = [(name, limit, b, find(width, 200_000, mode, b)) for name, limit, width, mode in target_defs
               for b in backends if mode in BACKEND_MODES[b]]
    env = f"OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']} " if "OMP_WAIT_POLICY" in os.environ else ""
    cli = sys.argv[1:] if argv is None else list(argv)
    cmd = f"cd /work/main && {env}.venv/bin/python benchmarks/bench_rasterizer.py" + "".join(" " + a for a in cli)
    md = [
        "# CPU rasterizer benchmark (torch and numba backends)",
        "",
        f"Recorded {started:%Y-%m-%d %H:%M} UTC with `{cmd}` (total {total:.0f} s).",
        "",
        "Machine:",
        *machine_description(),
        f"- load average (1/5/15 min) at start {load_start}, at end {load_end}: the 2 cores are shared with other "
        "work, so these are wall-clock times under whatever contention there was.",
        "",
        "Scene: random flat Gaussians on a ground plane under a nadir camera 100 m up, sized for ~20 Gaussians "
        "per pixel at 640x480 (the 1M set sits at the eps2d blur floor); the same world rendered at 320x240. "
        f"Median of {repeats} runs after one warm-up (torch with 1M Gaussians: a single run, no warm-up); the "
        "backends run one after the other in the same process on the same scenes; forward runs "
        "without autograd, fwd+bwd backpropagates a sum of the outputs to means, quats, scales, opacities and "
        "colours/features. `pairs/pixel` counts Gaussian-pixel pairs with α >= 1/255 (the work the rasterizer "
        "does).",
        "",
        *table,
        "",
        "Against DESIGN.md §6:",
        "",
        "| target | backend | limit | measured wall (CPU) | met (wall) | met (CPU) |",
        "|---|---|---|---|---|---|",
    ]
    for name, limit, b, t in targets:
        md.append(f"| {name} | {b} | {limit:.2f} s | {'n/a' if t is None else f'{t[0]:.3f} s ({t[1]:.3f} s)'} | "
                  f"{'n/a' if t is None else ('yes' if t[0] <= limit else 'no')} | "
                  f"{'n/a' if t is None else ('yes' if t[1] <= limit else 'no')} |")
    if "numba" in backends:
        def fmt(t):
            return "failed" if t is None else f"{t[0]:.2f} s wall, {t[1]:.2f} s CPU"

        md += ["", f"numba first render in a fresh process (50 Gaussians, float32, all kernels): cold compile with an "
               f"empty cache {fmt(compile_cold)}; loaded from the cache {fmt(compile_cached)}. A float64 render "
               "compiles one more projection specialisation (about a fifth of the cold time)."]
    md += ["", "Skipped: " + (", ".join(sorted(skip)) if skip else "nothing") + " (N:width:mode).", "", NOTES]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(md))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
