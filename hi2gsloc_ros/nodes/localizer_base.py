"""What sparse_localizer and dense_refiner have in common: the map + Localizer they use (shared in the stack, their
own when standalone), the ``localizer.*`` parameters mirrored from localize.config.LocalizerConfig, and camera
info handling (pairing, validation, conversion cached per calibration)."""

from __future__ import annotations

import math
from typing import Any

from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn

from hi2gsloc_ros.nodes.common import (
    LATCHED_QOS,
    SENSOR_QOS,
    CameraInfoCache,
    DiagnosticsReporter,
    Param,
    ReleasingLifecycleNode,
    SharedResources,
    StageStats,
    declare_params,
    shorten_gil_switch_interval,
    stats_check,
)
from hi2gsloc_ros.nodes.conversions import (
    ERROR,
    OK,
    WARN,
    CameraInfoError,
    camera_from_camera_info,
    camera_info_key,
    covariance_with_floor,
    pose_with_covariance_msg,
)

# Parameters whose values are lists of mixed or nested types cannot be ROS parameters; LocalizerConfig fields
# of these kinds keep their defaults (and are listed in the startup log).
_SCALARS = (bool, int, float, str)


def localizer_config_defaults() -> dict[str, Any]:
    """LocalizerConfig().to_dict(), flattened to dotted names (nested dicts) — the ``localizer.*`` parameters."""
    from hi2gsloc_ros.localize.config import LocalizerConfig

    d = LocalizerConfig().to_dict()
    flat: dict[str, Any] = {}

    def walk(prefix: str, v: Any) -> None:
        if isinstance(v, dict):
            for k, x in v.items():
                walk(f"{prefix}.{k}" if prefix else str(k), x)
        else:
            flat[prefix] = v

    walk("", d)
    return flat


def _ros_param_value(v: Any) -> Any | None:
    """A value usable as a ROS parameter default (scalars, homogeneous non-empty lists), else None."""
    if isinstance(v, _SCALARS):
        return v
    if isinstance(v, tuple):
        v = list(v)
    if isinstance(v, list) and v:
        if all(isinstance(x, bool) for x in v):
            return v
        if all(isinstance(x, int) and not isinstance(x, bool) for x in v):
            return v
        if all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            return [float(x) for x in v]
        if all(isinstance(x, str) for x in v):
            return v
    return None


def localizer_params() -> tuple[list[Param], list[str]]:
    """(declared Params for the localizer.* settings, names of settings that cannot be parameters)."""
    params, skipped = [], []
    try:
        defaults = localizer_config_defaults()
    except ImportError as e:  # reported again, as a configure failure, by acquire_localizer
        return [], [f"(localize.config unavailable: {e})"]
    for k, v in defaults.items():
        pv = _ros_param_value(v)
        if pv is None:
            skipped.append(k)
            continue
        params.append(Param(f"localizer.{k}", pv, f"localize.config.LocalizerConfig.{k} (see its docstring)"))
    return params, skipped


def legacy_localizer_params(overrides: Any) -> list[Param]:
    """Params for the flat ``localizer.<name>`` keys of earlier releases that the user actually set (present in
    the node's parameter overrides): declared so that old parameter files keep working; each maps onto its
    ``localizer.<section>.<field>`` (localize.config.LEGACY_FLAT_KEYS) and wins over it, with a warning."""
    from hi2gsloc_ros.localize.config import LEGACY_FLAT_KEYS, LocalizerConfig

    defaults = LocalizerConfig()
    out = []
    for old, (section, name) in LEGACY_FLAT_KEYS.items():
        if f"localizer.{old}" in overrides:
            default = getattr(getattr(defaults, section), name)
            out.append(Param(f"localizer.{old}", default, f"deprecated: use localizer.{section}.{name}"))
    if "localizer.photometric" in overrides:
        out.append(Param("localizer.photometric", True, "deprecated: use localizer.photometric.enabled"))
    return out


def localizer_config_from_params(values: dict[str, Any], logger: Any = None):
    """LocalizerConfig from the declared ``localizer.*`` parameter values (nested dicts rebuilt; a legacy flat
    name replaces the nested field it stands for)."""
    from hi2gsloc_ros.localize.config import LEGACY_FLAT_KEYS, LocalizerConfig

    legacy = {f"localizer.{old}": where for old, where in LEGACY_FLAT_KEYS.items()}
    legacy["localizer.photometric"] = ("photometric", "enabled")
    nested: dict[str, Any] = {}

    def put(keys: list[str], v: Any) -> None:
        d = nested
        for k in keys[:-1]:
            d = d.setdefault(k, {})
        # ROS array parameters come back as array.array / lists: hand plain lists to the config.
        d[keys[-1]] = list(v) if isinstance(v, (list, tuple)) or hasattr(v, "tolist") else v

    for name, v in values.items():
        if name.startswith("localizer.") and name not in legacy:
            put(name[len("localizer."):].split("."), v)
    for name, (section, field_name) in legacy.items():
        if name in values:
            if logger is not None:
                logger.warning(f"parameter {name} is deprecated: use localizer.{section}.{field_name}")
            put([section, field_name], values[name])
    return LocalizerConfig.from_dict(nested)


def common_localizing_params() -> list[Param]:
    return [
        Param("map_dir", "", "map directory; used only when the node runs standalone (in the stack the "
                             "map_server's MapStore is shared)"),
        Param("memory_budget_mb", 0.0, "standalone only: resident cell memory budget in MiB (0 = unlimited)",
              (0.0, 1.0e6)),
        Param("map_frame", "map", "frame id of published poses (the map's local ENU frame)"),
        Param("camera_info_slop_s", 0.05, "max |image stamp - camera info stamp| for pairing; an unchanged "
                                          "calibration is reused whatever its stamp", (0.0, 3600.0)),
        Param("camera_info_transient_local", False, "subscribe camera info RELIABLE + TRANSIENT_LOCAL (for a "
                                                    "driver that latches it) instead of sensor-data QoS"),
        Param("diagnostics_period_s", 1.0, "period of /diagnostics reports", (0.1, 60.0)),
        Param("autostart", True, "standalone main(): configure and activate at start-up"),
    ]


class LocalizingNode(ReleasingLifecycleNode):
    """Base of the two localizing lifecycle nodes (not a node executable itself)."""

    node_name = ""

    def __init__(self, extra_params: list[Param], shared: SharedResources | None = None, **kwargs: Any):
        super().__init__(self.node_name, **kwargs)
        shorten_gil_switch_interval()  # the executor thread must not starve the localizer's threads (common.py)
        lp, self._skipped_localizer_params = localizer_params()
        # rclpy keeps the --params-file / -p / stack overrides in _parameter_overrides (no public accessor)
        lp += legacy_localizer_params(self._parameter_overrides)
        self.p = declare_params(self, common_localizing_params() + extra_params + lp)
        self.shared = shared
        self.map_store = None
        self.localizer = None
        self.error = ""
        self.state = "unconfigured"
        self.stats = StageStats()
        self.camera_infos = CameraInfoCache()
        self._camera_cache: dict[tuple, Any] = {}
        self._active = False
        self.diagnostics = DiagnosticsReporter(self, self.p["diagnostics_period_s"], self.p["topics.diagnostics"])
        self.diagnostics.register("processing", stats_check(self.stats, self._extra_diag_values))
        self.diagnostics.register("map", self._map_check)

    # -------------------------------------------------------------------------------------- map + localizer
    def acquire_localizer(self) -> bool:
        """Shared MapStore/Localizer in the stack, own ones standalone. Sets self.error and returns False on
        failure (the transition then fails with the reason logged and on /diagnostics)."""
        def make_localizer(store):
            from hi2gsloc_ros.localize.pipeline import Localizer
            from hi2gsloc_ros.localize.warm_up import warm_up_localizer

            # The torch device is the localizer.device parameter (LocalizerConfig.device).
            localizer = Localizer(store, localizer_config_from_params(self.p, self.get_logger()))
            # Built once per Localizer (shared in the stack): the first image must not pay for compiles.
            self.get_logger().info(f"warm-up: {warm_up_localizer(localizer)}")
            return localizer

        try:
            if self.shared is not None:
                if self.shared.map_store is None:
                    raise RuntimeError("map_server is not configured: the stack shares its MapStore, configure "
                                       "map_server first")
                self.map_store = self.shared.map_store
                # One Localizer for both nodes (one extractor + detector in memory), built by whichever
                # configures first with its localizer.* parameters; the stack file sets them once under /**.
                self.localizer = self.shared.get_localizer(lambda: make_localizer(self.map_store))
            else:
                if not self.p["map_dir"]:
                    raise ValueError("parameter map_dir is empty: set it to the map directory")
                from hi2gsloc_ros.map.store import MapStore

                budget = int(self.p["memory_budget_mb"] * 1024 * 1024) or None
                self.map_store = MapStore(self.p["map_dir"], budget_bytes=budget)
                self.localizer = make_localizer(self.map_store)
        except Exception as e:  # noqa: BLE001 - every reason is reported the same way
            where = "shared map" if self.shared is not None else repr(self.p["map_dir"])
            self.error = f"cannot set up the localizer on {where}: {type(e).__name__}: {e}"
            self.state = "failed"
            self.get_logger().error(self.error)
            self.map_store = self.localizer = None
            self.diagnostics.publish_now()
            return False
        self.error = ""
        if self._skipped_localizer_params:
            self.get_logger().info(
                f"LocalizerConfig fields kept at defaults (not expressible as parameters): "
                f"{', '.join(self._skipped_localizer_params)}")
        return True

    def drop_localizer(self) -> None:
        if self.shared is None and self.map_store is not None:
            self.map_store.close()  # this node's own store: join its prefetch thread (the stack's is map_server's)
        self.map_store = None
        self.localizer = None  # the shared one stays alive in SharedResources for the other node

    def floored_pose_msg(self, T_cam_world, covariance, stamp, default_position_sigma_m: float,
                         default_rotation_sigma_deg: float):
        """PoseWithCovarianceStamped of a camera pose in ``map_frame``, the covariance floored by the node's
        position/rotation_sigma_floor parameters; the defaults stand in for a missing (None or zero) covariance."""
        cov = covariance_with_floor(covariance, self.p["position_sigma_floor_m"],
                                    math.radians(self.p["rotation_sigma_floor_deg"]), default_position_sigma_m,
                                    math.radians(default_rotation_sigma_deg))
        return pose_with_covariance_msg(T_cam_world, cov, stamp, self.p["map_frame"])

    # ----------------------------------------------------------------------------------------- camera info
    def camera_info_qos(self):
        return LATCHED_QOS if self.p["camera_info_transient_local"] else SENSOR_QOS

    def on_camera_info(self, msg) -> None:
        self.camera_infos.put(msg)
        self.stats.count("camera_infos")

    def camera_for(self, stamp_ns: int):
        """(camera model or None, reason). Conversion + validation cached per calibration."""
        cam, why, _ = self.camera_for_retry(stamp_ns)
        return cam, why

    def camera_for_retry(self, stamp_ns: int):
        """(camera or None, reason, retryable): retryable when no camera info matched yet (one may still come);
        an invalid camera info is final."""
        info = self.camera_infos.lookup(stamp_ns, int(self.p["camera_info_slop_s"] * 1e9))
        if info is None:
            if self.stats.counts.get("camera_infos", 0) == 0:
                return None, f"no camera info received on {self.p['topics.camera_info']}", True
            return None, (f"no camera info within {self.p['camera_info_slop_s']} s of the image stamp "
                          f"(calibration changed over time, so none is reused)"), True
        key = camera_info_key(info)
        cam = self._camera_cache.get(key)
        if cam is None:
            try:
                cam = camera_from_camera_info(info)
            except (CameraInfoError, ValueError) as e:
                return None, f"invalid camera info: {e}", False
            if len(self._camera_cache) > 8:
                self._camera_cache.clear()
            self._camera_cache[key] = cam
        return cam, "", False

    # ------------------------------------------------------------------------------------------ diagnostics
    def _extra_diag_values(self) -> dict:
        return {"state": self.state}

    def _map_check(self):
        if self.error:
            return ERROR, self.error, {"state": self.state}
        if self.map_store is None:
            return WARN, f"no map ({self.state})", {"state": self.state}
        return OK, "map available", {
            "state": self.state, "shared_in_process": self.shared is not None,
            "resident_bytes": int(getattr(self.map_store, "resident_bytes", 0)),
        }

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        ret = super().on_activate(state)
        self._active = True
        self.state = "active"
        return ret

    def release(self) -> None:  # overridden
        self.drop_localizer()
