"""Terrain, layout, textures and surface Gaussians: determinism, bilinear heights and normals, buildings, the
procedural texture's content, orthomosaic loading with no-data handling."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from hi2gsloc_ros.geometry.poses import quat_to_rotmat
from hi2gsloc_ros.synthetic.layout import generate_layout
from hi2gsloc_ros.synthetic.noise import fbm, value_noise
from hi2gsloc_ros.synthetic.surface import rotmats_to_quats, sample_surface_gaussians
from hi2gsloc_ros.synthetic.terrain import HeightField, TerrainConfig, make_terrain
from hi2gsloc_ros.synthetic.texture import NEUTRAL_GROUND, TextureError, procedural_texture, texture_from_image


@pytest.fixture(scope="module")
def layout():
    return generate_layout(100, 100, 7)


def test_noise_is_deterministic_bounded_and_continuous() -> None:
    x = np.linspace(-50, 50, 20001)
    a = value_noise(x, 0.3 * x, 2.0, 5)
    np.testing.assert_array_equal(a, value_noise(x, 0.3 * x, 2.0, 5))
    assert not np.array_equal(a, value_noise(x, 0.3 * x, 2.0, 6))
    assert a.min() >= -1 and a.max() <= 1 and a.std() > 0.2
    assert np.abs(np.diff(a)).max() < 0.02  # 5 mm steps on 2 m features: no jumps
    f = fbm(x, x, 10.0, 4, 1)
    assert np.abs(f).max() <= 1.0


def test_layout_is_deterministic_and_has_content(layout) -> None:
    again = generate_layout(100, 100, 7)
    np.testing.assert_array_equal(layout.zone_seeds, again.zone_seeds)
    np.testing.assert_array_equal(layout.trees, again.trees)
    assert len(layout.roads) >= 2 and len(layout.trees) > 50 and len(set(layout.zone_types)) >= 3


def test_heights_bilinear_and_normals() -> None:
    hf = HeightField(np.array([[0.0, 1.0], [2.0, 3.0]]), x0=0, y0=0, res=2.0)
    # h = x/2 + y: plane, so bilinear is exact and the normal is constant.
    np.testing.assert_allclose(hf.height(np.array([1.0, 0.5]), np.array([0.5, 2.0])), [1.0, 2.25])
    n = hf.normal(np.array([1.0]), np.array([1.0]))[0]
    np.testing.assert_allclose(n, np.array([-0.5, -1.0, 1.0]) / np.linalg.norm([-0.5, -1.0, 1.0]))
    with pytest.raises(ValueError, match="2-D grid of at least 2x2"):
        HeightField(np.zeros(5), 0, 0, 1.0)


def test_terrain_hills_and_buildings(layout) -> None:
    flat = make_terrain(layout, TerrainConfig(hill_amplitude=0.0))
    assert flat.hmin == flat.hmax == 0.0
    hills = make_terrain(layout, TerrainConfig(hill_amplitude=10.0, hill_wavelength=50.0))
    assert hills.hmax - hills.hmin == pytest.approx(10.0)
    if not layout.buildings:
        pytest.skip("this seed's layout has no buildings")  # documented: seed 7 at 100 m has some
    b = layout.buildings[0]
    with_b = make_terrain(layout, TerrainConfig(hill_amplitude=0.0, buildings=True))
    c = b.center
    assert with_b.height(c[:1], c[1:])[0] == pytest.approx(b.height)  # flat roof at the building height
    far = c + 3 * np.hypot(*b.half_size) * np.array([1.0, 0.0])
    if all(not o.contains(far[:1], far[1:])[0] for o in layout.buildings):
        assert with_b.height(far[:1], far[1:])[0] == 0.0
    with pytest.raises(ValueError, match="resolution must be positive"):
        TerrainConfig(resolution=0)


def test_procedural_texture_is_rich_and_deterministic(layout) -> None:
    tex = procedural_texture(layout, 0.25)
    assert tex.rgb.shape == (400, 400, 3) and tex.rgb.min() >= 0 and tex.rgb.max() <= 1
    np.testing.assert_array_equal(tex.rgb, procedural_texture(layout, 0.25).rgb)
    gray = cv2.cvtColor((tex.rgb * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    # Plenty of corners for a keypoint detector (roads, rows, roofs, trees, cars) across the whole image.
    corners = cv2.goodFeaturesToTrack(gray, 2000, 0.01, 3)
    assert corners is not None and len(corners) > 500
    cells = np.histogram2d(corners[:, 0, 0], corners[:, 0, 1], bins=4)[0]
    assert (cells > 5).mean() > 0.8
    # Fine detail at sub-base-pixel scale: sampling at 2 cm spacing varies, deterministically.
    x = np.linspace(3.0, 3.5, 26)
    s = tex.sample(x, np.full_like(x, -2.0))
    assert np.abs(np.diff(s, axis=0)).mean() > 1e-3
    np.testing.assert_array_equal(s, tex.sample(x, np.full_like(x, -2.0)))
    base = tex.sample(x, np.full_like(x, -2.0), detail=False)
    assert np.abs(s - base).max() < 0.25


def test_orthomosaic_with_white_and_transparent_no_data(tmp_path: Path) -> None:
    img = np.zeros((40, 60, 4), np.uint8)
    img[..., :3] = (30, 120, 60)  # BGR
    img[..., 3] = 255
    img[:, :10] = (255, 255, 255, 255)  # white fill at the border: no data
    img[20:24, 30:34, :3] = 255  # a white roof inside: real data
    img[:5, 50:, 3] = 0  # transparent corner: no data
    p = tmp_path / "ortho.png"
    cv2.imwrite(str(p), img)
    tex = texture_from_image(p, (-30, -20, 30, 20))
    assert tex.opaque is not None and not tex.opaque[:, :10].any() and not tex.opaque[:5, 50:].any()
    assert tex.opaque[20:24, 30:34].all()
    np.testing.assert_allclose(tex.rgb[30, 40], [60 / 255, 120 / 255, 30 / 255], atol=1e-6)  # BGR -> RGB
    assert np.abs(tex.rgb[10, 3] - NEUTRAL_GROUND).max() < 0.1
    # Row 0 is north: the transparent top-right corner is at high y, high x.
    assert not tex.is_opaque(np.array([28.0]), np.array([19.0]))[0]
    assert tex.is_opaque(np.array([28.0]), np.array([-19.0]))[0]
    with pytest.raises(TextureError, match="does not exist"):
        texture_from_image(tmp_path / "missing.png", (-1, -1, 1, 1))
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(TextureError, match="cannot be decoded"):
        texture_from_image(tmp_path / "bad.png", (-1, -1, 1, 1))


def test_shared_orthomosaics_load(shared_data: Path) -> None:
    for name, opaque_min in [("aukerman.png", 0.5), ("seneca.jpg", 0.3)]:
        tex = texture_from_image(shared_data / "orthomosaics" / name, (-200, -150, 200, 150))
        assert tex.opaque is not None and opaque_min < tex.opaque.mean() < 0.95


def test_surface_gaussians_follow_the_surface(layout) -> None:
    terrain = make_terrain(layout, TerrainConfig(hill_amplitude=15.0, hill_wavelength=40.0))
    tex = procedural_texture(layout, 0.5)
    cloud = sample_surface_gaussians(terrain, tex, (-20, -20, 20, 20), 1.0)
    assert len(cloud) == 1600 and cloud.sh_degree == 0
    m = cloud.means.astype(np.float64)
    np.testing.assert_allclose(m[:, 2], terrain.height(m[:, 0], m[:, 1]), atol=1e-4)
    R = quat_to_rotmat(cloud.quats)
    np.testing.assert_allclose(R[:, :, 2], terrain.normal(m[:, 0], m[:, 1]), atol=1e-5)
    np.testing.assert_allclose(cloud.opacities(), 0.95, atol=1e-6)
    exact = sample_surface_gaussians(terrain, tex, (-20, -20, 20, 20), 1.0, color_samples=1)
    np.testing.assert_allclose(exact.colors(), tex.sample(m[:, 0], m[:, 1]), atol=1e-5)


def test_rotmats_to_quats_all_branches() -> None:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = quat_to_rotmat(q)
    R = np.concatenate([R, np.diag([1.0, -1, -1])[None], np.diag([-1.0, 1, -1])[None], np.diag([-1.0, -1, 1])[None]])
    np.testing.assert_allclose(quat_to_rotmat(rotmats_to_quats(R)), R, atol=1e-12)


def _one_building_layout():
    from hi2gsloc_ros.synthetic.layout import Building, SceneLayout

    lay = SceneLayout(60.0, 60.0, seed=1, zone_seeds=np.array([[0.0, 0.0]]), zone_types=["meadow"],
                      zone_angles=np.zeros(1), zone_periods=np.ones(1),
                      zone_colors=np.array([[[0.4, 0.5, 0.3], [0.5, 0.6, 0.3]]]))
    lay.buildings = [Building(np.array([2.0, -1.0]), np.array([6.0, 4.0]), 0.3, 9.0, np.array([0.6, 0.3, 0.2]))]
    return lay


def test_walls_get_gaussians_and_facade_colour() -> None:
    from hi2gsloc_ros.geometry.camera import PinholeCamera
    from hi2gsloc_ros.synthetic.flight import view_pose
    from hi2gsloc_ros.synthetic.render import render_view
    from hi2gsloc_ros.synthetic.surface import wall_gaussians
    from hi2gsloc_ros.synthetic.texture import facade_color

    lay = _one_building_layout()
    terrain = make_terrain(lay, TerrainConfig(hill_amplitude=0.0, buildings=True))
    tex = procedural_texture(lay, 0.25)
    b = lay.buildings[0]
    assert terrain.height(b.center[:1], b.center[1:])[0] == pytest.approx(9.0)
    walls = wall_gaussians(terrain, tex, lay.buildings, 0.5)
    m = walls.means.astype(np.float64)
    u, v = b.local(m[:, 0], m[:, 1])
    on_edge = np.isclose(np.abs(u), 6.0, atol=1e-4) | np.isclose(np.abs(v), 4.0, atol=1e-4)
    assert on_edge.all() and len(walls) == 2 * (24 + 16) * 18  # perimeter / 0.5 m x height / 0.5 m
    assert m[:, 2].min() > 0 and m[:, 2].max() < 9.0
    R = quat_to_rotmat(walls.quats)
    n = R[:, :, 2]
    np.testing.assert_allclose(n[:, 2], 0.0, atol=1e-6)
    assert np.all(np.einsum("ij,ij->i", n[:, :2], m[:, :2] - b.center) > 0)  # outward
    np.testing.assert_allclose(walls.colors(), facade_color(tex, m[:, 0], m[:, 1], m[:, 2], n[:, 0], n[:, 1]),
                               atol=1e-5)
    # The ray caster colours wall hits with the same facade function (windows, not stretched roof colour).
    cam = PinholeCamera(100.0, 100.0, 80.0, 60.0, 160, 120)
    T = view_pose(np.array([2.0, -1.0, 4.0]), 25.0, 90.0, 55.0)
    r = render_view(terrain, tex, cam, T, supersample=1)
    hit = r.xyz.reshape(-1, 3)
    normals = terrain.normal(hit[:, 0], hit[:, 1])
    wall_px = normals[:, 2] < 0.5
    assert wall_px.sum() > 50
    expect = facade_color(tex, hit[wall_px, 0], hit[wall_px, 1], hit[wall_px, 2], normals[wall_px, 0],
                          normals[wall_px, 1])
    np.testing.assert_array_equal(r.rgb.reshape(-1, 3)[wall_px], np.round(expect * 255).astype(np.uint8))
