"""Tests of mmn.localize: pose errors, the PnP estimators, protocols and metrics (synthetic, fast)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mmn import configs, localize as L
from mmn.errors import ConfigError
from mmn.geometry import (invert_se3, rotation_from_axis_angle, rotation_from_rpy,
                          se3_from_xyzrpy, transform_points)
from mmn.robotcar import G_CAMERA_IMAGE, CameraModel

K = L.SYNTHETIC_K


# ================================================================================== pose errors
def test_identity_gives_zero_errors():
    T = se3_from_xyzrpy([3.0, -2.0, 1.0, 0.1, -0.2, 2.5])
    err = L.pose_errors(T, T)
    for name in ("t_m", "r_deg", "r_euler_rad", "r_euler_deg"):
        assert err[name] == pytest.approx(0.0, abs=1e-6), name


def test_geodesic_rotation_error_of_known_rotations():
    g = np.random.default_rng(0)
    axes = g.normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    R_true = rotation_from_rpy(g.uniform(-np.pi, np.pi, (50, 3)))
    for angle in (0.5, 30.0, 90.0, 179.0):
        R_est = R_true @ rotation_from_axis_angle(axes * np.radians(angle))
        np.testing.assert_allclose(L.rotation_error_deg(R_est, R_true), angle, atol=1e-6)
        np.testing.assert_allclose(L.rotation_error_deg(R_true, R_est), angle, atol=1e-6)


def test_translation_error_is_vectorised():
    g = np.random.default_rng(1)
    T_true = se3_from_xyzrpy(np.c_[g.normal(size=(10, 3)) * 20, g.normal(size=(10, 3))])
    offsets = g.normal(size=(10, 3)) * 3
    T_est = T_true.copy()
    T_est[:, :3, 3] += offsets
    np.testing.assert_allclose(L.translation_error(T_est, T_true), np.linalg.norm(offsets, axis=1))
    # rotation does not change the translation error
    T_rot = T_true.copy()
    T_rot[:, :3, :3] = T_rot[:, :3, :3] @ rotation_from_rpy([0.3, 0.2, 0.1])
    np.testing.assert_allclose(L.translation_error(T_rot, T_true), 0, atol=1e-12)


def test_euler_norm_matches_geodesic_about_one_axis_only():
    for axis in np.eye(3):
        R = rotation_from_axis_angle(axis * np.radians(30))
        assert np.degrees(L.euler_norm_error(R, np.eye(3))) == pytest.approx(30.0, abs=1e-9)
    oblique = rotation_from_axis_angle(np.array([1.0, 1.0, 1.0]) / np.sqrt(3) * np.radians(60))
    assert L.rotation_error_deg(oblique, np.eye(3)) == pytest.approx(60.0)
    assert abs(np.degrees(L.euler_norm_error(oblique, np.eye(3))) - 60.0) > 3.0  # 56.2 deg


def test_geodesic_is_frame_invariant_but_euler_norm_is_not():
    R_true = rotation_from_rpy([0.2, -0.1, 1.0])
    R_est = R_true @ rotation_from_axis_angle(np.array([0.0, 0.0, np.radians(40)]))
    G = G_CAMERA_IMAGE[:3, :3]
    geo = L.rotation_error_deg(R_est, R_true)
    assert L.rotation_error_deg(R_est @ G, R_true @ G) == pytest.approx(geo)
    assert np.degrees(L.euler_norm_error(R_est, R_true)) == pytest.approx(40.0)
    # G only permutes the axes: a single-axis error stays single-axis; an oblique one does not
    assert np.degrees(L.euler_norm_error(R_est @ G, R_true @ G)) == pytest.approx(40.0)
    R_est2 = R_true @ rotation_from_axis_angle(np.array([1.0, 1.0, 0.0]) / np.sqrt(2) * np.radians(40))
    e1 = L.euler_norm_error(R_est2, R_true)
    e2 = L.euler_norm_error(R_est2 @ G, R_true @ G)
    assert abs(e1 - e2) > 1e-3
    assert L.rotation_error_deg(R_est2 @ G, R_true @ G) == pytest.approx(40.0)


def test_gates_treat_missing_poses_as_failures():
    ok = L.within_gate([1.0, 11.0, 1.0, None, np.nan], [10.0, 10.0, 50.0, 1.0, 1.0])
    assert ok.tolist() == [True, False, False, False, False]
    err = L.pose_errors(np.full((4, 4), np.nan), np.eye(4))
    assert np.isnan(err["t_m"]) and np.isnan(err["r_deg"])
    assert L.GATES[0] == (10.0, 45.0)


# ================================================================================== frames
def test_camera_pose_from_pnp_matches_the_kit_camera_model():
    g = np.random.default_rng(2)
    T_world_camera = L.synthetic_camera_pose(g)
    uv, X = L.synthetic_visible_points(g, T_world_camera, 50)
    cam = CameraModel("mono_left", 400, 400, 512, 512)
    uv_kit, depth, visible = cam.project(transform_points(invert_se3(T_world_camera), X), (1024, 1024))
    assert visible.all()
    np.testing.assert_allclose(uv_kit, uv, atol=1e-6)
    T_image_world = L.pnp_pose_from_camera(T_world_camera)
    res = L.reprojection_residuals(T_image_world, uv, X, K)
    np.testing.assert_allclose(res, 0, atol=1e-6)
    np.testing.assert_allclose(L.camera_pose_from_pnp(T_image_world), T_world_camera, atol=1e-12)


# ================================================================================== estimators
@pytest.mark.parametrize("outlier_ratio", [0.0, 0.25, 0.5, 0.75, 0.9, 0.95])
def test_magsac_recovers_the_pose_at_any_outlier_ratio(outlier_ratio):
    n = 500 if outlier_ratio >= 0.9 else 200
    for seed in range(2):
        p2, p3, T, inl = L.synthetic_correspondences(n, outlier_ratio, seed=seed)
        res = L.estimate_pose(p2, p3, K, "magsac", seed=seed)
        assert res.success, res.reason
        err = L.pose_errors(res.T_world_camera(), T)
        assert err["t_m"] < 0.05 and err["r_deg"] < 0.1, err
        found = np.zeros(n, bool)
        found[res.inliers] = True
        assert (found & inl).sum() >= 0.97 * inl.sum()  # nearly all true inliers found
        assert (found & ~inl).sum() <= 0.02 * n  # wrong 3D points rarely project within 8 px
        assert res.residuals_px.shape == (n,)
        assert np.all(res.residuals_px[res.inliers] < 8.0)


@pytest.mark.parametrize("outlier_ratio", [0.0, 0.25, 0.5, 0.75])
def test_paper_epnp_recovers_the_pose_within_its_budget(outlier_ratio):
    # 5000 iterations of 5-point samples suffice up to 75 % outliers (needs ~4700 at 99 %).
    for seed in range(2):
        p2, p3, T, inl = L.synthetic_correspondences(200, outlier_ratio, seed=seed)
        res = L.estimate_pose(p2, p3, K, "epnp", seed=seed)
        assert res.success, res.reason
        err = L.pose_errors(res.T_world_camera(), T)
        assert err["t_m"] < 0.2 and err["r_deg"] < 0.2, err
        assert res.num_inliers >= 0.95 * inl.sum()


def _recovered(res, T, t_m=1.0, r_deg=2.0):
    if not res.success:
        return False
    err = L.pose_errors(res.T_world_camera(), T)
    return bool(err["t_m"] < t_m and err["r_deg"] < r_deg)


def test_paper_epnp_fails_at_high_outlier_ratios():
    # 90 %: ~4.6e5 iterations needed; 95 %: ~1.5e7 — beyond 5000 and even 50000.
    for outlier_ratio in (0.9, 0.95):
        p2, p3, T, _ = L.synthetic_correspondences(500, outlier_ratio, seed=0)
        assert not _recovered(L.estimate_pose(p2, p3, K, "epnp", seed=0), T)
    p2, p3, T, _ = L.synthetic_correspondences(200, 0.95, seed=0)
    res = L.estimate_pose(p2, p3, K, "epnp", iterations=50_000, seed=0)
    assert not _recovered(res, T)
    assert L.ransac_iterations_needed(0.05, 5) > 1e7
    assert L.ransac_iterations_needed(0.10, 5) == pytest.approx(4.6e5, rel=0.01)
    assert L.ransac_iterations_needed(0.05, 3) < 4e4


def test_four_exact_correspondences_solve_with_both_estimators():
    p2, p3, T, _ = L.synthetic_correspondences(4, 0.0, seed=3, noise_px=0.0)
    for est in ("epnp", "magsac"):
        res = L.estimate_pose(p2, p3, K, est)
        assert res.success, (est, res.reason)
        assert _recovered(res, T, 1e-3, 1e-3)


def test_same_seed_same_result_and_seed_matters():
    p2, p3, T, _ = L.synthetic_correspondences(300, 0.6, seed=4)
    for est in ("epnp", "magsac"):
        a = L.estimate_pose(p2, p3, K, est, seed=7)
        b = L.estimate_pose(p2, p3, K, est, seed=7)
        assert a.success and b.success
        np.testing.assert_array_equal(a.T_image_world, b.T_image_world)
        np.testing.assert_array_equal(a.inliers, b.inliers)
    # EPnP with few iterations: different seeds draw different samples
    poses = {L.estimate_pose(p2, p3, K, "epnp", iterations=200, seed=s).T_image_world.tobytes()
             for s in range(4)}
    assert len(poses) > 1


# ================================================================================== degenerate input
def _degenerate_inputs():
    g = np.random.default_rng(5)
    p2, p3, _, _ = L.synthetic_correspondences(30, 0.0, seed=5)
    line = np.c_[np.linspace(5, 40, 30), np.linspace(-3, 6, 30), np.full(30, -1.0)]
    nan3 = p3.copy()
    nan3[4, 1] = np.nan
    inf2 = p2.copy()
    inf2[0, 0] = np.inf
    same = np.repeat(p3[:1], 30, axis=0)
    line2d = np.c_[np.linspace(10, 1000, 30), np.full(30, 500.0)]
    return {
        "three": (p2[:3], p3[:3], "too_few_correspondences"),
        "empty": (np.zeros((0, 2)), np.zeros((0, 3)), "too_few_correspondences"),
        "empty_flat": (np.zeros(0), np.zeros(0), "too_few_correspondences"),
        "empty_list": ([], [], "too_few_correspondences"),
        "collinear_3d": (p2, line, "degenerate_3d"),
        "coincident_3d": (p2, same, "too_few_correspondences"),
        "nearly_coincident_3d": (p2, same + g.normal(0, 1e-13, same.shape), "degenerate_3d"),
        "nan_3d": (p2, nan3, "non_finite"),
        "inf_2d": (inf2, p3, "non_finite"),
        "all_nan": (np.full((10, 2), np.nan), np.full((10, 3), np.nan), "non_finite"),
        "collinear_2d": (line2d, p3, "degenerate_2d"),
    }


@pytest.mark.parametrize("case", sorted(_degenerate_inputs()))
@pytest.mark.parametrize("estimator", ["epnp", "magsac"])
def test_degenerate_input_is_a_recorded_failure(case, estimator):
    p2, p3, code = _degenerate_inputs()[case]
    res = L.estimate_pose(p2, p3, K, estimator)
    assert not res.success
    assert res.failure == code, res.reason
    assert res.reason and res.T_image_world is None
    json.dumps(res.to_dict(), allow_nan=False)


def test_pure_outliers_never_crash_and_are_not_recovered():
    g = np.random.default_rng(6)
    p2 = g.uniform(0, 1024, (200, 2))
    p3 = g.uniform(-50, 50, (200, 3))
    for est in ("epnp", "magsac"):
        res = L.estimate_pose(p2, p3, K, est, iterations=2000)
        assert res.num_inliers < 20  # chance consensus only, whether or not a pose passed
        if not res.success:
            assert res.failure in L.FAILURES and res.reason


def test_too_few_inliers_is_rejected_with_the_pose_kept():
    p2, p3, T, inl = L.synthetic_correspondences(100, 0.5, seed=7)
    res = L.estimate_pose(p2, p3, K, "magsac", min_inliers=80)
    assert not res.success and res.failure == "too_few_inliers"
    assert "80" in res.reason and res.T_image_world is not None  # kept for analysis
    assert 45 <= res.num_inliers < 80
    n = len(p2)
    corr = L.Correspondences("honest", p2, p3, np.arange(n), np.arange(n), np.zeros(n, int),
                             np.full(n, np.nan), np.arange(n), correct=inl)
    rec = L.localize_frame(corr, K, "magsac", T_world_camera_true=T, min_inliers=80)
    assert rec.status == "failed" and rec.failure == "too_few_inliers"
    assert rec.t_m < 0.05 and not rec.success() and rec.num_correct_inliers >= 45
    assert L.summarize([rec])["successes"] == 0


@pytest.mark.parametrize("estimator", ["epnp", "magsac"])
def test_planar_scene_is_solved(estimator):
    # a flat facade 15 m ahead: planar 3D points are not degenerate for PnP
    g = np.random.default_rng(9)
    T = L.synthetic_camera_pose(g)
    uv = g.uniform(0, 1024, (200, 2))
    z = 15.0
    q = np.c_[(uv[:, 0] - 512) / 400 * z, (uv[:, 1] - 512) / 400 * z, np.full(200, z)]
    T_wi = T @ G_CAMERA_IMAGE
    X = q @ T_wi[:3, :3].T + T_wi[:3, 3]
    X[:100] = X[g.permutation(100)] + g.normal(0, 3, (100, 3))  # half wrong
    res = L.estimate_pose(uv + g.normal(0, 0.5, uv.shape), X, K, estimator, seed=1)
    assert _recovered(res, T, 0.2, 0.5), res.reason


def test_bad_options_raise_config_errors():
    p2, p3, _, _ = L.synthetic_correspondences(10, 0.0)
    with pytest.raises(ConfigError):
        L.estimate_pose(p2, p3, K, "dlt")
    with pytest.raises(ConfigError):
        L.estimate_pose(p2, p3[:5], K)
    with pytest.raises(ConfigError):
        L.estimate_pose(p2, p3, np.eye(2))
    with pytest.raises(ConfigError):
        L.estimate_pose(p2, p3, K, "epnp", sampler="prosac", order=np.arange(10))
    with pytest.raises(ConfigError):
        L.estimate_pose(p2, p3, K, "magsac", sampler="prosac")  # no order
    with pytest.raises(ConfigError):
        L.estimate_pose(p2, p3, K, "magsac", order=np.zeros(10, int))  # not a permutation


def test_prosac_sampler_uses_the_order():
    p2, p3, T, inl = L.synthetic_correspondences(500, 0.95, seed=8)
    order = np.r_[np.flatnonzero(inl), np.flatnonzero(~inl)]  # a perfect ranking
    res = L.estimate_pose(p2, p3, K, "magsac", sampler="prosac", order=order)
    assert _recovered(res, T, 0.05, 0.1)
    assert res.iterations_bound > 1  # bound from the inlier ratio, independent of the sampler


# ================================================================================== protocols
@pytest.fixture(scope="module")
def query():
    return L.synthetic_query(seed=0, key=1, num_patches=120, num_volumes=400, num_visible=200)


def test_honest_gives_all_top_k_candidates(query):
    q = query
    for k in (1, 5, 10):
        c = L.build_correspondences("honest", q.topk_idx, q.topk_dist, q.kp2d, q.kp3d, q.gt_pairs, k=k)
        P = len(q.kp2d)
        assert len(c) == P * k and not c.skipped
        np.testing.assert_array_equal(c.patch_idx, np.repeat(np.arange(P), k))
        np.testing.assert_array_equal(c.volume_idx, q.topk_idx[:, :k].ravel())
        np.testing.assert_array_equal(c.points2d, q.kp2d[c.patch_idx])
        np.testing.assert_array_equal(c.points3d, q.kp3d[c.volume_idx])
        assert np.all(np.diff(c.distance[c.order]) >= 0)  # best first
        truth = {tuple(p) for p in q.gt_pairs}
        expected = [(p, v) in truth for p, v in zip(c.patch_idx, c.volume_idx)]
        assert c.correct.tolist() == expected
    # without ground truth there are no labels, and nothing else changes
    c0 = L.build_correspondences("honest", q.topk_idx, q.topk_dist, q.kp2d, q.kp3d, None, k=5)
    assert c0.correct is None and len(c0) == len(q.kp2d) * 5


def test_paper_filter_keeps_exactly_the_true_pairs_in_the_top_k(query):
    q = query
    for k in (1, 3, 5):
        c = L.build_correspondences("paper", q.topk_idx, q.topk_dist, q.kp2d, q.kp3d, q.gt_pairs, k=k)
        expected = sorted((int(p), int(v)) for p, v in q.gt_pairs if v in q.topk_idx[p, :k])
        assert sorted(zip(c.patch_idx.tolist(), c.volume_idx.tolist())) == expected
        assert c.correct.all()
        assert np.all(q.topk_idx[c.patch_idx, c.rank] == c.volume_idx)
        assert c.skipped == (len(expected) < 4)


def test_paper_protocol_skips_frames_with_fewer_than_four_pairs():
    kp2d = np.random.default_rng(0).uniform(0, 1024, (6, 2))
    kp3d = np.random.default_rng(1).uniform(0, 10, (8, 3))
    topk = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5], [5, 6]])
    gt = np.array([[0, 0], [1, 2], [2, 7], [3, 7], [4, 7], [5, 0]])  # 2 of 6 within the top-2
    c = L.build_correspondences("paper", topk, np.ones((6, 2)), kp2d, kp3d, gt)
    assert len(c) == 2 and c.skipped and "fewer than 4" in c.skip_reason
    rec = L.localize_frame(c, K, "epnp")
    assert rec.status == "skipped" and rec.t_m is None
    summary = L.summarize([rec])
    assert summary["skipped"] == 1 and summary["failed"] == 0 and summary["success_rate"] == 0.0


def test_oracle_uses_all_true_pairs_and_random_is_chance(query):
    q = query
    c = L.build_correspondences("oracle", q.topk_idx, q.topk_dist, q.kp2d, q.kp3d, q.gt_pairs)
    assert len(c) == len(q.gt_pairs) and c.correct.all()
    c2 = L.build_correspondences("oracle", None, None, q.kp2d, q.kp3d, q.gt_pairs)
    assert len(c2) == len(q.gt_pairs)
    r1 = L.build_correspondences("random", q.topk_idx, None, q.kp2d, q.kp3d, q.gt_pairs, k=5, key=1)
    r2 = L.build_correspondences("random", None, None, q.kp2d, q.kp3d, q.gt_pairs, k=5, key=1)
    r3 = L.build_correspondences("random", None, None, q.kp2d, q.kp3d, q.gt_pairs, k=5, key=2)
    assert len(r1) == 5 * len(q.kp2d)
    np.testing.assert_array_equal(r1.volume_idx, r2.volume_idx)
    assert not np.array_equal(r1.volume_idx, r3.volume_idx)
    per_patch = r1.volume_idx.reshape(-1, 5)
    assert all(len(set(row)) == 5 for row in per_patch)  # K distinct volumes per patch
    # chance: about k / M of the matchable patches hit their volume
    idx, _ = L.random_topk(20000, 400, 5, seed=3)
    hit = (idx == np.arange(20000)[:, None] % 400).any(1)
    assert hit.mean() == pytest.approx(5 / 400, abs=0.003)


def test_protocols_need_what_they_claim(query):
    q = query
    with pytest.raises(ConfigError):
        L.build_correspondences("paper", q.topk_idx, q.topk_dist, q.kp2d, q.kp3d, None)
    with pytest.raises(ConfigError):
        L.build_correspondences("nearest", q.topk_idx, q.topk_dist, q.kp2d, q.kp3d, q.gt_pairs)
    with pytest.raises(ConfigError):
        L.build_correspondences("honest", q.topk_idx[:-1], None, q.kp2d, q.kp3d)


def test_ratio_filter_drops_ambiguous_patches(query):
    q = query
    c = L.build_correspondences("honest", q.topk_idx, q.topk_dist, q.kp2d, q.kp3d, k=5, ratio=0.95)
    d = np.sqrt(q.topk_dist)
    kept = d[:, 0] < 0.95 * d[:, 1]
    assert len(c) == 5 * kept.sum() and 0 < kept.sum() < len(kept)
    assert set(np.unique(c.patch_idx)) == set(np.flatnonzero(kept))


def test_empty_database_and_no_patches_are_recorded_failures():
    kp2d = np.random.default_rng(0).uniform(0, 1024, (50, 2))
    idx, dist = L.random_topk(50, 0, 5)
    assert idx.shape == (50, 0)
    c = L.build_correspondences("honest", idx, dist, kp2d, np.zeros((0, 3)))
    rec = L.localize_frame(c, K, "magsac")
    assert rec.status == "failed" and rec.failure == "too_few_correspondences"
    c = L.build_correspondences("random", None, None, kp2d, np.zeros((0, 3)), k=5)
    assert L.localize_frame(c, K, "epnp").failure == "too_few_correspondences"
    c = L.build_correspondences("honest", np.zeros((0, 5), int), np.zeros((0, 5)), np.zeros((0, 2)),
                                np.random.default_rng(0).normal(size=(30, 3)))
    assert len(c) == 0 and L.localize_frame(c, K, "magsac").status == "failed"


# ================================================================================== end to end
def test_localize_query_orders_the_baselines():
    q = L.synthetic_query(seed=0, key=3)
    recs = L.localize_query(q.topk_idx, q.topk_dist, q.kp2d, q.kp3d, q.K, q.gt_pairs,
                            q.T_world_camera, k=5, key=3, frame={"traversal": "t0", "index": 3})
    assert set(recs) == set(L.PROTOCOLS)
    assert recs["oracle"].success((0.5, 2.0)) and recs["oracle"].t_m < 0.1
    assert recs["paper"].success() and recs["paper"].num_correct == recs["paper"].num_correspondences
    assert not recs["random"].success()
    assert recs["honest"].num_correct is not None and recs["honest"].num_correspondences == 1500
    for r in recs.values():
        assert r.frame == {"traversal": "t0", "index": 3}
        json.dumps(r.to_dict(), allow_nan=False)
        assert L.FrameRecord.from_dict(json.loads(json.dumps(r.to_dict()))) == r
    # without ground truth pairs only the honest and random protocols run
    assert set(L.localize_query(q.topk_idx, q.topk_dist, q.kp2d, q.kp3d, q.K)) == {"honest", "random"}


# ================================================================================== aggregation
def _rec(status="localised", t=None, r=None, inliers=10, protocol="honest", traversal="a", e=None):
    return L.FrameRecord(protocol, "magsac", status, {"traversal": traversal}, t_m=t, r_deg=r,
                         r_euler_rad=np.radians(r) if e is None and r is not None else e,
                         num_inliers=inliers, num_correspondences=100, time_s=0.1,
                         failure=None if status == "localised" else "no_solution")


def test_summary_numbers():
    recs = [_rec(t=1.0, r=5.0, inliers=10), _rec(t=3.0, r=1.0, inliers=20),
            _rec(t=20.0, r=2.0, inliers=5), _rec(t=2.0, r=60.0, inliers=6),
            _rec("failed", inliers=0), _rec("skipped", inliers=0)]
    s = L.summarize(recs)
    assert s["frames"] == 6 and s["skipped"] == 1 and s["failed"] == 1 and s["localised"] == 4
    assert s["successes"] == 2 and s["success_rate"] == pytest.approx(2 / 6)
    assert s["success_rate_evaluated"] == pytest.approx(2 / 5)
    assert s["mean_t_m_success"] == pytest.approx(2.0) and s["mean_r_deg_success"] == pytest.approx(3.0)
    assert s["mean_inliers_success"] == pytest.approx(15.0)
    assert s["median_t_m"] == pytest.approx(2.5) and s["median_r_deg"] == pytest.approx(3.5)
    gates = {(g["t_m"], g["r_deg"]): g["successes"] for g in s["gates"]}
    assert gates == {(10.0, 45.0): 2, (5.0, 10.0): 2, (2.0, 5.0): 1, (0.5, 2.0): 0}
    assert s["failures"] == {"no_solution": 1}
    assert s["frames_with_4_correct"] is None          # no ground truth counts in these records
    json.dumps(s, allow_nan=False)
    # the ceiling counts frames whose candidates hold >= 4 correct matches, over all frames
    counted = [_rec(t=1.0, r=1.0) for _ in range(4)]
    for rec, c in zip(counted, (0, 3, 4, 12)):
        rec.num_correct = c
    s = L.summarize(counted)
    assert s["frames_with_4_correct"] == 2 and s["frames_with_4_correct_rate"] == pytest.approx(0.5)
    # the authors' gate (0.8 rad on the Euler norm ~ 45.8 deg) can differ from the geodesic one
    odd = [_rec(t=1.0, r=40.0, e=0.9)]
    assert L.summarize(odd)["success_rate"] == 1.0 and L.summarize(odd)["success_rate_authors"] == 0.0
    empty = L.summarize([])
    assert empty["frames"] == 0 and empty["success_rate"] is None
    json.dumps(empty, allow_nan=False)


def test_success_curves_table_and_plot(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    recs = [_rec(t=1.0, r=5.0), _rec(t=3.0, r=1.0), _rec("failed"), _rec(t=8.0, r=50.0)]
    curve = L.success_curve(recs, [0.5, 1.0, 3.0, 100.0], "t")
    np.testing.assert_allclose(curve, [0, 0.25, 0.5, 0.75])
    np.testing.assert_allclose(L.success_curve(recs, [100.0], "t", r_gate_deg=45), [0.5])
    np.testing.assert_allclose(L.success_curve(recs, [1.0, 5.0, 90.0], "r"), [0.25, 0.5, 0.75])
    groups = L.group_records(recs + [_rec(t=1, r=1, protocol="paper", traversal="b")],
                             by=("traversal", "protocol"))
    assert set(groups) == {("a", "honest"), ("b", "paper")}
    table = L.format_table({k: L.summarize(v) for k, v in groups.items()})
    assert "| a / honest |" in table and "b / paper *" in table and "50.0 %" in table
    text = L.format_table({"honest": L.summarize(recs)}, markdown=False)
    assert "honest" in text and "Successes" in text and "5 m, 10°" in text and "of evaluated" in text
    fig = L.plot_success_curves({"honest": recs, "paper": groups[("b", "paper")]})
    fig.savefig(tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 0


# ================================================================================== driver pieces
def test_mutual_mask_matches_brute_force():
    g = np.random.default_rng(11)
    pd, vd = g.normal(size=(40, 8)), g.normal(size=(25, 8))
    idx, _ = L.top_k(pd, vd, 5)
    for kb in (1, 3):
        m = L.mutual_mask(pd, vd, idx, kb)
        d = ((pd[:, None] - vd[None]) ** 2).sum(-1)
        for p in range(40):
            for j, v in enumerate(idx[p]):
                assert m[p, j] == (p in np.argsort(d[:, v], kind="stable")[:kb])
    assert L.mutual_mask(pd[:0], vd, idx[:0], 1).shape == (0, 5)
    c = L.build_correspondences("honest", idx, None, g.uniform(0, 99, (40, 2)), g.normal(size=(25, 3)),
                                mask=L.mutual_mask(pd, vd, idx, 1))
    assert len(c) == L.mutual_mask(pd, vd, idx, 1).sum()


def test_settings_and_scaled_threshold():
    assert L.get_settings("paper") == L.LocalizationSettings()
    s = L.get_settings("paper", k=3, reproj_px="scaled")
    assert s.k == 3 and s.reproj_for(np.diag([125.0, 125.0, 1.0])) == pytest.approx(2.5)
    assert L.get_settings({"k": 2}).k == 2
    assert L.get_settings(None) == configs.get("localization", L.DEFAULT_SETTINGS)
    assert "sampler" not in s.estimator_options("epnp", K) and s.estimator_options("magsac", K)["sampler"]
    for bad in ("nope", {"k": 0}, {"sampler": "lo"}, {"vote_k": 0}, {"ratio": 0.0}, {"ratio": 1.2},
                {"mutual_k": 0}, {"vote_peaks": 0}):
        with pytest.raises((ConfigError, TypeError)):
            L.get_settings(bad)


def test_the_vote_estimator_takes_its_own_k():
    s = L.LocalizationSettings(k=5, vote_k=10)
    assert (s.k_for("magsac"), s.k_for("epnp"), s.k_for("vote")) == (5, 5, 10)
    assert s.max_k(("magsac",)) == 5 and s.max_k(("magsac", "vote")) == 10
    assert L.LocalizationSettings(k=3).k_for("vote") == 3                  # no vote_k: the common K
    # a K override without a vote_k one is every estimator's K; with one, each keeps its own
    assert L.get_settings(s, k=7).k_for("vote") == 7
    assert L.get_settings(s, k=7, vote_k=2).k_for("vote") == 2
    assert L.get_settings(s, ratio=0.9).k_for("vote") == 10


def test_estimators_with_different_k_get_what_they_would_get_alone():
    """One retrieval at the largest K, each estimator on its own first K columns: the records are
    those of separate runs at each estimator's K."""
    sq = L.synthetic_query(seed=2, key=0, num_patches=120, num_volumes=300, num_visible=150)
    q = _FakeQuery(sq)
    pd, vd = _descriptors(sq)
    protocols = ("honest", "random", "oracle", "paper")
    mixed = L.localize_test_query(q, pd, vd, protocols=protocols, estimators=("magsac", "vote"),
                                  settings=L.LocalizationSettings(k=2, vote_k=4))
    assert [(r.protocol, r.estimator) for r in mixed] == [(p, e) for p in protocols for e in ("magsac", "vote")]
    for est, k in (("magsac", 2), ("vote", 4)):
        alone = L.localize_test_query(q, pd, vd, protocols=protocols, estimators=(est,),
                                      settings=L.LocalizationSettings(k=k))
        got = [r for r in mixed if r.estimator == est]
        for a, b in zip(got, alone):
            da, db = a.to_dict(), b.to_dict()
            da.pop("time_s", None), db.pop("time_s", None)
            assert da == db, (est, a.protocol)
    honest = {r.estimator: r for r in mixed if r.protocol == "honest"}
    assert honest["magsac"].num_correspondences == 2 * 120 and honest["vote"].num_correspondences == 4 * 120


def test_sift_map_topk_takes_the_nearest_descriptor_per_keypoint():
    g = np.random.default_rng(12)
    desc = g.normal(size=(30, 128)).astype(np.float32)
    kp = np.repeat(np.arange(10), 3)                     # 3 views per keypoint
    smap = L.SiftMap(desc, kp, views=3, runs=["a"], registered="truth")
    q = desc[[4, 17, 29]] + 0.01                         # near rows of keypoints 1, 5, 9
    q = np.r_[q, np.full((1, 128), np.nan, np.float32)]  # one query OpenCV could not describe
    idx, dist = L.sift_map_topk(q, smap, num_keypoints=12, k=4)
    assert idx.shape == (4, 4)
    assert idx[:3, 0].tolist() == [1, 5, 9]
    for row in idx:
        assert len(set(row)) == 4 and set(row) <= set(range(10))   # distinct, described keypoints only
    d_all = ((q[0][None].astype(float) - desc) ** 2).sum(1)
    per_kp = [d_all[kp == j].min() for j in range(10)]
    np.testing.assert_allclose(dist[0], np.sort(per_kp)[:4], rtol=1e-5)
    assert np.isinf(dist[3]).all()
    empty = L.SiftMap(np.zeros((0, 128), np.float32), np.zeros(0, int), 0, [], "ins")
    assert L.sift_map_topk(q, empty, 12, 4)[0].shape == (4, 0)


class _FakeQuery:
    """What the driver reads from a mmn.dataset.TestQuery, built from a synthetic query."""

    def __init__(self, sq=None, keypoints=None, points3d=None, gt_pairs=None, name="q"):
        self.keypoints = (np.c_[sq.kp2d, np.full(len(sq.kp2d), 1.5), np.zeros(len(sq.kp2d))]
                          if keypoints is None else keypoints)
        self.points3d = sq.kp3d if points3d is None else points3d
        self.gt_pairs = sq.gt_pairs if gt_pairs is None else gt_pairs
        self.K = K
        self.T_submap_camera = sq.T_world_camera if sq is not None else np.eye(4)
        self.run, self.submap, self.camera, self.timestamp, self.image_id = "t", 0, "mono_left", 1, name

    def image(self):
        return (np.random.default_rng(0).uniform(0, 255, (1024, 1024, 3))).astype(np.uint8)


def _descriptors(sq, dim=32, noise=0.05, seed=0):
    """Patch/volume descriptors that retrieve the true volume first for matchable patches."""
    g = np.random.default_rng(seed)
    vd = g.normal(size=(len(sq.kp3d), dim))
    pd = g.normal(size=(len(sq.kp2d), dim))
    pd[sq.gt_pairs[:, 0]] = vd[sq.gt_pairs[:, 1]] + noise * g.normal(size=(len(sq.gt_pairs), dim))
    return pd, vd


def test_localize_test_query_runs_every_protocol_and_estimator():
    sq = L.synthetic_query(seed=2, key=0, num_patches=120, num_volumes=300, num_visible=150)
    q = _FakeQuery(sq)
    pd, vd = _descriptors(sq)
    smap = L.SiftMap(np.zeros((0, 128), np.float32), np.zeros(0, int), 0, [], "ins")
    # top-2: 30 % correct candidates, within the paper's EPnP budget (5000 iterations)
    recs = L.localize_test_query(q, pd, vd, estimators=("magsac", "epnp"),
                                 settings=L.get_settings("paper", k=2), sift_map=smap)
    assert [(r.protocol, r.estimator) for r in recs] == [(p, e) for p in L.ALL_PROTOCOLS
                                                         for e in ("magsac", "epnp")]
    by = {(r.protocol, r.estimator): r for r in recs}
    for e in ("magsac", "epnp"):
        assert by[("honest", e)].success((0.5, 2.0))       # good descriptors: localised precisely
        assert by[("oracle", e)].success((0.5, 2.0))
        assert not by[("random", e)].success()
        assert by[("sift_map", e)].failure == "too_few_correspondences"   # an empty SIFT map
    assert by[("honest", "magsac")].frame["num_patches"] == 120
    json.dumps([r.to_dict() for r in recs], allow_nan=False)
    with pytest.raises(ConfigError):
        L.localize_test_query(q, pd, vd, protocols=("sift_map",))   # needs a SIFT map


def test_driver_degenerate_frames_are_recorded_failures():
    sq = L.synthetic_query(seed=3, key=0, num_patches=60, num_volumes=100, num_visible=60)
    pd, vd = _descriptors(sq)
    smap = L.SiftMap(np.zeros((0, 128), np.float32), np.zeros(0, int), 0, [], "ins")
    line = np.c_[np.linspace(5, 40, 100), np.linspace(-3, 6, 100), np.full(100, -1.0)]
    cases = {
        "no keypoints": (_FakeQuery(sq, keypoints=np.zeros((0, 4)), gt_pairs=np.zeros((0, 2), int)),
                         pd[:0], vd, "too_few_correspondences"),
        "empty database": (_FakeQuery(sq, points3d=np.zeros((0, 3)), gt_pairs=np.zeros((0, 2), int)),
                           pd, vd[:0], "too_few_correspondences"),
        "three keypoints": (_FakeQuery(sq, keypoints=np.c_[sq.kp2d[:3], np.ones((3, 2))],
                                       gt_pairs=sq.gt_pairs[sq.gt_pairs[:, 0] < 3]),
                            pd[:3], vd, "too_few_correspondences"),
        "collinear map": (_FakeQuery(sq, points3d=line), pd, vd, "degenerate_3d"),
    }
    for name, (q, p, v, code) in cases.items():
        recs = L.localize_test_query(q, p, v, estimators=("magsac", "epnp"), sift_map=smap)
        assert len(recs) == 2 * len(L.ALL_PROTOCOLS), name
        for r in recs:
            assert r.status in ("failed", "skipped"), (name, r.protocol)
            expect = "too_few_correspondences" if r.protocol == "sift_map" else code  # empty SIFT map
            assert r.status == "skipped" or r.failure == expect, (name, r.protocol, r.failure, r.reason)
        s = L.summarize([r for r in recs if r.estimator == "magsac"])
        assert s["successes"] == 0
        json.dumps(s, allow_nan=False)


# ------------------------------------------------------------------------------- the prior floor
def _flat_street(length=60.0, width=20.0, height=1.5):
    """A flat mapped ground (NED: up is -z) and a camera on it looking along the street."""
    from mmn.geometry import make_se3
    from mmn.pose_voting import GroundModel, VotePrior, gravity_in_image

    g = np.random.default_rng(0)
    ground_points = np.c_[g.uniform(0, length, 20000), g.uniform(-width / 2, width / 2, 20000), np.zeros(20000)]
    up = np.array([0.0, 0.0, -1.0])
    ground = GroundModel.from_points(ground_points, up)
    T = make_se3(np.eye(3), np.array([length / 2, 0.0, -height]))
    gravity = gravity_in_image(T[:3, :3] @ G_CAMERA_IMAGE[:3, :3], up)

    class Query:
        image_id = "street"
        keypoints = np.c_[g.uniform(0, 1024, (300, 2)), np.ones((300, 2))]
        points3d = ground_points[:200]
        T_submap_camera = T

    return Query(), VotePrior(gravity, ground, height), ground


def test_vote_prior_draws_respect_the_priors_and_match_the_analytic_floor():
    from mmn.pose_voting import gravity_in_image

    query, prior, ground = _flat_street()
    T = L.prior_poses("vote", 4000, np.random.default_rng(1), prior=prior)
    up = ground.E[2]
    # every draw: the measured up direction, the rig's height above the ground, on mapped ground
    for Ti in T[:50]:
        np.testing.assert_allclose(gravity_in_image(Ti[:3, :3] @ G_CAMERA_IMAGE[:3, :3], up),
                                   prior.gravity_image, atol=1e-9)
    centres = T[:, :3, 3] @ ground.E.T
    np.testing.assert_allclose(centres[:, 2] - ground.height_at(centres[:, :2]), 1.5, atol=1e-9)
    # heading uniform (a 45 deg gate keeps 90 of 360 deg), position uniform on the mapped cells
    lo, hi = ground.extent
    cells = np.argwhere(np.isfinite(ground.height))
    xy = ground.origin + (cells + 0.5) * ground.cell_m
    c_true = (query.T_submap_camera[:3, 3] @ ground.E.T)[:2]
    near = np.mean(np.linalg.norm(xy - c_true, axis=1) <= 10.0)
    rec = L.prior_record(query, "vote", prior=prior, draws=4000)
    expected = near * 0.25
    assert rec.status == "localised" and rec.gate_shares[0] == pytest.approx(expected, abs=0.02)
    assert rec.gate_shares == sorted(rec.gate_shares, reverse=True)
    again = L.prior_record(query, "vote", prior=prior, draws=4000)
    assert again.gate_shares == rec.gate_shares and again.T_world_camera == rec.T_world_camera  # seeded


def test_pnp_prior_is_uniform_on_rotations_and_needs_what_it_draws_from():
    query, prior, _ = _flat_street()
    T = L.prior_poses("magsac", 20000, np.random.default_rng(2), points3d=query.points3d)
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", T[:, :3, :3], T[:, :3, :3]), np.tile(np.eye(3), (20000, 1, 1)),
                               atol=1e-9)
    angle = L.rotation_error_deg(T, query.T_submap_camera)
    # uniform on SO(3): P(angle <= a) = (a - sin a) / pi
    a = np.radians(45.0)
    assert np.mean(angle <= 45.0) == pytest.approx((a - np.sin(a)) / np.pi, abs=0.006)
    lo, hi = query.points3d.min(0), query.points3d.max(0)
    assert (T[:, :3, 3] >= lo - 1e-9).all() and (T[:, :3, 3] <= hi + 1e-9).all()
    with pytest.raises(ConfigError):
        L.prior_poses("vote", 3, np.random.default_rng(0))
    assert L.prior_record(query, "vote").status == "failed"      # no VotePrior: a recorded failure


def test_summaries_of_prior_records_report_the_expectation():
    query, prior, _ = _flat_street()
    recs = [L.prior_record(query, "vote", prior=prior, seed=s) for s in range(5)]
    s = L.summarize(recs)
    assert s["expected_over_draws"] and s["frames"] == 5
    assert s["success_rate"] == pytest.approx(np.mean([r.gate_shares[0] for r in recs]))
    assert [g["success_rate"] for g in s["gates"]] == pytest.approx(np.mean([r.gate_shares for r in recs], 0))
    plain = L.summarize([L.FrameRecord.from_dict({**r.to_dict(), "gate_shares": None}) for r in recs])
    assert "expected_over_draws" not in plain      # single draws otherwise


def test_success_curves_keep_one_colour_per_protocol_and_one_style_per_estimator():
    import dataclasses

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    honest = [_rec("localised", 1.0, 2.0), _rec("failed")]
    prior = [dataclasses.replace(_rec("localised", 3.0, 5.0, protocol="prior"), estimator="vote")]
    for order in ((("a", honest), ("b", prior)), (("b", prior), ("a", honest))):   # the order does not matter
        fig = L.plot_success_curves(dict(order))
        lines = {ln.get_label(): ln for ln in fig.axes[0].get_lines()}
        assert lines["a"].get_color() == L.PROTOCOL_COLORS["honest"] and lines["a"].get_linestyle() == "--"
        assert lines["b"].get_color() == L.PROTOCOL_COLORS["prior"] and lines["b"].get_linestyle() == "-"
        plt.close(fig)
    assert len(set(L.PROTOCOL_COLORS.values())) == len(L.PROTOCOL_COLORS)
    assert set(L.PROTOCOL_COLORS) >= set(L.ALL_PROTOCOLS)


def test_mapping_runs_never_include_the_localised_traversals():
    """The rig's constants (camera height) come from other drives: the evaluated runs are never
    among the mapping runs, and when every run is evaluated the held-out one is left out."""
    meta = {"runs": ["a", "b", "c", "held"], "test_run": "held"}
    assert L.mapping_runs_of(meta, ["held"]) == ["a", "b", "c"]
    assert L.mapping_runs_of(meta, ["b", "held"]) == ["a", "c"]
    assert L.mapping_runs_of(meta, ["a", "b", "c", "held"]) == ["a", "b", "c"]


def test_mapping_camera_height_is_measured_on_another_drive(tiny_world_dataset):
    from mmn.dataset import DatasetInfo

    info = DatasetInfo(tiny_world_dataset)
    test_run = info.meta["world"]["test_run"]
    height, runs = L.mapping_camera_height(info.world_path, info.meta["world"], [test_run])
    assert test_run not in runs and height == L.rig_camera_height(info.world_path, runs)
    from mmn.world.config import DriveConfig

    # the mono cameras sit a few tens of centimetres from the vehicle origin the world drives at
    assert abs(height - DriveConfig().vehicle_height_m) < 0.5
