"""Canonical-heading features: north-up extraction (features.extract with a rotation, heading_rotation_deg) and
the localizer's heading search for maps built that way.

XFeat is not rotation invariant: a survey's lines flown in opposite directions give a ground point two unrelated
descriptors, and a query at a heading the survey never flew matches neither. Extracting every view as seen
north-up gives one descriptor per ground point whatever the heading."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import pose_errors
from hi2gsloc_ros.localize.config import PhotometricConfig, SparseConfig
from hi2gsloc_ros.localize.features import create_extractor, heading_rotation_deg, sample_features
from hi2gsloc_ros.localize.pipeline import Localizer, LocalizerConfig, PosePrior
from hi2gsloc_ros.map.store import MapStore

from .tiny_scene import ALTITUDE, GSD, TRAIN_CAM, build_tiny_map, make_cloud, render_rgb, view_pose


def test_rotated_features_sample_points_without_the_fine_map(extractor):
    """The heading search samples descriptors at keypoints before (and mostly instead of) making the rotated fine
    map: those samples must be the fine map's bilinear values, at pixel centres, between them and at the border."""
    img, cam = _textured_square(seed=2)
    lazy = extractor.extract(img, cam, 37.0)
    g = torch.Generator().manual_seed(5)
    side = float(lazy.camera_fine.width)
    uv = torch.cat([torch.randint(0, int(side), (300, 2), generator=g).float() + 0.5,  # pixel centres (keypoints)
                    torch.rand(300, 2, generator=g) * (side + 2.0) - 1.0,  # anywhere, past the borders too
                    torch.tensor([[0.0, 0.0], [side, side], [0.5, side - 0.5]])])
    from_canvas = lazy.sample(uv)
    assert "fine" not in lazy.__dict__  # the fine map was not made for it
    eager = extractor.extract(img, cam, 37.0)
    expected = sample_features(eager.fine, uv)
    assert from_canvas.shape == expected.shape == (len(uv), extractor.dim)
    torch.testing.assert_close(from_canvas, expected, atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(eager.sample(uv), expected)  # once made, the fine map is what is sampled


@pytest.fixture(scope="module")
def extractor():
    return create_extractor("xfeat", fine_long_edge=128)


def _cos(a: torch.Tensor, b: torch.Tensor) -> float:
    """median per-pixel cosine of two [D, H, W] maps"""
    return float((a * b).sum(0).median())


def _textured_square(seed=0, size=128) -> np.ndarray:
    cloud = make_cloud(seed)
    cam = PinholeCamera(200.0, 200.0, size / 2, size / 2, size, size)
    return render_rgb(cloud, cam, view_pose(3.0, -4.0, ALTITUDE, 17.0)), cam


@pytest.mark.parametrize("yaw,expected", [(0.0, 0.0), (90.0, -90.0), (-90.0, 90.0), (30.0, -30.0)])
def test_heading_rotation_turns_north_up(yaw, expected):
    # tiny_scene.view_pose: yaw 0 = image top towards north (+y), yaw 90 = towards east (+x)
    T = view_pose(0.0, 0.0, ALTITUDE, yaw)
    assert abs(np.remainder(heading_rotation_deg(T) - expected + 180.0, 360.0) - 180.0) < 1e-6
    # tilted 30 deg: north is still found, within the tilt's perspective distortion of directions
    Tt = view_pose(0.0, 0.0, ALTITUDE, yaw, tilt=(20.0, 0.0))
    assert abs(np.remainder(heading_rotation_deg(Tt) - expected + 180.0, 360.0) - 180.0) < 10.0


def test_rotation_canvas_is_exact_for_quarter_and_half_turns(extractor):
    img, cam = _textured_square()
    base = extractor.extract(img, cam, 0.0)
    ccw = np.ascontiguousarray(np.rot90(img))  # the same view turned 90 deg counter-clockwise
    # turning it back by -90 deg (clockwise) must give the unrotated image's features on the rotated grid
    back = extractor.extract(ccw, cam.scaled(cam.height, cam.width), -90.0)
    assert _cos(torch.rot90(base.fine, 1, (1, 2)), back.fine) > 0.999
    assert _cos(torch.rot90(base.coarse, 1, (1, 2)), back.coarse) > 0.999
    assert torch.allclose(torch.rot90(base.keypoint_scores, 1, (0, 1)), back.keypoint_scores, atol=1e-4)
    half = extractor.extract(np.ascontiguousarray(img[::-1, ::-1]), cam, 180.0)
    assert _cos(base.fine.flip(1).flip(2), half.fine) > 0.999
    # without the rotation the descriptors of the same ground points differ: the reason for all this
    plain = extractor.extract(ccw, cam.scaled(cam.height, cam.width))
    assert _cos(torch.rot90(extractor.extract(img, cam).fine, 1, (1, 2)), plain.fine) < 0.8


def test_none_is_the_plain_image_and_the_canvas_changes_descriptors(extractor):
    img, cam = _textured_square(seed=1)
    plain = extractor.extract(img, cam)
    assert torch.equal(plain.fine, extractor.extract(img, cam, None).fine)
    canvas = extractor.extract(img, cam, 0.0)
    c = _cos(plain.fine, canvas.fine)
    assert 0.8 < c < 0.9999  # same image, other context: why maps record canonical_heading for their queries


@pytest.fixture(scope="module")
def survey_maps(tmp_path_factory):
    """The tiny scene flown as a survey (rows at headings 0 and 180 deg), built both ways."""
    root = tmp_path_factory.mktemp("heading")
    return {c: build_tiny_map(root / f"canonical_{c}", survey_headings=True, canonical_heading=c)
            for c in (True, False)}


def test_canonical_map_localizes_a_heading_the_survey_never_flew(survey_maps):
    tm = survey_maps[True]
    store = MapStore(tm.map_dir)
    assert store.extractor_info["canonical_heading"] is True
    loc = Localizer(store, LocalizerConfig(sparse=SparseConfig(detector="xfeat"),
                                           photometric=PhotometricConfig(enabled=False)))
    assert loc.canonical_heading
    for yaw in (90.0, 225.0):
        T_gt = view_pose(6.0, -4.0, ALTITUDE, yaw, (2.0, -3.0))
        r = loc.localize(render_rgb(make_cloud(0), TRAIN_CAM, T_gt), TRAIN_CAM)
        te, ae = pose_errors(r.T_cam_world, T_gt)
        assert r.status == "valid", r.reason
        assert te < 3 * GSD and ae < 0.5, (yaw, te, ae)
    # a full-pose prior fixes the heading: one candidate, same answer
    r2 = loc.localize(render_rgb(make_cloud(0), TRAIN_CAM, T_gt), TRAIN_CAM, PosePrior(T_cam_world=T_gt))
    assert r2.status == "valid" and pose_errors(r2.T_cam_world, T_gt)[0] < 3 * GSD


def test_canonical_map_has_more_sparse_inliers_than_plain_features(survey_maps):
    T_gt = view_pose(-5.0, 7.0, ALTITUDE, 90.0, (-2.0, 3.0))
    img = render_rgb(make_cloud(0), TRAIN_CAM, T_gt)
    inliers = {}
    for canonical, tm in survey_maps.items():
        loc = Localizer(MapStore(tm.map_dir), LocalizerConfig(sparse=SparseConfig(detector="xfeat"),
                                                              photometric=PhotometricConfig(enabled=False)))
        inliers[canonical] = loc.localize_sparse(img, TRAIN_CAM).estimate.num_inliers
    assert inliers[True] > 2 * max(inliers[False], 1), inliers


def test_heading_screening_runs_the_detector_only_when_it_is_not_decisive(survey_maps):
    """With an L-G.D detector the heading candidates are ranked on the extractor's keypoints. A decisive
    screening (a candidate explaining heading_accept_inlier_ratio of its matches) takes the winner without the
    detector (a CNN over the fine map); an undecided one (the accept ratio and the dominance test off) runs the
    detector once, on the winner, and keeps the better of the two sparse results. Both give the pose."""
    from hi2gsloc_ros.localize.detector import LandmarkDetector

    store = MapStore(survey_maps[True].map_dir)
    state = {k: v.detach().clone() for k, v in LandmarkDetector(64).state_dict().items()}  # untrained

    class WithDetector:
        def __getattr__(self, name):
            return getattr(store, name)

        def detector_state(self):
            return state

    T_gt = view_pose(2.0, 5.0, ALTITUDE, 100.0, (1.0, 2.0))
    image = render_rgb(make_cloud(0), TRAIN_CAM, T_gt)
    calls = {}
    for label, accept, dominance in (("decisive", 0.3, 4.0), ("undecided", 1.0, 0.0)):
        loc = Localizer(WithDetector(), LocalizerConfig(
            sparse=SparseConfig(detector="lgd", heading_candidates=4, heading_accept_inlier_ratio=accept,
                                heading_dominance_ratio=dominance),
            photometric=PhotometricConfig(enabled=False)))
        seen = calls[label] = []
        score_map = loc.detector.score_map
        loc.detector.score_map = lambda fine, seen=seen, score_map=score_map: seen.append(1) or score_map(fine)
        r = loc.localize(image, TRAIN_CAM)
        assert r.status == "valid", (label, r.reason)
        te, ae = pose_errors(r.T_cam_world, T_gt)
        assert te < 3 * GSD and ae < 0.5, (label, te, ae)
    assert len(calls["decisive"]) == 0 and len(calls["undecided"]) == 1, calls


def test_heading_dominance_skips_the_reranking():
    """No candidate reaches the accept ratio: one far ahead of the others (>= heading_dominance_ratio × the
    runner-up's inliers, and >= min_inliers) is taken as it is; close candidates, or too few inliers, are not."""
    from hi2gsloc_ros.localize.result import StageEstimate
    from hi2gsloc_ros.localize.sparse import SparseOutput, _dominant

    def outputs(*inliers):
        return [SparseOutput(StageEstimate("sparse", np.eye(4) if n >= 12 else None, 2048, n), None, None, {})
                for n in inliers]

    assert _dominant(outputs(34, 36, 36, 245), 12, 4.0)
    assert not _dominant(outputs(34, 36, 100, 245), 12, 4.0)  # the runner-up is within 4x
    assert not _dominant(outputs(0, 2, 1, 10), 12, 4.0)  # the best has too few inliers for a pose
    assert _dominant(outputs(0, 0, 0, 12), 12, 4.0)  # nothing else found a consensus at all
    assert not _dominant(outputs(34, 245), 12, 0.0)  # 0 = off
    assert not _dominant(outputs(245), 12, 4.0)  # one candidate: nothing to rank it against


def test_heading_search_stops_at_a_heading_that_explains_its_matches(survey_maps):
    """A query flown near north-up: the first candidate (0°) explains most of its matches, so the search stops
    there (one extraction for the screening instead of four) and finds the pose the full search finds."""
    tm = survey_maps[True]
    T_gt = view_pose(4.0, -2.0, ALTITUDE, 8.0, (2.0, -3.0))
    image = render_rgb(make_cloud(0), TRAIN_CAM, T_gt)
    poses, rotations = {}, {}
    for ratio in (0.3, 1.0):
        loc = Localizer(MapStore(tm.map_dir), LocalizerConfig(
            sparse=SparseConfig(detector="xfeat", heading_accept_inlier_ratio=ratio),
            photometric=PhotometricConfig(enabled=False)))
        seen = rotations[ratio] = []
        features = loc.query_input.features
        loc.query_input.features = (lambda query, rotation, seen=seen, features=features:
                                    seen.append(rotation) or features(query, rotation))
        r = loc.localize(image, TRAIN_CAM)
        assert r.status == "valid", r.reason
        poses[ratio] = r.T_cam_world
    assert rotations[1.0][:4] == [0.0, 90.0, 180.0, 270.0]  # the full search screens every candidate
    assert rotations[0.3][0] == 0.0 and 90.0 not in rotations[0.3]  # stopped at the first
    te, ae = pose_errors(poses[0.3], T_gt)
    assert te < 3 * GSD and ae < 0.5, (te, ae)
    assert pose_errors(poses[0.3], poses[1.0])[0] < GSD


def test_heading_options_are_validated():
    from hi2gsloc_ros.localize.pipeline import LocalizerError

    for bad in ({"heading_candidates": 0}, {"heading_screen_ransac_iterations": 0},
                {"prior_heading_min_inlier_ratio": 1.5}, {"heading_accept_inlier_ratio": -0.1},
                {"heading_dominance_ratio": 0.5}):
        with pytest.raises(LocalizerError, match="sparse.*heading_"):
            SparseConfig(**bad)


def test_full_pose_prior_gives_the_heading_and_a_wrong_one_falls_back_to_the_search(survey_maps):
    """A right prior heading: one extraction for the sparse stage. A prior heading 180° off (a bad compass): its
    PnP explains few matches, the heading search runs and the pose is still right."""
    loc = Localizer(MapStore(survey_maps[True].map_dir),
                    LocalizerConfig(sparse=SparseConfig(detector="xfeat"),
                                    photometric=PhotometricConfig(enabled=False)))
    rotations = []
    extract = loc.extractor.extract
    loc.extractor.extract = lambda img, cam, rotation=None: rotations.append(rotation) or extract(img, cam, rotation)
    T_gt = view_pose(-3.0, 4.0, ALTITUDE, 60.0, (1.0, -2.0))
    img = render_rgb(make_cloud(0), TRAIN_CAM, T_gt)
    sp = loc.localize_sparse(img, TRAIN_CAM, PosePrior(T_cam_world=T_gt))
    assert len(rotations) == 1 and sp.estimate.T_cam_world is not None
    rotations.clear()
    wrong = view_pose(-3.0, 4.0, ALTITUDE, 240.0, (1.0, -2.0))
    r = loc.refine_dense(loc.localize_sparse(img, TRAIN_CAM, PosePrior(T_cam_world=wrong)))
    assert len(rotations) >= 1 + 4  # the prior's heading, then the 4 candidates (+ the re-extraction)
    assert r.status == "valid", r.reason
    te, ae = pose_errors(r.T_cam_world, T_gt)
    assert te < 3 * GSD and ae < 0.5, (te, ae)
