"""Training, checkpoints, resume, data-parallel replicas and the synthetic triplet set (mmn.train)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mmn import network, train as T
from mmn import checkpoint as C, synthetic_triplets as ST
from mmn.errors import CheckpointError, ConfigError, MissingFileError
from mmn import configs
from mmn.network import MatchNet


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One intra-op thread: these tests check behaviour, not speed, and on a shared 2-core machine a
    second thread mostly waits for the first (results do not depend on it: each test is self-consistent)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _data(n=32, num_points=128, seed=0):
    return ST.SyntheticTriplets(n, num_points=num_points, seed=seed, render=32)


def _val(num_points=128):
    return ST.SyntheticRetrievalSet(num_groups=2, volumes_per_group=10, num_points=num_points, render=32)


def _config(out, **kw):
    base = dict(data="synthetic", preset="tiny", out=str(out), batch_size=8, epochs=2, progress=False,
                checkpoint_every=0)
    base.update(kw)
    return T.TrainConfig(**base)


def _run(out, dataset=None, val_set=None, **kw):
    return T.train(_config(out, **kw), dataset=dataset or _data(), val_set=_val() if val_set is None else val_set)


@pytest.fixture(scope="session")
def base_run(tmp_path_factory):
    """Two epochs of 4 steps of the tiny preset, validated each epoch, on one thread like the tests
    that compare with it (a session fixture is set up before the module's ``_one_thread``, so it sets
    the thread count itself: with ``-k`` it may be the first thing the module runs)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run(tmp_path_factory.mktemp("base"))
    finally:
        torch.set_num_threads(n)


# ------------------------------------------------------------------------------------- synthetic data
def test_synthetic_triplets_follow_the_dataset_interface():
    ds = _data(20, num_points=64)
    assert len(ds) == 20
    item = ds[3]
    assert item["anchor"].dtype == torch.uint8 and item["anchor"].shape == (3, 128, 128)
    for key in ("positive", "negative"):
        assert item[key].dtype == torch.float32 and item[key].shape == (64, 3)
        real = item[key][(item[key] != 0).any(1)]
        assert len(real) > 0 and float(real.norm(dim=1).max()) <= 1.05   # 1 m volumes (+ range noise)
    assert item["volume_id"] == 1 and item["neg_volume_id"] != item["volume_id"]
    # deterministic, and negatives are redrawn per epoch
    again = _data(20, num_points=64)[3]
    assert torch.equal(item["anchor"], again["anchor"]) and torch.equal(item["negative"], again["negative"])
    negatives = []
    for epoch in range(6):
        ds.set_epoch(epoch)
        negatives.append(tuple(ds[i]["neg_volume_id"] for i in range(len(ds))))
    assert len(set(negatives)) > 1
    assert all(ds[i]["neg_volume_id"] != ds[i]["volume_id"] for i in range(len(ds)))
    # the positive of an anchor is the volume its other view also matches; patches of the views differ
    assert torch.equal(ds[2]["positive"], ds[3]["positive"])
    assert not torch.equal(ds[2]["anchor"], ds[3]["anchor"])
    with pytest.raises(IndexError):
        ds[20]


def test_synthetic_retrieval_set_interface():
    val = ST.SyntheticRetrievalSet(num_groups=3, volumes_per_group=5, patches_per_volume=2, num_points=32, render=32)
    assert len(val.groups) == 3
    g = val.groups[1]
    assert len(g["patches"]) == 10 and len(g["volumes"]) == 5
    assert np.array_equal(g["true"], np.repeat(np.arange(5), 2))
    assert val.patches(g["patches"][:3]).shape == (3, 3, 128, 128)
    assert val.volumes(g["volumes"]).shape == (5, 32, 3)
    # held out: no validation volume is a training volume
    train_vol = _data(20, num_points=32).volume(0)
    assert not any(np.array_equal(train_vol, v) for v in val.volumes(np.arange(15)))


def test_augmentation_rotates_about_z_and_clips_the_jitter():
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(4, 50, 3, generator=g)
    pts[:, 40:] = 0                                                   # padding
    rot = T.augment_volumes(pts, torch.Generator().manual_seed(1), jitter_sigma=0.0)
    filled = network.fill_zero_padding(pts)
    # z and the horizontal distance to the axis are kept, the heading changes
    assert torch.allclose(rot[..., 2], filled[..., 2], atol=1e-6)
    assert torch.allclose(rot[..., :2].norm(dim=-1), filled[..., :2].norm(dim=-1), atol=1e-5)
    assert not torch.allclose(rot, filled, atol=1e-3)
    assert (rot != 0).any(-1).all()                                   # no zero rows left
    jit = T.augment_volumes(torch.zeros(2, 1000, 3) + 1.0, torch.Generator().manual_seed(2), jitter_sigma=1.0)
    base = T.augment_volumes(torch.zeros(2, 1000, 3) + 1.0, torch.Generator().manual_seed(2), jitter_sigma=0.0)
    assert float((jit - base).abs().max()) <= 0.05 + 1e-6             # clipped at 5 cm
    small = T.augment_volumes(torch.ones(1, 4000, 3), torch.Generator().manual_seed(3))
    ref = T.augment_volumes(torch.ones(1, 4000, 3), torch.Generator().manual_seed(3), jitter_sigma=0.0)
    assert float((small - ref).std()) == pytest.approx(0.01, rel=0.1)  # sigma 1 cm


# ------------------------------------------------------------------------------------------ outputs
def test_run_folder_and_checkpoint_round_trip(base_run):
    run = base_run.run_dir
    for name in ("config.json", "log.jsonl", "loss_curve.png", "last.pt", "best.pt", "metrics.json"):
        assert (run / name).exists(), name
    records = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if r["kind"] == "step"] == list(range(1, 9))
    epochs = [r for r in records if r["kind"] == "epoch"]
    assert len(epochs) == 2 and all("recall@5" in e["val"] and "chance@5" in e["val"] for e in epochs)

    raw = torch.load(run / "last.pt", weights_only=True)              # only tensors / plain containers
    for key in ("model_state", "model_config", "train_config", "metrics", "command", "seed", "epoch",
                "step", "optimizer_state", "rng", "history"):
        assert key in raw, key
    assert raw["step"] == 8 and raw["epoch"] == 2 and raw["seed"] == 0
    assert raw["model_config"]["preset"] == "tiny"
    assert raw["metrics"]["last"]["recall@5"] == epochs[-1]["val"]["recall@5"]

    model, ckpt = C.load_checkpoint(run / "last.pt")
    assert isinstance(model, MatchNet) and not model.training
    for k, v in base_run.model.state_dict().items():
        assert torch.equal(v.cpu(), model.state_dict()[k]), k
    patches = _val().patches(np.arange(4))
    np.testing.assert_allclose(model.embed_patches(patches), base_run.model.embed_patches(patches), atol=1e-6)


def test_loading_into_another_architecture_raises(base_run, tmp_path):
    last = base_run.run_dir / "last.pt"
    other_d = MatchNet(configs.get("model", "tiny").replace(descriptor_dim=128))
    with pytest.raises(CheckpointError, match="descriptor_dim"):
        C.load_model_state(other_d, last)
    with pytest.raises(CheckpointError, match="point_width"):
        C.load_model_state(MatchNet(configs.get("model", "cpu")), last)
    # same declared config but tampered weights: strict loading names the mismatch
    ckpt = C.read_checkpoint(last)
    ckpt["model_state"]["image_branch.fc2.weight"] = torch.zeros(3, 3)
    with pytest.raises(CheckpointError, match="fc2"):
        C.load_model_state(MatchNet(configs.get("model", "tiny")), ckpt)
    with pytest.raises(MissingFileError):
        C.load_checkpoint(tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"\x00" * 100)
    with pytest.raises(CheckpointError):
        C.load_checkpoint(tmp_path / "junk.pt")
    torch.save({"format": "something-else"}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="format"):
        C.load_checkpoint(tmp_path / "foreign.pt")


def test_export_is_small_and_loads(base_run, tmp_path):
    dst = C.export_checkpoint(base_run.run_dir / "best.pt", tmp_path / "shipped.pt", extra_metrics={"test": {"recall@5": 0.5}})
    assert dst.stat().st_size < 0.6 * (base_run.run_dir / "best.pt").stat().st_size
    raw = torch.load(dst, weights_only=True)
    assert "optimizer_state" not in raw and raw["metrics"]["test"]["recall@5"] == 0.5
    model, _ = C.load_checkpoint(dst)
    best, _ = C.load_checkpoint(base_run.run_dir / "best.pt")
    vols = _val().volumes(np.arange(6))
    np.testing.assert_allclose(model.embed_volumes(vols), best.embed_volumes(vols), atol=5e-3)


def test_evaluate_retrieval_aggregates_over_groups():
    class Oracle:   # descriptors that put every patch on its true volume, except patch 0 of group 0
        def __init__(self, val):
            self.val = val

        def embed_patches(self, patches, batch_size=0):
            return np.stack([_onehot(_true_of(self.val, p)) for p in patches[:, 0, 0, 0]])

        def embed_volumes(self, vols, batch_size=0):
            return np.stack([_onehot(int(v[0, 0])) for v in vols])

    class Val:
        groups = [{"patches": np.arange(4), "volumes": np.arange(10), "true": np.array([0, 1, 2, 3])},
                  {"patches": np.arange(4, 6), "volumes": np.arange(10, 30), "true": np.array([5, 6])}]

        def patches(self, idx):
            out = np.zeros((len(idx), 3, 128, 128), np.uint8)
            out[:, 0, 0, 0] = idx
            return out

        def volumes(self, idx):
            out = np.zeros((len(idx), 4, 3), np.float32)
            out[:, 0, 0] = idx
            return out

    val = Val()
    r = T.evaluate_retrieval(Oracle(val), val)
    assert r["queries"] == 6
    assert r["recall@1"] == pytest.approx(5 / 6)  # patch 0 points at a volume of another id
    assert r["chance@1"] == pytest.approx((4 / 10 + 2 / 20) / 6)
    assert r["chance@5"] == pytest.approx((4 * 5 / 10 + 2 * 5 / 20) / 6)


def _onehot(i, n=64):
    v = np.zeros(n, np.float32)
    v[i % n] = 1
    return v


def _true_of(val, patch_index):
    for g in val.groups:
        where = np.nonzero(g["patches"] == patch_index)[0]
        if len(where):
            true_global = g["volumes"][g["true"][where[0]]]
            return 63 if patch_index == 0 else int(true_global)
    raise KeyError(patch_index)


# --------------------------------------------------------------------------- determinism and resume
def test_same_seed_same_trajectory_other_seed_differs(base_run, tmp_path):
    again = _run(tmp_path / "again", max_steps=3, val_set=False)
    assert again.steps["loss"] == base_run.steps["loss"][:3]
    other = _run(tmp_path / "other", max_steps=3, seed=1, val_set=False)
    assert other.steps["loss"] != again.steps["loss"]


def test_resume_is_bitwise_equal_to_an_uninterrupted_run(base_run, tmp_path):
    out = tmp_path / "resumed"
    first = _run(out, max_steps=3)                        # stops in the middle of epoch 1
    assert first.steps["step"] == [1, 2, 3] and not first.epochs
    with pytest.raises(ConfigError, match="already holds a run"):
        _run(out)
    with pytest.raises(ConfigError, match="lr"):          # resuming with another configuration
        _run(out, resume=True, lr=0.5)
    idle = _run(out, resume=True, max_steps=3)            # already there: nothing to do, nothing changes
    assert idle.steps["step"] == [1, 2, 3] and C.read_checkpoint(out / "last.pt")["epoch_batch"] == 3
    second = _run(out, resume=True, max_steps=6)          # through the epoch boundary, stops in epoch 2
    third = _run(out, resume=True)                        # to the end
    assert third.steps["loss"] == base_run.steps["loss"]
    assert [e["val"] for e in third.epochs] == [e["val"] for e in base_run.epochs]
    assert [e["train_loss"] for e in third.epochs] == [e["train_loss"] for e in base_run.epochs]
    assert C.parameter_hash(third.model) == C.parameter_hash(base_run.model)
    for k, v in base_run.model.state_dict().items():      # buffers too (batch-norm statistics)
        assert torch.equal(v, third.model.state_dict()[k]), k
    steps_logged = [json.loads(l)["step"] for l in (out / "log.jsonl").read_text().splitlines()
                    if json.loads(l)["kind"] == "step"]
    assert steps_logged == list(range(1, 9))
    ckpt = C.read_checkpoint(out / "last.pt")
    assert len(ckpt["commands"]) == 3 and second.steps["step"][-1] == 6   # the idle resume wrote nothing
    # nothing left to do: resuming a finished run changes nothing
    fourth = _run(out, resume=True)
    assert C.parameter_hash(fourth.model) == C.parameter_hash(base_run.model)


def test_epoch_size_draws_a_fresh_subset_each_epoch(base_run, tmp_path):
    """--epoch-size 16 of 32 pairs at batch 8: 2 steps per epoch, each epoch validated, and the two
    epochs see different halves of the set (the order comes from (seed, epoch))."""
    data = _data()
    res = _run(tmp_path / "subset", dataset=data, epoch_size=16, epochs=2)
    assert res.steps["step"] == [1, 2, 3, 4] and [e["step"] for e in res.epochs] == [2, 4]
    assert all("val" in e for e in res.epochs)
    s0 = T.ResumableDistributedSampler(data, 1, 0, 0, per_replica=16)
    s1 = T.ResumableDistributedSampler(data, 1, 0, 0, per_replica=16)
    s1.set_epoch(1)
    assert len(list(s0)) == len(s0) == 16 and set(s0) != set(s1)
    with pytest.raises(ConfigError, match="epoch_size"):
        _config(tmp_path / "bad", epoch_size=0).resolved()


def test_overwrite_starts_afresh(base_run, tmp_path):
    out = tmp_path / "fresh"
    _run(out, max_steps=2, val_set=False)
    res = _run(out, max_steps=3, overwrite=True, val_set=False)
    assert res.steps["loss"] == base_run.steps["loss"][:3]
    assert not (out / "best.pt").exists()


def test_hard_negatives_and_cli(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = T.main(["--dataset", "synthetic:24", "--model-preset", "tiny", "--out", str(out), "--batch-size", "8",
                 "--max-steps", "2", "--hard-negatives", "--val-every", "0", "--no-progress"])
    assert rc == 0
    assert "done: 2 steps" in capsys.readouterr().out
    ckpt = C.read_checkpoint(out / "last.pt")
    assert ckpt["train_config"]["hard_negatives"] and "--hard-negatives" in ckpt["command"]
    assert all(math.isfinite(x) for x in ckpt["history"]["steps"][:, 2].tolist())
    assert (out / "loss_curve.png").stat().st_size > 1000
    with pytest.raises(MissingFileError):
        T.main(["--data", str(tmp_path / "no-dataset"), "--out", str(tmp_path / "x"), "--no-progress"])
    rc = T.main(["--data", "synthetic:24", "--preset", "tiny", "--out", str(tmp_path / "all"), "--batch-size", "8",
                 "--max-steps", "2", "--all-negatives", "--val-every", "0", "--no-progress"])
    assert rc == 0 and C.read_checkpoint(tmp_path / "all" / "last.pt")["train_config"]["all_negatives"]
    with pytest.raises(ConfigError):
        T.main(["--data", "synthetic:24", "--preset", "tiny", "--out", str(tmp_path / "both"), "--max-steps", "1",
                "--all-negatives", "--hard-negatives", "--no-progress"])


def test_vgg_weights_are_used_and_recorded(tmp_path):
    g = torch.Generator().manual_seed(0)
    chans = [3, 64, 64, 128, 128, 256, 256, 256, 512, 512, 512]
    state = {}
    for (name, index), c_in, c_out in zip(network.TORCHVISION_VGG16_INDEX.items(), chans[:-1], chans[1:]):
        state[f"features.{index}.weight"] = torch.randn(c_out, c_in, 3, 3, generator=g) * 0.05
        state[f"features.{index}.bias"] = torch.zeros(c_out)
    path = tmp_path / "vgg16.pth"
    torch.save(state, path)
    small = configs.get("model", "paper").replace(patch_size=32, num_points=32, input_tnet=False, feature_tnet=False)
    paper = configs.entry("model", "paper")
    configs.register("model", "paper", small)  # the paper's VGG widths at a size CI can afford
    try:
        res = T.train(_config(tmp_path / "vgg", preset="paper", vgg_weights=str(path), max_steps=1, batch_size=2),
                      dataset=_data(8, num_points=32), val_set=False)
    finally:
        # the very entry back, description and all (later tests in this process read it)
        configs._REGISTRY["model"]["paper"] = paper
    model, ckpt = C.load_checkpoint(tmp_path / "vgg" / "last.pt")
    assert ckpt["model_config"]["input_norm"] == "torchvision" == model.image_branch.input_norm
    assert ckpt["model_config"]["image_weights"] == "vgg16.pth"
    # one Adam step at 6e-5 moves the loaded conv weights by at most ~lr per weight
    diff = (model.image_branch.convs["conv1_1"].weight.detach() - state["features.0.weight"]).abs().max()
    assert 0 < float(diff) <= 2 * T.PAPER_LEARNING_RATE
    assert res.config.lr == T.PAPER_LEARNING_RATE


def test_init_fine_tunes_from_a_checkpoint_and_is_recorded(base_run, tmp_path):
    src = base_run.run_dir / "best.pt"
    shipped = C.export_checkpoint(src, tmp_path / "shipped.pt")            # fp16, as shipped
    start, _ = C.load_checkpoint(shipped)
    # no step: the run holds exactly the checkpoint's weights (fp16 widened to fp32)
    res = _run(tmp_path / "zero", init=str(shipped), max_steps=0, val_set=False)
    for k, v in start.state_dict().items():
        assert torch.equal(v.float(), res.model.state_dict()[k].float()), k
    # one step from there moves them, and the run says where it began
    res = _run(tmp_path / "ft", init=str(shipped), max_steps=1, val_set=False, lr=1e-4)
    moved = max(float((res.model.state_dict()[k].float() - v.float()).abs().max())
                for k, v in start.state_dict().items() if v.is_floating_point())
    assert 0 < moved
    record = json.loads((tmp_path / "ft" / "config.json").read_text())
    assert record["train"]["init"] == str(shipped) and record["init_sha256"] == C.file_sha256(shipped)
    assert "--init" in record["command"]
    # a resume keeps the record and does not reload the weights (bitwise, as any resume)
    again = _run(tmp_path / "ft", init=str(shipped), max_steps=2, val_set=False, lr=1e-4, resume=True)
    straight = _run(tmp_path / "ft2", init=str(shipped), max_steps=2, val_set=False, lr=1e-4)
    assert C.parameter_hash(again.model) == C.parameter_hash(straight.model)
    assert json.loads((tmp_path / "ft" / "config.json").read_text())["init_sha256"] == record["init_sha256"]
    # what does not fit is refused, naming the file
    with pytest.raises(CheckpointError, match="shipped.pt"):
        _run(tmp_path / "wrong", init=str(shipped), max_steps=0, val_set=False, preset="cpu")
    with pytest.raises(ConfigError):
        _config(tmp_path / "both", init=str(shipped), vgg_weights="vgg.pth").resolved()
    with pytest.raises(MissingFileError):
        _run(tmp_path / "none", init=str(tmp_path / "none.pt"), max_steps=0, val_set=False)


# ---------------------------------------------------------------------------------- learning signal
def test_tiny_preset_learns_on_the_synthetic_set(tmp_path):
    """A learning signal, not a timing: recall@5 well above chance after a bounded number of steps."""
    val = ST.SyntheticRetrievalSet(num_groups=4, volumes_per_group=40, num_points=128, render=32)
    res = T.train(_config(tmp_path / "learn", batch_size=32, epochs=16, val_every=16),
                  dataset=_data(400, num_points=128), val_set=val)
    r = res.epochs[-1]["val"]
    assert r["chance@5"] == pytest.approx(5 / 40)
    assert r["recall@5"] >= 3 * r["chance@5"], r
    assert r["recall@1"] >= 2 * r["chance@1"], r
    loss = res.steps["loss"]
    assert np.mean(loss[-20:]) < np.mean(loss[:20]) - 0.1


# --------------------------------------------------------------------------------- data parallel
def test_two_process_data_parallel_replicas_stay_identical(tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MMN_PROGRESS": "0"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "mmn.train", "--data", "synthetic:48", "--preset", "tiny", "--out", str(out),
           "--batch-size", "4", "--max-steps", "4", "--val-every", "0", "--no-progress"]
    proc = subprocess.run(cmd, cwd=Path(__file__).resolve().parents[1], env=env, capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rep = json.loads((out / "replicas.json").read_text())
    assert rep["world_size"] == 2 and rep["step"] == 4
    assert len(rep["parameter_sha256"]) == 2 and rep["identical"]
    model, ckpt = C.load_checkpoint(out / "last.pt")
    assert C.parameter_hash(model) == rep["parameter_sha256"][0]
    assert ckpt["world_size"] == 2
    torch.manual_seed(T.derive_seed(0, "init"))
    init = MatchNet(configs.get("model", "tiny"))
    assert C.parameter_hash(init) != rep["parameter_sha256"][0]      # the replicas did train
    # 4 steps x 2 ranks x 4 triplets: the log holds rank 0's steps only
    steps = [json.loads(l) for l in (out / "log.jsonl").read_text().splitlines()]
    assert [s["step"] for s in steps if s["kind"] == "step"] == [1, 2, 3, 4]


# ------------------------------------------------------------------------ the tiny world's dataset
def test_tiny_preset_learns_on_the_tiny_worlds_pairs(tiny_world_dataset, tmp_path):
    """A learning signal on real mined pairs (not a timing): after 200 steps of the tiny preset, the
    training pairs' recall@5 among all volumes of their submap is at least 3x chance.

    Augmentation off and in-batch hardest negatives on: in 200 steps from scratch, the random z
    rotation keeps the tiny model (no T-Nets) at chance and the authors' negatives (other submaps)
    barely teach within-submap retrieval (measured: recall@5 0.30 / 0.32 vs 0.94 here, chance 0.24).
    """
    from mmn.dataset import RetrievalSet, TripletDataset

    num_points = configs.get("model", "tiny").num_points
    train_set = TripletDataset(tiny_world_dataset, split="train", num_points=num_points, seed=0)
    pairs = RetrievalSet(tiny_world_dataset, split="train", num_points=num_points, seed=0)
    torch.manual_seed(T.derive_seed(0, "init"))
    before = T.evaluate_retrieval(MatchNet(configs.get("model", "tiny")), pairs)
    res = T.train(_config(tmp_path / "tiny-world", batch_size=32, epochs=100, max_steps=200, augment=False,
                          hard_negatives=True, val_every=0), dataset=train_set, val_set=False)
    after = T.evaluate_retrieval(res.model, pairs)
    assert after["queries"] == len(train_set) and after["chance@5"] == before["chance@5"]
    assert after["recall@5"] >= 3 * after["chance@5"], (before, after)
    assert after["recall@1"] >= 3 * after["chance@1"], (before, after)
    assert before["recall@5"] < 2 * before["chance@5"], before       # the untrained model is not
    loss = res.steps["loss"]
    assert np.mean(loss[-20:]) < np.mean(loss[:20]) - 0.1


def test_validation_triplets_and_distances_on_the_tiny_world(tiny_world_dataset):
    num_points = configs.get("model", "tiny").num_points
    val = T.validation_triplets(tiny_world_dataset, num_points=num_points)
    assert val.split == "val" and len(val) > 0
    t = val.volumes_table
    for i in range(len(val)):                  # never the same place as the positive
        v, n = int(val.pair_volume[i]), val.negative(i)
        assert n != v and np.linalg.norm(t.position[n] - t.position[v]) > val.false_negative_radius_m
    torch.manual_seed(0)
    model = MatchNet(configs.get("model", "tiny"))
    d_pos, d_neg = T.sample_distances(model, val, n=40, seed=1)
    assert d_pos.shape == d_neg.shape == (min(40, len(val)),)
    assert ((d_pos >= 0) & (d_pos <= 2 + 1e-5) & (d_neg >= 0) & (d_neg <= 2 + 1e-5)).all()  # unit vectors
    again = T.sample_distances(model, val, n=40, seed=1)
    np.testing.assert_array_equal(again[0], d_pos)


# ---------------------------------------------------------------------------- notebook helpers
def test_triplet_accuracy_and_histograms():
    assert T.triplet_accuracy([0.1, 0.5, 0.9, 0.3], [0.2, 0.4, 1.0, 0.3]) == pytest.approx(0.5)  # ties fail
    with pytest.raises(ConfigError):
        T.triplet_accuracy([0.1], [0.1, 0.2])
    import matplotlib.pyplot as plt

    g = np.random.default_rng(0)
    fig = T.plot_distance_histograms({"before": (g.random(50), g.random(50)),
                                      "after": (g.random(50) * 0.5, 1 + g.random(50) * 0.5)})
    titles = [ax.get_title() for ax in fig.axes]
    assert len(titles) == 2 and "100%" in titles[1]     # after: every d_pos < every d_neg
    plt.close(fig)


class _OracleModel:
    """Descriptors that put every patch on its true volume (encoded in pixel (0, 0) / point 0),
    except patch 0, which lands on volume 3."""

    def __init__(self, true_of):
        self.true_of = true_of

    def embed_patches(self, patches, batch_size=0):
        return np.stack([_onehot(3 if int(p) == 0 else self.true_of[int(p)]) for p in patches[:, 0, 0, 0]])

    def embed_volumes(self, vols, batch_size=0):
        return np.stack([_onehot(int(v[0, 0])) for v in vols])


class _FakeRetrievalSet:
    def __init__(self):
        self.groups = [{"patches": np.arange(3), "volumes": np.arange(6), "true": np.array([0, 1, 2])},
                       {"patches": np.arange(3, 5), "volumes": np.arange(6, 10), "true": np.array([1, 3])}]
        self.true_of = {0: 0, 1: 1, 2: 2, 3: 7, 4: 9}

    def patches(self, idx):
        out = np.zeros((len(idx), 3, 8, 8), np.uint8)
        out[:, 0, 0, 0] = idx
        return out

    def volumes(self, idx):
        out = np.zeros((len(idx), 4, 3), np.float32)
        out[:, 0, 0] = idx
        out[:, 1:, :] = 0.5
        return out


def test_nearest_neighbours_mark_the_ground_truth_pair():
    val = _FakeRetrievalSet()
    ex = T.nearest_neighbours(_OracleModel(val.true_of), val, n=5, k=3, seed=0)
    assert sorted(e["patch_index"] for e in ex) == [0, 1, 2, 3, 4]
    for e in ex:
        p = e["patch_index"]
        assert e["true_volume"] == val.true_of[p] and len(e["retrieved"]) == 3
        assert e["volumes"].shape == (4, 4, 3) and e["volumes"][-1, 0, 0] == e["true_volume"]
        assert np.all(np.diff(e["distances"]) >= 0)
        if p == 0:       # retrieves volume 3 first: wrong; the true volume 0 is not at rank 1
            assert e["retrieved"][0] == 3 and not e["correct"][0] and e["true_rank"] > 0
            assert e["correct"].sum() == int(0 in e["retrieved"])
        else:            # the true volume first, marked correct, the others wrong
            assert e["retrieved"][0] == val.true_of[p] and e["correct"].tolist() == [True, False, False]
            assert e["true_rank"] == 0 and e["distances"][0] == pytest.approx(0.0, abs=1e-6)
        assert set(e["retrieved"]) <= set(val.groups[e["group"]]["volumes"])   # only its submap
    assert T.nearest_neighbours(_OracleModel(val.true_of), val, n=2, seed=0)[0]["patch_index"] == \
        T.nearest_neighbours(_OracleModel(val.true_of), val, n=2, seed=0)[0]["patch_index"]
    import matplotlib.pyplot as plt

    fig = T.plot_nearest_neighbours(ex[:2])
    assert len(fig.axes) == 2 * 5
    assert {a.get_title().split("\n")[0] for a in fig.axes} >= {"top-1: correct", "top-1: wrong"}
    plt.close(fig)


def test_export_cli_adds_the_held_out_recall_and_the_same_payload_gives_the_same_bytes(base_run, tmp_path):
    ks = [1, 2, 3, 4, 5]
    curve = {"ks": ks, "recall": [0.1, 0.2, 0.3, 0.4, 0.5], "chance": [0.01, 0.02, 0.03, 0.04, 0.05],
             "pairs": 10, "frames": 2, "mean_volumes": 50.0, "median_rank": 3.0}
    study_record = tmp_path / "heldout-100.json"
    study_record.write_text(json.dumps({"frame_stride": 14, "heldout": curve}))
    best = str(base_run.run_dir / "best.pt")
    outs = [tmp_path / "a" / "shipped.pt", tmp_path / "b" / "other-name.pt"]
    for out in outs:
        assert T.main(["--export", best, "--out", str(out), "--held-out-recall", str(study_record),
                       "--held-out-dataset", "the tiny world's held-out traversal"]) == 0
    assert outs[0].read_bytes() == outs[1].read_bytes()       # no temporary name inside the archive
    metrics = C.read_checkpoint(outs[0])["metrics"]
    assert metrics["held_out_recall@5"] == 0.5 and metrics["held_out_chance@1"] == 0.01
    assert metrics["held_out_frame_stride"] == 14 and metrics["held_out_median_rank"] == 3.0
    assert metrics["held_out_recall_curve"]["recall"] == curve["recall"]
    assert "held-out: recall@1 0.1000 (chance 0.0100), recall@5 0.5000" in C.checkpoint_report(outs[0])
    # evaluate's results.json holds the curve under "recall" and the stride under "info"
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"recall": curve, "info": {"frame_stride": 3}}))
    assert C.held_out_metrics(results)["held_out_frame_stride"] == 3
    with pytest.raises(MissingFileError):
        C.held_out_metrics(tmp_path / "absent.json")
    (tmp_path / "no-curve.json").write_text(json.dumps({"heldout": {"ks": [1, 2]}}))
    with pytest.raises(ConfigError, match="no recall curve"):
        C.held_out_metrics(tmp_path / "no-curve.json")
    with pytest.raises(ConfigError, match="goes with --export"):
        T.main(["--held-out-recall", str(study_record), "--out", str(tmp_path / "c")])


def test_checkpoint_report(base_run, tmp_path):
    assert "no shipped checkpoint" in C.checkpoint_report(None)
    assert "no checkpoint at" in C.checkpoint_report(tmp_path / "absent.pt")
    report = C.checkpoint_report(base_run.run_dir / "best.pt")
    best = C.read_checkpoint(base_run.run_dir / "best.pt")["metrics"]["best"]
    assert "preset tiny" in report and "python -m mmn train" in report
    assert f"best: recall@1 {best['recall@1']:.3f} (chance {best['chance@1']:.3f})" in report
    assert f"recall@5 {best['recall@5']:.3f} (chance {best['chance@5']:.3f})" in report
    dst = C.export_checkpoint(base_run.run_dir / "best.pt", tmp_path / "shipped.pt",
                              extra_metrics={"test": {"recall@1": 0.25, "recall@5": 0.5, "chance@1": 0.01,
                                                      "chance@5": 0.05}})
    assert "test: recall@1 0.250 (chance 0.010), recall@5 0.500 (chance 0.050)" in C.checkpoint_report(dst)
    # the flat held-out metrics the shipped checkpoint carries get a line of their own
    held = C.export_checkpoint(base_run.run_dir / "best.pt", tmp_path / "held.pt",
                               extra_metrics={"held_out_recall@1": 0.0248, "held_out_chance@1": 0.0009,
                                              "held_out_recall@5": 0.1099, "held_out_chance@5": 0.0045,
                                              "held_out_median_rank": 37.0, "held_out_mean_volumes": 1133.8,
                                              "held_out_pairs": 3713, "held_out_frames": 106})
    assert ("held-out: recall@1 0.0248 (chance 0.0009), recall@5 0.1099 (chance 0.0045), median rank 37 "
            "of ~1134, 3713 pairs of 106 images") in C.checkpoint_report(held)


def test_loss_curve_png_leaves_pyplot_alone(base_run, tmp_path):
    import matplotlib
    import matplotlib.pyplot as plt

    backend, open_figs = matplotlib.get_backend(), plt.get_fignums()
    path = T.plot_loss_curve(base_run.steps, base_run.epochs, tmp_path / "curve.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert matplotlib.get_backend() == backend and plt.get_fignums() == open_figs
    fig = T.draw_loss_curve(base_run.steps, base_run.epochs)
    assert [a.get_title() for a in fig.axes][0] == "training loss"
    plt.close(fig)


def test_loss_curve_labels_whole_epochs_only():
    """Two validated epochs: the recall panel's epoch ticks are whole numbers, not 1.2, 1.4, ..."""
    import matplotlib.pyplot as plt

    val = {"recall@1": 0.4, "recall@5": 0.9, "chance@1": 0.03, "chance@5": 0.15}
    steps = {"step": list(range(1, 201)), "loss": [0.1] * 200}
    fig = T.draw_loss_curve(steps, [{"epoch": 0, "val": val}, {"epoch": 1, "val": val}])
    fig.canvas.draw()
    ticks = fig.axes[1].get_xticks()
    lo, hi = fig.axes[1].get_xlim()
    shown = [x for x in ticks if lo <= x <= hi]
    assert shown and all(float(x).is_integer() for x in shown)
    plt.close(fig)


def test_checkpoints_refuse_pickled_objects(base_run, tmp_path):
    """weights_only=True: a checkpoint smuggling an arbitrary object is refused, not unpickled."""
    ckpt = torch.load(base_run.run_dir / "last.pt", weights_only=True)
    ckpt["metrics"] = _Unpicklable()
    torch.save(ckpt, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="weights-only"):
        C.load_checkpoint(tmp_path / "evil.pt")


class _Unpicklable:
    pass


def test_augmentation_is_applied_in_training(base_run, tmp_path):
    plain = _run(tmp_path / "plain", max_steps=3, augment=False, val_set=False)
    assert plain.steps["loss"] != base_run.steps["loss"][:3]
    assert "--no-augment" in C.read_checkpoint(tmp_path / "plain" / "last.pt")["command"]


def test_paper_preset_trains_with_adam_at_the_papers_rate():
    cfg = T.TrainConfig(preset="paper").resolved()
    assert cfg.lr == T.PAPER_LEARNING_RATE == 6e-5 and cfg.batch_size == 64 and cfg.epochs == 20


def test_training_subsets_by_place_and_traversal(tiny_world_dataset):
    """--train-places / --train-traversals (the data-scaling study): places are the same streets
    seen by several traversals, a share of them keeps every traversal of each, N traversals keep
    every place, the draw is seeded and recorded."""
    from mmn.dataset import DatasetInfo, select_units, unit_places

    info = DatasetInfo(tiny_world_dataset)
    units = info.units("train")
    ids = unit_places(info, units)
    runs = sorted({e["run"] for e in units})
    assert len(runs) >= 2
    # the world's traversals drive one route and cut it at the same distances, so the truth is
    # that one place is one submap index, in every traversal
    for a, ia in zip(units, ids):
        for b, ib in zip(units, ids):
            assert (ia == ib) == (a["submap"] == b["submap"]), (a["dir"], b["dir"])
    n_places = len(set(ids.tolist()))
    assert n_places >= 3 and n_places < len(units)

    half = select_units(info, "train", places=0.5, seed=0)
    kept = {int(ids[[u["dir"] for u in units].index(e["dir"])]) for e in half}
    assert len(kept) == round(0.5 * n_places)
    assert {e["run"] for e in half} == set(runs)                     # every traversal of each place
    assert all(e in half for e, i in zip(units, ids) if int(i) in kept)
    assert select_units(info, "train", places=0.5, seed=0) == half   # seeded
    assert any(select_units(info, "train", places=0.5, seed=s) != half for s in range(1, 6))
    one = select_units(info, "train", traversals=1, seed=0)
    assert len({e["run"] for e in one}) == 1
    assert len({int(ids[[u["dir"] for u in units].index(e["dir"])]) for e in one}) >= n_places - 1
    for bad in ({"places": 0.0}, {"places": 1.5}, {"traversals": len(runs) + 1}):
        with pytest.raises(ConfigError):
            select_units(info, "train", **bad)

    cfg = _config(Path("unused"), data=str(tiny_world_dataset), train_places=0.5)
    train_set, _ = T.open_datasets(cfg.resolved(), num_points=64, with_val=False)
    assert [e["dir"] for e in train_set.units] == [e["dir"] for e in half]
    assert len(train_set) == sum(e["pairs"] for e in half)
    assert set(np.unique(train_set.pair_unit)) == set(range(len(half)))
    assert "--train-places 0.5" in cfg.command_line()
    with pytest.raises(ConfigError):
        T.TrainConfig(train_places=2.0).resolved()


def test_extra_datasets_join_the_training_split(tiny_world_dataset, tmp_path):
    """--extra-dataset: other worlds' training splits join --dataset's; each item is its part's own
    item (negative drawn by that part's rule), volume ids stay distinct across parts, validation is
    the first folder's, and the run records (and a resume checks) the folders."""
    from mmn.dataset import ConcatTripletDataset, TripletDataset

    copy = tmp_path / "other-world"          # a second world: the same files under another name
    os.symlink(tiny_world_dataset, copy)
    cfg = _config(tmp_path / "unused", data=str(tiny_world_dataset), extra_data=[str(copy)]).resolved()
    assert cfg.extra_data == (str(copy),)
    train_set, val_set = T.open_datasets(cfg, num_points=64, with_val=True)
    one = TripletDataset(tiny_world_dataset, split="train", num_points=64, seed=cfg.seed)
    assert isinstance(train_set, ConcatTripletDataset) and len(train_set) == 2 * len(one)
    assert val_set.root == Path(tiny_world_dataset)          # validation: the first folder's, not the copy's
    n_vol = len(one.volumes_table)
    train_set.set_epoch(3)
    one.set_epoch(3)
    for i in (0, len(one) - 1, len(one), 2 * len(one) - 1):
        got, ref = train_set[i], one[i % len(one)]
        assert torch.equal(got["anchor"], ref["anchor"]) and torch.equal(got["negative"], ref["negative"])
        offset = n_vol * (i // len(one))
        assert got["volume_id"] == ref["volume_id"] + offset
        assert got["neg_volume_id"] == ref["neg_volume_id"] + offset
    with pytest.raises(IndexError):
        train_set[2 * len(one)]
    assert f"--extra-dataset {copy}" in cfg.command_line()
    # a short run on both, recorded; a resume with other folders is refused
    res = T.train(_config(tmp_path / "run", data=str(tiny_world_dataset), extra_data=[str(copy)],
                          max_steps=1, val_every=0))
    record = json.loads((tmp_path / "run" / "config.json").read_text())
    assert record["train"]["extra_data"] == [str(copy)] and "--extra-dataset" in record["command"]
    assert len(res.steps["step"]) == 1
    with pytest.raises(ConfigError, match="extra_data"):
        T.train(_config(tmp_path / "run", data=str(tiny_world_dataset), max_steps=2, val_every=0, resume=True))
    T.train(_config(tmp_path / "run", data=str(tiny_world_dataset), extra_data=(str(copy),), max_steps=2,
                    val_every=0, resume=True))
    # parts that do not fit together are refused, naming the folder
    short = TripletDataset(tiny_world_dataset, split="train", num_points=32)
    with pytest.raises(ConfigError, match="num_points"):
        ConcatTripletDataset([one, short])
    with pytest.raises(ConfigError, match="synthetic"):
        T.TrainConfig(extra_data=[str(copy)])
