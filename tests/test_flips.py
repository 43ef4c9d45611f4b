"""Flip-aware final score: a textured box whose outline is symmetric, rendered under other lighting."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from refpose_cv.crop import ImageQuery
from refpose_cv.errors import InputError, InputTypeError
from refpose_cv.flips import FlipParams, appearance_measure, choose_flip, flip_candidates, flip_transforms, rate_poses
from refpose_cv.geometry import make_pose, rotation_angle_deg
from refpose_cv.refine import projected_bbox
from refpose_cv.render import Light
from refpose_cv.synth.procedural import procedural_object

from helpers import box_with_a_red_top, random_rotation


@pytest.fixture(scope="module")
def printed_box():
    """A procedural box with a texture on its faces (UV-mapped, as a printed carton is)."""
    return procedural_object(np.random.default_rng(3), shape="box", appearance="texture", diameter_range=(150, 160),
                             texture_size=256).mesh


def _photo_like_query(renderer, mesh, rng):
    """The mesh at a random pose, lit from the side, with a white-balance shift and noise, over a photo."""
    from skimage import data

    K = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]])
    T = make_pose(random_rotation(rng), np.array([rng.uniform(-40, 40), rng.uniform(-30, 30), rng.uniform(500, 600)]))
    light = Light(direction_cam=(0.6, 0.3, 0.75), ambient=0.3, diffuse=0.8, specular=0.2)
    o = renderer.render(mesh, T, K, (480, 640), light=light)
    gain = np.array([0.85, 1.0, 1.15])  # B, G, R: a warmer camera than the renderer
    fg = np.clip(o.rgb * gain + rng.normal(0, 3, o.rgb.shape), 0, 255)
    bg = cv2.resize(cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR), (640, 480))
    return np.where(o.mask[..., None], fg, bg).astype(np.uint8), K, T, o.mask


def test_flip_transforms_are_half_turns_that_keep_a_box_outline(renderer, printed_box):
    flips = flip_transforms(printed_box)
    centre = 0.5 * (printed_box.bbox_min + printed_box.bbox_max)
    for F in flips:
        R = F[:3, :3]
        assert np.allclose(R @ R, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
        assert np.isclose(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))), 180.0)
        assert np.allclose(R @ centre + F[:3, 3], centre)
    img, K, T, mask = _photo_like_query(renderer, printed_box, np.random.default_rng(0))
    _, iou, _ = rate_poses(img, K, mask, printed_box, renderer, flip_candidates(T, printed_box),
                           projected_bbox(printed_box, T, K))
    n = len(flips)
    assert len(iou) == 2 * (1 + n) and iou[0] == 1.0
    assert np.all(iou[1:n + 1] > 0.9)  # every half-turn of a box about its axes keeps its outline
    # About the viewing ray only up to perspective (measured 0.754 on this 131 mm box at 540 mm).
    assert np.all(iou[n + 1:] > 0.7) and np.all(iou[n + 1:] < 0.95)


def test_chroma_ranks_the_truth_above_its_flips(renderer, printed_box):
    """Measured margins (truth minus best flip) on these 5 queries: 0.14-0.49 (truth 0.64-0.84); the test asks for
    0.1. Gray measures fail here: under the side light the faces' shading changes, and the gradient correlation
    of the truth itself is -0.73 to 0.34 (the chroma ratios cancel shading and the white-balance shift)."""
    rng = np.random.default_rng(11)
    for _ in range(5):
        img, K, T, mask = _photo_like_query(renderer, printed_box, rng)
        scores, iou, _ = rate_poses(img, K, mask, printed_box, renderer, flip_candidates(T, printed_box),
                                    projected_bbox(printed_box, T, K), FlipParams(measure="chroma"))
        assert scores[0] > 0.5
        assert scores[0] > scores[1:].max() + 0.1


def test_choose_flip_turns_a_flipped_pose_back(renderer, printed_box):
    rng = np.random.default_rng(4)
    for axis in range(3):
        img, K, T, mask = _photo_like_query(renderer, printed_box, rng)
        flipped = T @ flip_transforms(printed_box)[axis]
        assert rotation_angle_deg(flipped[:3, :3], T[:3, :3]) > 170.0
        pose, h, flip = choose_flip(ImageQuery(img, K, mask), printed_box, renderer, [flipped], [0.5])
        assert (h, flip) == (0, axis + 1) and rotation_angle_deg(pose[:3, :3], T[:3, :3]) < 1.0
        # From the truth itself nothing changes; ranked second (lower outline agreement), the truth still wins,
        # as itself or as the flip of the first.
        pose, h, flip = choose_flip(ImageQuery(img, K, mask), printed_box, renderer, [T], [0.5])
        assert (h, flip) == (0, 0) and np.array_equal(pose, T)
        pose, h, flip = choose_flip(ImageQuery(img, K, mask), printed_box, renderer, [flipped, T], [0.55, 0.5])
        assert (h, flip) != (0, 0) and rotation_angle_deg(pose[:3, :3], T[:3, :3]) < 1.0


def test_no_decision_without_printing_or_pixels(renderer, box_mesh, printed_box):
    """A one-colour object cannot tell its flips apart: the pose is kept (margin); too few pixels: kept too."""
    from refpose_cv.mesh import mesh_from_arrays

    plain = mesh_from_arrays(box_mesh.vertices, box_mesh.faces, vertex_colors=np.full((len(box_mesh.vertices), 3), 0.6))
    img, K, T, mask = _photo_like_query(renderer, plain, np.random.default_rng(2))
    flipped = T @ flip_transforms(plain)[0]
    pose, h, flip = choose_flip(ImageQuery(img, K, mask), plain, renderer, [flipped], [0.5])
    assert (h, flip) == (0, 0) and np.array_equal(pose, flipped)
    img, K, T, _ = _photo_like_query(renderer, printed_box, np.random.default_rng(2))
    tiny = np.zeros(img.shape[:2], bool)
    tiny[240:243, 320:323] = True
    flipped = T @ flip_transforms(printed_box)[0]
    assert choose_flip(ImageQuery(img, K, tiny), printed_box, renderer, [flipped], [0.5])[1:] == (0, 0)


def test_bad_inputs_raise_naming_the_argument(box_mesh):
    img = np.zeros((32, 32, 3), np.uint8)
    with pytest.raises(InputError, match="measure"):
        appearance_measure(img, img, np.ones((32, 32), bool), "sift")
    with pytest.raises(InputError, match="region"):
        appearance_measure(img, img, np.ones((16, 16), bool))
    with pytest.raises(InputError, match="render_bgr"):
        appearance_measure(img, img[..., 0], np.ones((32, 32), bool))
    with pytest.raises(InputError, match="measure"):
        FlipParams(measure="nope")
    with pytest.raises(InputError, match="min_iou"):
        FlipParams(min_iou=1.5)
    with pytest.raises(InputError, match="cam_from_obj"):
        flip_candidates(np.full((4, 4), np.nan), box_mesh)
    with pytest.raises(InputError, match="agreements"):
        choose_flip(ImageQuery(img, np.eye(3), None), box_mesh, None, [np.eye(4)], [0.5, 0.2])
    with pytest.raises(InputTypeError, match="mesh"):
        flip_transforms("box.ply")
    from refpose_cv import EstimatorConfig

    with pytest.raises(InputError, match="measure"):
        EstimatorConfig(flip_measure="colour")


def test_estimator_flip_check_turns_a_flipped_estimate(renderer, printed_box, tmp_path):
    """On this query every coarse hypothesis is 160-180 degrees off and the estimator without the flip check ends
    163 degrees off (measured); with it, a flip of a hypothesis is chosen (traced) and the estimate is no flip.
    The classical selector without keypoint hypotheses makes that all-flipped case (the defaults find the truth)."""
    from refpose_cv import EstimatorConfig, PoseEstimator

    img, K, T, mask = _photo_like_query(renderer, printed_box, np.random.default_rng(5))
    with PoseEstimator(printed_box, renderer=renderer, cache_dir=tmp_path,
                       config=EstimatorConfig(flip_measure="chroma", n_templates=64, selector="classical",
                                              keypoint_hypotheses=0)) as est:
        trace = {}
        res = est.estimate(img, K, mask=mask, trace=trace)
    h, flip = trace["flip"]
    assert res.success and flip != 0 and trace["best"] == h
    assert min(rotation_angle_deg(p[:3, :3], T[:3, :3]) for p, _ in trace["hypotheses"]) > 150.0
    assert rotation_angle_deg(T[:3, :3], res.R) < 30.0


def test_the_flip_set_generator_makes_only_the_shapes_asked_for():
    """``refpose synth --procedural-shapes box,cylinder --procedural-appearance texture`` (the flip set)."""
    from refpose_cv.synth.procedural import procedural_objects

    objs = procedural_objects(4, np.random.default_rng(0), shapes=("box", "cylinder"), appearance="texture",
                              texture_size=64)
    assert sorted(o.source for o in objs) == ["procedural:box"] * 2 + ["procedural:cylinder"] * 2
    assert all(o.mesh.is_textured and not o.symmetries_discrete and not o.symmetries_continuous for o in objs)
    with pytest.raises(InputError, match="shapes"):
        procedural_objects(2, np.random.default_rng(0), shapes=("box", "pyramid"))
    with pytest.raises(InputError, match="shapes"):
        procedural_objects(2, np.random.default_rng(0), shapes=())


def test_the_spin_family_holds_the_half_turns_of_a_textured_cylinder_at_any_phase(renderer):
    """A textured cylinder started at a half turn across its axis at a phase the principal-axis flips miss: with
    ``spin=12`` the family holds the truth and choose_flip turns the pose back; off, the family is as before."""
    from refpose_cv.config import EstimatorConfig
    from refpose_cv.diagnose import symmetric_rotation_errors_deg
    from refpose_cv.flips import revolution_axis, spin_transforms

    can = procedural_object(np.random.default_rng(5), shape="cylinder", appearance="texture", diameter_range=(150, 160),
                            texture_size=256).mesh
    axis = revolution_axis(can)
    assert axis is not None
    spins = spin_transforms(can, 12)
    assert spins.shape == (22, 4, 4)
    assert np.allclose(spins[:11, :3, :3] @ axis, axis, atol=1e-9)  # turns about the axis
    assert np.allclose(spins[11:, :3, :3] @ axis, -axis, atol=1e-9)  # and half turns across it
    img, K, T, mask = _photo_like_query(renderer, can, np.random.default_rng(7))
    start = T @ spins[11 + 3]  # the half turn across the axis composed with the turn by 120 degrees: self-inverse
    errs = lambda fam: symmetric_rotation_errors_deg(fam[:, :3, :3], T[:3, :3], np.eye(3)[None])  # noqa: E731
    assert errs(flip_candidates(start, can)).min() > 20.0
    assert np.array_equal(flip_candidates(start, can, 0), flip_candidates(start, can))
    assert errs(flip_candidates(start, can, 12)).min() < 0.01
    pose, _, flip = choose_flip(ImageQuery(img, K, mask), can, renderer, [start], [0.5], FlipParams(spin=12))
    assert flip > 0 and rotation_angle_deg(pose[:3, :3], T[:3, :3]) < 1.0
    box = box_with_a_red_top()  # a (60, 80, 100) mm box: three distinct moments, no axis
    assert revolution_axis(box) is None and spin_transforms(box, 12).shape == (0, 4, 4)
    for bad in (1, 37, True, 2.5):
        with pytest.raises(InputError, match="spin"):
            FlipParams(spin=bad)
    with pytest.raises(InputError, match="spin"):
        EstimatorConfig(flip_spin=1)
    assert EstimatorConfig(flip_spin=12).flip_params().spin == 12


def test_flip_spin_check_off_keeps_the_spin_family_to_the_rechecks():
    from refpose_cv.config import EstimatorConfig

    c = EstimatorConfig(flip_spin=6, flip_spin_check=False)
    assert (c.flip_params().spin, c.flip_params(check=True).spin) == (6, 0)
    assert EstimatorConfig(flip_spin=6).flip_params(check=True).spin == 6
    masked = EstimatorConfig(mask_preset="fast_masks_spin6r").mask_config()
    assert (masked.flip_spin, masked.flip_spin_check, masked.flip_recheck) == (6, False, True)
    with pytest.raises(InputError, match="flip_spin_check"):
        EstimatorConfig(flip_spin_check="no")


def test_spin_top_sends_only_the_best_spin_members_by_colour_on_to_extra(renderer):
    """With ``spin_top=2`` the textured cylinder's ``extra`` (verifier, encoder) sees the hypothesis, its outline-
    keeping principal-axis flips and only 2 of its 22 spin members, and choose_flip still turns the pose back to
    the truth (the colour ratios alone rank it among the best 2); ``spin_top=0`` sends every rated member on.
    ``spin_size=64`` ranks the members on a 64 px crop first, with the same outcome."""
    from refpose_cv.config import EstimatorConfig
    from refpose_cv.flips import spin_transforms

    can = procedural_object(np.random.default_rng(5), shape="cylinder", appearance="texture", diameter_range=(150, 160),
                            texture_size=256).mesh
    img, K, T, mask = _photo_like_query(renderer, can, np.random.default_rng(7))
    start = T @ spin_transforms(can, 12)[11 + 3]
    n_base = len(flip_candidates(start, can))
    seen = {}

    def extra(family):
        seen[len(seen)] = family
        return np.zeros(len(family))

    def sent(top, size=0):
        seen.clear()
        pose, _, flip = choose_flip(ImageQuery(img, K, mask), can, renderer, [start], [0.5],
                                    FlipParams(spin=12, spin_top=top, spin_size=size), extra=extra)
        members = [m for m in seen[0][1:] if not any(np.allclose(m, f) for f in flip_candidates(start, can))]
        return pose, flip, len(members)

    pose, flip, n_spin = sent(2)
    assert n_spin == 2 and flip >= n_base and rotation_angle_deg(pose[:3, :3], T[:3, :3]) < 1.0
    assert sent(0)[2] > 2
    # ranked on a 64 px crop first: only the best 2 are rendered with the family; the flip indexes the full family
    pose, flip, n_spin = sent(2, 64)
    assert n_spin == 2 and rotation_angle_deg(pose[:3, :3], T[:3, :3]) < 1.0
    assert np.allclose(flip_candidates(start, can, 12)[flip], pose)
    for bad in (8, 2000, True, 64.0):
        with pytest.raises(InputError, match="spin_size"):
            FlipParams(spin=12, spin_top=2, spin_size=bad)
    with pytest.raises(InputError, match="spin_size"):
        EstimatorConfig(flip_spin=12, flip_spin_top=2, flip_spin_size=8)
    for bad in (-1, True, 1.5):
        with pytest.raises(InputError, match="spin_top"):
            FlipParams(spin=12, spin_top=bad)
        with pytest.raises(InputError, match="flip_spin_top"):
            EstimatorConfig(flip_spin_top=bad)
    masked = EstimatorConfig(mask_preset="fast_masks_spin_cheap").mask_config()
    assert (masked.flip_spin, masked.flip_spin_top, masked.flip_params(check=True).spin_top) == (12, 2, 2)


def test_log_chroma_brightness_is_the_channel_mean_bit_for_bit():
    """The brightness of ``_log_chroma`` sums the channels itself: the same float32 values as NumPy's mean."""
    import cv2

    from refpose_cv.flips import _CHROMA_SIGMAS, _log_chroma

    rng = np.random.default_rng(3)
    for _ in range(4):
        bgr = rng.integers(0, 256, (96, 80, 3), dtype=np.uint8)
        for sigma in _CHROMA_SIGMAS:
            x = cv2.GaussianBlur(bgr.astype(np.float32), (0, 0), sigma) + 4.0
            lc, bright = _log_chroma(bgr, sigma)
            want = x.mean(axis=-1) / 255.0
            assert bright.dtype == want.dtype == np.float32 and np.array_equal(bright, want)
            assert lc.shape == (96, 80, 2) and lc.dtype == np.float32


def test_spin_noise_lowers_the_spin_members_by_their_spread_and_keeps_a_print_that_fixes_the_spin(renderer):
    """``spin_noise``: the textured cylinder's spin members are rated lower by the spread of their family's spin
    ratings (the 64 px ranking's with ``spin_size``), the principal-axis members are untouched, and a print that
    fixes the spin still wins: choose_flip turns the pose back to the truth. The same against a pose that is the
    truth: it is kept. Non-bool values are refused."""
    from refpose_cv.config import EstimatorConfig
    from refpose_cv.flips import _rated_family, spin_transforms

    can = procedural_object(np.random.default_rng(5), shape="cylinder", appearance="texture", diameter_range=(150, 160),
                            texture_size=256).mesh
    img, K, T, mask = _photo_like_query(renderer, can, np.random.default_rng(7))
    query = ImageQuery(img, K, mask)
    start = T @ spin_transforms(can, 12)[11 + 3]
    n_base = len(flip_candidates(start, can))
    for size in (0, 64):
        plain = FlipParams(spin=12, spin_top=2, spin_size=size)
        fam0, _, s0, _, u0 = _rated_family(query, can, renderer, start, plain)
        fam1, _, s1, _, u1 = _rated_family(query, can, renderer, start, replace(plain, spin_noise=True))
        assert np.array_equal(fam0, fam1) and np.array_equal(u0, u1)
        np.testing.assert_array_equal(s0[:n_base], s1[:n_base])
        drop = (s0 - s1)[n_base:][np.isfinite(s0[n_base:])]
        assert len(drop) and np.all(drop > 0.01) and np.allclose(drop, drop[0])  # one spread, subtracted from each
        params = replace(plain, spin_noise=True)
        pose, _, flip = choose_flip(query, can, renderer, [start], [0.5], params)
        assert flip >= n_base and rotation_angle_deg(pose[:3, :3], T[:3, :3]) < 1.0
        assert choose_flip(query, can, renderer, [T], [0.5], params)[2] == 0
    for bad in (1, "yes", None):
        with pytest.raises(InputError, match="spin_noise"):
            FlipParams(spin=12, spin_noise=bad)
        with pytest.raises(InputError, match="flip_spin_noise"):
            EstimatorConfig(flip_spin_noise=bad)
    assert EstimatorConfig(flip_spin_noise=True).flip_params(check=True).spin_noise
