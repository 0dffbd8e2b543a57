"""Procedural aerial scenes and flights with exact ground truth (``hi2gsloc-synth``).

``generate_scene(SceneConfig(...), out_dir) -> SceneInfo`` writes the map inputs and a query flight bag;
``build_world(config)`` gives the in-memory terrain + texture (for rendering extra views in tests).
"""

from hi2gsloc_ros.synthetic.render import Photometric, RenderResult, render_view
from hi2gsloc_ros.synthetic.scene import (
    SceneConfig,
    SceneError,
    SceneInfo,
    SceneWorld,
    build_world,
    generate_scene,
    load_scene,
)

__all__ = [
    "Photometric", "RenderResult", "SceneConfig", "SceneError", "SceneInfo", "SceneWorld", "build_world",
    "generate_scene", "load_scene", "render_view",
]
