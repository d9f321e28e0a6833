"""Run sources (mmn.sources) and the whole CLI on RobotCar-like runs without ground truth
(mmn.world.real_like): what a user with the Oxford RobotCar runs downloaded does."""

from __future__ import annotations

import json
import os
import warnings

import numpy as np
import pytest

from mmn import calibration, demo, evaluation as E, lidar_map, sources as S, train as T
from mmn.dataset import cli as dataset_cli, DatasetInfo
from mmn.dataset.build import format_report
from mmn.errors import ConfigError, MissingFileError, MMNWarning
from mmn.robotcar import read_timestamps, RobotCarRun
from mmn.world import export_real_like, World


@pytest.fixture(scope="module")
def real_like(tiny_world, tmp_path_factory):
    """The tiny world's runs as a RobotCar download (runs/) and an SDK checkout (sdk/)."""
    root = tmp_path_factory.mktemp("robotcar")
    export_real_like(tiny_world, root / "runs", root / "sdk", chunks=3, show_progress=False)
    return root, World(tiny_world.path)


def test_export_holds_no_truth_and_real_layout(real_like):
    root, world = real_like
    runs = S.find_run_dirs([root / "runs"])
    assert [r.name for r in runs] == world.runs
    names = {p.name for p in (root / "runs").rglob("*")}
    assert not names & {"world.json", "ground_truth", "generation.json", "ins_true.csv", "models",
                        "extrinsics"}
    assert sorted(p.name for p in (root / "sdk").iterdir()) == ["extrinsics", "models"]
    for r in runs:
        header = (r / "gps" / "gps.csv").read_text().splitlines()[0]
        assert header.split(",")[:3] == ["timestamp", "day", "time"] and "northing" in header
        ts, chunks = read_timestamps(r / "lms_front.timestamps", return_chunks=True)
        assert set(chunks) == {1, 2, 3} and (np.diff(chunks) >= 0).all()
        # the same sensor data as the world's run, read through the separate SDK folder
        run = RobotCarRun(r, models_dir=root / "sdk" / "models", extrinsics_dir=root / "sdk" / "extrinsics")
        np.testing.assert_array_equal(ts, world.run(r.name).timestamps("lms_front"))
        t = int(run.timestamps("mono_left")[3])
        np.testing.assert_array_equal(run.image("mono_left", t), world.run(r.name).image("mono_left", t))
    with pytest.raises(MissingFileError, match="neither a generated world"):
        S.open_source(root / "runs")


def test_workspace_rules(real_like, tmp_path, monkeypatch):
    root, world = real_like
    sdk = root / "sdk"
    # the paper's held-out traversal by default; runs named like the paper's (links to the export)
    linked = tmp_path / "download"
    linked.mkdir()
    names = ["2014-05-14-13-50-20", "2014-06-26-09-53-12", "2015-02-13-09-16-26"]
    for src, name in zip(world.runs, names):
        os.symlink(root / "runs" / src, linked / name)
    ws = S.RobotCarRuns.create([linked], sdk=sdk)
    assert ws.path == linked and ws.test_run == "2014-06-26-09-53-12" and ws.runs == names
    assert ws.train_runs == [names[0], names[2]] and ws.cameras == ["mono_left", "mono_right"]
    assert ws.truth(names[0]) is None and ws.run(names[1]).extrinsics_dir == (sdk / "extrinsics").resolve()
    assert isinstance(S.open_source(linked), S.RobotCarRuns)
    # the same workspace again is the same; other runs or another held-out traversal are refused
    assert S.RobotCarRuns.create([linked], sdk=sdk).meta == ws.meta
    with pytest.raises(ConfigError, match="test_run"):
        S.RobotCarRuns.create([linked], sdk=sdk, test_run=names[2])
    with pytest.raises(ConfigError, match="not one of the runs"):
        S.RobotCarRuns.create([linked], sdk=sdk, test_run="2013-01-01-00-00-00", work=tmp_path / "w")
    # no paper traversal among the runs: say so, and how to name one
    with pytest.raises(ConfigError, match="--test-run"):
        S.RobotCarRuns.create([root / "runs"], sdk=sdk, work=tmp_path / "w2")
    # no SDK folders anywhere: the error names where it looked
    monkeypatch.delenv("MMN_ROBOTCAR_SDK", raising=False)
    with pytest.raises(MissingFileError, match="--sdk"):
        S.RobotCarRuns.create([root / "runs"], test_run=world.test_run, work=tmp_path / "w3")
    with pytest.raises(MissingFileError, match="no models/"):
        S.RobotCarRuns.create([root / "runs"], sdk=tmp_path, test_run=world.test_run, work=tmp_path / "w4")
    (tmp_path / "empty").mkdir()
    with pytest.raises(MissingFileError, match="neither a RobotCar run"):
        S.find_run_dirs([tmp_path / "empty"])


def test_missing_chunk_files_are_left_out_with_a_warning(real_like, tmp_path):
    root, world = real_like
    run_name = world.runs[0]
    copy = tmp_path / "runs" / run_name              # its own links: the world's files stay
    export_real_like(world, tmp_path / "runs", tmp_path / "sdk", runs=[run_name], show_progress=False)
    ts, chunks = read_timestamps(copy / "lms_front.timestamps", return_chunks=True)
    gone = ts[chunks == 3]
    for t in gone:                                   # a download without its third lidar chunk
        (copy / "lms_front" / f"{t}.bin").unlink()
    run = RobotCarRun(copy, models_dir=root / "sdk" / "models", extrinsics_dir=root / "sdk" / "extrinsics")
    with pytest.warns(MMNWarning, match=f"{len(gone)} of {len(ts)} scans .* no file"):
        m = lidar_map.build_map(run, tmp_path / "maps" / run_name)
    full = lidar_map.load_map(world.path / "maps" / run_name)
    assert 0 < m.submaps[-1]["t_end"] and sum(s["num_scans"] for s in m.submaps) <= len(ts) - len(gone)
    assert len(m) < len(full)                        # the end of the run has no scans left


def test_whole_cli_on_robotcar_runs_without_truth(real_like, tiny_world_dataset, tmp_path):
    """map -> dataset -> train (a few steps) -> calibrate -> evaluate, through the command lines, on
    runs with no ground truth anywhere; the mined data equals the world's own dataset's."""
    root, world = real_like
    runs = ["--runs", str(root / "runs"), "--sdk", str(root / "sdk"), "--test-run", world.test_run,
            "--work", str(tmp_path / "ws")]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MMNWarning)
        assert lidar_map.main(runs) == 0
        assert dataset_cli.main(runs + ["--no-progress"]) == 0
    ws = S.open_source(tmp_path / "ws")
    assert isinstance(ws, S.RobotCarRuns) and ws.test_run == world.test_run
    info = DatasetInfo(tmp_path / "ws" / "dataset")
    assert info.meta["world"]["kind"] == "robotcar" and info.meta["world"]["has_truth"] is False
    # everything the paper measured comes from the INS: the same pairs, volumes and test data as
    # mining with the world's truth beside it, without the truth's columns
    ref = DatasetInfo(tiny_world_dataset)
    assert info.meta["counts"] == ref.meta["counts"] and info.meta["splits"] == ref.meta["splits"]
    for e in info.units("test"):
        a = np.load(info.root / e["dir"] / "test" / "gt_pairs.npy")
        b = np.load(ref.root / e["dir"] / "test" / "gt_pairs.npy")
        np.testing.assert_array_equal(a[["keypoint", "volume"]], b[["keypoint", "volume"]])
        assert (a["correct"] == -1).all() and (b["correct"] >= 0).all()
    report = json.loads((info.root / "report.json").read_text())
    assert report["has_truth"] is False and report["precision"] == {}
    assert "precision vs truth: not available" in format_report(report)

    ckpt = _train_and_calibrate(info.root, tmp_path / "train", calibration_stride=16)
    ev_out = tmp_path / "eval"
    assert E.main(["--dataset", str(info.root), "--checkpoint", str(ckpt), "--estimator", "vote",
                   "--protocols", "honest,oracle,prior", "--frame-stride", "48", "--cross-traversal",
                   "--out", str(ev_out), "--no-progress"]) == 0
    res = json.loads((ev_out / "results.json").read_text())
    s = res["by_estimator"]["vote"]
    assert {"honest", "oracle", "prior", "cross_honest", "cross_prior"} <= set(s)
    # the INS-projected pairs still localise (the oracle), far above what the priors alone give
    assert s["oracle"]["success_rate"] > 0.5 > s["prior"]["success_rate"]
    assert "INS pose in the map submap's INS frame" in res["assumptions"]["vote"]["cross reference pose"]

    # the demo on the runs, as a RobotCar user starts it: results.json shaped as on the world itself
    shapes = []
    for source in (runs, ["--world", str(world.path)]):
        out = tmp_path / f"demo{len(shapes)}"
        assert demo.main(source + ["--checkpoint", str(ckpt), "--estimator", "vote", "--max-frames", "2",
                                  "--out", str(out), "--no-progress"]) == 0
        shapes.append(_shape(json.loads((out / "results.json").read_text())))
    assert shapes[0] == shapes[1]


def _train_and_calibrate(dataset, out, calibration_stride: int):
    """A few training steps of the tiny model and its match likelihood, through the command lines;
    returns the checkpoint."""
    assert T.main(["--dataset", str(dataset), "--out", str(out), "--model-preset", "tiny", "--batch-size", "8",
                   "--epochs", "1", "--max-steps", "3", "--val-every", "0", "--checkpoint-every", "0",
                   "--no-progress"]) == 0
    ckpt = out / "last.pt"
    assert calibration.main(["--dataset", str(dataset), "--checkpoint", str(ckpt), "--frame-stride",
                             str(calibration_stride), "--no-progress"]) == 0
    assert (out / "last.likelihood.json").exists()
    return ckpt


def _shape(x):
    """The key structure of a JSON document (leaves are "value"); a histogram of failure kinds counts
    as one value (its keys are what happened to the frames, which differs between worlds)."""
    return {k: "value" if k == "failures" else _shape(v) for k, v in x.items()} if isinstance(x, dict) \
        else "value"


# ------------------------------------------------------------------ the real cameras' geometry
#: Three short traversals with the real mono cameras (1024x1024, fx = fy = 400, an equidistant
#: ~180 deg fisheye), at 2 Hz; 30 m submaps give each mapping traversal a training and a test submap.
REAL_GEOMETRY = dict(preset="tiny", seed=0, runs=3, camera_size=1024, camera_lens="equidistant",
                     camera_rate_hz=2.0, camera_ambient_occlusion=False, camera_reflections=False,
                     drive_route_length_m=75.0)
SUBMAP_M = ["--submap-length", "30"]


@pytest.fixture(scope="module")
def real_geometry(tmp_path_factory):
    """A world with the real cameras' geometry, and its runs exported as a RobotCar download."""
    from mmn.world import generate_world

    root = tmp_path_factory.mktemp("robotcar-1024")
    world = generate_world(root / "world", workers=2, show_progress=False, **REAL_GEOMETRY)
    export_real_like(world, root / "runs", root / "sdk", chunks=3, show_progress=False)
    return root, world


def test_whole_cli_at_the_real_camera_geometry(real_geometry, tiny_world, tmp_path):
    """The RobotCar user's command lines on runs with the real cameras (1024^2 fisheye through the
    SDK folder's LUT) and no truth: the held-out traversal's INS-projected pairs are those mined
    beside the truth, and the truth says they are right; every later stage runs; the demo's
    results.json is shaped as on a synthetic world's."""
    root, world = real_geometry
    run = RobotCarRun(root / "runs" / world.test_run, models_dir=root / "sdk" / "models",
                      extrinsics_dir=root / "sdk" / "extrinsics")
    model = run.camera_model("mono_left")
    assert model.K[0, 0] == model.K[1, 1] == 400
    c, r = np.meshgrid(np.arange(1024.0), np.arange(1024.0))
    assert np.hypot(model.lut[0] - c.ravel(), model.lut[1] - r.ravel()).max() > 200   # a fisheye's LUT

    runs = ["--runs", str(root / "runs"), "--sdk", str(root / "sdk"), "--test-run", world.test_run,
            "--work", str(tmp_path / "ws")]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MMNWarning)
        assert lidar_map.main(runs + SUBMAP_M) == 0
        assert dataset_cli.main(runs + ["--no-progress"]) == 0
        assert lidar_map.main(["--world", str(world.path)] + SUBMAP_M) == 0
        assert dataset_cli.main(["--world", str(world.path), "--held-out-only", "--no-progress"]) == 0
    info, ref = DatasetInfo(tmp_path / "ws" / "dataset"), DatasetInfo(world.path / "dataset")
    assert info.meta["counts"]["train"]["pairs"] > 0
    held_out = [e["dir"] for e in ref.units("test") if e["run"] == world.test_run]
    assert len(held_out) == 2
    correct = []
    for d in held_out:
        a = np.load(info.root / d / "test" / "gt_pairs.npy")
        b = np.load(ref.root / d / "test" / "gt_pairs.npy")
        np.testing.assert_array_equal(a[["keypoint", "volume"]], b[["keypoint", "volume"]])
        correct.append(b["correct"])
    # the truth beside the world grades the ground-truth pairs that the INS projects through the
    # fisheye LUT: mostly right (what the INS error costs grows with the focal length in pixels)
    correct = np.concatenate(correct)
    assert len(correct) > 100 and correct.mean() > 0.75

    ckpt = _train_and_calibrate(info.root, tmp_path / "train", calibration_stride=1)
    ev_out = tmp_path / "eval"
    assert E.main(["--dataset", str(info.root), "--checkpoint", str(ckpt), "--estimator", "vote",
                   "--protocols", "honest,oracle", "--frame-stride", "100", "--out", str(ev_out),
                   "--no-progress"]) == 0
    res = json.loads((ev_out / "results.json").read_text())
    assert res["by_estimator"]["vote"]["honest"]["frames"] == 2      # one per held-out test submap
    # the demo in evaluate's folder on the same frames reads evaluate's descriptors (the costly step
    # at this resolution); a demo on the tiny synthetic world gives the shape to compare with (the
    # other drive's map is the tiny runs' test above)
    shapes = []
    for source, out, frames in ((runs, ev_out, ["--frame-stride", "100"]),
                                (["--world", str(tiny_world.path)], tmp_path / "demo", ["--max-frames", "1"])):
        assert demo.main(source + ["--checkpoint", str(ckpt), "--estimator", "vote", *frames, "--out", str(out),
                                  "--no-cross-traversal", "--no-progress"]) == 0
        shapes.append(_shape(json.loads((out / "results.json").read_text())))
    assert shapes[0] == shapes[1]
