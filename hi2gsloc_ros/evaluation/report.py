"""report.md: the human-readable page of a replay report folder (metrics table, plots, notes), and the short text
table the CLIs print."""

from __future__ import annotations

from pathlib import Path


def _fmt(v, unit: str = "", digits: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}g}{unit}"
    return f"{v}{unit}"


def _ms(v) -> str:
    """Milliseconds without exponent notation: 0.25, 12.3, 68590."""
    if v is None:
        return "–"
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}"


def _pct(v) -> str:
    return "–" if v is None else f"{100.0 * v:.1f} %"


def accuracy_rows(metrics: dict) -> list[tuple[str, str, str]]:
    """(row label, unfiltered, filtered) rows for the accuracy table; empty without ground truth."""
    unf, fil = metrics.get("unfiltered"), metrics.get("filtered")
    if unf is None or fil is None:
        return []
    rows = [
        ("frames with an estimate", str(unf["n"]), str(fil["n"])),
        ("median TE", _fmt(unf["median_te_m"], " m"), _fmt(fil["median_te_m"], " m")),
        ("median AE", _fmt(unf["median_ae_deg"], "°"), _fmt(fil["median_ae_deg"], "°")),
    ]
    if "median_te_gsd" in unf:
        rows.append(("median TE [GSD]", _fmt(unf["median_te_gsd"]), _fmt(fil["median_te_gsd"])))
    for key, label_unit in (("recall", ""), ("recall_gsd", "")):
        for k, u in unf.get(key, {}).items():
            f = fil[key][k]
            rows.append(
                (
                    f"recall {k.replace('_', ' / ').replace('deg', '°')}{label_unit}",
                    f"{_pct(u['recall'])} ({u['count']})",
                    f"{_pct(f['recall'])} ({f['count']}; {_pct(f['recall_of_all_frames'])} of all)",
                )
            )
    return rows


def summary_text(metrics: dict, stages=("total", "end_to_end")) -> str:
    """A short plain-text table: medians, recall, status counts, latency p50/p90 (printed by the CLIs)."""
    c = metrics["counts"]
    lines = [
        f"frames {c['frames']}: valid {c['valid']}, unreliable {c['unreliable']}, failed {c['failed']}"
        + ("" if c.get("valid_but_wrong") is None else f", valid-but-wrong {c['valid_but_wrong']}"),
    ]
    unf, fil = metrics.get("unfiltered"), metrics.get("filtered")
    if unf is None:
        lines.append("accuracy: no ground truth")
    else:
        lines.append(f"{'':<22}{'unfiltered':>20}{'valid only':>20}")
        lines.append(f"{'median TE':<22}{_fmt(unf['median_te_m'], ' m'):>20}{_fmt(fil['median_te_m'], ' m'):>20}")
        lines.append(f"{'median AE':<22}{_fmt(unf['median_ae_deg'], ' deg'):>20}"
                     f"{_fmt(fil['median_ae_deg'], ' deg'):>20}")
        for key in ("recall", "recall_gsd"):
            for k, u in unf.get(key, {}).items():
                f = fil[key][k]
                lines.append(f"{'recall ' + k:<22}{_pct(u['recall']):>20}{_pct(f['recall']):>20}")
    lat = metrics.get("latency_ms", {})
    for s in stages:
        if s in lat and lat[s]["n"]:
            lines.append(f"latency {s:<14} p50 {_ms(lat[s]['p50'])} ms  p90 {_ms(lat[s]['p90'])} ms")
    return "\n".join(lines)


def write_report_md(out_dir: str | Path, metrics: dict, plots: dict[str, str], info: dict) -> Path:
    """Write ``out_dir/report.md``. ``plots`` maps plot names to file names relative to out_dir (so the links
    work wherever the folder is moved); ``info`` holds the run description (map, bag, mode, timings)."""
    out_dir = Path(out_dir)
    c = metrics["counts"]
    md: list[str] = ["# Hi²-GSLoc replay report", ""]
    md.append("| run | |")
    md.append("|---|---|")
    for k, v in info.items():
        md.append(f"| {k} | `{v}` |" if isinstance(v, str) and ("/" in v or "\\" in v) else f"| {k} | {v} |")
    md += ["", "## Status", "", "| valid | unreliable | failed | valid-but-wrong | rejected-but-right | frames |",
           "|---|---|---|---|---|---|"]
    md.append(f"| {c['valid']} | {c['unreliable']} | {c['failed']} | {_fmt(c.get('valid_but_wrong'))} | "
              f"{_fmt(c.get('rejected_but_right'))} | {c['frames']} |")
    th = metrics["valid_but_wrong_thresholds"]
    md.append("")
    md.append(f"valid-but-wrong: a valid pose with TE > {_fmt(th['te_m'], ' m')}"
              + (f" ({th['te_gsd']:g} GSD)" if th.get("te_gsd") else "")
              + f" or AE > {th['ae_deg']:g}°. GSD: {_fmt(metrics.get('gsd_m'), ' m')}.")
    md += ["", "## Accuracy", ""]
    rows = accuracy_rows(metrics)
    if rows:
        md += ["Unfiltered: every estimate with a pose, recall over all frames with ground truth. Valid only: frames "
               "that passed the consistency gate, recall over those (and over all frames).", "",
               "| | unfiltered | valid only |", "|---|---|---|"]
        md += [f"| {a} | {b} | {c_} |" for a, b, c_ in rows]
    else:
        md.append("Skipped: no ground truth (see notes).")
    md += ["", "## Latency (ms)", "", "| stage | p50 | p90 | p99 | mean | n |", "|---|---|---|---|---|---|"]
    for stage, p in metrics.get("latency_ms", {}).items():
        md.append(f"| {stage} | {_ms(p['p50'])} | {_ms(p['p90'])} | {_ms(p['p99'])} | {_ms(p['mean'])} | {p['n']} |")
    md += ["", "## Plots", ""]
    titles = {
        "trajectory_top": "Trajectory vs ground truth, top view",
        "trajectory_3d": "Trajectory vs ground truth, 3D",
        "errors_over_time": "Error over time (rejected frames marked)",
        "error_histograms": "Error histograms",
        "latency": "Latency per stage",
    }
    for name, fname in plots.items():
        md += [f"### {titles.get(name, name)}", "", f"![{name}]({fname})", ""]
    if metrics.get("notes"):
        md += ["## Notes", ""] + [f"- {n}" for n in metrics["notes"]] + [""]
    md += ["## Files", "",
           "- `poses.tum`: valid poses, TUM `t x y z qx qy qz qw`, camera optical frame in map (camera-to-map)",
           "- `poses.jsonl`: every frame (stamp, status, reason, COLMAP qvec/tvec world-to-camera, stages, timings)",
           "- `metrics.json`: the numbers above", "- `estimated_poses.mcap`: rosbag2 (MCAP) of the estimated poses "
           "and validity records; opens in Foxglove", ""]
    path = out_dir / "report.md"
    path.write_text("\n".join(md))
    return path
