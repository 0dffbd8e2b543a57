"""C.R-A.S: the selection rule, batching against a brute-force reference, the random ablation, scoring."""

import numpy as np
import pytest
import torch

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.mapping.landmarks import (
    LandmarkError,
    LandmarkSamplingConfig,
    SignificanceAccumulator,
    ViewForScoring,
    sample_landmarks,
    select_landmarks,
    select_landmarks_bruteforce,
)


def line_points(n):
    return np.stack([np.arange(n, dtype=np.float32), np.zeros(n, np.float32), np.zeros(n, np.float32)], 1)


def test_picks_highest_scoring_untaken_neighbour():
    means = line_points(10)
    s = np.array([0.1, 0.9, 0.2, 0.8, 0.3, 0.7, 0.4, 0.6, 0.5, 0.05], np.float32)
    got = select_landmarks(means, s, num_landmarks=4, k=3, anchor_order=np.array([0, 1, 2, 9]))
    # anchor 0: {0,1,2} -> 1 (0.9); anchor 1: {0,1,2}, 1 taken -> 2 (0.2 > 0.1); anchor 2: {1,2,3} -> 3;
    # anchor 9: {7,8,9} -> 7 (0.6).
    assert got.tolist() == [1, 2, 3, 7]


def test_exhausted_neighbourhoods_are_topped_up_by_significance():
    means = line_points(6)
    s = np.array([0.5, 0.4, 0.3, 0.9, 0.8, 0.1], np.float32)
    got = select_landmarks(means, s, num_landmarks=3, k=2, anchor_order=np.array([0]))
    # The only anchor takes 0 (its neighbours are {0, 1}); the rest come from the best untaken: 3, then 4.
    assert got.tolist() == [0, 3, 4]


def test_eligibility_and_clamping():
    means = line_points(8)
    s = np.full(8, np.nan, np.float32)
    s[[1, 4, 6]] = [0.2, 0.3, 0.1]
    got = select_landmarks(means, s, num_landmarks=100, k=4)
    assert sorted(got.tolist()) == [1, 4, 6]  # clamped to the eligible count, never a NaN one
    with pytest.raises(LandmarkError, match="no Gaussian is eligible"):
        select_landmarks(means, np.full(8, np.nan), 4)
    with pytest.raises(LandmarkError, match="unknown landmark sampling method 'best'"):
        select_landmarks(means, s, 2, method="best")
    with pytest.raises(LandmarkError, match="not eligible"):
        select_landmarks(means, s, 2, anchor_order=np.array([0]))
    with pytest.raises(LandmarkError, match="unknown landmark sampling option"):
        LandmarkSamplingConfig.from_dict({"Q": 5})


@pytest.mark.parametrize("batch_size", [1, 7, 10_000])
def test_batched_matches_bruteforce_reference(batch_size):
    rng = np.random.default_rng(3)
    means = rng.random((2000, 3)).astype(np.float32) * [10, 10, 2]
    s = rng.random(2000).astype(np.float32)
    s[rng.random(2000) < 0.3] = np.nan
    ref = select_landmarks_bruteforce(means, s, 300, k=8, seed=5)
    got = select_landmarks(means, s, 300, k=8, seed=5, batch_size=batch_size)
    assert np.array_equal(got, ref)
    assert len(np.unique(got)) == 300 and np.all(np.isfinite(s[got]))


def test_random_ablation_differs_and_scores_lower():
    rng = np.random.default_rng(0)
    means = rng.random((5000, 3)).astype(np.float32)
    s = rng.random(5000).astype(np.float32)
    cras = select_landmarks(means, s, 200, method="cras", seed=1)
    rand = select_landmarks(means, s, 200, method="random", seed=1)
    assert len(np.unique(rand)) == 200
    assert len(set(cras.tolist()) & set(rand.tolist())) < 50
    assert s[cras].mean() > 0.9 and abs(s[rand].mean() - 0.5) < 0.1
    assert np.array_equal(select_landmarks(means, s, 200, seed=1), cras)  # seeded
    assert not np.array_equal(select_landmarks(means, s, 200, seed=2), cras)


def test_significance_is_the_mean_bilinear_cosine_over_visible_in_bounds_views():
    cam = PinholeCamera(50.0, 50.0, 20.0, 15.0, 40, 30)
    W, H = 40, 30
    # Feature field linear in the pixel coordinates: bilinear sampling reproduces F(u, v) = (u, v, 1, 0) exactly
    # between pixel centres.
    us, vs = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    fmap = torch.from_numpy(np.stack([us, vs, np.ones_like(us), np.zeros_like(us)]).astype(np.float32))
    T = np.eye(4)
    means = np.array(
        [[0.0, 0.0, 5.0], [0.5, 0.3, 4.0], [-0.7, -0.2, 3.0], [0.1, 0.1, 2.0], [10.0, 0.0, 5.0], [0.0, 0.0, -2.0]],
        np.float32,
    )
    u = cam.fx * means[:, 0] / means[:, 2] + cam.cx
    v = cam.fy * means[:, 1] / means[:, 2] + cam.cy
    feats = np.stack([u, v, np.ones(6), np.zeros(6)], 1).astype(np.float16)
    feats[3] = [0, 0, 0, 1]  # orthogonal to every map feature -> cosine 0
    acc = SignificanceAccumulator(means, feats)
    vis = np.array([True, True, True, True, True, True])
    assert acc.add_view(vis, fmap, cam, T) == 4  # #4 projects out of bounds, #5 is behind the camera
    vis2 = vis.copy()
    vis2[0] = False  # not render-visible in the second view: no score from it
    fmap2 = fmap.clone()
    fmap2[:2] = 0  # second view sees constant (0, 0, 1, 0): cosine = 1 / |f|
    acc.add_view(vis2, fmap2, cam, T)
    sig = acc.significance()
    assert acc.count.tolist() == [1, 2, 2, 2, 0, 0]
    f = feats.astype(np.float64)
    second = 1.0 / np.linalg.norm(f[1:3], axis=1)
    np.testing.assert_allclose(sig[:3], [1.0, *(0.5 * (1 + second))], atol=2e-3)  # float16 features
    assert abs(sig[3]) < 1e-6 and np.isnan(sig[4]) and np.isnan(sig[5])
    with pytest.raises(LandmarkError, match="fine map has 4 channels but the Gaussian features are 3-D"):
        SignificanceAccumulator(means, feats[:, :3]).add_view(vis, fmap, cam, T)
    with pytest.raises(LandmarkError, match=r"visible must be \[N=6\]"):
        acc.add_view(vis[:3], fmap, cam, T)
    assert isinstance(ViewForScoring(vis, fmap, cam, T).camera_fine, PinholeCamera)


def test_sample_landmarks_end_to_end_with_cells():
    rng = np.random.default_rng(0)
    cam = PinholeCamera(40.0, 40.0, 16.0, 12.0, 32, 24)
    n = 400
    means = np.concatenate([rng.uniform(-1, 1, (n, 2)), rng.uniform(4, 6, (n, 1))], 1).astype(np.float32)
    feats = rng.standard_normal((n, 8)).astype(np.float16)
    fmap = torch.nn.functional.normalize(torch.randn(8, 24, 32), dim=0)
    views = (ViewForScoring(np.ones(n, bool), fmap, cam, np.eye(4)) for _ in range(2))  # a generator is fine
    cells = (means[:, 0] > 0).astype(np.int64)
    rows = np.zeros(n, np.int64)
    for c in (0, 1):
        rows[cells == c] = np.arange((cells == c).sum())
    lm, info = sample_landmarks(means, feats, views, LandmarkSamplingConfig(num_landmarks=50, k=8), cells, rows)
    idx = info["indices"]
    assert len(lm) == 50 and info["views"] == 2 and info["selected"] == 50
    np.testing.assert_array_equal(lm.positions, means[idx])
    np.testing.assert_array_equal(lm.features, feats[idx])
    np.testing.assert_array_equal(lm.cell_ids, cells[idx])
    np.testing.assert_array_equal(lm.gaussian_ids, rows[idx])
    assert lm.features.dtype == np.float16 and info["mean_score_selected"] > info["mean_score_eligible"]
