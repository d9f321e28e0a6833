"""2D-3D correspondence mining: every rule on synthetic input, and the precision against the truth."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from mmn import configs
from mmn import keypoints as K
from mmn import lidar_map as lm
from mmn import mining
from mmn import world as W
from mmn.errors import ConfigError, MMNWarning
from mmn.geometry import make_se3, rotation_from_rpy

# 190 m of the tiny city, three traversals (2 for training, the test run), small images: 3 submaps
# per traversal. Shared with tests/test_dataset.py through the session's base temp folder.
FIXTURE = dict(preset="tiny", seed=3, runs=3, workers=2, drive_route_length_m=190.0, camera_size=160,
               camera_rate_hz=4.0, show_progress=False)


def fixture_world(tmp_path_factory) -> W.World:
    path = tmp_path_factory.getbasetemp() / "mining_world"
    if (path / "world.json").exists():
        return W.World(path)
    w = W.generate_world(path, **FIXTURE)
    lm.build_world_maps(path)
    return w


@pytest.fixture(scope="session")
def world(tmp_path_factory):
    return fixture_world(tmp_path_factory)


@pytest.fixture(scope="session")
def mined(world):
    """Mining results of every submap of the two training traversals (+ candidates)."""
    out = []
    for run in world.train_runs:
        m = lm.load_map(world.path / "maps" / run)
        truth = world.truth(run)
        for k in range(len(m)):
            out.append((m, k, mining.mine_submap(m, k, truth=truth, test=True, keep_candidates=True)))
    return out


# =============================================================================== rules, synthetic
def test_motion_rule_keeps_frames_that_moved_or_turned():
    steps = [make_se3(np.eye(3), [0.015 * i, 0, 0]) for i in range(7)]
    keep = mining.select_frames(np.stack(steps))
    np.testing.assert_array_equal(keep, [1, 0, 1, 0, 1, 0, 1])            # > 0.02 m since last kept
    turns = [make_se3(rotation_from_rpy([0, 0, np.radians(6.0 * i)]), [0, 0, 0]) for i in range(5)]
    np.testing.assert_array_equal(mining.select_frames(np.stack(turns)), [1, 0, 1, 0, 1])   # > 10 deg
    still = np.stack([np.eye(4)] * 4)
    np.testing.assert_array_equal(mining.select_frames(still), [1, 0, 0, 0])
    assert mining.select_frames(np.zeros((0, 4, 4))).size == 0


def test_nearest_sift_within_3px():
    sift = np.array([[10.0, 10.0], [12.9, 10.0], [50.0, 50.0]])
    q = np.array([[10.0, 10.0 + 2.9], [30.0, 30.0], [12.0, 10.0], [50.0, 53.1]])
    idx, dist = mining.nearest_within(q, sift, 3.0)
    np.testing.assert_array_equal(idx, [0, -1, 1, -1])                     # nearest, and none beyond 3
    assert dist[0] == pytest.approx(2.9) and np.isinf(dist[1])
    idx, _ = mining.nearest_within(q, np.zeros((0, 2)), 3.0)
    assert (idx == -1).all()


def test_greedy_suppression_radius_and_priority():
    pos = np.array([[0.0, 0, 0], [3.9, 0, 0], [8.0, 0, 0]])
    np.testing.assert_array_equal(mining.greedy_suppression(pos, [3, 1, 2], 4.0), [1, 0, 1])
    np.testing.assert_array_equal(mining.greedy_suppression(pos, [1, 3, 2], 4.0), [0, 1, 1])
    np.testing.assert_array_equal(mining.greedy_suppression(pos, [1, 1, 1], None), [1, 1, 1])
    # ties go to the lower index
    np.testing.assert_array_equal(mining.greedy_suppression(pos[:2], [1, 1], 4.0), [1, 0])


def _cat(frames, cands, xy, response=None, radius_2d=8.0, dist=None):
    n = len(frames)
    return {"frame": np.asarray(frames, np.int64), "cand": np.asarray(cands, np.int64),
            "xy": np.asarray(xy, np.float64), "response": np.ones(n) if response is None else
            np.asarray(response, np.float64), "radius_2d": np.full(n, radius_2d),
            "dist": np.ones(n) if dist is None else np.asarray(dist, np.float64)}


def test_tracks_need_three_views_and_are_suppressed_in_3d_then_2d():
    cfg = mining.MiningConfig()
    cand_pos = np.array([[0.0, 0, 0], [10.0, 0, 0], [12.0, 0, 0], [30.0, 0, 0]])
    # cand 0: 3 frames; cand 1: 2 frames (too few); cand 2: 4 frames, within 4 m of cand 1 only;
    # cand 3: 3 observations but in 2 distinct frames
    frames = [0, 1, 2, 0, 1, 0, 1, 2, 3, 4, 4, 5]
    cands = [0, 0, 0, 1, 1, 2, 2, 2, 2, 3, 3, 3]
    xy = [[10, 10], [10, 10], [10, 10], [100, 10], [100, 10], [14, 10], [40, 40], [40, 40], [40, 40],
          [60, 60], [70, 70], [60, 60]]
    cat = _cat(frames, cands, xy, response=[1, 1, 1, 1, 1, 2, 1, 1, 1, 1, 1, 1])
    sel = mining.select_observations(cat, np.arange(len(frames)), cand_pos, cfg)
    assert sel["counts"]["tracks_rejected_views"] == 2                    # cands 1 and 3
    np.testing.assert_array_equal(sel["tracks_after_3d"], [0, 2])
    # frame 0 holds cand 0 at (10, 10) and cand 2 at (14, 10): 4 px < 8 px, the stronger (cand 2) stays
    kept = set(zip(cat["frame"][sel["rows"]].tolist(), cat["cand"][sel["rows"]].tolist()))
    assert (0, 2) in kept and (0, 0) not in kept
    assert sel["counts"]["observations_rejected_suppression_2d"] == 1
    # a 3D neighbour with more views wins the suppression
    cand_pos2 = cand_pos.copy()
    cand_pos2[2] = [2.0, 0, 0]                                             # now within 4 m of cand 0
    sel2 = mining.select_observations(cat, np.arange(len(frames)), cand_pos2, cfg)
    np.testing.assert_array_equal(sel2["tracks_after_3d"], [2])            # 4 views beat 3
    # equal views: the track whose projections lie closer to their SIFT keypoints wins ...
    cat3 = _cat([0, 1, 2, 0, 1, 2], [0, 0, 0, 1, 1, 1], [[10, 10]] * 3 + [[90, 90]] * 3,
                dist=[2.5, 2.5, 2.5, 0.5, 0.5, 0.5])
    near = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    sel3 = mining.select_observations(cat3, np.arange(6), near, cfg)
    np.testing.assert_array_equal(sel3["tracks_after_3d"], [1])
    # ... unless the priority is the number of views alone (then the lower index)
    views_cfg = mining.MiningConfig(track_priority="views")
    np.testing.assert_array_equal(
        mining.select_observations(cat3, np.arange(6), near, views_cfg)["tracks_after_3d"], [0])


def test_pixel_lengths_scale_with_the_focal_length():
    cfg = mining.MiningConfig()
    assert mining.pixel_scale(400.0) == 1.0
    np.testing.assert_allclose(mining.patch_sides([1.0, 2.0, 4.0], 400.0, cfg), [256, 128, 64])
    np.testing.assert_allclose(mining.patch_sides([1.0], 100.0, cfg), [64])
    inb = mining.patches_in_bounds(np.array([[32.0, 32.0], [31.0, 32.0], [223.5, 100.0]]),
                                   np.array([65.0, 65.0, 64.0]), (256, 256))
    np.testing.assert_array_equal(inb, [True, False, True])


def test_crop_patches_centres_and_resizes():
    g = np.random.default_rng(0)
    img = g.integers(0, 255, (200, 240, 3)).astype(np.uint8)
    # side 128 centred on 100.5: the patch is exactly the pixels 37..164 (no interpolation)
    p = mining.crop_patches(img, np.array([[100.5, 90.5]]), np.array([128.0]), 128)
    np.testing.assert_array_equal(p[0].transpose(1, 2, 0), img[27:155, 37:165])
    # a smaller patch is upsampled around the same centre; a larger one shrinks (anti-aliased)
    flat = np.zeros((200, 240, 3), np.uint8)
    flat[80:101, 90:111] = 200                                             # a square centred at (100, 90)
    small = mining.crop_patches(flat, np.array([[100.0, 90.0]]), np.array([32.0]), 128)[0]
    assert small[:, 64, 64].min() == 200 and small[:, 2, 2].max() == 0
    big = mining.crop_patches(flat, np.array([[100.0, 90.0]]), np.array([256.0]), 128)[0]
    assert big[0, 64, 64] > 150 and big[0, 10, 10] == 0
    assert big.shape == (3, 128, 128)


def test_grey_variance_of_the_patch_square():
    g = np.random.default_rng(2)
    img = g.integers(0, 255, (60, 80)).astype(np.uint8)
    var = mining.grey_variance(img, np.array([[20.5, 30.5], [40.0, 30.0]]), np.array([10.0, 11.0]))
    # the square [u - side/2, u + side/2] covers pixels 16..25 x 26..35 and 35..45 x 25..35
    expected = [img[26:36, 16:26].astype(float).var(), img[25:36, 35:46].astype(float).var()]
    np.testing.assert_allclose(var, expected)
    flat = np.full((20, 20), 7, np.uint8)
    assert mining.grey_variance(flat, np.array([[10.0, 10.0]]), np.array([6.0]))[0] == 0


def test_depth_buffer_keeps_the_nearest_surface_and_splats_points():
    uv = np.array([[10.0, 10.0], [10.0, 10.0], [30.0, 30.0]])
    z = np.array([10.0, 5.0, 1.0])
    zb = mining.depth_buffer(uv, z, (40, 40), fx=100.0, splat_m=0.1, max_splat_px=3)
    assert zb[10, 10] == pytest.approx(5.0)
    assert zb[10, 12] == pytest.approx(5.0) and np.isinf(zb[10, 13])      # 0.1 m at 5 m: 2 px
    assert zb[33, 33] == pytest.approx(1.0) and np.isinf(zb[34, 34])      # capped at 3 px
    occ = mining.is_occluded(np.array([5.0, 5.0]), np.array([5.2, 6.0]), 0.3, 0.0)
    np.testing.assert_array_equal(occ, [False, True])


def test_truth_visibility_tolerates_edges_not_occluders():
    dm = np.full((20, 20), 10.0, np.float32)
    dm[:, :10] = 5.0                                   # a surface 5 m in front on the left half
    dm[0, 19] = np.nan                                 # sky
    uv = np.array([[15.0, 5.0], [4.0, 5.0], [9.6, 5.0], [19.0, 0.0], [25.0, 5.0]])
    vis = mining.visible_in_depth_map(dm, uv, np.full(5, 10.0))
    np.testing.assert_array_equal(vis, [True, False, True, True, False])


def test_volumes_are_centred_gravity_aligned_and_sampled():
    from scipy.spatial import cKDTree

    g = np.random.default_rng(1)
    pts = np.concatenate([[[0.0, 0, 0]], g.uniform(-1.5, 1.5, (3000, 3))])
    R = mining.level_rotation(np.eye(4))                                   # submap frame = NED
    vols, n = mining.extract_volumes(pts, cKDTree(pts), np.array([0]), 1.0, 256, R, [(0, "v")])
    inside = int((np.linalg.norm(pts[1:], axis=1) <= 1.0).sum())
    assert n[0] == min(inside, 256) and inside > 256
    assert np.all(np.linalg.norm(vols[0], axis=1) <= 1.0 + 1e-6)
    # NED down (0, 0, 1) becomes ENU z = -1: z is up
    np.testing.assert_allclose(R @ [0, 0, 1.0], [0, 0, -1.0])
    np.testing.assert_allclose(R @ [1.0, 0, 0], [0, 1.0, 0])               # north -> y
    again, _ = mining.extract_volumes(pts, cKDTree(pts), np.array([0]), 1.0, 256, R, [(0, "v")])
    np.testing.assert_array_equal(vols, again)                             # seeded
    few, nf = mining.extract_volumes(pts, cKDTree(pts), np.array([0]), 1.0, 4096, R, [(0, "v")])
    assert nf[0] == inside and np.all(few[0, inside:] == 0)                # zero-padded at the end


def test_configurations():
    paper, authors = configs.get("mining", "paper"), configs.get("mining", "authors-code")
    assert (paper.match_radius_px, paper.min_views, paper.suppression_3d_m, paper.suppression_2d_px,
            paper.max_scale, paper.patch_side_px, paper.occlusion) == (3.0, 3, 4.0, 32.0, 4.0, 256.0, True)
    assert (authors.min_views, authors.suppression_2d_px, authors.max_scale,
            authors.test_match_radius_px, authors.test_min_patch_variance, authors.occlusion) == \
        (4, 38.0, 2.5, 10.0, 300.0, False)
    assert mining.MiningConfig.from_dict(authors.to_dict()) == authors
    assert paper.digest() != authors.digest()
    with pytest.raises(ConfigError):
        configs.get("mining", "nope")
    with pytest.raises(ConfigError):
        configs.get("mining", "paper", no_such_field=1)


# ========================================================================= against the truth
def test_mining_precision_against_truth(mined):
    on = sum(r.precision["occlusion_on"]["correct"] for _, _, r in mined)
    n_on = sum(r.precision["occlusion_on"]["pairs"] for _, _, r in mined)
    off = sum(r.precision["occlusion_off"]["correct"] for _, _, r in mined)
    n_off = sum(r.precision["occlusion_off"]["pairs"] for _, _, r in mined)
    occ_on = sum(r.precision["occlusion_on"]["occluded_in_truth"] for _, _, r in mined)
    occ_off = sum(r.precision["occlusion_off"]["occluded_in_truth"] for _, _, r in mined)
    assert n_on >= 300
    assert on / n_on >= 0.95
    assert off / n_off < on / n_on              # the occlusion test helps ...
    assert occ_on <= 0.25 * occ_off             # ... by removing most truly occluded observations
    # the stored per-pair truth agrees with the summary
    pairs = np.concatenate([r.pairs for _, _, r in mined])
    assert (pairs["correct"] == 1).sum() == on and (pairs["correct"] >= 0).all()


def test_every_kept_pair_obeys_the_rules(mined):
    cfg = mining.MiningConfig()
    for m, k, r in mined:
        if not len(r.pairs):
            continue
        run = m.robotcar_run()
        assert np.all(r.pairs["match_px"] <= 3.0)
        assert np.all(r.pairs["scale"] <= 4.0)
        fx = run.camera_model("mono_left").fx
        np.testing.assert_allclose(r.pairs["side"], mining.patch_sides(r.pairs["scale"], fx, cfg), rtol=1e-5)
        assert np.all(mining.patches_in_bounds(r.pairs["xy"], r.pairs["side"], (160, 160)))
        assert np.all(r.keypoints["num_views"] >= 3)
        assert np.all(r.keypoints["num_points"] >= 100)
        d = np.linalg.norm(r.keypoints["position"][:, None] - r.keypoints["position"][None], axis=2)
        assert np.all(d[np.triu_indices(len(d), 1)] > 4.0)
        for f in np.unique(r.pairs["frame"]):
            xy = r.pairs["xy"][r.pairs["frame"] == f]
            dd = np.linalg.norm(xy[:, None] - xy[None], axis=2)
            assert np.all(dd[np.triu_indices(len(dd), 1)] > 32.0 * fx / 400.0)
        assert len(np.unique(r.pairs[["keypoint", "frame"]])) == len(r.pairs)   # one pair per view
        assert r.patches.shape == (len(r.pairs), 3, 128, 128) and r.patches.dtype == np.uint8
        assert r.volumes.shape == (len(r.keypoints), 1024, 3) and r.volumes.dtype == np.float32
        # the candidates' status agrees with the output
        c = r.candidates
        assert (c["status"] == mining.STATUS.index("accepted")).sum() == len(r.pairs)


def test_patches_are_the_image_around_the_keypoint(mined):
    m, k, r = next((x for x in mined if len(x[2].pairs)))
    run = m.robotcar_run()
    p = r.pairs[0]
    img = run.image(("mono_left", "mono_right")[p["camera"]], int(p["timestamp"]))
    again = mining.crop_patches(img, p["xy"][None], np.array([p["side"]]), 128)
    np.testing.assert_array_equal(again[0], r.patches[0])


def test_keypoint_true_positions_match_the_map(mined):
    m, k, r = mined[0]
    sm = m.load_submap(k, ground=False)
    np.testing.assert_allclose(r.keypoints["position"], sm.points[r.keypoints["iss_index"]], atol=1e-5)
    np.testing.assert_allclose(r.keypoints["position_true"], sm.true_points[r.keypoints["iss_index"]],
                               atol=1e-5)
    np.testing.assert_array_equal(r.keypoints["label"], sm.labels[r.keypoints["iss_index"]])


def test_test_time_data(mined):
    for m, k, r in mined:
        t = r.test
        q, qk, gt = t["queries"], t["query_keypoints"], t["gt_pairs"]
        assert len(q) > 0 and q["num_keypoints"].sum() == len(qk)
        starts = np.concatenate([[0], np.cumsum(q["num_keypoints"])[:-1]])
        np.testing.assert_array_equal(q["first_keypoint"], starts)
        assert np.all(qk["scale"] <= 4.0)
        assert len(t["keypoints"]) >= len(r.keypoints)                     # no suppression at test time
        assert np.all(t["keypoints"]["num_points"] >= 100)
        if len(gt):
            assert gt["keypoint"].max() < len(qk) and gt["volume"].max() < len(t["keypoints"])
            assert np.all(gt["match_px"] <= 3.0)
            frames_per_volume = {}
            for g in gt:
                frames_per_volume.setdefault(int(g["volume"]), set()).add(int(qk["query"][g["keypoint"]]))
            assert min(len(v) for v in frames_per_volume.values()) >= 3
            assert (gt["correct"] == 1).mean() >= 0.9
        assert np.isfinite(q["T_submap_camera_true"]).all()


def test_test_database_uses_the_denser_test_iss_radius(world):
    run = world.train_runs[0]
    m = lm.load_map(world.path / "maps" / run)
    sparse = configs.get("mining", "paper", test_iss_non_max_radius=None)
    dense = configs.get("mining", "paper", test_iss_non_max_radius=0.15)
    assert mining.test_iss_config(sparse) == sparse.iss
    assert mining.test_iss_config(dense).non_max_radius == 0.15 and dense.iss.non_max_radius == 0.3
    pts = m.load_submap(0).points.astype(np.float64)
    a = mining.mine_submap(m, 0, sparse, test=True, show_progress=False)
    b = mining.mine_submap(m, 0, dense, test=True, show_progress=False)
    train_iss = len(K.iss_keypoints(pts, dense.iss))
    test_iss = len(K.iss_keypoints(pts, mining.test_iss_config(dense)))
    assert test_iss != train_iss
    # a test submap's database is detected with the test radius, a training submap's with the training one
    assert b.counts["iss_keypoints"] == test_iss and a.counts["iss_keypoints"] == train_iss
    assert mining.mine_submap(m, 0, dense, show_progress=False).counts["iss_keypoints"] == train_iss
    with pytest.raises(ConfigError):
        configs.get("mining", "paper", test_iss_non_max_radius=0.0)


def test_authors_code_configuration_rules(world):
    run = world.train_runs[1]
    m = lm.load_map(world.path / "maps" / run)
    r = mining.mine_submap(m, 0, configs.get("mining", "authors-code"), truth=world.truth(run))
    assert len(r.pairs) > 0
    assert np.all(r.pairs["scale"] <= 2.5) and np.all(r.keypoints["num_views"] >= 4)
    assert r.counts["projections_occluded"] == 0                          # no occlusion test
    assert "occlusion_on" in r.precision and "occlusion_off" in r.precision


def test_skips_a_submap_without_keypoints_and_a_frame_without_sift(world, monkeypatch):
    run = world.train_runs[0]
    m = lm.load_map(world.path / "maps" / run)
    monkeypatch.setattr(mining, "iss_keypoints", lambda pts, cfg=None: K.Keypoints3D(np.zeros((0, 3)),
                                                                                      np.zeros(0, np.int64)))
    with pytest.warns(MMNWarning, match="no ISS keypoints"):
        r = mining.mine_submap(m, 0, test=True)
    assert r.skipped and len(r.pairs) == 0 and r.counts["iss_keypoints"] == 0 and r.test is not None
    monkeypatch.undo()
    real = K.sift_keypoints
    calls = []

    def flaky(img, **kw):
        calls.append(1)
        return K.Keypoints2D.empty() if len(calls) == 1 else real(img, **kw)

    monkeypatch.setattr(mining, "sift_keypoints", flaky)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = mining.mine_submap(m, 0, truth=world.truth(run))
    assert r.counts["frames_without_sift"] == 1 and len(r.pairs) > 0
    assert any(issubclass(w.category, MMNWarning) and "no SIFT" in str(w.message) for w in caught)


def test_rejection_plot_draws_each_rules_share_on_a_linear_scale():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    counts = {"iss_keypoints": 1000, "iss_rejected_volume": 300, "sift_keypoints": 50_000,
              "sift_rejected_scale": 800, "sift_rejected_bounds": 20_000, "projections": 9000,
              "projections_outside_image": 1000, "projections_occluded": 2000, "projections_no_sift_3px": 3000,
              "tracks": 400, "tracks_rejected_views": 100, "tracks_rejected_suppression_3d": 30,
              "pairs": 990, "observations_rejected_suppression_2d": 10}
    ax = mining.plot_rejections(counts)
    shares = [p.get_width() for p in ax.patches if p.get_facecolor()[0] > 0.5 and p.get_facecolor()[1] < 0.5]
    assert shares == pytest.approx([300 / 1000, 800 / 50_000, 20_000 / 49_200, 2000 / 8000, 3000 / 6000,
                                    100 / 400, 30 / 300, 10 / 1000])
    assert ax.get_xscale() == "linear" and ax.get_xlim() == (0.0, 1.0)
    plt.close("all")
