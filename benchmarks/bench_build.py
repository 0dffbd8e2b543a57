"""Map build timings: per-cell build time by executor, and the feature-fitting step before / after.

Part "cells" (default): a small synthetic scene is built from its images (no --gaussians: every cell's Gaussians
are trained, then features, fitting and landmarks) with a 2x2 partition, by the local executor (in this process)
and by Ray with 1 and 2 workers (a fresh local Ray instance of that many CPUs each; its start-up is timed apart).
Reported per run: the stage wall times, and the per-cell time = (cell training + cell fitting stage) / cells.

Part "fit" (``--fit-map MAP_DIR or PLY``): the feature-fitting step alone on a built map's Gaussians and its
training images, or on a PLY of trained Gaussians and all images of the COLMAP model (e.g. the Caliterra
Gaussians trained with the CLI defaults): the views' features are extracted and their blend
weights rendered once and added to the normal equations, then the conjugate gradient runs with scipy's
single-threaded sparse product (before) and torch's on all threads (after), for the same number of iterations;
the solutions are compared.

Usage:
  .venv/bin/python benchmarks/bench_build.py [--work /tmp/bench_build] [--train-iterations 20]
  .venv/bin/python benchmarks/bench_build.py --part fit --fit-map MAP|PLY --colmap SPARSE --images IMAGES [--views 60]
Results: benchmarks/results/build.md / build.json (part cells), build_fit.md / build_fit.json (part fit).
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

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hi2gsloc_ros.mapping.build_map import BuildConfig, build_map  # noqa: E402
from hi2gsloc_ros.mapping.executor import LocalExecutor, RayExecutor  # noqa: E402

RESULTS = REPO / "benchmarks" / "results"


def machine_info() -> dict:
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines()
        model = [ln.split(":", 1)[1].strip() for ln in lscpu if ln.startswith("Model name")][0]
    except (OSError, IndexError):
        model = platform.processor() or "unknown"
    return {"cpu_model": model, "nproc": os.cpu_count(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
            "load_start": " / ".join(f"{v:.2f}" for v in os.getloadavg()),
            "note": "shared with other engineers' jobs (load average above the 2 cores)"}


# ------------------------------------------------------------------------------------------------------------
# part "cells"
# ------------------------------------------------------------------------------------------------------------
def scene(work: Path) -> Path:
    from hi2gsloc_ros.synthetic.scene import SceneConfig, generate_scene

    root = work / "scene"
    if not (root / "sparse" / "0").is_dir():
        generate_scene(SceneConfig(seed=4, area=80.0, altitude=35.0, width=192, height=144, num_train=16, num_query=1,
                                   spacing=0.6, supersample=1, num_points3d=3000, progress=False), root)
    return root


def run_cells(a) -> dict:
    root = scene(a.work)
    doc = {"date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), "machine": machine_info(),
           "command": " ".join(sys.argv), "grid": [2, 2], "train_iterations": a.train_iterations, "runs": []}
    for name, workers in (("local", 1), ("ray", 1), ("ray", 2)):
        out = a.work / f"map_{name}_{workers}"
        cfg = BuildConfig(colmap=root / "sparse" / "0", images=root / "images", out=out, fine_long_edge=192,
                          num_landmarks=1000, detector_iterations=20, partition_grid=(2, 2),
                          train_iterations=a.train_iterations, train_long_edge=192, eval_views=0, progress=False,
                          force=True, train={"max_gaussians": 20_000})
        t0 = time.perf_counter()
        ex = LocalExecutor(1) if name == "local" else RayExecutor(num_cpus=workers, cpus_per_task=1,
                                                                  init_kwargs={"_temp_dir": str(a.work / "ray")})
        t_start = time.perf_counter() - t0
        # Fresh training: the cells' checkpoints of an earlier run would make this one resume.
        import shutil

        shutil.rmtree(out.parent / f".{out.name}.train", ignore_errors=True)
        try:
            rep = build_map(cfg, executor=ex)
        finally:
            ex.close()
        t = rep.timings_s
        cells = 4
        per_cell = (t["train_gaussians"] + t["fit_cells"]) / cells
        run = {"executor": name, "workers": workers, "executor_start_s": round(t_start, 2),
               "total_s": round(t["total"], 2), "train_cells_s": round(t["train_gaussians"], 2),
               "features_s": round(t["features"], 2), "fit_cells_s": round(t["fit_cells"], 2),
               "per_cell_s": round(per_cell, 2), "gaussians": rep.num_gaussians}
        print(run, flush=True)
        doc["runs"].append(run)
        write_cells(doc)  # after every run: a cut-short benchmark keeps what it measured
    return doc


def write_cells(doc: dict) -> None:
    (RESULTS / "build.json").write_text(json.dumps(doc, indent=1))
    (RESULTS / "build.md").write_text(cells_markdown(doc))


def cells_markdown(doc: dict) -> str:
    m = doc["machine"]
    lines = ["# Map build by executor (per-cell time)", "",
             f"- Date: {doc['date']}; machine: {m['cpu_model']}, {m['nproc']} cores, torch {m['torch']}; "
             f"load average at start {m['load_start']} ({m['note']})",
             f"- Command: `{doc['command']}`",
             f"- Scene: synthetic, 16 training images 192x144, built from the images (no --gaussians), grid 2x2, "
             f"{doc['train_iterations']} training iterations per cell at 192 px, fine grid 192 px",
             "- per cell = (cell training stage + cell fitting stage) / 4 cells, wall time; Ray: a fresh local "
             "instance with that many CPUs, one CPU (one torch thread) per task, its start-up apart", "",
             "| executor | workers | Ray start (s) | build total (s) | train cells (s) | features (s) | fit cells (s) "
             "| per cell (s) | Gaussians |", "|---|---|---|---|---|---|---|---|---|"]
    for r in doc["runs"]:
        lines.append(f"| {r['executor']} | {r['workers']} | {r['executor_start_s'] if r['executor'] == 'ray' else '–'} "
                     f"| {r['total_s']} | {r['train_cells_s']} | {r['features_s']} | {r['fit_cells_s']} | "
                     f"{r['per_cell_s']} | {r['gaussians']} |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------------------------
# part "fit"
# ------------------------------------------------------------------------------------------------------------
def run_fit(a) -> dict:
    import scipy.sparse as sp

    from hi2gsloc_ros.formats.colmap import read_model
    from hi2gsloc_ros.map.gaussians import GaussianCloud, read_ply
    from hi2gsloc_ros.map.store import MapStore
    from hi2gsloc_ros.mapping.build_tasks import _View, cached_extractor, extract_view, load_undistorted
    from hi2gsloc_ros.mapping.feature_fitting import (
        FeatureFitConfig,
        NormalEquations,
        _block_pcg,
        render_weights,
        spatial_order,
    )

    model = read_model(a.colmap)
    if a.fit_map.is_dir():  # a built map: its Gaussians and its training images
        store = MapStore(a.fit_map)
        cloud = GaussianCloud.concat([store.load_cell(c) for c in store.cell_ids])
        names = store.manifest["extra"]["training_images"][: a.views]
    else:  # a PLY of trained Gaussians: every image of the model, by name, as the CLI trains and fits on
        cloud = read_ply(a.fit_map)
        names = sorted(im.name for im in model.images.values())[: a.views]
    by_name = {im.name: im for im in model.images.values()}
    extractor = cached_extractor("xfeat", "cpu", a.fine_long_edge)
    cfg = FeatureFitConfig()
    ne = NormalEquations(len(cloud), extractor.dim, cfg)
    t_products = 0.0
    for name in names:
        im = by_name[name]
        v = _View(name, Path(a.images) / name, im.camera_id, model.cameras[im.camera_id], im.T_cam_world)
        img, cam = load_undistorted(v)
        feats = extract_view(extractor, img, cam, v.T_cam_world, True)
        out = render_weights(cloud, feats.camera_fine, v.T_cam_world)
        t0 = time.perf_counter()
        ne.add_view(out.weights, feats.fine.to(torch.float16), out.alpha)
        t_products += time.perf_counter() - t0
        print(f"view {name}: normal matrix {ne.AtA.nnz} entries", flush=True)
    AtA = ne.AtA
    diag = AtA.diagonal()
    idx = np.flatnonzero(diag > 0)
    lam = cfg.regularization * float(diag[idx].mean())
    M = (AtA[idx][:, idx] + sp.diags(np.full(idx.size, lam))).tocsr()
    B = ne.AtY[idx]
    # The same system with its unknowns in space order (what NormalEquations.solve does): M[o][:, o], B[o].
    order = spatial_order(cloud.means[idx])
    Mo = M[order][:, order].tocsr()
    Mo.sort_indices()
    res = {}
    threads = torch.get_num_threads()
    for label, Mx, Bx, matmul in (("scipy, 1 thread, training order", M, B, M.__matmul__),
                                  (f"scipy in row blocks on {threads} threads, training order", M, B, None),
                                  (f"scipy in row blocks on {threads} threads, space order", Mo, B[order], None)):
        t0 = time.perf_counter()
        X, it, rel = _block_pcg(Mx, Bx, a.cg_iterations, 0.0, None, matmul=matmul)
        if Mx is Mo:
            X = X[np.argsort(order)]
        res[label] = {"seconds": time.perf_counter() - t0, "iterations": it, "relative_residual": rel, "X": X}
    ref = next(iter(res.values()))["X"]
    diffs = {k: float(np.abs(v["X"] - ref).max() / max(np.abs(ref).max(), 1e-30)) for k, v in res.items()}
    return {"date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), "machine": machine_info(),
            "command": " ".join(sys.argv), "map": str(a.fit_map), "views": len(names), "gaussians": len(cloud),
            "fitted": int(idx.size), "normal_nnz": int(AtA.nnz), "accumulate_s": round(t_products, 2),
            "cg": {k: {kk: (round(vv, 3) if isinstance(vv, float) else vv) for kk, vv in v.items() if kk != "X"}
                   for k, v in res.items()},
            "cg_iterations": a.cg_iterations, "max_relative_difference": diffs}


def fit_markdown(doc: dict) -> str:
    m = doc["machine"]
    cg = doc["cg"]
    base = next(iter(cg.values()))["seconds"]
    lines = ["# Feature fitting: the conjugate gradient's products (one machine, one run)", "",
             f"- Date: {doc['date']}; machine: {m['cpu_model']}, {m['nproc']} cores, torch {m['torch']}; "
             f"load average at start {m['load_start']} ({m['note']})",
             f"- Command: `{doc['command']}`",
             f"- Map: `{doc['map']}`, {doc['gaussians']} Gaussians ({doc['fitted']} constrained), {doc['views']} "
             f"training views at the CLI's fine grid; normal matrix {doc['normal_nnz']} entries", "",
             f"| product in the CG | {doc['cg_iterations']} iterations (s) | speed-up | largest difference of the "
             f"solution (relative to its largest entry) |", "|---|---|---|---|"]
    for label, r in cg.items():
        lines.append(f"| {label} | {r['seconds']} | {base / r['seconds']:.2f}x | "
                     f"{doc['max_relative_difference'][label]:.1e} |")
    lines += ["", f"Adding the views to the normal equations (AᵢᵀAᵢ, AᵢᵀY) took {doc['accumulate_s']} s; extracting "
              f"features and rendering the views is not in these times. Space order: the unknowns sorted along a "
              f"Morton curve of their ground position (`feature_fitting.spatial_order`), the training order being "
              f"random in space."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--part", choices=("cells", "fit"), default="cells")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_build"))
    ap.add_argument("--train-iterations", type=int, default=20)
    ap.add_argument("--fit-map", type=Path)
    ap.add_argument("--colmap", type=Path)
    ap.add_argument("--images", type=Path)
    ap.add_argument("--views", type=int, default=60)
    ap.add_argument("--fine-long-edge", type=int, default=640)
    ap.add_argument("--cg-iterations", type=int, default=20)
    a = ap.parse_args(argv)
    a.work.mkdir(parents=True, exist_ok=True)
    if a.part == "cells":
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # the local Ray instances on loopback only
        doc = run_cells(a)
        print(cells_markdown(doc))
    else:
        if not (a.fit_map and a.colmap and a.images):
            ap.error("--part fit needs --fit-map, --colmap and --images")
        doc = run_fit(a)
        (RESULTS / "build_fit.json").write_text(json.dumps(doc, indent=1))
        (RESULTS / "build_fit.md").write_text(fit_markdown(doc))
        print(fit_markdown(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
