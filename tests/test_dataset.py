"""The 2D-3D patch dataset: schema, splits, streaming, determinism, resuming, bad input, loaders."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from mmn import classes, dataset as D, mining
from mmn import lidar_map as lm
from mmn.errors import ConfigError, DataFormatError, MMNWarning
from mmn.pointcloud import read_cloud, write_cloud
from mmn.robotcar import RobotCarRun, write_raw_image

from test_mining import fixture_world


@pytest.fixture(scope="session")
def world(tmp_path_factory):
    return fixture_world(tmp_path_factory)


@pytest.fixture(scope="session")
def built(world, tmp_path_factory):
    out = tmp_path_factory.getbasetemp() / "mining_dataset"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MMNWarning)
        res = D.build_dataset(world.path, out, workers=2, show_progress=False)
    return res


@pytest.fixture(scope="session")
def info(built):
    return D.DatasetInfo(built.path)


def _digest(root: Path) -> dict[str, str]:
    """sha1 of every data file (not the report with its timings, nor the world's relative path)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name not in ("report.json", "building.json") and "cache" not in p.parts:
            data = p.read_bytes()
            if p.name == "dataset.json":
                meta = json.loads(data)
                meta["world"].pop("path")
                data = json.dumps(meta, sort_keys=True).encode()
            out[str(p.relative_to(root))] = hashlib.sha1(data).hexdigest()
    return out


# =================================================================================== splits
def test_assign_splits_rule():
    s = D.assign_splits({"a": 5, "b": 5, "t": 5}, "t")
    assert [s[("t", k)] for k in range(5)] == ["test"] * 5
    assert s[("a", 4)] == s[("b", 4)] == "test"                   # the last 10 % (>= 1) of the others
    assert sum(v == "val" for v in s.values()) == 1 and s[("a", 3)] == "val"
    assert sum(v == "train" for v in s.values()) == 7
    s = D.assign_splits({"a": 30, "b": 30, "t": 4}, "t")
    assert sum(s[("a", k)] == "test" for k in range(30)) == 3
    assert sum(v == "val" for v in s.values()) == 5                # 10 % of 54, alternating runs
    assert {s[("a", 26)], s[("b", 26)], s[("a", 25)], s[("b", 25)]} == {"val"}
    # too little data for a validation split: none, training keeps what is left
    s = D.assign_splits({"a": 2, "t": 1}, "t")
    assert s == {("a", 0): "train", ("a", 1): "test", ("t", 0): "test"}
    with pytest.raises(ConfigError):
        D.assign_splits({"a": 2}, "t")


def test_splits_are_disjoint_and_hold_the_test_run(info, world):
    seen = {}
    for split in ("train", "val", "test"):
        for e in info.units(split):
            key = (e["run"], e["submap"])
            assert key not in seen, f"{key} in {seen.get(key)} and {split}"
            seen[key] = split
    assert all(seen[(world.test_run, k)] == "test" for k in range(3))
    for run in world.train_runs:
        assert seen[(run, 2)] == "test"                              # its last submap
    assert len(seen) == 9
    assert info.meta["counts"]["train"]["pairs"] > 0 and info.meta["counts"]["val"]["pairs"] > 0


# =================================================================================== schema
def test_schema_and_files(info, built):
    meta = info.meta
    assert meta["format"] == D.FORMAT and meta["conf"] == "paper"
    assert meta["patch_size"] == 128 and meta["volume_points"] == 1024
    assert meta["cameras"] == ["mono_left", "mono_right"]
    for split in ("train", "val", "test"):
        for e in info.units(split):
            u = info.root / e["dir"]
            pairs = np.load(u / "pairs.npy", allow_pickle=False)
            kps = np.load(u / "keypoints.npy", allow_pickle=False)
            patches = np.load(u / "patches.npy", mmap_mode="r")
            vols = np.load(u / "volumes.npy", mmap_mode="r")
            assert pairs.dtype == mining.PAIR_DTYPE and kps.dtype == mining.KEYPOINT_DTYPE
            assert patches.shape == (len(pairs), 3, 128, 128) and patches.dtype == np.uint8
            assert vols.shape == (len(kps), 1024, 3) and vols.dtype == np.float32
            assert len(pairs) == e["pairs"] and len(kps) == e["volumes"]
            if len(pairs):
                assert pairs["keypoint"].max() < len(kps)
                assert set(np.unique(kps["label"])) <= set(range(len(classes.NAMES)))
            n = kps["num_points"]
            for m in range(len(kps)):                                 # zero padding after the real points
                assert np.all(vols[m, n[m]:] == 0) and np.any(vols[m, :n[m]] != 0)
            if split == "test":
                for name in D.TEST_FILES:
                    assert (u / "test" / name).exists()
    csv = (info.root / "train_pairs.csv").read_text().splitlines()
    assert len(csv) == info.meta["counts"]["train"]["pairs"] + 1
    rep = built.report
    assert rep["counts"] == meta["counts"]
    assert rep["precision"]["occlusion_on"]["precision"] >= 0.95
    assert rep["precision"]["occlusion_off"]["precision"] < rep["precision"]["occlusion_on"]["precision"]
    assert rep["rejections"]["pairs"] == sum(meta["counts"][s]["pairs"] for s in ("train", "val", "test"))
    assert sum(sum(v.values()) for v in rep["per_class"].values()) == rep["rejections"]["pairs"]
    assert rep["rejections"]["iss_rejected_volume"] > 0              # volumes under 100 points counted
    table = built.table()
    assert "mining precision" in table and "window" in table


# ================================================================================ streaming
def test_loaders_stream_from_memory_maps(info):
    ds = D.TripletDataset(info.root, split="train")
    ds[0]
    assert isinstance(ds._patches[0], np.memmap) and isinstance(ds._volumes[0], np.memmap)
    # pickling (DataLoader workers) drops the open maps
    import pickle

    clone = pickle.loads(pickle.dumps(ds))
    assert clone._patches._open == {}
    torch.testing.assert_close(clone[3]["anchor"], ds[3]["anchor"])


# ======================================================================= determinism, resuming
def test_resume_mines_only_missing_submaps_and_reproduces_them(built, world, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(built.path, out)
    before = _digest(out)
    victims = [out / "submaps" / world.train_runs[0] / "000", out / "submaps" / world.test_run / "001"]
    (victims[0] / "stats.json").unlink()                       # interrupted before its marker
    shutil.rmtree(victims[1])                                  # never started
    res = D.build_dataset(world.path, out, workers=1, show_progress=False)
    assert res.report["timing"]["mined_submaps"] == 2 and res.report["timing"]["reused_submaps"] == 7
    assert _digest(out) == before                              # bit-identical: deterministic
    # a finished dataset is reused as it is; another configuration is refused without --overwrite
    res = D.build_dataset(world.path, out, workers=1, show_progress=False)
    assert res.report["timing"]["mined_submaps"] == 0
    with pytest.raises(ConfigError):
        D.build_dataset(world.path, out, conf="authors-code", workers=1, show_progress=False)


def test_held_out_only_build_and_finishing_it(built, world, tmp_path):
    """``held_out_only`` mines just the held-out traversal (what the demo needs), refuses to serve
    train/val, and a later full build mines the rest into the same files as a full build."""
    out = tmp_path / "held_out"
    res = D.build_dataset(world.path, out, workers=1, show_progress=False, held_out_only=True)
    full = D.DatasetInfo(built.path)
    expected = [(e["run"], e["submap"]) for e in full.units("test") if e["run"] == world.test_run]
    assert res.report["timing"]["mined_submaps"] == len(expected) > 0
    assert "partial: held-out traversal only" in res.table()
    info = D.DatasetInfo(out)
    assert info.partial and info.meta["partial"]["mined_runs"] == [world.test_run]
    assert [(e["run"], e["submap"]) for e in info.units("test")] == expected
    for split in ("train", "val"):
        with pytest.raises(DataFormatError, match="evaluation only") as err:
            info.units(split)
        assert "dataset.json" in str(err.value)
    mined = _digest(out)
    reference = _digest(built.path)
    for name in (k for k in mined if k.startswith("submaps/")):
        assert mined[name] == reference[name]                  # the same bytes as a full build
    # ensure_dataset: held-out-only is satisfied as it is; a full request finishes the dataset
    stamp = (out / "dataset.json").stat().st_mtime_ns
    assert D.ensure_dataset(world.path, out=out, workers=1, held_out_only=True).partial
    assert (out / "dataset.json").stat().st_mtime_ns == stamp
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MMNWarning)
        done = D.ensure_dataset(world.path, out=out, workers=1)
    assert not done.partial and done.units("train")
    assert _digest(out) == reference


def test_same_seed_same_files(world, tmp_path):
    m = lm.load_map(world.path / "maps" / world.train_runs[1])
    a = mining.mine_submap(m, 1, truth=world.truth(world.train_runs[1]), test=True)
    b = mining.mine_submap(m, 1, truth=world.truth(world.train_runs[1]), test=True)
    D.write_unit(tmp_path / "a", a, "x", "test")
    D.write_unit(tmp_path / "b", b, "x", "test")
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")


# ================================================================================ bad input
def _linked_world(world, dest: Path) -> Path:
    """A world whose files are links to ``world``'s, with a real copy of its maps (to corrupt)."""
    dest.mkdir()
    for p in world.path.iterdir():
        if p.name in ("maps", "dataset") or p.name.startswith("dataset"):
            continue
        if p.is_dir() and p.name in world.runs:
            (dest / p.name).mkdir()
            for q in p.iterdir():
                os.symlink(q, dest / p.name / q.name)
        elif p.is_dir():
            os.symlink(p, dest / p.name)
        else:
            shutil.copy(p, dest / p.name)
    shutil.copytree(world.path / "maps", dest / "maps")
    return dest


def test_bad_input_is_skipped_and_counted(world, built, tmp_path):
    bad = _linked_world(world, tmp_path / "bad")
    run0, run1 = world.train_runs
    # a submap whose points are a flat patch: no ISS keypoint
    f = bad / "maps" / run1 / "submap_001.pcd"
    cloud = read_cloud(f)
    g = np.random.default_rng(0)
    n = 2000
    write_cloud(f, {"x": g.uniform(0, 5, n).astype(np.float32), "y": g.uniform(0, 5, n).astype(np.float32),
                    "z": np.zeros(n, np.float32), **{k: v[:n] for k, v in cloud.items() if k not in "xyz"}})
    # a frame without SIFT keypoints: a uniform image
    cam_dir = bad / run0 / "mono_left"
    os.unlink(cam_dir)
    shutil.copytree(world.path / run0 / "mono_left", cam_dir)
    ts = lm.load_map(world.path / "maps" / run0).submaps[0]["cameras"]["mono_left"][5]
    write_raw_image(cam_dir / f"{ts}.png", np.full((160, 160, 3), 90, np.uint8))
    # a missing map is built
    shutil.rmtree(bad / "maps" / world.test_run)
    # reuse the good units of the built dataset: only the two damaged submaps are mined again
    out = tmp_path / "out"
    shutil.copytree(built.path, out)
    shutil.rmtree(out / "submaps" / run1 / "001")
    shutil.rmtree(out / "submaps" / run0 / "000")
    with pytest.warns(MMNWarning) as rec:
        res = D.build_dataset(bad, out, workers=2, show_progress=False)
    assert res.report["timing"]["mined_submaps"] == 2
    assert (bad / "maps" / world.test_run / "index.json").exists()
    msgs = [str(r.message) for r in rec]
    assert any("no ISS keypoints" in m for m in msgs) and any("no SIFT" in m for m in msgs)
    assert {"run": run1, "submap": 1, "why": "no ISS keypoints"} in res.report["skipped_submaps"]
    assert res.report["rejections"]["frames_without_sift"] >= 1
    info = D.DatasetInfo(res.path)
    assert next(e for e in info.units("val") + info.units("train") + info.units("test")
                if (e["run"], e["submap"]) == (run1, 1))["pairs"] == 0
    ds = D.TripletDataset(res.path)
    assert len(ds) > 0


def test_corrupt_files_are_clear_errors(world, built, tmp_path):
    bad = _linked_world(world, tmp_path / "corrupt")
    f = bad / "maps" / world.train_runs[0] / "submap_000.pcd"          # the first unit mined
    f.write_bytes(f.read_bytes()[:5000])
    with pytest.raises(DataFormatError, match="submap_000.pcd"):
        D.build_dataset(bad, tmp_path / "out", workers=1, show_progress=False)
    # a truncated shard of a built dataset
    out = tmp_path / "ds"
    shutil.copytree(built.path, out)
    e = D.DatasetInfo(out).units("train")[0]
    p = out / e["dir"] / "patches.npy"
    p.write_bytes(p.read_bytes()[:1000])
    ds = D.TripletDataset(out)
    with pytest.raises(DataFormatError, match="patches.npy"):
        ds[0]
    (out / "dataset.json").write_text("{not json")
    with pytest.raises(DataFormatError, match="dataset.json"):
        D.DatasetInfo(out)


# ============================================================================ torch interface
def test_triplet_dataset_items(info):
    ds = D.TripletDataset(info.root, split="train", num_points=1024, seed=0)
    assert len(ds) == info.meta["counts"]["train"]["pairs"]
    item = ds[0]
    assert item["anchor"].dtype == torch.uint8 and item["anchor"].shape == (3, 128, 128)
    for k in ("positive", "negative"):
        assert item[k].dtype == torch.float32 and item[k].shape == (1024, 3)
    assert isinstance(item["volume_id"], int) and isinstance(item["neg_volume_id"], int)
    assert item["volume_id"] == int(ds.pair_volume[0])
    # the anchor is the stored patch; the positive is its volume, centred, within 1 m
    unit = info.root / ds.units[int(ds.pair_unit[0])]["dir"]
    np.testing.assert_array_equal(item["anchor"].numpy(), np.load(unit / "patches.npy")[ds.pair_row[0]])
    n = int(ds.volumes_table.num_points[item["volume_id"]])
    assert torch.all(item["positive"][:n].norm(dim=1) <= 1.0 + 1e-5)
    # loads with a DataLoader (workers re-open their memory maps)
    loader = torch.utils.data.DataLoader(ds, batch_size=8, num_workers=0)
    batch = next(iter(loader))
    assert batch["anchor"].shape == (8, 3, 128, 128) and batch["positive"].shape == (8, 1024, 3)


def test_negatives_are_deterministic_per_epoch(info):
    ds = D.TripletDataset(info.root, seed=5)
    e0 = [ds.negative(i) for i in range(len(ds))]
    assert e0 == [D.TripletDataset(info.root, seed=5).negative(i) for i in range(len(ds))]
    ds.set_epoch(1)
    assert [ds.negative(i) for i in range(len(ds))] != e0


def test_authors_negative_rule(info):
    ds = D.TripletDataset(info.root, negatives="authors")
    t = ds.volumes_table
    for epoch in range(3):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            v, n, cam = int(ds.pair_volume[i]), ds.negative(i), int(ds.pair_camera[i])
            if not len(ds.negative_candidates(i)):
                continue
            assert t.run[n] == t.run[v]                                        # same traversal
            assert abs(t.submap[n] - t.submap[v]) >= 2 or (t.cameras[n] & ~(1 << cam)) != 0


def test_false_negative_exclusion(info):
    plain = D.TripletDataset(info.root, negatives="any")
    ex = D.TripletDataset(info.root, negatives="any", exclude_false_negatives=True)
    t = ex.volumes_table
    for i in range(len(ex)):
        v = int(ex.pair_volume[i])
        assert plain.negative(i) != v                                           # "the rest"
        n = ex.negative(i)
        assert n != v and np.linalg.norm(t.position[n] - t.position[v]) > ex.false_negative_radius_m
    # the authors' rule can draw the positive's own point seen by the other camera; exclusion stops it
    authors = D.TripletDataset(info.root, negatives="authors", exclude_false_negatives=True)
    both = np.flatnonzero(t.cameras[authors.pair_volume] == 3)
    for i in both:
        assert int(authors.pair_volume[i]) in authors.negative_candidates(i)
        assert authors.negative(i) != int(authors.pair_volume[i])


def test_fewer_points_are_a_seeded_subset(info):
    ds = D.TripletDataset(info.root, num_points=64, seed=0)
    full = D.TripletDataset(info.root, num_points=1024, seed=0)
    v = int(np.argmax(ds.volumes_table.num_points))
    few, allp = ds.volume(v), full.volume(v)
    assert few.shape == (64, 3)
    n = int(ds.volumes_table.num_points[v])
    stored = {tuple(p) for p in allp[:n].tolist()}
    assert all(tuple(p) in stored for p in few.tolist())                     # real points only
    np.testing.assert_array_equal(few, D.TripletDataset(info.root, num_points=64, seed=0).volume(v))
    assert not np.array_equal(few, D.TripletDataset(info.root, num_points=64, seed=1).volume(v))
    padded = D.TripletDataset(info.root, num_points=2048).volume(v)
    assert padded.shape == (2048, 3) and np.all(padded[n:] == 0)


def test_volumes_are_gravity_aligned(info):
    """Facade volumes: the wall plane contains the true vertical, so its normal is horizontal."""
    ds = D.TripletDataset(info.root, split="train")
    t = ds.volumes_table
    normals = []
    for v in range(len(t)):
        u = int(t.unit[v])
        kp = np.load(info.root / ds.units[u]["dir"] / "keypoints.npy")[int(t.row[v])]
        if kp["label"] != classes.ID["wall"]:
            continue
        pts = ds.volume(v)[:int(t.num_points[v])].astype(np.float64)
        w, vec = np.linalg.eigh(np.cov((pts - pts.mean(0)).T))
        if w[0] < 0.05 * w[1]:                                               # a plane
            normals.append(vec[:, 0])
            assert w[2] > 0.1 * w.sum()
    assert len(normals) >= 5
    nz = np.abs(np.array(normals)[:, 2])
    assert np.median(nz) < 0.1                                               # walls are vertical in z


def test_retrieval_set(info):
    rs = D.RetrievalSet(info.root, split="val", num_points=256)
    assert len(rs.groups) >= 1
    total = 0
    for g in rs.groups:
        assert len(g["patches"]) == len(g["true"]) and g["true"].max() < len(g["volumes"])
        total += len(g["patches"])
        p = rs.patches(g["patches"][:3])
        assert p.dtype == np.uint8 and p.shape == (min(3, len(g["patches"])), 3, 128, 128)
        vols = rs.volumes(g["volumes"])
        assert vols.dtype == np.float32 and vols.shape == (len(g["volumes"]), 256, 3)
    assert total == info.meta["counts"]["val"]["pairs"]
    ts = D.TripletDataset(info.root, split="val", num_points=256)
    g = rs.groups[0]
    np.testing.assert_array_equal(rs.volumes([g["volumes"][g["true"][0]]])[0], ts[0]["positive"].numpy())


def test_test_queries(info, world):
    queries = list(D.load_test_queries(info.root, num_points=128))
    assert len(queries) == info.meta["counts"]["test"]["queries"]
    q = next(q for q in queries if len(q.gt_pairs))
    assert q.keypoints.shape[1] == 4 and q.K.shape == (3, 3) and q.image_size == (160, 160)
    assert q.volumes.shape == (len(q.points3d), 128, 3) and q.points3d.shape[1] == 3
    assert q.gt_pairs.max(0)[0] < len(q.keypoints) and q.gt_pairs.max(0)[1] < len(q.volumes)
    assert q.T_submap_camera.shape == (4, 4) and np.isfinite(q.T_submap_camera_true).all()
    patches = q.patches()
    assert patches.shape == (len(q.keypoints), 3, 128, 128) and patches.dtype == np.uint8
    # ground-truth pairs project within 3 px with the INS pose
    model = RobotCarRun(world.path / q.run).camera_model(q.camera)
    kp2, kp3 = q.keypoints[q.gt_pairs[:, 0], :2], q.points3d[q.gt_pairs[:, 1]]
    uv, _, _ = mining._project(model, q.T_submap_camera, kp3, q.image_size)
    assert np.all(np.linalg.norm(uv - kp2, axis=1) <= 3.0 + 1e-6)
    # a mined training pair of the same image is one of the query's patches, crop for crop
    pairs = np.load(info.root / f"submaps/{q.run}/{q.submap:03d}/pairs.npy")
    same = pairs[(pairs["timestamp"] == q.timestamp) & (pairs["camera"] == info.cameras.index(q.camera))]
    if len(same):
        stored = np.load(info.root / f"submaps/{q.run}/{q.submap:03d}/patches.npy")
        j = int(np.flatnonzero((pairs["timestamp"] == q.timestamp)
                               & (pairs["camera"] == info.cameras.index(q.camera)))[0])
        k = int(np.argmin(np.linalg.norm(q.keypoints[:, :2] - pairs["xy"][j], axis=1)))
        np.testing.assert_array_equal(patches[k], stored[j])
    # cached patches come back the same
    cached = next(x for x in D.load_test_queries(info.root, cache_patches=True,
                                                  submaps=[(q.run, q.submap)]) if x.image_id == q.image_id)
    np.testing.assert_array_equal(cached.patches(), patches)
    np.testing.assert_array_equal(cached.patches(), patches)


def test_cli_and_ensure(world, built, capsys):
    rc = D.main(["--world", str(world.path), "--out", str(built.path), "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "pairs: train" in out and "precision" in out
    info = D.ensure_dataset(world.path, out=built.path)
    assert info.root == built.path and info.meta["counts"]["train"]["pairs"] > 0


def _kept_keypoints(root: Path) -> list[np.ndarray]:
    """Per mined submap of a dataset: the submap-frame positions of its kept 3D keypoints."""
    meta = json.loads((root / "dataset.json").read_text())
    out = []
    for split in ("train", "val", "test"):
        for e in meta["splits"][split]:
            k = np.load(root / e["dir"] / "keypoints.npy")
            out.append(k["position"])
    return out


def test_suppression_3d_option_and_folder_name(world, built, tmp_path, capsys):
    """The paper keeps no two 3D keypoints of a submap within 4 m; ``--suppression-3d 0`` keeps every
    track with enough views (more volumes, some closer than 4 m); each choice gets its own folder."""
    from scipy.spatial.distance import pdist

    assert D.default_output("W") == Path("W/dataset")
    assert D.default_output("W", suppression_3d_m=None) == Path("W/dataset-s3d-off")
    assert D.default_output("W", suppression_3d_m=4.0) == Path("W/dataset")
    assert D.default_output("W", "authors-code", False) == Path("W/dataset-authors-code")
    assert D.default_output("W", occlusion=False, suppression_3d_m=2.0) == Path("W/dataset-no-occlusion-s3d2m")
    out = tmp_path / "dense"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MMNWarning)
        assert D.main([str(world.path), "--out", str(out), "--suppression-3d", "0", "--no-progress"]) == 0
    capsys.readouterr()
    assert D.DatasetInfo(out).config.suppression_3d_m is None
    paper, dense = _kept_keypoints(built.path), _kept_keypoints(out)
    assert all(len(p) < 2 or pdist(p).min() >= 4.0 for p in paper)
    assert sum(map(len, dense)) > sum(map(len, paper))
    assert any(len(d) > 1 and pdist(d).min() < 4.0 for d in dense)
    with pytest.raises(SystemExit):
        D.main([str(world.path), "--out", str(tmp_path / "bad"), "--suppression-3d", "-1"])
