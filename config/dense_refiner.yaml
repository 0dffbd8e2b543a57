# dense_refiner parameters (docs/NODES.md). Standalone it opens its own MapStore from map_dir and recomputes the
# query features; in hi2gsloc-stack it shares map_server's MapStore and takes the sparse localizer's features.
#   dense_refiner --ros-args --params-file config/dense_refiner.yaml -p map_dir:=/path/to/map
dense_refiner:
  ros__parameters:
    map_dir: ""                   # standalone only
    memory_budget_mb: 0.0         # standalone only
    map_frame: "map"
    camera_info_slop_s: 0.05
    camera_info_transient_local: false
    pair_slop_s: 0.001            # initial pose <-> image stamp tolerance (they are equal by contract)
    image_buffer_size: 8          # raw images kept for pairing
    sparse_status_wait_s: 0.5     # across processes: wait for the sparse_status (inlier counts) of a pose
    position_sigma_floor_m: 0.01  # floors of the published covariance's standard deviations
    rotation_sigma_floor_deg: 0.1
    default_position_sigma_m: 0.5 # used when a result carries no covariance
    default_rotation_sigma_deg: 1.0
    # TF on /tf (docs/NODES.md "TF"; needs tf2_msgs, built by make venv): per valid pose map -> camera optical
    # frame (tf_camera) and map -> base_frame; odom_frame: only with odometry (the tracker)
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
      sparse_status: "/hi2gsloc/sparse_status"
      pose: "/hi2gsloc/pose"
      validity: "/hi2gsloc/validity"
      diagnostics: "/diagnostics"
    localizer:                    # localize.config.LocalizerConfig: localizer.<section>.<field>
      device: "cpu"
      dense:
        num_iterations: 3
        min_inliers: 20
        ransac_threshold_px: 8.0
      gate:
        rotation_deg: 20.0
