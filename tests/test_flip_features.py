"""Local-feature flip evidence: a box and a can printed black on white (colour ratios cannot tell their flips
apart), rendered under a side light with a white-balance shift over a photograph."""

import cv2
import numpy as np
import pytest

from refpose_cv.config import EstimatorConfig
from refpose_cv.crop import ImageQuery
from refpose_cv.errors import InputError
from refpose_cv.flip_features import FeatureParams, QueryFeatures
from refpose_cv.flips import FlipParams, choose_flip, flip_candidates, flip_transforms, rate_poses
from refpose_cv.geometry import rotation_angle_deg
from refpose_cv.mesh import mesh_from_arrays
from refpose_cv.refine import projected_bbox
from refpose_cv.synth.procedural import procedural_object

from test_flips import _photo_like_query


def _printed(shape: str, seed: int):
    """A procedural box or cylinder whose UV texture is black words on light gray (a label with no colour)."""
    m = procedural_object(np.random.default_rng(seed), shape=shape, appearance="texture", diameter_range=(150, 160),
                          texture_size=64).mesh
    rng = np.random.default_rng(seed)
    tex = np.full((512, 512, 3), 235, np.uint8)
    words = ["REFPOSE", "FLIP", "CV", "6D", "POSE", "SUGAR", "SOUP", "NET 5oz", "42"]
    for _ in range(40):
        cv2.putText(tex, words[int(rng.integers(len(words)))], (int(rng.integers(0, 420)), int(rng.integers(20, 510))),
                    cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.6, 1.6)), (20, 20, 20), int(rng.integers(1, 4)))
    return mesh_from_arrays(m.vertices, m.faces, uv=m.uv, texture=tex, normals=m.normals, name=f"printed_{shape}")


@pytest.fixture(scope="module")
def printed():
    return {s: _printed(s, 3) for s in ("box", "cylinder")}


@pytest.mark.parametrize("shape", ["box", "cylinder"])
def test_features_rank_the_truth_above_its_outline_keeping_flips(renderer, printed, shape):
    """Measured agreeing matches on these 3 queries (128 px crop): truth 8-41, best outline-keeping flip 1-4;
    chroma 0.00 on every pose (gray print). The test asks for 6 and 2x the best flip, chroma within 0.1 of the
    truth."""
    mesh, rng = printed[shape], np.random.default_rng(11)
    for _ in range(3):
        img, K, T, mask = _photo_like_query(renderer, mesh, rng)
        family = flip_candidates(T, mesh)
        bbox = projected_bbox(mesh, T, K)
        chroma, iou, _ = rate_poses(img, K, mask, mesh, renderer, family, bbox, FlipParams(), min_iou=0.0)
        kept = iou[1:] >= 0.85
        assert kept.any()
        counts = QueryFeatures(img, K, mask, bbox, mesh, renderer).counts(family)
        assert counts[0] >= 6 and counts[0] > 2 * counts[1:][kept].max()
        assert np.nanmax(np.abs(chroma[1:][kept] - chroma[0])) < 0.1  # colour ratios cannot tell them apart


def test_features_turn_a_flipped_pose_back_where_chroma_cannot(renderer, printed):
    mesh, rng = printed["box"], np.random.default_rng(4)
    for axis in range(2):
        img, K, T, mask = _photo_like_query(renderer, mesh, rng)
        flipped = T @ flip_transforms(mesh)[axis]
        assert rotation_angle_deg(flipped[:3, :3], T[:3, :3]) > 170.0
        query = ImageQuery(img, K, mask)
        _, _, flip = choose_flip(query, mesh, renderer, [flipped], [0.5])
        assert flip == 0  # chroma alone keeps the flip
        feats = QueryFeatures(img, K, None, projected_bbox(mesh, flipped, K), mesh, renderer)  # box only
        pose, h, flip = choose_flip(query, mesh, renderer, [flipped], [0.5], extra=feats.score)
        assert flip != 0 and rotation_angle_deg(pose[:3, :3], T[:3, :3]) < 1.0
        # From the truth, the features keep it.
        pose, _, flip = choose_flip(query, mesh, renderer, [T], [0.5], extra=feats.score)
        assert flip == 0


def test_an_untextured_object_gives_no_evidence(renderer):
    mesh = procedural_object(np.random.default_rng(2), shape="box", appearance="uniform",
                             diameter_range=(150, 160)).mesh
    img, K, T, mask = _photo_like_query(renderer, mesh, np.random.default_rng(5))
    family = flip_candidates(T, mesh)
    score = QueryFeatures(img, K, mask, projected_bbox(mesh, T, K), mesh, renderer).score(family)
    assert score.shape == (len(family),) and np.all(score < 0.25)


def test_feature_params_and_config_are_checked():
    with pytest.raises(InputError, match="size"):
        FeatureParams(size=8)
    with pytest.raises(InputError, match="descriptor"):
        FeatureParams(descriptor="surf")
    with pytest.raises(InputError, match="radius"):
        FeatureParams(radius=0.0)
    with pytest.raises(InputError, match="min_count"):
        FeatureParams(min_count=-1)
    with pytest.raises(InputError, match="flip_feature_weight"):
        EstimatorConfig(flip_feature_weight=-0.5)
    with pytest.raises(InputError, match="flip_feature_descriptor"):
        EstimatorConfig(flip_feature_descriptor="surf")


def test_best_flip_is_the_flip_the_features_prefer(renderer, printed):
    from refpose_cv.flips import best_flip

    mesh, rng = printed["cylinder"], np.random.default_rng(6)
    img, K, T, mask = _photo_like_query(renderer, mesh, rng)
    flipped = T @ flip_transforms(mesh)[0]
    query = ImageQuery(img, K, mask)
    feats = QueryFeatures(img, K, mask, projected_bbox(mesh, flipped, K), mesh, renderer)
    pose = best_flip(query, mesh, renderer, flipped, extra=feats.score)
    assert pose is not None and rotation_angle_deg(pose[:3, :3], T[:3, :3]) < 1.0
    # Of the truth, the best flip is some other pose (never the truth itself).
    other = best_flip(query, mesh, renderer, T, extra=feats.score)
    assert other is not None and rotation_angle_deg(other[:3, :3], T[:3, :3]) > 90.0
