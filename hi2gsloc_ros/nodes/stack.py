"""hi2gsloc-stack: the whole node graph in one process (the onboard default).

    hi2gsloc-stack --params config/hi2gsloc.yaml [--no-bridge] [--ros-args ...]

map_server, tracker (or the cold-only sparse_localizer + dense_refiner) and mavlink_bridge run
in one MultiThreadedExecutor and still talk over the same topics, so everything outside sees the same graph
as with one process per node. What they share in memory: the MapStore (opened once by map_server), one
Localizer (one feature extractor and detector), and the sparse -> dense handoff of features by image stamp.
The stack configures and activates the lifecycle nodes itself, in dependency order; a failed configure
(e.g. a bad map) ends the program with exit code 1 and the reason.

The parameters file is the standard ROS one (``node_name: {ros__parameters: {...}}`` and ``/**``), given to every
node with --params-file. Its optional ``hi2gsloc_stack`` section lists which nodes to run (``nodes: [...]``).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import threading
import traceback
from pathlib import Path
from typing import Any

import rclpy
import yaml
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.parameter import Parameter

from hi2gsloc_ros.nodes.common import SharedResources, shutdown_executor, spin_until
from hi2gsloc_ros.nodes.dense_refiner import DenseRefinerNode
from hi2gsloc_ros.nodes.map_server import MapServer
from hi2gsloc_ros.nodes.sparse_localizer import SparseLocalizerNode
from hi2gsloc_ros.nodes.tracker import TrackerNode

# The nodes the stack can run; the default graph tracks at camera rate (tracker) and feeds the autopilot. The
# cold-only graph (sparse_localizer + dense_refiner: one full relocalization per image) remains selectable.
KNOWN_NODES = ("map_server", "sparse_localizer", "dense_refiner", "tracker", "mavlink_bridge")
DEFAULT_NODES = ("map_server", "tracker", "mavlink_bridge")
STACK_SECTION = "hi2gsloc_stack"


class StackError(RuntimeError):
    pass


def _bridge_class():
    """The MAVLink bridge's node class, or None when its module is absent (it is developed separately)."""
    try:
        mod = importlib.import_module("hi2gsloc_ros.nodes.mavlink_bridge")
    except ImportError:
        return None
    for name in ("MavlinkBridgeNode", "MavlinkBridge", "MAVLinkBridgeNode"):
        cls = getattr(mod, name, None)
        if cls is not None:
            return cls
    return None


def stack_nodes_from_params(params_file: str | None) -> list[str]:
    if not params_file:
        return list(DEFAULT_NODES)
    try:
        doc = yaml.safe_load(Path(params_file).read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise StackError(f"cannot read parameters file {params_file}: {e}") from e
    section = (doc.get(STACK_SECTION) or {}).get("ros__parameters") or {}
    nodes = section.get("nodes", list(DEFAULT_NODES))
    unknown = [n for n in nodes if n not in KNOWN_NODES]
    if unknown:
        raise StackError(f"{params_file}: unknown nodes {unknown} in {STACK_SECTION}.nodes (known: {KNOWN_NODES})")
    return list(nodes)


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        name = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict):
            out.update(_flatten(v, name))
        else:
            out[name] = v
    return out


def overrides_from_params(params: dict | None, node_name: str) -> list[Parameter]:
    """Parameter overrides for ``node_name`` from a dict shaped like the YAML file: ``{"/**": {...},
    "<node>": {...}}`` (each optionally wrapped in ``ros__parameters``); node-specific values win."""
    merged: dict[str, Any] = {}
    for key in ("/**", node_name):
        sec = (params or {}).get(key) or {}
        if not isinstance(sec, dict):
            raise StackError(f"stack parameters: section {key!r} must be a mapping, got {sec!r}")
        merged.update(_flatten(sec.get("ros__parameters", sec)))
    return [Parameter(k, value=v) for k, v in merged.items()]


class Stack:
    """The nodes of one process, their shared resources and an executor. Usable from tests and the replay:
    ``Stack(params_file, params={...}, context=ctx).start()`` ... ``.stop()``.

    ``params`` (optional) is applied on top of ``params_file``: the same layout as the YAML
    (``{"nodes": [...], "/**": {...}, "map_server": {...}, ...}``, nested dicts = dotted names). A key that is
    not a declared parameter of its node is an error (a typo must not be ignored silently)."""

    def __init__(self, params_file: str | None = None, *, params: dict | None = None, context=None,
                 nodes: list[str] | None = None, num_threads: int = 4, params_file_in_context: bool = False):
        self.params_file = params_file
        self.context = context
        self.shared = SharedResources()
        if nodes is not None:
            names = list(nodes)
        elif params and "nodes" in params:
            names = list(params["nodes"])
        else:
            names = stack_nodes_from_params(params_file)
        unknown = [n for n in names if n not in KNOWN_NODES]
        if unknown:
            raise StackError(f"unknown nodes {unknown} (known: {KNOWN_NODES})")
        if "tracker" in names and ({"sparse_localizer", "dense_refiner"} & set(names)):
            raise StackError("run either tracker or sparse_localizer + dense_refiner: both publish the validity "
                             "record of every image")
        # params_file_in_context: main() passed the file to rclpy.init with the user's --ros-args, so that a
        # command-line -p overrides the file (node-local --params-file would win over global -p).
        cli = ["--ros-args", "--params-file", str(params_file)] if params_file and not params_file_in_context else None
        self.nodes: dict[str, Any] = {}
        factories = {"map_server": MapServer, "sparse_localizer": SparseLocalizerNode,
                     "dense_refiner": DenseRefinerNode, "tracker": TrackerNode}
        bridge = _bridge_class()
        self.skipped: dict[str, str] = {}
        for n in names:
            if n == "mavlink_bridge":
                if bridge is None:
                    self.skipped[n] = "hi2gsloc_ros.nodes.mavlink_bridge is not available"
                    continue
                factory = bridge
            else:
                factory = factories[n]
            ov = overrides_from_params(params, n)
            kw: dict[str, Any] = {"context": context, "cli_args": cli, "parameter_overrides": ov}
            if n in factories:
                kw["shared"] = self.shared
            try:
                node = factory(**kw)
            except Exception as e:  # e.g. a value out of its declared range, a wrong type
                self._destroy_nodes()
                raise StackError(f"{n}: cannot create the node: {type(e).__name__}: {e}") from e
            self.nodes[n] = node
            explicit = overrides_from_params({k: v for k, v in (params or {}).items() if k == n}, n)
            undeclared = [p.name for p in explicit if not node.has_parameter(p.name)]
            if undeclared:
                self._destroy_nodes()
                raise StackError(f"{n}: unknown parameter(s) {undeclared}")
        self.executor: MultiThreadedExecutor | None = MultiThreadedExecutor(num_threads=num_threads, context=context)
        for node in self.nodes.values():
            self.executor.add_node(node)
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()

    def configure_and_activate(self) -> None:
        """Configure then activate every lifecycle node in order (map first: the others share its MapStore)."""
        for name, node in self.nodes.items():
            if not isinstance(node, LifecycleNode):
                continue
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                raise StackError(f"{name}: configure failed: {getattr(node, 'error', '') or 'see its log'}")
        for name, node in self.nodes.items():
            if isinstance(node, LifecycleNode) and node.trigger_activate() != TransitionCallbackReturn.SUCCESS:
                raise StackError(f"{name}: activate failed")

    def start(self) -> Stack:
        """Configure, activate and spin in a background thread (tests); ``stop`` ends it."""
        self.configure_and_activate()
        self._thread = threading.Thread(target=self._spin, name="hi2gsloc_stack", daemon=True)
        self._thread.start()
        return self

    def _spin(self) -> None:
        try:
            spin_until(self.executor, self._stopping)
        except ExternalShutdownException:
            pass

    def stop(self) -> None:
        """Stop the spin thread, shut the executor down, then shut the lifecycle nodes down (their workers stop
        after the current item, resources are released) and destroy them. Safe to call twice. The executor goes
        first: releasing a node destroys its subscriptions, and rclpy's executor raises InvalidHandle
        ("destruction was requested") when it meets one while building its wait set in another thread (seen once
        in the flood test's teardown). The spin thread ends before the executor shuts down (``spin_until``), and
        its thread pool finishes the callbacks it runs (``shutdown_executor``)."""
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(10.0)
            self._thread = None
        if self.executor is not None:
            shutdown_executor(self.executor, 5.0)
            self._report_unretrieved_callback_errors()
        for node in reversed(list(self.nodes.values())):
            if isinstance(node, LifecycleNode):
                try:
                    node.trigger_shutdown()
                except Exception:  # noqa: BLE001 - already finalized, or the context is gone
                    pass
            rel = getattr(node, "release", None)
            if rel is not None:
                rel()
        self._destroy_nodes()

    def _report_unretrieved_callback_errors(self) -> None:
        """rclpy's MultiThreadedExecutor raises a callback's exception at its next spin_once; for a callback that
        ended after the last one, that never happens and rclpy prints an anonymous "The following exception was
        never retrieved" when the task is collected. Retrieve them here and log each with where it was raised."""
        for task in list(getattr(self.executor, "_futures", [])):
            err = task.exception() if task.done() else None
            if err is None:
                continue
            frames = traceback.extract_tb(err.__traceback__)
            ours = [f for f in frames if "hi2gsloc_ros" in f.filename]  # our callback, not rclpy's internals
            picked = ours[-1:] + [f for f in frames[-1:] if not ours or f is not ours[-1]]
            at = "".join(f" at {Path(f.filename).name}:{f.lineno} in {f.name}" for f in picked)
            rclpy.logging.get_logger("hi2gsloc_stack").warning(
                f"a callback ended while the stack was stopping: {type(err).__name__}: {err}{at}")

    def _destroy_nodes(self) -> None:
        for node in self.nodes.values():
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001
                pass
        self.nodes = {}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = []
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        argv, ros_args = argv[:i], argv[i:]
    ap = argparse.ArgumentParser(prog="hi2gsloc-stack", description=__doc__.split("\n\n")[0])
    ap.add_argument("--params", help="ROS parameters YAML for all nodes (e.g. config/hi2gsloc.yaml)")
    ap.add_argument("--no-bridge", action="store_true", help="do not run the MAVLink bridge")
    a = ap.parse_args(argv)
    if a.params and not Path(a.params).is_file():
        print(f"hi2gsloc-stack: error: parameters file {a.params} does not exist", file=sys.stderr)
        return 2
    file_args = ["--ros-args", "--params-file", a.params] if a.params else []
    rclpy.init(args=["hi2gsloc-stack", *file_args, *ros_args])
    stack = None
    try:
        nodes = stack_nodes_from_params(a.params)
        if a.no_bridge:
            nodes = [n for n in nodes if n != "mavlink_bridge"]
        stack = Stack(a.params, nodes=nodes, params_file_in_context=True)
        for n, why in stack.skipped.items():
            print(f"hi2gsloc-stack: {n} not started: {why}", file=sys.stderr)
        stack.configure_and_activate()
        print(f"hi2gsloc-stack: running {', '.join(stack.nodes)} (Ctrl-C to stop)", file=sys.stderr)
        stack.executor.spin()
    except StackError as e:
        print(f"hi2gsloc-stack: error: {e}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if stack is not None:
            stack.stop()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
