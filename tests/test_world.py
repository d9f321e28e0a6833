"""Tests of the simulated RobotCar rig (mmn.world) against the world's own ground truth.

A few very short worlds (60 m of the tiny city, 64x64 images) are generated once per session.
"""

from __future__ import annotations

import hashlib
import math
import warnings
import shutil
from pathlib import Path

import numpy as np
import pytest

from mmn.errors import MMNWarning

from mmn import classes, configs, world as W
from mmn.cli import main as mmn_cli
from mmn.errors import ConfigError, DataFormatError, MissingFileError
from mmn.geometry import invert_se3, transform_points
from mmn.world_comparison import compare_worlds
from mmn.robotcar import (BAYER_PATTERNS, RobotCarRun, demosaic, read_ins, read_lms_scan, read_raw_image,
                          read_timestamps)

SHORT = dict(preset="tiny", seed=3, runs=2, drive_route_length_m=60.0, camera_size=64,
             camera_rate_hz=3.0, scene_crop_m=80.0)


def _hashes(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="session")
def short_world(tmp_path_factory):
    out = tmp_path_factory.mktemp("world") / "short"
    return W.generate_world(out, workers=1, show_progress=False, **SHORT)


@pytest.fixture(scope="session")
def exact_world(tmp_path_factory):
    """One traversal without INS error (gps/ins.csv holds the true poses)."""
    out = tmp_path_factory.mktemp("world") / "exact"
    return W.generate_world(out, preset="tiny", seed=5, runs=1, ins_error=False, workers=1,
                            drive_route_length_m=40.0, camera_size=64, camera_rate_hz=3.0,
                            scene_crop_m=80.0, show_progress=False)


# ------------------------------------------------------------------------------ layout, readers
def test_layout_and_world_api(short_world):
    w = short_world
    assert len(w.runs) == 2 and w.test_run == w.runs[-1] and w.train_runs == w.runs[:-1]
    assert w.preset == "tiny" and w.seed == 3
    assert sorted(w.runs) == w.runs  # names are start times, increasing with the index
    for name in ("mono_left.txt", "mono_left_distortion_lut.bin", "mono_right.txt",
                 "mono_right_distortion_lut.bin"):
        assert (w.path / "models" / name).is_file()
    for s in ("stereo", "lms_front", "ins", "mono_left", "mono_right"):
        assert (w.path / "extrinsics" / f"{s}.txt").is_file()
    for name in w.runs:
        run = w.run(name)
        assert isinstance(run, RobotCarRun) and run.cameras == ["mono_left", "mono_right"]
        gt = w.truth(name)
        assert gt.conditions["run"] == name
        assert gt.conditions["test_run"] == (name == w.test_run)
        for f in ("ins_true.csv", "conditions.json", "scene.npz", "lms_front_labels.npz",
                  "complete.json"):
            assert (gt.path / f).is_file()
        # every timestamp has its file, and nothing else is there
        lidar = run.timestamps("lms_front")
        assert sorted(p.name for p in (run.path / "lms_front").iterdir()) == \
            sorted(f"{t}.bin" for t in lidar)
        for cam in run.cameras:
            ts = run.timestamps(cam)
            assert sorted(p.name for p in (run.path / cam).iterdir()) == sorted(f"{t}.png" for t in ts)
            assert len(list((gt.path / cam).iterdir())) == 2 * len(ts)


def test_conditions_differ_between_traversals(short_world):
    c = [short_world.truth(r).conditions for r in short_world.runs]
    assert c[0]["name"] != c[1]["name"]
    assert c[0]["traversal_seed"] != c[1]["traversal_seed"]
    assert c[0]["season"] != c[1]["season"]


def test_timestamps_increasing_and_inside_ins(short_world):
    for name in short_world.runs:
        run = short_world.run(name)
        t0, t1 = run.ins.time_range
        assert np.all(np.diff(run.ins.timestamps) > 0)
        dt = np.diff(run.ins.timestamps)
        assert abs(np.median(dt) - 20000) < 500                      # 50 Hz
        for sensor, rate in (("lms_front", 50.0), ("mono_left", 3.0), ("mono_right", 3.0)):
            ts = run.timestamps(sensor)
            assert np.all(np.diff(ts) > 0), sensor
            assert ts[0] > t0 and ts[-1] < t1, sensor
            assert abs(np.median(np.diff(ts)) - 1e6 / rate) < 1000, sensor
        # each sensor has its own clock: the lidar and camera stamps are not the INS stamps
        assert not np.isin(run.timestamps("lms_front"), run.ins.timestamps).all()


def test_round_trips_exact(short_world):
    """What the readers return is exactly what the simulator produced (poses to the files' 6 decimals, data bitwise)."""
    w = short_world
    cfg = w.world_config
    city = W._build_city(cfg, w.seed)
    conds = W.plan_conditions(cfg, w.seed)
    i = 1
    plan = W.plan_run(city, cfg, conds[i], w.seed, i)
    run, gt = w.run(plan.name), w.truth(plan.name)
    # poses
    from mmn.geometry import xyzrpy_from_se3
    from mmn.robotcar import Rig

    T_ins = plan.trajectory.poses(plan.seconds(plan.ins_timestamps)) @ \
        Rig.sdk().T_vehicle_sensor["ins"]
    true = xyzrpy_from_se3(T_ins)
    true[:, :3] += W.ORIGIN_NED
    np.testing.assert_array_equal(gt.ins_true.timestamps, plan.ins_timestamps)
    assert np.abs(gt.ins_true.xyzrpy - true).max() <= 5e-7 + 1e-9     # ins.csv's 6 decimals
    err = W.ins_error(cfg.ins_error, plan.seconds(plan.ins_timestamps), w.seed, i)
    meas = true + err
    meas[:, 5] = W.wrap_angle(meas[:, 5])
    assert np.abs(run.ins.xyzrpy - meas).max() <= 5e-7 + 1e-9
    # scans, bitwise
    scene, rc = gt.scene_mesh(), gt.raycasting_scene()    # the sensors render the saved scene
    full = city.scene(i, plan.conditions.season_value, plan.conditions.traversal_seed)
    xy = plan.trajectory.poses(np.linspace(0, plan.trajectory.duration_s, 200))[:, :2, 3]
    cropped = W.crop_scene(full, xy, cfg.scene_crop_m)
    np.testing.assert_array_equal(scene.triangles, cropped.triangles)
    np.testing.assert_array_equal(scene.tri_class, cropped.tri_class)
    assert np.abs(scene.vertices - cropped.vertices).max() <= 5e-7 + 1e-8   # saved to the micrometre
    T_vl, T_vc = W._rig_local()
    ks = [0, 57, plan.lidar_timestamps.size - 1]
    T = plan.trajectory.poses(plan.seconds(plan.lidar_timestamps[ks])) @ T_vl
    seeds = [W.derive_seed(w.seed, "lidar", i, k) for k in ks]
    scans = W.simulate_scans(scene, rc, T, cfg.lidar, seeds)
    for k, (xyr, lab) in zip(ks, scans):
        t = plan.lidar_timestamps[k]
        np.testing.assert_array_equal(run.scan(t), xyr)
        np.testing.assert_array_equal(gt.lidar_labels(t), lab)
    # one image, bitwise
    cam = "mono_right"
    k = 2
    ts = plan.camera_timestamps[cam][k]
    T_lc = plan.trajectory.poses(plan.seconds([ts]))[0] @ T_vc[cam]
    raw, cls_map, depth_mm, _ = W.render_image(scene, rc, W._CameraOptics(cam, cfg.camera), T_lc,
                                               W.Lighting.from_conditions(plan.conditions),
                                               W.derive_seed(w.seed, "camera", i, cam, k))
    np.testing.assert_array_equal(run.raw_image(cam, ts), raw)
    np.testing.assert_array_equal(gt.image_class(cam, ts), cls_map)
    d = gt.image_depth(cam, ts)
    np.testing.assert_array_equal(np.nan_to_num(d * 1000.0, nan=0).round().astype(np.uint16),
                                  depth_mm)


def test_images_are_rggb_bayer_and_demosaic(short_world):
    run = short_world.run(short_world.runs[0])
    ts = run.timestamps("mono_left")[1]
    raw = read_raw_image(run.image_path("mono_left", ts))
    assert raw.dtype == np.uint8 and raw.shape == (64, 64)
    rgb = run.image("mono_left", ts)
    assert rgb.shape == (64, 64, 3) and rgb.dtype == np.uint8
    assert 20 < rgb.mean() < 235 and rgb.std() > 5              # exposed, not flat
    m = run.camera_model("mono_left")
    assert m.lut.shape == (2, 64 * 64)
    assert math.isclose(m.fx, 400 * 64 / 1024)


# ------------------------------------------------------------------------------- ground truth
def test_depth_maps_agree_with_scene(short_world):
    """Re-cast pixels of the undistorted image from the true camera pose: same class and depth."""
    w = short_world
    name = w.runs[0]
    run, gt = w.run(name), w.truth(name)
    rc = gt.raycasting_scene()
    tri_class = np.asarray(gt.scene_mesh().tri_class)
    g = np.random.default_rng(0)
    checked = 0
    for cam in run.cameras:
        model = run.camera_model(cam)
        for ts in run.timestamps(cam)[::7]:
            depth, cls_map = gt.image_depth(cam, ts), gt.image_class(cam, ts)
            T = gt.camera_poses(cam, [ts])[0]
            T[:3, 3] -= gt.origin_ned
            uv = g.integers(0, 64, size=(40, 2)).astype(np.float64)
            d_cam = model.rays(uv)
            d = d_cam @ T[:3, :3].T
            t, prim, _ = W._cast(rc, np.broadcast_to(T[:3, 3], d.shape), d, 0)
            r, c = uv[:, 1].astype(int), uv[:, 0].astype(int)
            hit = np.isfinite(t)
            np.testing.assert_array_equal(np.isfinite(depth[r, c]), hit & (t * d_cam[:, 0] < 65.5))
            ok = hit & np.isfinite(depth[r, c])
            assert np.abs(depth[r, c][ok] - t[ok] * d_cam[ok, 0]).max() < 0.01
            same = cls_map[r, c][ok] == tri_class[prim[ok]]
            assert same.mean() >= 0.95
            assert (cls_map[r, c][~hit] == 0).all()
            checked += ok.sum()
    assert checked > 100


def test_lidar_labels_agree_with_surfaces(short_world):
    """Re-cast beams towards every return: the first surface has the labelled class and range."""
    w = short_world
    name = w.runs[1]
    run, gt = w.run(name), w.truth(name)
    rc = gt.raycasting_scene()
    tri_class = np.asarray(gt.scene_mesh().tri_class)
    ts = run.timestamps("lms_front")[::25]
    T = gt.laser_poses(ts)
    agree, n, range_err = 0, 0, []
    for Tk, t in zip(T, ts):
        xyr = run.scan(t)
        lab = gt.lidar_labels(t)
        assert lab.shape == (len(xyr),) and lab.dtype == np.uint8
        assert (lab != 0).all()                                  # a return always hit something
        d_laser = np.c_[xyr[:, :2], np.zeros(len(xyr))]
        r = np.linalg.norm(d_laser, axis=1)
        d = (d_laser / r[:, None]) @ Tk[:3, :3].T
        o = Tk[:3, 3] - gt.origin_ned
        th, prim, _ = W._cast(rc, np.broadcast_to(o, d.shape), d, 0)
        ok = np.isfinite(th)
        agree += (tri_class[prim[ok]] == lab[ok]).sum()
        n += len(lab)
        range_err.append(r[ok] - th[ok])
    range_err = np.concatenate(range_err)
    assert n > 1000
    assert agree / n >= 0.97
    sigma = w.world_config.lidar.range_noise_m
    assert abs(np.std(range_err) - sigma) < 0.4 * sigma          # cm-level range noise as configured
    assert np.all((np.hypot(*run.scan(ts[0])[:, :2].T) >= 0.5))


def test_lidar_points_lie_on_surfaces_without_ins_error(exact_world):
    w = exact_world
    name = w.runs[0]
    run, gt = w.run(name), w.truth(name)
    np.testing.assert_array_equal(run.ins.xyzrpy, gt.ins_true.xyzrpy)
    ts = run.timestamps("lms_front")[::3]
    pts = []
    for Tk, t in zip(run.laser_poses(ts), ts):           # the INS file, as the map builder does
        s = run.scan(t)
        pts.append(transform_points(Tk, np.c_[s[:, :2], np.zeros(len(s))]))
    d = gt.surface_distance(np.concatenate(pts))
    assert np.median(d) <= 0.012 and np.percentile(d, 95) <= 0.04
    # reflectance is in the documented range and varies with the surface
    refl = np.concatenate([run.scan(t)[:, 2] for t in ts[:20]])
    assert refl.min() >= 0 and refl.max() <= 1.5 * w.world_config.lidar.reflectance_scale
    assert refl.std() > 0.02 * w.world_config.lidar.reflectance_scale


def test_lidar_projects_onto_matching_image_depth(short_world):
    """Ties lidar, INS, extrinsics and camera models together: lidar points (true poses) projected
    with the kit's camera model land on pixels whose true depth matches the point's depth."""
    w = short_world
    name = w.runs[0]
    run, gt = w.run(name), w.truth(name)
    lidar_ts = run.timestamps("lms_front")
    errors = []
    for cam in run.cameras:
        model = run.camera_model(cam)
        for ts in run.timestamps(cam)[2:-2:4]:
            near = lidar_ts[np.abs(lidar_ts - ts) < 2_000_000][::2]
            scans = [run.scan(t) for t in near]
            pts = np.concatenate([transform_points(T, np.c_[s[:, :2], np.zeros(len(s))])
                                  for T, s in zip(gt.laser_poses(near), scans)])
            T_cam = gt.camera_poses(cam, [ts])[0]
            uv, z, vis = model.project(transform_points(invert_se3(T_cam), pts), (64, 64))
            px = np.clip(np.round(uv[vis]).astype(int), 0, 63)
            d = gt.image_depth(cam, ts)[px[:, 1], px[:, 0]]
            ok = np.isfinite(d)
            errors.append(np.abs(d[ok] - z[vis][ok]))
    errors = np.concatenate(errors)
    assert errors.size > 500
    assert np.median(errors) < 0.05


def test_ins_error_statistics(short_world):
    w = short_world
    cfg = w.world_config.ins_error
    name = w.runs[0]
    err = w.run(name).ins.xyzrpy - w.truth(name).ins_true.xyzrpy
    err[:, 5] = W.wrap_angle(err[:, 5])
    # the white noise shows in sample-to-sample differences (the drift barely moves in 20 ms)
    white = np.std(np.diff(err, axis=0), axis=0) / math.sqrt(2)
    assert white[:3] == pytest.approx([cfg.position_noise_m] * 3, rel=0.2)
    assert white[5] == pytest.approx(math.radians(cfg.heading_noise_deg), rel=0.2)
    assert white[3] == pytest.approx(math.radians(cfg.attitude_noise_deg), rel=0.2)
    # the drift process: ensemble statistics of the generator over many traversals
    t = np.arange(0, max(150.0, 2.5 * cfg.position_drift_tau_s), 0.02)   # spans the correlation time
    e = np.stack([W.ins_error(cfg, t, 0, k) for k in range(150)])
    std = e[:, ::500].std(axis=0).mean(axis=0)         # per component, averaged over time
    expect_pos = math.hypot(cfg.position_drift_m, cfg.position_noise_m)
    assert std[0] == pytest.approx(expect_pos, rel=0.15)
    assert std[5] == pytest.approx(math.radians(math.hypot(cfg.heading_drift_deg,
                                                           cfg.heading_noise_deg)), rel=0.15)
    lag = int(cfg.position_drift_tau_s / 0.02)
    corr = np.mean(e[:, :-lag, 0] * e[:, lag:, 0]) / np.mean(e[:, :, 0] ** 2)
    assert corr == pytest.approx(math.exp(-1), abs=0.1)
    off = W.ins_error(W.InsErrorConfig(enabled=False), t, 0, 0)
    assert not off.any()


# ------------------------------------------------------------------------- determinism, resume
def test_deterministic_across_worker_counts(short_world, tmp_path):
    other = W.generate_world(tmp_path / "again", workers=2, show_progress=False, **SHORT)
    assert _hashes(other.path) == _hashes(short_world.path)


def test_resume_redoes_a_partial_traversal(short_world, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(short_world.path, copy)
    before = _hashes(copy)
    name = W.World(copy).runs[1]
    (copy / "ground_truth" / name / "complete.json").unlink()
    (copy / "world.json").unlink()
    run_dir = copy / name
    for p in list((run_dir / "mono_left").iterdir())[:3] + list((run_dir / "lms_front").iterdir())[:5]:
        p.unlink()
    (run_dir / "mono_right.timestamps").unlink()
    (run_dir / "lms_front" / ".123.tmp.bin").write_bytes(b"half")   # a killed writer's leftover
    resumed = W.generate_world(copy, workers=1, show_progress=False, **SHORT)
    assert resumed.report.generated == [name]
    assert resumed.report.skipped == [W.World(copy).runs[0]]
    assert _hashes(copy) == before


def test_refuses_other_settings_and_foreign_folders(short_world, tmp_path):
    with pytest.raises(ConfigError):
        W.generate_world(short_world.path, preset="tiny", seed=4, runs=2, workers=1,
                         show_progress=False)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(ConfigError):
        W.generate_world(foreign, preset="tiny", workers=1, show_progress=False)
    with pytest.raises(ConfigError):
        W.generate_world(foreign, preset="tiny", workers=1, overwrite=True, show_progress=False)
    assert (foreign / "notes.txt").exists()
    with pytest.raises(ConfigError):
        configs.get("world", "huge")
    with pytest.raises(ConfigError):
        configs.get("world", "tiny", camera_sise=3)
    with pytest.raises(MissingFileError):
        W.World(tmp_path / "nowhere")
    with pytest.raises(MissingFileError):
        short_world.run("1999-01-01-00-00-00")


# ------------------------------------------------------------------------------ camera model
def test_distortion_lut_is_inverted_by_the_renderer():
    cfg = W.CameraConfig(size=128)
    m = W.camera_model("mono_left", cfg)
    # undistorted pixel -> LUT gives distorted (u, v); the renderer's inverse maps it back
    xd = (m.lut[0] - m.cx) / m.fx
    yd = (m.lut[1] - m.cy) / m.fy
    xu, yu = W._undistort_normalised(xd, yd, cfg)
    c, r = np.meshgrid(np.arange(128.0), np.arange(128.0))
    assert np.abs(xu * m.fx + m.cx - c.ravel()).max() < 1e-6
    assert np.abs(yu * m.fy + m.cy - r.ravel()).max() < 1e-6
    # mild: at most a few percent of the image side, and every LUT entry inside the raw image
    shift = np.hypot(m.lut[0] - c.ravel(), m.lut[1] - r.ravel())
    assert 0 < shift.max() < 0.06 * 128
    assert m.lut.min() >= -0.5 and m.lut.max() <= 127.5
    full = W.camera_model("mono_right", W.CameraConfig(size=1024))
    assert (full.fx, full.cx, full.cy) == (400.0, 502.503754, 490.259033)


def test_fisheye_lens_is_undistorted_by_its_lut(short_world):
    """An equidistant (~180 deg) lens: its LUT lies far from the identity, as the real RobotCar
    mono cameras' does, and undistorting its raw image with that LUT (what the pipeline does)
    gives the image a pinhole camera at the same pose renders, aligned to the pixel."""
    import dataclasses

    w = short_world
    cfg = w.world_config
    plan = W.plan_run(W._build_city(cfg, w.seed), cfg, W.plan_conditions(cfg, w.seed)[0], w.seed, 0)
    gt = w.truth(plan.name)
    scene, rc = gt.scene_mesh(), gt.raycasting_scene()
    cam = "mono_left"
    ts = plan.camera_timestamps[cam][len(plan.camera_timestamps[cam]) // 2]
    T_lc = plan.trajectory.poses(plan.seconds([ts]))[0] @ W._rig_local()[1][cam]
    light = W.Lighting.from_conditions(plan.conditions)
    n = 128
    images = {}
    for lens in ("equidistant", "radial"):
        c = dataclasses.replace(cfg.camera, size=n, lens=lens, distortion_k1=0.0, distortion_k2=0.0,
                                ambient_occlusion=False, reflections=False)
        optics = W._CameraOptics(cam, c)
        raw, cls_map, _, _ = W.render_image(scene, rc, optics, T_lc, light, seed=7)
        rgb = demosaic(raw, BAYER_PATTERNS[cam])
        images[lens] = (rgb, optics.model.undistort(rgb).astype(np.float64).mean(2), cls_map, optics.model)
    rgb, fisheye, cls_f, model = images["equidistant"]
    _, pinhole, cls_p, _ = images["radial"]
    c, r = np.meshgrid(np.arange(float(n)), np.arange(float(n)))
    shift = np.hypot(model.lut[0] - c.ravel(), model.lut[1] - r.ravel())
    assert shift.max() > 0.2 * n                             # far from the identity (the radial: < 6 %)
    assert rgb[:2, :2].mean() < 0.25 * rgb[n // 2 - 4:n // 2 + 4, n // 2 - 4:n // 2 + 4].mean()  # outside 180 deg
    np.testing.assert_array_equal(cls_f, cls_p)              # ground truth in the undistorted grid either way

    def ncc(window, dx, dy):
        a = fisheye[window] - fisheye[window].mean()
        p = np.roll(pinhole, (dy, dx), (0, 1))[window]
        p = p - p.mean()
        return float((a * p).sum() / np.sqrt((a * a).sum() * (p * p).sum()))

    # aligned to the pixel in the textured tiles but a magnified corner or two (a lens model 5 %
    # off in the ray angle leaves most tiles 1-2 px off)
    step, aligned = n // 4, []
    for y0 in range(0, n, step):
        for x0 in range(0, n, step):
            window = (slice(y0 + 2, y0 + step - 2), slice(x0 + 2, x0 + step - 2))
            if pinhole[window].std() < 8:
                continue
            scores = {(dx, dy): ncc(window, dx, dy) for dx in range(-2, 3) for dy in range(-2, 3)}
            aligned.append(max(scores, key=scores.get))
    assert len(aligned) >= 8 and sum(a == (0, 0) for a in aligned) >= 0.75 * len(aligned), aligned
    # and exactly: over the central 90 % of the undistorted image, the ray the renderer casts where
    # the LUT samples the raw image (interpolated as the undistortion interpolates) is the pinhole
    # ray of the pixel, far within 1 px
    import cv2

    fish = W._CameraOptics(cam, dataclasses.replace(cfg.camera, size=n, lens="equidistant"))
    rays = np.zeros((n * n, 3), np.float32)
    rays[fish.canvas_index] = fish.canvas_rays[0]
    rays = rays.reshape(n, n, 3)
    lut_u, lut_v = (a.reshape(n, n).astype(np.float32) for a in model.lut)
    d = np.stack([cv2.remap(rays[..., k], lut_u, lut_v, cv2.INTER_LINEAR) for k in range(3)], -1)
    u = model.fx * d[..., 1] / d[..., 0] + model.cx
    v = model.fy * d[..., 2] / d[..., 0] + model.cy
    central = (np.abs(c - (n - 1) / 2) <= 0.45 * n) & (np.abs(r - (n - 1) / 2) <= 0.45 * n)
    err = np.hypot(u - c, v - r)[central]
    assert err.max() < 0.1, err.max()


def test_rig_geometry():
    """The LMS sits ~0.5 m above the road with a near-vertical lateral scan plane (push-broom)."""
    T_vl, T_vc = W._rig_local()
    h = W.DriveConfig().vehicle_height_m
    assert 0.35 < h - T_vl[2, 3] < 0.65
    normal = T_vl[:3, 2]                                   # laser z: normal of the scan plane
    assert abs(normal[0]) > 0.95                           # plane faces forward: lateral & vertical
    assert T_vc["mono_left"][1, 3] < -0.4 and T_vc["mono_right"][1, 3] > 0.4
    assert T_vc["mono_left"][1, 0] < -0.8                  # optical axis points left
    assert T_vc["mono_right"][1, 0] > 0.8


def test_sky_depends_on_direction_only():
    cond = W.plan_conditions(configs.get("world", "tiny"), 0)[0]
    light = W.Lighting.from_conditions(cond)
    d = W._unit(np.random.default_rng(1).normal(size=(500, 3)))
    a = W.sky_radiance(d, light)
    assert np.isfinite(a).all() and (a >= 0).all()
    np.testing.assert_array_equal(a, W.sky_radiance(d.copy(), light))
    dusk = [c for c in W.plan_conditions(configs.get("world", "small"), 0)
            if c.name == "dusk"][0]
    assert 1 < dusk.sun_elevation_deg < 6
    ld = W.Lighting.from_conditions(dusk)
    assert ld.sun_rgb[0] > 2 * ld.sun_rgb[2]                # low sun is warm
    assert ld.sky_ambient_rgb.sum() < light.sky_ambient_rgb.sum()


def test_trajectory_is_smooth_and_in_lane():
    cfg = configs.get("world", "tiny")
    city = W._build_city(cfg, 0)
    cond = W.plan_conditions(cfg, 0)[0]
    traj = W.plan_trajectory(city, cfg, cond, 0, 0)
    t = np.linspace(0, traj.duration_s, 4000)
    T = traj.poses(t)
    v = np.linalg.norm(np.gradient(T[:, :3, 3], t, axis=0), axis=1)
    assert 2.0 <= v.min() and v.max() <= 11.0
    acc = np.gradient(v, t)
    assert np.abs(acc[20:-20]).max() < 3.0
    # height above the road ~ vehicle height
    z_road = city.ground_down(T[:, :2, 3])
    h = z_road - T[:, 2, 3]
    assert np.abs(h - cfg.drive.vehicle_height_m).max() < 0.1
    # yaw follows the direction of travel
    heading = np.arctan2(np.gradient(T[:, 1, 3]), np.gradient(T[:, 0, 3]))
    yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
    dyaw = np.angle(np.exp(1j * (heading - yaw)))
    assert np.abs(dyaw[5:-5]).max() < math.radians(3)


# ----------------------------------------------------------------------------------- the CLI
def test_cli_help_and_summary(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        W.main(["--help"])
    assert e.value.code == 0
    assert "--no-ins-error" in capsys.readouterr().out
    (tmp_path / "cli").mkdir()
    (tmp_path / "cli" / "README.md").write_text("how this world was made")   # allowed, and kept
    rc = W.main(["--world-preset", "fixture", "--seed", "1", "--out", str(tmp_path / "cli"),
                 "--route-length", "20", "--camera-size", "32", "--workers", "1", "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "1 runs" in out and "scans" in out and "(test run)" in out
    assert W.World(tmp_path / "cli").world_config.camera.size == 32
    rc = W.main(["--preset", "fixture", "--seed", "2", "--out", str(tmp_path / "cli"),
                 "--route-length", "15", "--camera-size", "32", "--workers", "1", "--no-progress",
                 "--overwrite"])
    assert rc == 0 and W.World(tmp_path / "cli").seed == 2
    assert (tmp_path / "cli" / "README.md").read_text() == "how this world was made"


def test_ensure_world_reuses(tmp_path, monkeypatch):
    monkeypatch.setenv("MMN_DATA_ROOT", str(tmp_path))
    w = W.ensure_world("fixture", 2, workers=1, drive_route_length_m=20.0, camera_size=32,
                       show_progress=False)
    assert w.path == tmp_path / "worlds" / "fixture-seed2"
    stamp = (w.path / "world.json").stat().st_mtime_ns
    with warnings.catch_warnings():
        warnings.simplefilter("error")      # the same settings: reused silently
        same = W.ensure_world("fixture", 2, workers=1, drive_route_length_m=20.0, camera_size=32)
    assert same.path == w.path
    # other settings (here the plain preset): the cached world is reused, with a warning
    with pytest.warns(MMNWarning, match="other 'fixture' preset settings"):
        again = W.ensure_world("fixture", 2, workers=1)
    assert again.path == w.path and (w.path / "world.json").stat().st_mtime_ns == stamp


# ----------------------------------------------------------------------------------- fixture
FIXTURE = Path(__file__).resolve().parent.parent / "data" / "fixture"


def test_fixture_is_a_readable_world():
    w = W.World(FIXTURE)
    run = w.run(w.runs[0])
    ts = run.timestamps("lms_front")
    assert run.scan(ts[0]).shape[1] == 3
    assert run.image("mono_left", run.timestamps("mono_left")[0]).ndim == 3
    size = sum(p.stat().st_size for p in FIXTURE.rglob("*") if p.is_file())
    assert size < 6e6


PORTABLE = ("ins.csv", "ins_true.csv", "scene.npz", ".json", ".timestamps", "models/",
            "extrinsics/")   # written at fixed precision: the same bytes whatever the CPU


def _regenerate_fixture(out: Path) -> "W.World":
    meta = W.World(FIXTURE).meta
    return W.generate_world(out, preset=meta["preset"], seed=meta["seed"], workers=1,
                            show_progress=False)


@pytest.fixture(scope="session")
def regenerated_fixture(tmp_path_factory):
    """data/fixture made again by its recorded command (data/fixture/README.md), on this machine."""
    return _regenerate_fixture(tmp_path_factory.mktemp("fixture") / "again")


def test_fixture_matches_its_command(regenerated_fixture):
    """The committed fixture is what its recorded command makes, within the stated tolerances of
    mmn.world_comparison (the fixture may have been made on another CPU)."""
    report = compare_worlds(FIXTURE, regenerated_fixture.path)
    assert report.ok, "data/fixture is stale: re-run the command in data/fixture/README.md\n" + \
        report.table()
    assert {c.what for c in report.checks} >= {
        "ins position (m)", "scan returns off (all files)", "image pixels off (all files)",
        "class pixels off (all files)", "depth pixels off (all files)", "lidar labels off (all files)",
        "scene positions (m)", "json numbers (share of limit)", "distortion LUT (px)"}


def test_last_bit_differences_change_no_portable_file(regenerated_fixture, tmp_path, monkeypatch):
    """Another CPU's math, simulated: the true poses and the scene's vertices perturbed at the
    1e-12 level. The fixed-precision files keep their bytes and the world still matches."""
    g = np.random.default_rng(12)
    poses = W.Trajectory.poses

    def perturbed_poses(self, t):
        T = poses(self, t).copy()
        T[:, :3, 3] *= 1.0 + 1e-12 * g.standard_normal((len(T), 3))
        T[:, :3, :3] += 1e-12 * g.standard_normal((len(T), 3, 3))
        return T

    crop = W.crop_scene

    def perturbed_crop(*args, **kwargs):
        scene = crop(*args, **kwargs)
        scene.vertices *= 1.0 + 1e-12 * g.standard_normal(scene.vertices.shape)
        return scene

    monkeypatch.setattr(W.Trajectory, "poses", perturbed_poses)
    monkeypatch.setattr(W.generation, "crop_scene", perturbed_crop)   # where generate_world looks
    again = _regenerate_fixture(tmp_path / "perturbed")
    report = compare_worlds(FIXTURE, again.path)
    assert report.ok, report.table()
    mine, theirs = _hashes(regenerated_fixture.path), _hashes(again.path)
    portable = [k for k in mine if any(p in k for p in PORTABLE)]
    assert len(portable) >= 8 and all(mine[k] == theirs[k] for k in portable), \
        [k for k in portable if mine[k] != theirs[k]]


def _edit_scan(path: Path) -> None:
    xyr = read_lms_scan(path)
    xyr[:, :2] *= 1.001                          # a 0.1 % range scale: 9 mm at 9 m
    xyr.tofile(path)


def _edit_image(path: Path) -> None:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(path), np.clip(img.astype(np.int64) + 3, 0, 255).astype(img.dtype))


def _edit_depth(path: Path) -> None:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    img[-20:, :20] = np.where(img[-20:, :20] > 0, img[-20:, :20] + 10, 0)   # 1 cm, a lower corner
    cv2.imwrite(str(path), img)


def _edit_ins(path: Path) -> None:
    lines = path.read_text().splitlines()
    cols = lines[5].split(",")
    cols[5] = f"{float(cols[5]) + 0.001:.6f}"          # northing of one row, 1 mm
    lines[5] = ",".join(cols)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("what, edit, failing", [
    ("ins.csv", _edit_ins, "ins position (m)"),
    ("scan", _edit_scan, "scan returns off (per file)"),
    ("image", _edit_image, "image pixels off (per file)"),
    ("depth", _edit_depth, "depth pixels off (per file)"),
])
def test_fixture_comparison_catches_real_errors(tmp_path, what, edit, failing):
    copy = tmp_path / "fixture"
    shutil.copytree(FIXTURE, copy)
    w = W.World(copy)
    run = w.run(w.runs[0])
    path = {"ins.csv": run.path / "gps" / "ins.csv",
            "scan": run.scan_path(run.timestamps("lms_front")[40]),
            "image": run.image_path("mono_left", run.timestamps("mono_left")[3]),
            "depth": w.truth(w.runs[0]).path / "mono_right" /
            f"{run.timestamps('mono_right')[2]}_depth.png"}[what]
    edit(path)
    report = compare_worlds(FIXTURE, copy)
    assert not report.ok
    assert failing in {c.what for c in report.failures}
    assert {c.worst for c in report.failures} <= {str(path.relative_to(copy)), ""}   # "" pooled


def test_fixture_comparison_reports_missing_files_and_bad_input(tmp_path, capsys):
    copy = tmp_path / "fixture"
    shutil.copytree(FIXTURE, copy)
    run = W.World(copy).run(W.World(copy).runs[0])
    gone = run.scan_path(run.timestamps("lms_front")[0])
    gone.unlink()
    report = compare_worlds(FIXTURE, copy)
    assert not report.ok and report.missing == [str(gone.relative_to(copy))] and not report.extra
    assert mmn_cli(["compare", str(FIXTURE), str(copy)]) == 1
    assert "DIFFERENT" in capsys.readouterr().out
    gone.write_bytes(b"\0" * 25)                           # a truncated scan: named in the error
    with pytest.raises(DataFormatError, match=gone.name):
        compare_worlds(FIXTURE, copy)
    with pytest.raises(MissingFileError):
        compare_worlds(FIXTURE, tmp_path / "nowhere")
