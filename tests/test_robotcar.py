"""RobotCar readers and writers: exact round trips, correct interpolation, clear errors on bad input."""

import numpy as np
import pytest

from mmn import geometry as g
from mmn import robotcar as rc
from mmn.errors import DataFormatError, MissingFileError, MMNError, OutOfRangeError

T0 = 1_403_774_082_455_460


@pytest.fixture
def ins_file(tmp_path):
    rng = np.random.default_rng(1)
    ts = T0 + np.arange(50) * 20_000 + rng.integers(0, 500, 50)
    x = np.column_stack([5_735_000 + rng.normal(size=50) * 30, 620_000 + rng.normal(size=50) * 30,
                         rng.normal(size=50), rng.uniform(-0.2, 0.2, (50, 2)), rng.uniform(-3, 3, 50)])
    path = tmp_path / "gps" / "ins.csv"
    rc.write_ins(path, ts, x)
    return path, ts, x


def test_ins_round_trip_to_the_printed_decimals(ins_file):
    path, ts, x = ins_file
    t = rc.read_ins(path)
    np.testing.assert_array_equal(t.timestamps, ts)
    assert np.abs(t.xyzrpy - np.round(x, 6)).max() <= 1e-9      # 6 decimals, as RobotCar prints
    assert 1e-7 < np.abs(t.xyzrpy - x).max() <= 5e-7 + 1e-9
    np.testing.assert_allclose(t.poses, g.se3_from_xyzrpy(x), atol=1e-6)
    row = path.read_text().splitlines()[1].split(",")
    assert [len(v.split(".")[1]) for v in row[2:8]] == [10, 10, 6, 6, 6, 6]
    assert [len(v.split(".")[1]) for v in row[9:]] == [6] * 6
    # the last bits of a CPU's math do not reach the file
    rc.write_ins(path.parent / "again.csv", ts, x + 1e-12 * np.random.default_rng(2).standard_normal(x.shape))
    assert (path.parent / "again.csv").read_bytes() == path.read_bytes()
    assert t.columns["latitude"][0] == pytest.approx(51.75, abs=0.2)  # Oxford
    assert len(t.status) == 50 and t.status[0] == "INS_SOLUTION_GOOD"


def test_interpolation_is_linear_and_slerp_with_true_division(tmp_path):
    # Constant velocity along x and constant yaw rate: the exact pose is known at any time.
    ts = T0 + np.arange(11) * 100_000
    t = (ts - T0) / 1e6
    x = np.column_stack([3.0 * t, np.zeros(11), np.zeros(11), np.zeros(11), np.zeros(11), 0.2 * t])
    rc.write_ins(tmp_path / "ins.csv", ts, x)
    table = rc.read_ins(tmp_path / "ins.csv")
    q = np.array([T0 + 25_000, T0 + 333_333, T0 + 999_999])
    q_copy = q.copy()
    P = table.poses_at(q)
    np.testing.assert_array_equal(q, q_copy)  # arguments are never modified
    tq = (q - T0) / 1e6
    np.testing.assert_allclose(P[:, 0, 3], 3.0 * tq, atol=1e-9)  # not floored to the lower row
    np.testing.assert_allclose(g.rpy_from_rotation(P[:, :3, :3])[:, 2], 0.2 * tq, atol=1e-9)
    # Endpoints are inside the range; relative poses are relative to the origin time.
    rel = table.poses_at([ts[3], ts[5]], origin_timestamp=int(ts[3]))
    np.testing.assert_allclose(rel[0], np.eye(4), atol=1e-12)
    assert table.poses_at([ts[0], ts[-1]]).shape == (2, 4, 4)


def test_ins_out_of_range_names_file(ins_file):
    path, ts, _ = ins_file
    t = rc.read_ins(path)
    with pytest.raises(OutOfRangeError, match="ins.csv"):
        t.poses_at([ts[-1] + 1])
    with pytest.raises(OutOfRangeError):
        t.poses_at([ts[0] - 1_000_000])


@pytest.mark.parametrize("corrupt, match", [
    (lambda lines: ["timestamp,northing,easting"] + lines[1:], "wrong header"),
    (lambda lines: lines[:1] + [lines[2], lines[1]] + lines[3:], "non-monotonic"),
    (lambda lines: lines[:5] + [lines[5].replace(lines[5].split(",")[5], "nan", 1)] + lines[6:], "NaN"),
    (lambda lines: lines[:-1] + [lines[-1][:20]], "fields"),
    (lambda lines: lines[:1], "at least 2 rows"),
    (lambda lines: [], "empty"),
    (lambda lines: lines[:3] + [lines[3].replace(lines[3].split(",")[12], "abc", 1)] + lines[4:],
     "not numeric"),
])
def test_ins_bad_input(ins_file, corrupt, match):
    path = ins_file[0]
    lines = path.read_text().splitlines()
    path.write_text("\n".join(corrupt(lines)) + "\n")
    with pytest.raises(DataFormatError, match=match) as e:
        rc.read_ins(path)
    assert str(path) in str(e.value)


def test_missing_files_are_clear(tmp_path):
    for reader, name in [(rc.read_ins, "ins.csv"), (rc.read_timestamps, "x.timestamps"),
                         (rc.read_lms_scan, "1.bin"), (rc.read_raw_image, "1.png"),
                         (rc.read_extrinsics, "ins.txt")]:
        with pytest.raises(MissingFileError, match=name):
            reader(tmp_path / name)
    with pytest.raises(MissingFileError, match="mono_left.txt"):
        rc.read_camera_model(tmp_path, "mono_left")
    with pytest.raises(MissingFileError):
        rc.RobotCarRun(tmp_path / "no-such-run")


def test_timestamps_round_trip_and_errors(tmp_path):
    ts = T0 + np.arange(10) * 12_345
    p = tmp_path / "lms_front.timestamps"
    rc.write_timestamps(p, ts)
    assert p.read_text().splitlines()[0] == f"{T0} 1"
    got, chunks = rc.read_timestamps(p, return_chunks=True)
    np.testing.assert_array_equal(got, ts)
    assert (chunks == 1).all()
    p.write_text(f"{T0} 1\n{T0 - 5} 1\n")
    with pytest.raises(DataFormatError, match="non-monotonic"):
        rc.read_timestamps(p)
    p.write_text(f"{T0} 1 7\n")
    with pytest.raises(DataFormatError, match="fields"):
        rc.read_timestamps(p)
    p.write_text("")
    with pytest.raises(DataFormatError, match="no timestamps"):
        rc.read_timestamps(p)
    p.write_text("12.5 1\n")
    with pytest.raises(DataFormatError, match="integers"):
        rc.read_timestamps(p)


def test_scan_round_trip_bitwise_and_errors(tmp_path):
    rng = np.random.default_rng(2)
    scan = rng.normal(size=(541, 3)) * 10
    p = tmp_path / "lms_front" / f"{T0}.bin"
    rc.write_lms_scan(p, scan)
    assert p.read_bytes() == scan.astype("<f8").tobytes()
    np.testing.assert_array_equal(rc.read_lms_scan(p), scan)
    p.write_bytes(scan.astype("<f8").tobytes()[:-5])
    with pytest.raises(DataFormatError, match="multiple of 24"):
        rc.read_lms_scan(p)
    bad = scan.copy()
    bad[7, 1] = np.nan
    rc.write_lms_scan(p, bad)
    with pytest.raises(DataFormatError, match="NaN"):
        rc.read_lms_scan(p)


def test_bayer_round_trip_and_demosaic(tmp_path):
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (64, 48, 3), dtype=np.uint8)
    p = tmp_path / "mono_left" / f"{T0}.png"
    rc.write_raw_image(p, rgb, "rggb")
    raw = rc.read_raw_image(p)
    np.testing.assert_array_equal(raw, rc.mosaic(rgb, "rggb"))  # bitwise
    assert raw[0, 0] == rgb[0, 0, 0] and raw[0, 1] == rgb[0, 1, 1] and raw[1, 1] == rgb[1, 1, 2]
    # Demosaicing a uniform colour gives it back exactly, for every pattern.
    flat = np.empty((16, 16, 3), np.uint8)
    flat[...] = (210, 90, 40)
    for pattern in ("rggb", "gbrg", "grbg", "bggr"):
        out = rc.demosaic(rc.mosaic(flat, pattern), pattern)
        np.testing.assert_array_equal(out[2:-2, 2:-2], flat[2:-2, 2:-2])
    # A smooth image is recovered closely.
    yy, xx = np.mgrid[0:64, 0:64]
    smooth = np.stack([xx * 3, yy * 3, 255 - (xx + yy) * 1.5], -1).clip(0, 255).astype(np.uint8)
    err = np.abs(rc.demosaic(rc.mosaic(smooth, "rggb"), "rggb").astype(int) - smooth)[2:-2, 2:-2]
    assert err.max() <= 2


def test_truncated_or_wrong_images(tmp_path):
    p = tmp_path / "a.png"
    rc.write_raw_image(p, np.zeros((32, 32, 3), np.uint8))
    p.write_bytes(p.read_bytes()[:40])
    with pytest.raises(DataFormatError, match="a.png"):
        rc.read_raw_image(p)
    import cv2

    cv2.imwrite(str(p), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(DataFormatError, match="single-channel"):
        rc.read_raw_image(p)


def _lut_for(h, w, k1=-0.05, fx=100.0, cx=None, cy=None):
    cx = (w - 1) / 2 if cx is None else cx
    cy = (h - 1) / 2 if cy is None else cy
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x, y = (u - cx) / fx, (v - cy) / fx
    s = 1 + k1 * (x * x + y * y)
    return np.stack([(x * s * fx + cx).ravel(), (y * s * fx + cy).ravel()])


def test_camera_model_round_trip_projection_and_undistortion(tmp_path):
    h, w = 64, 80
    model = rc.CameraModel("mono_left", 100.0, 100.0, 39.5, 31.5, lut=_lut_for(h, w))
    rc.write_camera_model(tmp_path, model)
    m = rc.read_camera_model(tmp_path, "mono_left")
    assert (m.fx, m.fy, m.cx, m.cy) == (100.0, 100.0, 39.5, 31.5)
    np.testing.assert_array_equal(m.G_camera_image, rc.G_CAMERA_IMAGE)
    np.testing.assert_array_equal(m.lut, model.lut)
    # A point straight ahead (camera x forward) lands on the principal point; right is +u, down is +v.
    uv, depth, vis = m.project(np.array([[10.0, 0, 0], [10.0, 1.0, 0], [10.0, 0, 1.0], [-5, 0, 0]]),
                               (h, w))
    np.testing.assert_allclose(uv[0], [39.5, 31.5])
    assert uv[1, 0] > 39.5 and uv[2, 1] > 31.5
    np.testing.assert_allclose(depth[:3], 10.0)
    assert vis.tolist() == [True, True, True, False]
    # rays() inverts project().
    d = m.rays(uv[:3])
    np.testing.assert_allclose(d, np.array([[10.0, 0, 0], [10, 1, 0], [10, 0, 1]]) /
                               np.linalg.norm([[10.0, 0, 0], [10, 1, 0], [10, 0, 1]], axis=1)[:, None])
    # Undistortion samples the raw image where the LUT says.
    raw = (np.arange(h * w) % 251).reshape(h, w).astype(np.uint8)
    und = m.undistort(raw, interpolation="nearest")
    r, c = 5, 7
    k = r * w + c
    assert und[r, c] == raw[int(round(m.lut[1, k])), int(round(m.lut[0, k]))]
    with pytest.raises(DataFormatError, match="LUT"):
        m.undistort(np.zeros((10, 10), np.uint8))


def test_camera_model_bad_input(tmp_path):
    (tmp_path / "mono_left.txt").write_text("400 400 500\n")
    with pytest.raises(DataFormatError, match="mono_left.txt"):
        rc.read_camera_model(tmp_path, "mono_left")
    rc.write_camera_model(tmp_path, rc.CameraModel("mono_left", 400, 400, 500, 500))
    (tmp_path / "mono_left_distortion_lut.bin").write_bytes(b"\0" * 24)
    with pytest.raises(DataFormatError, match="truncated LUT"):
        rc.read_camera_model(tmp_path, "mono_left")
    (tmp_path / "mono_left_distortion_lut.bin").write_bytes(np.array([np.nan, 1.0]).tobytes())
    with pytest.raises(DataFormatError, match="NaN"):
        rc.read_camera_model(tmp_path, "mono_left")
    (tmp_path / "mono_left.txt").write_text("400 nan 500 500\n" + "\n".join(
        " ".join(str(v) for v in r) for r in rc.G_CAMERA_IMAGE) + "\n")
    with pytest.raises(DataFormatError, match="NaN"):
        rc.read_camera_model(tmp_path, "mono_left")


def test_extrinsics_and_rig_conventions(tmp_path):
    for name, v in rc.SDK_EXTRINSICS.items():
        rc.write_extrinsics(tmp_path / f"{name}.txt", v)
        np.testing.assert_allclose(rc.read_extrinsics(tmp_path / f"{name}.txt"), g.se3_from_xyzrpy(v))
    rig = rc.Rig.load(tmp_path)
    # The SDK's mono_left sits about 0.6 m left of the vehicle origin and looks left.
    cam = rig.T_ins_camera("mono_left")
    T_vehicle_cam = rig.T_vehicle_sensor["ins"] @ cam
    assert T_vehicle_cam[1, 3] == pytest.approx(-0.6, abs=0.05)
    assert T_vehicle_cam[:3, 0][1] < -0.9  # optical axis (camera x) points to the vehicle's left
    right = rig.T_vehicle_sensor["ins"] @ rig.T_ins_camera("mono_right")
    assert right[:3, 0][1] > 0.9
    # The laser's scan plane is nearly vertical and lateral (a push-broom): its x axis points down.
    laser = rig.T_vehicle_sensor["ins"] @ rig.G_ins_laser
    assert laser[:3, 0][2] > 0.95 and abs(laser[:3, 1][1]) > 0.99
    (tmp_path / "ins.txt").write_text("1 2 3 4 5\n")
    with pytest.raises(DataFormatError, match="ins.txt"):
        rc.read_extrinsics(tmp_path / "ins.txt")
    (tmp_path / "ins.txt").write_text("1 2 3 4 5 nan\n")
    with pytest.raises(DataFormatError, match="NaN"):
        rc.read_extrinsics(tmp_path / "ins.txt")


def test_errors_are_mmn_errors():
    assert issubclass(DataFormatError, MMNError) and issubclass(OutOfRangeError, MMNError)
    assert issubclass(MissingFileError, FileNotFoundError)


def test_in_image_rules_of_the_kit_and_the_sdk_differ_as_documented_on_the_fixture():
    """CameraModel.project's two in-image rules on the fixture's own Lidar points and camera: the
    kit's visible points are a subset of the SDK's, and the SDK keeps exactly the extra half-pixel
    bands along the right and bottom edges."""
    from pathlib import Path

    fixture = Path(__file__).resolve().parent.parent / "data" / "fixture"
    run = rc.RobotCarRun(next(p for p in sorted(fixture.iterdir()) if (p / "lms_front").is_dir()))
    cam = run.cameras[0]
    model = run.camera_model(cam)
    t_img = int(run.timestamps(cam)[len(run.timestamps(cam)) // 2])
    h, w = run.image(cam, t_img).shape[:2]
    lidar_ts = run.timestamps("lms_front")
    picked = lidar_ts[::max(1, len(lidar_ts) // 300)]
    world = []
    for t, T in zip(picked, run.laser_poses(picked)):
        xyr = run.scan(int(t))
        world.append(np.c_[xyr[:, :2], np.zeros(len(xyr))] @ T[:3, :3].T + T[:3, 3])
    T_wc = run.camera_poses(cam, [t_img])[0]
    lidar_cam = (np.concatenate(world) - T_wc[:3, 3]) @ T_wc[:3, :3]
    # and points placed on every edge band (real points rarely fall within half a pixel of an edge)
    edge = np.array([-0.25, 0.25, 0.5, 0.75, w - 0.75, w - 0.5, w - 0.25, w, w + 0.25])
    side = np.linspace(-1.0, h + 1.0, 41)
    uv = np.r_[np.array(np.meshgrid(edge, side)).reshape(2, -1).T,
               np.array(np.meshgrid(np.linspace(-1.0, w + 1.0, 41),
                                    edge * h / w)).reshape(2, -1).T]
    uv = np.r_[uv, np.c_[np.linspace(-1, w + 1, 25), np.full(25, h - 0.25)],
               np.c_[np.linspace(-1, w + 1, 25), np.full(25, h)]]
    z = 7.0
    q = np.c_[(uv[:, 0] - model.cx) / model.fx * z, (uv[:, 1] - model.cy) / model.fy * z, np.full(len(uv), z)]
    edge_cam = q @ model.G_camera_image[:3, :3].T + model.G_camera_image[:3, 3]
    pts = np.r_[lidar_cam, edge_cam, [[-5.0, 0.0, 0.0]]]         # and one behind the camera

    uv_kit, depth, kit = model.project(pts, (h, w))
    uv_sdk, depth_sdk, sdk = model.project(pts, (h, w), rule="sdk")
    np.testing.assert_array_equal(uv_kit, uv_sdk)
    np.testing.assert_array_equal(depth, depth_sdk)
    u, v = uv_kit.T
    assert kit[:len(lidar_cam)].sum() > 100                    # the camera sees the fixture's street
    assert not (kit & ~sdk).any()                              # the kit's rule is the stricter one
    band = (u > w - 0.5) | (v > h - 0.5)
    np.testing.assert_array_equal(sdk & ~kit, sdk & band)      # the whole difference: the two bands
    assert (sdk & ~kit).sum() > 20
    for rule, inside in (("kit", kit), ("sdk", sdk)):         # the documented rules themselves
        hi_u, hi_v = (w - 0.5, h - 0.5) if rule == "kit" else (w, h)
        with np.errstate(invalid="ignore"):
            want = (depth > 0) & (u >= 0.5) & (u <= hi_u) & (v >= 0.5) & (v <= hi_v)
        np.testing.assert_array_equal(inside, want)
    assert set(rc.IN_IMAGE_RULES) == {"kit", "sdk"}
    with pytest.raises(MMNError):
        model.project(pts, (h, w), rule="opencv")
