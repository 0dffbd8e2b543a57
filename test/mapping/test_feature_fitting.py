"""Feature fitting by sparse least squares: exact recovery on a synthetic problem, unseen Gaussians, the alpha
target, budgets and errors."""

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import look_at
from hi2gsloc_ros.map.gaussians import GaussianCloud
from hi2gsloc_ros.mapping.feature_fitting import (
    FeatureFitConfig,
    FeatureFittingError,
    FitView,
    NormalEquations,
    fit_features,
    gram_matrix,
    render_weights,
    rendered_feature_cosine,
)
from hi2gsloc_ros.render.rasterizer import BlendWeights, render

torch.set_num_threads(1)  # 2 threads on this oversubscribed box spin-wait: 10x slower
CAM = PinholeCamera(60.0, 60.0, 41.0, 29.0, 80, 60)  # off-centre principal point


def random_cloud(rng, n, extra_far=0):
    means = np.concatenate([rng.uniform(-2, 2, (n, 2)), rng.uniform(-0.2, 0.2, (n, 1))], 1)
    if extra_far:  # Gaussians no view sees, next to seen ones in x/y but behind the cameras
        far = means[:extra_far].copy()
        far[:, 2] = 50.0  # behind every camera (they sit at z = 4 looking down)
        means = np.concatenate([means, far])
    m = len(means)
    return GaussianCloud(
        means=means,
        quats=rng.standard_normal((m, 4)),
        log_scales=np.log(rng.uniform(0.03, 0.12, (m, 3))),
        opacity_logits=rng.uniform(0, 3, m),
        sh=np.zeros((m, 1, 3)),
    )


def pose(i):
    eye = np.array([np.cos(i) * 1.5, np.sin(i) * 1.5, 4.0])
    return look_at(eye, np.zeros(3), np.array([0.0, 1.0, 0.0]))


def render_features(cloud, f, T):
    out = render(
        torch.from_numpy(cloud.means), torch.from_numpy(cloud.quats), torch.from_numpy(cloud.scales()),
        torch.from_numpy(cloud.opacities()), camera=CAM, viewmat=T, features=torch.from_numpy(f), depth=False,
    )
    return out.features.permute(2, 0, 1).contiguous()  # [D, H, W]


def test_recovers_known_features_from_their_renders():
    rng = np.random.default_rng(0)
    cloud = random_cloud(rng, 2500)
    f_true = rng.standard_normal((len(cloud), 8)).astype(np.float32)
    views = [FitView(CAM, pose(i), render_features(cloud, f_true, pose(i))) for i in range(6)]
    cfg = FeatureFitConfig(target="plain", min_alpha=1e-4, regularization=1e-8, tolerance=1e-8, max_iterations=2000)
    res = fit_features(cloud, views[:5], cfg)  # view 5 is held out
    assert res.features.dtype == np.float16 and res.features.shape == (len(cloud), 8)
    assert res.info["relative_objective"] < 1e-8 and res.info["cg_relative_residual"] <= 1e-8
    f = res.features_f32[res.fitted]
    t = f_true[res.fitted]
    cos = (f * t).sum(1) / np.linalg.norm(f, axis=1) / np.linalg.norm(t, axis=1)
    assert np.median(cos) > 0.99999 and np.percentile(cos, 5) > 0.999
    for i, v in enumerate(views):  # training views and the held-out one
        out = render_weights(cloud, v.camera_fine, v.T_cam_world)
        c = rendered_feature_cosine(out.weights, res.features, v.fine_map, out.alpha, 0.05)
        assert c > 0.9999, (i, c)


def test_unseen_gaussians_are_filled_from_neighbours_and_flagged():
    rng = np.random.default_rng(1)
    cloud = random_cloud(rng, 800, extra_far=20)
    f_true = rng.standard_normal((len(cloud), 4)).astype(np.float32)
    views = [FitView(CAM, pose(i), render_features(cloud, f_true, pose(i))) for i in range(3)]
    cfg = FeatureFitConfig(target="plain", min_alpha=1e-4, fill_neighbours=3)
    res = fit_features(cloud, views, cfg)
    assert not res.fitted[800:].any() and res.info["num_filled"] >= 20
    assert res.fitted[:800].mean() > 0.9
    # Filled rows are the mean of their 3 nearest fitted Gaussians in 3D.
    from scipy.spatial import cKDTree

    src = np.flatnonzero(res.fitted)
    _, nn = cKDTree(cloud.means[src]).query(cloud.means[805], k=3)
    np.testing.assert_allclose(res.features_f32[805], res.features_f32[src[nn]].mean(0), rtol=1e-4, atol=1e-5)


def test_alpha_target_does_not_inflate_partially_covering_gaussians():
    # One Gaussian alone over a pixel at weight 0.5 (alpha 0.5): the alpha target asks f = F, the plain target 2F.
    bw = BlendWeights(pixel=torch.tensor([0, 1]), gaussian=torch.tensor([0, 1]),
                      weight=torch.tensor([0.5, 1.0]), height=1, width=2)
    F = torch.tensor([[[1.0, 0.0]], [[0.0, 1.0]]])  # [D=2, 1, 2]
    alpha = torch.tensor([[0.5, 1.0]])
    for target, expect in (("alpha", [[1, 0], [0, 1]]), ("plain", [[2, 0], [0, 1]])):
        ne = NormalEquations(2, 2, FeatureFitConfig(target=target, regularization=1e-10, min_alpha=0.1))
        ne.add_view(bw, F, alpha)
        np.testing.assert_allclose(ne.solve().features_f32, expect, atol=1e-6)
    ne = NormalEquations(2, 2, FeatureFitConfig(min_alpha=0.6))
    assert ne.add_view(bw, F, alpha) == 1  # pixel 0 (alpha 0.5) is left out


def test_pixel_stride_and_errors():
    rng = np.random.default_rng(2)
    cloud = random_cloud(rng, 300)
    out = render_weights(cloud, CAM, pose(0))
    fmap = torch.nn.functional.normalize(torch.randn(4, CAM.height, CAM.width), dim=0)
    ne = NormalEquations(len(cloud), 4, FeatureFitConfig(pixel_stride=2, min_alpha=0.0))
    assert ne.add_view(out.weights, fmap, out.alpha) == (CAM.height // 2) * (CAM.width // 2)
    with pytest.raises(FeatureFittingError, match=r"target must be \[4, 60, 80\]"):
        ne.add_view(out.weights, fmap[:, :10], out.alpha)
    with pytest.raises(FeatureFittingError, match="needs the render's alpha"):
        NormalEquations(len(cloud), 4).add_view(out.weights, fmap, None)
    # The views' products enter the normal matrix in batches: the budget is checked when a batch is added, at the
    # latest when the matrix is asked for (solve).
    small = NormalEquations(len(cloud), 4, FeatureFitConfig(max_normal_nnz=10))
    small.add_view(out.weights, fmap, out.alpha)
    with pytest.raises(FeatureFittingError, match="after 1 views, above max_normal_nnz=10"):
        small.solve()
    with pytest.raises(FeatureFittingError, match="after 1 views, above max_normal_nnz=10"):
        NormalEquations(len(cloud), 4, FeatureFitConfig(max_normal_nnz=10, accumulate_batch_entries=1)).add_view(
            out.weights, fmap, out.alpha)
    with pytest.raises(FeatureFittingError, match="only 5 are fitted"):
        NormalEquations(5, 4).add_view(out.weights, fmap, out.alpha)
    with pytest.raises(FeatureFittingError, match="nothing to fit"):
        NormalEquations(5, 4).solve()
    with pytest.raises(FeatureFittingError, match="unknown feature fitting option"):
        FeatureFitConfig.from_dict({"lambda": 1})
    with pytest.raises(FeatureFittingError, match="no training view"):
        fit_features(cloud, [])


def test_batched_accumulation_gives_the_per_view_normal_equations():
    # Views wait in batches for one Gram product of their stacked rows; one product per view is the reference.
    rng = np.random.default_rng(4)
    cloud = random_cloud(rng, 800)
    per_view = NormalEquations(len(cloud), 8, FeatureFitConfig(accumulate_batch_entries=1))
    batched = NormalEquations(len(cloud), 8)
    for i in range(5):
        out = render_weights(cloud, CAM, pose(i))
        fmap = torch.nn.functional.normalize(torch.randn(8, CAM.height, CAM.width), dim=0)
        per_view.add_view(out.weights, fmap, out.alpha)
        batched.add_view(out.weights, fmap, out.alpha)
        assert len(batched._waiting) == i + 1 and not per_view._waiting
    M_ref, M = per_view.AtA, batched.AtA
    assert M.nnz == M_ref.nnz and not batched._waiting
    np.testing.assert_allclose(M.toarray(), M_ref.toarray(), rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(batched.AtY, per_view.AtY)
    # The Gram product runs in row blocks of Aᵀ on several threads: the same sums as scipy's one-thread product.
    A = sp.random(500, len(cloud), density=0.02, format="csr", random_state=1)
    reference = (A.T.tocsr() @ A).toarray()
    for threads in (1, 2, 3):
        np.testing.assert_array_equal(gram_matrix(A, threads=threads).toarray(), reference)


def test_space_ordered_solve_is_the_same_solution():
    # solve(means=...) runs the CG on the unknowns permuted along a Morton curve (memory locality): the same
    # system, so the same solution up to rounding; spatial_order is a permutation that keeps near points near.
    from hi2gsloc_ros.mapping.feature_fitting import spatial_order

    rng = np.random.default_rng(6)
    cloud = random_cloud(rng, 1200)
    cfg = FeatureFitConfig(tolerance=1e-10, max_iterations=2000)
    ne = NormalEquations(len(cloud), 8, cfg)
    for i in range(3):
        out = render_weights(cloud, CAM, pose(i))
        ne.add_view(out.weights, torch.nn.functional.normalize(torch.randn(8, CAM.height, CAM.width), dim=0),
                    out.alpha)
    plain, ordered = ne.solve(), ne.solve(means=cloud.means)
    assert ordered.info["cg_relative_residual"] <= 1e-10
    np.testing.assert_allclose(ordered.features_f32[plain.fitted], plain.features_f32[plain.fitted], atol=1e-5)
    order = spatial_order(cloud.means)
    assert sorted(order.tolist()) == list(range(len(cloud)))
    grid = np.stack(np.meshgrid(np.arange(4.0), np.arange(4.0), indexing="ij"), -1).reshape(-1, 2)
    quads = spatial_order(np.c_[grid, np.zeros(16)]).reshape(4, 4)  # Z-order: 2x2 blocks come out whole
    for q in quads:
        xy = grid[q]
        assert np.ptp(xy[:, 0]) == 1 and np.ptp(xy[:, 1]) == 1


def test_multithreaded_solve_gives_the_single_threaded_result():
    # The CG's sparse product runs in row blocks on several threads (feature_fitting.sparse_matmul); scipy's
    # single-threaded product is the reference. Each row is the same dot product either way: identical results.
    from hi2gsloc_ros.mapping.feature_fitting import _block_pcg, sparse_matmul

    rng = np.random.default_rng(5)
    cloud = random_cloud(rng, 1500)
    ne = NormalEquations(len(cloud), 16, FeatureFitConfig(min_alpha=0.0))
    for i in range(4):
        out = render_weights(cloud, CAM, pose(i))
        ne.add_view(out.weights, torch.nn.functional.normalize(torch.randn(16, CAM.height, CAM.width), dim=0),
                    out.alpha)
    M = ne.AtA + 1e-2 * ne.AtA.diagonal().mean() * sp.eye(len(cloud), format="csr")
    P = rng.standard_normal((len(cloud), 16))
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        np.testing.assert_array_equal(sparse_matmul(M)(P), M @ P)
        np.testing.assert_array_equal(sparse_matmul(M, threads=3)(P), M @ P)
        B = ne.AtY
        X_ref, it_ref, rel_ref = _block_pcg(M, B, 200, 1e-8, None, matmul=M.__matmul__)
        X, it, rel = _block_pcg(M, B, 200, 1e-8, None)
    finally:
        torch.set_num_threads(threads)
    assert it == it_ref and it > 5 and rel <= 1e-8
    np.testing.assert_array_equal(X, X_ref)

