"""The launch file (parsed with ast: `launch` is not installable from PyPI), the console scripts it names, and
the config files: every key of every node section is a declared parameter of that node, loaded through the
real --params-file path."""

import ast
import importlib
from pathlib import Path

import pytest
import rclpy
import yaml

from hi2gsloc_ros.nodes.dense_refiner import DenseRefinerNode
from hi2gsloc_ros.nodes.map_server import MapServer
from hi2gsloc_ros.nodes.sparse_localizer import SparseLocalizerNode
from hi2gsloc_ros.nodes.stack import _bridge_class, _flatten
from hi2gsloc_ros.nodes.tracker import TrackerNode

ROOT = Path(__file__).resolve().parents[2]
DOMAIN = 65


def _console_scripts() -> dict[str, str]:
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict):
            for k, v in zip(node.keys, node.values):
                if isinstance(k, ast.Constant) and k.value == "console_scripts":
                    entries = [ast.literal_eval(e) for e in v.elts]
                    return {e.split("=")[0].strip(): e.split("=")[1].strip() for e in entries}
    raise AssertionError("setup.py has no console_scripts")


def _launch_nodes() -> list[dict]:
    tree = ast.parse((ROOT / "launch" / "hi2gsloc.launch.py").read_text())
    consts = {t.id: n.value.value for n in tree.body if isinstance(n, ast.Assign) and isinstance(n.value, ast.Constant)
              for t in n.targets if isinstance(t, ast.Name)}  # module constants such as PACKAGE
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "Node":
            kw = {k.arg: k.value for k in node.keywords}
            d = {k: v.value for k, v in kw.items() if isinstance(v, ast.Constant)}
            d.update({k: consts[v.id] for k, v in kw.items() if isinstance(v, ast.Name) and v.id in consts})
            d["_parameters"] = kw.get("parameters")
            out.append(d)
    return out


def test_launch_file_names_real_executables():
    scripts = _console_scripts()
    nodes = _launch_nodes()
    assert {n["executable"] for n in nodes} == {"map_server", "tracker", "mavlink_bridge"}  # the stack's default
    for n in nodes:
        assert n["package"] == "hi2gsloc_ros"
        assert n["name"] == n["executable"]  # the node name the config sections use
        target = scripts[n["executable"]]
        mod, func = target.split(":")
        assert callable(getattr(importlib.import_module(mod), func)), target
        assert n["_parameters"] is not None  # every node gets the parameters file
    assert "hi2gsloc-stack" in scripts and scripts["hi2gsloc-stack"] == "hi2gsloc_ros.nodes.stack:main"
    src = (ROOT / "launch" / "hi2gsloc.launch.py").read_text()
    assert '"config", "hi2gsloc.yaml"' in src and (ROOT / "config" / "hi2gsloc.yaml").is_file()
    # setup.py installs launch/ and config/ into share/ (what get_package_share_directory finds)
    setup_src = (ROOT / "setup.py").read_text()
    assert 'glob("launch/*.launch.py")' in setup_src and 'glob("config/*.yaml")' in setup_src


@pytest.fixture
def ctx():
    c = rclpy.Context()
    rclpy.init(context=c, domain_id=DOMAIN)
    yield c
    rclpy.try_shutdown(context=c)


NODE_FILES = [("map_server", MapServer, "map_server.yaml"), ("sparse_localizer", SparseLocalizerNode,
              "sparse_localizer.yaml"), ("dense_refiner", DenseRefinerNode, "dense_refiner.yaml"),
              ("tracker", TrackerNode, "tracker.yaml")]


@pytest.mark.parametrize("name, cls, fname", NODE_FILES)
def test_node_config_files_load_through_params_file(ctx, name, cls, fname):
    path = ROOT / "config" / fname
    section = _flatten(yaml.safe_load(path.read_text())[name]["ros__parameters"])
    node = cls(context=ctx, cli_args=["--ros-args", "--params-file", str(path)])
    try:
        for key, value in section.items():
            assert node.has_parameter(key), f"{fname}: {key} is not a parameter of {name}"
            got = node.get_parameter(key).value
            assert (list(got) if isinstance(got, (list, tuple)) or hasattr(got, "tolist") else got) == value, key
            assert node.describe_parameter(key).description, f"{key} has no description"
    finally:
        node.destroy_node()


@pytest.mark.parametrize("name, cls", [(n, c) for n, c, _ in NODE_FILES] + [("mavlink_bridge", None)])
def test_stack_config_sections_are_declared_parameters(ctx, name, cls):
    cls = cls or _bridge_class()
    assert cls is not None, "the stack does not find the MAVLink bridge node class"  # part of the package
    doc = yaml.safe_load((ROOT / "config" / "hi2gsloc.yaml").read_text())
    path = str(ROOT / "config" / "hi2gsloc.yaml")
    node = cls(context=ctx, cli_args=["--ros-args", "--params-file", path])
    try:
        own = _flatten(doc[name]["ros__parameters"])
        for key in own:
            assert node.has_parameter(key), f"hi2gsloc.yaml {name}.{key} is not a parameter of {name}"
        # /** keys reach the nodes that declare them (map_dir, localizer.* for the localizing nodes)
        common = _flatten(doc["/**"]["ros__parameters"])
        if name in ("sparse_localizer", "dense_refiner", "tracker"):
            for key, value in common.items():
                assert node.get_parameter(key).value == value, key
    finally:
        node.destroy_node()


def test_parameter_ranges_are_declared(ctx):
    node = DenseRefinerNode(context=ctx)
    try:
        d = node.describe_parameter("image_buffer_size")
        assert d.integer_range[0].from_value == 1 and d.integer_range[0].to_value == 1000
        d = node.describe_parameter("rotation_sigma_floor_deg")
        assert d.floating_point_range[0].to_value == 180.0
        assert node.describe_parameter("localizer.dense.num_iterations").description.startswith(
            "localize.config.LocalizerConfig")
    finally:
        node.destroy_node()
