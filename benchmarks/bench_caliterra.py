"""Caliterra real-flight benchmark: train a map from 50 images, localize the 10 held-out images, compare with SfM.

Protocol (shared/data/README.md): images sorted by name, every 6th (index % 6 == 5) is a query. The held-out
images are removed from the COLMAP model together with their 2D observations (``mapping.partition.
subset_model``); points seen only by them disappear. From the remaining 50 images and their SfM points:

1. build the map with the CLI from the images alone, as a user would (``hi2gsloc-build-map`` without
   ``--gaussians``): RGB Gaussians trained at reduced resolution (``--long-edge``, ``--iterations``), then XFeat
   features, landmarks and detector; the training checkpoints beside the map make ``--rebuild`` resume; the
   held-out renders' PSNR / SSIM are reported;
2. (the map's build time, size and stage timings come from its manifest);
3. localize every query from its image alone (no prior) with the real ``Localizer``; compare the sparse stage,
   each dense iteration and the final pose with the SfM pose of the full model;
4. the SIFT baseline (``sift_baseline.py``) on the same split with the same metrics;
5. with ``--second-seed S``: the map built again with ``--seed S`` and the queries localized on it; the distance
   between the two builds' poses of each query is a reference that does not depend on the SfM poses.

The SfM poses agree with a full-resolution reconstruction to a median 0.18 m / 0.19°: errors below that are
within the noise of the ground truth.

Usage: .venv/bin/python benchmarks/bench_caliterra.py [--iterations 600] [--long-edge 256] [--work /tmp/cal] [--rebuild]
       [--second-seed 1]
(defaults = the recorded run in benchmarks/results/caliterra.md; about 30 min on 2 busy cores)
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import sift_baseline  # noqa: E402
from hi2gsloc_ros.formats.colmap import read_model, write_model_text  # noqa: E402
from hi2gsloc_ros.geometry.poses import pose_errors  # noqa: E402
from hi2gsloc_ros.map.gaussians import GaussianCloud, read_ply  # noqa: E402
from hi2gsloc_ros.mapping.partition import subset_model  # noqa: E402
from hi2gsloc_ros.mapping.train_gaussians import TrainConfig, evaluate_views, init_from_points  # noqa: E402
from hi2gsloc_ros.mapping.validation import check_images_present, check_ply_matches_model  # noqa: E402

THRESHOLDS = ((0.25, 0.5), (0.5, 1.0), (1.0, 2.0), (5.0, 10.0))
GT_NOISE = ("SfM ground truth is good to ~0.18 m / 0.19° (median vs. a full-resolution reconstruction): errors "
            "below that are noise.")


def split(model):
    ids = sorted(model.images, key=lambda i: model.images[i].name)
    queries = [iid for k, iid in enumerate(ids) if k % 6 == 5]
    train_ids = [iid for iid in ids if iid not in queries]
    return train_ids, queries


def depth_check(cloud, model, query_ids, long_edge=480) -> dict:
    """Rendered expected depth / SfM depth at the query poses, over the SfM points each query observes.

    The dense stage lifts rendered pixels with this depth, so a bias here becomes a pose error there.
    Returns the median and 90th percentile of the ratio over all queries' points."""
    from hi2gsloc_ros.mapping.train_gaussians import training_size
    from hi2gsloc_ros.render.rasterizer import render

    ratios = []
    for iid in query_ids:
        im = model.images[iid]
        cam_model = model.cameras[im.camera_id]
        w, h = training_size(cam_model.width, cam_model.height, long_edge)
        cam = cam_model.pinhole().scaled(w, h)
        T = im.T_cam_world
        with torch.no_grad():
            out = render(torch.from_numpy(cloud.means), torch.from_numpy(cloud.quats), torch.from_numpy(cloud.scales()),
                         torch.from_numpy(cloud.opacities()), camera=cam, viewmat=T.astype(np.float32), depth=True)
        d = out.depth.cpu().numpy()
        ok = im.point3D_ids >= 0
        xyz = np.array([model.points3D[int(i)].xyz for i in im.point3D_ids[ok]])
        z = (xyz @ T[:3, :3].T + T[:3, 3])[:, 2]
        uv = cam_model.undistort_points(im.xys[ok]) * np.array([w / cam_model.width, h / cam_model.height])
        u = np.clip(uv[:, 0].astype(int), 0, w - 1)
        v = np.clip(uv[:, 1].astype(int), 0, h - 1)
        ratios.append(d[v, u] / z)
    r = np.concatenate(ratios)
    return {"median_ratio": float(np.median(r)), "p10_ratio": float(np.percentile(r, 10)),
            "p90_ratio": float(np.percentile(r, 90)), "num_points": int(r.size)}


def stats(errors, n_total):
    """errors: list of (te, ae) or None per query -> median TE/AE over posed queries, recalls over all."""
    posed = [e for e in errors if e is not None]
    out = {"posed": len(posed), "total": n_total}
    if posed:
        te = np.array([e[0] for e in posed])
        ae = np.array([e[1] for e in posed])
        out["median_te_m"] = float(np.median(te))
        out["median_ae_deg"] = float(np.median(ae))
        out["max_te_m"] = float(te.max())
        out["max_ae_deg"] = float(ae.max())
        for t, a in THRESHOLDS:
            out[f"recall_{t}m_{a}deg"] = float(np.sum((te <= t) & (ae <= a)) / n_total)
    return out


def fmt_row(name, s, time_s=None):
    if not s.get("posed"):
        cells = ["–"] * (2 + len(THRESHOLDS))
    else:
        cells = [f"{s['median_te_m']:.3f}", f"{s['median_ae_deg']:.3f}"]
        cells += [f"{100 * s[f'recall_{t}m_{a}deg']:.0f} %" for t, a in THRESHOLDS]
    posed = f"{s.get('posed', 0)}/{s['total']}"
    t = "" if time_s is None else f"{time_s:.2f}"
    return f"| {name} | {posed} | " + " | ".join(cells) + f" | {t} |"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=os.environ.get("HI2GSLOC_DATA", str(REPO.parent / "shared" / "data")))
    ap.add_argument("--work", default="/tmp/caliterra_bench")
    ap.add_argument("--iterations", type=int, default=600)
    ap.add_argument("--long-edge", type=int, default=256)
    ap.add_argument("--max-gaussians", type=int, default=120_000)
    ap.add_argument("--fine-long-edge", type=int, default=480)
    ap.add_argument("--num-landmarks", type=int, default=4096)
    ap.add_argument("--detector-iterations", type=int, default=150)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--dense-iterations", type=int, default=3, help="LocalizerConfig.dense.num_iterations")
    ap.add_argument("--skip-localizer", action="store_true", help="SIFT baseline and training PSNR only")
    ap.add_argument("--skip-sift", action="store_true", help="no SIFT baseline (e.g. a second localizer setting)")
    ap.add_argument("--partition-grid", default="1x1", help="build a partitioned map (VastGaussian cells), e.g. 2x1")
    ap.add_argument("--train-workers", type=int, default=1, help="processes training the cells in parallel")
    ap.add_argument("--rebuild", action="store_true", help="rebuild the map (training resumes from its checkpoint)")
    ap.add_argument("--second-seed", type=int, default=None,
                    help="also build the map with this --seed and localize the queries on it: the spread of the "
                         "estimate across builds, a reference independent of the SfM poses' own error")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "caliterra.md"))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)

    root = Path(args.data) / "caliterra"
    if not root.is_dir():
        print(f"skip: {root} is absent (set HI2GSLOC_DATA)")
        return 0
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    image_dir = root / "images"
    model = read_model(root / "sparse" / "0")
    check_images_present(model, image_dir)
    train_ids, query_ids = split(model)
    train_model = subset_model(model, train_ids)
    sparse_train = work / "sparse_train"
    write_model_text(train_model, sparse_train)
    report = {"train_images": len(train_ids), "queries": [model.images[i].name for i in query_ids],
              "train_points": len(train_model.points3D), "all_points": len(model.points3D)}
    print(f"{len(train_ids)} training images, {len(query_ids)} queries; {len(train_model.points3D)} of "
          f"{len(model.points3D)} SfM points remain", flush=True)

    # 1.-2. the map, built by the CLI from the images alone (no --gaussians): train, fit features, landmarks,
    # detector. Training checkpoints live beside the map (.<map>.train/), so --rebuild (after a change in the
    # feature stages) resumes the finished training instead of repeating it.
    grid = "" if args.partition_grid == "1x1" else f"_grid{args.partition_grid}"
    map_dir = work / (f"map_cli_{args.iterations}_{args.long_edge}_{args.max_gaussians}_{args.fine_long_edge}_"
                      f"{args.num_landmarks}_{args.detector_iterations}{grid}")
    def build_command(out: Path, seed: int | None) -> list[str]:
        return [sys.executable, "-m", "hi2gsloc_ros.cli.build_map", "--colmap", str(sparse_train), "--images",
                str(image_dir), "--out", str(out), "--train-iterations", str(args.iterations), "--train-long-edge",
                str(args.long_edge), "--train-max-gaussians", str(args.max_gaussians), "--fine-long-edge",
                str(args.fine_long_edge), "--num-landmarks", str(args.num_landmarks), "--detector-iterations",
                str(args.detector_iterations), "--partition-grid", args.partition_grid, "--train-workers",
                str(args.train_workers), "--force"] + ([] if seed is None else ["--seed", str(seed)])

    cmd = build_command(map_dir, None)
    report["build_command"] = "hi2gsloc-build-map " + " ".join(cmd[3:])
    if args.rebuild or not (map_dir / "map.yaml").is_file():
        print("$", report["build_command"], flush=True)
        subprocess.run(cmd, check=True, cwd=REPO)
    second_dir = None
    if args.second_seed is not None:
        second_dir = map_dir.with_name(f"{map_dir.name}_seed{args.second_seed}")
        cmd2 = build_command(second_dir, args.second_seed)
        report["second_build_command"] = "hi2gsloc-build-map " + " ".join(cmd2[3:])
        if args.rebuild or not (second_dir / "map.yaml").is_file():
            print("$", report["second_build_command"], flush=True)
            subprocess.run(cmd2, check=True, cwd=REPO)
    manifest = yaml.safe_load((map_dir / "map.yaml").read_text())
    timings = manifest["built_by"]["timings_s"]
    first_train = work / f"{map_dir.name}.train_seconds.json"  # a --rebuild resumes training: keep the real time
    if not first_train.is_file():
        first_train.write_text(json.dumps({"train_seconds": timings.get("train_gaussians")}))
    timings["train_gaussians"] = json.loads(first_train.read_text())["train_seconds"]
    cloud = GaussianCloud.concat([read_ply(map_dir / c["ply"]["file"]) for c in manifest["partition"]["cells"]])
    tcfg = TrainConfig.for_budget(args.iterations, long_edge=args.long_edge, max_gaussians=args.max_gaussians)
    train_info = {"seconds": timings.get("train_gaussians", float("nan")), "num_gaussians": len(cloud)}
    check_ply_matches_model(cloud, train_model)
    init = init_from_points(train_model, 0, 0.1, tcfg.drop_isolated, tcfg.init_scale_cap)
    ev_init = evaluate_views(init, model, image_dir, query_ids, long_edge=args.long_edge, backend="auto")
    ev = evaluate_views(cloud, model, image_dir, query_ids, long_edge=args.long_edge, backend="auto")
    depth = depth_check(cloud, model, query_ids, args.fine_long_edge)
    report["training"] = {**train_info, "depth_check": depth,
                          "config": {k: v for k, v in tcfg.to_dict().items() if k != "checkpoint_dir"},
                          "heldout_psnr": ev["psnr"], "heldout_ssim": ev["ssim"],
                          "heldout_psnr_init": ev_init["psnr"], "heldout_ssim_init": ev_init["ssim"]}
    print(f"training: {train_info['seconds']:.0f} s, {len(cloud)} Gaussians, held-out PSNR {ev['psnr']:.2f} dB "
          f"(SfM initialisation {ev_init['psnr']:.2f}), SSIM {ev['ssim']:.3f}", flush=True)
    queries = []
    for iid in query_ids:
        im = model.images[iid]
        rgb = cv2.cvtColor(cv2.imread(str(image_dir / im.name), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        queries.append((im.name, rgb, im.T_cam_world, model.cameras[im.camera_id]))

    # 2. SIFT baseline ----------------------------------------------------------------------------------------
    if not args.skip_sift:
        sift_cache = work / "sift_result.json"  # the baseline does not depend on the map: run it once per work dir
        if sift_cache.is_file():
            report["sift"] = json.loads(sift_cache.read_text())
        else:
            sift_run(report, train_model, image_dir, train_ids, queries)
            sift_cache.write_text(json.dumps(report["sift"], default=float))

    # 3. feature map + Localizer -------------------------------------------------------------------------------
    if not args.skip_localizer:
        localizer_run(report, map_dir, manifest, args.dense_iterations, queries)
        if second_dir is not None:
            second = {}
            manifest2 = yaml.safe_load((second_dir / "map.yaml").read_text())
            localizer_run(second, second_dir, manifest2, args.dense_iterations, queries)
            report["second_build"] = {"seed": args.second_seed, "hi2gsloc": second["hi2gsloc"], "map": second["map"],
                                      "agreement": build_agreement(report["hi2gsloc"]["per_query"],
                                                                   second["hi2gsloc"]["per_query"])}

    write_markdown(Path(args.out), report, args)
    (Path(args.out).with_suffix(".json")).write_text(json.dumps(report, indent=1, default=float))
    print(f"wrote {args.out}")
    return 0


def sift_run(report, train_model, image_dir, train_ids, queries):
    scfg = sift_baseline.SiftConfig()
    db = sift_baseline.build_database(train_model, image_dir, train_ids, scfg)
    sift_err, sift_t, sift_rows = [], [], []
    for name, rgb, T_gt, cam in queries:
        r = sift_baseline.localize(rgb, cam, db, scfg)
        e = None if r.T_cam_world is None else pose_errors(r.T_cam_world, T_gt)
        sift_err.append(e)
        sift_t.append(r.seconds)
        sift_rows.append({"name": name, "te_m": None if e is None else e[0], "ae_deg": None if e is None else e[1],
                          "inliers": r.num_inliers, "matches": r.num_matches, "seconds": r.seconds,
                          "reason": r.reason})
    report["sift"] = {"stats": stats(sift_err, len(queries)), "per_query": sift_rows, "db_size": db.size,
                      "db_seconds": db.seconds, "median_time_s": float(np.median(sift_t))}
    print("SIFT:", json.dumps(report["sift"]["stats"]), flush=True)


def localizer_run(report, map_dir, manifest, dense_iterations, queries):
    from hi2gsloc_ros.localize.config import DenseConfig
    from hi2gsloc_ros.localize.pipeline import Localizer, LocalizerConfig
    from hi2gsloc_ros.map.store import MapStore

    timings = manifest["built_by"]["timings_s"]
    size = sum(p.stat().st_size for p in map_dir.rglob("*") if p.is_file())
    report["map"] = {"build_seconds": timings["total"], "train_seconds": timings.get("train_gaussians"),
                     "bytes": size, "dir": str(map_dir), "timings_s": timings}
    store = MapStore(map_dir)
    loc = Localizer(store, LocalizerConfig(dense=DenseConfig(num_iterations=dense_iterations)))
    stage_err: dict[str, list] = {}
    status_counts = {"valid": 0, "unreliable": 0, "failed": 0}
    rows, times = [], []
    for name, rgb, T_gt, cam in queries:
        t1 = time.perf_counter()
        r = loc.localize(rgb, cam)
        times.append(time.perf_counter() - t1)
        status_counts[r.status] += 1
        stages = [("sparse", r.sparse)] + [(s.name, s) for s in r.dense]
        row = {"name": name, "status": r.status, "reason": r.reason, "seconds": times[-1],
               "timings_ms": r.timings_ms}
        for sname, s in stages:
            e = None if s is None or s.T_cam_world is None else pose_errors(s.T_cam_world, T_gt)
            stage_err.setdefault(sname, []).append(e)
            row[sname] = None if e is None else {"te_m": e[0], "ae_deg": e[1], "inliers": s.num_inliers}
        e = None if r.T_cam_world is None else pose_errors(r.T_cam_world, T_gt)
        stage_err.setdefault("final (any status)", []).append(e)
        stage_err.setdefault("final (valid only)", []).append(e if r.status == "valid" else None)
        row["final"] = None if e is None else {"te_m": e[0], "ae_deg": e[1]}
        row["T_cam_world"] = None if r.T_cam_world is None else np.asarray(r.T_cam_world).tolist()
        rows.append(row)
        print(f"  {name}: {r.status} {'' if e is None else f'TE {e[0]:.3f} m AE {e[1]:.3f} deg'} "
              f"({times[-1]:.1f} s) {r.reason}", flush=True)
    n = len(queries)
    for sname in list(stage_err):
        if len(stage_err[sname]) < n:  # a stage some queries never reached
            stage_err[sname] += [None] * (n - len(stage_err[sname]))
    report["hi2gsloc"] = {"stages": {k: stats(v, n) for k, v in stage_err.items()}, "status": status_counts,
                          "per_query": rows, "median_time_s": float(np.median(times)),
                          "dense_iterations": dense_iterations}


def build_agreement(rows_a: list[dict], rows_b: list[dict]) -> dict:
    """Per query, how far the valid final poses of two map builds lie apart (TE m / AE deg between the two
    estimates), and the medians: the spread of the estimate across builds, which needs no ground truth."""
    per = []
    for a, b in zip(rows_a, rows_b):
        if a["status"] == "valid" and b["status"] == "valid" and a["T_cam_world"] and b["T_cam_world"]:
            te, ae = pose_errors(np.asarray(a["T_cam_world"]), np.asarray(b["T_cam_world"]))
            per.append({"name": a["name"], "te_m": te, "ae_deg": ae})
    return {"per_query": per, "both_valid": len(per),
            "median_te_m": float(np.median([p["te_m"] for p in per])) if per else None,
            "median_ae_deg": float(np.median([p["ae_deg"] for p in per])) if per else None}


def _num(d, key):
    return "–" if d is None else f"{d[key]:.3f}"


def write_markdown(path: Path, rep: dict, args) -> None:
    tr = rep["training"]
    lines = [
        "# Caliterra real-flight benchmark",
        "",
        f"- Date: {dt.datetime.now(dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}; machine: {platform.node()} "
        f"({os.cpu_count()} CPU cores, shared with other jobs; torch {torch.__version__}, {args.threads} threads, "
        f"no GPU)",
        f"- Command: `.venv/bin/python benchmarks/bench_caliterra.py --iterations {args.iterations} --long-edge "
        f"{args.long_edge} --max-gaussians {args.max_gaussians} --fine-long-edge {args.fine_long_edge} "
        f"--num-landmarks {args.num_landmarks} --detector-iterations {args.detector_iterations} "
        f"--dense-iterations {args.dense_iterations}{' --skip-localizer' if args.skip_localizer else ''}"
        f"{' --skip-sift' if args.skip_sift else ''}"
        f"{'' if args.partition_grid == '1x1' else f' --partition-grid {args.partition_grid}'}"
        f"{'' if args.partition_grid == '1x1' else f' --train-workers {args.train_workers}'}"
        f"{'' if args.second_seed is None else f' --second-seed {args.second_seed}'}`"
        f"; the map: `{rep['build_command']}`",
        f"- Split: {rep['train_images']} training images, {len(rep['queries'])} queries (every 6th by name: "
        f"{', '.join(rep['queries'])}); held-out images and their observations removed from the COLMAP model "
        f"({rep['train_points']} of {rep['all_points']} SfM points remain).",
        f"- {GT_NOISE}",
        "",
        "## Map training",
        "",
        f"- {tr['config']['iterations']} iterations at long edge {tr['config']['long_edge']} px, max "
        f"{tr['config']['max_gaussians']} Gaussians, SH degree {tr['config']['sh_degree']}; "
        f"{tr['seconds']:.0f} s; {tr['num_gaussians']} Gaussians.",
        f"- Held-out renders (10 query poses, long edge {tr['config']['long_edge']} px): "
        f"PSNR {tr['heldout_psnr']:.2f} dB, "
        f"SSIM {tr['heldout_ssim']:.3f} (SfM-point initialisation before training: {tr['heldout_psnr_init']:.2f} dB, "
        f"{tr['heldout_ssim_init']:.3f}).",
        f"- Rendered depth / SfM depth at the query poses ({tr['depth_check']['num_points']} observed SfM points, "
        f"{args.fine_long_edge} px): median {tr['depth_check']['median_ratio']:.3f}, 10–90 % "
        f"{tr['depth_check']['p10_ratio']:.3f}–{tr['depth_check']['p90_ratio']:.3f} (1 = exact geometry).",
    ]
    if "map" in rep:
        m = rep["map"]
        lines += [f"- Map build by the CLI, total {m['build_seconds']:.0f} s (training {m['train_seconds']:.0f} s "
                  f"in the first build; stages of the last: "
                  + ", ".join(f"{k} {v:.0f} s" for k, v in m["timings_s"].items() if k != "total")
                  + f"); map size {m['bytes'] / 1e6:.1f} MB."]
    hdr = ("| method / stage | posed | median TE (m) | median AE (°) | "
           + " | ".join(f"recall {t} m / {a}°" for t, a in THRESHOLDS) + " | time / query (s) |")
    sep = "|" + "---|" * (5 + len(THRESHOLDS))
    lines += ["", "## Localization of the 10 held-out images", "", hdr, sep]
    if "hi2gsloc" in rep:
        h = rep["hi2gsloc"]
        for name, s in h["stages"].items():
            lines.append(fmt_row(f"Hi²-GSLoc {name}", s, h["median_time_s"] if name.startswith("final") else None))
    if "sift" in rep:
        s = rep["sift"]
        lines.append(fmt_row("SIFT + PnP baseline", s["stats"], s["median_time_s"]))
    lines += ["", "Recall counts a query as a miss when it has no pose (for \"valid only\": when it is not valid)."]
    if "hi2gsloc" in rep:
        st = rep["hi2gsloc"]["status"]
        lines += [f"Hi²-GSLoc status: {st['valid']} valid, {st['unreliable']} unreliable, {st['failed']} failed."]
        lines += ["", "Per query (final pose):", "", "| query | status | TE (m) | AE (°) | sparse TE (m) | reason |",
                  "|---|---|---|---|---|---|"]
        for r in rep["hi2gsloc"]["per_query"]:
            f, sp = r.get("final"), r.get("sparse")
            lines.append(f"| {r['name']} | {r['status']} | {_num(f, 'te_m')} | {_num(f, 'ae_deg')} | "
                         f"{_num(sp, 'te_m')} | {r['reason']} |")
    else:
        lines += ["", "Hi²-GSLoc rows not run (`--skip-localizer`)."]
    if "second_build" in rep:
        sb = rep["second_build"]
        ag, h2 = sb["agreement"], sb["hi2gsloc"]
        f2 = h2["stages"]["final (valid only)"]
        lines += ["", f"## A second map build (seed {sb['seed']}): the spread across builds", "",
                  f"The same map built again with `--seed {sb['seed']}` (`{rep['second_build_command']}`, "
                  f"{sb['map']['build_seconds']:.0f} s), the same queries localized on it. The distance between "
                  "the two builds' poses of a query needs no ground truth: it bounds how much of the error against "
                  "the SfM poses is the localizer's and the map's.", "",
                  f"- second build, final (valid only): median {f2['median_te_m']:.3f} m / {f2['median_ae_deg']:.3f}°, "
                  f"{h2['status']['valid']} valid;",
                  f"- between the builds ({ag['both_valid']} queries valid in both): median "
                  + ("–" if ag["median_te_m"] is None else f"{ag['median_te_m']:.3f} m / {ag['median_ae_deg']:.3f}°")
                  + ".", "", "| query | TE between builds (m) | AE between builds (°) |", "|---|---|---|"]
        lines += [f"| {p['name']} | {p['te_m']:.3f} | {p['ae_deg']:.3f} |" for p in ag["per_query"]]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
