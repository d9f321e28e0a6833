"""mmn.precision: the automatic choice follows the hardware and can be overridden; bf16 autocast
gives the descriptors of fp32 within rounding (cosine similarity, recall on real test data), and a
bf16 training run stores its precision and keeps it on resume."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mmn import checkpoint as C, dataset as D, precision as P, train as T
from mmn.errors import ConfigError

from test_retrieval import demo_dataset
from test_train import _data, _val


def test_auto_follows_the_cpu_and_can_be_overridden(monkeypatch):
    monkeypatch.delenv("MMN_PRECISION", raising=False)
    monkeypatch.setattr(P, "cpu_flags", lambda: frozenset({"avx2", "amx_bf16", "amx_tile"}))
    assert P.resolve_precision("auto", "cpu") == "bf16" and P.resolve_precision(None) == "bf16"
    monkeypatch.setattr(P, "cpu_flags", lambda: frozenset({"avx2", "fma"}))   # an AVX2-only EPYC
    assert P.resolve_precision("auto", "cpu") == "fp32"
    assert P.resolve_precision("bf16", "cpu") == "bf16" and P.resolve_precision("fp32") == "fp32"
    monkeypatch.setenv("MMN_PRECISION", "bf16")
    assert P.resolve_precision("auto") == "bf16" and P.resolve_precision("fp32") == "fp32"
    for bad in ("fp16", "BF16"):
        with pytest.raises(ConfigError):
            P.resolve_precision(bad)
    with pytest.raises(ConfigError):
        P.autocast("auto")
    with pytest.raises(ConfigError):
        T.TrainConfig(precision="half")


def test_bf16_descriptors_agree_with_fp32_on_real_test_data(tmp_path_factory):
    """The shipped checkpoint on the mining fixture's test submaps: per-descriptor cosine
    similarity, and the recall of the ground-truth pairs within rounding noise."""
    ckpt = C.default_checkpoint()
    if ckpt is None:
        pytest.skip("no shipped checkpoint")
    model, _ = C.load_checkpoint(ckpt)
    info = demo_dataset(tmp_path_factory)
    test_run = info.meta["world"]["test_run"]
    queries = list(D.load_test_queries(info.root, num_points=model.config.num_points,
                                       submaps=[(test_run, 0)]))
    picked = [q for q in queries if len(q.gt_pairs)][::4][:3]
    assert picked
    # the patches with a ground-truth pair, among a subset of the volumes that holds their pairs
    # (bf16 is emulated, slowly, on CPUs without bf16 units)
    gts = [np.asarray(q.gt_pairs, np.int64).reshape(-1, 2) for q in picked]
    keep = np.union1d(np.concatenate([g[:, 1] for g in gts]), np.arange(min(300, len(picked[0].volumes))))
    volumes = picked[0].volumes[keep]
    rows = [np.unique(g[:, 0]) for g in gts]
    patches = np.concatenate([q.patches()[r] for q, r in zip(picked, rows)])
    out = {}
    for precision in ("fp32", "bf16"):
        out[precision] = (model.embed_patches(patches, precision=precision),
                          model.embed_volumes(volumes, precision=precision))
    for a, b in zip(out["fp32"], out["bf16"]):
        cos = (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        assert cos.mean() > 0.995 and cos.min() > 0.97
        assert not np.array_equal(a, b)                      # bf16 did run
    recall = {}
    for precision, (pd, vd) in out.items():
        hits, offset = [], 0
        for g, r in zip(gts, rows):
            d = ((pd[offset:offset + len(r), None] - vd[None]) ** 2).sum(-1)
            prow, vcol = np.searchsorted(r, g[:, 0]), np.searchsorted(keep, g[:, 1])
            rank = (d[prow] < d[prow, vcol][:, None]).sum(1)
            hits.append(rank < 5)
            offset += len(r)
        recall[precision] = float(np.concatenate(hits).mean())
    assert recall["fp32"] > 5 * 5 / len(keep)                  # the checkpoint retrieves: far above chance
    pairs = sum(len(q.gt_pairs) for q in picked)
    assert abs(recall["fp32"] - recall["bf16"]) <= 2.0 / np.sqrt(pairs)   # within sampling noise


def test_a_bf16_run_stores_its_precision_and_keeps_it_on_resume(tmp_path, monkeypatch):
    out = tmp_path / "run"
    cfg = dict(data="synthetic", preset="tiny", out=str(out), batch_size=8, epochs=1, progress=False,
               checkpoint_every=0, val_every=0)
    first = T.train(T.TrainConfig(**cfg, precision="bf16", max_steps=2), dataset=_data(), val_set=_val())
    assert all(np.isfinite(first.steps["loss"]))
    stored = C.read_checkpoint(out / "last.pt")["train_config"]
    assert stored["precision"] == "bf16"
    assert json.loads((out / "config.json").read_text())["train"]["precision"] == "bf16"
    # "auto" on resume takes the run's own precision, whatever this machine would choose
    second = T.train(T.TrainConfig(**cfg, resume=True, max_steps=3), dataset=_data(), val_set=_val())
    assert second.steps["step"] == [1, 2, 3]
    assert C.read_checkpoint(out / "last.pt")["train_config"]["precision"] == "bf16"
    with pytest.raises(ConfigError, match="precision"):
        T.train(T.TrainConfig(**cfg, resume=True, precision="fp32"), dataset=_data(), val_set=_val())
    # a fresh run on "auto" stores what auto chose here (the suite pins fp32 through MMN_PRECISION)
    fresh = tmp_path / "fresh"
    T.train(T.TrainConfig(**{**cfg, "out": str(fresh)}, max_steps=1), dataset=_data(), val_set=_val())
    assert C.read_checkpoint(fresh / "last.pt")["train_config"]["precision"] == "fp32"
