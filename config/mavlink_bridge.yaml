# mavlink_bridge parameters (docs/MAVLINK.md explains each choice and the autopilot-side settings).
#   mavlink_bridge --ros-args --params-file config/mavlink_bridge.yaml
mavlink_bridge:
  ros__parameters:
    # --- link ---
    # udpout:HOST:PORT | udpin:HOST:PORT | tcp:HOST:PORT | /dev/ttyXXX (serial, needs pyserial)
    # PX4 SITL: udpout:127.0.0.1:14540   ArduPilot SITL: udpin:127.0.0.1:PORT with --serial1 udpclient:127.0.0.1:PORT
    # Jetson UART to the flight controller's TELEM2: /dev/ttyTHS1 with baud 921600
    connection: "udpout:127.0.0.1:14540"
    baud: 921600
    system_id: 1              # the vehicle's MAV_SYS_ID / SYSID_THISMAV: onboard components share it
    component_id: 197         # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
    heartbeat_rate_hz: 1.0
    autopilot_timeout_s: 3.0  # no autopilot HEARTBEAT for this long is reported in /diagnostics
    queue_size: 32
    reconnect_min_s: 0.5
    reconnect_max_s: 5.0

    # --- what to send ---
    profile: "px4"            # px4 | ardupilot
    message: "odometry"       # odometry | vision_position_estimate
    map_north_aligned: false  # true when the map's x is east and y north (implied by a geo origin)

    # --- camera mount (camera optical frame in the body FLU frame) ---
    extrinsics_preset: "nadir"          # nadir (image top = forward) | forward | custom
    extrinsics_xyz: [0.0, 0.0, 0.0]     # optical centre in the body frame, metres
    extrinsics_quat_wxyz: [1.0, 0.0, 0.0, 0.0]  # custom only

    # --- gating and reset_counter ---
    jump_threshold_m: 3.0     # keep above top speed x pose period (e.g. 10 m/s at 4 Hz = 2.5 m)
    jump_threshold_deg: 20.0
    invalid_gap_s: 1.0
    max_age_ms: 0.0           # never send a pose whose image is older (0 = profile: 300 ms px4, 250 ms ardupilot)
    validity_timeout_s: 0.3
    require_validity: true

    # --- covariance ---
    min_position_variance: 1.0e-4    # m^2
    min_angle_variance: 1.0e-6       # rad^2
    fallback_position_std_m: 0.5     # when a pose has no covariance
    fallback_angle_std_deg: 3.0

    # --- geo origin / GNSS-denied ---
    geo_origin_source: "none"  # none | parameters | map
    map_dir: ""                # with geo_origin_source: map -> map_dir/map.yaml frame.geo_origin
    geo_origin_lat_deg: 0.0
    geo_origin_lon_deg: 0.0
    geo_origin_alt_m: 0.0      # AMSL
    geoid_separation_m: 0.0    # N = ellipsoidal - AMSL height at the origin; 0 = not known (heights taken as equal)
    origin_period_s: 2.0
    origin_max_sends: 10
    gps_input: false           # also send GPS_INPUT (ArduPilot GPS1_TYPE = 14)

    # --- latency compensation (docs/MAVLINK.md) ---
    latency_compensation: false          # propagate late poses to the send time with the autopilot's odometry
    compensation_max_age_ms: 1500.0      # oldest pose that is propagated (with compensation on)
    compensation_drift_mps: 1.0          # position std added per second of propagation (docs/MAVLINK.md)
    compensation_drift_deg_s: 1.0        # angle std added per second of propagation
    compensation_odometry_rate_hz: 20.0  # LOCAL_POSITION_NED + ATTITUDE rate asked of the autopilot

    # --- node ---
    diagnostics_period_s: 1.0
    poll_period_s: 0.05
    map_frame: "map"
    autostart: true
    topics:                    # remappable like every node's (docs/NODES.md)
      pose: "/hi2gsloc/pose"
      validity: "/hi2gsloc/validity"
      diagnostics: "/diagnostics"
