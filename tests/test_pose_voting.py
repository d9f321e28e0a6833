"""Gravity-aware pose voting (mmn.pose_voting) and the ``vote`` estimator of mmn.localize."""

import json

import numpy as np
import pytest

from mmn import localize as L
from mmn import pose_voting as V
from mmn.geometry import rotation_from_axis_angle
from mmn.errors import ConfigError, DataFormatError, MissingFileError


def _errors(R, c, st):
    t = float(np.linalg.norm(c - st.centre))
    r = float(np.degrees(np.arccos(np.clip((np.trace(R.T @ st.R_world_image) - 1) / 2, -1, 1))))
    return t, r


def test_gravity_in_image_ignores_heading_and_position():
    g = np.random.default_rng(0)
    up = g.normal(size=3)
    up /= np.linalg.norm(up)
    E = V.gravity_aligned_basis(up)
    assert np.allclose(E @ E.T, np.eye(3)) and np.allclose(E[2], up) and np.linalg.det(E) > 0
    axis = g.normal(size=3)
    R = rotation_from_axis_angle(0.7 * axis / np.linalg.norm(axis))
    turned = E.T @ V.yaw_rotation(1.3) @ E @ R           # the same camera turned about the up axis
    assert np.allclose(V.gravity_in_image(R, up), V.gravity_in_image(turned, up))
    assert np.allclose(R @ V.gravity_in_image(R, up), up)
    for gvec in (g.normal(size=3), np.array([0, 0, 1.0]), np.array([0, 0, -2.0])):
        assert np.allclose(V.rotation_to_z(gvec) @ (gvec / np.linalg.norm(gvec)), [0, 0, 1])


def test_ground_model_heights_holes_and_bad_input():
    up = np.array([0.0, 0.0, 1.0])
    x, y = np.meshgrid(np.arange(0, 20, 0.25), np.arange(0, 10, 0.25), indexing="ij")
    pts = np.c_[x.ravel(), y.ravel(), 0.1 * x.ravel() + 2.0]
    hole = (np.abs(pts[:, 0] - 10) < 1.0) & (np.abs(pts[:, 1] - 5) < 1.0)     # a 2 m gap, filled
    gm = V.GroundModel.from_points(pts[~hole], up, cell_m=1.0)
    q = np.array([[3.5, 4.5], [10.2, 5.1], [19.5, 0.5]])
    assert np.allclose(gm.height_at(q), 0.1 * np.floor(q[:, 0]) + 2.0 + 0.1 * 0.4, atol=0.1)
    assert np.isnan(gm.height_at(np.array([[100.0, 100.0], [-50.0, 0.0]]))).all()   # off the map
    cams = np.c_[q, gm.height_at(q) + 1.35]
    assert np.allclose(V.camera_height_above_ground(cams, gm), 1.35)
    with pytest.raises(DataFormatError):
        V.GroundModel.from_points(np.full((5, 3), np.nan), up)
    with pytest.raises(ConfigError):
        V.gravity_aligned_basis([0, 0, 0])


@pytest.mark.parametrize("outlier_ratio", [0.0, 0.5, 0.9, 0.95, 0.99])
def test_vote_recovers_the_pose_at_any_outlier_ratio(outlier_ratio):
    for seed in range(3):
        n_in = 40
        n_out = int(round(n_in * outlier_ratio / (1 - outlier_ratio)))
        st = V.synthetic_street(seed, n_in, n_out)
        r = V.vote_pose(st.points2d, st.points3d, st.K, st.gravity_image, st.ground, st.camera_height_m)
        assert r.failure is None, r.reason
        t, rot = _errors(r.R_world_image, r.centre, st)
        assert t < 0.5 and rot < 2.0, (outlier_ratio, seed, t, rot)
        # the inliers are the correct matches
        assert st.correct[r.inliers].mean() > 0.9 and st.correct[r.inliers].sum() >= 0.8 * n_in


def test_vote_is_deterministic_and_pure_outliers_are_not_localised():
    st = V.synthetic_street(4, 40, 400)
    a = V.vote_pose(st.points2d, st.points3d, st.K, st.gravity_image, st.ground, st.camera_height_m)
    b = V.vote_pose(st.points2d, st.points3d, st.K, st.gravity_image, st.ground, st.camera_height_m)
    assert np.array_equal(a.inliers, b.inliers) and np.allclose(a.centre, b.centre)
    bad = V.synthetic_street(5, 0, 800)
    r = V.vote_pose(bad.points2d, bad.points3d, bad.K, bad.gravity_image, bad.ground, bad.camera_height_m,
                    config=V.VoteConfig(min_support=6))
    assert r.failure in ("too_few_inliers", "no_solution")


def test_one_vote_per_patch_and_point_stops_a_hub_point_winning():
    """A 3D point that is every patch's candidate must not outvote the correct matches."""
    st = V.synthetic_street(6, 25, 200)
    hub = st.map_points[0]
    p2 = np.r_[st.points2d, np.random.default_rng(0).uniform(0, 288, (600, 2))]
    p3 = np.r_[st.points3d, np.repeat(hub[None], 600, 0)]
    point = np.r_[np.arange(len(st.points3d)), np.full(600, len(st.points3d))]
    r = V.vote_pose(p2, p3, st.K, st.gravity_image, st.ground, st.camera_height_m, point_ids=point)
    t, rot = _errors(r.R_world_image, r.centre, st)
    assert t < 0.5 and rot < 2.0


def _verifier_for(st, informative=True, seed=0):
    """Rank quantiles where each correct match ranks its true point high (or everything at chance)."""
    g = np.random.default_rng(seed)
    P, M = len(st.points2d), len(st.points3d)
    q = g.uniform(0, 1, (P, M)).astype(np.float32)
    rows = np.flatnonzero(st.correct)
    if informative:
        q[rows, rows] = g.uniform(0, 0.01, len(rows))
    lik = V.MatchLikelihood.fit(np.r_[g.uniform(0, 0.01, 500), g.uniform(0, 1, 100)])
    return V.RankVerifier.from_quantiles(st.points2d, st.points3d, q, lik, st.image_size), lik


def test_rank_verifier_prefers_the_true_pose():
    st = V.synthetic_street(7, 30, 270)
    ver, lik = _verifier_for(st)
    assert lik.expected_chance_score() < 0 < max(lik.log_lr)
    s_true, sup = ver.score(st.R_world_image, st.centre, st.K, 3.0)
    s_off, _ = ver.score(st.R_world_image, st.centre + [2.0, 1.0, 0.0], st.K, 3.0)
    assert s_true > s_off and len(sup) >= 20
    assert np.isin(sup[:, 0], np.flatnonzero(st.correct)).mean() > 0.9
    r = V.vote_pose(st.points2d, st.points3d, st.K, st.gravity_image, st.ground, st.camera_height_m,
                    verifier=ver)
    t, rot = _errors(r.R_world_image, r.centre, st)
    assert r.failure is None and t < 0.5 and rot < 2.0
    # the support the pose was verified on is reported, and it is the verifier's own at that pose
    _, sup_at = ver.score(r.R_world_image, r.centre, st.K, V.VoteConfig().reproj_px, V.VoteConfig().max_depth_m)
    assert r.support_pairs is not None and np.array_equal(r.support_pairs, sup_at) and len(sup_at) == r.support
    assert np.isin(r.support_pairs[:, 0], np.flatnonzero(st.correct)).mean() > 0.9
    plain = V.vote_pose(st.points2d, st.points3d, st.K, st.gravity_image, st.ground, st.camera_height_m)
    assert plain.support_pairs is None                     # no verifier, no support pairs


def test_rank_quantiles_and_likelihood_file(tmp_path):
    d = np.array([[0.3, 0.1, 0.2, 0.9], [1.0, 2.0, 0.5, 0.0]])
    q = V.rank_quantiles(d)
    assert np.allclose(q * 4 - 0.5, [[2, 0, 1, 3], [2, 3, 1, 0]])
    lik = V.MatchLikelihood.fit(np.random.default_rng(0).beta(0.3, 3, 2000), source={"dataset": "x"})
    path = lik.save(tmp_path / "m.likelihood.json")
    back = V.MatchLikelihood.load(path)
    assert back.edges == lik.edges and np.allclose(back.log_lr, lik.log_lr) and back.source == {"dataset": "x"}
    assert back(np.array([0.0005, 0.9]))[0] > 0 > back(np.array([0.0005, 0.9]))[1]
    with pytest.raises(MissingFileError):
        V.MatchLikelihood.load(tmp_path / "none.json")
    for text in ("{", json.dumps({"format": "other"}),
                 json.dumps({"format": V.LIKELIHOOD_FORMAT, "edges": [0, 0.5], "log_lr": [1.0]})):
        (tmp_path / "bad.json").write_text(text)
        with pytest.raises(DataFormatError, match="bad.json"):
            V.MatchLikelihood.load(tmp_path / "bad.json")
    with pytest.raises(DataFormatError):
        V.MatchLikelihood.fit(np.zeros(10))                    # too few pairs to fit
    assert V.likelihood_path("data/checkpoints/x.pt").name == "x.likelihood.json"


def test_vote_estimator_through_estimate_pose_and_localize_frame():
    st = V.synthetic_street(8, 40, 760)
    prior = V.VotePrior(st.gravity_image, st.ground, st.camera_height_m)
    res = L.estimate_pose(st.points2d, st.points3d, st.K, "vote", prior=prior)
    assert res.success and res.estimator == "vote"
    T = res.T_world_camera()
    assert np.linalg.norm(T[:3, 3] - st.centre) < 0.5
    assert np.all(res.residuals_px[res.inliers] < 3.0)
    # no prior, too few, collinear: recorded failures, never exceptions
    assert L.estimate_pose(st.points2d, st.points3d, st.K, "vote").failure == "no_prior"
    assert L.estimate_pose(st.points2d[:3], st.points3d[:3], st.K, "vote",
                           prior=prior).failure == "too_few_correspondences"
    line = np.c_[np.linspace(1, 9, 50), np.zeros(50), np.zeros(50)]
    assert L.estimate_pose(st.points2d[:50], line, st.K, "vote", prior=prior).failure == "degenerate_3d"
    with pytest.raises(ConfigError):
        L.estimate_pose(st.points2d, st.points3d, st.K, "vote", prior=prior, peaks=0)
    with pytest.raises(ConfigError):
        L.estimate_pose(st.points2d, st.points3d, st.K, "vote", prior=prior, patch_ids=np.arange(3))
    # localize_frame hands the correspondence ids and the prior over
    n = len(st.points2d)
    corr = L.Correspondences("honest", st.points2d, st.points3d, np.arange(n), np.arange(n), np.zeros(n, int),
                             np.full(n, np.nan), np.arange(n), correct=st.correct)
    T_true = L.camera_pose_from_pnp(np.linalg.inv(np.block([[st.R_world_image, st.centre[:, None]],
                                                            [np.zeros((1, 3)), np.ones((1, 1))]])))
    rec = L.localize_frame(corr, st.K, "vote", T_world_camera_true=T_true, prior=prior)
    assert rec.status == "localised" and rec.t_m < 0.5 and rec.r_deg < 2.0
    assert rec.num_correct_inliers >= 30
    json.dumps(rec.to_dict(), allow_nan=False)


def test_vote_context_gravity_from_the_attitude_and_its_noise():
    from types import SimpleNamespace

    st = V.synthetic_street(9, 20, 20)
    T_submap_image = np.eye(4)
    T_submap_image[:3, :3], T_submap_image[:3, 3] = st.R_world_image, st.centre
    q = SimpleNamespace(T_submap_camera=T_submap_image @ np.linalg.inv(L.G_CAMERA_IMAGE), image_id="a",
                        keypoints=np.c_[st.points2d, np.ones((len(st.points2d), 2))],
                        points3d=st.points3d, image_size=st.image_size)
    exact = L.VoteContext(st.ground, 1.35).prior(q)
    assert np.allclose(exact.gravity_image, st.gravity_image) and exact.verifier is None
    imu = L.VoteContext(st.ground, 1.35, imu_tilt_sigma_deg=2.0)
    noisy = [imu.prior(q, seed=s).gravity_image for s in (0, 0, 1)]
    assert np.array_equal(noisy[0], noisy[1]) and not np.allclose(noisy[0], noisy[2])   # seeded per image
    # roll and pitch errors of 2 deg (1 sigma) each: a Rayleigh tilt, RMS 2 * sqrt(2) deg
    tilts = []
    for i in range(400):
        q.image_id = f"image-{i}"
        g = imu.prior(q).gravity_image
        tilts.append(np.degrees(np.arccos(np.clip(g @ st.gravity_image, -1, 1))))
    assert np.sqrt(np.mean(np.square(tilts))) == pytest.approx(2.0 * np.sqrt(2.0), rel=0.1)


def test_batched_refinement_residuals_equal_the_pose_by_pose_ones_bit_for_bit():
    # _refine evaluates its forward-difference Jacobian as one batch; a batch must give the same
    # bits as _pose and _project one pose at a time, so the vote's answers do not change with it
    g = np.random.default_rng(5)
    st = V.synthetic_street(1, 40, 0)
    E, K = st.ground.E, st.K
    Ra = V.rotation_to_z(st.gravity_image)
    X, uv = st.points3d, st.points2d
    for n, tilt in ((4, 0.0), (6, np.radians(1.0))):
        P = np.c_[g.uniform(0, 2 * np.pi, 7), g.normal(size=(7, 3)) * 10, g.normal(size=(7, 2)) * 0.02][:, :n]
        batch = V._residuals(P, Ra, E, X, uv, K, tilt)
        for i, p in enumerate(P):
            R, c = V._pose(p, Ra, E)
            pr, _ = V._project(R, c, X, K)
            one = (pr - uv).ravel()
            one = np.r_[one, p[4:] / tilt] if n > 4 else one
            assert np.array_equal(batch[i], one), (n, i)
    # and the refinement still converges to the true pose from a perturbed start
    x_true = np.r_[0.0, st.ground.E @ st.centre]
    Rt = st.ground.E @ st.R_world_image @ Ra.T      # heading of the true pose about the aligned up axis
    x_true[0] = np.arctan2(Rt[1, 0], Rt[0, 0])
    x = V._refine(x_true + [0.02, 0.5, -0.5, 0.2], Ra, E, X, uv, K)
    assert np.linalg.norm(x[1:] - x_true[1:]) < 0.1 and abs(x[0] - x_true[0]) < 0.01, (x, x_true)


def test_tilt_refinement_corrects_a_wrong_up_direction_within_its_stated_accuracy():
    st = V.synthetic_street(3, 60, 240)
    axis = np.cross(st.gravity_image, [1.0, 0.0, 0.0])
    tilted = rotation_from_axis_angle(np.radians(2.0) * axis / np.linalg.norm(axis)) @ st.gravity_image
    args = (st.points2d, st.points3d, st.K, tilted, st.ground, st.camera_height_m)
    fixed = V.vote_pose(*args, gravity_sigma_deg=1.5)                     # refine_tilt off: as measured
    refined = V.vote_pose(*args, gravity_sigma_deg=1.5, config=V.VoteConfig(refine_tilt=True))
    assert fixed.failure is None and refined.failure is None
    t_fixed, r_fixed = _errors(fixed.R_world_image, fixed.centre, st)
    t_ref, r_ref = _errors(refined.R_world_image, refined.centre, st)
    assert r_fixed > 1.5                                 # the measured up direction's error stays
    assert r_ref < 0.5 * r_fixed and t_ref < 0.5 * t_fixed, (r_fixed, r_ref, t_fixed, t_ref)
    assert st.correct[refined.inliers].sum() >= st.correct[fixed.inliers].sum()
    # a sigma of 0 is the up direction as measured, bit for bit; a bad sigma is a ConfigError
    zero = V.vote_pose(*args, gravity_sigma_deg=0.0, config=V.VoteConfig(refine_tilt=True))
    assert np.array_equal(zero.R_world_image, fixed.R_world_image) and np.array_equal(zero.centre, fixed.centre)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ConfigError):
            V.vote_pose(*args, gravity_sigma_deg=bad)
    # through the settings: the kit's option reaches the estimator
    prior = V.VotePrior(tilted, st.ground, st.camera_height_m, gravity_sigma_deg=1.5)
    opts = L.get_settings("paper", vote_refine_tilt=True).estimator_options("vote", st.K)
    res = L.estimate_pose(st.points2d, st.points3d, st.K, "vote", prior=prior, **opts)
    assert np.array_equal(res.T_image_world, refined.T_image_world)
    # the kit's settings keep the up direction as measured; with the correction and 4 more up
    # directions switched on, switching the correction off again takes its hypotheses with it
    kit = L.get_settings("kit")
    assert not kit.estimator_options("vote", st.K)["refine_tilt"] and kit.vote_tilt_hypotheses == 0
    tilted = L.get_settings("kit", vote_refine_tilt=True, vote_tilt_hypotheses=4)
    assert tilted.estimator_options("vote", st.K)["tilt_hypotheses"] == 4
    off = L.get_settings(tilted, vote_refine_tilt=False).estimator_options("vote", st.K)
    assert not off["refine_tilt"] and off["tilt_hypotheses"] == 0
    with pytest.raises(ConfigError):
        L.get_settings("paper", vote_tilt_hypotheses=4)


def test_a_coarse_first_threshold_recovers_poses_whose_peak_is_a_wide_bin_away():
    # 30 deg heading bins: a peak's pose is up to 15 deg off the camera's heading, far outside the
    # default first threshold (4 x 3 px); starting the refinement at 16 x 3 px finds every camera
    def found(coarse_factor):
        ok = 0
        for seed in range(8):
            st = V.synthetic_street(seed, 40, 1000)
            cfg = V.VoteConfig(yaw_bins=12, nms_bins=1, nms_cells=1, coarse_factor=coarse_factor)
            r = V.vote_pose(st.points2d, st.points3d, st.K, st.gravity_image, st.ground,
                            st.camera_height_m, config=cfg)
            ok += r.centre is not None and np.linalg.norm(r.centre - st.centre) < 0.5
        return ok

    assert V.VoteConfig(coarse_factor=16).thresholds_px() == (48.0, 24.0, 12.0, 6.0, 3.0)
    assert V.VoteConfig(coarse_factor=1).thresholds_px() == (3.0,)
    assert found(16.0) == 8 > found(4.0)
    # the option reaches the vote through the settings and the estimator
    opts = L.get_settings("kit", vote_coarse_factor=8).estimator_options("vote", np.eye(3))
    assert opts["coarse_factor"] == 8.0 and "coarse_factor" not in \
        L.get_settings("kit").estimator_options("vote", np.eye(3))
    for bad in (0.5, 100.0):
        with pytest.raises(ConfigError):
            V.VoteConfig(coarse_factor=bad)
        with pytest.raises(ConfigError):
            L.get_settings("kit", vote_coarse_factor=bad)


def _with_decoys(st, decoys=6, per_decoy=120, noise_px=12.0, seed=0):
    """``st``'s candidates plus ``decoys`` clusters of map points seen from other poses on the road
    (turned 17-57 deg, up to 12 m away) with ``noise_px`` of pixel noise: each cluster votes for one
    bin, more strongly than the true camera's matches, yet no pose fits it to 3 px."""
    g = np.random.default_rng(seed)
    E, K = st.ground.E, st.K
    h, w = st.image_size
    P2, P3 = [st.points2d], [st.points3d]
    for _ in range(decoys):
        R = E.T @ V.yaw_rotation(g.uniform(0.3, 1.0) * g.choice([-1, 1])) @ E @ st.R_world_image
        c_aligned = E @ st.centre + np.r_[g.uniform(-12, 12), g.uniform(-2, 2), 0.0]
        c_aligned[2] = st.ground.height_at(c_aligned[None, :2])[0] + st.camera_height_m
        pc = (st.map_points - E.T @ c_aligned) @ R
        z = pc[:, 2]
        uv = pc[:, :2] / np.where(z > 0, z, 1.0)[:, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        vis = np.flatnonzero((z > 1) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < w) & (uv[:, 1] < h))
        pick = g.choice(vis, size=min(per_decoy, len(vis)), replace=False)
        P2.append(uv[pick] + g.normal(scale=noise_px, size=(len(pick), 2)))
        P3.append(st.map_points[pick])
    return np.concatenate(P2), np.concatenate(P3)


def test_more_verified_peaks_find_a_camera_that_decoy_peaks_outvote():
    # the strongest bins belong to decoys that fit no pose: verifying only the first few peaks
    # misses every camera, verifying more finds them
    def found(peaks):
        ok = 0
        for seed in range(8):
            st = V.synthetic_street(seed, 30, 300)
            p2, p3 = _with_decoys(st, seed=seed)
            r = V.vote_pose(p2, p3, st.K, st.gravity_image, st.ground, st.camera_height_m,
                            config=V.VoteConfig(peaks=peaks))
            ok += r.centre is not None and np.linalg.norm(r.centre - st.centre) < 0.5
            assert r.hypotheses <= peaks
        return ok

    assert found(3) <= 1 and found(200) == 8
    # the option reaches the vote through the settings and the estimator
    opts = L.get_settings("kit", vote_peaks=200).estimator_options("vote", np.eye(3))
    assert opts["peaks"] == 200
    assert L.estimator_config("vote", peaks=200)["peaks"] == 200
    with pytest.raises(ConfigError):
        L.get_settings("kit", vote_peaks=0)
    with pytest.raises(ConfigError):
        V.VoteConfig(peaks=0)


def test_a_hypothesis_seeded_at_the_true_cameras_bin_recovers_it():
    # what benchmarks/study_search_misses.py asks of every search miss: the true camera's bin,
    # refined and scored as vote_pose does it, lands on the camera and scores at least the vote's
    st = V.synthetic_street(3, 40, 1000)
    cfg = V.VoteConfig()
    t, i, j = V.pose_bin(st.R_world_image, st.centre, st.gravity_image, st.ground, cfg)
    heights = st.ground.height[np.isfinite(st.ground.height)]
    h_cam = float(np.median(heights)) + st.camera_height_m
    x0 = V.hypothesis_start(t, i, j, st.ground, st.camera_height_m, h_cam, cfg)
    R0, c0 = V._pose(x0, V.rotation_to_z(st.gravity_image), st.ground.E)
    assert np.linalg.norm(c0[:2] - st.centre[:2]) < 1.5 * cfg.cell_m   # the bin holds the camera
    ids = np.arange(len(st.points2d))
    score, support, R, c, sup = V.verify_hypothesis(
        x0, st.points2d, st.points3d, st.K, V.rotation_to_z(st.gravity_image), st.ground.E, ids, ids,
        None, 0.0, cfg)
    assert np.linalg.norm(c - st.centre) < 0.3 and support >= 30 and sup is None
    voted = V.vote_pose(st.points2d, st.points3d, st.K, st.gravity_image, st.ground,
                        st.camera_height_m, config=cfg)
    assert score <= voted.score and np.linalg.norm(voted.centre - st.centre) < 0.3


def test_tilt_hypotheses_vote_for_more_up_directions_and_stay_plausible():
    with pytest.raises(ConfigError):
        V.VoteConfig(tilt_hypotheses=4)                      # needs refine_tilt
    with pytest.raises(ConfigError):
        V.VoteConfig(refine_tilt=True, tilt_hypotheses=4, tilt_hypothesis_sigmas=0.0)
    # a 3 deg tilt, stated as 2 deg (1 sigma), at 97 % outliers
    st = V.synthetic_street(0, 30, 900)
    ver, _ = _verifier_for(st)
    axis = np.cross(st.gravity_image, [1.0, 0.0, 0.0])
    tilted = rotation_from_axis_angle(np.radians(3.0) * axis / np.linalg.norm(axis)) @ st.gravity_image
    args = (st.points2d, st.points3d, st.K, tilted, st.ground, st.camera_height_m)
    one = V.vote_pose(*args, verifier=ver, gravity_sigma_deg=2.0, config=V.VoteConfig(refine_tilt=True))
    five = V.vote_pose(*args, verifier=ver, gravity_sigma_deg=2.0,
                       config=V.VoteConfig(refine_tilt=True, tilt_hypotheses=4))
    assert one.hypotheses <= V.VoteConfig().peaks < five.hypotheses <= 5 * V.VoteConfig().peaks
    for r in (one, five):
        t, rot = _errors(r.R_world_image, r.centre, st)
        assert r.failure is None and t < 0.5 and rot < 1.0, (t, rot)
    # a street the vote cannot solve: its wrong matches once pulled a free-tilt refinement ~800 m
    # off the map (a pose that sees nothing outscores every wrong one); each refinement moves its
    # pose at most 10 m and keeps the tilt within 5 sigma, so the answer stays on the map
    hard = V.synthetic_street(3, 30, 900)
    ver, _ = _verifier_for(hard)
    axis = np.cross(hard.gravity_image, [1.0, 0.0, 0.0])
    tilted = rotation_from_axis_angle(np.radians(3.0) * axis / np.linalg.norm(axis)) @ hard.gravity_image
    r = V.vote_pose(hard.points2d, hard.points3d, hard.K, tilted, hard.ground, hard.camera_height_m,
                    verifier=ver, gravity_sigma_deg=2.0, config=V.VoteConfig(refine_tilt=True, tilt_hypotheses=4))
    lo, hi = hard.ground.extent
    aligned = hard.ground.E @ r.centre
    assert np.all(aligned[:2] >= lo - 10) and np.all(aligned[:2] <= hi + 10), (aligned, lo, hi)
