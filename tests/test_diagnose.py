"""The diagnosis: symmetry-aware rotation errors, hit@k and the stage where a target is lost."""

import numpy as np
import pytest

from refpose_cv.bop.symmetry import get_symmetry_transformations, rotations_about_axis
from refpose_cv.diagnose import (DiagnoseParams, TargetDiagnosis, diagnose_trace, markdown_table, ray_rotation,
                                 shape_flip_fields, summarize, symmetric_rotation_errors_deg,
                                 undeclared_shape_rotations)
from refpose_cv.geometry import make_pose

from helpers import box_with_a_red_top, random_rotation

# A box-like object with a declared 180-degree symmetry about its z axis (BOP's discrete format, row-major).
RZ180 = [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
INFO = {"diameter": 100.0, "symmetries_discrete": [RZ180]}


def _rot(axis, deg):
    return rotations_about_axis(np.radians([deg]), axis)[0]


def test_rotation_about_a_declared_symmetry_axis_counts_as_exact():
    R_gt = random_rotation(np.random.default_rng(3))
    sym = get_symmetry_transformations(INFO)[0]
    flipped = R_gt @ _rot([0, 0, 1], 180.0)  # the same appearance: the truth up to the symmetry
    other = R_gt @ _rot([1, 0, 0], 180.0)  # a real flip: x is not a symmetry axis
    err = symmetric_rotation_errors_deg(np.stack([flipped, other]), R_gt, sym)
    assert err[0] == pytest.approx(0.0, abs=1e-5)
    assert err[1] == pytest.approx(180.0, abs=1e-4)
    # Without symmetries the first is 180 degrees off.
    assert symmetric_rotation_errors_deg(flipped, R_gt, np.eye(3)[None])[0] == pytest.approx(180.0, abs=1e-4)


def test_continuous_symmetry_is_within_its_discretisation():
    R_gt = random_rotation(np.random.default_rng(4))
    sym = get_symmetry_transformations({"symmetries_continuous": [{"axis": [0, 1, 0], "offset": [0, 0, 0]}]}, 0.01)[0]
    err = symmetric_rotation_errors_deg(R_gt @ _rot([0, 1, 0], 77.0), R_gt, sym)[0]
    assert err < 360.0 / len(sym)  # at most one discretisation step (~1.1 degrees)
    assert symmetric_rotation_errors_deg(R_gt @ _rot([1, 0, 0], 77.0), R_gt, sym)[0] > 70.0


def test_ray_rotation_takes_the_axis_onto_the_crop_centre_ray():
    K = np.array([[500.0, 0, -80.0], [0, 500.0, 300.0], [0, 0, 1]])
    R = ray_rotation(K, 256)
    d = np.linalg.solve(K, [127.5, 127.5, 1.0])
    assert np.allclose(R @ [0, 0, 1], d / np.linalg.norm(d), atol=1e-9)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.allclose(ray_rotation(np.array([[500.0, 0, 127.5], [0, 500.0, 127.5], [0, 0, 1]]), 256), np.eye(3))


def _trace(R_gt, ranked, seeds, coarse_R, hyp_R, best, K):
    """A trace as PoseEstimator.estimate fills it; candidate rotations are in the crop-ray frame."""
    ray_T = ray_rotation(K, 256).T
    pose = lambda R, z=500.0: make_pose(R, [0.0, 0.0, z])  # noqa: E731
    return {"crop_K": K, "ranked_R": np.stack([ray_T @ R for R in ranked]),
            "seeds_R": np.stack([ray_T @ R for R in seeds]), "coarse": np.stack([pose(R) for R in coarse_R]),
            "hypotheses": [(pose(R), 0.5) for R in hyp_R], "best": best}


def test_hits_counted_up_to_symmetry_and_the_stage_is_named():
    rng = np.random.default_rng(5)
    R_gt = random_rotation(rng)
    sym = get_symmetry_transformations(INFO)[0]
    K = np.array([[600.0, 0, -40.0], [0, 600.0, 200.0], [0, 0, 1]])  # an off-centre crop
    wrong = [random_rotation(rng) for _ in range(16)]
    wrong = [R for R in wrong if symmetric_rotation_errors_deg(R, R_gt, sym)[0] > 40.0]
    good = R_gt @ _rot([0, 0, 1], 180.0) @ _rot([1, 0, 0], 8.0)  # 8 degrees off the symmetric twin
    ranked = wrong[:2] + [good] + wrong[2:10]
    gt = make_pose(R_gt, [0.0, 0.0, 520.0])
    # The good candidate seeds hypothesis 1 and its P0 is good, but hypothesis 0 wins: "not_chosen".
    tr = _trace(R_gt, ranked, [wrong[0], good], [wrong[0], good], [wrong[0], good], 0, K)
    d = diagnose_trace(tr, tr["coarse"][0], gt, sym, 100.0, crop_size=256)
    assert d["first_hit"] == 2 and d["stage"] == "not_chosen"
    assert d["seed_err"] == pytest.approx(8.0, abs=1e-3) and d["best_hyp_err"] == pytest.approx(8.0, abs=1e-3)
    assert d["t_err_coarse"] == pytest.approx(0.2)
    # The good hypothesis wins and refinement keeps it: "ok"; then refinement spoils it: "refinement".
    tr = _trace(R_gt, ranked, [good, wrong[0]], [good, wrong[0]], [good, wrong[0]], 0, K)
    assert diagnose_trace(tr, make_pose(R_gt, [0, 0, 521.0]), gt, sym, 100.0, crop_size=256)["stage"] == "ok"
    flip = R_gt @ _rot([1, 0, 0], 170.0)
    d = diagnose_trace(tr, make_pose(flip, [0, 0, 521.0]), gt, sym, 100.0, crop_size=256)
    assert d["stage"] == "refinement" and d["flip"] and d["t_err_final"] == pytest.approx(0.01)
    # No candidate near the truth at all.
    tr = _trace(R_gt, wrong[:10], wrong[:2], wrong[:2], wrong[:2], 0, K)
    d = diagnose_trace(tr, tr["coarse"][0], gt, sym, 100.0, crop_size=256)
    assert d["first_hit"] == -1 and d["stage"] == "no_candidate"


def test_summary_rates_and_table():
    def rec(obj, first_hit, stage, flip=False):
        return TargetDiagnosis(1, 1, obj, False, True, first_hit, 0, 0, 0, 0, 0 if stage == "ok" else 90, flip,
                               stage, 0.3, 0.1, 0.5)
    recs = [rec(1, 0, "ok"), rec(1, 3, "not_chosen"), rec(2, 10, "not_chosen", True), rec(2, -1, "no_candidate")]
    s = summarize(recs, DiagnoseParams())
    assert (s["hit@1"], s["hit@4"], s["hit@16"]) == (0.25, 0.5, 0.75)
    assert s["flip"] == 0.25 and s["not_chosen"] == 0.5 and s["no_candidate"] == 0.25
    assert s["t_refine_better"] == 1.0
    table = markdown_table(recs)
    assert table.count("\n") == 4 and "| obj 2 | 2 |" in table and "| all | 4 |" in table


def test_bop_diagnose_command(tmp_path):
    """``refpose bop diagnose`` on a tiny synthetic BOP set: tables, per-target records and a results CSV
    that ``bop eval`` reads; boxes only with --no-masks and a configuration override with --set."""
    import json

    from click.testing import CliRunner

    from cli.main import cli

    ds, cache = tmp_path / "ds", str(tmp_path / "cache")
    res = CliRunner().invoke(cli, ["synth", str(ds), "--procedural", "2", "--images", "2", "--objects-per-image", "2",
                                   "--width", "320", "--height", "240", "--seed", "3"])
    assert res.exit_code == 0, res.output
    out = tmp_path / "diag"
    res = CliRunner().invoke(cli, ["bop", "diagnose", str(ds), "--out", str(out), "--cache", cache, "--hypotheses", "2",
                                   "--iterations", "1", "--no-masks", "--set", "box_mask=grabcut", "--no-progress"])
    assert res.exit_code == 0, res.output
    data = json.loads((out / "diagnosis.json").read_text())
    assert data["summary"]["n"] == len(data["targets"]) >= 3
    assert all(not t["masked"] and t["stage"] in ("ok", "no_candidate", "not_chosen", "warping", "refinement")
               for t in data["targets"])
    assert "| all |" in (out / "diagnosis.md").read_text() and "hit@4" in res.output and "sym_flip" in res.output
    assert all(isinstance(t["shape_sym"], bool) and isinstance(t["flip_shape"], bool) for t in data["targets"])
    assert data["summary"]["sym_n"] == sum(t["shape_sym"] for t in data["targets"])
    res = CliRunner().invoke(cli, ["bop", "eval", str(ds), str(out / "results.csv"), "--no-progress"])
    assert res.exit_code == 0 and res.output.startswith("AR: "), res.output
    res = CliRunner().invoke(cli, ["bop", "diagnose", str(ds), "--out", str(out), "--set", "nonsense=1"])
    assert res.exit_code != 0 and "--set" in res.output
    res = CliRunner().invoke(cli, ["bop", "diagnose", str(ds), "--out", str(out), "--set", "appearance_weight=abc"])
    assert res.exit_code != 0 and "appearance_weight" in res.output


def test_a_winning_keypoint_hypothesis_is_marked_and_is_its_own_seed():
    """Hypotheses after ``keypoint_from`` came from keypoints: they have no seed candidate, so the winner's
    P0 stands for its seed, and the best keypoint P0 is reported."""
    rng = np.random.default_rng(6)
    R_gt = random_rotation(rng)
    sym = np.eye(3)[None]
    K = np.array([[600.0, 0, 127.5], [0, 600.0, 127.5], [0, 0, 1]])
    wrong = [R for R in (random_rotation(rng) for _ in range(20))
             if symmetric_rotation_errors_deg(R, R_gt, sym)[0] > 40.0][:12]
    near = R_gt @ _rot([0, 1, 0], 4.0)
    gt = make_pose(R_gt, [0.0, 0.0, 520.0])
    tr = _trace(R_gt, wrong[:10], wrong[:2], wrong[:2] + [near], wrong[:2] + [near], 2, K)
    tr["keypoint_from"] = 2
    d = diagnose_trace(tr, tr["coarse"][2], gt, sym, 100.0, crop_size=256)
    assert d["from_keypoints"] and d["keypoint_err"] == pytest.approx(4.0, abs=1e-3)
    assert d["chosen_seed_err"] == pytest.approx(4.0, abs=1e-3) and d["stage"] == "ok"
    tr["best"] = 0  # a template hypothesis wins, the keypoint one is still reported
    d = diagnose_trace(tr, tr["coarse"][0], gt, sym, 100.0, crop_size=256)
    assert not d["from_keypoints"] and d["keypoint_err"] == pytest.approx(4.0, abs=1e-3)
    del tr["keypoint_from"]  # no keypoints: nothing is reported
    tr["coarse"], tr["hypotheses"] = tr["coarse"][:2], tr["hypotheses"][:2]
    d = diagnose_trace(tr, tr["coarse"][0], gt, sym, 100.0, crop_size=256)
    assert not d["from_keypoints"] and d["keypoint_err"] == 180.0


def test_a_flip_onto_an_undeclared_shape_symmetry_is_marked():
    """A box printed on one face (the half turn about z declared, as its appearance has it): the half turns about
    x and y keep its shape only; a final pose on one of them is a shape flip, the truth and the declared turn not."""
    mesh = box_with_a_red_top()
    declared = get_symmetry_transformations(INFO)[0]
    undeclared = undeclared_shape_rotations(mesh, declared)
    assert len(undeclared) == 2
    assert all(abs(np.trace(R) + 1.0) < 1e-6 and abs(R[2, 2] + 1.0) < 1e-6 for R in undeclared)  # x, y half turns
    gt = make_pose(random_rotation(np.random.default_rng(3)), [0.0, 0.0, 500.0])
    for turn, shape_flip in ((np.eye(3), False), (_rot([0, 0, 1], 180), False), (_rot([1, 0, 0], 180), True),
                             (_rot([0, 1, 0], 175), True), (_rot([1, 0, 0], 90), False)):
        final = make_pose(gt[:3, :3] @ turn, gt[:3, 3])
        assert shape_flip_fields(final, gt, undeclared) == dict(shape_sym=True, flip_shape=shape_flip)
    assert shape_flip_fields(None, gt, undeclared) == dict(shape_sym=True, flip_shape=False)
    assert shape_flip_fields(gt, gt, np.zeros((0, 3, 3))) == dict(shape_sym=False, flip_shape=False)
    # Declared as the shape has them, nothing is left undeclared.
    assert len(undeclared_shape_rotations(mesh, np.concatenate([declared, undeclared]))) == 0


def test_the_summary_counts_the_shape_symmetric_subset():
    def rec(flip, shape_sym, flip_shape):
        return TargetDiagnosis(1, 1, 1, True, True, 0, 0, 0, 0, 0, 170 if flip else 0, flip, "ok", 0.1, 0.1, 0.5,
                               shape_sym=shape_sym, flip_shape=flip_shape)
    recs = [rec(True, True, True), rec(False, True, False), rec(False, True, True), rec(True, False, False)]
    s = summarize(recs)
    assert (s["sym_n"], s["sym_flip"], s["sym_flip_shape"], s["flip"]) == (3, 1 / 3, 2 / 3, 0.5)
    assert summarize(recs[3:])["sym_n"] == 0 and summarize(recs[3:])["sym_flip"] == 0.0
    assert "sym_flip_shape" in markdown_table(recs).splitlines()[0]
