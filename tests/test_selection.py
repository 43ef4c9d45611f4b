"""Template selection: the classical score finds a template shown under a known in-plane angle,
and candidate rotations follow the documented convention R_query = Rz(angle) @ R_template."""

import cv2
import numpy as np
import pytest

from refpose_cv.coarse import group_hypotheses, rank_candidates
from refpose_cv.config import EstimatorConfig, TemplateParams
from refpose_cv.crop import ImageQuery, bbox_from_mask, crop_image, make_crop
from refpose_cv.geometry import make_pose, rotation_about_z, rotation_angle_deg
from refpose_cv.selection import QueryCrop, inplane_angles, make_selector, rotate_about_center
from refpose_cv.templates import TEMPLATE_LIGHT, build_template_bank


@pytest.fixture(scope="module")
def bank(renderer, box_mesh):
    return build_template_bank(box_mesh, renderer, make_selector("classical"), TemplateParams(n_templates=64),
                               use_cache=False)


@pytest.mark.parametrize("template, angle", [(5, 3), (20, 10), (41, 27)])
def test_rotated_template_is_found(renderer, box_mesh, bank, template, angle):
    angles = inplane_angles(36)
    t = bank.render(renderer, box_mesh, template)
    query = rotate_about_center(t.rgb, -angles[angle])
    mask = rotate_about_center(t.mask, -angles[angle], interpolation=cv2.INTER_NEAREST)
    for m in (mask, None):
        scores = make_selector("classical").score(QueryCrop(query, m), bank.features, angles)
        assert scores.shape == (36, bank.n) and scores.dtype == np.float32
        assert np.unravel_index(np.argmax(scores), scores.shape) == (angle, template)


def test_candidate_rotation_convention(renderer, box_mesh, bank):
    """A query rendered at Rz(angle) @ R_n (object centred) ranks a candidate within a few degrees first."""
    angles = inplane_angles(36)
    K = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]])
    sel = make_selector("classical")
    for n, a in [(7, 4), (30, 15)]:
        R = rotation_about_z(angles[a]) @ bank.cam_from_obj[n, :3, :3]
        T = make_pose(R, np.array([0.0, 0.0, 400.0]) - R @ box_mesh.center)
        o = renderer.render(box_mesh, T, K, (480, 640), light=TEMPLATE_LIGHT)
        crop = make_crop(bbox_from_mask(o.mask), K, size=256, enlarge=1.4)
        q = QueryCrop(crop_image(o.rgb, crop), crop_image(o.mask, crop, interpolation=cv2.INTER_NEAREST))
        # QueryCrop is the camera-less view of an ImageQuery: the crop with its camera scores the same.
        assert isinstance(q, ImageQuery) and q.K is None
        scores = sel.score(q, bank.features, angles)
        assert np.array_equal(scores, sel.score(ImageQuery(q.image, crop.K, q.mask), bank.features, angles))
        ranked = rank_candidates(scores, angles, bank, limit=EstimatorConfig().candidate_limit)
        assert rotation_angle_deg(R, ranked[0].R) < 3.0
        groups = group_hypotheses(ranked, hypotheses=4, k=4, separation_deg=25.0, neighbour_deg=40.0)
        assert 1 <= len(groups) <= 4 and all(1 <= len(g) <= 4 for g in groups)
        seeds = [g[0].R for g in groups]
        assert all(rotation_angle_deg(a_, b_) >= 25.0 for i, a_ in enumerate(seeds) for b_ in seeds[i + 1:])
