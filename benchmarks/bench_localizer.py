"""Localizer benchmark on synthetic aerial scenes with exact ground truth.

Scene matrix: texture {procedural, aukerman orthomosaic, seneca orthomosaic} x altitude {80 m, 150 m} x camera
{nadir, 30° oblique} = 12 scenes (``hi2gsloc_ros.synthetic.generate_scene``), each with its own map
(``mapping.build_map``: XFeat features fitted to the scene's Gaussians, C.R-A.S landmarks, L-G.D detector) and
held-out queries flown between the survey lines (ray-cast renders of the true surface with 2x2 supersampling, so
never pixel-identical to a map render). Every odd-numbered query additionally gets a random photometric change
(``synthetic.render.Photometric.random``: exposure, gamma, haze, vignetting, blur, noise), re-rendered with the
same renderer the scene generator uses for its ``photometric`` option.

Per scene and per stage (sparse, dense_1..n, final after the consistency gate): median TE (m and GSD, GSD =
altitude / fx), median AE, recall at (5 GSD, 1°), (2 GSD, 0.5°), (1 GSD, 0.2°) and the paper's 500 cm/10°,
200 cm/5°, 5 cm/5°, 2 cm/2°; counts valid / unreliable / failed / valid-but-wrong (> 20 GSD or > 5°); per-stage
latency (median, p90) with wall and CPU (process) time. Ablations on the procedural / nadir / 80 m scene:
random vs C.R-A.S landmarks, XFeat keypoints vs L-G.D, MNN vs PMM, 0–5 dense iterations (one run with 5
iterations and the photometric stage off — the dense stage alone; the k-iteration result is its first k
iterations plus the gate on them, which is exactly what a k-iteration run computes), and the dense + photometric
stages started at the true pose (a diagnostic of the map's own bias). A handful of 640x480 queries are timed
against the same map with a 640 px fine grid.

Stage semantics: "pose after stage s" is the last pose produced up to s (a dense iteration that gives up keeps the
previous pose, as the localizer does); stage medians are over queries with such a pose, recalls are over all
queries. "final" counts only results with status valid (unreliable and failed count as misses).

Everything is cached under ``--work`` (default /tmp/hi2gsloc_bench): scenes, maps and per-query results; a rerun
skips finished steps. Results go to benchmarks/results/localizer.{md,json} (rewritten after every step).

Usage (the recorded run): .venv/bin/python benchmarks/bench_localizer.py --queries 50 --extend-to 0
    --ablation-queries 20 --timing-640 5 --deadline HH:MM --tag final3   (about 50 min on the shared 2-core machine)
Re-render the tables from the caches: add --cached-only --merge-previous (this rewrites localizer.md, dropping
any hand-written notes). Diagnostics at the ground-truth pose: --diagnose 4.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # do not spin on the shared 2 cores

import argparse
import datetime as dt
import json
import math
import platform
import shlex
import subprocess
import sys
import time
import traceback
from pathlib import Path

import cv2
import numpy as np
import torch
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hi2gsloc_ros.geometry.camera import PinholeCamera  # noqa: E402
from hi2gsloc_ros.geometry.poses import pose_errors  # noqa: E402
from hi2gsloc_ros.localize.config import DenseConfig, FeaturesConfig, PhotometricConfig, SparseConfig  # noqa: E402
from hi2gsloc_ros.localize.gate import consistency_gate  # noqa: E402
from hi2gsloc_ros.localize.pipeline import Localizer, LocalizerConfig  # noqa: E402
from hi2gsloc_ros.localize.result import FAILED, UNRELIABLE, VALID  # noqa: E402
from hi2gsloc_ros.map.store import MapStore  # noqa: E402

WIDTH, HEIGHT = 320, 240
NUM_TRAIN = 16
TARGET_GAUSSIANS = 200_000
ALTITUDES = (80.0, 150.0)
TILTS = (0.0, 30.0)
AREA_PER_ALTITUDE = 2.5  # area side = 2.5 x altitude: the same survey overlap (16 views) at both altitudes
SEED = 11
BUILD = {"fine_long_edge": 320, "num_landmarks": 4096, "detector_iterations": 100}
GSD_THRESHOLDS = ((5.0, 1.0), (2.0, 0.5), (1.0, 0.2))
PAPER_THRESHOLDS = ((5.0, 10.0), (2.0, 5.0), (0.05, 5.0), (0.02, 2.0))  # metres, degrees
WRONG_GSD, WRONG_DEG = 20.0, 5.0
ABLATION_SCENE = "procedural_80m_nadir"
T640_WIDTH, T640_HEIGHT = 640, 480
# Families (--families): maps we did not make, on one base scene with a real orthophoto texture. "fine": the
# scene's own map (Gaussians ~1.4 GSD apart, the matrix above); "coarse2"/"coarse4": Gaussians placed 2 / 4 query
# GSD apart (a map trained at half / a quarter of the query's resolution); "trained": the Gaussians trained by
# build_map from the survey images at half the query's resolution (what hi2gsloc-build-map does without
# --gaussians); "appearance": the fine map, queries lit at another time of day (low sun, cast shadows, colour
# temperature) with strong exposure / gamma / haze changes; "offset": the fine map, the dense + photometric
# stages started from the true pose moved by OFFSET_GSD / OFFSET_DEG (do they converge or refuse?).
FAMILY_BASE = "aukerman_80m_nadir"
FAMILIES = ("fine", "coarse2", "coarse4", "trained", "appearance", "offset")
TRAINED_LONG_EDGE = WIDTH // 2
TRAINED_ITERATIONS = 600
OFFSET_GSD, OFFSET_DEG = 4.0, 0.5


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def log(msg: str) -> None:
    print(f"[bench {dt.datetime.now(dt.timezone.utc).strftime('%H:%M:%S')}] {msg}", flush=True)


def data_root() -> Path:
    env = os.environ.get("HI2GSLOC_DATA")
    return Path(env) if env else (REPO.parent / "shared" / "data")


# ------------------------------------------------------------------------------------------------ scenes
def scene_specs() -> list[dict]:
    specs = []
    ortho = data_root() / "orthomosaics"
    for tex, path in (("procedural", "procedural"), ("aukerman", ortho / "aukerman.png"),
                      ("seneca", ortho / "seneca.jpg")):
        for alt in ALTITUDES:
            for tilt in TILTS:
                name = f"{tex}_{int(alt)}m_{'nadir' if tilt == 0 else f'tilt{int(tilt)}'}"
                skip = None
                if path != "procedural" and not Path(path).is_file():
                    skip = f"orthomosaic {path} not found (set HI2GSLOC_DATA)"
                specs.append({"name": name, "texture": str(path), "altitude": alt, "tilt": tilt, "skip": skip})
    specs.sort(key=lambda s: s["name"] != ABLATION_SCENE)
    return specs


def scene_config(spec: dict, num_query: int):
    from hi2gsloc_ros.synthetic.scene import SceneConfig
    from hi2gsloc_ros.synthetic.texture import image_extent

    area = AREA_PER_ALTITUDE * spec["altitude"]
    if spec["texture"] == "procedural":
        sx = sy = area
    else:
        sx, sy = image_extent(spec["texture"], area)
    spacing = math.sqrt(sx * sy / TARGET_GAUSSIANS)
    if spec.get("spacing_gsd"):  # a coarse map: Gaussians this many query GSDs apart
        spacing = spec["spacing_gsd"] * spec["altitude"] / (0.8 * WIDTH)
    return SceneConfig(seed=SEED, texture=spec["texture"], area=area, altitude=spec["altitude"],
                       tilt_deg=spec["tilt"], width=spec.get("width", WIDTH), height=spec.get("height", HEIGHT),
                       num_train=NUM_TRAIN, num_query=num_query,
                       spacing=spacing, prior_noise_m=None, progress=False)


def get_scene(work: Path, spec: dict, num_query: int):
    from hi2gsloc_ros.synthetic.scene import SceneError, generate_scene, load_scene
    from hi2gsloc_ros.synthetic.surface import jitter_front_offset

    d = work / "scenes" / f"{spec.get('scene', spec['name'])}_q{num_query}"
    cfg = scene_config(spec, num_query)
    if (d / "scene.yaml").is_file():
        # scenes from before the jittered discs were lowered (no jitter_front_offset record) are made again
        g = yaml.safe_load((d / "scene.yaml").read_text())["gaussians"]
        cached = (g.get("depth_jitter", 0.0), g.get("jitter_front_offset", 0.0 if not g.get("depth_jitter") else None))
        wanted = (cfg.depth_jitter, round(jitter_front_offset(cfg.depth_jitter), 4))
        if cached == wanted:
            return load_scene(d), 0.0
        log(f"{d.name}: made with (depth_jitter, jitter_front_offset) {cached}, now {wanted}: regenerating")
    t = time.perf_counter()
    try:
        info = generate_scene(cfg, d, force=True)
    except SceneError as e:
        if "opaque" not in str(e):
            raise
        # Oblique views of an orthomosaic see past its edge: accept views with >= 75 % real imagery instead of 90 %
        # (the rest of the image is the texture's fill); recorded in the scene's config and in the report.
        log(f"{spec['name']}: {e}; retrying with min_opaque 0.75")
        cfg.min_opaque = 0.75
        info = generate_scene(cfg, d, force=True)
    return info, time.perf_counter() - t


def get_map(work: Path, spec: dict, info, sampling: str = "cras") -> tuple[Path, float, dict]:
    """Map of the scene's training views; reused across query counts when the training poses are identical."""
    from hi2gsloc_ros.mapping.build_map import BuildConfig, build_map

    d = work / "maps" / (spec.get("map", spec["name"]) + ("" if sampling == "cras" else f"_{sampling}"))
    poses_file = d.parent / f"{d.name}.train_poses.npy"
    train = np.stack([T for _, T in info.train])
    canonical = BUILD.get("canonical_heading", True)
    scene_file = d.parent / f"{d.name}.scene.yaml"  # the scene the map was built from
    scene_text = (info.out_dir / "scene.yaml").read_text()
    if (d / "map.yaml").is_file() and poses_file.is_file() and scene_file.is_file():
        old = np.load(poses_file)
        extractor = yaml.safe_load((d / "map.yaml").read_text())["extractor"]
        built_canonical = bool(extractor.get("canonical_heading", False))
        same_scene = _map_inputs(scene_file.read_text()) == _map_inputs(scene_text)
        same_poses = old.shape == train.shape and np.allclose(old, train, atol=1e-9)
        if same_poses and built_canonical == canonical and same_scene:
            return d, 0.0, {}
        log(f"{d.name}: training poses, scene or canonical_heading changed, rebuilding the map")
    d.parent.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    trained = bool(spec.get("trained"))  # train the Gaussians from the images (no --gaussians), as a user does
    extra = {"train_long_edge": TRAINED_LONG_EDGE, "train_iterations": TRAINED_ITERATIONS} if trained else {}
    rep = build_map(BuildConfig(colmap=info.paths["sparse"], images=info.paths["images"], out=d,
                                gaussians=None if trained else info.paths["ply"], landmark_sampling=sampling,
                                seed=SEED, force=True, progress=False, **{**BUILD, **spec.get("build", {})}, **extra))
    np.save(poses_file, train)
    scene_file.write_text(scene_text)
    return d, time.perf_counter() - t, {k: round(float(v), 2) for k, v in rep.timings_s.items()}


def _map_inputs(scene_yaml: str) -> dict:
    """What of a scene.yaml defines its map (not the query count; training poses are compared on their own)."""
    doc = yaml.safe_load(scene_yaml)
    return {k: doc.get(k) for k in ("texture", "terrain", "gaussians", "camera")}


FAMILY_NOTES = {
    "fine": "the scene's own map (Gaussians placed on the surface ~1.4 GSD apart, σ 0.6 spacing)",
    "coarse2": "Gaussians placed 2 query GSD apart (σ 1.2 GSD)",
    "coarse4": "Gaussians placed 4 query GSD apart (σ 2.4 GSD)",
    "trained": (f"Gaussians trained by build_map from the 16 survey images at {TRAINED_LONG_EDGE} px "
                f"({WIDTH // TRAINED_LONG_EDGE}x coarser than the query), {TRAINED_ITERATIONS} iterations, "
                "initialised from the COLMAP points (no --gaussians)"),
    "appearance": ("the fine map; every query at another time of day (sun 15-35° elevation from any azimuth with "
                   "cast shadows, warm or cool colour temperature, bluish skylight) and Photometric.random at 1.5x "
                   "strength (±45 % exposure, gamma 0.72-1.39, haze, vignetting, blur, noise)"),
    "offset": (f"the fine map; dense + photometric started at the true pose moved by {OFFSET_GSD:g} GSD and turned "
               f"by {OFFSET_DEG:g}° (the 'sparse' row is that start)"),
}


def map_depth_bias(work: Path, spec: dict, num_views: int = 3) -> dict:
    """How far the map's rendered surface lies from the true one, at the ground-truth pose of ``num_views``
    queries: median over covered pixels of (rendered depth - ray-cast depth), in metres and GSD (negative = the map
    renders the ground nearer the camera). A map whose surface is off by d puts every pose estimate about d off
    along the view axis: the floor no alignment against that map can beat."""
    from hi2gsloc_ros.render.rasterizer import render_cloud
    from hi2gsloc_ros.synthetic.render import render_view
    from hi2gsloc_ros.synthetic.scene import build_world

    info, _ = get_scene(work, spec, 30)
    map_dir, _, _ = get_map(work, spec, info)
    store, world, cam = MapStore(map_dir), build_world(info.config), info.pinhole
    meds = []
    for k in np.round(np.linspace(0, len(info.queries) - 1, num_views)).astype(int):
        _, T, _ = info.queries[k]
        truth = render_view(world.terrain, world.texture, cam, T, supersample=1).depth
        out = render_cloud(store.gaussians_for_view(cam, T), cam, T, with_rgb=False, with_features=False)
        d, alpha = out.depth.cpu().numpy(), out.alpha.cpu().numpy()
        ok = (alpha > 0.85) & np.isfinite(truth) & (d > 0)
        meds.append(float(np.median(d[ok] - truth[ok])))
    m = float(np.median(meds))
    return {"median_m": m, "median_gsd": m / info.gsd_m, "views": len(meds)}


def add_map_bias(summary: dict, work: Path, spec: dict) -> None:
    summary["map_bias"] = map_depth_bias(work, spec)


def family_spec(base: dict, family: str) -> dict:
    """The scene spec of a family: its run name, the scene and map it uses and how they differ from ``base``."""
    name = f"{base['name']}_{family}"
    spec = dict(base, name=name, scene=base["name"], map=base["name"], family=family)
    if family.startswith("coarse"):
        spec.update(scene=name, map=name, spacing_gsd=float(family[len("coarse"):]))
    elif family == "trained":
        spec.update(map=name, trained=True)
    elif family == "appearance":
        spec.update(appearance=True)
    return spec


def query_images(work: Path, spec: dict, info, indices) -> list[tuple[str, np.ndarray, np.ndarray, bool]]:
    """(name, image RGB, T_cam_world ground truth, photometric?) for the queries at ``indices``; odd indices of
    the flight are photometric. An "appearance" spec changes every query: another time of day
    (``Illumination.time_of_day``) and a strong photometric change (``Photometric.random`` at 1.5x strength)."""
    from hi2gsloc_ros.synthetic.render import Illumination, Photometric, render_view
    from hi2gsloc_ros.synthetic.scene import build_world

    appearance = bool(spec.get("appearance"))
    photo_dir = work / ("appearance" if appearance else "photometric") / info.out_dir.name
    out, world = [], None
    for k in indices:
        name, T, _stamp = info.queries[k]
        k = int(k)
        photometric = appearance or bool(k % 2 == 1)
        if photometric:
            p = photo_dir / f"{name}.png"
            if not p.is_file():
                if world is None:
                    world = build_world(info.config)
                rng = np.random.default_rng([SEED, k, 0xF07])
                ph = Photometric.random(rng, strength=1.5 if appearance else 1.0)
                light = Illumination.time_of_day(rng) if appearance else None
                r = render_view(world.terrain, world.texture, info.camera, T, supersample=info.config.supersample,
                                photometric=ph, illumination=light)
                photo_dir.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(p), r.rgb[:, :, ::-1])
        else:
            p = info.paths["query_images"] / f"{name}.png"
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)[:, :, ::-1].copy()
        out.append((name, img, T, photometric))
    return out


# ------------------------------------------------------------------------------------------------ running
def _err(T, T_gt):
    if T is None:
        return None
    te, ae = pose_errors(T, T_gt)
    return [te, ae]


def record_from(result, T_gt, gsd, name, photometric, wall_ms, cpu_ms, num_dense=None, cfg=None):
    """A JSON-able per-query record; with num_dense < len(result.dense) the result is truncated to its first
    num_dense dense iterations and the gate re-applied (what a num_dense-iteration run computes)."""
    dense = list(result.dense)
    status, reason = result.status, result.reason
    timings = dict(result.timings_ms)
    if num_dense is not None and num_dense != len(dense):
        dense = dense[:num_dense]
        dec = consistency_gate(result.sparse, dense, max_rotation_deg=cfg.gate.rotation_deg,
                               max_translation_m=cfg.gate.translation_m or None,
                               min_sparse_inliers=cfg.sparse.min_inliers, min_dense_inliers=cfg.dense.min_inliers,
                               dense_expected=num_dense > 0)
        status, reason = dec.status, dec.reason
        dropped = sum(timings.get(f"dense_{i + 1}", 0.0) for i in range(num_dense, len(result.dense)))
        dropped += timings.pop("photometric", 0.0)  # the refinement after the last iteration is not part of it
        for i in range(num_dense, len(result.dense)):
            timings.pop(f"dense_{i + 1}", None)
        timings["dense"] = timings.get("dense", 0.0) - dropped
        timings["total"] = timings.get("total", 0.0) - dropped
        full = wall_ms
        wall_ms = wall_ms - dropped
        if cpu_ms is not None and full > 0:  # CPU time per iteration is not measured: scaled with the wall share
            cpu_ms = cpu_ms * wall_ms / full
    stages = {}
    cur = result.sparse.T_cam_world if result.sparse is not None else None
    stages["sparse"] = {"err": _err(cur, T_gt), "produced": cur is not None,
                        "inliers": int(result.sparse.num_inliers) if result.sparse else 0,
                        "matches": int(result.sparse.num_matches) if result.sparse else 0,
                        "reason": result.sparse.reason if result.sparse else ""}
    for d in dense:
        if d.T_cam_world is not None and cur is not None:
            cur = d.T_cam_world
        stages[d.name] = {"err": _err(cur, T_gt), "produced": d.T_cam_world is not None,
                          "inliers": int(d.num_inliers), "matches": int(d.num_matches), "reason": d.reason}
    truncated = num_dense is not None and num_dense != len(result.dense)
    photo = getattr(result, "photometric", None)  # the localizer's optional refinement after the dense iterations
    if photo is not None and not truncated:
        if photo.T_cam_world is not None and cur is not None:
            cur = photo.T_cam_world
        stages["photometric"] = {"err": _err(cur, T_gt), "produced": photo.T_cam_world is not None,
                                 "inliers": int(photo.num_inliers), "matches": int(photo.num_matches),
                                 "reason": photo.reason}
    final_T = cur if truncated else result.T_cam_world
    return {"name": name, "photometric": photometric, "status": status, "reason": reason,
            "final_err": _err(final_T, T_gt), "stages": stages, "timings_ms": timings, "wall_ms": wall_ms,
            "cpu_ms": cpu_ms, "gsd_m": gsd}


def offset_pose(T_gt: np.ndarray, gsd: float, key: int) -> np.ndarray:
    """T_gt [4, 4] with its camera centre moved by OFFSET_GSD GSDs and its rotation turned by OFFSET_DEG about
    random (seeded by ``key``) directions: a prior that is off."""
    from hi2gsloc_ros.geometry.poses import axis_angle_to_rotmat, camera_center, make_pose

    rng = np.random.default_rng([SEED, key, 0x0FF])
    d, a = rng.normal(size=3), rng.normal(size=3)
    C = camera_center(T_gt) + OFFSET_GSD * gsd * d / np.linalg.norm(d)
    R = axis_angle_to_rotmat(math.radians(OFFSET_DEG) * a / np.linalg.norm(a)) @ T_gt[:3, :3]
    return make_pose(R, -R @ C)


def run_queries(localizer, queries, camera, gsd, variants=None, warmup=True, from_gt=False, from_offset=False):
    """Localize every query; -> {variant: [records]}. variants: {name: num_dense} to derive from one run.
    from_gt: skip the sparse stage and start the dense iterations at the ground-truth pose (a diagnostic: a
    correct dense stage keeps the true pose within noise). from_offset: start them at ``offset_pose`` instead
    (the 'sparse' stage of the record is then that start)."""
    cfg = localizer.config
    variants = variants or {"main": None}
    out = {v: [] for v in variants}
    if warmup and queries:  # first call pays one-off costs (numba / torch initialisation, page-in of the map)
        localizer.localize(queries[0][1], camera)
    for qi, (name, img, T_gt, photometric) in enumerate(queries):
        w0, c0 = time.perf_counter(), time.process_time()
        if from_gt or from_offset:
            T0 = offset_pose(T_gt, gsd, qi) if from_offset else T_gt
            start = localizer.sparse_output_from_pose(img, camera, T0, name="offset_start" if from_offset else
                                                      "gt_start", num_matches=1000, num_inliers=1000)
            res = localizer.refine_dense(start)
        else:
            res = localizer.localize(img, camera)
        wall_ms, cpu_ms = (time.perf_counter() - w0) * 1e3, (time.process_time() - c0) * 1e3
        for v, nd in variants.items():
            out[v].append(record_from(res, T_gt, gsd, name, photometric, wall_ms, cpu_ms, nd, cfg))
    return out


# ------------------------------------------------------------------------------------------------ metrics
def _recalls(errs, n, gsd):
    te = np.array([e[0] for e in errs]) if errs else np.zeros(0)
    ae = np.array([e[1] for e in errs]) if errs else np.zeros(0)
    r = {}
    for tg, ta in GSD_THRESHOLDS:
        r[f"{tg:g}gsd_{ta:g}deg"] = float(np.sum((te <= tg * gsd) & (ae <= ta)) / n) if n else None
    for tm, ta in PAPER_THRESHOLDS:
        r[f"{100 * tm:g}cm_{ta:g}deg"] = float(np.sum((te <= tm) & (ae <= ta)) / n) if n else None
    return r


def _stage_stats(errs, n, gsd):
    s = {"posed": len(errs), "total": n}
    if errs:
        te = np.array([e[0] for e in errs])
        ae = np.array([e[1] for e in errs])
        s.update(median_te_m=float(np.median(te)), median_te_gsd=float(np.median(te) / gsd),
                 median_ae_deg=float(np.median(ae)), p90_te_gsd=float(np.percentile(te, 90) / gsd),
                 max_te_gsd=float(te.max() / gsd), max_ae_deg=float(ae.max()))
    s["recall"] = _recalls(errs, n, gsd)
    return s


def _pct(vals, q):
    vals = [v for v in vals if v is not None]
    return float(np.percentile(vals, q)) if vals else None


def summarize(records: list[dict]) -> dict:
    n = len(records)
    if not n:
        return {"n": 0}
    gsd = records[0]["gsd_m"]
    stage_names = list(records[0]["stages"])
    out = {"n": n, "gsd_m": gsd, "stages": {}}
    for st in stage_names:
        errs = [r["stages"][st]["err"] for r in records if r["stages"].get(st, {}).get("err") is not None]
        out["stages"][st] = _stage_stats(errs, n, gsd)
        if st != "sparse":
            out["stages"][st]["gave_up"] = sum(1 for r in records if st in r["stages"]
                                               and not r["stages"][st]["produced"])
    valid = [r for r in records if r["status"] == VALID]
    out["stages"]["final"] = _stage_stats([r["final_err"] for r in valid], n, gsd)
    # final over all queries with any pose, ignoring the gate (what the gate filters)
    out["stages"]["final_ungated"] = _stage_stats([r["final_err"] for r in records if r["final_err"]], n, gsd)
    out["counts"] = {s: sum(r["status"] == s for r in records) for s in (VALID, UNRELIABLE, FAILED)}
    wrong = [r for r in valid if r["final_err"][0] > WRONG_GSD * gsd or r["final_err"][1] > WRONG_DEG]
    out["counts"]["valid_but_wrong"] = len(wrong)
    out["counts"]["valid_but_wrong_names"] = [r["name"] for r in wrong]
    bad_unrel = [r for r in records if r["status"] == UNRELIABLE and r["final_err"]
                 and r["final_err"][0] <= 5 * gsd and r["final_err"][1] <= 1.0]
    out["counts"]["unreliable_but_right"] = len(bad_unrel)
    for sub, flag in (("clean", False), ("photometric", True)):
        rs = [r for r in records if r["photometric"] == flag]
        vs = [r["final_err"] for r in rs if r["status"] == VALID]
        out[f"final_{sub}"] = _stage_stats(vs, len(rs), gsd) if rs else {"n": 0}
    reasons: dict[str, int] = {}
    for r in records:
        if r["status"] != VALID:
            key = r["reason"][:90]
            reasons[key] = reasons.get(key, 0) + 1
    out["non_valid_reasons"] = reasons
    keys = sorted({k for r in records for k in r["timings_ms"]}, key=lambda k: (k != "features", k != "sparse", k))
    lat = {k: {"median_ms": _pct([r["timings_ms"].get(k) for r in records], 50),
               "p90_ms": _pct([r["timings_ms"].get(k) for r in records], 90)} for k in keys}
    for key in ("wall", "cpu"):
        ms = [r[f"{key}_ms"] for r in records]
        lat[key] = {"median_ms": _pct(ms, 50), "p90_ms": _pct(ms, 90)}
    out["latency"] = lat
    sp, fi = out["stages"]["sparse"].get("median_te_m"), out["stages"]["final_ungated"].get("median_te_m")
    out["dense_over_sparse_te"] = (fi / sp) if sp and fi is not None else None
    dense_names = [st for st in stage_names if st.startswith("dense_")]
    if dense_names:  # the dense stage by itself: its last iterate against the sparse pose
        de = out["stages"][dense_names[-1]].get("median_te_m")
        out["dense_alone_over_sparse_te"] = (de / sp) if sp and de is not None else None
    out["final_stage"] = final_stage_stats(records, gsd, dense_names[-1] if dense_names else "sparse")
    return out


def _reason_key(reason: str) -> str:
    """A refusal reason with its numbers replaced by '#', so equal causes count together."""
    import re

    return re.sub(r"[-+]?\d+(\.\d+)?", "#", reason)[:80]


def final_stage_stats(records: list[dict], gsd: float, start_stage: str) -> dict:
    """The photometric (final) stage: on how many queries it ran and gave the pose, why it refused, and whether
    an accepted pose ended worse than the pose it started from (``start_stage``'s) by more than 0.1 GSD."""
    ran = [r for r in records if "photometric" in r["stages"]]
    acc = [r for r in ran if r["stages"]["photometric"]["produced"]]
    reasons: dict[str, int] = {}
    for r in ran:
        if not r["stages"]["photometric"]["produced"]:
            k = _reason_key(r["stages"]["photometric"]["reason"])
            reasons[k] = reasons.get(k, 0) + 1
    worse = 0
    for r in acc:
        e0, e1 = r["stages"].get(start_stage, {}).get("err"), r["stages"]["photometric"]["err"]
        if e0 and e1 and e1[0] > e0[0] + 0.1 * gsd:
            worse += 1
    valid_worse = 0  # the offset family: valid results that end further from the truth than their start
    for r in records:
        e0, e1 = r["stages"]["sparse"]["err"], r["final_err"]
        if r["status"] == VALID and e0 and e1 and e1[0] > e0[0]:
            valid_worse += 1
    return {"ran": len(ran), "accepted": len(acc), "accepted_share": len(acc) / len(records) if records else None,
            "refusals": dict(sorted(reasons.items(), key=lambda kv: -kv[1])), "worse_than_start": worse,
            "valid_worse_than_sparse_pose": valid_worse}


# ------------------------------------------------------------------------------------------------ report
def f(v, fmt="{:.2f}", none="–"):
    return none if v is None else fmt.format(v)


def pc(v):
    return "–" if v is None else f"{100 * v:.0f} %"


def render_md(doc: dict) -> str:
    L = []
    m = doc["machine"]
    L += ["# Localizer benchmark (synthetic aerial scenes)", "",
          f"Recorded {doc['started_utc']} – {doc.get('updated_utc', '')} UTC with `{doc['command']}`.", "",
          f"Machine: {m['cpu_model']}, nproc {m['nproc']}, torch {m['torch']} with {m['torch_threads']} threads, "
          f"OMP_WAIT_POLICY={m['omp_wait_policy']}, Python {m['python']}. Load average (1/5/15 min) at start "
          f"{m['load_start']}, at the end {m.get('load_now', '')}: the 2 cores are shared with other engineers' "
          "work, so "
          f"wall times are under contention; CPU time (process_time, all threads of this process) is given beside "
          f"them.", "",
          "Sizes: " + doc["sizes"], "",
          "Definitions: GSD = altitude / fx (nadir, image centre). TE = camera-centre distance, AE = rotation angle "
          "of R_est R_gtᵀ. Stage medians over queries with a pose after that stage; recalls over all queries. "
          "'final' = status valid only (unreliable / failed are misses); 'VBW' = valid but wrong (> 20 GSD or > 5°). "
          "Odd-numbered queries carry a random photometric change.", ""]
    if doc.get("skipped"):
        L += ["Skipped: " + "; ".join(f"{k}: {v}" for k, v in doc["skipped"].items()), ""]

    # Targets
    L += ["## Targets", "", "| target | measured | met? |", "|---|---|---|"]
    for t in doc.get("targets", []):
        L.append(f"| {t['target']} | {t['measured']} | {t['met']} |")
    L.append("")

    fam_runs = [r for r in doc["runs"].values() if r.get("variant") == "family" and r["summary"].get("n")]
    if fam_runs:
        L += ["## Families: maps we did not make", "", doc.get("family_note", ""), "",
              "| family | queries | valid / unrel / failed | VBW | sparse med TE GSD | dense med TE GSD | "
              "dense/sparse | final stage accepted | final med TE GSD | final med AE ° | 5GSD/1° | 1GSD/0.2° | "
              "final stage worse than its start | map surface bias GSD | total ms p50 | photometric ms p50 |",
              "|" + "---|" * 16]
        for run in fam_runs:
            s, c, fs = run["summary"], run["summary"]["counts"], run["summary"]["stages"]["final"]
            dn = [k for k in s["stages"] if k.startswith("dense_")]
            ds = s["stages"][dn[-1]] if dn else {}
            fst = s["final_stage"]
            L.append(f"| {run['scene']} | {s['n']} | {c['valid']} / {c['unreliable']} / {c['failed']} | "
                     f"{c['valid_but_wrong']} | {f(s['stages']['sparse'].get('median_te_gsd'))} | "
                     f"{f(ds.get('median_te_gsd'))} | {f(s.get('dense_alone_over_sparse_te'))} | "
                     f"{fst['accepted']}/{s['n']} ({pc(fst['accepted_share'])}) | {f(fs.get('median_te_gsd'))} | "
                     f"{f(fs.get('median_ae_deg'), '{:.3f}')} | {pc(fs['recall']['5gsd_1deg'])} | "
                     f"{pc(fs['recall']['1gsd_0.2deg'])} | {fst['worse_than_start']} | "
                     f"{f(s.get('map_bias', {}).get('median_gsd'))} | "
                     f"{f(s['latency']['total']['median_ms'], '{:.0f}')} | "
                     f"{f(s['latency'].get('photometric', {}).get('median_ms'), '{:.0f}')} |")
        L += ["", "Final stage = the photometric stage; 'worse than its start' = accepted and > 0.1 GSD further from "
              "the truth than the last dense pose it started from. In the offset family the 'sparse' columns are "
              "the offset start. 'map surface bias' = median (rendered − true depth) at the ground-truth pose of 3 "
              "queries: a map whose ground renders nearer the camera by d places every pose about d too high, a "
              "floor no alignment against it can beat.", "", "Why the final stage refused (numbers replaced by #):",
              ""]
        for run in fam_runs:
            fst = run["summary"]["final_stage"]
            why = "; ".join(f"{n}× {k}" for k, n in fst["refusals"].items()) or "never refused"
            L.append(f"- {run['scene']}: {why}")
        L.append("")

    # Main table
    L += ["## Final pose (after the gate), per scene", "",
          "| scene | GSD m | queries | valid / unrel / failed | VBW | med TE m | med TE GSD | med AE ° | "
          "5GSD/1° | 2GSD/0.5° | 1GSD/0.2° | 500cm/10° | 200cm/5° | 5cm/5° | 2cm/2° | dense/sparse TE | "
          "total ms p50 / p90 | CPU ms p50 |", "|" + "---|" * 18]
    for run in doc["runs"].values():
        if run.get("variant") != "main":
            continue
        s = run["summary"]
        if not s.get("n"):
            continue
        fs, c, lat = s["stages"]["final"], s["counts"], s["latency"]
        r = fs["recall"]
        L.append(f"| {run['scene']} | {s['gsd_m']:.3f} | {s['n']} | {c['valid']} / {c['unreliable']} / {c['failed']} | "
                 f"{c['valid_but_wrong']} | {f(fs.get('median_te_m'), '{:.3f}')} | {f(fs.get('median_te_gsd'))} | "
                 f"{f(fs.get('median_ae_deg'), '{:.3f}')} | {pc(r['5gsd_1deg'])} | {pc(r['2gsd_0.5deg'])} | "
                 f"{pc(r['1gsd_0.2deg'])} | {pc(r['500cm_10deg'])} | {pc(r['200cm_5deg'])} | {pc(r['5cm_5deg'])} | "
                 f"{pc(r['2cm_2deg'])} | {f(s['dense_over_sparse_te'])} | {f(lat['total']['median_ms'], '{:.0f}')} / "
                 f"{f(lat['total']['p90_ms'], '{:.0f}')} | {f(lat['cpu']['median_ms'], '{:.0f}')} |")
    L.append("")

    # Per stage
    L += ["## Per stage", "",
          "| scene | stage | posed | gave up | med TE m | med TE GSD | med AE ° | 5GSD/1° | 2GSD/0.5° | 1GSD/0.2° | "
          "500cm/10° | 200cm/5° | 5cm/5° | 2cm/2° | ms p50 / p90 |", "|" + "---|" * 15]
    for run in doc["runs"].values():
        if run.get("variant") != "main" or not run["summary"].get("n"):
            continue
        s = run["summary"]
        for st, ss in s["stages"].items():
            r = ss["recall"]
            lat = s["latency"].get(st if st not in ("final", "final_ungated") else "total", {})
            L.append(f"| {run['scene']} | {st} | {ss['posed']}/{ss['total']} | {ss.get('gave_up', '')} | "
                     f"{f(ss.get('median_te_m'), '{:.3f}')} | {f(ss.get('median_te_gsd'))} | "
                     f"{f(ss.get('median_ae_deg'), '{:.3f}')} | {pc(r['5gsd_1deg'])} | {pc(r['2gsd_0.5deg'])} | "
                     f"{pc(r['1gsd_0.2deg'])} | {pc(r['500cm_10deg'])} | {pc(r['200cm_5deg'])} | {pc(r['5cm_5deg'])} | "
                     f"{pc(r['2cm_2deg'])} | {f(lat.get('median_ms'), '{:.0f}')} / {f(lat.get('p90_ms'), '{:.0f}')} |")
    L += ["", "(final_ungated: the last pose of every query with one, before the gate's verdict; 'ms' of the final "
          "rows is the end-to-end total.)", ""]

    # Latency
    L += ["## Latency per stage (ms, median / p90)", ""]
    keys = ["features", "sparse", "dense_1", "dense_2", "dense_3", "gate", "total", "wall", "cpu"]
    L += ["| scene | " + " | ".join(keys) + " |", "|" + "---|" * (len(keys) + 1)]
    for run in doc["runs"].values():
        if run.get("variant") != "main" or not run["summary"].get("n"):
            continue
        lat = run["summary"]["latency"]
        L.append(f"| {run['scene']} | " + " | ".join(
            f"{f(lat.get(k, {}).get('median_ms'), '{:.0f}')} / {f(lat.get(k, {}).get('p90_ms'), '{:.0f}')}"
            for k in keys) + " |")
    L += ["", "(wall = wall-clock of the whole localize() call, cpu = process CPU time of it, both threads.)", ""]

    # Photometric split
    L += ["## Clean vs photometric queries (final, valid only)", "",
          "| scene | clean n | clean med TE GSD | clean 5GSD/1° | photo n | photo med TE GSD | photo 5GSD/1° |",
          "|---|---|---|---|---|---|---|"]
    for run in doc["runs"].values():
        if run.get("variant") != "main" or not run["summary"].get("n"):
            continue
        s = run["summary"]
        a, b = s["final_clean"], s["final_photometric"]
        L.append(f"| {run['scene']} | {a.get('total', 0)} | {f(a.get('median_te_gsd'))} | "
                 f"{pc(a.get('recall', {}).get('5gsd_1deg'))} | {b.get('total', 0)} | {f(b.get('median_te_gsd'))} | "
                 f"{pc(b.get('recall', {}).get('5gsd_1deg'))} |")
    L.append("")

    # Ablations
    abl = [(k, r) for k, r in doc["runs"].items() if r.get("variant") != "main" and r["scene"] == ABLATION_SCENE]
    if abl:
        L += [f"## Ablations ({ABLATION_SCENE}; all rows on the same queries)", "",
              "| variant | queries | valid / unrel / failed | VBW | sparse med TE GSD | sparse 5GSD/1° | "
              "final med TE GSD | "
              "final med AE ° | final 5GSD/1° | final 1GSD/0.2° | total ms p50 |", "|" + "---|" * 11]
        order = ["cras_lgd_pmm_dense3", "landmarks_random", "detector_xfeat", "matcher_mnn"] + \
                [f"dense_iterations_{k}" for k in range(6)] + ["dense_from_gt"]
        main = doc["runs"].get(f"{ABLATION_SCENE}::main")
        rows = ([("cras_lgd_pmm_dense3 (main)", main)] if main else []) + \
               [(k.split("::")[1], r) for k, r in sorted(abl, key=lambda kr: order.index(kr[1]["variant"])
                                                          if kr[1]["variant"] in order else 99)]
        # every row on the same queries (the ablations may have fewer than the extended main run)
        common = None
        for _, run in rows:
            names = {r["name"] for r in run.get("records", [])}
            common = names if common is None else common & names
        for label, run in rows:
            recs = [r for r in run.get("records", []) if r["name"] in (common or set())]
            s = summarize(recs) if recs else run["summary"]
            if not s.get("n"):
                continue
            c, sp, fs = s["counts"], s["stages"]["sparse"], s["stages"]["final"]
            L.append(f"| {label} | {s['n']} | {c['valid']} / {c['unreliable']} / {c['failed']} | "
                     f"{c['valid_but_wrong']} | "
                     f"{f(sp.get('median_te_gsd'))} | {pc(sp['recall']['5gsd_1deg'])} | {f(fs.get('median_te_gsd'))} | "
                     f"{f(fs.get('median_ae_deg'), '{:.3f}')} | {pc(fs['recall']['5gsd_1deg'])} | "
                     f"{pc(fs['recall']['1gsd_0.2deg'])} | {f(s['latency']['total']['median_ms'], '{:.0f}')} |")
        L += ["", "dense_iterations_k rows come from one 5-iteration run without the photometric stage (the first k "
              "iterations + the gate on them: the dense stage alone; the main rows have the photometric stage); "
              "their latency drops the later iterations' time (CPU time scaled by the wall share). dense_from_gt is a "
              "diagnostic, not an ablation: the 3 dense iterations start at the ground-truth pose (its 'sparse' "
              "columns are then the ground truth, 0 error); a dense stage without bias stays within noise of it.", ""]

    for key, title in (("timing_640", "640x480 end-to-end timing (map fitted at 320 px, 640 px grid forced)"),
                       ("timing_640_native", "640x480 end-to-end timing (map built at 640 px, defaults)")):
        t6 = doc.get(key)
        if not t6:
            continue
        L += [f"## {title}", "", t6["note"], "",
              "| queries | Gaussians in map | features | sparse | dense (3 it.) | total p50 / p90 | wall p50 | "
              "CPU p50 | "
              "final med TE GSD(640) | valid |", "|" + "---|" * 10]
        lat = t6["summary"]["latency"]
        s = t6["summary"]
        L.append(f"| {s['n']} | {t6['num_gaussians']} | {f(lat['features']['median_ms'], '{:.0f}')} | "
                 f"{f(lat['sparse']['median_ms'], '{:.0f}')} | {f(lat['dense']['median_ms'], '{:.0f}')} | "
                 f"{f(lat['total']['median_ms'], '{:.0f}')} / {f(lat['total']['p90_ms'], '{:.0f}')} | "
                 f"{f(lat['wall']['median_ms'], '{:.0f}')} | {f(lat['cpu']['median_ms'], '{:.0f}')} | "
                 f"{f(s['stages']['final'].get('median_te_gsd'))} | {s['counts']['valid']} |")
        L.append("")

    L += ["## Build and generation times (s, wall)", "", "| item | s |", "|---|---|"]
    for k, v in doc.get("build_times", {}).items():
        L.append(f"| {k} | {v} |")
    L += ["", f"Wall time of the invocation that wrote this file: {doc.get('elapsed_s', 0):.0f} s.", ""]
    if doc.get("errors"):
        L += ["## Errors", ""] + [f"- {k}: {v}" for k, v in doc["errors"].items()] + [""]
    return "\n".join(L)


def family_targets(doc: dict) -> list[dict]:
    """The targets of the families (issue 13): acceptance, accuracy per kind of map, no valid-but-wrong, dense
    alone halves the sparse error, and a final stage that never ends valid and worse than its start."""
    runs = {r["summary"].get("family") or r["scene"].rsplit("_", 1)[-1]: r for r in doc["runs"].values()
            if r.get("variant") == "family" and r["summary"].get("n")}
    if not runs:
        return []
    out = []

    def row(target, fams, measure, pred):
        fams = [k for k in fams if k in runs]
        if not fams:
            return
        ok = [pred(runs[k]["summary"]) for k in fams]
        out.append({"target": target, "measured": ", ".join(f"{k} {measure(runs[k]['summary'])}" for k in fams),
                    "met": f"{sum(ok)}/{len(ok)} families" + (" — met" if all(ok) else " — NOT met")})

    fin = lambda s: s["stages"]["final"]  # noqa: E731
    row("final stage accepted on ≥ 90 % of queries", list(runs), lambda s: pc(s["final_stage"]["accepted_share"]),
        lambda s: (s["final_stage"]["accepted_share"] or 0) >= 0.9)
    row("fine map: median ≤ 0.3 GSD", ["fine", "appearance", "offset"], lambda s: f(fin(s).get("median_te_gsd")),
        lambda s: (fin(s).get("median_te_gsd") or 1e9) <= 0.3)
    row("fine map: median ≤ 0.05°", ["fine", "appearance", "offset"],
        lambda s: f(fin(s).get("median_ae_deg"), "{:.3f}"), lambda s: (fin(s).get("median_ae_deg") or 1e9) <= 0.05)
    coarse = ["coarse2", "coarse4", "trained"]
    row("coarse / trained maps: median ≤ 1 GSD", coarse, lambda s: f(fin(s).get("median_te_gsd")),
        lambda s: (fin(s).get("median_te_gsd") or 1e9) <= 1.0)
    row("coarse / trained maps: median ≤ 0.1°", coarse, lambda s: f(fin(s).get("median_ae_deg"), "{:.3f}"),
        lambda s: (fin(s).get("median_ae_deg") or 1e9) <= 0.1)
    row("coarse / trained maps: recall (5 GSD, 1°) ≥ 98 %", coarse, lambda s: pc(fin(s)["recall"]["5gsd_1deg"]),
        lambda s: fin(s)["recall"]["5gsd_1deg"] >= 0.98)
    row("zero valid-but-wrong", list(runs), lambda s: str(s["counts"]["valid_but_wrong"]),
        lambda s: s["counts"]["valid_but_wrong"] == 0)
    row("dense alone ≤ 0.5 × sparse median TE", [k for k in runs if k != "offset"],
        lambda s: f(s.get("dense_alone_over_sparse_te")),
        lambda s: s.get("dense_alone_over_sparse_te") is not None and s["dense_alone_over_sparse_te"] <= 0.5)
    row("offset prior: never valid and worse than the start", ["offset"],
        lambda s: f"{s['final_stage']['valid_worse_than_sparse_pose']} of {s['n']}",
        lambda s: s["final_stage"]["valid_worse_than_sparse_pose"] == 0)
    return out


def targets(doc: dict) -> list[dict]:
    mains = [r for r in doc["runs"].values() if r.get("variant") == "main" and r["summary"].get("n")]
    out = family_targets(doc)
    if not mains:
        return out

    def per(fn):
        return ", ".join(f"{r['scene']} {fn(r['summary'])}" for r in mains)

    def allok(pred):
        ok = [pred(r["summary"]) for r in mains]
        return f"{sum(ok)}/{len(ok)} scenes" + (" — met" if all(ok) else " — NOT met")

    te = lambda s: s["stages"]["final"].get("median_te_gsd")  # noqa: E731
    ae = lambda s: s["stages"]["final"].get("median_ae_deg")  # noqa: E731
    out.append({"target": "final median TE ≤ 0.5 GSD", "measured": per(lambda s: f(te(s))),
                "met": allok(lambda s: te(s) is not None and te(s) <= 0.5)})
    out.append({"target": "final median AE ≤ 0.05°", "measured": per(lambda s: f(ae(s), "{:.3f}")),
                "met": allok(lambda s: ae(s) is not None and ae(s) <= 0.05)})
    rec = lambda s: s["stages"]["final"]["recall"]["5gsd_1deg"]  # noqa: E731
    out.append({"target": "recall (5 GSD, 1°) ≥ 98 %", "measured": per(lambda s: pc(rec(s))),
                "met": allok(lambda s: rec(s) >= 0.98)})
    vbw = lambda s: s["counts"]["valid_but_wrong"]  # noqa: E731
    out.append({"target": "zero valid-but-wrong", "measured": per(lambda s: str(vbw(s))),
                "met": allok(lambda s: vbw(s) == 0)})
    ratio = lambda s: s["dense_over_sparse_te"]  # noqa: E731
    out.append({"target": "dense halves the sparse median TE (ratio ≤ 0.5)", "measured": per(lambda s: f(ratio(s))),
                "met": allok(lambda s: ratio(s) is not None and ratio(s) <= 0.5)})
    for key, what in (("timing_640", "map fitted at 320 px, 640 px grid"),
                      ("timing_640_native", "map built at 640 px")):
        t6 = doc.get(key)
        if not t6:
            continue
        tot = t6["summary"]["latency"]["total"]["median_ms"]
        cpu = t6["summary"]["latency"]["cpu"]["median_ms"]
        measured = (f"median {tot:.0f} ms wall (CPU {cpu:.0f} ms), {t6['num_gaussians']} Gaussians, "
                    f"{t6['summary']['n']} queries")
        # METHOD.md's ≤ 1 s (a GPU figure) and the CPU target of the tracking issue (≤ 3 s on this 2-core CPU)
        out.append({"target": f"end-to-end ≤ 1 s per 640×480 query (~200k Gaussians; {what})", "measured": measured,
                    "met": "met" if tot <= 1000 else "NOT met"})
        out.append({"target": f"end-to-end ≤ 3 s per 640×480 query on this CPU ({what})", "measured": measured,
                    "met": "met" if tot <= 3000 else "NOT met"})
    t3 = [r["summary"]["latency"]["total"]["median_ms"] for r in mains]
    out.append({"target": "(info) end-to-end at 320×240", "measured": f"median of scene medians {np.median(t3):.0f} ms",
                "met": "–"})
    return out


# ------------------------------------------------------------------------------------------------ main
def machine_info() -> dict:
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines()
        model = [ln.split(":", 1)[1].strip() for ln in lscpu if ln.startswith("Model name")][0]
    except Exception:  # noqa: BLE001
        model = platform.processor() or "unknown"
    return {"cpu_model": model, "nproc": os.cpu_count(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
            "python": platform.python_version(), "load_start": " / ".join(f"{v:.2f}" for v in os.getloadavg())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/hi2gsloc_bench"))
    ap.add_argument("--queries", type=int, default=12, help="queries per scene in the first pass over all 12 scenes")
    ap.add_argument("--extend-to", type=int, default=50,
                    help="then re-run scenes with this many queries while time is left")
    ap.add_argument("--ablation-queries", type=int, default=20)
    ap.add_argument("--timing-640", type=int, default=5, help="640x480 queries to time (0: skip)")
    ap.add_argument("--deadline", default=None, help="UTC HH:MM after which no new step starts")
    ap.add_argument("--scenes", default=None, help="comma-separated scene names (default: all)")
    ap.add_argument("--no-ablations", action="store_true")
    ap.add_argument("--families", default=None,
                    help=f"comma-separated families of maps we did not make ({','.join(FAMILIES)}, or 'all') on "
                         f"{FAMILY_BASE}; given, only the families run (no scene matrix, no ablations)")
    ap.add_argument("--family-queries", type=int, default=30,
                    help="queries per family (8 for a quick look; the scenes have 30 either way)")
    ap.add_argument("--out", type=Path, default=None,
                    help="result files without suffix (default benchmarks/results/localizer, with --families "
                         "benchmarks/results/localizer_families)")
    ap.add_argument("--merge-previous", action="store_true",
                    help="keep start time, command and build times of the existing --out JSON (re-render from caches)")
    ap.add_argument("--tag", default="", help="suffix of the per-query result caches (e.g. one per localizer version)")
    ap.add_argument("--cached-only", action="store_true", help="localize nothing: report the cached per-query results")
    ap.add_argument("--merge-build-times", nargs="*", help="other result JSONs whose build times to add")
    ap.add_argument("--diagnose", type=int, default=0, metavar="N",
                    help="only print, for N queries of the cached ablation scene, the feature alignment at the "
                         "ground-truth pose (best integer shift of the rendered feature map and of the RGB render)")
    a = ap.parse_args(argv)
    if a.out is None:
        a.out = REPO / "benchmarks" / "results" / ("localizer_families" if a.families else "localizer")
    if a.diagnose:
        return diagnose(a.work, a.diagnose)
    t_start = time.perf_counter()
    now = dt.datetime.now(dt.timezone.utc)
    deadline = None
    if a.deadline:
        hh, mm = (int(v) for v in a.deadline.split(":"))
        deadline = now.replace(hour=hh, minute=mm, second=0, microsecond=0)
        if deadline < now:
            deadline += dt.timedelta(days=1)

    def time_left() -> bool:
        return deadline is None or dt.datetime.now(dt.timezone.utc) < deadline

    a.work.mkdir(parents=True, exist_ok=True)
    runs_dir = a.work / "runs"
    runs_dir.mkdir(exist_ok=True)
    doc = {"started_utc": now.strftime("%Y-%m-%d %H:%M"),
           "command": "cd /work/main && " + " ".join(shlex.quote(x) for x in [
               ".venv/bin/python", "benchmarks/bench_localizer.py", *(argv if argv is not None else sys.argv[1:])]),
           "machine": machine_info(),
           "localizer_sha256": __import__("hashlib").sha256(b"".join(
               f.read_bytes() for f in sorted((REPO / "hi2gsloc_ros" / "localize").glob("*.py")))).hexdigest(),
           "sizes": (f"images {WIDTH}x{HEIGHT} (fx = 0.8·W = {0.8 * WIDTH:g} px, centred principal point), "
                     f"fine grid 320 px (the map's), {NUM_TRAIN} training views per map (lawnmower), "
                     f"area side {AREA_PER_ALTITUDE:g}× altitude (200 m at 80 m, 375 m at 150 m; orthomosaics: "
                     f"longer side), ~{TARGET_GAUSSIANS // 1000}k Gaussians per scene, {BUILD['num_landmarks']} "
                     f"C.R-A.S landmarks, L-G.D {BUILD['detector_iterations']} iterations, seed {SEED}; queries "
                     "between the survey lines at the survey altitude/tilt (±5 % altitude, ±8° yaw jitter), 2×2 "
                     "supersampled ray casts; odd-numbered queries photometric. Localizer: LocalizerConfig() defaults "
                     "(3 dense iterations, PMM, L-G.D, gate 20°), no pose prior. Where the generator cannot place 16 "
                     "views over >= 90 % real orthomosaic imagery (Seneca at 30° tilt) the scene is made with "
                     "min_opaque 0.75."),
           "runs": {}, "build_times": {}, "skipped": {}, "errors": {}}
    out_json, out_md = a.out.with_suffix(".json"), a.out.with_suffix(".md")
    if a.merge_previous and out_json.is_file():
        # A re-render from the caches: keep what only the earlier invocation knew (when it started, how long the
        # scenes and maps took to build, its command and load).
        prev = json.loads(out_json.read_text())
        doc["build_times"] = dict(prev.get("build_times", {}))
        doc["started_utc"] = prev.get("started_utc", doc["started_utc"])
        doc["command"] = prev.get("command", "") + " ; then " + doc["command"]
        doc["machine"]["load_start"] = prev.get("machine", {}).get("load_start", doc["machine"]["load_start"])
    for extra in a.merge_build_times or []:
        if Path(extra).is_file():
            doc["build_times"].update(json.loads(Path(extra).read_text()).get("build_times", {}))

    def save():
        doc["updated_utc"] = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M")
        doc["machine"]["load_now"] = " / ".join(f"{v:.2f}" for v in os.getloadavg())
        doc["elapsed_s"] = time.perf_counter() - t_start
        doc["targets"] = targets(doc)
        out_json.parent.mkdir(parents=True, exist_ok=True)
        tmp = out_json.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=1, default=_json_default))
        os.replace(tmp, out_json)
        out_md.write_text(render_md(doc))

    specs = scene_specs()
    if a.scenes:
        want = set(a.scenes.split(","))
        specs = [s for s in specs if s["name"] in want]

    nq_gen = max(a.queries, a.extend_to, a.ablation_queries, a.timing_640)

    def do_run(spec, nq, variant, loc_cfg=None, sampling="cras", variants=None, from_gt=False, from_offset=False,
               scene_queries=None):
        """Localize nq of the scene's queries (evenly spaced over its nq_gen-query flight) with a config; each
        query's record is cached per (scene, variant), so a larger nq only localizes the queries not yet done."""
        cache = runs_dir / f"{spec['name']}__{variant}{a.tag}.json"
        recs = json.loads(cache.read_text()) if cache.is_file() else {}
        if a.cached_only and not recs:
            return
        n_gen = scene_queries or nq_gen
        info, t_gen = get_scene(a.work, spec, n_gen)
        if t_gen:
            doc["build_times"][f"scene {spec.get('scene', spec['name'])} ({n_gen} queries)"] = round(t_gen, 1)
            log(f"generated {spec['name']} in {t_gen:.0f} s ({info.num_gaussians} Gaussians)")
        idx = sorted(set(np.round(np.linspace(0, len(info.queries) - 1, min(nq, len(info.queries)))).astype(int)))
        names = [info.queries[i][0] for i in idx]
        vnames = list(variants) if variants else ["main"]
        todo = [i for i, n in zip(idx, names) if any(n not in recs.get(v, {}) for v in vnames)]
        if a.cached_only:  # re-render: report every query already localized, compute nothing
            names = [n for n in names if all(n in recs.get(v, {}) for v in vnames)]
            todo = []
            if not names:
                return
        if todo:
            map_dir, t_map, mt = get_map(a.work, spec, info, sampling)
            if t_map:
                doc["build_times"][f"map {map_dir.name}"] = round(t_map, 1)
                doc["build_times"][f"map {map_dir.name} stages"] = mt
                log(f"built map {map_dir.name} in {t_map:.0f} s")
            qs = query_images(a.work, spec, info, todo)
            loc = Localizer(MapStore(map_dir), loc_cfg or LocalizerConfig())
            t = time.perf_counter()
            new = run_queries(loc, qs, info.pinhole, info.gsd_m, variants, from_gt=from_gt, from_offset=from_offset)
            for v, rs in new.items():
                recs.setdefault(v, {}).update({r["name"]: r for r in rs})
            tmp = cache.with_suffix(".tmp")
            tmp.write_text(json.dumps(recs, default=_json_default))
            os.replace(tmp, cache)
            log(f"localized {len(todo)} queries of {spec['name']} [{variant}] in {time.perf_counter() - t:.0f} s")
        for v in vnames:
            rs = [recs[v][n] for n in names]
            key_variant = variant if v == "main" else v
            summary = summarize(rs)
            if spec.get("family"):
                summary["family"] = spec["family"]
            doc["runs"][f"{spec['name']}::{key_variant}"] = {
                "scene": spec["name"], "variant": key_variant, "queries": len(rs), "summary": summary,
                "records": rs}
        save()

    def guarded(label, fn, *args, **kw):
        try:
            fn(*args, **kw)
        except Exception as e:  # noqa: BLE001 - record and go on with the next scene
            doc["errors"][label] = f"{type(e).__name__}: {e}"
            log(f"ERROR {label}: {type(e).__name__}: {e}")
            traceback.print_exc()
            save()

    for s in specs:
        if s["skip"]:
            doc["skipped"][s["name"]] = s["skip"]
    live = [s for s in specs if not s["skip"]]

    if a.families:
        fams = FAMILIES if a.families == "all" else tuple(a.families.split(","))
        bad = [x for x in fams if x not in FAMILIES]
        if bad:
            ap.error(f"unknown families {bad}; known: {FAMILIES}")
        base = next((s for s in scene_specs() if s["name"] == FAMILY_BASE), None)
        if base is None or base["skip"]:
            ap.error(f"family base scene {FAMILY_BASE}: {base and base['skip']}")
        doc["family_note"] = (f"Families on {FAMILY_BASE} ({a.family_queries} of its 30 queries each): " + "; ".join(
            f"{k}: {v}" for k, v in FAMILY_NOTES.items() if k in fams))
        for fam in fams:
            if not time_left():
                break
            spec = family_spec(base, fam)
            guarded(f"family {fam}", do_run, spec, a.family_queries, "family", from_offset=fam == "offset",
                    scene_queries=max(30, a.family_queries))
            run = doc["runs"].get(f"{spec['name']}::family")
            if run is not None and fam in ("fine", "coarse2", "coarse4", "trained"):
                guarded(f"map bias {fam}", add_map_bias, run["summary"], a.work, spec)
                save()
        save()
        log(f"done in {time.perf_counter() - t_start:.0f} s; wrote {out_md} and {out_json}")
        print(out_md.read_text())
        return 0

    # 1. the ablation scene first: its ablations, among them the dense-iteration sweep (one run with 5 dense
    # iterations and no photometric stage -> k = 0..5 derived: the dense stage alone). Its main run (the default
    # pipeline, photometric stage included) comes with the other scenes below.
    abl = next((s for s in live if s["name"] == ABLATION_SCENE), None)
    if abl is not None and not a.no_ablations:
        nq = a.ablation_queries
        variants = {f"dense_iterations_{k}": k for k in range(6)}
        guarded(f"{ABLATION_SCENE} dense sweep", do_run, abl, nq, "dense_iterations_5",
                LocalizerConfig(dense=DenseConfig(num_iterations=5), photometric=PhotometricConfig(enabled=False)),
                variants=variants)
        if time_left():
            guarded("detector_xfeat", do_run, abl, nq, "detector_xfeat",
                    LocalizerConfig(sparse=SparseConfig(detector="xfeat")))
        if time_left():
            guarded("matcher_mnn", do_run, abl, nq, "matcher_mnn", LocalizerConfig(dense=DenseConfig(matcher="mnn")))
        if time_left():
            guarded("landmarks_random", do_run, abl, nq, "landmarks_random", LocalizerConfig(), sampling="random")
        if time_left():
            guarded("dense_from_gt", do_run, abl, nq, "dense_from_gt", LocalizerConfig(), from_gt=True)
    if a.timing_640 and abl is not None and time_left():
        guarded("timing_640", timing_640, a, abl, doc, save, nq_gen)

    # 2. the full matrix with a few queries
    for s in live:
        if not time_left():
            break
        guarded(s["name"], do_run, s, a.queries, "main")
    if a.timing_640 and abl is not None and a.no_ablations and time_left():
        guarded("timing_640", timing_640, a, abl, doc, save, nq_gen)

    # 3. more queries on as many scenes as fit
    if a.extend_to > max(a.queries, a.ablation_queries if abl else 0):
        for s in live:
            if not time_left():
                log("deadline reached: no more extension runs")
                break
            guarded(f"{s['name']} q{a.extend_to}", do_run, s, a.extend_to, "main")
    save()
    log(f"done in {time.perf_counter() - t_start:.0f} s; wrote {out_md} and {out_json}")
    print(out_md.read_text())
    return 0


def _record_timing(doc, key: str, cache: Path, store, note: str, run) -> None:
    """doc[key] = the timing records of ``run()`` (-> {variant: [records]}), read from ``cache`` when it is there."""
    if cache.is_file():
        recs = json.loads(cache.read_text())
    else:
        recs = run()
        cache.write_text(json.dumps(recs, default=_json_default))
    n_g = int(sum(c["num_gaussians"] for c in store.manifest["partition"]["cells"]))
    doc[key] = {"note": note, "num_gaussians": n_g, "summary": summarize(recs["main"]), "records": recs["main"]}
    log(f"{key}: total median {doc[key]['summary']['latency']['total']['median_ms']:.0f} ms")


def timing_640(a, spec, doc, save, nq_gen) -> None:
    """A handful of 640x480 queries (fx 512, the same field of view) against the ablation scene's map, localized
    on a 640 px fine grid (LocalizerConfig(features=FeaturesConfig(fine_long_edge=640))), and the user's case: the
    scene generated at 640x480 and its map built with the CLI's default 640 px grid, localized with the defaults.
    The latency of the <= 1 s (METHOD) and <= 3 s (this CPU) targets."""
    from hi2gsloc_ros.synthetic.render import render_view
    from hi2gsloc_ros.synthetic.scene import build_world

    info, _ = get_scene(a.work, spec, nq_gen)
    # the same query indices in both scenes (both are generated with nq_gen queries)
    idx = np.round(np.linspace(0, len(info.queries) - 1, a.timing_640)).astype(int)
    map_dir, _, _ = get_map(a.work, spec, info)
    store = MapStore(map_dir)

    def rerendered():
        world = build_world(info.config)
        cam = PinholeCamera(0.8 * T640_WIDTH, 0.8 * T640_WIDTH, T640_WIDTH / 2, T640_HEIGHT / 2, T640_WIDTH,
                            T640_HEIGHT)
        qs = [(name, render_view(world.terrain, world.texture, cam, T, supersample=2).rgb, T, False)
              for name, T, _ in [info.queries[i] for i in idx]]
        loc = Localizer(store, LocalizerConfig(features=FeaturesConfig(fine_long_edge=640)))
        return run_queries(loc, qs, cam, info.config.altitude / cam.fx)

    _record_timing(doc, "timing_640", a.work / "runs" / f"timing640_q{a.timing_640}{a.tag}.json", store,
                   f"{a.timing_640} queries of {spec['name']} re-rendered at 640x480 (fx 512), localized against its "
                   "map (built from 320x240 views) with LocalizerConfig(features=FeaturesConfig(fine_long_edge=640)): "
                   "features, matching and the dense renders all run at 640x480 / 640x480 fine grid. Accuracy here "
                   "is secondary (map features were fitted at 320 px); GSD(640) = altitude / 512.", rerendered)
    save()

    # The user's case: a map built with the CLI's default 640 px fine grid from 640x480 views, queried by a 640x480
    # camera with LocalizerConfig() defaults (the map's grid). Same area and Gaussian count, so the Gaussians are
    # ~2.9 query GSD apart (1.4 at 320 px).
    spec640 = dict(spec, name=f"{spec['name']}_640", width=T640_WIDTH, height=T640_HEIGHT,
                   build={"fine_long_edge": T640_WIDTH})
    info640, t_gen = get_scene(a.work, spec640, nq_gen)
    map640, t_build, _ = get_map(a.work, spec640, info640)
    if t_gen or t_build:
        doc.setdefault("build_times", {}).update({f"scene {spec640['name']}": round(t_gen, 1),
                                                  f"map {spec640['name']}": round(t_build, 1)})
    store640 = MapStore(map640)

    def native():
        qs = [(name, cv2.imread(str(info640.paths["query_images"] / f"{name}.png"))[:, :, ::-1].copy(), T, False)
              for name, T, _ in [info640.queries[i] for i in idx]]
        return run_queries(Localizer(store640, LocalizerConfig()), qs, info640.pinhole, info640.gsd_m)

    _record_timing(doc, "timing_640_native", a.work / "runs" / f"timing640native_q{a.timing_640}{a.tag}.json",
                   store640,
                   f"{a.timing_640} queries of {spec640['name']}: the scene generated at 640x480 (fx 512), its map "
                   "built from its 640x480 views with a 640 px fine grid (the CLI's default), localized with "
                   "LocalizerConfig() defaults; GSD(640) = altitude / 512. The same area and Gaussian count as the "
                   "320 px scene, so the map's Gaussians are ~2.9 query GSD apart.", native)
    save()


def diagnose(work: Path, n: int) -> int:
    """At the ground-truth pose, where do the rendered map and the query agree best? For an unbiased dense stage
    the best shift of the rendered fine feature map against the query's fine features is (0, 0) (and the RGB
    render's phase-correlation shift is ~0). Needs the cached ablation scene and map (run the benchmark first)."""
    from hi2gsloc_ros.render.rasterizer import render_cloud
    from hi2gsloc_ros.synthetic.scene import load_scene

    scenes = sorted((work / "scenes").glob(f"{ABLATION_SCENE}_q*"))
    if not scenes or not (work / "maps" / ABLATION_SCENE / "map.yaml").is_file():
        print(f"no cached {ABLATION_SCENE} scene/map under {work}: run the benchmark first")
        return 2
    info = load_scene(scenes[-1])
    store = MapStore(work / "maps" / ABLATION_SCENE)
    loc = Localizer(store, LocalizerConfig())
    cam = info.pinhole
    for qi in np.round(np.linspace(0, len(info.queries) - 1, n)).astype(int):
        name, T, _ = info.queries[qi]
        img = cv2.imread(str(info.paths["query_images"] / f"{name}.png"))[:, :, ::-1].copy()
        feats, _, _, _ = loc.extract(img, cam, T)  # at the true heading (canonical-heading maps)
        cf = feats.camera_fine
        with torch.inference_mode():
            rf, depth, alpha, _ = loc.render_view(cf, T)
            rf = rf / rf.norm(dim=0, keepdim=True).clamp_min(1e-12)
            m = 12
            res = sorted((((feats.fine * torch.roll(rf, shifts=(dy, dx), dims=(1, 2))).sum(0)[m:-m, m:-m].mean().item(),
                           dx, dy) for dy in range(-4, 5) for dx in range(-4, 5)), reverse=True)
            c0 = (feats.fine * rf).sum(0)[m:-m, m:-m].mean().item()
        out = render_cloud(store.gaussians_for_view(cf, T), cf, T)
        rgb = out.rgb.detach().cpu().numpy() if hasattr(out.rgb, "detach") else np.asarray(out.rgb)
        rgb = np.clip(rgb * 255 if rgb.max() <= 1.5 else rgb, 0, 255).astype(np.uint8)
        g = loc.extractor.fine_grid(cam.width, cam.height)
        q = cv2.resize(img, (g.resized_w, g.resized_h), interpolation=cv2.INTER_AREA)
        q = q[g.crop_y:g.crop_y + g.height_fine, g.crop_x:g.crop_x + g.width_fine]
        shift, _ = cv2.phaseCorrelate(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32),
                                      cv2.cvtColor(q, cv2.COLOR_RGB2GRAY).astype(np.float32))
        R = T[:3, :3].T
        yaw = math.degrees(math.atan2(R[1, 0], R[0, 0]))
        print(f"{name} (image x axis at yaw {yaw:+.0f}°): feature cosine at GT {c0:.4f}, best render shift "
              f"(dx, dy) = ({res[0][1]:+d}, {res[0][2]:+d}) px with cosine {res[0][0]:.4f}; RGB render vs query "
              f"phase-correlation shift ({shift[0]:+.2f}, {shift[1]:+.2f}) px", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
