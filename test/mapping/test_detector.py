"""L-G.D: NMS exactness, the detector learns landmark pixels, save/load, error messages."""

import logging

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from hi2gsloc_ros.localize.detector import (
    DetectorError,
    LandmarkDetector,
    detect_keypoints,
    load_detector,
    max_pool_nms,
    save_detector,
)
from hi2gsloc_ros.mapping.detector_training import (
    DetectorTrainConfig,
    keypoint_recall,
    landmark_target,
    train_detector,
)

torch.set_num_threads(1)  # 2 threads on this oversubscribed box spin-wait: 10x slower


def test_architecture_matches_stdloc():
    det = LandmarkDetector(64)
    convs = [m for m in det.net if isinstance(m, torch.nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size, c.padding) for c in convs] == [
        (64, 128, (3, 3), (1, 1)), (128, 64, (3, 3), (1, 1)), (64, 32, (3, 3), (1, 1)), (32, 1, (3, 3), (1, 1)),
    ]
    acts = [type(m).__name__ for m in det.net if not isinstance(m, torch.nn.Conv2d)]
    assert acts == ["SiLU", "SiLU", "SiLU", "Sigmoid"]
    out = det(torch.randn(2, 64, 13, 17))
    assert out.shape == (2, 1, 13, 17) and out.min() >= 0 and out.max() <= 1
    with pytest.raises(DetectorError, match=r"expects features \[B, 64, H, W\]"):
        det(torch.randn(1, 32, 8, 8))


def test_nms_on_hand_made_map():
    s = torch.zeros(20, 30)
    s[5, 5] = 0.9   # peak
    s[5, 8] = 0.8   # within radius 4 of the 0.9 peak -> suppressed
    s[5, 12] = 0.7  # 7 px from (5,5) but within radius of the suppressed 0.8: the refinement revives it
    s[15, 25] = 0.5
    s[15, 26] = 0.5  # exact tie with its neighbour: both survive (reference behaviour)
    s[0, 29] = 0.3   # corner peak
    s[18, 2] = 0.005  # below threshold
    out = max_pool_nms(s, 4)
    expected = torch.zeros_like(s)
    for (y, x) in [(5, 5), (5, 12), (15, 25), (15, 26), (0, 29), (18, 2)]:
        expected[y, x] = s[y, x]
    assert torch.equal(out, expected)
    uv, sc = detect_keypoints(s, nms_radius=4, threshold=0.01, top_k=10)
    assert torch.equal(sc, torch.tensor([0.9, 0.7, 0.5, 0.5, 0.3]))
    # pixel centres at +0.5; tie broken in raster order
    assert torch.equal(uv, torch.tensor([[5.5, 5.5], [12.5, 5.5], [25.5, 15.5], [26.5, 15.5], [29.5, 0.5]]))
    uv2, sc2 = detect_keypoints(s, nms_radius=4, threshold=0.01, top_k=2)
    assert torch.equal(uv2, uv[:2]) and torch.equal(sc2, sc[:2])
    uv3, _ = detect_keypoints(s, nms_radius=4, threshold=0.01, border=1)
    assert [29.5, 0.5] not in uv3.tolist()
    assert torch.equal(max_pool_nms(s, 0), s)


def _simple_nms_reference(scores: torch.Tensor, r: int) -> torch.Tensor:
    """SuperGlue's simple_nms, verbatim in its max_pool2d form ([H, W] in and out)."""
    def pool(t):
        return torch.nn.functional.max_pool2d(t, kernel_size=2 * r + 1, stride=1, padding=r)

    x = scores[None, None]
    zeros = torch.zeros_like(x)
    max_mask = x == pool(x)
    for _ in range(2):
        supp_mask = pool(max_mask.float()) > 0
        supp_scores = torch.where(supp_mask, zeros, x)
        new_max_mask = supp_scores == pool(supp_scores)
        max_mask = max_mask | (new_max_mask & ~supp_mask)
    return torch.where(max_mask, x, zeros)[0, 0]


def test_nms_equals_superglue_simple_nms():
    """The NMS windows' max is cv2's dilation on the CPU (max-pool rows then columns elsewhere): either must give
    exactly SuperGlue's simple_nms, on smooth maps, plateaus of exact ties and at the borders."""
    g = torch.Generator().manual_seed(0)
    smooth = torch.nn.functional.avg_pool2d(torch.rand(1, 1, 64, 80, generator=g), 5, 1, 2)[0, 0]
    plateaus = (torch.rand(64, 80, generator=g) * 4).floor() / 4  # many exact ties
    for s in (smooth, plateaus, torch.rand(64, 80, generator=g)):
        for r in (1, 4):
            expected = _simple_nms_reference(s, r)
            assert torch.equal(max_pool_nms(s, r), expected)  # float32 on the CPU: cv2
            assert torch.equal(max_pool_nms(s.double(), r), expected.double())  # float64: cv2 too
            assert torch.equal(max_pool_nms(s.bfloat16(), r).float(), _simple_nms_reference(s.bfloat16().float(), r))


def test_landmark_target_and_recall():
    t = landmark_target(np.array([[0.2, 0.9], [3.99, 2.0], [-0.1, 1.0], [4.0, 0.5]]), 4, 3)
    expected = torch.zeros(3, 4)
    expected[0, 0] = 1
    expected[2, 3] = 1
    assert torch.equal(t, expected)
    assert keypoint_recall(torch.tensor([[1.0, 1.0]]), torch.tensor([[1.0, 2.5], [5.0, 5.0]]), 2.0) == 0.5
    assert keypoint_recall(torch.zeros(0, 2), torch.tensor([[1.0, 1.0]])) == 0.0


def _scene_maps(rng: np.random.Generator, e: torch.Tensor, n_targets: int, hw=(48, 48)):
    """Smooth random background features with a landmark descriptor e written at n_targets pixels."""
    D = e.numel()
    bg = torch.from_numpy(rng.standard_normal((1, D, hw[0] // 8, hw[1] // 8)).astype(np.float32))
    f = F.normalize(F.interpolate(bg, size=hw, mode="bilinear", align_corners=False), dim=1)[0]
    ys = rng.choice(np.arange(3, hw[0] - 3, 7), n_targets)
    xs = rng.choice(np.arange(3, hw[1] - 3, 7), n_targets)
    pts = np.unique(np.stack([xs, ys], 1), axis=0)
    f[:, pts[:, 1], pts[:, 0]] = e[:, None]
    return f, landmark_target(pts + 0.5, hw[1], hw[0]), torch.from_numpy(pts + 0.5).float()


def test_detector_learns_landmark_pixels(caplog):
    rng = np.random.default_rng(0)
    e = F.normalize(torch.from_numpy(rng.standard_normal(16).astype(np.float32)), dim=0)
    views = [_scene_maps(rng, e, 20) for _ in range(3)]
    # Positives are < 1 % of the pixels: pos_weight 10 and lr 3e-3 get past the "all background" prior in 80
    # steps (with STDLoc's unweighted BCE at lr 1e-3 a toy like this needs ~500).
    cfg = DetectorTrainConfig(iterations=80, lr=3e-3, lr_min=1.5e-3, pos_weight=10.0, crop=None, grad_accum=2,
                              log_every=50)
    with caplog.at_level(logging.INFO, logger="hi2gsloc_ros.mapping.detector_training"):
        res = train_detector([v[0] for v in views], [v[1] for v in views], config=cfg)
    first, last = np.mean(res.losses[:5]), np.mean(res.losses[-5:])
    assert last < 0.3 * first, (first, last)
    assert any("L-G.D step" in r.message for r in caplog.records)
    # Held-out view: the landmark descriptor at new places is found, with nothing else above it.
    f, _, pts = _scene_maps(np.random.default_rng(7), e, 15)
    score = res.detector.score_map(f)
    uv, sc = detect_keypoints(score, nms_radius=2, threshold=0.0, top_k=len(pts))
    assert keypoint_recall(uv, pts, radius_px=1.0) == 1.0
    assert float(score[pts[:, 1].long(), pts[:, 0].long()].min()) > float(score.median()) + 0.2


def test_training_is_seeded_and_save_load_roundtrip(tmp_path):
    rng = np.random.default_rng(1)
    e = F.normalize(torch.ones(16), dim=0)
    f, t, _ = _scene_maps(rng, e, 5, hw=(32, 40))
    cfg = DetectorTrainConfig(iterations=3, crop=24, grad_accum=1, log_every=0, seed=3)
    a = train_detector([f.half()], [t], config=cfg)  # float16 storage is accepted
    b = train_detector([f.half()], [t], config=cfg)
    assert a.losses == b.losses and len(a.losses) == 3
    for k, v in a.detector.state_dict().items():
        assert torch.equal(v, b.detector.state_dict()[k]), k
    path = tmp_path / "detector.pt"
    save_detector(a.detector, path)
    loaded = load_detector(path)
    assert loaded.dim == 16
    torch.testing.assert_close(loaded.score_map(f), a.detector.score_map(f))
    with pytest.raises(DetectorError, match="not an L-G.D state dict"):
        LandmarkDetector.from_state_dict({"foo": torch.zeros(1)})
    sd = a.detector.state_dict()
    sd.pop("net.6.bias")
    with pytest.raises(DetectorError, match="does not match the L-G.D architecture"):
        LandmarkDetector.from_state_dict(sd)
    with pytest.raises(DetectorError, match="same non-zero number"):
        train_detector([f], [], iterations=1)
    with pytest.raises(DetectorError, match=r"view 0: features must be \[16, H, W\]"):
        train_detector([f], [t[:-1]], iterations=1)
