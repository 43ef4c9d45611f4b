"""More hypothesis seeds ranked by the verifier before the warping (``hypothesis_seeds``): real renders, real
ONNX sessions, the real template bank."""

import numpy as np
import pytest

from helpers import synthetic_query
from refpose_cv.coarse import Candidate, keep_seeds, seed_pose
from refpose_cv.crop import bbox_from_mask, make_crop
from refpose_cv.errors import InputError
from refpose_cv.geometry import ray_rotation, rotation_about_z, rotation_angle_deg
from refpose_cv.selection import inplane_angles
from refpose_cv.verifier import selection_encoder_of


def test_keep_seeds_by_logit_first_kept_and_prior():
    logits = np.array([0.0, -1.0, 3.0, 1.0, 2.0, -2.0])
    scores = np.array([6.0, 5.0, 4.0, 3.0, 2.0, 1.0])  # the selector's order, best first
    assert keep_seeds(logits, scores, hypotheses=3) == [2, 3, 4]
    assert keep_seeds(logits, scores, hypotheses=3, keep_first=1) == [0, 2, 4]
    assert keep_seeds(logits, scores, hypotheses=3, keep_first=3) == [0, 1, 2]
    # a large prior weight turns the ranking back into the selector's order
    assert keep_seeds(logits, scores, hypotheses=3, prior_weight=100.0) == [0, 1, 2]
    assert keep_seeds(logits[:2], scores[:2], hypotheses=3) == [0, 1]


def test_seed_config_is_checked():
    from refpose_cv import EstimatorConfig

    with pytest.raises(InputError, match="hypothesis_seeds"):
        EstimatorConfig(hypotheses=4, hypothesis_seeds=3)
    with pytest.raises(InputError, match="hypothesis_seed_pose"):
        EstimatorConfig(hypothesis_seeds=8, hypothesis_seed_pose="flow")
    with pytest.raises(InputError, match="hypothesis_seed_keep"):
        EstimatorConfig(hypothesis_seeds=8, hypothesis_seed_keep=5)
    assert EstimatorConfig(hypothesis_seeds=4).hypothesis_seeds == 4


def _candidates_around(bank, K_crop, R_true, n_wrong=7):
    """The (template, angle) candidate nearest the truth (as the crop sees it) and ``n_wrong`` others at least
    60 degrees from it and from each other."""
    ray = ray_rotation(K_crop, bank.size)
    cands = [Candidate(n, float(a), 0.0, rotation_about_z(a) @ bank.cam_from_obj[n, :3, :3])
             for a in inplane_angles(36) for n in range(len(bank.cam_from_obj))]
    err = np.array([rotation_angle_deg(ray @ c.R, R_true) for c in cands])
    true = cands[int(np.argmin(err))]
    wrong = []
    for i in np.argsort(-err):
        c = cands[int(i)]
        if err[i] >= 60.0 and all(rotation_angle_deg(c.R, w.R) >= 60.0 for w in wrong):
            wrong.append(c)
        if len(wrong) == n_wrong:
            break
    return true, float(err.min()), wrong


def test_the_true_seed_ranked_last_by_the_selector_is_kept(renderer, box_mesh, tmp_path):
    """A textured box over a photograph: among 8 seeds whose only good one comes last in the selector's order, the
    verifier's ranking of their renders keeps it among the 4 hypotheses (with the mask and with the box only);
    the seed pose's rotation is the candidate's as seen along the crop's centre ray."""
    from refpose_cv import EstimatorConfig, PoseEstimator
    from refpose_cv.crop import ImageQuery

    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(3))
    bbox = bbox_from_mask(mask)
    cfg = EstimatorConfig(n_templates=64, hypothesis_seeds=8, keypoint_hypotheses=0)
    with PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path, config=cfg) as est:
        bank = est.template_bank()
        K_crop = make_crop(bbox, K, size=cfg.crop_size, enlarge=cfg.crop_enlarge).K
        true, err, wrong = _candidates_around(bank, K_crop, T[:3, :3])
        assert err < 15.0 and len(wrong) == 7, "the bank holds no good view: the case does not test what it should"
        groups = [[c] for c in wrong] + [[true]]
        poses = [seed_pose(g[0], bank, box_mesh, K_crop) for g in groups]
        # the seed's pose is the candidate as the crop sees it (the diagnosis' convention)
        assert abs(rotation_angle_deg(poses[-1][:3, :3], T[:3, :3]) - err) < 1e-6
        for m in (mask, None):
            trace = {}
            kept = est._kept_seeds(ImageQuery(img, K, m), bbox, box_mesh, groups, poses, trace)
            assert len(kept) == 4 and 7 in kept, (m is None, np.round(trace["seed_pool"]["logit"], 2))
            assert trace["seed_pool"]["kept"].sum() == 4 and trace["seeds_R"].shape == (4, 3, 3)
        assert est._verifier.encoder is selection_encoder_of(est._selector)  # the selector's encoder session, no second one


def test_seeds_kept_in_the_selectors_order_give_the_default_poses(renderer, box_mesh, tmp_path):
    """``hypothesis_seeds`` with the first ``hypotheses`` seeds always kept warps and refines exactly the default's
    groups: the poses are bit-identical to the option off; the trace holds the 8 seeds."""
    from refpose_cv import EstimatorConfig, PoseEstimator

    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(5))
    base = EstimatorConfig(n_templates=64, keypoint_hypotheses=0, final_verifier="none", final_verifier_flips=False)
    poses, traces = {}, {}
    for name, cfg in (("off", base), ("kept", base.with_(hypothesis_seeds=8, hypothesis_seed_keep=4))):
        with PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path, config=cfg) as est:
            traces[name] = {}
            res = est.estimate(img, K, bbox=bbox_from_mask(mask), trace=traces[name])
            assert res.success
            poses[name] = res.cam_from_obj
    np.testing.assert_array_equal(poses["off"], poses["kept"])
    assert "seed_pool" not in traces["off"] and len(traces["kept"]["seed_pool"]["logit"]) == 8
    np.testing.assert_array_equal(traces["off"]["seeds_R"], traces["kept"]["seeds_R"])
