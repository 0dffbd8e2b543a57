"""The layer rule of docs/ARCHITECTURE.md, checked on the source of every module under hi2gsloc_ros/.

Every import is read with ``ast`` wherever it stands (module top, inside functions, under ``TYPE_CHECKING``), and
so is ``importlib.import_module("...")`` with a literal name. Three rules:
- layers: a module imports its own package and packages of strictly lower rank (RANK below); the modules at the
  package root (``hi2gsloc_ros/__init__.py``, ``settings.py``) import nothing from the package and any layer may
  import them;
- ROS: rclpy and ROS message / launch / rosbag2 packages are imported only in ``nodes`` and the layers above it;
- no import cycles between modules.
A failure lists each offending import as ``path:line: module (layer) imports target (layer): source line``.
"""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

PACKAGE = "hi2gsloc_ros"
PACKAGE_DIR = Path(__file__).resolve().parents[1] / PACKAGE

# Lower rank first; a package may import only packages of strictly lower rank (same rank: not each other).
RANK = {
    "geometry": 0,
    "render": 1,
    "map": 2,
    "localize": 3,
    "formats": 4,
    "mapping": 5,
    "mavlink": 5,
    "synthetic": 6,
    "nodes": 6,
    "evaluation": 7,
    "cli": 8,
}
ROOT_LAYER = "root"  # modules directly in hi2gsloc_ros/: below every layer, importing nothing from the package
ROS_LAYERS = {"nodes"} | {name for name, rank in RANK.items() if rank > RANK["nodes"]}
ROS_MODULE = re.compile(
    r"^(rclpy|rcl_\w+|rmw\w*|rosidl\w*|rosbag2\w*|launch|launch_\w+|ament_index_python|\w+_msgs|\w+_srvs"
    r"|\w+_interfaces)$"
)


@dataclass(frozen=True)
class Import:
    module: str  # the importing module (dotted)
    path: str  # its file, relative to the repository
    line: int
    target: str  # the imported dotted name as written (absolute), e.g. "hi2gsloc_ros.render.rasterizer.render"
    source: str  # the source line, for the failure message

    def where(self) -> str:
        return f"{self.path}:{self.line}: {self.module}"


def module_name(path: Path, package_dir: Path) -> str:
    rel = path.relative_to(package_dir.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def package_sources(package_dir: Path = PACKAGE_DIR) -> dict[str, tuple[str, str]]:
    """module name -> (path relative to the repository, source) for every .py file of the package."""
    out = {}
    for path in sorted(package_dir.rglob("*.py")):
        if "__pycache__" in path.parts:
            continue
        out[module_name(path, package_dir)] = (str(path.relative_to(package_dir.parent)), path.read_text())
    return out


def _string_arg(call: ast.Call) -> str | None:
    """The literal module name of ``importlib.import_module("x")`` / ``import_module("x")`` / ``__import__("x")``."""
    f = call.func
    name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
    if name not in ("import_module", "__import__") or not call.args:
        return None
    arg = call.args[0]
    return arg.value if isinstance(arg, ast.Constant) and isinstance(arg.value, str) else None


def imports_of(module: str, path: str, source: str, is_package: bool) -> list[Import]:
    """Every import in the module's source, at any depth, with relative imports made absolute."""
    tree = ast.parse(source, filename=path)
    lines = source.splitlines()
    base = module.split(".") if is_package else module.split(".")[:-1]
    out = []

    def add(node: ast.AST, target: str) -> None:
        out.append(Import(module, path, node.lineno, target, lines[node.lineno - 1].strip()))

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(node, alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                anchor = base[: len(base) - (node.level - 1)]
                prefix = ".".join(anchor + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            for alias in node.names:
                # "from pkg import name" imports the submodule pkg.name when there is one, else pkg itself.
                add(node, prefix if alias.name == "*" else f"{prefix}.{alias.name}")
        elif isinstance(node, ast.Call):
            name = _string_arg(node)
            if name is not None:
                add(node, name)
    return out


def resolve(target: str, modules: set[str]) -> str | None:
    """The package module that importing ``target`` loads (its longest known prefix), None outside the package."""
    parts = target.split(".")
    for n in range(len(parts), 0, -1):
        name = ".".join(parts[:n])
        if name in modules:
            return name
    return None


@dataclass
class Graph:
    sources: dict[str, tuple[str, str]]  # module -> (path, source)
    layer: dict[str, str]  # module -> its package under hi2gsloc_ros, or ROOT_LAYER
    imports: list[Import]  # every import, package-internal or not
    edges: dict[str, dict[str, Import]]  # module -> imported package module -> the first import of it

    def describe(self, module: str) -> str:
        layer = self.layer[module]
        return f"{module} ({layer}, rank {RANK[layer]})" if layer in RANK else f"{module} ({layer})"


def build_graph(sources: dict[str, tuple[str, str]]) -> Graph:
    modules = set(sources)
    layer = {}
    for module, (path, _) in sources.items():
        parts = Path(path).parts  # ("hi2gsloc_ros", "render", "rasterizer.py") or ("hi2gsloc_ros", "settings.py")
        layer[module] = ROOT_LAYER if len(parts) == 2 else parts[1]
    imports: list[Import] = []
    edges: dict[str, dict[str, Import]] = {m: {} for m in modules}
    for module, (path, source) in sources.items():
        for imp in imports_of(module, path, source, path.endswith("__init__.py")):
            imports.append(imp)
            dst = resolve(imp.target, modules)
            if dst is not None and dst != module:
                edges[module].setdefault(dst, imp)
    return Graph(sources, layer, imports, edges)


def layer_violations(graph: Graph) -> list[str]:
    out = []
    for module, targets in sorted(graph.edges.items()):
        src = graph.layer[module]
        for dst_module, imp in sorted(targets.items()):
            dst = graph.layer[dst_module]
            if src == ROOT_LAYER:
                ok = dst_module == PACKAGE
            elif dst == ROOT_LAYER or dst == src:
                ok = True
            else:
                ok = RANK[dst] < RANK[src]
            if not ok:
                out.append(f"{imp.where()} ({src}) imports {graph.describe(dst_module)}: {imp.source}")
    return out


def ros_violations(graph: Graph) -> list[str]:
    out = []
    for imp in graph.imports:
        layer = graph.layer[imp.module]
        top = imp.target.split(".")[0]
        if layer not in ROS_LAYERS and ROS_MODULE.match(top):
            out.append(f"{imp.where()} ({layer}) imports ROS package {top}: {imp.source}")
    return sorted(out)


def strongly_connected(edges: dict[str, dict[str, Import]]) -> list[list[str]]:
    """Tarjan's strongly connected components of more than one module (the import cycles)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    comps: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, {}):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(comps)


def cycle_violations(graph: Graph) -> list[str]:
    out = []
    for comp in strongly_connected(graph.edges):
        members = set(comp)
        inner = [imp for m in comp for dst, imp in sorted(graph.edges[m].items()) if dst in members]
        out.append(f"import cycle between {', '.join(comp)}:\n" + "\n".join(
            f"    {imp.where()} imports {resolve(imp.target, members)}: {imp.source}" for imp in inner))
    return out


@pytest.fixture(scope="module")
def graph() -> Graph:
    return build_graph(package_sources())


def _fail_with(violations: list[str], rule: str) -> None:
    if violations:
        pytest.fail(f"{rule} (docs/ARCHITECTURE.md), {len(violations)} violation(s):\n" + "\n".join(violations),
                    pytrace=False)


def test_every_package_has_a_rank(graph):
    unranked = sorted(set(graph.layer.values()) - set(RANK) - {ROOT_LAYER})
    assert not unranked, f"packages without a layer rank: {unranked}; add them to docs/ARCHITECTURE.md and RANK"


def test_imports_follow_the_layers(graph):
    _fail_with(layer_violations(graph), "a module imports its own package and packages of strictly lower rank")


def test_no_ros_below_the_nodes(graph):
    _fail_with(ros_violations(graph), f"rclpy and ROS message packages only in {sorted(ROS_LAYERS)}")


def test_no_import_cycles(graph):
    _fail_with(cycle_violations(graph), "no import cycles between modules")


def test_the_graph_reads_the_whole_package(graph):
    # Guards the checks above against passing on an empty graph (a wrong package path, a parser that sees nothing).
    assert {"hi2gsloc_ros", "hi2gsloc_ros.geometry.poses", "hi2gsloc_ros.nodes.stack"} <= set(graph.sources)
    assert sum(len(t) for t in graph.edges.values()) > len(graph.sources)


def _fake_package(tmp_path: Path, files: dict[str, str]) -> Graph:
    for rel, text in files.items():
        p = tmp_path / PACKAGE / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return build_graph(package_sources(tmp_path / PACKAGE))


def test_checker_reports_upward_ros_and_cyclic_imports(tmp_path):
    g = _fake_package(tmp_path, {
        "__init__.py": "",
        "settings.py": "import dataclasses\n",
        "geometry/__init__.py": "",
        "geometry/a.py": "from hi2gsloc_ros.geometry import b\nfrom hi2gsloc_ros import settings\n",
        "geometry/b.py": "def f():\n    from .a import x  # lazy, relative\n    import rclpy\n",
        "render/__init__.py": "",
        "render/r.py": "import importlib\nimportlib.import_module('hi2gsloc_ros.nodes.n')\n",
        "mapping/__init__.py": "",
        "mapping/m.py": "from hi2gsloc_ros.mavlink.v import y\n",  # same rank, other package
        "mavlink/__init__.py": "",
        "mavlink/v.py": "from hi2gsloc_ros.geometry.a import x\n",
        "nodes/__init__.py": "",
        "nodes/n.py": "import rclpy\nfrom std_msgs.msg import String\nfrom hi2gsloc_ros.geometry.a import x\n",
    })
    layers = layer_violations(g)
    assert len(layers) == 2, layers
    assert any("render/r.py:2: hi2gsloc_ros.render.r (render) imports hi2gsloc_ros.nodes.n" in v for v in layers)
    assert any("mapping/m.py:1:" in v and "hi2gsloc_ros.mavlink.v (mavlink, rank 5)" in v for v in layers)
    ros = ros_violations(g)
    assert len(ros) == 1 and "geometry/b.py:3: hi2gsloc_ros.geometry.b (geometry) imports ROS package rclpy" in ros[0]
    cycles = cycle_violations(g)
    assert len(cycles) == 1 and cycles[0].startswith("import cycle between hi2gsloc_ros.geometry.a, "
                                                     "hi2gsloc_ros.geometry.b:"), cycles
    assert "geometry/b.py:2: hi2gsloc_ros.geometry.b imports hi2gsloc_ros.geometry.a" in cycles[0]


def test_checker_keeps_root_modules_free_of_the_package(tmp_path):
    g = _fake_package(tmp_path, {
        "__init__.py": "from hi2gsloc_ros.geometry import a\n",
        "settings.py": "from hi2gsloc_ros import __version__\n",
        "geometry/__init__.py": "",
        "geometry/a.py": "",
    })
    layers = layer_violations(g)
    assert layers == ["hi2gsloc_ros/__init__.py:1: hi2gsloc_ros (root) imports hi2gsloc_ros.geometry.a "
                      "(geometry, rank 0): from hi2gsloc_ros.geometry import a"], layers
