"""map_server over real DDS with a real (tiny, 2 x 2 cells) map written by MapWriter and read by MapStore:
lifecycle with bad maps, latched map_info for a late subscriber, paging by pose under a budget, diagnostics."""

import json
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from std_msgs.msg import String

from hi2gsloc_ros.nodes.common import LATCHED_QOS, POSE_QOS, SharedResources
from hi2gsloc_ros.nodes.conversions import ERROR, OK
from hi2gsloc_ros.nodes.map_server import MapServer

from ._harness import Graph, write_grid_map

DOMAIN = 63


@pytest.fixture(scope="module")
def map_dir(tmp_path_factory) -> Path:
    return write_grid_map(tmp_path_factory.mktemp("maps") / "grid_map")


@pytest.fixture
def graph():
    g = Graph(DOMAIN)
    yield g
    g.close()


def _node(graph, map_dir, shared=None, **params):
    ov = [Parameter("map_dir", value=str(map_dir))] + [Parameter(k, value=v) for k, v in params.items()]
    return graph.add(MapServer(shared=shared, context=graph.ctx, parameter_overrides=ov))


def _diag(graph, diag, check):
    for arr in reversed(graph.snapshot(diag)):
        for st in arr.status:
            if st.name == f"map_server: {check}":
                return st
    return None


def test_missing_map_dir_fails_configure_with_reason_in_diagnostics(graph, tmp_path):
    diag = graph.collect(DiagnosticArray, "/diagnostics", POSE_QOS)
    node = _node(graph, tmp_path / "nope", diagnostics_period_s=0.2)
    assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
    assert "map directory does not exist" in node.error and str(tmp_path / "nope") in node.error
    graph.wait_for(lambda: (s := _diag(graph, diag, "map")) is not None and s.level == ERROR, what="diag ERROR")
    assert "map directory does not exist" in _diag(graph, diag, "map").message
    # still unconfigured: a later configure with a fixed parameter can succeed
    assert node._state_machine.current_state[1] == "unconfigured"


def test_truncated_cell_file_fails_configure_naming_the_file(graph, map_dir, tmp_path):
    import shutil

    bad = tmp_path / "bad_map"
    shutil.copytree(map_dir, bad)
    cell = sorted((bad / "cells").glob("*.ply"))[0]
    cell.write_bytes(cell.read_bytes()[:-10])
    node = _node(graph, bad)
    assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
    assert cell.name in node.error and "truncated" in node.error


def test_empty_map_dir_parameter_is_explained(graph):
    node = graph.add(MapServer(context=graph.ctx))
    assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
    assert "map_dir is empty" in node.error


def test_map_info_latched_paging_by_pose_and_budget(graph, map_dir):
    shared = SharedResources()
    cell_bytes = None
    node = _node(graph, map_dir, shared=shared, paging_radius_m=2.0, diagnostics_period_s=0.2)
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    assert shared.map_store is node.store  # the stack's nodes get this very object
    node.store.load_cell(0)
    cell_bytes = node.store.resident_bytes  # what one cell counts against the budget (its arrays and ViewIndex)
    node.store.clear_cache()
    assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS

    # Late subscriber: the latched map_info arrives anyway.
    infos = graph.collect(String, "/hi2gsloc/map_info", LATCHED_QOS)
    diag = graph.collect(DiagnosticArray, "/diagnostics", POSE_QOS)
    graph.wait_for(lambda: len(infos) >= 1, what="latched map_info")
    info = json.loads(infos[0].data)
    assert info["num_cells"] == 4 and len(info["cells"]) == 4 and info["state"] == "active"
    assert info["bounds_min"] == [0.0, 0.0, 0.0] and info["bounds_max"] == [20.0, 20.0, 1.0]
    assert info["geo_origin"] == {"latitude": 47.0, "longitude": 8.0, "altitude": 400.0}
    assert info["extractor"]["name"] == "xfeat" and info["training_camera"]["width"] == 64
    assert info["resident_bytes"] == 0 and info["paged_cells"] == [] and info["shared_in_process"] is True

    pose_pub = graph.publisher(PoseWithCovarianceStamped, "/hi2gsloc/pose", POSE_QOS)
    graph.wait_matched(pose_pub)
    m = PoseWithCovarianceStamped()
    m.header.frame_id = "map"
    m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z = 15.0, 5.0, 40.0  # over cell (1, 0)
    m.pose.pose.orientation.w = 1.0
    pose_pub.publish(m)
    graph.wait_for(lambda: len(infos) >= 2, what="map_info after paging")
    info = json.loads(graph.snapshot(infos)[-1].data)
    cid = node.store.cells_near(np.array([15.0, 5.0, 1.0]), 2.0)  # horizontal paging: z clamped to the map
    assert info["paged_cells"] == sorted(cid) and len(cid) == 1
    assert info["resident_bytes"] == cell_bytes and info["loaded_cells"] == cid
    # the same pose again changes nothing: no new map_info
    pose_pub.publish(m)
    graph.wait_for(lambda: node.stats.counts["poses"] == 2, what="second pose")
    graph.wait_for(lambda: node._worker.idle(), what="paging idle")
    assert len(infos) == 2
    graph.wait_for(lambda: (s := _diag(graph, diag, "map")) is not None and s.level == OK
                   and dict((kv.key, kv.value) for kv in s.values).get("resident_bytes") == str(cell_bytes),
                   what="diagnostics with resident bytes")

    # cleanup releases the store, also from the shared resources
    assert node.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
    assert node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS
    assert node.store is None and shared.map_store is None


def test_budget_keeps_resident_memory_bounded(graph, map_dir):
    node = _node(graph, map_dir, paging_radius_m=2.0)
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    node.store.load_cell(0)
    one = node.store.resident_bytes  # one cell, as the budget counts it
    node.release()
    # budget of 1.5 cells: paging through all four cells never keeps more than one resident
    node2 = graph.add(MapServer(context=graph.ctx, parameter_overrides=[
        Parameter("map_dir", value=str(map_dir)), Parameter("paging_radius_m", value=2.0),
        Parameter("memory_budget_mb", value=1.5 * one / 2**20)]))
    # two MapServer nodes with one name in one graph would clash on services: destroy the first one
    graph.nodes.remove(node)
    graph.executor.remove_node(node)
    node.destroy_node()
    assert node2.trigger_configure() == TransitionCallbackReturn.SUCCESS
    assert node2.trigger_activate() == TransitionCallbackReturn.SUCCESS
    pose_pub = graph.publisher(PoseWithCovarianceStamped, "/hi2gsloc/pose", POSE_QOS)
    graph.wait_matched(pose_pub)
    for k, (x, y) in enumerate([(5, 5), (15, 5), (5, 15), (15, 15)], start=1):
        m = PoseWithCovarianceStamped()
        m.pose.pose.position.x, m.pose.pose.position.y = float(x), float(y)
        m.pose.pose.orientation.w = 1.0
        pose_pub.publish(m)
        graph.wait_for(lambda k=k: node2.stats.counts["poses"] == k and node2._worker.idle(), what=f"pose {k}")
        assert node2.store.resident_bytes <= 1.5 * one
        assert len(node2.store.loaded_cell_ids) == 1
    assert node2.stats.counts["paging_changes"] == 4
