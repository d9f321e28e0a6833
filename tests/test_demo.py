"""The end-to-end demo and `python -m mmn evaluate` on the mining fixture world (mmn.demo,
mmn.evaluation.evaluate): results.json's shape, the oracle against ground truth, the SIFT map,
and degenerate test data (an empty database, an image without keypoints) through the driver."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest
import torch

from mmn import dataset as D
from mmn import demo
from mmn import calibration, checkpoint as C, evaluation as E
from mmn import localize as L
from mmn import train as T
from mmn.errors import CheckpointError, ConfigError, MissingFileError, MMNWarning

from test_retrieval import demo_dataset, untrained_model

REQUIRED = ("success_rate", "median_t_m", "median_r_deg", "frames")
FAST = L.get_settings(iterations=3000)


@pytest.fixture(scope="session")
def info(tmp_path_factory):
    return demo_dataset(tmp_path_factory)


@pytest.fixture(scope="session")
def checkpoint(info, tmp_path_factory):
    """A tiny MatchNet trained for a few steps on the fixture dataset (seconds)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        out = tmp_path_factory.mktemp("tiny_run")
        cfg = T.TrainConfig(data=str(info.root), preset="tiny", out=str(out), batch_size=16, epochs=1,
                            max_steps=6, progress=False, checkpoint_every=0, val_every=0)
        res = T.train(cfg)
    finally:
        torch.set_num_threads(n)
    return res.last_checkpoint


@pytest.fixture(scope="session")
def demo_run(info, checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("demo_out")
    lines = []
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        # RANSAC budget cut for the test's speed (the defaults are tested in test_localize.py)
        results = demo.run_demo(dataset_dir=info.root, checkpoint=checkpoint, out=out, max_frames=16,
                                settings=FAST, show_progress=False, log=lines.append)
    finally:
        torch.set_num_threads(n)
    return out, results, "\n".join(lines)


def test_results_json_shape(demo_run):
    out, results, log = demo_run
    on_disk = json.loads((out / "results.json").read_text())
    assert set(on_disk["protocols"]) == {"honest", "paper", "oracle", "random", "prior", "sift_map",
                                         "cross_honest", "cross_random", "cross_prior"}
    frames = {s["frames"] for s in on_disk["protocols"].values()}
    assert len(frames) == 1                     # every protocol on the same frames
    n = frames.pop()
    assert 0 < n <= 16 and n == on_disk["info"]["frames_evaluated"]
    assert on_disk["info"]["frame_stride"] > 1 and on_disk["info"]["frames_total"] > n
    for name, s in on_disk["protocols"].items():
        for key in REQUIRED:
            assert key in s, (name, key)
        assert 0.0 <= s["success_rate"] <= 1.0
    for f in ("records.json", "table.md", "success_curves.png", "recall.png"):
        assert (out / f).stat().st_size > 0
    assert "honest" in log and "SIFT map" in log and "oracle" in log
    assert f"evaluating {n} of" in log
    # the demo's rows in another drive's map: its first estimator's only (--cross-estimators all adds the rest)
    assert on_disk["info"]["cross_estimators"] == ["vote"]
    assert not any(p.startswith("cross_") for p in on_disk["by_estimator"]["magsac"])
    records = json.loads((out / "records.json").read_text())
    assert on_disk["estimator"] == "vote" and set(on_disk["by_estimator"]) == set(demo.DEFAULT_ESTIMATORS)
    # six same-drive protocols per estimator, three cross ones for vote
    assert len(records) == 6 * n * len(demo.DEFAULT_ESTIMATORS) + 3 * n
    assert not list(out.glob(".*.tmp*"))        # nothing half-written
    # frames whose top-K candidates hold >= 4 correct matches, from the records
    honest = on_disk["protocols"]["honest"]
    reachable = sum(r["num_correct"] >= 4 for r in records if r["protocol"] == "honest"
                    and r["estimator"] == "vote")
    assert honest["frames_with_4_correct"] == reachable
    assert honest["frames_with_4_correct_rate"] == pytest.approx(reachable / n)
    assert f"honest candidates: {reachable} of {n} images" in log
    # each estimator took its own K: the settings' vote_k for vote, k for magsac
    ks = on_disk["info"]["k_by_estimator"]
    assert ks == {e: FAST.k_for(e) for e in demo.DEFAULT_ESTIMATORS} and ks["vote"] != ks["magsac"]
    for r in records:
        if r["protocol"] == "honest" and r["frame"]["num_volumes"] >= max(ks.values()):
            assert r["num_correspondences"] == r["frame"]["num_patches"] * ks[r["estimator"]]
    assert f"(vote, top-{ks['vote']})" in log and f"(magsac, top-{ks['magsac']})" in log
    # the vote estimator's priors are recorded: the rig's camera height, measured on mapping runs
    vote = on_disk["info"]["vote"]
    assert 0.5 < vote["camera_height_m"] < 3.0
    assert on_disk["info"]["traversal"] not in vote["camera_height_from"]
    # every row has its floor beside it: the priors alone, as an expectation over many draws
    for est in demo.DEFAULT_ESTIMATORS:
        prior = on_disk["by_estimator"][est]["prior"]
        assert prior["expected_over_draws"] and prior["frames"] == n
        shares = [r["gate_shares"] for r in records if r["protocol"] == "prior" and r["estimator"] == est]
        assert prior["success_rate"] == pytest.approx(np.mean([s[0] for s in shares]))
        rates = [g["success_rate"] for g in prior["gates"]]
        assert rates == sorted(rates, reverse=True)              # stricter gates, lower floor
    # the gravity-aware estimator's priors are worth more than the PnP estimators' (known submap only)
    assert on_disk["by_estimator"]["vote"]["prior"]["success_rate"] > \
        on_disk["by_estimator"]["magsac"]["prior"]["success_rate"]


def test_demo_mines_only_the_held_out_traversal(info, checkpoint, tmp_path, monkeypatch):
    """From a world folder the demo asks for the held-out traversal's data only (a checkpoint
    needs no training pairs); mmn.dataset's test covers what that build does."""
    asked = {}

    class Stop(Exception):
        pass

    def fake_ensure(world, **kwargs):
        asked.update(kwargs, world=world.path)
        raise Stop

    monkeypatch.setattr(D.build, "ensure_dataset", fake_ensure)   # what resolve_dataset calls
    with pytest.raises(Stop):
        demo.run_demo(world_dir=info.world_path, checkpoint=checkpoint, out=tmp_path, log=lambda *_: None)
    assert asked == {"held_out_only": True, "world": info.world_path}


def test_oracle_localises_against_ground_truth(demo_run, info):
    """Ground-truth pairs must localise: frames with enough of them succeed, precisely."""
    out, results, _ = demo_run
    all_records = [L.FrameRecord.from_dict(r) for r in json.loads((out / "records.json").read_text())]
    for estimator in demo.DEFAULT_ESTIMATORS:
        _check_oracle([r for r in all_records if r.estimator == estimator],
                      results["by_estimator"][estimator]["oracle"])


def _check_oracle(records, oracle_summary):
    oracle = [r for r in records if r.protocol == "oracle"]
    enough = [r for r in oracle if r.frame["num_gt_pairs"] >= 8]
    assert len(enough) >= 3
    assert np.mean([r.success() for r in enough]) >= 0.9
    assert np.median([r.t_m for r in enough if r.success()]) < 1.0
    few = [r for r in oracle if r.frame["num_gt_pairs"] < 4]
    assert all(r.failure == "too_few_correspondences" for r in few)
    assert oracle_summary["success_rate"] >= 0.5
    # the paper protocol only ever uses true pairs, so it never does better than the oracle
    paper = {r.frame["image_id"]: r for r in records if r.protocol == "paper"}
    for r in oracle:
        p = paper[r.frame["image_id"]]
        assert p.num_correspondences <= r.num_correspondences


def test_sift_map_baseline_is_built_from_the_mapping_traversals(info):
    from mmn.world import World

    world = World(info.world_path)
    q = next(D.load_test_queries(info.root, num_points=8, submaps=[
        (info.meta["world"]["test_run"], 0)]))
    # the idealised upper bound: mapping images at their true poses, the world's depth images
    smap = L.build_sift_map(world, q.run, q.submap, q.points3d, q.image_size, q.points3d_true,
                            config=L.SiftMapConfig(use_truth=True))
    assert q.run not in smap.runs and len(smap.runs) == len(world.runs) - 1
    assert smap.registered == "truth" and smap.views > 0 and len(smap) > 0
    assert smap.descriptors.shape == (len(smap), 128) and smap.keypoint.max() < len(q.points3d)
    # the default, what a user has: INS poses and a Lidar z-buffer, even when the truth is at hand
    ins = L.build_sift_map(world, q.run, q.submap, q.points3d, q.image_size, q.points3d_true)
    assert ins.registered == "ins" and len(ins) > 0
    qd = L.query_sift_descriptors(q)
    assert qd.shape == (len(q.keypoints), 128) and np.isfinite(qd).all(1).mean() > 0.9


def _degenerate_copy(info, tmp_path):
    """The fixture's test split with one submap emptied (no volumes) and one query without keypoints."""
    root = tmp_path / "degenerate"
    meta = json.loads((info.root / "dataset.json").read_text())
    meta["world"]["path"] = str(info.world_path)
    units = [e for e in meta["splits"]["test"] if e["run"] == meta["world"]["test_run"]][:2]
    meta["splits"]["test"] = units
    root.mkdir()
    (root / "dataset.json").write_text(json.dumps(meta))
    for e in units:
        shutil.copytree(info.root / e["dir"] / "test", root / e["dir"] / "test")
    empty = root / units[0]["dir"] / "test"
    for name in ("keypoints.npy", "volumes.npy", "gt_pairs.npy"):
        a = np.load(empty / name)
        np.save(empty / name, a[:0])
    t2 = root / units[1]["dir"] / "test"
    q = np.load(t2 / "queries.npy")
    qk = np.load(t2 / "query_keypoints.npy")
    gt = np.load(t2 / "gt_pairs.npy")
    a, n = int(q["first_keypoint"][0]), int(q["num_keypoints"][0])
    keep = np.r_[np.arange(a), np.arange(a + n, len(qk))]
    q["num_keypoints"][0] = 0
    q["first_keypoint"][1:] -= n
    gt = gt[(gt["keypoint"] < a) | (gt["keypoint"] >= a + n)]
    gt["keypoint"][gt["keypoint"] >= a + n] -= n
    np.save(t2 / "queries.npy", q)
    np.save(t2 / "query_keypoints.npy", qk[keep])
    np.save(t2 / "gt_pairs.npy", gt)
    return root, units


def test_empty_database_and_image_without_keypoints_through_the_driver(info, tmp_path):
    root, units = _degenerate_copy(info, tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MMNWarning)
        ev = E.evaluate(root, untrained_model(), frame_stride=12, estimators=("magsac", "epnp", "vote"),
                        settings=FAST, show_progress=False)
    assert ev.info["frames_evaluated"] > 0
    empty_db = [r for r in ev.records if r.frame["submap"] == units[0]["submap"]]
    assert empty_db and all(r.frame["num_volumes"] == 0 for r in empty_db)
    assert all(r.status in ("failed", "skipped") for r in empty_db)
    assert {r.failure for r in empty_db} <= {"too_few_correspondences", "skipped"}
    no_kp = [r for r in ev.records if r.frame["submap"] == units[1]["submap"] and r.frame["num_patches"] == 0]
    assert len(no_kp) == 3 * len(L.ALL_PROTOCOLS)
    assert all(r.status in ("failed", "skipped") for r in no_kp)
    json.dumps(ev.results(), allow_nan=False)


def test_evaluate_cli_writes_results(info, checkpoint, tmp_path, capsys):
    out = tmp_path / "ev"
    rc = E.main(["--dataset", str(info.root), "--checkpoint", str(checkpoint), "--protocols", "honest,oracle",
                 "--frame-stride", "24", "--k", "3", "--out", str(out), "--no-progress"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert set(res["protocols"]) == {"honest", "oracle"} and res["info"]["settings"]["k"] == 3
    assert "wrote" in capsys.readouterr().out
    with pytest.raises(MissingFileError):
        E.main([str(tmp_path / "nothing"), "--checkpoint", str(checkpoint)])


def test_calibrate_then_vote_through_the_cli(info, checkpoint, tmp_path, capsys):
    """python -m mmn calibrate fits on the mapping traversals only; evaluate's vote then uses it."""
    from mmn import pose_voting as V

    lik_file = tmp_path / "lik.json"
    assert calibration.main(["--dataset", str(info.root), "--checkpoint", str(checkpoint), "--frame-stride", "4",
                   "--out", str(lik_file), "--no-progress"]) == 0
    lik = V.MatchLikelihood.load(lik_file)
    test_run = info.meta["world"]["test_run"]
    assert lik.pairs >= 50 and all(run != test_run for run, _ in lik.source["submaps"])
    # found beside a checkpoint, ignored (with a warning) for other weights
    ck = tmp_path / "c.pt"
    shutil.copy(checkpoint, ck)
    shutil.copy(lik_file, V.likelihood_path(ck))
    model, _ = C.load_checkpoint(ck)
    assert V.checkpoint_likelihood(ck, model).log_lr == lik.log_lr
    with pytest.warns(MMNWarning, match="fitted for weights"):
        assert V.checkpoint_likelihood(ck, untrained_model()) is None
    assert V.checkpoint_likelihood(tmp_path / "none.pt") is None
    with pytest.raises(ConfigError):
        calibration.fit_match_likelihood(untrained_model(), info.root, traversal=test_run)
    out = tmp_path / "ev"
    assert E.main([str(info.root), "--checkpoint", str(checkpoint), "--protocols", "honest,random,oracle",
                   "--estimator", "vote", "--likelihood", str(lik_file), "--frame-stride", "24",
                   "--out", str(out), "--no-progress"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["estimator"] == "vote" and res["info"]["vote"]["likelihood"]["traversal"] == "mapping"
    recs = json.loads((out / "records.json").read_text())
    assert {r["estimator"] for r in recs} == {"vote"}
    assert all(r["failure"] != "no_prior" for r in recs)


def test_demo_needs_a_checkpoint(tmp_path, monkeypatch):
    monkeypatch.setattr(C, "default_checkpoint", lambda: None, raising=False)
    with pytest.raises(CheckpointError):
        C.resolve_checkpoint(None)
    with pytest.raises(MissingFileError):
        C.resolve_checkpoint(tmp_path / "missing.pt")
    assert E.choose_stride(100, 120) == 1 and E.choose_stride(792, 120) == 7
    assert demo.default_out("small-seed3").as_posix() == "runs/demo-small-seed3"


def test_honest_outputs_do_not_depend_on_ground_truth(info, checkpoint, tmp_path, monkeypatch):
    """The leak test: through the real evaluation path, removing the ground-truth pairs and
    perturbing the true pose, the true 3D points and the classes leaves every honest, random and
    prior output bit-identical (the reference pose, the INS one, stays: it is the query's own data)."""
    import dataclasses

    from mmn import retrieval

    model, _ = C.load_checkpoint(checkpoint)
    real_loader = retrieval.load_test_queries

    def without_truth(*args, **kwargs):
        g = np.random.default_rng(5)
        for q in real_loader(*args, **kwargs):
            T_wrong = q.T_submap_camera_true.copy()
            T_wrong[:3, 3] += g.normal(scale=20.0, size=3)
            yield dataclasses.replace(
                q, gt_pairs=np.zeros((0, 2), np.int64), gt_correct=np.zeros(0, bool),
                T_submap_camera_true=T_wrong, labels3d=np.zeros_like(q.labels3d),
                points3d_true=q.points3d_true + g.normal(scale=1.0, size=q.points3d_true.shape))

    def run():
        return E.evaluate(info.root, model, protocols=("honest", "random", "prior"),
                          estimators=("vote", "magsac"), settings=FAST, frame_stride=8,
                          cache_dir=tmp_path / "cache", show_progress=False).records

    with_truth = run()
    monkeypatch.setattr(retrieval, "load_test_queries", without_truth)
    blind = run()
    assert len(with_truth) == len(blind) > 0
    ground_truth_fields = {"num_correct", "num_correct_inliers", "time_s"}   # diagnostics, timing
    def honest_part(rec):
        d = {k: v for k, v in rec.to_dict().items() if k not in ground_truth_fields}
        d["frame"] = {k: v for k, v in d["frame"].items() if k != "num_gt_pairs"}
        return d

    for a, b in zip(with_truth, blind):
        assert honest_part(a) == honest_part(b), (a.protocol, a.estimator, a.frame)
    assert any(r.num_correct for r in with_truth) and not any(r.num_correct for r in blind)


def test_cross_traversal_localises_in_another_drives_map(info, checkpoint):
    """The held-out queries in a mapping traversal's map: the submap chosen by a noisy position
    prior, the reference pose consistent with that map's points, no ground truth used."""
    from mmn.geometry import invert_se3
    from mmn.lidar_map import load_map
    from mmn.robotcar import G_CAMERA_IMAGE

    model, _ = C.load_checkpoint(checkpoint)
    world_runs = info.meta["world"]["runs"]
    test_run = info.meta["world"]["test_run"]
    map_run = [r for r in world_runs if r != test_run][0]
    cross = L.CrossTraversal(info.world_path, L.CrossTraversalConfig(position_sigma_m=5.0), map_run,
                             info.config, model.config.num_points, lambda v: np.zeros((len(v), 8), np.float32))
    queries = list(D.load_test_queries(info.root, num_points=model.config.num_points,
                                       submaps=[(test_run, 0), (test_run, 1)]))
    qmap = load_map(info.world_path / "maps" / test_run)
    checked = 0
    for q in queries[::6]:
        entry = qmap.submaps[q.submap]
        T_ned_ins = np.asarray(entry["origin"]) @ q.T_submap_camera
        T_ned_true = np.asarray(entry["origin_true"]) @ q.T_submap_camera_true
        prior = L.position_prior(T_ned_ins, 5.0, 0, q.image_id)
        submap, track_m = L.choose_submap(prior, cross.map.tracks)
        assert track_m < 30.0                                   # the map drive passed near the prior
        db = cross.map.database(submap)
        rt, reference = L.retarget_query(q, db, T_ned_ins, T_ned_true)
        assert reference == "truth" and len(rt.gt_pairs) == 0 and not np.isfinite(rt.points3d_true).any()
        # the query's true pairs, moved into the map drive's submap, land on that map's points
        # and project onto their keypoints through the reference pose
        gt = np.asarray(q.gt_pairs, np.int64).reshape(-1, 2)
        if not len(gt) or not len(db.points3d):
            continue
        X_ned = q.points3d_true[gt[:, 1]] @ np.asarray(entry["origin_true"])[:3, :3].T + \
            np.asarray(entry["origin_true"])[:3, 3]
        T_map_ned = invert_se3(np.asarray(db.origin_true))
        X_map = X_ned @ T_map_ned[:3, :3].T + T_map_ned[:3, 3]
        d = np.linalg.norm(X_map[:, None] - db.points3d[None], axis=2).min(1)
        near = d < 0.15
        if near.sum() < 3:
            continue
        T_image_map = invert_se3(rt.T_submap_camera @ G_CAMERA_IMAGE)
        p = X_map[near] @ T_image_map[:3, :3].T + T_image_map[:3, 3]
        uv = p[:, :2] / p[:, 2:3] * [q.K[0, 0], q.K[1, 1]] + [q.K[0, 2], q.K[1, 2]]
        assert np.median(np.linalg.norm(uv - q.keypoints[gt[near, 0], :2], axis=1)) < 3.0
        checked += 1
    assert checked >= 2
    # through the evaluation: the cross rows on the same frames, with their floor
    ev = E.evaluate(info.root, model, protocols=("honest", "prior"), estimators=("vote",), settings=FAST,
                    frame_stride=16, show_progress=False, cross_traversal=L.CrossTraversalConfig())
    s = ev.summaries("vote")
    assert set(L.CROSS_PROTOCOLS) <= set(s) and s["cross_honest"]["frames"] == s["honest"]["frames"]
    assert s["cross_prior"]["expected_over_draws"]
    recs = ev.select("cross_honest", "vote")
    assert all(r.frame["map_run"] == map_run and not r.num_correct for r in recs)   # no pairs: no truth
    assert ev.info["cross_traversal"]["map_run"] == map_run and "cross rows" in ev.assumptions("vote")
    with pytest.raises(ConfigError):
        E.evaluate(info.root, model, traversal="all", estimators=("vote",), frame_stride=64, show_progress=False,
                   cross_traversal=L.CrossTraversalConfig(map_run=map_run))


def test_sift_map_likelihood_is_fitted_on_the_validation_slice_and_verifies_its_poses(info, checkpoint, tmp_path):
    """python -m mmn calibrate --sift-map: the SIFT map baseline gets a likelihood of its own, fitted
    like the learned descriptor's on the mapping traversals' test submaps with SIFT maps from the
    other mapping traversals only; the vote estimator then verifies the SIFT map's poses with it."""
    from mmn import pose_voting as V
    from mmn.localize import sift_map as S

    out = tmp_path / "sift.likelihood.json"
    assert calibration.main(["--sift-map", "--dataset", str(info.root), "--frame-stride", "2", "--out", str(out),
                             "--no-progress"]) == 0
    lik = V.MatchLikelihood.load(out)
    test_run = info.meta["world"]["test_run"]
    src = lik.source
    assert src["descriptor"] == "sift_map" and src["traversal"] == "mapping"
    assert test_run not in src["mapping_runs"] and all(run != test_run for run, _ in src["submaps"])
    assert src["sift_map"] == L.SiftMapConfig().to_dict() and src["command"].startswith("python -m mmn calibrate")
    # real SIFT descriptors of true pairs rank near the top: a likelihood that tells matches apart
    assert lik.pairs >= 50 and lik.log_lr[0] > 1.0 > 0.0 > lik.log_lr[-1]
    # found in the dataset's folder before the shipped one; one fitted for other SIFT maps is skipped
    shutil.copy(out, info.root / S.SIFT_LIKELIHOOD_NAME)
    try:
        assert S.find_sift_map_likelihood(info.root).log_lr == lik.log_lr
        with pytest.warns(MMNWarning, match="fitted for SIFT maps"):
            other = S.find_sift_map_likelihood(info.root, L.SiftMapConfig(max_views_per_run=3))
        assert other is None
        ev = E.evaluate(info.root, C.load_checkpoint(checkpoint)[0], protocols=("sift_map",),
                        estimators=("vote",), settings=FAST, frame_stride=16, show_progress=False)
    finally:
        (info.root / S.SIFT_LIKELIHOOD_NAME).unlink()
    assert ev.info["vote"]["sift_map_likelihood"]["descriptor"] == "sift_map"
    assert "sift_map)" in ev.info["vote"]["verification"].split(";")[0]
    # quantiles: pairs without a descriptor sit at the chance tail, described ones rank among themselves
    d = np.array([[1.0, np.inf, 3.0, np.inf], [np.inf, np.inf, np.inf, np.inf]])
    q = S.sift_map_quantiles(d)
    assert q[0, 0] < q[0, 2] < 1.0 and (q[0, [1, 3]] == 1.0).all() and (q[1] == 1.0).all()
    with pytest.raises(ConfigError):
        calibration._validation_units(info.root, info, test_run)


def test_worker_processes_give_the_same_records(info, checkpoint):
    """The frames localised in two worker processes give the records of the inline loop."""
    model, _ = C.load_checkpoint(checkpoint)

    def run(workers):
        ev = E.evaluate(info.root, model, protocols=("honest", "random", "prior", "sift_map"),
                        estimators=("vote", "magsac"), settings=FAST, frame_stride=32, show_progress=False,
                        cross_traversal=L.CrossTraversalConfig(), workers=workers)
        assert ev.info["workers"] == min(workers, len(ev.info["submaps"]))
        return [{k: v for k, v in r.to_dict().items() if k != "time_s"} for r in ev.records]

    inline, pooled = run(1), run(2)
    assert len(inline) == len(pooled) > 0 and inline == pooled
    with pytest.raises(ConfigError):
        E.resolve_workers(0, 3)
    # the cross rows for some estimators only: the same records for those, none for the others
    ev = E.evaluate(info.root, model, protocols=("honest", "random", "prior", "sift_map"),
                    estimators=("vote", "magsac"), settings=FAST, frame_stride=32, show_progress=False,
                    cross_traversal=L.CrossTraversalConfig(estimators=("vote",)), workers=1)
    vote_only = [{k: v for k, v in r.to_dict().items() if k != "time_s"} for r in ev.records]
    assert "cross_honest" in ev.summaries("vote") and "cross_honest" not in ev.summaries("magsac")
    assert "other drive" not in ev.table("magsac", markdown=False)
    assert vote_only == [r for r in inline if not (r["protocol"].startswith("cross_") and r["estimator"] == "magsac")]
    with pytest.raises(ConfigError):
        E.evaluate(info.root, model, estimators=("magsac",), frame_stride=64, show_progress=False,
                   cross_traversal=L.CrossTraversalConfig(estimators=("vote",)))


def test_paper_exact_runs_the_authors_evaluation_on_an_authors_code_dataset(info, checkpoint, tmp_path, capsys):
    """--paper-exact: refused on a dataset with the paper's 3 px ground truth; on one mined with
    the authors' code's values it runs EPnP on the oracle-filtered pairs and reports the
    Euler-norm gate over the evaluated frames, with the honest and floor rows under the same gate."""
    with pytest.raises(ConfigError, match="authors-code"):
        E.main(["--dataset", str(info.root), "--checkpoint", str(checkpoint), "--paper-exact", "--no-progress"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MMNWarning)
        authors = D.build_dataset(info.world_path, tmp_path / "authors", conf="authors-code", held_out_only=True,
                                  show_progress=False).path
    out = tmp_path / "ev"
    assert E.main(["--dataset", str(authors), "--checkpoint", str(checkpoint), "--paper-exact",
                   "--frame-stride", "16", "--out", str(out), "--no-progress"]) == 0
    res = json.loads((out / "results.json").read_text())
    pe = res["paper_exact"]
    assert res["estimator"] == "epnp" and res["info"]["settings"]["k"] == 5
    assert set(res["protocols"]) == set(E.PAPER_EXACT_PROTOCOLS)
    paper = res["protocols"]["paper"]
    assert pe["evaluated"] == paper["evaluated"] <= pe["frames"] == paper["frames"]
    assert pe["successes"] == paper["successes_authors"]
    if pe["evaluated"]:
        assert pe["success_rate_evaluated"] == pytest.approx(pe["successes"] / pe["evaluated"])
    assert pe["success_rate"] == pytest.approx(pe["successes"] / pe["frames"])
    assert set(pe["beside"]) == {"honest", "oracle", "random", "prior at (10 m, 45 deg)"}
    recs = [r for r in json.loads((out / "records.json").read_text()) if r["protocol"] == "paper"]
    gate = [r["t_m"] is not None and r["t_m"] <= 10.0 and r["r_euler_rad"] <= 0.8 for r in recs]
    assert sum(gate) == pe["successes"]
    assert "paper-exact" in capsys.readouterr().out


def test_cross_estimators_argument():
    """--cross-estimators: 'first' (the demo's default), 'all' (evaluate's) or a list."""
    def config(argv, estimators, parser=demo.build_parser):
        return E.cross_traversal_config(parser().parse_args(argv), estimators)
    assert config([], ("vote", "magsac")).estimators == ("vote",)
    assert config([], ("magsac",)).estimators == ("magsac",)
    assert config(["--cross-estimators", "all"], ("vote", "magsac")).estimators is None
    assert config(["--cross-estimators", "magsac, vote"], ("vote",)).estimators == ("magsac", "vote")
    assert config(["--no-cross-traversal"], ("vote",)) is None
    assert config(["--cross-traversal"], ("vote", "magsac"), E.build_parser).estimators is None
    assert config([], ("vote",), E.build_parser) is None


def test_evaluate_options_become_the_localisation_settings():
    """Every localisation option of ``evaluate`` reaches its LocalizationSettings; bad ones are refused."""
    def settings(*argv):
        return E.settings_from_args(E.build_parser().parse_args(list(argv)))
    assert settings() == L.get_settings("kit")
    s = settings("--vote-peaks", "100", "--ratio", "0.8", "--mutual-k", "1", "--sampler", "uniform",
                 "--vote-coarse-factor", "4")
    assert (s.vote_peaks, s.ratio, s.mutual_k, s.sampler, s.vote_coarse_factor, s.vote_k) == \
        (100, 0.8, 1, "uniform", 4.0, 15)
    assert s.estimator_options("vote", np.eye(3))["peaks"] == 100
    assert s.estimator_options("magsac", np.eye(3))["sampler"] == "uniform"
    assert settings("--localization-preset", "paper").sampler == "uniform"
    for bad in (("--ratio", "1.5"), ("--mutual-k", "0"), ("--vote-peaks", "0")):
        with pytest.raises(ConfigError):
            settings(*bad)
