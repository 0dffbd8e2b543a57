"""Test harness for the node tests: a private rclpy Context on its own ROS domain, a MultiThreadedExecutor spun in
a thread, and a probe node with real publishers and subscribers (neighbours are faked over real DDS, never by
mocking ROS). Also small, deterministic core doubles (a fake MapStore / Localizer) for the tests that exercise
node plumbing rather than localization accuracy.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from rclpy.executors import MultiThreadedExecutor
from rclpy.qos import QoSProfile

from hi2gsloc_ros.formats.image_codec import encode_image_rgb8
from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import look_at
from hi2gsloc_ros.localize.result import UNRELIABLE, VALID, LocalizationResult, StageEstimate
from hi2gsloc_ros.nodes.common import shutdown_executor, spin_until
from hi2gsloc_ros.nodes.conversions import ns_to_stamp


class Graph:
    """One test's ROS graph: context + executor thread + probe node. Always ``close()`` (use as a fixture)."""

    def __init__(self, domain_id: int):
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        self.executor = MultiThreadedExecutor(num_threads=4, context=self.ctx)
        self.probe = rclpy.create_node("test_probe", context=self.ctx)
        self.executor.add_node(self.probe)
        self.nodes: list = []
        self._received: dict[str, list] = {}
        self._lock = threading.Lock()
        self.spin_error: BaseException | None = None
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            spin_until(self.executor, self._stopping)
        except Exception as e:  # noqa: BLE001 - a callback raised: surface it in the test, not silently
            if self.ctx.ok():
                self.spin_error = e
                import traceback

                traceback.print_exc()

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def publisher(self, msg_type, topic: str, qos: QoSProfile):
        return self.probe.create_publisher(msg_type, topic, qos)

    def collect(self, msg_type, topic: str, qos: QoSProfile) -> list:
        """Subscribe on the probe; returns the (live) list the messages are appended to."""
        out: list = []

        def cb(msg):
            with self._lock:
                out.append(msg)

        self.probe.create_subscription(msg_type, topic, cb, qos)
        self._received[topic] = out
        return out

    def snapshot(self, lst: list) -> list:
        with self._lock:
            return list(lst)

    def wait_for(self, pred: Callable[[], bool], timeout: float = 10.0, what: str = "condition") -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return
            if self.spin_error is not None:
                raise AssertionError(f"a callback raised: {self.spin_error!r}") from self.spin_error
            time.sleep(0.02)
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")

    def wait_matched(self, pub, n: int = 1, timeout: float = 10.0) -> None:
        self.wait_for(lambda: pub.get_subscription_count() >= n, timeout, f"{n} subscribers on {pub.topic_name}")

    def close(self) -> None:
        # The executor stops first: a node's release() destroys its subscriptions, and a still-spinning rclpy
        # executor raises InvalidHandle when it meets one being destroyed; the spin thread ends before the
        # executor shuts down (spin_until; the order Stack.stop uses too), its pool finishing first (shutdown_executor).
        self._stopping.set()
        self._thread.join(10.0)
        shutdown_executor(self.executor, 5.0)
        for node in self.nodes:
            rel = getattr(node, "release", None)
            if rel is not None:
                rel()
        for node in self.nodes:
            node.destroy_node()
        self.probe.destroy_node()
        rclpy.try_shutdown(context=self.ctx)
        assert not self._thread.is_alive(), "executor thread did not stop"
        assert self.spin_error is None, f"a callback raised: {self.spin_error!r}"


# ------------------------------------------------------------------------------------------------ messages
def image_msg(img: np.ndarray, stamp_ns: int, frame_id: str = "camera_optical"):
    from sensor_msgs.msg import Image

    enc, step, data = encode_image_rgb8(img)
    m = Image()
    m.header.stamp = ns_to_stamp(stamp_ns)
    m.header.frame_id = frame_id
    m.height, m.width = int(img.shape[0]), int(img.shape[1])
    m.encoding, m.step, m.is_bigendian = enc, step, 0
    m.data = data
    return m


def camera_info_msg(cam: PinholeCamera, stamp_ns: int, frame_id: str = "camera_optical"):
    from sensor_msgs.msg import CameraInfo

    m = CameraInfo()
    m.header.stamp = ns_to_stamp(stamp_ns)
    m.header.frame_id = frame_id
    m.width, m.height = int(cam.width), int(cam.height)
    m.distortion_model = "plumb_bob"
    m.d = [0.0] * 5
    # ROS/OpenCV pixel centres are integers, the project's are at +0.5 (as in formats/bags.py)
    cx, cy = cam.cx - 0.5, cam.cy - 0.5
    m.k = [cam.fx, 0.0, cx, 0.0, cam.fy, cy, 0.0, 0.0, 1.0]
    m.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    m.p = [cam.fx, 0.0, cx, 0.0, 0.0, cam.fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return m


# -------------------------------------------------------------------------------------------- core doubles
TINY_CAMERA = PinholeCamera(40.0, 40.0, 16.0, 12.0, 32, 24)


def fake_pose(x: float) -> np.ndarray:
    """The sparse pose the fake localizer reports for an image tagged with x: camera at (x, 0, 50) looking down."""
    return look_at(np.array([x, 0.0, 50.0]), np.array([x, 0.0, 0.0]), up=np.array([0.0, 1.0, 0.0]))


# The fake dense stage moves the pose it starts from by this world-frame step, so a node that published its
# initial (sparse) pose instead of the refined one is caught.
DENSE_STEP_M = np.array([0.25, -0.5, 0.125])


def fake_refined(T_cam_world: np.ndarray) -> np.ndarray:
    """[4, 4] -> [4, 4]: the pose the fake dense stage returns when it starts from T_cam_world (camera centre
    moved by DENSE_STEP_M, orientation kept)."""
    T = np.asarray(T_cam_world, float).copy()
    T[:3, 3] -= T[:3, :3] @ DENSE_STEP_M  # t = -R c, so c + step gives t - R step
    return T


def fake_sparse_counts(x: float) -> tuple[int, int]:
    """(matches, inliers) of the fake sparse stage for an image tagged with x: they differ per image, so a record
    carrying another image's counts is caught."""
    return 300 + int(x), 100 + int(x)


def fake_dense_counts(x: float) -> tuple[int, int]:
    """(matches, inliers) of the fake dense stage for an image tagged with x."""
    return 900 + int(x), 800 + int(x)


def tagged_image(kind: str, x: int = 10, cam: PinholeCamera = TINY_CAMERA) -> np.ndarray:
    """An image the fake localizer reads: pixel (0, 0) red channel says what to do
    (0: sparse fails, 1: dense unreliable, 2: valid), pixel (0, 1) red channel = the pose's x."""
    img = np.full((cam.height, cam.width, 3), 100, np.uint8)
    img[0, 0, 0] = {"sparse_fail": 0, "unreliable": 1, "valid": 2}[kind]
    img[0, 1, 0] = x
    return img


@dataclass
class FakeSparseOutput:
    estimate: StageEstimate
    features: Any
    camera: Any


class FakeMapStore:
    """Enough of MapStore for the nodes: manifest with a geo origin, one cell."""

    def __init__(self):
        self.manifest = {"format_version": 1, "frame": {"geo_origin": {"latitude": 47.0, "longitude": 8.0,
                                                                        "altitude": 400.0}},
                         "partition": {"grid": [1, 1], "cells": [{"id": 0, "bounds_min": [-1, -1, -1],
                                                                  "bounds_max": [1, 1, 1], "num_gaussians": 3}]}}
        self.cell_ids = [0]
        self.resident_bytes = 0

    def cells_near(self, position, radius):
        return [0]

    def load_cell(self, cid):
        self.resident_bytes = 1000


class FakeLocalizer:
    """Deterministic stand-in for localize.pipeline.Localizer, driven by tagged_image(); ``delay_s`` simulates a
    slow localizer so the newest-only queue drops images. Records the priors it was given.

    Its outputs depend on the image (pose and counts follow the tag x) and the dense pose differs from the pose
    it starts from (fake_refined), so the node tests can check that each published value is the one the
    localizer returned for that image, not merely a constant of this fake."""

    def __init__(self, delay_s: float = 0.0):
        self.delay_s = delay_s
        self.sparse_calls = 0
        self.dense_calls = 0
        self.recomputed = 0
        self.recomputed_counts: list = []
        self.dense_delay_s = 0.0
        self.no_covariance = False
        self.priors: list = []
        self._lock = threading.Lock()

    def localize_sparse(self, image, camera, prior=None):
        with self._lock:
            self.sparse_calls += 1
            self.priors.append(prior)
        if self.delay_s:
            time.sleep(self.delay_s)
        kind, x = int(image[0, 0, 0]), float(image[0, 1, 0])
        if kind == 0:
            est = StageEstimate("sparse", None, 7, 2, "too few inliers (2 < 12)")
        else:
            est = StageEstimate("sparse", fake_pose(x), *fake_sparse_counts(x))
        return FakeSparseOutput(est, {"kind": kind, "x": x}, camera)

    def sparse_output_from_pose(self, image, camera, T_cam_world, name="sparse", num_matches=0, num_inliers=0):
        with self._lock:
            self.recomputed += 1
            self.recomputed_counts.append((num_inliers, num_matches))
        kind, x = int(image[0, 0, 0]), float(image[0, 1, 0])
        est = StageEstimate(name, np.asarray(T_cam_world, float).copy(), num_matches, num_inliers)
        return FakeSparseOutput(est, {"kind": kind, "x": x}, camera)

    def refine_dense(self, sparse):
        with self._lock:
            self.dense_calls += 1
        if self.dense_delay_s:
            time.sleep(self.dense_delay_s)
        kind, x = sparse.features["kind"], sparse.features["x"]
        T = fake_refined(sparse.estimate.T_cam_world)
        dense = [StageEstimate("dense_1", T, *fake_dense_counts(x))]
        cov = None if self.no_covariance else np.diag([0.04, 0.04, 0.09, 1e-6, 1e-6, 1e-6])  # rot. below the floor
        if kind == 1:
            return LocalizationResult(UNRELIABLE, "dense iterates disagree by 3.1 m", T, sparse.estimate, dense,
                                      {"dense": 5.0}, 0.3, cov)
        return LocalizationResult(VALID, "", T, sparse.estimate, dense, {"dense": 5.0, "total": 6.0}, 0.9, cov)


# ------------------------------------------------------------------------------------------------ tiny map
CELL = 10.0


def _grid_cloud(ix, iy, n=200, seed=0, dim=8):
    from hi2gsloc_ros.map.gaussians import GaussianCloud

    rng = np.random.default_rng(seed)
    lo = np.array([ix * CELL, iy * CELL, 0.0])
    return GaussianCloud(
        means=lo + rng.uniform([0.5, 0.5, 0], [CELL - 0.5, CELL - 0.5, 1.0], size=(n, 3)),
        quats=np.tile([1.0, 0, 0, 0], (n, 1)), log_scales=np.full((n, 3), -2.0), opacity_logits=np.zeros(n),
        sh=rng.normal(size=(n, 1, 3)), features=rng.normal(size=(n, dim)).astype(np.float32))


def write_grid_map(out, dim: int = 8):
    """A real map directory (MapWriter) of 2 x 2 cells of 10 m with random Gaussians and 20 landmarks, with a
    geo origin: for the map_server (it loads, pages and reports maps; it never localizes)."""
    from hi2gsloc_ros.map.store import Landmarks, MapWriter

    with MapWriter(out) as w:
        for ix in range(2):
            for iy in range(2):
                w.add_cell(_grid_cloud(ix, iy, seed=ix * 2 + iy, dim=dim), [ix * CELL, iy * CELL, 0.0],
                           [(ix + 1) * CELL, (iy + 1) * CELL, 1.0])
        c0 = _grid_cloud(0, 0, seed=0, dim=dim)
        w.set_landmarks(Landmarks(c0.means[:20], c0.features[:20], np.arange(20), np.zeros(20, int), np.ones(20)))
        w.finalize({"name": "xfeat", "dim": dim, "input_width": 64, "input_height": 48},
                   [PinholeCamera(50.0, 50.0, 32.0, 24.0, 64, 48)],
                   frame={"geo_origin": {"latitude": 47.0, "longitude": 8.0, "altitude": 400.0}},
                   built_by={"tool": "test/nodes/_harness.py"}, grid=[2, 2])
    return out
