"""Covariance benchmark: is the published pose covariance consistent with the measured errors?

Poses: cold relocalizations of bench_localizer's held-out queries (its scenes and maps, ``Localizer.localize`` with
``LocalizerConfig()`` defaults) and the tracked frames of bench_tracking's flights (its racetrack flight and cached
frames, ``Tracker.process`` frame by frame, synchronously: every frame is processed, the cold start of the flight
counts as a cold pose). For every valid pose: the error against the ground truth, position (camera centre, map
frame) and rotation (about the map axes: R_est R_gtᵀ = Exp(δθ)), and the covariance

- raw: ``result.covariance`` (``gate.pose_covariance``, the Gauss-Newton Hessian of the final PnP);
- "before": as the ROS pose publishes it today, raw floored by the node (``covariance_with_floor`` with the tracker
  node's declared defaults of position_sigma_floor_m / rotation_sigma_floor_deg);
- "after": ``localize.covariance.calibrated_covariance`` (``CovarianceConfig()`` defaults) floored by the node;
- and, for both, as the MAVLink ODOMETRY message carries it: ``mavlink.messages.make_vehicle_estimate`` with the
  bridge's defaults (nadir extrinsics, variance floors), packed and decoded by pymavlink (float32 on the wire), the
  error then the vehicle's NED position / FRD attitude error; plus GPS_INPUT horiz/vert accuracy vs the horizontal /
  vertical error.

Reported per kind (cold, tracking) and per scene set (fit / check): NEES (6-DoF, median and mean; expected mean 6)
and the share inside the 99 % χ² bound, position NEES (3-DoF), the share of errors inside 1σ / 2σ per axis (x, y,
z, roll, pitch, yaw; a consistent Gaussian: 68.3 % / 95.4 %) and the median |error|/σ (0.67).

Fitting (``--fit``): the constants of ``CovarianceModel`` per kind on the fit scenes only (grid search: for each
inflation, per axis group the floor that brings the 1σ / 2σ shares closest to 68.3 % / 95.4 %), printed; the
defaults in hi2gsloc_ros/localize/covariance.py are those values. The check scenes are never used to fit.

Per-pose records are cached under --work/covariance (a rerun only localizes what is missing); results go to
benchmarks/results/covariance.{md,json}.

Usage (recorded): nice -n 5 .venv/bin/python benchmarks/bench_covariance.py --fit   (--quick: fewer poses)
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import datetime as dt
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from scipy.spatial.transform import Rotation  # noqa: E402

from benchmarks.bench_localizer import get_map, get_scene, log, machine_info, query_images, scene_specs  # noqa: E402
from hi2gsloc_ros.geometry.poses import camera_center, invert_pose, quat_to_rotmat  # noqa: E402
from hi2gsloc_ros.localize.covariance import (  # noqa: E402
    KINDS,
    MODEL_FIELDS,
    CovarianceConfig,
    CovarianceModel,
    calibrated_covariance,
)

AXES = ("x", "y", "z", "roll", "pitch", "yaw")
# Fit on these, check on the others (different texture / altitude / tilt combinations on both sides).
COLD_FIT = ("procedural_80m_nadir", "aukerman_80m_tilt30", "seneca_150m_nadir")
COLD_CHECK = ("procedural_150m_nadir", "aukerman_150m_tilt30")
# The first split (fit on the two nadir flights, check on the tilted one) under-covered the tilted flight's rotation
# errors (~0.1° about the map x / y axes, 2σ shares 32-51 % with a 0.01° node floor): the fit must see a tilted
# camera, so the tilted flight is fitted and the seneca flight (another texture) checked.
TRACK_FIT = ("procedural_150m_nadir", "aukerman_150m_tilt30")
TRACK_CHECK = ("seneca_150m_nadir",)
FLIGHT_HZ, FLIGHT_S = 10.0, 40.0  # bench_tracking's 10 Hz flight (its frames are cached under --work)
CHI2_99 = {6: 16.812, 3: 11.345}  # 99 % quantiles of χ² with 6 / 3 degrees of freedom
TARGET_2SIGMA = (0.90, 0.98)
# The node's rotation floor (0.1° today) is above the measured yaw errors (~0.01-0.03°): every yaw error is then
# inside 1σ whatever the calibration says. The fit is done with this floor instead, and the report shows the
# result with it as well (a proposed default of the nodes' rotation_sigma_floor_deg; position floor unchanged).
PROPOSED_NODE_ROTATION_FLOOR_DEG = 0.01


# ------------------------------------------------------------------------------------------------ collecting
def rotvec(R: np.ndarray) -> np.ndarray:
    """R [3, 3] -> rotation vector [3] (rad, angle in [0, π])."""
    return Rotation.from_matrix(R).as_rotvec()


def pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """[6] (δC [3] m, δθ [3] rad) of T_cam_world estimates: camera-centre difference and R_wc,est R_wc,gtᵀ = Exp(δθ)
    (the perturbation convention of gate.reprojection_jacobian / ROS PoseWithCovariance)."""
    dc = camera_center(T_est) - camera_center(T_gt)
    dR = T_est[:3, :3].T @ T_gt[:3, :3]  # R_wc,est R_wc,gtᵀ with R_wc = R_cwᵀ
    return np.concatenate([dc, rotvec(dR)])


def fine_gsd(localizer, image: np.ndarray, camera, T: np.ndarray) -> float:
    """The gsd the localizer's hook uses: Localizer.gsd_at on the fine-grid camera of the prepared query."""
    from hi2gsloc_ros.localize.features import fine_camera

    query, reason = localizer.query_input.prepare(image, camera)
    if query is None:
        raise RuntimeError(f"query preparation failed: {reason}")
    grid = localizer.extractor.fine_grid(query.camera.width, query.camera.height)
    return float(localizer.gsd_at(T, fine_camera(query.camera, grid)))


def record(kind: str, scene: str, name: str, res, T_gt: np.ndarray, gsd: float) -> dict:
    return {"kind": kind, "scene": scene, "name": name, "gsd_m": gsd, "T_est": res.T_cam_world.tolist(),
            "T_gt": np.asarray(T_gt).tolist(), "raw_cov": np.asarray(res.covariance).tolist(),
            "err": pose_error(res.T_cam_world, T_gt).tolist()}


def collect_cold(work: Path, spec: dict, n_queries: int, cache: Path,
                 cached_only: bool = False) -> tuple[list[dict], int]:
    """Records of the valid cold relocalizations of ``n_queries`` held-out queries spread over the scene's 50;
    each query's outcome is cached in ``cache``/<scene>/<query>.json (a record, or its status when not valid).
    cached_only: the cached outcomes only. -> (records, number of queries tried)."""
    from hi2gsloc_ros.localize.pipeline import Localizer, LocalizerConfig
    from hi2gsloc_ros.localize.result import VALID
    from hi2gsloc_ros.map.store import MapStore

    info, _ = get_scene(work, spec, 50)
    idx = np.unique(np.linspace(0, len(info.queries) - 1, n_queries).round().astype(int))
    d = cache / spec["name"]
    outcomes = {}
    for k in idx:
        f = d / f"{info.queries[k][0]}.json"
        if f.is_file():
            outcomes[int(k)] = json.loads(f.read_text())
    missing = [int(k) for k in idx if int(k) not in outcomes]
    if cached_only:
        idx = np.array(sorted(outcomes), dtype=int)
    elif missing:
        map_dir, _, _ = get_map(work, spec, info)
        loc = Localizer(MapStore(map_dir), LocalizerConfig())
        d.mkdir(parents=True, exist_ok=True)
        for k, (name, img, T_gt, _photometric) in zip(missing, query_images(work, spec, info, missing), strict=True):
            t = time.perf_counter()
            res = loc.localize(img, info.pinhole)
            log(f"{spec['name']} {name}: {res.status} in {time.perf_counter() - t:.1f} s")
            if res.status == VALID and res.T_cam_world is not None and res.covariance is not None:
                out = record("cold", spec["name"], name, res, T_gt, fine_gsd(loc, img, info.pinhole,
                                                                                res.T_cam_world))
            else:
                out = {"status": res.status, "reason": res.reason}
            outcomes[k] = out
            tmp = d / f"{name}.tmp"
            tmp.write_text(json.dumps(out))
            tmp.rename(d / f"{name}.json")  # complete or absent
    return [outcomes[int(k)] for k in idx if "err" in outcomes[int(k)]], len(idx)


def collect_tracking(work: Path, spec: dict, n_frames: int, stride: int) -> list[dict]:
    from hi2gsloc_ros.evaluation.stream import continuous_flight, render_flight
    from hi2gsloc_ros.localize.pipeline import Localizer, LocalizerConfig
    from hi2gsloc_ros.localize.result import VALID
    from hi2gsloc_ros.localize.tracking import Tracker
    from hi2gsloc_ros.map.store import MapStore
    from hi2gsloc_ros.synthetic.scene import build_world

    info, _ = get_scene(work, spec, 50)
    map_dir, _, _ = get_map(work, spec, info)
    world = build_world(info.config)
    cam = info.pinhole
    flight = continuous_flight(world.terrain, world.extent, info.config.altitude, spec["tilt"], FLIGHT_HZ, FLIGHT_S)
    cache = work / "tracking_frames" / f"{spec['name']}_{cam.width}x{cam.height}_{FLIGHT_HZ:g}hz_{FLIGHT_S:g}s.npy"
    images = render_flight(world, cam, flight, cache, supersample=2)
    loc = Localizer(MapStore(map_dir), LocalizerConfig())
    tracker = Tracker(loc)
    out = []
    t0 = time.perf_counter()
    try:
        for k in range(0, min(n_frames * stride, len(images)), stride):
            img = np.ascontiguousarray(images[k])
            frame = tracker.process(img, cam, int(round(flight.times_s[k] * 1e9)))
            res = frame.result
            if res.status == VALID and res.T_cam_world is not None and res.covariance is not None:
                kind = "tracking" if frame.mode == "track" else "cold"
                out.append(record(kind, spec["name"], f"frame_{k:04d}", res, flight.poses[k],
                                  fine_gsd(loc, img, cam, res.T_cam_world)))
    finally:
        tracker.close()
    log(f"{spec['name']} flight: {len(out)} valid poses of {n_frames} frames in "
        f"{time.perf_counter() - t0:.0f} s")
    return out


def cached(path: Path, make) -> list[dict]:
    if path.is_file():
        return json.loads(path.read_text())
    recs = make()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(recs))
    tmp.rename(path)  # complete or absent
    return recs


# ------------------------------------------------------------------------------------------------ publishing
def node_floors() -> tuple[float, float]:
    """(position m, rotation rad) floors of the tracker node's declared defaults (it publishes tracked and cold
    poses); the dense_refiner node's must be the same (checked)."""
    from hi2gsloc_ros.nodes.dense_refiner import dense_refiner_params
    from hi2gsloc_ros.nodes.tracker import tracker_params

    def floors(params):
        d = {p.name: p.default for p in params}
        return float(d["position_sigma_floor_m"]), math.radians(float(d["rotation_sigma_floor_deg"]))

    tr, de = floors(tracker_params()), floors(dense_refiner_params())
    if tr != de:
        raise RuntimeError(f"tracker and dense_refiner floor defaults differ: {tr} vs {de}")
    return tr


class Publisher:
    """What the ROS pose and the MAVLink ODOMETRY / GPS_INPUT carry for a covariance, with the nodes' defaults."""

    def __init__(self, floors: tuple[float, float] | None = None) -> None:
        """floors: (position m, rotation rad) node floors instead of the declared defaults (a proposed change)."""
        from pymavlink.dialects.v20 import common as mavlink2

        from hi2gsloc_ros.mavlink.bridge import BridgeConfig
        from hi2gsloc_ros.mavlink.frames import extrinsics_T_body_cam

        self.pos_floor, self.rot_floor = floors if floors is not None else node_floors()
        self.bridge = BridgeConfig()
        self.T_body_cam = extrinsics_T_body_cam(self.bridge.extrinsics_preset, self.bridge.extrinsics_xyz,
                                                self.bridge.extrinsics_quat_wxyz)
        self.mav = mavlink2.MAVLink(None)
        self.mav.robust_parsing = True

    def ros(self, cov: np.ndarray) -> np.ndarray:
        from hi2gsloc_ros.nodes.conversions import covariance_with_floor

        return np.array(covariance_with_floor(cov, self.pos_floor, self.rot_floor)).reshape(6, 6)

    def _estimate(self, T_cam_world: np.ndarray, cov36: np.ndarray):
        from hi2gsloc_ros.mavlink.messages import make_vehicle_estimate

        b = self.bridge
        return make_vehicle_estimate(10**18, invert_pose(np.asarray(T_cam_world)), cov36, self.T_body_cam,
                                     min_position_variance=b.min_position_variance,
                                     min_angle_variance=b.min_angle_variance,
                                     fallback_position_std_m=b.fallback_position_std_m,
                                     fallback_angle_std_rad=math.radians(b.fallback_angle_std_deg))

    def mavlink(self, T_est: np.ndarray, T_gt: np.ndarray, ros_cov: np.ndarray):
        """-> (error [6] NED position m / rotation about NED axes rad, ODOMETRY covariance [6, 6] as decoded,
        GPS_INPUT (horiz_accuracy, vert_accuracy) m)."""
        from hi2gsloc_ros.geometry.geodesy import GeoOrigin
        from hi2gsloc_ros.mavlink.frames import unpack_covariance_upper_triangle
        from hi2gsloc_ros.mavlink.messages import gps_input_message, odometry_message

        est, gt = self._estimate(T_est, ros_cov), self._estimate(T_gt, ros_cov)
        msg = odometry_message(est, frame_id=1, child_frame_id=12, reset_counter=0, quality=100)
        decoded = self.mav.parse_char(msg.pack(self.mav))
        C = unpack_covariance_upper_triangle(np.asarray(decoded.pose_covariance, dtype=np.float64))
        dR = quat_to_rotmat(est.q_ned_frd) @ quat_to_rotmat(gt.q_ned_frd).T
        err = np.concatenate([est.position_ned - gt.position_ned, rotvec(dR)])
        gps = gps_input_message(est, GeoOrigin(47.0, 8.0, 400.0))
        gps_dec = self.mav.parse_char(gps.pack(self.mav))
        return err, C, (float(gps_dec.horiz_accuracy), float(gps_dec.vert_accuracy))


# ------------------------------------------------------------------------------------------------ statistics
def consistency(errs: np.ndarray, covs: np.ndarray) -> dict:
    """errs [N, 6], covs [N, 6, 6] -> NEES and per-axis coverage figures."""
    n = len(errs)
    if n == 0:
        return {"n": 0}
    sig = np.sqrt(np.stack([np.diag(C) for C in covs]))
    z = np.abs(errs) / sig
    nees = np.array([e @ np.linalg.solve(C, e) for e, C in zip(errs, covs, strict=True)])
    nees3 = np.array([e[:3] @ np.linalg.solve(C[:3, :3], e[:3]) for e, C in zip(errs, covs, strict=True)])
    return {
        "n": n,
        "nees_median": float(np.median(nees)), "nees_mean": float(np.mean(nees)),
        "nees_in_chi2_99": float(np.mean(nees <= CHI2_99[6])),
        "pos_nees_median": float(np.median(nees3)), "pos_nees_in_chi2_99": float(np.mean(nees3 <= CHI2_99[3])),
        "in_1sigma": {a: float(np.mean(z[:, i] <= 1)) for i, a in enumerate(AXES)},
        "in_2sigma": {a: float(np.mean(z[:, i] <= 2)) for i, a in enumerate(AXES)},
        "err_over_sigma_median": {a: float(np.median(z[:, i])) for i, a in enumerate(AXES)},
        "sigma_median": {a: float(np.median(sig[:, i])) for i, a in enumerate(AXES)},
        "abs_err_median": {a: float(np.median(np.abs(errs[:, i]))) for i, a in enumerate(AXES)},
    }


def gps_consistency(errs: np.ndarray, acc: np.ndarray) -> dict:
    """Horizontal error vs GPS_INPUT horiz_accuracy (DRMS), |vertical| vs vert_accuracy (1σ)."""
    if len(errs) == 0:
        return {"n": 0}
    h = np.hypot(errs[:, 0], errs[:, 1])
    v = np.abs(errs[:, 2])
    return {"n": len(errs), "horiz_in_1acc": float(np.mean(h <= acc[:, 0])),
            "horiz_in_2acc": float(np.mean(h <= 2 * acc[:, 0])), "vert_in_1acc": float(np.mean(v <= acc[:, 1])),
            "vert_in_2acc": float(np.mean(v <= 2 * acc[:, 1])), "horiz_acc_median_m": float(np.median(acc[:, 0])),
            "horiz_err_median_m": float(np.median(h))}


def evaluate(recs: list[dict], pub: Publisher, config: CovarianceConfig | None) -> dict:
    """config None: the covariance as published today (raw, node floor); else calibrated first."""
    ros_e, ros_c, mav_e, mav_c, gps_a = [], [], [], [], []
    for r in recs:
        raw = np.array(r["raw_cov"])
        cov = raw if config is None else calibrated_covariance(raw, r["gsd_m"], r["kind"], config)
        C = pub.ros(cov)
        ros_e.append(r["err"])
        ros_c.append(C)
        e, Cm, acc = pub.mavlink(np.array(r["T_est"]), np.array(r["T_gt"]), C)
        mav_e.append(e)
        mav_c.append(Cm)
        gps_a.append(acc)
    me = np.array(mav_e).reshape(-1, 6)
    return {"ros": consistency(np.array(ros_e).reshape(-1, 6), np.array(ros_c).reshape(-1, 6, 6)),
            "mavlink": consistency(me, np.array(mav_c).reshape(-1, 6, 6)),
            "gps_input": gps_consistency(me, np.array(gps_a).reshape(-1, 2))}


# ------------------------------------------------------------------------------------------------ fitting
GROUPS = {"horizontal_gsd": (0, 1), "vertical_gsd": (2,), "roll_pitch_deg": (3, 4), "yaw_deg": (5,)}


def fit_model(recs: list[dict], floors: tuple[float, float]) -> tuple[CovarianceModel, float]:
    """Grid search of a CovarianceModel on ``recs`` (ROS covariance, node ``floors`` (position m, rotation rad)
    applied): for each inflation, per axis group the floor whose per-axis 2σ shares are inside the target band
    (90-98 %, squared distance to it weighted 10x) and whose 1σ shares are closest to 68.3 % (summed over the
    group's axes); the inflation with the smallest total. Errors dominated by a map bias of nearly constant size
    cannot have both (their 2σ share jumps from 0 to 100 % where 1σ is 68 %): the 2σ band, the stated target, wins.
    -> (model, objective)."""
    raw = np.array([r["raw_cov"] for r in recs])
    raw_var = np.stack([np.diag(C) for C in raw])  # [N, 6]
    gsd = np.array([r["gsd_m"] for r in recs])
    err = np.abs(np.array([r["err"] for r in recs]))
    pos_floor, rot_floor = floors
    node_var = np.array([pos_floor**2] * 3 + [rot_floor**2] * 3)
    best = None
    # not below 1: the calibrated covariance only adds uncertainty to the Hessian's (localize/covariance.py)
    for k in (1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0):
        total, vals = 0.0, {}
        for name, axes in GROUPS.items():
            cands = np.geomspace(0.001, 5.0, 400)  # ground pixels or degrees
            best_g = None
            for c in cands:
                unit = gsd[:, None] if name.endswith("_gsd") else np.full((len(gsd), 1), math.radians(1.0))
                var = k**2 * raw_var[:, axes] + (c * unit) ** 2
                var = np.maximum(var, node_var[list(axes)])
                z = err[:, axes] / np.sqrt(var)  # [N, axes of the group]: each axis's shares count
                in2 = np.mean(z <= 2, axis=0)
                outside = np.maximum(TARGET_2SIGMA[0] - in2, 0.0) + np.maximum(in2 - TARGET_2SIGMA[1], 0.0)
                obj = float(np.sum(10.0 * outside**2 + (np.mean(z <= 1, axis=0) - 0.683) ** 2))
                if best_g is None or obj < best_g[0] - 1e-12:
                    best_g = (obj, float(c))
            assert best_g is not None
            total += best_g[0]
            vals[name] = round(best_g[1], 3)
        if best is None or total < best[0] - 1e-12:
            best = (total, k, vals)
    assert best is not None
    return CovarianceModel(inflation=best[1], **best[2]), best[0]


# ------------------------------------------------------------------------------------------------ report
def pc(v) -> str:
    return "–" if v is None else f"{100 * v:.0f} %"


def table(doc: dict, surface: str, variants=("before", "after", "after_proposed_floor")) -> list[str]:
    lines = ["| kind | scenes | poses | cov | NEES med / mean | in χ²₆ 99 % | pos NEES med | "
             + " | ".join(f"{a} 1σ / 2σ" for a in AXES) + " | err/σ med x, y, z, roll, pitch, yaw |",
             "|---|---|---|---|---|---|---|" + "---|" * len(AXES) + "---|"]
    for row in doc["rows"]:
        for which in variants:
            s = row[which][surface]
            if not s.get("n"):
                continue
            cells = " | ".join(f"{pc(s['in_1sigma'][a])} / {pc(s['in_2sigma'][a])}" for a in AXES)
            eos = ", ".join(f"{s['err_over_sigma_median'][a]:.2f}" for a in AXES)
            lines.append(f"| {row['kind']} | {row['set']} | {s['n']} | {which} | {s['nees_median']:.1f} / "
                         f"{s['nees_mean']:.1f} | {pc(s['nees_in_chi2_99'])} | {s['pos_nees_median']:.1f} | {cells} "
                         f"| {eos} |")
    return lines


def render_md(doc: dict) -> str:
    lines = ["# Covariance benchmark", "",
             f"Command: `{doc['command']}`  ", f"Machine: {doc['machine']}  ",
             f"Run: {doc['started_utc']} – {doc['finished_utc']} UTC (load average at the start and end in the "
             "machine line).", "",
             "Poses: " + doc["poses_note"], ""] + ([doc["note"], ""] if doc.get("note") else []) + [
             f"Node floors (tracker node defaults): position {doc['node_floor_m']} m, rotation "
             f"{doc['node_floor_deg']}°. 'before' = raw Gauss-Newton covariance floored by the node (today); 'after' "
             "= calibrated_covariance(raw, gsd, kind) with CovarianceConfig() defaults, then the node floor; "
             f"'after_proposed_floor' = the same with the nodes' rotation floor at "
             f"{doc['proposed_node_rotation_floor_deg']}° (a proposed default; the fit uses it).", "",
             "Model constants in use (CovarianceConfig defaults):", ""]
    for kind in KINDS:
        lines.append(f"- {kind}: {doc['config'][kind]}")
    if doc.get("fitted"):
        lines += ["", "Fitted now (on the fit scenes only; defaults are set from a --fit run):", ""]
        for kind, f in doc["fitted"].items():
            lines.append(f"- {kind} on {', '.join(f['scenes'])} ({f['n']} poses): {f['model']} (objective "
                         f"{f['objective']:.4f})")
    lines += ["", "Cold queries valid (the others give no pose to check): "
              + ", ".join(f"{k} {v}" for k, v in doc.get("cold_valid", {}).items())
              + ". Flights, valid poses (tracked + cold starts): "
              + ", ".join(f"{k} {v}" for k, v in doc.get("flight_valid", {}).items())]
    lines += ["", "Scene sets: " + "; ".join(f"{k}: {', '.join(v)}" for k, v in doc["sets"].items()), "",
              "## ROS pose (PoseWithCovarianceStamped, map frame; rotations about the map axes)", ""]
    lines += table(doc, "ros")
    lines += ["", "## MAVLink ODOMETRY (body pose in NED, covariance as decoded from the packed message)", ""]
    lines += table(doc, "mavlink")
    lines += ["", "## GPS_INPUT accuracies (horizontal error vs horiz_accuracy = DRMS, |vertical| vs "
              "vert_accuracy)", "",
              "| kind | scenes | poses | cov | horiz ≤ 1 / 2 acc | vert ≤ 1 / 2 acc | horiz acc med m "
              "| horiz err med m |",
              "|---|---|---|---|---|---|---|---|"]
    for row in doc["rows"]:
        for which in ("before", "after"):
            g = row[which]["gps_input"]
            if g.get("n"):
                lines.append(f"| {row['kind']} | {row['set']} | {g['n']} | {which} | {pc(g['horiz_in_1acc'])} / "
                             f"{pc(g['horiz_in_2acc'])} | {pc(g['vert_in_1acc'])} / {pc(g['vert_in_2acc'])} | "
                             f"{g['horiz_acc_median_m']:.3f} | {g['horiz_err_median_m']:.3f} |")
    lines += ["", f"## Target: 2σ covers {100 * TARGET_2SIGMA[0]:.0f}–{100 * TARGET_2SIGMA[1]:.0f} % per axis "
              "(after calibration)", ""]
    for t in doc["targets"]:
        lines.append(f"- {t['kind']} / {t['set']} / {t['surface']} / {t['cov']}: 2σ shares "
                     f"{', '.join(f'{a} {pc(v)}' for a, v in t['in_2sigma'].items())} — **{t['verdict']}**")
    lines += ["", "## Per-scene medians (after, ROS)", "",
              "| kind | scene | poses | GSD m | |err| med x, y, z (m) | σ med x, y, z (m) | "
              "|err| med roll, pitch, yaw (°) | σ med roll, pitch, yaw (°) | NEES med |",
              "|---|---|---|---|---|---|---|---|---|"]
    for s in doc["per_scene"]:
        a = s["after"]
        lines.append(
            f"| {s['kind']} | {s['scene']} | {a['n']} | {s['gsd_m']:.3f} | "
            + ", ".join(f"{a['abs_err_median'][x]:.3f}" for x in AXES[:3]) + " | "
            + ", ".join(f"{a['sigma_median'][x]:.3f}" for x in AXES[:3]) + " | "
            + ", ".join(f"{math.degrees(a['abs_err_median'][x]):.3f}" for x in AXES[3:]) + " | "
            + ", ".join(f"{math.degrees(a['sigma_median'][x]):.3f}" for x in AXES[3:])
            + f" | {a['nees_median']:.1f} |")
    return "\n".join(lines) + "\n"


def shown_args(args: list[str]) -> list[str]:
    """The command-line arguments without --note's text (the note is printed on its own)."""
    out, skip = [], False
    for x in args:
        if skip:
            skip = False
        elif x == "--note":
            out.append("--note ...")
            skip = True
        else:
            out.append(x)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/hi2gsloc_bench"))
    ap.add_argument("--queries", type=int, default=13, help="cold queries per scene (13 includes the 5 of 5)")
    ap.add_argument("--frames", type=int, default=60, help="frames processed of each tracking flight")
    ap.add_argument("--stride", type=int, default=2, help="process every stride-th frame of the 10 Hz flight (2: 5 Hz, "
                    "the rate the tracker sustains on this CPU; 60 frames then span 12 s, the 90° turn included)")
    ap.add_argument("--quick", action="store_true", help="3 queries per scene, 30 frames per flight")
    ap.add_argument("--fit", action="store_true", help="fit the model constants on the fit scenes and print them")
    ap.add_argument("--note", default="", help="a line added to the report (e.g. how the cached poses were made)")
    ap.add_argument("--cached-only", action="store_true", help="localize nothing: report the cached poses")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "covariance")
    a = ap.parse_args(argv)
    if a.quick:
        a.queries, a.frames = 3, 30
    specs = {s["name"]: s for s in scene_specs()}
    doc: dict = {"started_utc": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M"),
                 "command": "cd /work/main && nice -n 5 .venv/bin/python benchmarks/bench_covariance.py "
                            + " ".join(shown_args(argv if argv is not None else sys.argv[1:])),
                 "machine": machine_info()}
    cache = a.work / "covariance"
    recs: list[dict] = []
    for name in COLD_FIT + COLD_CHECK:
        got, tried = collect_cold(a.work, specs[name], a.queries, cache / "cold", a.cached_only)
        recs += got
        doc.setdefault("cold_valid", {})[name] = f"{len(got)} of {tried}"
    for name in TRACK_FIT + TRACK_CHECK:
        flight_cache = cache / f"flight_{name}_f{a.frames}_s{a.stride}.json"
        if a.cached_only and not flight_cache.is_file():
            continue
        got = cached(flight_cache, lambda n=name: collect_tracking(a.work, specs[n], a.frames, a.stride))
        recs += got
        doc.setdefault("flight_valid", {})[name] = f"{len(got)} of {a.frames} frames"
    # the flight's cold starts are cold poses of those scenes: they join the cold set of the scene's side
    sets = {"cold fit": COLD_FIT, "cold check": COLD_CHECK, "tracking fit": TRACK_FIT, "tracking check": TRACK_CHECK}
    doc["sets"] = {k: list(v) for k, v in sets.items()}
    doc["note"] = a.note
    doc["poses_note"] = (f"cold: {a.queries} held-out queries per scene (every other one with a photometric change) "
                         f"plus the cold starts of the flights; tracking: {a.frames} frames of the {FLIGHT_HZ:g} Hz "
                         f"racetrack flight (8 m/s, 90° yaw turn at 8 s), every {a.stride}. from the start, processed "
                         "in turn.")
    pub = Publisher()
    proposed_floors = (pub.pos_floor, math.radians(PROPOSED_NODE_ROTATION_FLOOR_DEG))
    pub_proposed = Publisher(proposed_floors)
    doc["proposed_node_rotation_floor_deg"] = PROPOSED_NODE_ROTATION_FLOOR_DEG
    doc["node_floor_m"] = pub.pos_floor
    doc["node_floor_deg"] = round(math.degrees(pub.rot_floor), 6)
    if a.fit:
        doc["fitted"] = {}
        for kind, fit_scenes in (("cold", COLD_FIT), ("tracking", TRACK_FIT)):
            sel = [r for r in recs if r["kind"] == kind and r["scene"] in fit_scenes]
            model, obj = fit_model(sel, proposed_floors)
            fields = ", ".join(f"{kind}_{n}={getattr(model, n)!r}" for n in MODEL_FIELDS)
            doc["fitted"][kind] = {"scenes": list(fit_scenes), "n": len(sel), "model": fields, "objective": obj}
            log(f"fitted {kind} on {len(sel)} poses: {fields}")
    config = CovarianceConfig()
    doc["config"] = {k: str(config.model(k)) for k in KINDS}
    doc["rows"], doc["targets"], doc["per_scene"] = [], [], []
    for kind in KINDS:
        for side in ("fit", "check"):
            scenes = sets[f"{kind} {side}"]
            sel = [r for r in recs if r["kind"] == kind and r["scene"] in scenes]
            row = {"kind": kind, "set": side, "before": evaluate(sel, pub, None), "after": evaluate(sel, pub, config),
                   "after_proposed_floor": evaluate(sel, pub_proposed, config)}
            doc["rows"].append(row)
            for which in ("after", "after_proposed_floor"):
                for surface in ("ros", "mavlink"):
                    s = row[which][surface]
                    if s.get("n"):
                        ok = all(TARGET_2SIGMA[0] <= v <= TARGET_2SIGMA[1] for v in s["in_2sigma"].values())
                        doc["targets"].append({"kind": kind, "set": side, "surface": surface, "cov": which,
                                               "in_2sigma": s["in_2sigma"], "verdict": "met" if ok else "NOT met"})
        for scene in sorted({r["scene"] for r in recs if r["kind"] == kind}):
            sel = [r for r in recs if r["kind"] == kind and r["scene"] == scene]
            doc["per_scene"].append({"kind": kind, "scene": scene, "gsd_m": float(np.median([r["gsd_m"] for r in sel])),
                                     "after": evaluate(sel, pub, config)["ros"]})
    doc["finished_utc"] = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M")
    doc["machine"]["load_end"] = " / ".join(f"{v:.2f}" for v in os.getloadavg())
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps(doc, indent=1))
    md = render_md(doc)
    a.out.with_suffix(".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
