"""Lidar map reconstruction measured against the synthetic world's truth."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mmn import classes, lidar_map as lm, world as W
from mmn.errors import DataFormatError, MissingFileError, MMNWarning
from mmn.geometry import invert_se3
from mmn.pointcloud import read_pcd

# 200 m of the tiny city, one traversal, small images: enough for 3 submaps.
EXACT = dict(preset="tiny", seed=11, runs=1, ins_error=False, workers=1, drive_route_length_m=200.0,
             camera_size=96, camera_rate_hz=2.0, show_progress=False)


@pytest.fixture(scope="session")
def exact_map(tmp_path_factory):
    """A traversal without INS error and its map (default ground removal)."""
    w = W.generate_world(tmp_path_factory.mktemp("lidar_map") / "exact", **EXACT)
    run = w.runs[0]
    return w, lm.build_map(w.path / run)


@pytest.fixture(scope="session")
def noisy_map(tmp_path_factory):
    """The same stretch with the default INS error."""
    w = W.generate_world(tmp_path_factory.mktemp("lidar_map") / "noisy",
                         **{**EXACT, "ins_error": True})
    return w, lm.build_map(w.path / w.runs[0])


def _world_points(sm: lm.Submap) -> np.ndarray:
    pts = sm.all_points.astype(np.float64)
    return pts @ sm.origin[:3, :3].T + sm.origin[:3, 3]


def test_points_lie_on_true_surfaces_without_ins_error(exact_map):
    w, m = exact_map
    truth = w.truth(m.run)
    d = np.concatenate([truth.surface_distance(_world_points(m.load_submap(i)))
                        for i in range(len(m))])
    assert len(d) > 100_000
    assert np.median(d) <= 0.03
    assert np.percentile(d, 95) <= 0.10


def test_ins_error_displaces_the_map_and_truth_fields_undo_it(noisy_map):
    w, m = noisy_map
    truth = w.truth(m.run)
    sm = m.load_submap(0)
    d_ins = truth.surface_distance(_world_points(sm))
    pts = np.concatenate([sm.true_points, sm.ground_true_points]).astype(np.float64)
    d_true = truth.surface_distance(pts @ sm.origin_true[:3, :3].T + sm.origin_true[:3, 3])
    assert np.median(d_true) <= 0.03
    assert np.median(d_ins) > np.median(d_true)  # the INS error is visible in the map


def test_projection_into_images_matches_true_depth(exact_map):
    """Lidar, INS, extrinsics and the camera model agree: mapped points land on pixels of equal depth."""
    w, m = exact_map
    run, truth = m.robotcar_run(), w.truth(m.run)
    errors = []
    for i in range(len(m)):
        sm = m.load_submap(i)
        for cam in run.cameras:
            ts = sm.cameras[cam][::2]
            T = m.camera_poses(i, cam, ts)
            model = run.camera_model(cam)
            for k, t in enumerate(ts):
                depth = truth.image_depth(cam, t)
                pc = (sm.points.astype(np.float64) - T[k][:3, 3]) @ T[k][:3, :3]
                uv, z, vis = model.project(pc, depth.shape)
                px = np.rint(uv[vis]).astype(int)
                px[:, 0] = px[:, 0].clip(0, depth.shape[1] - 1)
                px[:, 1] = px[:, 1].clip(0, depth.shape[0] - 1)
                d = depth[px[:, 1], px[:, 0]]
                ok = np.isfinite(d)
                errors.append(np.abs(d[ok] - z[vis][ok]))
    e = np.concatenate(errors)
    assert len(e) > 10_000
    assert np.median(e) <= 0.05


def test_ground_removal_against_true_classes(exact_map):
    _, m = exact_map
    removed, truly, total_ground = 0, 0, 0
    for i in range(len(m)):
        s = lm.ground_removal_scores(m.load_submap(i))
        removed += s["removed"]
        truly += s["precision"] * s["removed"]
        total_ground += s["true_ground"]
    assert truly / removed >= 0.95          # what is removed is ground
    assert truly / total_ground >= 0.90     # and most of the ground is removed


def test_paper_plane_removes_ground_too(exact_map):
    _, m = exact_map
    sm = m.load_submap(0)
    pts = sm.all_points
    labels = np.concatenate([sm.labels, sm.ground_labels])
    mask = lm.remove_ground(pts, sm.up, lm.MapConfig(ground="plane"))
    is_g = classes.is_ground(labels)
    assert (mask & is_g).sum() / is_g.sum() >= 0.9
    assert (mask & is_g).sum() / mask.sum() >= 0.7


def test_submaps_are_disjoint_60m_stretches_in_the_laser_frame(exact_map):
    w, m = exact_map
    run = m.robotcar_run()
    subs = m.submaps
    assert len(subs) >= 3
    for a, b in zip(subs, subs[1:]):
        assert a["t_end"] == b["t_start"]
    ins = run.ins
    for s in subs[:-1]:
        sel = (ins.timestamps >= s["t_start"]) & (ins.timestamps <= s["t_end"])
        travel = np.linalg.norm(np.diff(ins.xyzrpy[sel, :3], axis=0), axis=1).sum()
        assert travel == pytest.approx(60.0, abs=0.5)
    # The frame is the laser pose at the submap's first camera frame.
    s0 = subs[1]
    first = min(v[0] for v in s0["cameras"].values() if v)
    T = ins.poses_at([first])[0] @ run.rig.G_ins_laser
    np.testing.assert_allclose(np.array(s0["origin"]), T, atol=1e-9)
    # Camera frames are listed per submap, inside its time range, and the submap's own points are
    # near its origin (60 m of travel, 50 m lidar range).
    for i, s in enumerate(subs):
        for ts in s["cameras"].values():
            assert all(s["t_start"] <= t < s["t_end"] for t in ts)
        pts = m.load_submap(i, ground=False).points
        assert np.linalg.norm(pts, axis=1).max() < 60.0 + 50.0


def test_files_are_standard_and_build_is_resumable(exact_map, tmp_path):
    w, m = exact_map
    import open3d as o3d

    f = read_pcd(m.path / m.submaps[0]["file"])
    assert set(f) >= {"x", "y", "z", "intensity", "label", "tx", "ty", "tz"}
    cloud = o3d.io.read_point_cloud(str(m.path / m.submaps[0]["file"]))
    np.testing.assert_allclose(np.asarray(cloud.points)[:, 0], f["x"], atol=1e-6)
    # Resume: a finished map is returned as is; a missing submap file is rebuilt identically.
    out = tmp_path / "copy"
    shutil.copytree(m.path, out)
    target = out / m.submaps[1]["file"]
    before = target.read_bytes()
    target.unlink()
    again = lm.build_map(m.run_path, out)
    assert target.read_bytes() == before
    assert again.index["submaps"] == m.index["submaps"]


def test_ply_output(exact_map, tmp_path):
    w, m = exact_map
    cfg = lm.MapConfig(format="ply")
    out = lm.build_map(m.run_path, tmp_path / "ply", cfg)
    a = out.load_submap(0)
    b = m.load_submap(0)
    np.testing.assert_array_equal(a.points, b.points)


def test_real_layout_without_truth(exact_map, tmp_path):
    """A run folder with only the RobotCar files (as downloaded): no labels, no truth fields."""
    w, m = exact_map
    root = tmp_path / "robotcar"
    shutil.copytree(m.run_path, root / m.run)
    shutil.copytree(w.path / "models", root / "models")
    shutil.copytree(w.path / "extrinsics", root / "extrinsics")
    out = lm.build_map(root / m.run, tmp_path / "maps")
    sm = out.load_submap(0)
    assert (sm.labels == classes.UNKNOWN).all() and sm.true_points is None
    np.testing.assert_array_equal(sm.points, m.load_submap(0).points)


def test_bad_input(exact_map, tmp_path):
    w, m = exact_map
    root = tmp_path / "bad"
    shutil.copytree(m.run_path, root / m.run)
    shutil.copytree(w.path / "models", root / "models")
    shutil.copytree(w.path / "extrinsics", root / "extrinsics")
    scans = sorted((root / m.run / "lms_front").glob("*.bin"))
    victim = scans[len(scans) // 2]
    victim.write_bytes(victim.read_bytes()[:-7])
    with pytest.raises(DataFormatError, match=victim.name):
        lm.build_map(root / m.run, tmp_path / "out1")
    shutil.rmtree(root / "extrinsics")
    with pytest.raises(MissingFileError, match="extrinsics"):
        lm.build_map(root / m.run, tmp_path / "out2")
    with pytest.raises(MissingFileError):
        lm.build_map(tmp_path / "nowhere")


def test_scans_outside_ins_range_are_skipped_with_a_warning(exact_map, tmp_path):
    w, m = exact_map
    root = tmp_path / "early"
    shutil.copytree(m.run_path, root / m.run)
    shutil.copytree(w.path / "models", root / "models")
    shutil.copytree(w.path / "extrinsics", root / "extrinsics")
    ts_file = root / m.run / "lms_front.timestamps"
    lines = ts_file.read_text().splitlines()
    first = int(lines[0].split()[0])
    early = first - 10_000_000
    (root / m.run / "lms_front" / f"{first}.bin").rename(root / m.run / "lms_front" / f"{early}.bin")
    ts_file.write_text("\n".join([f"{early} 1"] + lines[1:]) + "\n")
    with pytest.warns(MMNWarning, match="outside the INS"):
        lm.build_map(root / m.run, tmp_path / "out")


def test_cli(exact_map, capsys):
    with pytest.raises(SystemExit):
        lm.main(["--help"])
    assert "ground" in capsys.readouterr().out
    w, m = exact_map
    assert lm.main(["--world", str(w.path)]) == 0
    assert "submaps" in capsys.readouterr().out


def test_ground_removal_comparison_colours_each_point_by_agreement(exact_map):
    import matplotlib

    matplotlib.use("Agg")
    from mmn.errors import ConfigError

    w, m = exact_map
    sm = m.load_submap(1)
    local = np.zeros(len(sm.all_points), bool)
    local[len(sm.points):] = True
    plane = lm.remove_ground(sm.all_points, sm.up, lm.MapConfig(ground="plane"))
    fig = lm.plot_ground_removal_comparison(sm, {"plane": plane, "local": local}, max_points=len(sm.all_points))
    side = fig.axes[0]
    counts = {c.get_label().rsplit(" (", 1)[0]: int(c.get_label().rsplit("(", 1)[1].rstrip(")").replace(",", ""))
              for c in side.collections}
    assert counts == {"removed by both": int((plane & local).sum()), "kept by both": int((~plane & ~local).sum()),
                      "removed by plane only": int((plane & ~local).sum()),
                      "removed by local only": int((~plane & local).sum())}
    assert sum(counts.values()) == len(sm.all_points)
    with pytest.raises(ConfigError, match="exactly two"):
        lm.plot_ground_removal_comparison(sm, {"plane": plane})
    with pytest.raises(ConfigError, match="shape"):
        lm.plot_ground_removal_comparison(sm, {"plane": plane[:-1], "local": local})
    matplotlib.pyplot.close("all")
