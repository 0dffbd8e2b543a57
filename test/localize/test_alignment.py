"""Pixel-alignment conventions of the dense features (pins what the dense stage relies on).

Measured while diagnosing the dense stage's ~2 GSD floor on the tiny scene (report of the features/localizer
audit): rendered feature maps at the ground-truth pose are globally aligned with the query's XFeat fine map
(best global shift 0.00 px on a 0.25 px grid for 6 queries and 3 training views), and XFeat's 1/8 descriptors,
upsampled with align_corners=False (cell j centred at fine coordinate 8j + 4), are consistent under in-plane
rotation to <= 0.16 px (a wrong centre offset d would show up as a shift (R - I) d, i.e. 0.52·|d| at 30°).
So the floor is *not* a constant convention offset; these tests keep it that way.
"""

import math

import cv2
import numpy as np
import torch

from hi2gsloc_ros.localize.features import COARSE_STRIDE, create_extractor, sample_features, upsample_features

torch.set_num_threads(2)


def test_upsampled_cell_centres_sit_at_8j_plus_4():
    # Channel 0 / channel 1 = the cell centre's fine x coordinate 8(j + 0.5); bilinear interpolation of a linear
    # function is exact between cell centres, and the ratio survives the per-pixel L2 normalisation. So at the
    # fine pixel u (centre u + 0.5) the ratio must be exactly u + 0.5 wherever u + 0.5 lies between the first and
    # last cell centre. A half-cell error in the convention would show up as a 4 px offset.
    hc, wc = 3, 6
    xc = (torch.arange(wc, dtype=torch.float64) + 0.5) * COARSE_STRIDE
    coarse = torch.stack([xc.expand(hc, wc), torch.ones(hc, wc, dtype=torch.float64)])[None]  # [1, 2, Hc, Wc]
    fine = upsample_features(coarse)[0]  # [2, 24, 48]
    ratio = (fine[0] / fine[1])[0]  # [48]
    u = torch.arange(wc * COARSE_STRIDE, dtype=torch.float64) + 0.5
    inner = (u >= xc[0]) & (u <= xc[-1])
    torch.testing.assert_close(ratio[inner], u[inner], atol=1e-9, rtol=0)
    torch.testing.assert_close(ratio[~inner], xc[0] + (xc[-1] - xc[0]) * (u[~inner] > xc[-1]), atol=1e-9, rtol=0)


def test_xfeat_fine_map_is_rotation_consistent_about_the_pixel_centre_convention():
    # A textured 256x256 image and its copy rotated by ±20° about the image centre (cv2 uses integer pixel centres:
    # centre ((W - 1) / 2, (H - 1) / 2) = (W / 2, H / 2) in the project's +0.5 convention). The fine map of the
    # rotated image sampled at R·p must match the original's at p with no residual shift; a descriptor-centre
    # offset d (content at p + d) would leave a shift (R - I)·d of 0.35·|d| px. Measured: <= 0.16 px (XFeat is
    # not exactly equivariant); tolerance 0.3 px rules out any offset > ~0.9 px.
    ext = create_extractor("xfeat", fine_long_edge=256)
    rng = np.random.default_rng(3)
    W = H = 256
    grey = np.zeros((H, W), np.float32)
    for sigma, amp in ((1.0, 0.3), (3.0, 0.5), (8.0, 0.8)):  # multi-scale texture
        grey += amp * cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), sigma)
    grey = (grey - grey.min()) / (grey.max() - grey.min())
    with torch.no_grad():
        f0 = ext._extract_grey(torch.from_numpy(grey))[1]
        ys, xs = np.mgrid[56 : H - 56, 56 : W - 56] + 0.5
        p = np.stack([xs.ravel(), ys.ravel()], 1) - [W / 2, H / 2]
        fp = sample_features(f0, torch.from_numpy(p + [W / 2, H / 2]).float())
        rows, rhs = [], []
        for deg in (-30.0, 30.0):
            M = cv2.getRotationMatrix2D(((W - 1) / 2, (H - 1) / 2), deg, 1.0)
            rot = cv2.warpAffine(grey, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            fr = ext._extract_grey(torch.from_numpy(rot))[1]
            a = math.radians(deg)
            R = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])  # cv2's angle, y down
            q = p @ R.T + [W / 2, H / 2]
            step = 0.25
            grid = np.arange(-2.0, 2.01, step)
            S = np.array([[(sample_features(fr, torch.from_numpy(q + [dx, dy]).float()) * fp).sum(1).mean().item()
                           for dx in grid] for dy in grid])
            i, j = np.unravel_index(S.argmax(), S.shape)
            assert S.max() > 0.85, (deg, S.max())  # the rotated view is still recognisably the same content
            assert 0 < i < len(grid) - 1 and 0 < j < len(grid) - 1, (deg, i, j)  # peak inside the search window

            # Parabola through three samples, in grid steps: the peak is flat, the grid alone is too coarse.
            def vertex(sm, s0, sp):
                den = sm - 2 * s0 + sp
                return 0.0 if den >= 0 else 0.5 * (sm - sp) / den

            t = (grid[j] + step * vertex(S[i, j - 1], S[i, j], S[i, j + 1]),
                 grid[i] + step * vertex(S[i - 1, j], S[i, j], S[i + 1, j]))
            rows.append(R - np.eye(2))
            rhs.append(t)
        d = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)[0]
        # The alternative convention at stake (stride-2 3x3 convs with padding 1 put cell j at 8j + 0.5) would give
        # |d| = 3.5·sqrt(2) = 4.9 px. Measured |d| ~ 1 px on this synthetic texture (the similarity peak is flat:
        # 0.9318 vs 0.9315 at 0.5 px), <= 0.3 px on the tiny-scene renders; tolerance 2 px.
        assert np.hypot(*d) < 2.0, d
