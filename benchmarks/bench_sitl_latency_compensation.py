"""Latency compensation against ArduPilot SITL (EKF3): how the covariance growth rate decides whether 1 s late
poses, carried to the send time with the vehicle's own LOCAL_POSITION_NED + ATTITUDE, keep EKF3 at our pose.

Set-up as test/mavlink/test_sitl_extnav.py (the harness test/mavlink/sitl.py, EXTNAV_PARAMS, the bridge as the
only position source, vehicle on the ground, pose held at ENU (-1, 2, 0) with sigma 0.3 m, 10 Hz, every pose
1 s after its capture). For each ``compensation_drift_mps`` the EKF is first settled at the pose without
compensation, then fed for ``--duration-s``; the horizontal error of LOCAL_POSITION_NED from the pose is reported
(median, p90, max over the run after the first 2 s) and whether SITL kept real time.

Usage: .venv/bin/python benchmarks/bench_sitl_latency_compensation.py [--drifts 0.1 0.3 1.0 3.0] [--duration-s 12]
Needs the SITL binary (ARDUPILOT_SITL or ../shared/sitl/arducopter). Writes
benchmarks/results/sitl_latency_compensation.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hi2gsloc_ros.mavlink.bridge import BridgeConfig, MavlinkBridge  # noqa: E402
from hi2gsloc_ros.mavlink.link import LinkConfig  # noqa: E402
from test.mavlink.sitl import EXTNAV_PARAMS, ArduPilotSitl, feed_poses, sitl_binary_or_skip_reason  # noqa: E402
from test.mavlink.test_sitl_extnav import (  # noqa: E402
    BASE,
    COVARIANCE,
    SITL_ORIGIN,
    T_NADIR,
    held,
    horizontal_error,
    settle_at_base,
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--drifts", type=float, nargs="+", default=[0.1, 0.3, 1.0, 3.0])
    ap.add_argument("--duration-s", type=float, default=12.0)
    ap.add_argument("--latency-s", type=float, default=1.0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "sitl_latency_compensation.md"))
    args = ap.parse_args()
    binary, reason = sitl_binary_or_skip_reason()
    if reason:
        print(reason, file=sys.stderr)
        return 2
    rows = []
    with ArduPilotSitl(binary) as sitl:
        sitl.set_params(EXTNAV_PARAMS)
        sitl.wait_statustext("EKF3 active", sitl.reboot(), 30.0)

        def bridge(**cfg):
            b = MavlinkBridge(BridgeConfig(profile="ardupilot", geo_origin=SITL_ORIGIN, **cfg),
                              LinkConfig(connection=sitl.bridge_url, system_id=1))
            b.start()
            sitl.wait_for(lambda: b.link.status().autopilot_alive, 5.0, "the SITL heartbeat on the bridge link")
            return b

        for drift in args.drifts:
            b = bridge()
            settle_at_base(sitl, b, 20.0)
            b.close()
            b = bridge(latency_compensation=True, compensation_drift_mps=drift)
            sitl.wait_for(lambda b=b: b.odometry.latest_age_s() is not None, 5.0, "LOCAL_POSITION_NED", poll=b.poll)
            start = time.monotonic()
            feed_poses(b, args.duration_s, held(), latency_s=args.latency_s, covariance=COVARIANCE,
                       T_body_cam=T_NADIR)
            errs = np.array([horizontal_error(m, BASE)
                             for _, m in sitl.messages("LOCAL_POSITION_NED", start + 2.0)])
            st = b.stats()
            b.close()
            sigma = float(np.sqrt(COVARIANCE[0, 0] + (drift * args.latency_s) ** 2))
            rows.append((drift, sigma, float(np.median(errs)), float(np.percentile(errs, 90)), float(errs.max()),
                         st.poses_propagated, st.poses_sent, sitl.sim_time_ratio(start) or float("nan")))
            print(f"drift {drift:g} m/s: error median {rows[-1][2]:.3f} p90 {rows[-1][3]:.3f} max {rows[-1][4]:.3f} m")
    lines = [
        "# Latency compensation against ArduPilot SITL (EKF3)",
        "",
        f"- date: {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC; machine: {platform.node()} "
        f"({os.cpu_count()} CPUs, shared with other jobs); SITL {binary}",
        f"- command: `.venv/bin/python benchmarks/bench_sitl_latency_compensation.py --drifts "
        f"{' '.join(f'{d:g}' for d in args.drifts)} --duration-s {args.duration_s:g}`",
        f"- every pose {args.latency_s:g} s late, 10 Hz, held at ENU (-1, 2, 0), sigma 0.3 m; EKF settled first;",
        "  errors = horizontal distance of LOCAL_POSITION_NED from the pose, after the first 2 s",
        "",
        "| drift (m/s) | position sigma sent (m) | error median (m) | p90 (m) | max (m) | propagated / sent | "
        "SITL clock / ours |",
        "|---|---|---|---|---|---|---|",
    ]
    for drift, sigma, med, p90, mx, prop, sent, ratio in rows:
        lines.append(f"| {drift:g} | {sigma:.2f} | {med:.3f} | {p90:.3f} | {mx:.3f} | {prop} / {sent} | {ratio:.3f} |")
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
