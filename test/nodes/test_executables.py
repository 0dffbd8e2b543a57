"""The node executables as a user runs them: separate processes with --ros-args --params-file, observed over
real DDS from this process; Ctrl-C (SIGINT) ends them cleanly. And hi2gsloc-stack's one-line errors."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from std_msgs.msg import String

from hi2gsloc_ros.nodes.common import LATCHED_QOS

from ._harness import Graph, write_grid_map

ROOT = Path(__file__).resolve().parents[2]
DOMAIN = 66


def _env():
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(DOMAIN)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return env


def _run(args, timeout=60):
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=_env(), capture_output=True, text=True,
                          timeout=timeout)


def test_stack_missing_params_file_is_a_one_line_error():
    r = _run(["-m", "hi2gsloc_ros.nodes.stack", "--params", "no/such.yaml"])
    assert r.returncode == 2
    assert "hi2gsloc-stack: error: parameters file no/such.yaml does not exist" in r.stderr


def test_stack_bad_map_exits_1_naming_the_map(tmp_path):
    r = _run(["-m", "hi2gsloc_ros.nodes.stack", "--params", "config/hi2gsloc.yaml", "--no-bridge",
              "--ros-args", "-p", f"map_dir:={tmp_path / 'missing_map'}"])
    assert r.returncode == 1, r.stderr
    last = [ln for ln in r.stderr.splitlines() if ln.startswith("hi2gsloc-stack: error:")]
    assert last and "map_server: configure failed: cannot load map" in last[0]
    assert "missing_map" in last[0] and "does not exist" in last[0]


def test_standalone_map_server_process_publishes_and_stops_on_sigint(tmp_path):
    map_dir = write_grid_map(tmp_path / "map")
    proc = subprocess.Popen(
        [sys.executable, "-m", "hi2gsloc_ros.nodes.map_server", "--ros-args", "--params-file",
         "config/map_server.yaml", "-p", f"map_dir:={map_dir}"],
        cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    g = Graph(DOMAIN)
    try:
        infos = g.collect(String, "/hi2gsloc/map_info", LATCHED_QOS)
        g.wait_for(lambda: len(infos) >= 1 or proc.poll() is not None, timeout=45, what="map_info from the process")
        assert proc.poll() is None, proc.communicate()[1]
        info = json.loads(infos[0].data)
        assert info["num_cells"] == 4 and info["state"] == "active" and info["shared_in_process"] is False
    finally:
        g.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
            pytest.fail(f"map_server did not stop on SIGINT: {err[-2000:]}")
    assert proc.returncode == 0, err[-2000:]
    assert "Traceback" not in err, err[-2000:]


def test_standalone_node_with_bad_map_exits_1_with_the_reason(tmp_path):
    r = _run(["-m", "hi2gsloc_ros.nodes.sparse_localizer", "--ros-args", "--params-file",
              "config/sparse_localizer.yaml", "-p", f"map_dir:={tmp_path / 'nowhere'}"])
    assert r.returncode == 1, r.stderr[-2000:]
    assert "configure failed" in r.stderr and "nowhere" in r.stderr and "does not exist" in r.stderr
    assert "Traceback" not in r.stderr


def test_stack_cli_runs_the_graph_and_stops_on_sigint(tmp_path):
    """hi2gsloc-stack with the shipped config and a real (tiny, 64-D features so the XFeat localizer accepts it)
    map: all nodes come up in one process, map_info is latched, Ctrl-C exits 0 without a traceback."""
    map_dir = write_grid_map(tmp_path / "map", dim=64)
    proc = subprocess.Popen(
        [sys.executable, "-m", "hi2gsloc_ros.nodes.stack", "--params", "config/hi2gsloc.yaml", "--no-bridge",
         "--ros-args", "-p", f"map_dir:={map_dir}"],
        cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    g = Graph(DOMAIN)
    try:
        infos = g.collect(String, "/hi2gsloc/map_info", LATCHED_QOS)
        g.wait_for(lambda: len(infos) >= 1 or proc.poll() is not None, timeout=60, what="map_info from the stack")
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        info = json.loads(infos[0].data)
        assert info["shared_in_process"] is True and info["map_dir"] == str(map_dir)
        g.wait_for(lambda: g.probe.count_subscribers("/camera/image_raw") >= 1, timeout=30,
                   what="the tracker subscribed")
    finally:
        g.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
            pytest.fail(f"hi2gsloc-stack did not stop on SIGINT: {err[-2000:]}")
    assert proc.returncode == 0, err[-3000:]
    assert "running map_server, tracker" in err
    assert "Traceback" not in err, err[-3000:]


def test_out_of_range_parameter_is_a_one_line_error():
    r = _run(["-m", "hi2gsloc_ros.nodes.dense_refiner", "--ros-args", "-p", "image_buffer_size:=0"])
    assert r.returncode == 2, r.stderr[-2000:]
    assert "error: cannot create the node" in r.stderr and "image_buffer_size" in r.stderr
    assert "Traceback" not in r.stderr
