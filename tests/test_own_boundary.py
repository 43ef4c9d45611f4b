"""The own-boundary silhouette term (issue 9, eighth session, branch occl8): signed silhouette matches, their trust
on a visible mask, the flow's motion along the contour, and refinement of a rendered object whose mask an
occluder cuts."""

import cv2
import numpy as np
import pytest

from refpose_cv import EstimatorConfig
from refpose_cv.contour import (boundary_trust, contour_matches, query_edges, silhouette_points, subpixel_mask_matches,
                                 tangential_motion)
from refpose_cv.crop import ImageQuery
from refpose_cv.errors import InputError
from refpose_cv.flow import FlowEstimator
from refpose_cv.geometry import make_pose, rotation_angle_deg
from refpose_cv.refine import RefineState, refine_classical


def _disc(radius, size=128, centre=(64, 64)):
    m = np.zeros((size, size), np.uint8)
    cv2.circle(m, centre, radius, 1, -1)
    return m.astype(bool)


def test_matches_are_signed_outward_for_a_larger_mask_and_inward_for_a_smaller_one():
    """A reference disc of radius 30 matched to query discs of radius 35 and 25: offsets near +5 and -5 px, along
    unit outward normals (the silhouette point plus offset times normal is the match)."""
    ref = _disc(30)
    geometry = np.ones((128, 128, 3), np.float32)
    for radius, sign in ((35, 1.0), (25, -1.0)):
        e, dirs = query_edges(np.zeros((128, 128), np.uint8), _disc(radius))
        target, obj, offsets, normals = contour_matches(ref, geometry, e, dirs)
        assert len(target) > 50 and obj.shape == (len(target), 3)
        assert np.median(offsets) == pytest.approx(5.0 * sign, abs=1.5)
        assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
        source = target - offsets[:, None] * normals
        outward = ((source - 64.0) * normals).sum(1)  # the normals point away from the disc's centre
        assert (outward > 0).mean() > 0.95


def test_trust_of_constructed_matches():
    """Outward matches and inward ones within the pose's own error are trusted; inward ones beyond it weigh
    ``inward_weight``; a match on the image border's cut weighs 0."""
    offsets = np.array([3.0, 1.0, -2.5, -8.0, -5.0, 2.0, 0.0])
    targets = np.array([[50, 50], [60, 50], [70, 50], [80, 50], [90, 50], [100, 50], [126, 60]], float)
    outside = np.zeros((128, 128), bool)
    outside[:, 127:] = True  # the crop's last column lies beyond the image
    w = boundary_trust(offsets, targets, inward_tol_px=2.0, inward_weight=0.25, outside=outside)
    # the outward offsets (3, 1, 2) put the tolerance at their 90th percentile, 2.8 px
    assert w.tolist() == [1.0, 1.0, 1.0, 0.25, 0.25, 1.0, 0.0]
    only_in = boundary_trust(-np.array([1.0, 3.0, 6.0]), targets[:3], inward_tol_px=2.0, inward_weight=0.0)
    assert only_in.tolist() == [1.0, 0.0, 0.0]


def test_tangential_motion_of_a_uniform_flow():
    """The object moved 3 px right in the query (flow query -> reference (-3, 0)): at the disc's top the motion is
    along the contour and comes back whole; at its right side it is along the normal and is removed."""
    flow = np.zeros((128, 128, 2), np.float32)
    flow[..., 0] = -3.0
    valid = _disc(28)
    points = np.array([[64.0, 34.0], [94.0, 64.0]])
    normals = np.array([[0.0, -1.0], [1.0, 0.0]])
    d = tangential_motion(flow, valid, points, normals)
    assert d[0] == pytest.approx([3.0, 0.0], abs=1e-4)
    assert d[1] == pytest.approx([0.0, 0.0], abs=1e-4)
    assert np.allclose(tangential_motion(flow, np.zeros_like(valid), points, normals), 0.0)


def test_config_checks_the_fields():
    with pytest.raises(InputError, match="silhouette_occlusion"):
        EstimatorConfig(silhouette_occlusion="yes")
    with pytest.raises(InputError, match="silhouette_inward_weight"):
        EstimatorConfig(silhouette_inward_weight=1.5)
    c = EstimatorConfig(silhouette_occlusion="mask", silhouette_slide="mask")
    assert c.refine_params(with_mask=True).occlusion_aware and c.refine_params(with_mask=True).silhouette_slide
    assert not c.refine_params(with_mask=False).silhouette_slide
    assert not c.estimated_mask_refine_params().occlusion_aware
    assert EstimatorConfig(silhouette_slide="all").estimated_mask_refine_params().silhouette_slide


def _refined_errors(renderer, mesh, config, *, occluded_share, seeds):
    """Rotation errors (deg) after 5 refinement iterations from perturbed poses, the right ``occluded_share`` of
    the object's projected width hidden by a striped bar (image and visible mask)."""
    from helpers import synthetic_query

    flow = FlowEstimator(preset="medium")
    params = config.refine_params(with_mask=True)
    errors = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        img, K, T, mask = synthetic_query(renderer, mesh, rng)
        off = make_pose(T[:3, :3] @ cv2.Rodrigues(np.radians(rng.uniform(-5, 5, 3)))[0],
                        T[:3, 3] + rng.uniform(-8, 8, 3) * [1, 1, 3])
        if occluded_share:
            ys, xs = np.nonzero(mask)
            cut = int(xs.max() - occluded_share * (xs.max() - xs.min()))
            bar = np.zeros_like(mask)
            bar[ys.min() - 10:ys.max() + 10, cut:xs.max() + 20] = True
            img = img.copy()
            img[bar] = (np.indices(mask.shape)[0][bar, None] // 6 % 2 * 120 + 60).astype(np.uint8)
            mask = mask & ~bar
        s = refine_classical(ImageQuery(img, K, mask), RefineState(off), mesh, renderer, flow, params,
                             iterations=5, rng=np.random.default_rng(0))
        errors.append(rotation_angle_deg(s.cam_from_obj[:3, :3], T[:3, :3]))
    return np.array(errors)


@pytest.mark.parametrize("occluded_share", [0.0, 0.4])
def test_own_boundary_term_refines_nearer_the_truth(renderer, box_mesh, occluded_share):
    """A rendered box, unoccluded and with 40 % of its width hidden by an occluder (cut from its visible mask),
    refined from 2-6 degrees off: the plain silhouette term holds the pose still along the contour and ends
    about where it started; the own-boundary term (slide + occlusion weights) ends within a fraction of it.
    The plain term is that of point pairs (``silhouette_normal="off"``): the default finishing LM counts the
    silhouette along its normals only, so it no longer holds the pose along the contour (there the plain
    term's median ends 2.4 / 13.4 degrees off, the own-boundary term's 0.5 / 1.1)."""
    seeds = range(4)
    plain = _refined_errors(renderer, box_mesh, EstimatorConfig(silhouette_slide="off", silhouette_normal="off"),
                            occluded_share=occluded_share, seeds=seeds)
    own = _refined_errors(renderer, box_mesh, EstimatorConfig(silhouette_slide="mask", silhouette_occlusion="mask"),
                          occluded_share=occluded_share, seeds=seeds)
    assert np.median(own) < 2.0
    assert np.median(plain) > np.median(own) + 2.0


# -- sub-pixel silhouette matches on a mask (twelfth session, branch depth12): EstimatorConfig.silhouette_subpixel --
def _sampled_disc(radius, size=128, centre=(64.3, 63.7)):
    """A disc as a camera samples it: a pixel is in where its centre is."""
    u, v = np.meshgrid(np.arange(size), np.arange(size))
    return (u - centre[0]) ** 2 + (v - centre[1]) ** 2 <= radius * radius


def test_subpixel_matches_measure_a_grown_disc_exactly():
    """A reference disc of radius 30 matched to sampled query discs of radius 30, 30.3, 31, 35 and 25 about the same
    centre: the sub-pixel offsets average 0, +0.3, +1, +5 and -5 px over centres anywhere in a pixel (to 0.05 px;
    one centre's lattice alone is off by up to ~0.05), where the pixel search reads less than 0.8 for 1 (it finds a
    grown mask's boundary short of where it is: the inward bias); identical masks match at offset 0 exactly."""
    geometry = np.ones((128, 128, 3), np.float32)
    centres = np.random.default_rng(0).uniform(63.5, 64.5, (8, 2))
    for radius in (30.0, 30.3, 31.0, 35.0, 25.0):
        means, pixel = [], []
        for c in centres:
            ref, query = _sampled_disc(30, centre=c), _sampled_disc(radius, centre=c)
            target, obj, offsets, normals = subpixel_mask_matches(ref, geometry, query)
            assert len(target) > 70 and obj.shape == (len(target), 3)
            means.append(offsets.mean())
            if radius == 30.0:
                assert np.all(offsets == 0.0) and len(target) == len(silhouette_points(ref)[0])
            e, dirs = query_edges(np.zeros((128, 128), np.uint8), query)
            pixel.append(contour_matches(ref, geometry, e, dirs)[2].mean())
        assert np.mean(means) == pytest.approx(radius - 30.0, abs=0.05)
        if radius == 31.0:
            assert np.mean(pixel) < 0.8
    ref, query = _sampled_disc(30), _sampled_disc(31)
    assert len(subpixel_mask_matches(ref, geometry, query, untrusted=np.ones((128, 128), bool))[0]) == 0
    with pytest.raises(InputError, match="sigma_px"):
        subpixel_mask_matches(ref, geometry, query, sigma_px=0.0)
    with pytest.raises(InputError, match="one shape"):
        subpixel_mask_matches(ref, geometry, query[:64])


def test_subpixel_matches_at_the_true_pose(renderer, box_mesh):
    """A rendered box with its own mask (rendered at the image's resolution), viewed at its true pose: the pixel
    search finds the mask's boundary a mean 0.09-0.2 crop px inside the render's (the bias that holds refinement's
    depth too far); the sub-pixel matches within 0.07 px of it."""
    from helpers import synthetic_query
    from refpose_cv.refine import _view_at, _view_matches

    for seed in range(3):
        img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(seed))
        means = {}
        for mode in ("off", "mask"):
            params = EstimatorConfig(silhouette_subpixel=mode).refine_params(with_mask=True)
            view = _view_at(ImageQuery(img, K, mask), T, box_mesh, renderer, params)
            means[mode] = _view_matches(view, params)[2].mean()
        assert means["off"] < -0.08
        assert abs(means["mask"]) < 0.07


def test_subpixel_field():
    with pytest.raises(InputError, match="silhouette_subpixel"):
        EstimatorConfig(silhouette_subpixel=True)
    c = EstimatorConfig(silhouette_subpixel="mask")
    assert c.refine_params(with_mask=True).silhouette_subpixel and not c.refine_params(with_mask=False).silhouette_subpixel
    assert not c.estimated_mask_refine_params().silhouette_subpixel
    assert EstimatorConfig(silhouette_subpixel="all").estimated_mask_refine_params().silhouette_subpixel
    assert EstimatorConfig().refine_params(with_mask=True).silhouette_subpixel  # "mask", the default
    assert not EstimatorConfig(silhouette_subpixel="off").refine_params(with_mask=True).silhouette_subpixel
