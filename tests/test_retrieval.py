"""Retrieval and top-K recall over the test data (mmn.retrieval): exact numbers on synthetic
descriptors, the descriptor cache and the D comparison on the mining fixture world."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest
import torch

from mmn import configs
from mmn import dataset as D
from mmn import evaluation as E
from mmn import mining, network
from mmn import retrieval as R
from mmn.errors import ConfigError, MMNWarning

from test_mining import fixture_world


# ============================================================================ shared fixtures
def demo_dataset(tmp_path_factory) -> D.DatasetInfo:
    """The mining fixture world's dataset (once per session, its own folder: the tests here add
    descriptor caches). A copy of tests/test_dataset.py's build when that ran first: the same world
    and options give the same files."""
    world = fixture_world(tmp_path_factory)
    out = tmp_path_factory.getbasetemp() / "demo_dataset"
    built = tmp_path_factory.getbasetemp() / "mining_dataset"
    if not (out / "dataset.json").exists() and (built / "dataset.json").exists():
        shutil.copytree(built, out, ignore=shutil.ignore_patterns("cache"))
    if not (out / "dataset.json").exists():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MMNWarning)
            D.build_dataset(world.path, out, workers=2, show_progress=False)
    return D.DatasetInfo(out)


def untrained_model(dim: int = 32, seed: int = 0):
    torch.manual_seed(seed)
    return network.build_model(configs.get("model", "tiny", descriptor_dim=dim)).eval()


@pytest.fixture(scope="session")
def info(tmp_path_factory):
    return demo_dataset(tmp_path_factory)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ============================================================================ synthetic recall
class _Q:
    """The two fields of a TestQuery that the recall reads."""

    def __init__(self, gt_pairs):
        self.gt_pairs = np.asarray(gt_pairs, np.int64).reshape(-1, 2)


def _submap(volume_desc, queries, patch_desc):
    return R.SubmapDescriptors(run="r", submap=0, points3d=np.zeros((len(volume_desc), 3)),
                               labels3d=np.zeros(len(volume_desc), np.uint8), volume_desc=volume_desc,
                               queries=queries, patch_desc=patch_desc, frames_total=len(queries))


def test_recall_curve_counts_exact_ranks():
    # 10 volumes on a line at 0..9; the patches' true volumes rank 0, 1 and 2
    vol = np.arange(10, dtype=np.float64)[:, None]
    patches = np.array([[0.0], [1.6], [4.4]])    # nearest: 0 | 2, then 1 | 4, 5, then 3
    truth = np.array([0, 1, 3])
    ranks = R.rank_of_true(patches, vol, truth)
    assert ranks.tolist() == [0, 1, 2]
    c = R.recall_curve([_submap(vol, [_Q(np.c_[np.arange(3), truth])], [patches])], ks=(1, 2, 3, 10))
    assert c["recall"] == pytest.approx([1 / 3, 2 / 3, 1.0, 1.0])
    assert c["chance"] == pytest.approx([0.1, 0.2, 0.3, 1.0])
    assert c["pairs"] == 3 and c["frames"] == 1 and c["mean_volumes"] == 10


def test_recall_of_perfect_and_random_descriptors():
    g = np.random.default_rng(0)
    vol = g.normal(size=(400, 16))
    sub_perfect, sub_random = [], []
    for _ in range(3):
        true = g.choice(400, 50, replace=False)
        q = _Q(np.c_[np.arange(50), true])
        sub_perfect.append((q, vol[true] + 1e-3 * g.normal(size=(50, 16))))
        sub_random.append((q, g.normal(size=(50, 16))))
    perfect = R.recall_curve([_submap(vol, [q for q, _ in sub_perfect], [p for _, p in sub_perfect])])
    rand = R.recall_curve([_submap(vol, [q for q, _ in sub_random], [p for _, p in sub_random])])
    assert perfect["ks"] == list(range(1, 11))
    assert perfect["recall"] == [1.0] * 10
    assert rand["chance"][4] == pytest.approx(5 / 400)
    assert abs(rand["recall"][9] - 10 / 400) < 0.03          # random: about chance
    assert np.all(np.diff(rand["recall"]) >= 0)


def test_recall_skips_frames_without_pairs_or_database():
    vol = np.eye(4)
    c = R.recall_curve([_submap(vol, [_Q(np.zeros((0, 2))), _Q([[0, 1]])], [np.eye(4)[:0], np.eye(4)[1:2]]),
                        _submap(np.zeros((0, 4)), [_Q(np.zeros((0, 2)))], [np.zeros((0, 4))])])
    assert c["frames"] == 3 and c["frames_with_pairs"] == 1 and c["pairs"] == 1
    assert c["recall"][0] == 1.0
    empty = R.recall_curve([])
    assert empty["pairs"] == 0 and np.isnan(empty["recall"][0])


def test_stride_and_plot(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    assert R.stride_indices(10, 3).tolist() == [0, 3, 6, 9]
    assert R.stride_indices(0, 2).tolist() == []
    with pytest.raises(ConfigError):
        R.stride_indices(5, 0)
    c = {"ks": [1, 2], "recall": [0.2, 0.4], "chance": [0.01, 0.02], "pairs": 7}
    fig = R.plot_recall_curves({"a": c, "b": c})
    fig.savefig(tmp_path / "r.png")
    assert (tmp_path / "r.png").stat().st_size > 0


# ============================================================================ on the fixture world
def test_evaluation_submaps_select_traversals(info):
    held_out = info.meta["world"]["test_run"]
    default = R.evaluation_submaps(info.root)
    assert default and all(r == held_out for r, _ in default)
    every = R.evaluation_submaps(info.root, "all")
    mapping = R.evaluation_submaps(info.root, "mapping")
    assert sorted(default + mapping) == sorted(every) and not set(default) & set(mapping)
    with pytest.raises(ConfigError):
        R.evaluation_submaps(info.root, "1999-01-01-00-00-00")


def test_embed_test_data_and_its_cache(info, tmp_path):
    model = untrained_model()
    cache = tmp_path / "cache"
    first = list(R.embed_test_data(model, info.root, frame_stride=4, cache_dir=cache, show_progress=False))
    assert first and not any(sd.from_cache for sd in first)
    files = sorted(cache.rglob("*.npz"))
    assert len(files) == len(first)
    for sd in first:
        assert sd.volume_desc.shape == (len(sd.points3d), 32)
        assert len(sd.queries) == len(range(0, sd.frames_total, 4))
        for q, pd in zip(sd.queries, sd.patch_desc):
            assert pd.shape == (len(q.keypoints), 32)
            np.testing.assert_allclose(np.linalg.norm(pd, axis=1), 1, atol=1e-4)  # L2-normalised
    again = list(R.embed_test_data(model, info.root, frame_stride=4, cache_dir=cache, show_progress=False))
    assert all(sd.from_cache for sd in again)
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.volume_desc, b.volume_desc)
        for pa, pb in zip(a.patch_desc, b.patch_desc):
            np.testing.assert_array_equal(pa, pb)
    # another model never reads this model's cache
    other = list(R.embed_test_data(untrained_model(seed=1), info.root, frame_stride=4, cache_dir=cache,
                                   show_progress=False, submaps=[(first[0].run, first[0].submap)]))
    assert not other[0].from_cache
    assert not np.allclose(other[0].volume_desc, first[0].volume_desc)
    # a damaged cache file is recomputed, not trusted
    files[0].write_bytes(b"not a zip")
    redo = list(R.embed_test_data(model, info.root, frame_stride=4, cache_dir=cache, show_progress=False,
                                  submaps=[tuple(json.loads(json.dumps([first[0].run, first[0].submap])))]))
    assert not redo[0].from_cache
    np.testing.assert_allclose(redo[0].volume_desc, first[0].volume_desc, atol=1e-6)
    # recall over the real test data of an untrained model: a valid curve near chance
    c = R.recall_curve(first)
    assert c["pairs"] > 0 and np.all(np.diff(c["recall"]) >= 0)
    assert c["recall"][9] < 10 * c["chance"][9] + 0.05


def test_paired_patches_give_the_same_recall_for_a_fraction_of_the_work(info, tmp_path, monkeypatch):
    """patches="paired" embeds only the ground-truth pairs' patches: the same descriptors there,
    NaN elsewhere, the same recall curve; with a full cache it reads that instead."""
    model = untrained_model()
    full = list(R.embed_test_data(model, info.root, frame_stride=4, show_progress=False))
    cropped = []
    crop = mining.crop_patches
    monkeypatch.setattr(mining, "crop_patches", lambda image, xy, *a, **k: cropped.append(len(xy))
                        or crop(image, xy, *a, **k))
    paired = list(R.embed_test_data(model, info.root, frame_stride=4, show_progress=False, patches="paired"))
    keypoints = sum(len(q.keypoints) for sd in full for q in sd.queries)
    assert 0 < sum(cropped) < keypoints / 5
    for a, b in zip(full, paired):
        np.testing.assert_array_equal(a.volume_desc, b.volume_desc)
        for q, pa, pb in zip(a.queries, a.patch_desc, b.patch_desc):
            rows = np.unique(q.gt_pairs[:, 0])
            assert pb.shape == pa.shape and np.isnan(np.delete(pb, rows, axis=0)).all()
            np.testing.assert_allclose(pb[rows], pa[rows], atol=1e-5)
    assert R.recall_curve(paired) == R.recall_curve(full)
    # a full cache serves the paired request as it is
    cache = tmp_path / "cache"
    list(R.embed_test_data(model, info.root, frame_stride=4, cache_dir=cache, show_progress=False))
    again = list(R.embed_test_data(model, info.root, frame_stride=4, cache_dir=cache, show_progress=False,
                                   patches="paired"))
    assert all(sd.from_cache for sd in again)
    with pytest.raises(ConfigError, match="patches"):
        next(R.embed_test_data(model, info.root, patches="some"))


def test_compare_dimensions_table(info):
    rows = E.compare_dimensions({16: untrained_model(16), 32: untrained_model(32)}, info.root,
                                frame_stride=10, protocols=("honest", "paper"), show_progress=False)
    assert sorted(rows) == [16, 32]
    frames = {rows[d]["protocols"]["honest"]["frames"] for d in rows}
    assert len(frames) == 1 and frames.pop() > 0          # the same frames for every D
    table = E.format_dimension_table(rows)
    assert table.count("\n| ") == 2 and "| 16 |" in table and "| 32 |" in table
    assert "recall@5" in E.format_dimension_table(rows, protocol="paper")
    with pytest.raises(ConfigError):
        E.compare_dimensions({64: untrained_model(32)}, info.root, frame_stride=50)
