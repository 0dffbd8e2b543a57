"""map_server: owns the map (lifecycle node).

configure  opens MAP_DIR with map.store.MapStore (manifest + file sizes validated; a bad map fails the
           transition, the reason is logged and reported on /diagnostics);
activate   publishes /hi2gsloc/map_info (latched JSON) and starts paging cells around the current pose
           (/hi2gsloc/pose) or the optional prior (/hi2gsloc/prior) under ``memory_budget_mb``;
cleanup    releases the MapStore.

In the one-process stack (``hi2gsloc-stack``) the MapStore opened here is the very object the localizer nodes
use (shared in memory), so paging here decides what is resident for localization. Run standalone, the other
nodes open their own MapStore from the same ``map_dir`` (DDS cannot carry a map efficiently); this node then
only reports the map and its paging state.
"""

from __future__ import annotations

import json
import threading
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from std_msgs.msg import String

from hi2gsloc_ros.nodes.common import (
    LATCHED_QOS,
    POSE_QOS,
    DiagnosticsReporter,
    LatestOnlyWorker,
    Param,
    ReleasingLifecycleNode,
    SharedResources,
    StageStats,
    declare_params,
    ms_since,
    run_node_main,
    stats_check,
    topic_params,
)
from hi2gsloc_ros.nodes.conversions import ERROR, OK, WARN, geo_origin_from_manifest

NODE_NAME = "map_server"


def map_server_params() -> list[Param]:
    return [
        Param("map_dir", "", "map directory (DESIGN.md §4) to load at configure"),
        Param("memory_budget_mb", 0.0, "resident cell memory budget in MiB (0 = unlimited); LRU eviction",
              (0.0, 1.0e6)),
        Param("paging_radius_m", 150.0, "cells within this horizontal distance of the current camera position are "
                                        "paged in",
              (0.0, 1.0e5)),
        Param("preload_all", False, "load every cell at activate (small maps) instead of paging on demand"),
        Param("crop_views", False, "serve a view only the Gaussians that can touch it (renders identical; off by "
                                   "default: the photometric stage's footprint estimate samples the cloud it gets)"),
        Param("map_frame", "map", "frame id of the map (local ENU, metres)"),
        Param("diagnostics_period_s", 1.0, "period of /diagnostics reports", (0.1, 60.0)),
        Param("autostart", True, "standalone main(): configure and activate at start-up"),
        *topic_params("pose", "prior", "map_info", "diagnostics"),
    ]


class MapServer(ReleasingLifecycleNode):
    def __init__(self, shared: SharedResources | None = None, **kwargs: Any):
        super().__init__(NODE_NAME, **kwargs)
        self.p = declare_params(self, map_server_params())
        self.shared = shared
        self.store = None
        self.error = ""  # why the last configure failed
        self.state = "unconfigured"
        self.stats = StageStats()
        self.paged_cells: list[int] = []
        self._lock = threading.Lock()
        self._map_info_pub = None
        self._subs: list = []
        self._worker: LatestOnlyWorker | None = None
        self._active = False
        self.diagnostics = DiagnosticsReporter(self, self.p["diagnostics_period_s"], self.p["topics.diagnostics"])
        self.diagnostics.register("map", self._map_check)
        self.diagnostics.register("paging", stats_check(self.stats))

    # ------------------------------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        map_dir = self.p["map_dir"]
        budget = int(self.p["memory_budget_mb"] * 1024 * 1024) or None
        try:
            if not map_dir:
                raise ValueError("parameter map_dir is empty: set it to a map directory built by hi2gsloc-build-map")
            from hi2gsloc_ros.map.store import MapStore

            self.store = MapStore(map_dir, budget_bytes=budget, crop_views=self.p["crop_views"])
        except Exception as e:  # MapError names the bad file; anything else is reported the same way
            self.error = f"cannot load map {map_dir!r}: {e}"
            self.state = "failed"
            self.get_logger().error(self.error)
            self.diagnostics.publish_now()
            return TransitionCallbackReturn.FAILURE
        self.error = ""
        self.state = "configured"
        if self.shared is not None:
            self.shared.map_store = self.store
            self.shared.map_dir = map_dir
        self._map_info_pub = self.create_lifecycle_publisher(String, self.p["topics.map_info"], LATCHED_QOS)
        self._subs = [
            self.create_subscription(PoseWithCovarianceStamped, self.p["topics.pose"], self._on_pose, POSE_QOS),
            self.create_subscription(PoseWithCovarianceStamped, self.p["topics.prior"], self._on_pose, POSE_QOS),
        ]
        self._worker = LatestOnlyWorker(f"{NODE_NAME}_paging", self._page, self._paging_error)
        n = len(self.store.cell_ids)
        self.get_logger().info(f"map {map_dir} opened: {n} cells, budget {budget or 'unlimited'} bytes")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        ret = super().on_activate(state)  # enables the lifecycle publisher
        self._active = True
        self.state = "active"
        if self.p["preload_all"]:
            self._worker.submit(None)
        self.publish_map_info()
        return ret

    def release(self) -> None:
        """Stop paging and drop the MapStore (and the shared reference to it)."""
        self._stop_processing()
        if self._map_info_pub is not None:
            self.destroy_lifecycle_publisher(self._map_info_pub)
            self._map_info_pub = None
        if self.shared is not None and self.shared.map_store is self.store:
            self.shared.map_store = None
        if self.store is not None:
            self.store.close()  # joins the prefetch thread (a tracker's paging ahead of the motion)
        self.store = None
        self.paged_cells = []

    # --------------------------------------------------------------------------------------------- paging
    def _on_pose(self, msg: PoseWithCovarianceStamped) -> None:
        worker = self._worker  # local: cleanup may clear it while this callback runs
        if not self._active or worker is None:
            return
        p = msg.pose.pose.position
        pos = np.array([p.x, p.y, p.z], dtype=np.float64)
        if not np.all(np.isfinite(pos)):
            self.stats.count("poses_rejected")
            self.stats.set_last("pose ignored", f"non-finite position {pos.tolist()}", WARN)
            return
        self.stats.count("poses")
        accepted, replaced = worker.try_submit(pos)
        if accepted and replaced is not None:
            self.stats.count("paging_requests_coalesced")

    def _page(self, position: np.ndarray | None) -> None:
        """Load the cells near ``position`` (all cells when None); the MapStore evicts LRU cells over budget."""
        import time

        store = self.store
        if store is None:
            return
        t0 = time.perf_counter()
        if position is None:
            wanted = list(store.cell_ids)
        else:
            # An aerial camera is far above the cells' boxes: page by horizontal distance (z clamped into the
            # map's height range), i.e. the cells under and around the vehicle.
            bmin, bmax = store.bounds
            p = np.array(position, dtype=np.float64)
            p[2] = float(np.clip(p[2], bmin[2], bmax[2]))
            wanted = list(store.cells_near(p, float(self.p["paging_radius_m"])))
        loaded = 0
        for cid in wanted:
            store.load_cell(cid)
            loaded += 1
        self.stats.latency("paging", ms_since(t0))
        changed = sorted(wanted) != sorted(self.paged_cells)
        self.paged_cells = sorted(int(c) for c in wanted)
        self.stats.set_last("paged", f"{len(wanted)} cells around the current pose", OK)
        if changed:
            self.stats.count("paging_changes")
            self.publish_map_info()

    def _paging_error(self, item, e: BaseException) -> None:
        self.stats.count("paging_errors")
        self.stats.set_last("paging failed", f"{type(e).__name__}: {e}", ERROR)
        self.get_logger().error(f"paging failed: {e}")

    # ------------------------------------------------------------------------------------------- reporting
    def map_info(self) -> dict:
        """The JSON document of /hi2gsloc/map_info: MapStore.summary() (cells, bounds, resident bytes, extractor,
        training camera, frame) plus per-cell bounds, the geo origin, the paging state and the node state."""
        store = self.store
        if store is None:
            return {"state": self.state, "error": self.error, "map_dir": self.p["map_dir"]}
        info = _jsonable(store.summary())
        info["cells"] = [
            {"id": int(c["id"]), "bounds_min": _jsonable(c.get("bounds_min")),
             "bounds_max": _jsonable(c.get("bounds_max")), "num_gaussians": _jsonable(c.get("num_gaussians"))}
            for c in store.manifest["partition"]["cells"]
        ]
        geo = geo_origin_from_manifest(store.manifest)
        info["geo_origin"] = None if geo is None else {"latitude": geo[0], "longitude": geo[1], "altitude": geo[2]}
        info.update({"state": self.state, "frame_id": self.p["map_frame"], "paged_cells": list(self.paged_cells),
                     "shared_in_process": self.shared is not None})
        return info

    def publish_map_info(self) -> None:
        pub = self._map_info_pub
        if pub is None or not self._active:
            return
        try:
            pub.publish(String(data=json.dumps(self.map_info(), separators=(",", ":"))))
        except Exception as e:  # noqa: BLE001 - context shutting down
            self.get_logger().debug(f"map_info not published: {e}")

    def _map_check(self):
        if self.store is None:
            if self.error:
                return ERROR, self.error, {"state": self.state, "map_dir": self.p["map_dir"]}
            return WARN, f"no map loaded ({self.state})", {"state": self.state, "map_dir": self.p["map_dir"]}
        budget = int(self.p["memory_budget_mb"] * 1024 * 1024)
        resident = int(self.store.resident_bytes)
        vals = {"state": self.state, "map_dir": self.p["map_dir"], "cells": len(self.store.cell_ids),
                "paged_cells": len(self.paged_cells), "resident_bytes": resident,
                "resident_mb": round(resident / 2**20, 2), "budget_bytes": budget or "unlimited"}
        if budget and resident > budget:
            return WARN, f"resident {resident} bytes exceed the budget {budget}", vals
        return OK, f"map loaded ({self.state})", vals


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


def main(args: list[str] | None = None) -> int:
    return run_node_main(lambda: MapServer(), args)


if __name__ == "__main__":
    raise SystemExit(main())
