"""Tests of mmn.failures: per-class precision, cause rules, degenerate frames, figures, browser, report.

Synthetic frames with a known answer (geometry from mmn.localize's generators, classes and
descriptors constructed), plus one pass over a few frames of the tiny world with random
descriptors to check the ground-truth extraction against the dataset's own truth.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest

from mmn import classes
from mmn import failures as F
from mmn import localize as L

K = L.SYNTHETIC_K
SIZE = L.SYNTHETIC_IMAGE_SIZE
WALL, WINDOW, CAR, TREE = (classes.ID[n] for n in ("wall", "window", "car", "tree_crown"))


def separated_points(seed: int, n: int, min_px: float = 12.0):
    """A camera and ``n`` visible world points whose projections are >= ``min_px`` apart."""
    g = np.random.default_rng(seed)
    T = L.synthetic_camera_pose(g)
    uv, X = L.synthetic_visible_points(g, T, 6 * n)
    keep = []
    for i in range(len(uv)):
        if all(np.linalg.norm(uv[i] - uv[j]) >= min_px for j in keep):
            keep.append(i)
        if len(keep) == n:
            break
    assert len(keep) == n
    return T, uv[keep], X[keep]


def make_frame(seed=0, n_vol=40, vol_labels=None, patch_labels=None, n_patches=None, visible=None,
               image_id="synthetic/mono_left/0"):
    """Patch i sits exactly on the projection of volume i (its correct match) for i < n_patches."""
    T, uv, X = separated_points(seed, max(n_vol, 1))
    n_patches = n_vol if n_patches is None else n_patches
    uv, X = uv[:n_vol], X[:n_vol]
    vol_labels = np.full(n_vol, WALL, np.uint8) if vol_labels is None else np.asarray(vol_labels, np.uint8)
    patch_labels = vol_labels[:n_patches] if patch_labels is None else np.asarray(patch_labels, np.uint8)
    kp2d = uv[:n_patches].copy()
    return F.FrameInputs(
        image_id=image_id, run="synthetic", submap=0, camera="mono_left", timestamp=seed,
        K=K, image_size=SIZE, kp2d=kp2d.reshape(-1, 2), points3d=X.reshape(-1, 3), labels3d=vol_labels,
        gt_pairs=np.c_[np.arange(n_patches), np.arange(n_patches)].astype(np.int64).reshape(-1, 2),
        T_submap_camera=T, labels2d=patch_labels,
        visible3d=np.ones(n_vol, bool) if visible is None else np.asarray(visible, bool),
        uv3d_true=uv.reshape(-1, 2))


def descriptors(n_vol, targets):
    """One-hot volume descriptors; patch i gets the descriptor of volume ``targets[i]``."""
    D = max(n_vol, 1) + 1
    vol = np.eye(D, dtype=np.float32)[:n_vol]
    pat = np.eye(D, dtype=np.float32)[np.asarray(targets, np.int64)] if len(targets) else np.zeros((0, D))
    return pat, vol


def wrong_targets(n):
    """For each patch a different volume of the same list (never its own)."""
    return (np.arange(n) + 7) % n


# ============================================================================ per-class metrics
@pytest.fixture(scope="module")
def mixed_frame():
    """20 facade volumes matched correctly, 20 tree volumes matched to another tree volume."""
    labels = np.r_[np.full(20, WALL), np.full(20, TREE)].astype(np.uint8)
    fi = make_frame(seed=1, n_vol=40, vol_labels=labels)
    targets = np.r_[np.arange(20), 20 + (np.arange(20) + 3) % 20]
    pat, vol = descriptors(40, targets)
    return fi, F.analyze_frame(fi, pat, vol, k=1, index=0)


def test_per_class_precision_against_known_truth(mixed_frame):
    fi, fa = mixed_frame
    assert fa.num_candidates == 40
    assert fa.num_correct == 20 and fa.num_correct_gt == 20
    pc = F.class_metrics([fa], "3d")
    assert pc["facade"]["candidates"] == 20 and pc["tree"]["candidates"] == 20
    assert pc["facade"]["precision"] == pytest.approx(1.0)
    assert pc["tree"]["precision"] == pytest.approx(0.0)
    assert pc["all"]["precision"] == pytest.approx(0.5)
    assert pc["facade"]["recall_at_k"] == pytest.approx(1.0)
    assert pc["tree"]["recall_at_k"] == pytest.approx(0.0)
    # every patch has exactly one correct volume among 40: random retrieval is right 1/40 of the time
    assert pc["all"]["chance_precision"] == pytest.approx(1 / 40)
    assert pc["tree"]["chance_precision"] == pytest.approx(1 / 40)
    assert pc["facade"]["visible_share"] == pytest.approx(0.5)
    # by the SIFT keypoint's class: the same split here (patch labels = volume labels)
    p2 = F.class_metrics([fa], "2d")
    assert p2["facade"]["precision"] == pytest.approx(1.0) and p2["tree"]["precision"] == 0.0


def test_ransac_inliers_are_the_correct_facade_matches(mixed_frame):
    fi, fa = mixed_frame
    assert fa.success and fa.cause is None
    assert fa.record.t_m < 0.1 and fa.record.r_deg < 0.5
    assert np.array_equal(fa.inlier, fa.correct)  # the 20 wrong tree matches are all outliers
    pc = F.class_metrics([fa], "3d")
    assert pc["facade"]["inlier_share"] == pytest.approx(1.0)
    assert pc["tree"]["inliers"] == 0
    assert pc["facade"]["inlier_share_success"] == pytest.approx(1.0)
    assert pc["facade"]["inlier_rate"] == pytest.approx(1.0)


def test_precision_counts_truth_not_dataset_pairs():
    """A correct match without a dataset ground-truth pair (e.g. seen in < 3 frames) is correct."""
    fi = make_frame(seed=2, n_vol=30)
    fi.gt_pairs = np.zeros((0, 2), np.int64)
    pat, vol = descriptors(30, np.arange(30))
    fa = F.analyze_frame(fi, pat, vol, k=2, index=0)
    assert fa.num_correct == 30 and fa.num_candidates == 60
    assert fa.num_correct_gt == 0 and fa.record.num_correct == 0  # no dataset pair for any of them
    fi.gt_pairs = None
    assert F.analyze_frame(fi, pat, vol, k=2).num_correct_gt is None  # unknown pairs: unknown count
    assert F.class_metrics([fa])["facade"]["precision"] == pytest.approx(0.5)


def test_occluded_volume_is_never_correct():
    vis = np.ones(30, bool)
    vis[:10] = False
    fi = make_frame(seed=3, n_vol=30, visible=vis)
    pat, vol = descriptors(30, np.arange(30))
    fa = F.analyze_frame(fi, pat, vol, k=1)
    assert fa.num_correct == 20 and not fa.correct[:10].any()
    assert fa.num_visible_3d == 20


# ================================================================================ cause rules
FAST = {"iterations": 3000}  # RANSAC budget for frames of wrong matches (they run it out)


def _cause(fi, targets, **kw):
    pat, vol = descriptors(len(fi.points3d), targets)
    return F.analyze_frame(fi, pat, vol, k=kw.pop("k", 1), **kw)


def test_cause_rules_assign_known_synthetic_frames():
    rules = F.CauseRules(min_patches=30, min_visible_3d=20, flat_wall_share=0.5, tree_share=0.4,
                         min_correct=6)
    n = 40
    # tree-dominated view, wrong matches
    tree = _cause(make_frame(10, n, vol_labels=np.full(n, TREE)), wrong_targets(n), rules=rules, **FAST)
    assert tree.cause == "tree_dominated" and tree.flags["tree_dominated"] and tree.flags["few_correct"]
    # the same wrong matches on facades: a descriptor failure
    desc = _cause(make_frame(11, n), wrong_targets(n), rules=rules, **FAST)
    assert desc.cause == "descriptor_failure" and not desc.flags["tree_dominated"]
    # flat walls: many wall patches, only 10 3D keypoints in view
    vis = np.zeros(n, bool)
    vis[:10] = True
    walls = _cause(make_frame(12, n, visible=vis), wrong_targets(n), rules=rules, **FAST)
    assert walls.num_visible_3d == 10
    assert walls.cause == "flat_walls" and walls.flags["wall_dominated"]
    # few visible 3D keypoints in a view of cars: not walls
    cars = _cause(make_frame(13, n, vol_labels=np.full(n, CAR), visible=vis), wrong_targets(n),
                  rules=rules, **FAST)
    assert cars.cause == "few_3d_keypoints"
    # few patches
    few = _cause(make_frame(14, n, n_patches=12), wrong_targets(12), rules=rules, **FAST)
    assert few.num_patches == 12 and few.cause == "few_patches"
    # enough correct candidates, but the estimator rejects every pose: a RANSAC failure
    rans = _cause(make_frame(15, n), np.arange(n), rules=rules, min_inliers=1000)
    assert rans.record.status == "failed" and rans.record.failure == "too_few_inliers"
    assert rans.num_correct == n and rans.cause == "estimator_failure"
    # correct matches: a success has no cause
    ok = _cause(make_frame(16, n), np.arange(n), rules=rules)
    assert ok.success and ok.cause is None
    counts = F.cause_counts([tree, desc, walls, cars, few, rans, ok])
    assert counts == {"empty_database": 0, "few_patches": 1, "flat_walls": 1, "few_3d_keypoints": 1,
                      "tree_dominated": 1, "descriptor_failure": 1, "estimator_failure": 1}


def test_ransac_budget_turns_a_low_correct_share_into_a_descriptor_failure():
    # 10 correct of 400 candidates (2.5 %): below what MAGSAC's 100k P3P iterations can find (3.6 %)
    assert F.min_inlier_ratio("magsac") == pytest.approx(0.0358, abs=5e-4)
    assert F.min_inlier_ratio("epnp") == pytest.approx(0.247, abs=2e-3)
    fi = make_frame(20, 40)
    pat, vol = descriptors(40, np.r_[np.arange(10), (np.arange(10, 40) + 5) % 40])
    fa = F.analyze_frame(fi, pat, vol, k=10, rules=F.CauseRules(min_correct=6), iterations=200)
    assert fa.num_correct == 10 and fa.correct_ratio == pytest.approx(10 / 400)
    assert fa.flags["few_correct"]
    if not fa.success:
        assert fa.cause == "descriptor_failure"
    no_budget = F.analyze_frame(fi, pat, vol, k=10, iterations=200,
                                rules=F.CauseRules(min_correct=6, use_ransac_budget=False))
    assert not no_budget.flags["few_correct"]


# ============================================================================ degenerate frames
def test_degenerate_frames_are_recorded_not_raised():
    # no SIFT keypoints at all
    fi = make_frame(30, 20, n_patches=0)
    pat, vol = descriptors(20, [])
    fa = F.analyze_frame(fi, pat, vol)
    assert fa.num_patches == 0 and fa.num_candidates == 0 and not fa.success
    assert fa.record.status == "failed" and fa.record.failure == "too_few_correspondences"
    assert fa.cause == "few_patches"
    # an empty database
    fi = make_frame(31, 20)
    fi.points3d = np.zeros((0, 3))
    fi.labels3d = np.zeros(0, np.uint8)
    fi.gt_pairs = np.zeros((0, 2), np.int64)
    fi.visible3d = np.zeros(0, bool)
    fi.uv3d_true = np.zeros((0, 2))
    fa = F.analyze_frame(fi, np.zeros((20, 8), np.float32), np.zeros((0, 8), np.float32))
    assert fa.cause == "empty_database" and fa.record.failure == "too_few_correspondences"
    assert fa.num_visible_3d == 0
    json.dumps(fa.to_dict())
    # no truth at all: localised, but the truth columns are empty and the cause says so
    fi = make_frame(32, 40)
    fi.labels2d = fi.visible3d = fi.uv3d_true = None
    fa = F.analyze_frame(fi, *descriptors(40, wrong_targets(40)), **FAST)
    assert fa.num_correct is None and fa.share_2d is None
    assert fa.success or fa.cause == "unknown"
    assert F.class_metrics([fa], "2d")["all"]["candidates"] == 0
    with pytest.raises(F.ConfigError):
        F.analyze_frame(make_frame(33, 10), np.zeros((3, 8)), np.zeros((10, 8)))


# ============================================================================== result, figures
@pytest.fixture(scope="module")
def synthetic_result(mixed_frame):
    frames, inputs = [], {}
    specs = [(mixed_frame[0], None), (make_frame(41, 40, vol_labels=np.full(40, TREE)), "wrong"),
             (make_frame(42, 40, n_patches=3), "right"), (make_frame(43, 40), "wrong")]
    for i, (fi, kind) in enumerate(specs):
        if kind is None:
            fa = F.analyze_frame(fi, *descriptors(40, np.r_[np.arange(20), 20 + (np.arange(20) + 3) % 20]),
                                 k=1, index=i)
        else:
            P = len(fi.kp2d)
            t = np.arange(P) if kind == "right" else wrong_targets(P)
            fa = F.analyze_frame(fi, *descriptors(40, t), k=1, index=i, **FAST)
        frames.append(fa)
        inputs[i] = fi
    return F.FailureAnalysis(frames=frames, config={"dataset": "synthetic", "checkpoint": None,
                                                    "traversal": "synthetic", "frame_stride": 1, "k": 1,
                                                    "estimator": "magsac", "protocol": "honest",
                                                    "rules": F.CauseRules().to_dict(),
                                                    "min_inlier_ratio": F.min_inlier_ratio()},
                             inputs=inputs)


def test_result_tables_and_json(synthetic_result):
    r = synthetic_result
    assert [f.success for f in r.frames] == [True, False, False, False]
    assert r.causes["tree_dominated"] == 1 and r.causes["few_patches"] == 1
    assert r.causes["descriptor_failure"] == 1
    assert r.summary["frames"] == 4 and r.summary["successes"] == 1
    assert "| tree |" in r.table("3d") and "| facade |" in r.table("2d")
    assert "tree_dominated" in r.cause_table()
    d = json.loads(json.dumps(r.to_dict(), default=float))
    assert d["causes"]["tree_dominated"] == 1 and len(d["frames"]) == 4
    assert r.examples("tree_dominated")[0].index == 1


def test_figures_render(synthetic_result):
    import matplotlib.pyplot as plt

    # (the class and cause figures are rendered by test_write_report)
    for i in (0, 2):   # a success; a frame with 3 patches and no pose
        fig = F.plot_query(synthetic_result, i)
        fig.canvas.draw()
        assert len(fig.axes) == 3
        plt.close(fig)


def test_browser_builds_and_steps_headless(synthetic_result):
    box = F.browse(synthetic_result, show=False)
    assert box is not None
    c = box.controls
    assert c["slider"].max == 3
    c["slider"].value = 2
    assert c["pick"].value == 2
    c["filter"].value = "tree_dominated"
    assert [v for _, v in c["pick"].options] == [1] and c["pick"].value == 1
    c["filter"].value = "failed"
    assert [v for _, v in c["pick"].options] == [1, 2, 3]
    c["next"].click()
    assert c["pick"].value == 2 and c["slider"].value == 1
    c["previous"].click()
    c["previous"].click()                      # stops at the first frame
    assert c["pick"].value == 1 and c["slider"].value == 0


def test_write_report(synthetic_result, tmp_path):
    two = F.FailureAnalysis(frames=synthetic_result.frames[:2], config=synthetic_result.config,
                            inputs=synthetic_result.inputs)   # a success and a tree-dominated failure
    md = F.write_report(two, tmp_path / "rep", examples=1)
    text = md.read_text()
    assert "tree_dominated" in text and "Per class of the 3D keypoint" in text
    for name in ("per_class.png", "per_class_2d.png", "causes.png", "failures.json",
                 "examples/tree_dominated_0.png", "examples/success_0.png"):
        assert (tmp_path / "rep" / name).stat().st_size > 0, name



def test_report_folder_is_replaced_whole(synthetic_result, tmp_path, monkeypatch):
    def fake_files(result, out, examples):   # the real figures are tested above
        (out / "failures.md").write_text("new")

    # write_report looks the helper up in its own module, mmn.failures.report
    monkeypatch.setattr(F.report, "_write_report_files", fake_files)
    rep = tmp_path / "rep"
    rep.mkdir()
    (rep / "failures.md").write_text("old")
    (rep / "stale.png").write_bytes(b"old")
    F.write_report(synthetic_result, rep)
    assert (rep / "failures.md").read_text() == "new" and not (rep / "stale.png").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]  # no temporary folders left

    def broken(result, out, examples):
        (out / "failures.md").write_text("half")
        raise RuntimeError("disk full")

    monkeypatch.setattr(F.report, "_write_report_files", broken)
    with pytest.raises(RuntimeError):
        F.write_report(synthetic_result, rep)
    assert (rep / "failures.md").read_text() == "new"  # the old report survives a failed write
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]
    other = tmp_path / "not_a_report"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(F.ConfigError):
        F.write_report(synthetic_result, other)
    assert (other / "keep.txt").read_text() == "mine"


def test_cli_help(capsys):
    with pytest.raises(SystemExit) as e:
        F.main(["--help"])
    assert e.value.code == 0
    assert "--frame-stride" in capsys.readouterr().out


# ============================================================================== the tiny world
@pytest.fixture(scope="module")
def tiny_analysis(tiny_world_dataset):
    TINY = tiny_world_dataset
    from mmn.dataset import load_test_queries
    from mmn.retrieval import SubmapDescriptors, evaluation_submaps

    run, submap = evaluation_submaps(TINY)[0]
    queries = list(load_test_queries(TINY, num_points=16, submaps=[(run, submap)]))[::15][:3]
    g = np.random.default_rng(0)
    sd = SubmapDescriptors(run=run, submap=submap, points3d=queries[0].points3d,
                           labels3d=queries[0].labels3d,
                           volume_desc=g.standard_normal((len(queries[0].points3d), 16)).astype(np.float32),
                           queries=queries,
                           patch_desc=[g.standard_normal((len(q.keypoints), 16)).astype(np.float32)
                                       for q in queries], frames_total=len(queries))
    # degenerate frames of the same image: no SIFT keypoints; an empty database
    q = queries[0]
    no_kp = dataclasses.replace(q, keypoints=np.zeros((0, 4)), response=np.zeros(0), sides=np.zeros(0),
                                gt_pairs=np.zeros((0, 2), np.int64), gt_correct=np.zeros(0, np.int8))
    no_db = dataclasses.replace(q, volumes=np.zeros((0, 16, 3), np.float32), volume_ids=np.zeros(0, np.int64),
                                points3d=np.zeros((0, 3)), points3d_true=np.zeros((0, 3)),
                                labels3d=np.zeros(0, np.uint8), gt_pairs=np.zeros((0, 2), np.int64),
                                gt_correct=np.zeros(0, np.int8))
    sd_kp = dataclasses.replace(sd, queries=[no_kp], patch_desc=[np.zeros((0, 16), np.float32)])
    sd_db = dataclasses.replace(sd, points3d=no_db.points3d, labels3d=no_db.labels3d,
                                volume_desc=np.zeros((0, 16), np.float32), queries=[no_db],
                                patch_desc=[sd.patch_desc[0]])
    res = F.analyze(TINY, descriptors=[sd, sd_kp, sd_db], show_progress=False, estimator="magsac",
                    iterations=2000)
    return res, queries


def test_degenerate_tiny_frames_are_recorded(tiny_analysis):
    res, queries = tiny_analysis
    no_kp, no_db = res.frames[3], res.frames[4]
    assert no_kp.num_patches == 0 and no_kp.cause == "few_patches"
    assert no_db.num_volumes == 0 and no_db.cause == "empty_database"
    for f in (no_kp, no_db):
        assert f.record.status == "failed" and f.record.failure == "too_few_correspondences"
    assert res.summary["frames"] == 5
    json.dumps(res.to_dict())


def test_same_pose_as_the_evaluation(tiny_analysis):
    """With the evaluation's settings the analysed pose is the one mmn.localize reports."""
    from mmn.localize import localize_test_query

    res, queries = tiny_analysis
    q, fi = queries[1], res.frame_inputs(1)
    g = np.random.default_rng(5)
    vd = g.standard_normal((len(q.points3d), 16)).astype(np.float32)
    pd = np.zeros((len(q.keypoints), 16), np.float32)
    gt = q.gt_pairs
    pd[gt[:, 0]] = vd[gt[:, 1]] + 0.05 * g.standard_normal((len(gt), 16))  # some right matches
    rest = np.setdiff1d(np.arange(len(pd)), gt[:, 0])
    pd[rest] = g.standard_normal((len(rest), 16))
    for settings in ("kit", "paper"):
        fa = F.analyze_frame(fi, pd, vd, settings=settings, iterations=3000)
        (ref,) = localize_test_query(q, pd, vd, protocols=("honest",), estimators=("magsac",),
                                     settings=dataclasses.replace(L.get_settings(settings), iterations=3000))
        assert fa.record.status == ref.status and fa.record.num_inliers == ref.num_inliers
        assert fa.record.num_correspondences == ref.num_correspondences
        assert fa.record.t_m == pytest.approx(ref.t_m) if ref.t_m is not None else fa.record.t_m is None
        assert int(fa.inlier.sum()) == ref.num_inliers


def test_truth_agrees_with_the_datasets_truth(tiny_analysis):
    res, queries = tiny_analysis
    assert len(res.frames) == 5 and len(queries) == 3
    checked = 0
    for i, q in enumerate(queries):
        fi = res.frame_inputs(i)
        assert fi.has_truth and fi.labels2d.shape == (len(q.keypoints),)
        ok = q.gt_pairs[q.gt_correct == 1]
        if len(ok):
            err = np.linalg.norm(fi.uv3d_true[ok[:, 1]] - fi.kp2d[ok[:, 0]], axis=1)
            assert np.all(err <= fi.truth_radius_px + 1e-6)
            assert fi.visible3d[ok[:, 1]].all()
            checked += len(ok)
        bad = q.gt_pairs[q.gt_correct == 0]
        if len(bad):
            err = np.linalg.norm(fi.uv3d_true[bad[:, 1]] - fi.kp2d[bad[:, 0]], axis=1)
            assert not np.any((err <= fi.truth_radius_px - 1e-6) & fi.visible3d[bad[:, 1]])
        # class at the pixel is a real class id; visible keypoints project inside the image
        assert np.all((fi.labels2d < len(classes.NAMES)))
        uv = fi.uv3d_true[fi.visible3d]
        assert np.all((uv >= -0.5) & (uv <= np.array(fi.image_size[::-1]) - 0.5))
    assert checked > 0


def test_tiny_random_descriptors_fail_near_chance(tiny_analysis):
    res, _ = tiny_analysis
    pc = res.per_class["all"]
    assert pc["candidates"] == sum(f.num_candidates for f in res.frames) > 0
    # random descriptors: precision within a few times chance, never near 1
    assert pc["precision"] is not None and pc["precision"] < 10 * pc["chance_precision"] + 0.01
    assert all(f.cause in F.CAUSES for f in res.failed)
    fig = F.plot_query(res, 0)
    assert len(fig.axes) == 3
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_a_success_without_near_correct_evidence_is_flagged_a_chance_pass(mixed_frame):
    _, fa = mixed_frame
    assert fa.success and fa.evidence == fa.evidence_exact == int(fa.inlier.sum()) == 20
    assert fa.chance_pass is False and fa.to_dict()["chance_pass"] is False
    # wrong matches only, and a gate that passes any pose: the success is a chance pass
    fi = make_frame(50, 40)
    lucky = F.analyze_frame(fi, *descriptors(40, wrong_targets(40)), k=1, gate=(1e9, 180.0), **FAST)
    if lucky.has_pose:
        assert lucky.success and lucky.evidence_exact == 0
        assert lucky.evidence_near < F.CauseRules().min_explaining and lucky.chance_pass is True
        assert "CHANCE PASS" in lucky.describe()
    # the same frame with every near pair counted as explaining: no longer a chance pass
    generous = F.analyze_frame(fi, *descriptors(40, wrong_targets(40)), k=1, gate=(1e9, 180.0),
                               rules=F.CauseRules(near_px=1e9, min_explaining=1), **FAST)
    if generous.has_pose:
        assert generous.chance_pass is False
    res = F.FailureAnalysis(frames=[fa, lucky], config={})
    assert res.summary["chance_passes"] == int(bool(lucky.chance_pass))
    assert lucky.has_pose                                   # the pose exists, so the checks above ran


def test_vote_analysis_has_the_evaluations_pose(tiny_world_dataset):
    """The vote estimator, as the analysis runs it, gives the evaluation's honest/vote pose."""
    from mmn.dataset import DatasetInfo, load_test_queries
    from mmn.localize import localize_test_query, rig_camera_height, submap_ground, VoteContext
    from mmn.retrieval import SubmapDescriptors, evaluation_submaps

    run, submap = evaluation_submaps(tiny_world_dataset)[0]
    queries = list(load_test_queries(tiny_world_dataset, num_points=16, submaps=[(run, submap)]))
    queries = sorted(queries, key=lambda q: -len(q.gt_pairs))[:2]          # the most pairs to plant
    g = np.random.default_rng(3)
    vd = g.standard_normal((len(queries[0].points3d), 16)).astype(np.float32)
    pds = []
    for q in queries:
        pd = g.standard_normal((len(q.keypoints), 16)).astype(np.float32)
        pd[q.gt_pairs[:, 0]] = vd[q.gt_pairs[:, 1]] + 0.05 * g.standard_normal((len(q.gt_pairs), 16))
        pds.append(pd)
    sd = SubmapDescriptors(run=run, submap=submap, points3d=queries[0].points3d, labels3d=queries[0].labels3d,
                           volume_desc=vd, queries=queries, patch_desc=pds, frames_total=len(queries))
    res = F.analyze(tiny_world_dataset, descriptors=[sd], show_progress=False, estimator="vote", likelihood=None)
    assert res.config["estimator"] == "vote" and res.config["vote"]["verification"] == "inlier count"
    info = DatasetInfo(tiny_world_dataset)
    mapping = [r for r in info.meta["world"]["runs"] if r != run]
    ctx = VoteContext(submap_ground(info.world_path, run, submap), rig_camera_height(info.world_path, mapping),
                      imu_tilt_sigma_deg=L.DEFAULT_IMU_TILT_SIGMA_DEG)
    for fa, q, pd in zip(res.frames, queries, pds):
        (ref,) = localize_test_query(q, pd, vd, protocols=("honest",), estimators=("vote",), vote=ctx)
        assert fa.record.status == ref.status and fa.record.num_inliers == ref.num_inliers
        assert (fa.record.t_m is None and ref.t_m is None) or fa.record.t_m == pytest.approx(ref.t_m)
    assert any(f.success for f in res.frames)          # the planted matches localise


def test_vote_failures_split_into_search_misses_and_verification_losses(synthetic_result):
    from mmn import pose_voting as V

    st = V.synthetic_street(7, 30, 270)
    g = np.random.default_rng(0)
    q = g.uniform(0, 1, (len(st.points2d), len(st.points3d))).astype(np.float32)
    rows = np.flatnonzero(st.correct)
    q[rows, rows] = g.uniform(0, 0.01, len(rows))           # each correct match ranks its point first
    lik = V.MatchLikelihood.fit(np.r_[g.uniform(0, 0.01, 500), g.uniform(0, 1, 100)])
    ver = V.RankVerifier.from_quantiles(st.points2d, st.points3d, q, lik, st.image_size)

    def camera(shift):                                       # submap <- camera of the true pose, moved
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = st.R_world_image, st.centre + np.asarray(shift, float)
        return T @ np.linalg.inv(L.G_CAMERA_IMAGE)

    def image_world(shift):
        return np.linalg.inv(camera(shift) @ L.G_CAMERA_IMAGE)

    kind, chosen, ref = F.split_vote_failure(ver, image_world([6.0, 3.0, 0.0]), camera([0, 0, 0]), st.K, {})
    assert kind == "search_miss" and ref > chosen            # the truth scores higher: never proposed
    kind, chosen, ref = F.split_vote_failure(ver, image_world([0, 0, 0]), camera([6.0, 3.0, 0.0]), st.K, {})
    assert kind == "verification_loss" and chosen > ref      # the evidence favours the vote's pose
    assert F.split_vote_failure(ver, None, camera([0, 0, 0]), st.K, {})[:2] == ("search_miss", None)
    # RANSAC frames are not split; split vote frames are counted, tabled and serialised
    assert synthetic_result.vote_misses is None and synthetic_result.summary["vote_misses"] is None
    frames = list(synthetic_result.frames)
    failed = [i for i, f in enumerate(frames) if not f.success]
    for i, kind in zip(failed[:2], ("search_miss", "verification_loss")):
        frames[i] = dataclasses.replace(frames[i], cause="estimator_failure", vote_miss=kind,
                                        vote_score_chosen=1.0, vote_score_reference=2.0)
    res = F.FailureAnalysis(frames=frames, config=synthetic_result.config, inputs=synthetic_result.inputs)
    assert res.vote_misses == {"search_miss": 1, "verification_loss": 1}
    assert res.summary["vote_misses"] == res.vote_misses and res.causes["estimator_failure"] == 2
    table = res.cause_table()
    assert "of which the vote's search_miss | 1 |" in table and "of which the vote's verification_loss | 1 |" in table
    d = frames[failed[0]].to_dict()
    assert d["vote_miss"] == "search_miss" and d["vote_score_reference"] == 2.0
    json.dumps(d)
    assert "search_miss" in frames[failed[0]].describe()
