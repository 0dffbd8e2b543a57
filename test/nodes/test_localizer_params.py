"""The localizer.* parameters of the localizing nodes: every field of every section of LocalizerConfig is a
declared parameter localizer.<section>.<field>, and parameter files written for the flat names of earlier
releases still configure the same fields."""

import pytest
import rclpy
from rclpy.parameter import Parameter

from hi2gsloc_ros.localize.config import LocalizerConfig
from hi2gsloc_ros.nodes.dense_refiner import DenseRefinerNode
from hi2gsloc_ros.nodes.localizer_base import localizer_config_from_params

DOMAIN = 66


@pytest.fixture
def ctx():
    c = rclpy.Context()
    rclpy.init(context=c, domain_id=DOMAIN)
    yield c
    rclpy.try_shutdown(context=c)


def _leaves(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def test_every_config_field_is_a_parameter(ctx):
    node = DenseRefinerNode(context=ctx)
    try:
        for name, default in _leaves(LocalizerConfig().to_dict()):
            assert node.has_parameter(f"localizer.{name}"), name
            assert node.get_parameter(f"localizer.{name}").value == default, name
        assert not node.has_parameter("localizer.num_dense_iterations")  # legacy names only when given
    finally:
        node.destroy_node()


def test_nested_and_legacy_parameters_configure_the_localizer(ctx):
    node = DenseRefinerNode(context=ctx, parameter_overrides=[
        Parameter("localizer.photometric.lk_window", value=21),
        Parameter("localizer.gate.rotation_deg", value=10.0),
        Parameter("localizer.num_dense_iterations", value=2),  # a parameter file of an earlier release
        Parameter("localizer.photometric", value=False),
    ])
    try:
        cfg = localizer_config_from_params(node.p)
        assert cfg.photometric.lk_window == 21 and cfg.gate.rotation_deg == 10.0
        assert cfg.dense.num_iterations == 2 and cfg.photometric.enabled is False
        assert node.describe_parameter("localizer.num_dense_iterations").description == \
            "deprecated: use localizer.dense.num_iterations"
    finally:
        node.destroy_node()
