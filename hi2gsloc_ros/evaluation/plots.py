"""Report plots (PNG, matplotlib's Agg backend so no display is needed).

Each function draws one figure from per-frame arrays and returns the file it wrote; ``write_plots`` draws all of
them for a list of ``FrameEval`` and returns {name: file name} for the report to link.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: the replay runs on companion computers and CI without a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hi2gsloc_ros.evaluation.metrics import FrameEval, frame_errors  # noqa: E402
from hi2gsloc_ros.geometry.poses import camera_center  # noqa: E402
from hi2gsloc_ros.localize.result import FAILED, UNRELIABLE, VALID  # noqa: E402

STATUS_STYLE = {
    VALID: dict(color="tab:blue", marker="o", label="valid"),
    UNRELIABLE: dict(color="tab:orange", marker="x", label="unreliable (rejected by the gate)"),
    FAILED: dict(color="tab:red", marker="x", label="failed"),
}
DPI = 110


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _positions(frames: list[FrameEval], gt: bool) -> np.ndarray:
    """Camera centres [N, 3], NaN where the pose is missing."""
    out = np.full((len(frames), 3), np.nan)
    for i, f in enumerate(frames):
        T = f.T_gt_cam_world if gt else f.T_cam_world
        if T is not None:
            out[i] = camera_center(T)
    return out


def _relative_seconds(frames: list[FrameEval]) -> np.ndarray:
    s = np.array([f.stamp_ns for f in frames], dtype=np.int64)
    return (s - s.min()) / 1e9 if s.size else s.astype(np.float64)


def plot_trajectory_top(path: Path, frames: list[FrameEval]) -> Path:
    est, gt = _positions(frames, False), _positions(frames, True)
    status = np.array([f.status for f in frames], dtype=object)
    fig, ax = plt.subplots(figsize=(6.5, 6))
    if np.isfinite(gt).any():
        ax.plot(gt[:, 0], gt[:, 1], "-", color="black", lw=1.2, label="ground truth")
    for st, style in STATUS_STYLE.items():
        m = (status == st) & np.isfinite(est[:, 0])
        if m.any():
            ax.scatter(est[m, 0], est[m, 1], s=14 if st == VALID else 22, **style)
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_title("Camera trajectory, top view (map frame)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return _save(fig, path)


def plot_trajectory_3d(path: Path, frames: list[FrameEval]) -> Path:
    est, gt = _positions(frames, False), _positions(frames, True)
    status = np.array([f.status for f in frames], dtype=object)
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    if np.isfinite(gt).any():
        ax.plot(gt[:, 0], gt[:, 1], gt[:, 2], "-", color="black", lw=1.2, label="ground truth")
    for st, style in STATUS_STYLE.items():
        m = (status == st) & np.isfinite(est[:, 0])
        if m.any():
            ax.scatter(est[m, 0], est[m, 1], est[m, 2], s=10, **style)
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_zlabel("z up [m]")
    ax.set_title("Camera trajectory, 3D (map frame)")
    ax.legend(fontsize=8, loc="upper left")
    return _save(fig, path)


def plot_errors_over_time(path: Path, frames: list[FrameEval], gsd_m: float | None = None) -> Path:
    t = _relative_seconds(frames)
    te, ae = frame_errors(frames)
    status = np.array([f.status for f in frames], dtype=object)
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for ax, err, label in ((axes[0], te, "translation error [m]"), (axes[1], ae, "rotation error [deg]")):
        ax.plot(t, err, "-", color="0.75", lw=0.8, zorder=1)
        for st, style in STATUS_STYLE.items():
            m = (status == st) & np.isfinite(err)
            if m.any():
                ax.scatter(t[m], err[m], s=14, zorder=2, **style)
        # Frames with no pose at all have no error to draw: mark them on the time axis so they stay visible.
        nopose = ~np.isfinite(err)
        if nopose.any():
            ax.scatter(t[nopose], np.zeros(nopose.sum()), marker="|", s=120, color="tab:red", zorder=3,
                       transform=ax.get_xaxis_transform(), label="no pose / no ground truth")
        ax.set_ylabel(label)
        pos = err[np.isfinite(err) & (err > 0)]
        if pos.size and pos.max() > 100 * pos.min():
            # Good poses (mm) and gross failures (tens of m) on one axis: only a log scale shows both.
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    if gsd_m:
        axes[0].axhline(gsd_m, color="tab:green", ls="--", lw=0.8, label=f"1 GSD = {gsd_m:.3g} m")
    axes[0].legend(fontsize=7, loc="upper right")
    if t.size:  # markers drawn in axes coordinates do not extend the data limits: cover every frame explicitly
        pad = max(0.02 * float(t.max() - t.min()), 0.5)
        axes[1].set_xlim(float(t.min()) - pad, float(t.max()) + pad)
    axes[1].set_xlabel("time since first frame [s]")
    axes[0].set_title("Error over time (rejected frames marked)")
    return _save(fig, path)


def plot_error_histograms(path: Path, frames: list[FrameEval]) -> Path:
    te, ae = frame_errors(frames)
    valid = np.array([f.status == VALID for f in frames], dtype=bool)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
    for ax, err, label in ((axes[0], te, "translation error [m]"), (axes[1], ae, "rotation error [deg]")):
        all_e = err[np.isfinite(err)]
        val_e = err[np.isfinite(err) & valid]
        if all_e.size:
            lo = max(float(all_e[all_e > 0].min()) if (all_e > 0).any() else 1e-6, 1e-9)
            hi = max(float(all_e.max()), lo * 10)
            bins = np.geomspace(lo, hi, 30)
            ax.hist(all_e, bins=bins, color="0.7", label=f"unfiltered (n={all_e.size})")
            if val_e.size:
                ax.hist(val_e, bins=bins, color="tab:blue", alpha=0.7, label=f"valid only (n={val_e.size})")
            ax.set_xscale("log")
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "no errors (no ground truth or no poses)", ha="center", va="center",
                    transform=ax.transAxes)
        ax.set_xlabel(label)
        ax.set_ylabel("frames")
        ax.grid(alpha=0.3)
    fig.suptitle("Error histograms")
    return _save(fig, path)


def plot_latency(path: Path, frames: list[FrameEval]) -> Path:
    stages: dict[str, list[float]] = {}
    for f in frames:
        for k, v in f.timings_ms.items():
            stages.setdefault(k, []).append(float(v))
    fig, ax = plt.subplots(figsize=(8, 4))
    if stages:
        names = sorted(stages)
        ax.boxplot([stages[k] for k in names], orientation="horizontal", whis=(1, 99), showfliers=True)
        ax.set_yticks(range(1, len(names) + 1), names)
        ax.set_xlabel("milliseconds (box: quartiles, whiskers: p1-p99)")
    else:
        ax.text(0.5, 0.5, "no timings recorded", ha="center", va="center", transform=ax.transAxes)
    ax.grid(alpha=0.3, axis="x")
    ax.set_title("Latency per stage")
    return _save(fig, path)


PLOTS = {
    "trajectory_top": ("trajectory_top.png", plot_trajectory_top),
    "trajectory_3d": ("trajectory_3d.png", plot_trajectory_3d),
    "errors_over_time": ("errors_over_time.png", None),
    "error_histograms": ("error_histograms.png", plot_error_histograms),
    "latency": ("latency.png", plot_latency),
}


def write_plots(out_dir: str | Path, frames: list[FrameEval], gsd_m: float | None = None) -> dict[str, str]:
    """Draw every report plot into ``out_dir``; returns {plot name: file name relative to out_dir}."""
    out_dir = Path(out_dir)
    written: dict[str, str] = {}
    for name, (fname, fn) in PLOTS.items():
        if name == "errors_over_time":
            plot_errors_over_time(out_dir / fname, frames, gsd_m)
        else:
            fn(out_dir / fname, frames)
        written[name] = fname
    return written


def plot_stream_timeline(path: Path, capture_s: np.ndarray, arrival_s: np.ndarray, states: list[tuple[float, str]],
                         events: list[tuple[str, float, float]], duration_s: float) -> Path:
    """What a streamed flight delivered to the autopilot, over time.

    capture_s / arrival_s [M]: capture stamp and arrival at the autopilot of each ODOMETRY (s from the start);
    states: (t_s, tracker state) transitions; events: (kind, start_s, end_s) of the flight (yaw turn, blind,
    kidnap). Top: interval between consecutive poses, with PX4's 200 ms and ArduPilot's 250 ms fusion limits;
    middle: capture -> MAVLink latency; bottom: the tracker state."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True, gridspec_kw={"height_ratios": [3, 3, 1]})
    colours = {"yaw_turn": "#f2d0a4", "blind": "#cccccc", "kidnap": "#f4a6a6"}
    for ax in axes:
        for kind, a, b in events:
            ax.axvspan(a, max(b, a + 0.3), color=colours.get(kind, "#dddddd"), alpha=0.6, lw=0)
    if len(capture_s) > 1:
        axes[0].plot(capture_s[1:], np.diff(capture_s) * 1e3, ".", ms=3, color="#1f77b4")
    axes[0].axhline(200, color="#d62728", ls="--", lw=1, label="PX4 EKF2: < 200 ms")
    axes[0].axhline(250, color="#ff7f0e", ls=":", lw=1, label="ArduPilot EKF3: < 250 ms")
    axes[0].set_yscale("log")
    axes[0].set_ylabel("interval between poses [ms]")
    axes[0].legend(loc="upper right", fontsize=8)
    if len(capture_s):
        axes[1].plot(capture_s, (arrival_s - capture_s) * 1e3, ".", ms=3, color="#2ca02c")
    axes[1].set_ylabel("capture -> MAVLink [ms]")
    levels = {"initializing": 0, "lost": 1, "tracking": 2}
    if states:
        ts = [t for t, _ in states] + [duration_s]
        ys = [levels.get(s, 0) for _, s in states]
        axes[2].step(ts, ys + [ys[-1]], where="post", color="black")
    axes[2].set_yticks(list(levels.values()), list(levels.keys()), fontsize=8)
    axes[2].set_xlabel("flight time [s] (shaded: yaw turn, blind, kidnap)")
    axes[2].set_xlim(0, duration_s)
    fig.tight_layout()
    return _save(fig, path)
