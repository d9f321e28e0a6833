"""The data-scaling study (mmn.data_scaling): an arm trains on its share of the places, its results
are kept and read back instead of retrained, a longer budget continues the same run, and the table
and figure come from the records."""

from __future__ import annotations

import json

import matplotlib
import numpy as np
import pytest

from mmn import data_scaling as S
from mmn.dataset import DatasetInfo, select_units
from mmn.errors import DataFormatError, MissingFileError

matplotlib.use("Agg")


def test_an_arm_trains_on_its_share_resumes_and_is_not_retrained(tiny_world_dataset, tmp_path, capsys,
                                                                 monkeypatch):
    from mmn.retrieval import embed_test_data, evaluation_submaps

    # the held-out measurement on one test submap only (embedding them all is the slow part)
    first = evaluation_submaps(tiny_world_dataset)[:1]
    monkeypatch.setattr(S, "embed_test_data", lambda model, root, **kw: embed_test_data(model, root, submaps=first, **kw))
    out = tmp_path / "study"
    argv = ["--dataset", str(tiny_world_dataset), "--out", str(out), "--epoch-size", "64", "--frame-stride", "200",
            "--arms", "places-1/2", "--no-progress", "--num-workers", "0"]
    assert S.main(argv + ["--steps", "2", "--json", str(tmp_path / "t.json"), "--figure", str(tmp_path / "f.png")]) == 0
    rec = json.loads((out / "places-1of2" / "heldout-2.json").read_text())
    units = select_units(DatasetInfo(tiny_world_dataset), "train", places=0.5, seed=0)
    assert rec["pairs"] == sum(e["pairs"] for e in units) < DatasetInfo(tiny_world_dataset).meta["counts"]["train"]["pairs"]
    assert rec["steps"] == 2 and "--train-places 0.5" in rec["command"]
    assert rec["heldout"]["pairs"] > 0 and 0 <= rec["heldout"]["recall"][0] <= 1
    assert (tmp_path / "f.png").stat().st_size > 0
    table = S.load_study(tmp_path / "t.json")
    assert table["arms"] == [rec] and table["steps"] == 2
    before = (out / "places-1of2" / "log.jsonl").read_text()
    assert S.main(argv + ["--steps", "2"]) == 0                          # read back, not retrained
    assert (out / "places-1of2" / "log.jsonl").read_text() == before
    assert S.main(argv + ["--steps", "4"]) == 0                          # the same run, continued
    longer = json.loads((out / "places-1of2" / "heldout-4.json").read_text())
    assert longer["steps"] == 4 and (out / "places-1of2" / "heldout-2.json").exists()
    # the table records the command that makes the arm from scratch, and that it was resumed
    assert rec["resumed"] is False and longer["resumed"] is True
    assert "--resume" not in longer["command"] and longer["command"] == rec["command"].replace("--epochs 1", "--epochs 2")
    printed = capsys.readouterr().out
    assert "places-1/2" in printed and "chance" in printed


def test_table_errors_and_figure(tmp_path):
    with pytest.raises(MissingFileError):
        S.load_study(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("[]")
    with pytest.raises(DataFormatError, match="arms"):
        S.load_study(tmp_path / "bad.json")
    heldout = {"ks": [1, 5, 10], "recall": [0.01, 0.05, 0.1], "chance": [0.001, 0.005, 0.01], "median_rank": 50.0,
               "mean_volumes": 1000.0, "pairs": 100}
    records = [{"arm": a, "places": p, "traversals": t, "pairs": n, "volumes": n // 5, "steps": 10,
                "val_recall@1": v / 3, "val_recall@5": v, "val_chance@5": 0.15, "heldout": heldout}
               for a, p, t, n, v in (("all", 14, 4, 12000, 0.6), ("places-1/4", 4, 4, 3000, 0.4),
                                     ("traversals-2", 14, 2, 6000, 0.5))]
    fig = S.plot_study(records, tmp_path / "f.png")
    lines = [ln for ln in fig.axes[0].get_lines() if ln.get_label().startswith("fewer")]
    assert [list(ln.get_xdata()) for ln in lines] == [[3000, 12000], [6000, 12000]]
    assert np.allclose(lines[0].get_ydata(), [0.4, 0.6])


def test_descriptor_size_arms_train_their_D_and_make_table_ii(tiny_world_dataset, tmp_path, monkeypatch):
    from mmn.retrieval import embed_test_data, evaluation_submaps

    first = evaluation_submaps(tiny_world_dataset)[:1]
    monkeypatch.setattr(S, "embed_test_data", lambda model, root, **kw: embed_test_data(model, root, submaps=first, **kw))
    assert {a[0]: a[3] for a in S.ARMS if a[0].startswith("dim-")} == {"dim-64": 64, "dim-256": 256}
    argv = ["--dataset", str(tiny_world_dataset), "--out", str(tmp_path / "study"), "--epoch-size", "64",
            "--frame-stride", "200", "--arms", "dim-64", "--no-progress", "--num-workers", "0", "--steps", "1"]
    assert S.main(argv) == 0
    rec = json.loads((tmp_path / "study" / "dim-64" / "heldout-1.json").read_text())
    assert rec["descriptor_dim"] == 64 and "--descriptor-dim 64" in rec["command"]
    # Table II: the full-set arm (D = 128, also when written before D was recorded) and the dim arms
    heldout = {"ks": [1, 5, 10], "recall": [0.01, 0.05, 0.1], "chance": [0.001, 0.005, 0.01], "median_rank": 50.0,
               "mean_volumes": 1000.0, "pairs": 100}
    records = [{"arm": a, "steps": 10, "val_recall@1": 0.1, "val_recall@5": v, "val_chance@5": 0.15,
                "heldout": heldout, **({"descriptor_dim": d} if d else {})}
               for a, d, v in (("dim-256", 256, 0.3), ("places-1/4", None, 0.2), ("all", None, 0.4), ("dim-64", 64, 0.35))]
    assert [r["arm"] for r in S.dimension_rows(records)] == ["dim-64", "all", "dim-256"]
    table = S.format_dimension_rows(records)
    assert [ln.split("|")[1].strip() for ln in table.splitlines()[2:5]] == ["64", "128", "256"]
    assert "0.350" in table and "chance" in table


def test_the_other_world_arm_trains_on_the_other_dataset_and_is_measured_on_this_one(tiny_world_dataset, tmp_path,
                                                                                     monkeypatch):
    from mmn.retrieval import embed_test_data, evaluation_submaps

    first = evaluation_submaps(tiny_world_dataset)[:1]
    measured = []

    def embed_first(model, root, **kw):
        measured.append(root)
        return embed_test_data(model, root, submaps=first, **kw)

    monkeypatch.setattr(S, "embed_test_data", embed_first)
    other = tmp_path / "other-world-dataset"          # another path to a dataset: what it trains on is recorded
    other.symlink_to(tiny_world_dataset, target_is_directory=True)
    argv = ["--dataset", str(tiny_world_dataset), "--out", str(tmp_path / "study"), "--epoch-size", "64",
            "--frame-stride", "200", "--arms", S.OTHER_WORLD_ARM, "--no-progress", "--num-workers", "0", "--steps", "1"]
    with pytest.raises(SystemExit):
        S.main(argv)                                   # the arm needs --other-dataset
    assert S.main(argv + ["--other-dataset", str(other)]) == 0
    rec = json.loads((tmp_path / "study" / S.OTHER_WORLD_ARM / "heldout-1.json").read_text())
    assert f"--dataset {other}" in rec["command"] and rec["train_dataset"] == str(other)
    assert rec["pairs"] == DatasetInfo(other).meta["counts"]["train"]["pairs"]
    assert measured == [tiny_world_dataset] and rec["heldout_dataset"] == str(tiny_world_dataset)
    assert rec["precision"] == "fp32"                 # the suite's (tests/conftest.py)
