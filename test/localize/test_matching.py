import math

import pytest
import torch

from hi2gsloc_ros.localize.matching import (
    coarse_to_fine_matches,
    cosine_topk,
    l2_normalize,
    mnn_matches,
    pmm_log_probabilities,
    pmm_matches,
    pool_coarse,
)

torch.set_num_threads(1)


def _unit(x, dim=-1):
    return x / x.norm(dim=dim, keepdim=True)


def test_cosine_topk_matches_bruteforce_and_chunks():
    g = torch.Generator().manual_seed(0)
    ref = _unit(torch.randn(300, 16, generator=g))
    idx = torch.randint(0, 300, (50,), generator=g)
    q = _unit(ref[idx] + 0.05 * torch.randn(50, 16, generator=g))
    m = cosine_topk(q, ref.half(), k=1, chunk_size=7)  # float16 landmarks, odd chunk size
    assert torch.equal(m.idx_a, torch.arange(50))
    assert torch.equal(m.idx_b, idx)
    m3 = cosine_topk(q, ref, k=3, chunk_size=16)
    assert len(m3) == 150
    brute = (q @ ref.T).topk(3, dim=1)
    assert torch.equal(m3.idx_b.reshape(50, 3), brute.indices)
    torch.testing.assert_close(m3.score.reshape(50, 3), brute.values, atol=1e-5, rtol=0)


def test_cosine_topk_threshold_and_ratio():
    ref = torch.eye(4)
    q = torch.tensor([[1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0], [0.1, 0.0, 0.0, 1.0]])
    m = cosine_topk(q, ref, min_similarity=0.9)
    assert m.idx_a.tolist() == [0, 2]  # query 1 has cosine 0.707 with its best
    # Query 1 is equally close to refs 0 and 1: the ratio test must drop it, the clear ones pass.
    m = cosine_topk(q, ref, ratio=0.8)
    assert m.idx_a.tolist() == [0, 2]
    assert m.idx_b.tolist() == [0, 3]
    with pytest.raises(ValueError, match="equal D"):
        cosine_topk(q, torch.eye(3))
    assert len(cosine_topk(q[:0], ref)) == 0


def test_pmm_hand_made_matrix():
    # Rows 0..2 vs cols 0..3. Row 0 <-> col 1 and row 2 <-> col 3 are clear mutual pairs. Row 1 prefers col 1
    # too (0.7 < 0.9 so not mutual) and its second choice col 0 is weak; col 2 is everyone's poor option.
    sim = torch.tensor(
        [
            [0.1, 0.9, 0.0, 0.0],
            [0.5, 0.7, 0.0, 0.1],
            [0.0, 0.0, 0.2, 0.95],
        ]
    )
    m = pmm_matches(sim, temperature=0.1)
    pairs = sorted(zip(m.idx_a.tolist(), m.idx_b.tolist()))
    # Row 1 <-> col 0 is mutual on P: col 0's best row is 1 (0.5 > 0.1) and row 1's P favours col 0 because
    # col 1's column softmax is dominated by row 0.
    assert pairs == [(0, 1), (1, 0), (2, 3)]
    mn = mnn_matches(sim)
    assert sorted(zip(mn.idx_a.tolist(), mn.idx_b.tolist())) == [(0, 1), (2, 3)]
    # P equals the product of the two softmaxes exactly.
    p = torch.softmax(sim / 0.1, 1) * torch.softmax(sim / 0.1, 0)
    torch.testing.assert_close(pmm_log_probabilities(sim, 0.1).exp(), p, atol=1e-6, rtol=1e-5)
    got = {(a, b): s for a, b, s in zip(m.idx_a.tolist(), m.idx_b.tolist(), m.score.tolist())}
    assert got[(0, 1)] == pytest.approx(float(p[0, 1]), abs=1e-6)
    # A probability threshold removes the ambiguous pair (row 1 <-> col 0) and keeps the clear ones.
    assert float(p[1, 0]) < 0.5 < float(p[0, 1])
    mt = pmm_matches(sim, temperature=0.1, min_prob=0.5)
    assert sorted(zip(mt.idx_a.tolist(), mt.idx_b.tolist())) == [(0, 1), (2, 3)]


def test_pmm_temperature_effect():
    sim = torch.tensor([[0.9, 0.8], [0.3, 0.85]])
    # Mutual pairs: (0,0) and (1,1). A small τ makes the clear pair's probability approach 1, a large τ flattens
    # both softmaxes toward 1/2 · 1/2.
    p_sharp = pmm_matches(sim, temperature=0.01).score
    p_soft = pmm_matches(sim, temperature=10.0).score
    assert p_sharp.min() > 0.9
    assert p_soft.max() < 0.3
    assert p_soft.min() > 0.2  # ≈ 0.25
    with pytest.raises(ValueError, match="temperature"):
        pmm_matches(sim, temperature=0.0)


def test_pmm_log_probabilities_and_mutual_pairs_equal_the_reference():
    """Both logsumexp paths (one exp while sim/τ spans <= 80, torch.logsumexp beyond: masked entries at a small τ)
    give 2·sim/τ − logsumexp_rows − logsumexp_cols, and the mutual pairs are those of a brute-force row/column
    argmax, with masked columns and a batch."""
    g = torch.Generator().manual_seed(4)
    sims = torch.rand(3, 40, 50, generator=g) * 2 - 1
    sims[:, :, :7] = -2.0  # masked reference pixels
    for tau in (0.1, 0.02):  # spans 30 (one exp) and 150 (logsumexp)
        s = sims / tau
        expected = 2 * s - torch.logsumexp(s, -1, keepdim=True) - torch.logsumexp(s, -2, keepdim=True)
        logp = pmm_log_probabilities(sims, tau)
        torch.testing.assert_close(logp, expected, atol=1e-4, rtol=1e-5)
        m = pmm_matches(sims, tau)
        got = sorted(zip(m.batch.tolist(), m.idx_a.tolist(), m.idx_b.tolist()))
        ref = [(b, i, j) for b in range(3) for i in range(40)
               for j in [int(expected[b, i].argmax())] if int(expected[b, :, j].argmax()) == i]
        assert got == sorted(ref)


def test_pool_coarse_and_normalize_do_not_depend_on_the_layout():
    """Rendered maps arrive channel-last ([H, W, D] seen as [D, H, W]), query maps channel-first; pooling (with
    and without a validity mask) and normalisation take a different kernel for each and must agree."""
    g = torch.Generator().manual_seed(6)
    hwd = torch.randn(34, 41, 16, generator=g)  # sizes not multiples of 8: the remainder rows/columns are dropped
    channel_last, channel_first = hwd.permute(2, 0, 1), hwd.permute(2, 0, 1).contiguous()
    assert channel_last.stride(0) == 1 and channel_first.stride(2) == 1
    valid = torch.rand(34, 41, generator=g) > 0.3
    for mask in (None, valid):
        a, va = pool_coarse(channel_last, 8, mask)
        b, vb = pool_coarse(channel_first, 8, mask)
        assert a.shape == b.shape == (16, 4, 5)
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)
        assert (va is None and vb is None) or torch.equal(va, vb)
    torch.testing.assert_close(l2_normalize(channel_last, dim=0), l2_normalize(channel_first, dim=0))
    torch.testing.assert_close(l2_normalize(channel_first, dim=0),
                               torch.nn.functional.normalize(channel_first, dim=0))


def test_pmm_batched_equals_unbatched():
    g = torch.Generator().manual_seed(1)
    sims = torch.rand(5, 6, 7, generator=g)
    mb = pmm_matches(sims, 0.1)
    for b in range(5):
        m = pmm_matches(sims[b], 0.1)
        sel = mb.batch == b
        assert torch.equal(mb.idx_a[sel], m.idx_a) and torch.equal(mb.idx_b[sel], m.idx_b)


def _smooth_field(d, h, w, shift=(0.0, 0.0), seed=0):
    """Features = sums of random low-frequency sinusoids evaluated at pixel centres minus `shift`, so the
    field is analytically translated by `shift` (a fractional shift is exact, no resampling)."""
    g = torch.Generator().manual_seed(seed)
    freqs = (torch.rand(d, 4, 2, generator=g) - 0.5) * 2 * (2 * math.pi / 12.0)  # wavelengths >= ~12 px
    phases = torch.rand(d, 4, generator=g) * 2 * math.pi
    ys, xs = torch.meshgrid(torch.arange(h) + 0.5 - shift[1], torch.arange(w) + 0.5 - shift[0], indexing="ij")
    arg = freqs[..., 0, None, None] * xs + freqs[..., 1, None, None] * ys + phases[..., None, None]
    f = torch.cos(arg).sum(1)  # [D, H, W]
    return _unit(f, dim=0)


@pytest.mark.parametrize("shift", [(0.3, -0.2), (-0.4, 0.1), (0.0, 0.0)])
def test_coarse_to_fine_recovers_fractional_shift(shift):
    d, h, w = 32, 64, 80
    ref = _smooth_field(d, h, w)
    query = _smooth_field(d, h, w, shift=shift)  # query(x) = ref(x - shift): ref pixel p shows up at p + shift
    qc, _ = pool_coarse(query, 8)
    rc, _ = pool_coarse(ref, 8)
    dm = coarse_to_fine_matches(query, ref, qc, rc, method="pmm", temperature=0.1)  # gauss_newton refinement
    assert dm.num_coarse > 0.8 * (h // 8) * (w // 8)
    assert len(dm) > 500
    disp = dm.query_uv - dm.ref_uv  # [P, 2]
    # Interior matches only (the refinement leaves border axes unrefined on purpose).
    inner = (dm.ref_pix[:, 0] > 1) & (dm.ref_pix[:, 0] < w - 2) & (dm.ref_pix[:, 1] > 1) & (dm.ref_pix[:, 1] < h - 2)
    err = (disp[inner] - torch.tensor(shift)).abs().max(dim=1).values
    # Each match individually within 0.1 px (measured: median ~0.014, p90 ~0.03 px; the rest is bilinear
    # interpolation error of the query field), for at least 95 % of the interior matches.
    assert (err < 0.1).float().mean() > 0.95, err.median()
    assert float(err.median()) < 0.05
    # The quadratic fit is the cheaper, biased option: right on average, within 0.1 px at the median.
    dq = coarse_to_fine_matches(query, ref, qc, rc, subpixel="quadratic")
    med = (dq.query_uv - dq.ref_uv).median(dim=0).values
    assert abs(float(med[0]) - shift[0]) < 0.1 and abs(float(med[1]) - shift[1]) < 0.1, med
    # Without refinement the displacement is quantised to integers: the error is the fractional part.
    dm0 = coarse_to_fine_matches(query, ref, qc, rc, subpixel="none")
    d0 = (dm0.query_uv - dm0.ref_uv)
    assert torch.all(d0 == d0.round())


def test_coarse_to_fine_respects_validity_masks_and_cap():
    d, h, w = 16, 32, 48
    ref = _smooth_field(d, h, w, seed=3)
    query = ref.clone()
    valid = torch.ones(h, w, dtype=torch.bool)
    valid[:, : w // 2] = False  # left half of the render is empty
    rc, rvc = pool_coarse(ref, 8, valid)
    qc, _ = pool_coarse(query, 8)
    assert rvc[:, : (w // 2) // 8].any() == False  # noqa: E712
    dm = coarse_to_fine_matches(query, ref, qc, rc, ref_valid_coarse=rvc, ref_valid_fine=valid, method="mnn")
    assert len(dm) > 0
    assert bool(valid[dm.ref_pix[:, 1], dm.ref_pix[:, 0]].all())
    # Identical maps: every match is exact.
    torch.testing.assert_close(dm.query_uv, dm.ref_uv, atol=0.05, rtol=0)
    capped = coarse_to_fine_matches(query, ref, qc, rc, ref_valid_fine=valid, max_matches=10)
    assert len(capped) == 10
    none_valid = coarse_to_fine_matches(query, ref, qc, rc, ref_valid_coarse=torch.zeros_like(rvc))
    assert len(none_valid) == 0 and none_valid.num_coarse == 0


def test_coarse_budget_keeps_the_best_match_per_block_spread_over_the_image():
    """A 12 x 10 grid of coarse cells: within a budget every match is kept; beyond it the best one of each 2x2
    (then 3x3) block, so every block still has its window; the fine stage then runs on those only."""
    from hi2gsloc_ros.localize.matching import _best_per_block

    w, h = 12, 10
    cells = torch.randperm(w * h, generator=torch.Generator().manual_seed(0))
    score = torch.rand(w * h, generator=torch.Generator().manual_seed(1))
    keep = _best_per_block(cells, score, w, h, budget=30)
    assert len(keep) == 30  # 2x2 blocks: 6 x 5
    kept = cells[keep]
    blocks = (kept // w // 2) * 6 + (kept % w) // 2
    assert sorted(blocks.tolist()) == list(range(30))  # one per block
    block_of = [(int(c) // w // 2, int(c) % w // 2) for c in cells]
    for k in keep.tolist():  # ... and the best of its block
        assert float(score[k]) == max(float(score[i]) for i in range(w * h) if block_of[i] == block_of[k])
    assert len(_best_per_block(cells, score, w, h, budget=29)) == 4 * 4  # 3x3 blocks: 4 x 4 (ceil)
    # Through the matcher: with a budget the fine stage starts from at most that many coarse matches, and the
    # matches are exact on identical maps as before.
    d, H, W = 16, 80, 96
    ref = _smooth_field(d, H, W, seed=4)
    qc, _ = pool_coarse(ref, 8)
    rc, _ = pool_coarse(ref, 8)
    full = coarse_to_fine_matches(ref, ref, qc, rc, method="mnn")
    capped = coarse_to_fine_matches(ref, ref, qc, rc, method="mnn", max_coarse=40)
    assert full.num_coarse > 100 and capped.num_coarse <= 40 and len(capped) > 0
    torch.testing.assert_close(capped.query_uv, capped.ref_uv, atol=0.05, rtol=0)
    span = capped.query_uv.max(0).values - capped.query_uv.min(0).values
    assert span[0] > 0.8 * W and span[1] > 0.8 * H  # spread over the image, not clustered


def test_coarse_to_fine_input_errors():
    f = torch.randn(8, 16, 16)
    c = torch.randn(8, 2, 2)
    with pytest.raises(ValueError, match="unknown matcher"):
        coarse_to_fine_matches(f, f, c, c, method="nn")
    with pytest.raises(ValueError, match="ratio"):
        coarse_to_fine_matches(f, f, c, torch.randn(8, 4, 4))
    with pytest.raises(ValueError, match=r"\[D, H, W\]"):
        coarse_to_fine_matches(f[0], f, c, c)


def test_softargmax_option_moves_toward_the_shift():
    d, h, w = 32, 48, 48
    ref = _smooth_field(d, h, w, seed=5)
    query = _smooth_field(d, h, w, shift=(0.4, 0.0), seed=5)
    qc, _ = pool_coarse(query, 8)
    rc, _ = pool_coarse(ref, 8)
    dm = coarse_to_fine_matches(query, ref, qc, rc, subpixel="softargmax", temperature=0.01)
    med = (dm.query_uv - dm.ref_uv).median(dim=0).values
    # Biased toward the integer pixel (documented), but on the right side of it.
    assert 0.0 < float(med[0]) <= 0.5


def test_fine_margin_removes_the_window_border_bias():
    # XFeat-like fine maps: a random 1/8 map bilinearly upsampled (features.upsample_features), nearly linear
    # inside a cell. The query is the map shifted by 3 px, as when the render is 3 px off. Without a margin,
    # every query pixel whose true match lies outside the 8×8 reference window is pinned to the window border,
    # so the mean displacement underestimates the shift (measured 2.82 px); with the 4 px margin it is unbiased
    # (measured 3.09 px).
    from hi2gsloc_ros.localize.features import upsample_features

    g = torch.Generator().manual_seed(0)
    f = upsample_features(torch.randn(1, 32, 10, 14, generator=g))[0]  # [32, 80, 112]
    shift = 3
    ref = f[:, :, 8:-8]
    query = f[:, :, 8 - shift : f.shape[2] - 8 - shift]  # query(x) = ref(x - 3)
    qc, _ = pool_coarse(query, 8)
    rc, _ = pool_coarse(ref, 8)

    def mean_dx(margin):
        dm = coarse_to_fine_matches(query, ref, qc, rc, margin=margin, subpixel="none")
        assert len(dm) > 1000
        return float((dm.query_uv[:, 0] - dm.ref_uv[:, 0]).mean())

    assert abs(mean_dx(4) - shift) < 0.15
    assert mean_dx(0) < shift - 0.15
    with pytest.raises(ValueError, match="margin"):
        coarse_to_fine_matches(query, ref, qc, rc, margin=-1)


def test_bilinear_rows_equal_grid_sample_with_border_padding():
    """The sub-pixel stage samples the fine map with row gathers of 3×3 blocks; every sample of its stencil must
    be grid_sample(align_corners=False, padding_mode="border") exactly as the method defines it, also outside the
    image (border clamp) and on the last row/column."""
    from hi2gsloc_ros.localize.matching import _GN_STENCIL, _bilinear_stencil

    g = torch.Generator().manual_seed(3)
    d, h, w = 16, 9, 13
    fine = torch.randn(d, h, w, generator=g)
    x = torch.cat([torch.rand(400, generator=g) * (w + 4) - 2, torch.tensor([0.0, 0.5, w - 0.5, w, w + 0.25])])
    y = torch.cat([torch.rand(400, generator=g) * (h + 4) - 2, torch.tensor([0.0, 0.5, h - 0.5, h, -0.25])])
    got = _bilinear_stencil(fine.reshape(d, -1).T.contiguous(), h, w, x, y, _GN_STENCIL)
    assert got.shape == (len(_GN_STENCIL), x.numel(), d)
    for s, (dx, dy) in enumerate(_GN_STENCIL):
        grid = torch.stack([2.0 * (x + dx) / w - 1.0, 2.0 * (y + dy) / h - 1.0], dim=-1)[None, None]
        expected = torch.nn.functional.grid_sample(fine[None], grid, mode="bilinear", padding_mode="border",
                                                   align_corners=False)[0, :, 0].T
        torch.testing.assert_close(got[s], expected, atol=1e-5, rtol=1e-5)
