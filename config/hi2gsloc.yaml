# The whole graph in one process:  hi2gsloc-stack --params config/hi2gsloc.yaml
# (also valid for one process per node: every node takes its section and the /** section with --params-file).
# Set map_dir below (or override: hi2gsloc-stack --params config/hi2gsloc.yaml --ros-args -p map_dir:=...).

hi2gsloc_stack:                   # read by hi2gsloc-stack only: which nodes to run in the process
  ros__parameters:
    # tracker: camera-rate tracking with cold relocalization to (re)start (the default);
    # or "sparse_localizer", "dense_refiner" in its place: one full relocalization per image
    nodes: ["map_server", "tracker", "mavlink_bridge"]

/**:                              # every node
  ros__parameters:
    map_dir: ""                   # the map directory (map_server loads it; the others share it in the stack)
    map_frame: "map"
    diagnostics_period_s: 1.0
    # One Localizer serves both localizing nodes in the stack: set its LocalizerConfig fields here, once.
    # Every field of localize.config.LocalizerConfig is a parameter localizer.<section>.<field> (docs/NODES.md);
    # the flat names of earlier releases (localizer.num_dense_iterations, ...) are still accepted, with a warning.
    localizer:
      device: "cpu"               # cpu | cuda | cuda:0
      features:
        extractor: ""             # "" = the map's
        fine_long_edge: 0         # 0 = the map's
        max_scale_ratio: 4.0
      sparse:
        max_keypoints: 2048
        min_inliers: 12
        heading_candidates: 4     # canonical-heading maps, no pose prior: north-up rotations tried (360/n apart)
        prior_heading_min_inlier_ratio: 0.3  # a pose prior's heading explaining fewer matches -> heading search
        heading_accept_inlier_ratio: 0.3  # heading search: stop at the first candidate explaining this share
      dense:
        num_iterations: 3
        min_inliers: 20
      photometric:
        enabled: true
      gate:
        rotation_deg: 20.0
      tracking:                   # the tracker node (localize/tracking.py)
        rounds: 2
        dense_fallback: true
        lost_after: 3
        verify_period_s: 10.0

map_server:
  ros__parameters:
    memory_budget_mb: 0.0         # 0 = unlimited
    paging_radius_m: 150.0
    preload_all: false
    crop_views: false

tracker:
  ros__parameters:
    camera_info_slop_s: 0.05
    camera_info_transient_local: false
    use_prior: true
    prior_radius_m: 50.0
    prior_max_age_s: 2.0
    camera_info_wait_s: 0.5
    sparse_position_sigma_m: 1.0
    sparse_rotation_sigma_deg: 2.0
    position_sigma_floor_m: 0.01
    rotation_sigma_floor_deg: 0.1
    default_position_sigma_m: 0.5
    default_rotation_sigma_deg: 1.0
    verify: true                  # cold re-localization of a tracked frame every localizer.tracking.verify_period_s
    use_odometry: false           # predict from nav_msgs/Odometry on topics.odometry (camera_to_base_* extrinsics)
    prefetch_enabled: true        # page the cells predicted in view over prefetch_horizon_s ahead of the motion
    prefetch_horizon_s: 4.0
    publish_tf: true              # map -> camera and map -> base_link (map -> odom with use_odometry) on /tf
    base_frame: "base_link"
    odom_frame: "odom"
    camera_to_base_xyz: [0.0, 0.0, 0.0]
    camera_to_base_rpy: [3.141592653589793, 0.0, -1.5707963267948966]  # nadir, image top forward

sparse_localizer:
  ros__parameters:
    camera_info_slop_s: 0.05
    camera_info_transient_local: false
    use_prior: true
    prior_radius_m: 50.0
    prior_max_age_s: 2.0
    camera_info_wait_s: 0.5
    sparse_position_sigma_m: 1.0
    sparse_rotation_sigma_deg: 2.0

dense_refiner:
  ros__parameters:
    camera_info_slop_s: 0.05
    pair_slop_s: 0.001
    image_buffer_size: 8
    sparse_status_wait_s: 0.5
    position_sigma_floor_m: 0.01
    rotation_sigma_floor_deg: 0.1
    default_position_sigma_m: 0.5
    default_rotation_sigma_deg: 1.0
    publish_tf: true
    base_frame: "base_link"
    camera_to_base_xyz: [0.0, 0.0, 0.0]
    camera_to_base_rpy: [3.141592653589793, 0.0, -1.5707963267948966]  # nadir, image top forward

# MAVLink bridge: the keys and defaults of config/mavlink_bridge.yaml (docs/MAVLINK.md), kept in sync with it.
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
    # map_dir comes from /** above (used with geo_origin_source: map)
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
