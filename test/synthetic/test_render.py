"""The ray caster: exact depth over flat ground, hits on the surface, a known texture feature at its projected
pixel (pinhole with an off-centre principal point, and distorted), supersampling and photometric changes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hi2gsloc_ros.geometry.camera import CameraModel, PinholeCamera
from hi2gsloc_ros.geometry.poses import look_at
from hi2gsloc_ros.synthetic.layout import generate_layout
from hi2gsloc_ros.synthetic.render import (
    Illumination,
    Photometric,
    RenderError,
    cast_rays,
    pixel_rays,
    render_view,
    with_photometric,
)
from hi2gsloc_ros.synthetic.terrain import HeightField, TerrainConfig, flat_terrain, make_terrain
from hi2gsloc_ros.synthetic.texture import Texture, procedural_texture

CAM = PinholeCamera(100.0, 100.0, 83.0, 57.5, 160, 120)  # principal point off the image centre on purpose


@pytest.fixture(scope="module")
def tex() -> Texture:
    """One procedural texture for the module (100 m x 100 m at 0.25 m/px; mirrored beyond)."""
    return procedural_texture(generate_layout(100, 100, 2), 0.25)


def _marker_texture() -> Texture:
    """Grey 100 m x 100 m ground at 0.1 m/px with a 1 m red square centred at (25, -15), far enough from the
    image centre of the test views for lens distortion to move it by pixels."""
    rgb = np.full((1000, 1000, 3), 0.5, np.float32)
    # Row 0 = north (y = 50), column 0 = west (x = -50); the square spans x 24.5..25.5, y -15.5..-14.5.
    rgb[645:655, 745:755] = (1.0, 0.0, 0.0)
    return Texture(rgb, (-50, -50, 50, 50), detail_amp=0.0)


def test_nadir_depth_over_flat_ground_equals_altitude(tex) -> None:
    ground = 2.0
    terrain = flat_terrain(200, 200, height=ground)
    T = look_at(np.array([3.0, -7.0, ground + 73.25]), np.array([3.0, -7.0, ground]), up=(0, 1, 0))
    r = render_view(terrain, tex, CAM, T, supersample=2)
    assert r.rgb.shape == (120, 160, 3) and r.rgb.dtype == np.uint8
    np.testing.assert_allclose(r.depth, 73.25, rtol=0, atol=1e-9)
    np.testing.assert_allclose(r.xyz[..., 2], ground, atol=1e-9)


def test_oblique_depth_over_flat_ground_is_analytic() -> None:
    terrain = flat_terrain(600, 600)
    tex = _marker_texture()
    T = look_at(np.array([-40.0, -30.0, 60.0]), np.array([0.0, 0.0, 0.0]))
    r = render_view(terrain, tex, CAM, T, supersample=1)
    uv = np.stack(np.meshgrid(np.arange(160) + 0.5, np.arange(120) + 0.5), -1).reshape(-1, 2)
    origin, dirs, zc = pixel_rays(CAM, T, uv)
    t = -origin[2] / dirs[:, 2]
    np.testing.assert_allclose(r.depth.ravel(), t * zc, rtol=1e-9)


def test_hits_lie_on_the_first_surface_crossing() -> None:
    layout = generate_layout(120, 120, 5)
    terrain = make_terrain(layout, TerrainConfig(hill_amplitude=20, hill_wavelength=60, buildings=True))
    T = look_at(np.array([-50.0, -40.0, 45.0]), np.array([10.0, 5.0, 0.0]))
    uv = np.random.default_rng(0).uniform([0, 0], [160, 120], (300, 2))
    origin, dirs, _ = pixel_rays(CAM, T, uv)
    t = cast_rays(terrain, origin, dirs)
    assert np.all(np.isfinite(t))
    p = origin + t[:, None] * dirs
    np.testing.assert_allclose(p[:, 2], terrain.height(p[:, 0], p[:, 1]), atol=1e-4)
    # No earlier crossing: densely sampled points before the hit are all above the surface.
    s = np.linspace(0, 1, 2000)[None, :-1] * (t[:, None] - 0.01)
    q = origin + s[..., None] * dirs[:, None, :]
    assert np.all(q[..., 2] >= terrain.height(q[..., 0], q[..., 1]) - 1e-9)


def test_rays_above_the_horizon_miss() -> None:
    terrain = flat_terrain(100, 100)
    t = cast_rays(terrain, np.array([0.0, 0, 50]), np.array([[0.0, 0.6, 0.8], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]))
    assert math.isinf(t[0]) and math.isinf(t[1]) and t[2] == pytest.approx(50.0, abs=1e-9)


def _red_centroid(img: np.ndarray) -> np.ndarray:
    """Redness-weighted centroid (pixel-centre coordinates) of the anti-aliased marker."""
    w = np.clip(img[..., 0].astype(float) - img[..., 1].astype(float), 0, None)
    assert (w > 100).sum() >= 2, "marker not visible"
    v, u = np.mgrid[0: img.shape[0], 0: img.shape[1]]
    return np.array([(w * (u + 0.5)).sum() / w.sum(), (w * (v + 0.5)).sum() / w.sum()])


@pytest.mark.parametrize("distorted", [False, True])
def test_known_texture_feature_appears_at_its_projection(distorted: bool) -> None:
    terrain = flat_terrain(200, 200)
    tex = _marker_texture()
    cam = CameraModel("OPENCV", 160, 120, [100.0, 100.0, 83.0, 57.5, -0.25, 0.05, 0.0, 0.0]) if distorted else CAM
    T = look_at(np.array([0.0, 0.0, 40.0]), np.array([0.0, 0.0, 0.0]), up=(0, 1, 0))
    img = render_view(terrain, tex, cam, T, supersample=4, detail=False).rgb
    pc = (T @ np.array([25.0, -15.0, 0.0, 1.0]))[:3]
    pinhole_uv = (CAM.K @ pc)[:2] / pc[2]
    expect = cam.project(pc[None])[0] if distorted else pinhole_uv
    # The 1 m square is 2.5 px across at 40 m; its anti-aliased centroid is the projection to ~0.1 px.
    np.testing.assert_allclose(_red_centroid(img), expect, atol=0.15)
    if distorted:  # and the distortion really moved it (k1 = -0.25 at this radius shifts it by pixels)
        assert np.linalg.norm(expect - pinhole_uv) > 1.0


def test_pixel_colour_equals_texture_at_the_hit(tex) -> None:
    terrain = flat_terrain(200, 200, height=1.0)
    T = look_at(np.array([10.0, 20.0, 61.0]), np.array([12.0, 20.0, 1.0]))
    r = render_view(terrain, tex, CAM, T, supersample=1)
    expect = np.round(tex.sample(r.xyz[..., 0], r.xyz[..., 1]) * 255)
    np.testing.assert_array_equal(r.rgb, expect.astype(np.uint8))


def test_supersampling_changes_pixels_not_geometry(tex) -> None:
    terrain = flat_terrain(200, 200)
    T = look_at(np.array([0.0, 0.0, 50.0]), np.array([0.0, 0.0, 0.0]), up=(0, 1, 0))
    a = render_view(terrain, tex, CAM, T, supersample=1)
    b = render_view(terrain, tex, CAM, T, supersample=3)
    np.testing.assert_array_equal(a.depth, b.depth)
    assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).mean() > 2.0
    # Anti-aliasing smooths: the supersampled image has less pixel-to-pixel variation.
    assert np.abs(np.diff(b.rgb.astype(float), axis=1)).mean() < np.abs(np.diff(a.rgb.astype(float), axis=1)).mean()


def test_photometric_changes_alter_pixels_but_not_geometry(tex) -> None:
    terrain = flat_terrain(200, 200)
    T = look_at(np.array([0.0, 0.0, 50.0]), np.array([0.0, 0.0, 0.0]), up=(1, 0, 0))
    base = render_view(terrain, tex, CAM, T)
    for ph in [Photometric(gain=1.3), Photometric(gamma=0.8), Photometric(haze=0.5), Photometric(blur_sigma=1.5),
               Photometric(noise_sigma=0.03, seed=1), Photometric.random(np.random.default_rng(4))]:
        r = render_view(terrain, tex, CAM, T, photometric=ph)
        np.testing.assert_array_equal(r.depth, base.depth)
        np.testing.assert_array_equal(r.xyz, base.xyz)
        assert np.abs(r.rgb.astype(int) - base.rgb.astype(int)).mean() > 1.0, ph
    brighter = render_view(terrain, tex, CAM, T, photometric=Photometric(gain=1.3)).rgb
    assert brighter.mean() > base.rgb.mean() * 1.15
    again = with_photometric(base, Photometric(gain=1.3))
    assert np.abs(again.rgb.astype(int) - brighter.astype(int)).max() <= 2  # same change, up to rounding


def test_photometric_and_render_errors() -> None:
    with pytest.raises(RenderError, match="gain and gamma must be positive"):
        Photometric(gain=0)
    with pytest.raises(RenderError, match="noise_sigma must be >= 0"):
        Photometric(noise_sigma=-1)
    terrain = flat_terrain(50, 50)
    with pytest.raises(RenderError, match="supersample must be a positive integer"):
        render_view(terrain, _marker_texture(), CAM, np.eye(4), supersample=0)
    with pytest.raises(RenderError, match="T_cam_world must be a finite 4x4"):
        render_view(terrain, _marker_texture(), CAM, np.eye(3))
    with pytest.raises(RenderError, match="camera must be a PinholeCamera or CameraModel"):
        render_view(terrain, _marker_texture(), "cam", np.eye(4))


def test_height_field_is_mirrored_outside_the_grid() -> None:
    hf = HeightField(np.arange(12.0).reshape(3, 4), x0=0.0, y0=0.0, res=1.0)
    x = np.array([0.5, -0.5, 3.5, 2.5])
    y = np.array([1.0, 1.0, 1.0, 1.0])
    h = hf.height(x, y)
    assert h[0] == h[1] and h[2] == h[3]  # mirror images about the grid edges x = 0 and x = 3
    assert hf.tile_max_at(np.array([1.0]), np.array([1.0]))[0] >= hf.hmax - 1e-12


def test_illumination_keeps_sunlit_flat_ground_at_its_albedo_and_shades_a_wall_s_lee_side() -> None:
    """A 10 m high block (x in [0, 10]) on flat ground, the sun due east (+x) at 30° elevation: ground west of the
    block (x in [-17.3, 0]: 10 m / tan 30°) is in its shadow and gets only the ambient share; sunlit flat ground
    east of it keeps its albedo (white light: the factor is exactly 1)."""
    res = 0.5
    xs = np.arange(-50, 50 + res, res)
    heights = np.zeros((len(xs), len(xs)))
    heights[:, (xs >= 0) & (xs <= 10)] = 10.0
    terrain = HeightField(heights, -50.0, -50.0, res)
    light = Illumination(sun_azimuth_deg=0.0, sun_elevation_deg=30.0, ambient=0.3, sun_color=(1, 1, 1),
                         ambient_color=(1, 1, 1))
    y = np.zeros(5)
    sunlit = np.stack([np.array([15.0, 20.0, 30.0, 40.0, 45.0]), y, np.zeros(5)], axis=1)
    shadowed = np.stack([np.array([-2.0, -5.0, -10.0, -15.0, -16.5]), y, np.zeros(5)], axis=1)
    far = np.stack([np.array([-19.0, -25.0, -30.0, -40.0, -45.0]), y, np.zeros(5)], axis=1)
    e_flat = 0.3 + 0.7 * math.sin(math.radians(30.0))
    np.testing.assert_allclose(light.factors(terrain, sunlit), 1.0, atol=1e-9)
    np.testing.assert_allclose(light.factors(terrain, shadowed), 0.3 / e_flat, atol=1e-9)
    np.testing.assert_allclose(light.factors(terrain, far), 1.0, atol=1e-9)
    # no hit (nan) -> unchanged; coloured light tints the sunlit ground by its sun colour
    assert np.all(light.factors(terrain, np.full((2, 3), np.nan)) == 1.0)
    warm = Illumination(sun_azimuth_deg=0.0, sun_elevation_deg=90.0, ambient=0.0, sun_color=(1.1, 1.0, 0.7),
                        shadows=False)
    np.testing.assert_allclose(warm.factors(terrain, sunlit[:1]), [[1.1, 1.0, 0.7]], atol=1e-9)


def test_render_view_with_illumination_changes_the_image_but_not_the_geometry(tex) -> None:
    terrain = make_terrain(generate_layout(100, 100, 2), TerrainConfig(hill_amplitude=6.0, hill_wavelength=40.0,
                                                                       resolution=0.5))
    T = look_at(np.array([0.0, 0.0, 60.0]), np.array([0.0, 0.0, 0.0]), up=(0, 1, 0))
    plain = render_view(terrain, tex, CAM, T, supersample=1)
    lit = render_view(terrain, tex, CAM, T, supersample=1,
                      illumination=Illumination(sun_azimuth_deg=200.0, sun_elevation_deg=12.0))
    np.testing.assert_array_equal(plain.depth, lit.depth)
    diff = np.abs(lit.rgb.astype(float) - plain.rgb.astype(float)).mean(axis=2)
    assert diff.mean() > 5.0  # low sun over 6 m hills: shading and shadows everywhere, not a no-op
    # time_of_day is seeded and stays within its documented range
    a = Illumination.time_of_day(np.random.default_rng(5))
    assert a == Illumination.time_of_day(np.random.default_rng(5)) and 15.0 <= a.sun_elevation_deg <= 35.0
    with pytest.raises(RenderError, match="sun_elevation_deg"):
        Illumination(sun_elevation_deg=0.0)
