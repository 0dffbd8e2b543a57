"""ArduPilot SITL (EKF3) takes the bridge's GPS_INPUT from a geo-referenced map as its only GPS
(sitl.GPS_INPUT_PARAMS: GPS1_TYPE = 14 MAVLink, EK3_SRC1_POSXY/POSZ = GPS, external navigation off).

Its own GPS checks (EK3_GPS_CHECK, default) take about half a minute to pass on a fresh boot; the test waits for
"is using GPS" and then compares the fix and the EKF position with the pose we send.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from hi2gsloc_ros.geometry.geodesy import AMSL, GeoOrigin, enu_to_gps_input_lla
from hi2gsloc_ros.mavlink.bridge import BridgeConfig, MavlinkBridge
from hi2gsloc_ros.mavlink.frames import extrinsics_T_body_cam
from hi2gsloc_ros.mavlink.link import LinkConfig

from .helpers import yaw_pose
from .sitl import (
    EKF_CONST_POS_MODE,
    EKF_POSITION_FUSED,
    GPS_INPUT_PARAMS,
    configured_sitl,
    feed_poses,
    ned_of_enu,
    sitl_binary_or_skip_reason,
)

BINARY, SKIP_REASON = sitl_binary_or_skip_reason()
pytestmark = pytest.mark.skipif(bool(SKIP_REASON), reason=SKIP_REASON)

T_NADIR = extrinsics_T_body_cam("nadir")
SITL_ORIGIN = GeoOrigin(-35.363262, 149.165237, 584.0, AMSL)
COVARIANCE = np.diag([0.3**2] * 3 + [math.radians(2.0) ** 2] * 3)
POSE_ENU = np.array([10.0, 20.0, 5.0])  # 10 m east, 20 m north, 5 m above the map origin


@pytest.fixture(scope="module")
def sitl():
    with configured_sitl(BINARY, GPS_INPUT_PARAMS) as s:
        yield s


def test_gps_input_from_a_geo_referenced_map_is_a_3d_fix_at_our_position(sitl):
    """(d) GPS_INPUT at 10 Hz: GPS_RAW_INT shows a 3D fix at our latitude / longitude / AMSL altitude, EKF3 uses
    it ("is using GPS", absolute position flags) and puts LOCAL_POSITION_NED and GLOBAL_POSITION_INT there."""
    bridge = MavlinkBridge(BridgeConfig(profile="ardupilot", gps_input=True, geo_origin=SITL_ORIGIN),
                           LinkConfig(connection=sitl.bridge_url, system_id=1))
    bridge.start()
    try:
        start = time.monotonic()
        pose = yaw_pose(*POSE_ENU, 90.0)
        deadline = start + 90.0
        while time.monotonic() < deadline and not any("is using GPS" in t for t in sitl.statustexts(start)):
            feed_poses(bridge, 1.0, lambda t: pose, covariance=COVARIANCE, T_body_cam=T_NADIR)
        took = time.monotonic() - start
        feed_poses(bridge, 3.0, lambda t: pose, covariance=COVARIANCE, T_body_cam=T_NADIR)
        texts = sitl.statustexts(start)
        print(f"STATUSTEXT: {texts}; 'is using GPS' after {took:.1f} s")
        assert any("is using GPS" in t for t in texts), texts
        lat, lon, alt = (float(v) for v in enu_to_gps_input_lla(POSE_ENU, SITL_ORIGIN))
        gps = sitl.latest("GPS_RAW_INT")
        glob = sitl.latest("GLOBAL_POSITION_INT")
        lpn = sitl.latest("LOCAL_POSITION_NED")
        ekf = sitl.latest("EKF_STATUS_REPORT")
        print(f"GPS_RAW_INT fix {gps.fix_type} lat {gps.lat} lon {gps.lon} alt {gps.alt} mm sats "
              f"{gps.satellites_visible} eph {gps.eph}; GLOBAL_POSITION_INT lat {glob.lat} lon {glob.lon} alt "
              f"{glob.alt} mm; LOCAL_POSITION_NED ({lpn.x:.3f}, {lpn.y:.3f}, {lpn.z:.3f}); EKF flags "
              f"{ekf.flags:#06x}; expected lat {lat:.7f} lon {lon:.7f} alt {alt:.3f} m AMSL")
        assert gps.fix_type >= 3 and gps.satellites_visible >= 6
        assert abs(gps.lat - round(lat * 1e7)) <= 1 and abs(gps.lon - round(lon * 1e7)) <= 1
        assert abs(gps.alt / 1000.0 - alt) < 0.01  # GPS_RAW_INT.alt is AMSL, as we send it
        assert (ekf.flags & EKF_POSITION_FUSED) == EKF_POSITION_FUSED and not ekf.flags & EKF_CONST_POS_MODE
        m_per_deg = 111_320.0  # 1e-7 deg ~ 1.1 cm: a 0.3 m tolerance is ~27 units of 1e-7 deg in latitude
        assert abs(glob.lat / 1e7 - lat) * m_per_deg < 0.3
        assert abs(glob.lon / 1e7 - lon) * m_per_deg * math.cos(math.radians(lat)) < 0.3
        assert abs(glob.alt / 1000.0 - alt) < 0.3  # altitude datum: AMSL in, AMSL out
        n, e, d = ned_of_enu(POSE_ENU)
        assert math.hypot(lpn.x - n, lpn.y - e) < 0.3 and abs(lpn.z - d) < 0.3
        assert bridge.stats().gps_input_sent > 0
    finally:
        bridge.close()
