"""The localizing nodes warm their localizer up in on_configure (localize.warm_up.warm_up_localizer): the
render backend is chosen (with its reason) and its kernels are loaded, one render and one XFeat extraction run,
so that no node pays for them on its first image; a configured render backend that cannot run fails the
configure transition with the reason instead of failing every image. Real nodes, a real (tiny) map, the real
XFeat weights; the first-query times with and without warm-up are in benchmarks/results/gpu_smoke_dry_run.md."""

import pytest
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter

import hi2gsloc_ros.localize.warm_up as wu
from hi2gsloc_ros.nodes.sparse_localizer import SparseLocalizerNode
from hi2gsloc_ros.render import backend_numba as rn

from ._harness import Graph, write_grid_map

DOMAIN = 63


@pytest.fixture(scope="module")
def map_dir(tmp_path_factory):
    return write_grid_map(tmp_path_factory.mktemp("warmup") / "map", dim=64)


@pytest.fixture
def graph():
    g = Graph(DOMAIN)
    yield g
    g.close()


def _node(graph, map_dir, **params):
    overrides = [Parameter("map_dir", value=str(map_dir)), Parameter("autostart", value=False)]
    overrides += [Parameter(k, value=v) for k, v in params.items()]
    return graph.add(SparseLocalizerNode(context=graph.ctx, parameter_overrides=overrides))


def test_configure_warms_the_localizer_up(graph, map_dir, monkeypatch):
    lines = []
    real = wu.warm_up_localizer

    def recording(localizer):  # the real warm-up; only its log line is kept for the assertions
        lines.append(real(localizer))
        return lines[-1]

    monkeypatch.setattr(wu, "warm_up_localizer", recording)
    node = _node(graph, map_dir)
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS, node.error
    assert len(lines) == 1
    line = lines[0]
    # CPU tensors, no gradient: numba, its kernels loaded now (not on the first image).
    assert line.startswith("render backend 'numba' on cpu (auto: tensors on the CPU, no gradient needed) ready in")
    assert len(rn._blend_tiles.signatures) == 1 and len(rn._project.signatures) >= 1
    assert "features (xfeat) at 64x48 in" in line


def test_a_backend_that_cannot_run_fails_configure_with_the_reason(graph, map_dir):
    node = _node(graph, map_dir, **{"localizer.render_backend": "gsplat"})
    assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
    assert "backend 'gsplat' renders CUDA tensors, the tensors are on cpu" in node.error
    assert node.localizer is None and node.state == "failed"
