# map_server parameters (docs/NODES.md).
#   map_server --ros-args --params-file config/map_server.yaml -p map_dir:=/path/to/map
map_server:
  ros__parameters:
    map_dir: ""                 # map directory built by hi2gsloc-build-map (required)
    memory_budget_mb: 0.0       # resident cell memory budget, MiB; 0 = unlimited (LRU eviction beyond it)
    paging_radius_m: 150.0      # cells within this horizontal distance of the current camera are paged in
    preload_all: false          # load every cell at activate (small maps)
    crop_views: false           # serve a view only the Gaussians that can touch it
    map_frame: "map"
    diagnostics_period_s: 1.0
    autostart: true             # standalone: configure + activate at start-up
    topics:
      pose: "/hi2gsloc/pose"
      prior: "/hi2gsloc/prior"
      map_info: "/hi2gsloc/map_info"
      diagnostics: "/diagnostics"
