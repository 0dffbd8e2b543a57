# tracker parameters (docs/NODES.md). Standalone it opens its own MapStore from map_dir; in
# hi2gsloc-stack it shares map_server's.
#   tracker --ros-args --params-file config/tracker.yaml -p map_dir:=/path/to/map
tracker:
  ros__parameters:
    map_dir: ""                   # standalone only (the stack shares map_server's MapStore)
    memory_budget_mb: 0.0         # standalone only
    map_frame: "map"
    camera_info_slop_s: 0.05      # image <-> camera info pairing tolerance; an unchanged calibration is reused
    camera_info_transient_local: false  # true for a driver that latches camera_info (RELIABLE + TRANSIENT_LOCAL)
    camera_info_wait_s: 0.5       # an image whose camera info has not arrived yet waits this long for it
    use_prior: true
    prior_radius_m: 50.0          # minimum search radius around a prior position
    prior_max_age_s: 2.0
    sparse_position_sigma_m: 1.0  # reported with /hi2gsloc/initial_pose (the sparse stage has no covariance)
    sparse_rotation_sigma_deg: 2.0
    position_sigma_floor_m: 0.01
    rotation_sigma_floor_deg: 0.1
    default_position_sigma_m: 0.5
    default_rotation_sigma_deg: 1.0
    verify: true                  # cold re-localization of a tracked frame every localizer.tracking.verify_period_s
    use_odometry: false           # predict from nav_msgs/Odometry on topics.odometry (camera_to_base_* extrinsics)
    prefetch_enabled: true        # page the cells predicted in view over prefetch_horizon_s ahead of the motion
    prefetch_horizon_s: 4.0
    odometry_slop_s: 0.05         # max |odometry stamp - image stamp| (prediction and map -> odom)
    # TF on /tf (docs/NODES.md "TF"; needs tf2_msgs, built by make venv): per valid pose map -> camera optical
    # frame (tf_camera) and map -> base_frame, or map -> odom_frame with use_odometry
    publish_tf: true
    tf_camera: true               # false when the camera frame is already in your TF tree (URDF / static TF)
    camera_frame: ""              # "" = the image's header.frame_id
    base_frame: "base_link"
    odom_frame: "odom"
    camera_to_base_xyz: [0.0, 0.0, 0.0]  # camera optical frame origin in base_link (m)
    camera_to_base_rpy: [3.141592653589793, 0.0, -1.5707963267948966]  # nadir, image top forward (the bridge's nadir preset); forward camera (REP-103): [-pi/2, 0, -pi/2]
    diagnostics_period_s: 1.0
    autostart: true
    topics:
      image: "/camera/image_raw"
      camera_info: "/camera/camera_info"
      initial_pose: "/hi2gsloc/initial_pose"
      pose: "/hi2gsloc/pose"
      odometry: "/hi2gsloc/odometry"
      validity: "/hi2gsloc/validity"
      prior: "/hi2gsloc/prior"
      prior_fix: "/hi2gsloc/prior_fix"
      diagnostics: "/diagnostics"
    # localize.config.LocalizerConfig (every field is a localizer.<section>.<field> parameter; unlisted ones keep
    # their defaults)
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
        ransac_threshold_px: 12.0
