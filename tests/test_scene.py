"""The procedural city (mmn.scene): layout, geometry, classes, appearance, traversal variation, files."""

import numpy as np
import pytest

from mmn import classes, configs
from mmn.errors import ConfigError, DataFormatError, MissingFileError
from mmn.scene import MATERIALS, CityConfig, Scene, build_city

o3d = pytest.importorskip("open3d")

C = classes.ID
DYNAMIC = (C["car"], C["tree_crown"])
FACADE = (C["wall"], C["window"], C["window_frame"], C["door"], C["ledge"], C["roof"])


@pytest.fixture(scope="session")
def city():
    return build_city(configs.get("city", "tiny"), seed=3)


@pytest.fixture(scope="session")
def summer(city):
    return city.scene(0, 0.0, 11)


@pytest.fixture(scope="session")
def rs(summer):
    return summer.raycasting_scene()


def cast(rs, origins, dirs):
    rays = np.c_[origins, dirs].astype(np.float32)
    a = rs.cast_rays(o3d.core.Tensor(rays))
    return a["t_hit"].numpy(), a["primitive_ids"].numpy().astype(np.int64)


def surface_points(scene, tris, rng):
    """Random points on the given triangles."""
    V = scene.vertices[scene.triangles[tris]]
    w = rng.dirichlet([1.0, 1.0, 1.0], len(tris))
    return (V * w[:, :, None]).sum(1)


def luminance(rgb):
    return rgb @ np.array([0.2126, 0.7152, 0.0722])


# ------------------------------------------------------------------------------------ determinism
def test_same_seed_same_city_bitwise(city, summer):
    again = build_city(configs.get("city", "tiny"), seed=3).scene(0, 0.0, 11)
    for name in Scene.ARRAYS:
        a, b = getattr(summer, name), getattr(again, name)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), name
    np.testing.assert_array_equal(city.route_xy, build_city(configs.get("city", "tiny"), 3).route_xy)


def test_other_seed_other_city(city):
    other = build_city(configs.get("city", "tiny"), seed=4)
    assert other.route_xy.shape != city.route_xy.shape or not np.allclose(other.route_xy, city.route_xy)


def test_static_part_identical_across_traversals_cars_and_foliage_differ(city, summer):
    other = city.scene(1, 0.7, 12)

    def static(sc):
        keep = ~np.isin(sc.tri_class, DYNAMIC)
        return sc.vertices[sc.triangles[keep]], sc.tri_class[keep], sc.tri_material[keep]

    for a, b in zip(static(summer), static(other)):
        assert a.tobytes() == b.tobytes()
    cars_a = summer.vertices[summer.triangles[summer.tri_class == C["car"]]].mean(1)
    cars_b = other.vertices[other.triangles[other.tri_class == C["car"]]].mean(1)
    assert len(cars_a) > 0 and len(cars_b) > 0
    assert cars_a.shape != cars_b.shape or not np.allclose(cars_a, cars_b)
    assert summer.info["parked_cars"] != other.info["parked_cars"] or len(cars_a) != len(cars_b) \
        or not np.allclose(cars_a, cars_b)
    # the season changed the crowns
    assert (other.tri_class == C["tree_crown"]).sum() < (summer.tri_class == C["tree_crown"]).sum()


def test_season_removes_leaf_clusters_monotonically(city):
    def crown(season):
        sc = city.scene(0, season, 11)
        tris = sc.triangles[sc.tri_class == C["tree_crown"]]
        cen = sc.vertices[tris].mean(1)
        return {tuple(c) for c in np.round(cen, 9)}, sc

    sets = [crown(s) for s in (0.0, 0.4, 0.7, 1.0)]
    sizes = [len(s) for s, _ in sets]
    assert sizes[0] > 5000
    assert all(a >= b for a, b in zip(sizes, sizes[1:]))
    for (a, _), (b, _) in zip(sets, sets[1:]):
        assert b <= a                       # a cluster present later is present earlier
    assert sizes[-1] < 0.35 * sizes[0]      # winter is (mostly) bare
    # autumn colours: winter leaves are less green than summer leaves
    def greenness(sc):
        t = np.flatnonzero(sc.tri_class == C["tree_crown"])
        p = surface_points(sc, t, np.random.default_rng(0))
        rgb = sc.albedo(p, t)
        return float((rgb[:, 1] / rgb.sum(1)).mean())
    assert greenness(sets[-1][1]) < greenness(sets[0][1]) - 0.05


# ------------------------------------------------------------------------------------- structure
def test_every_triangle_has_a_valid_class_and_material(summer):
    assert summer.tri_class.min() >= 1 and summer.tri_class.max() < len(classes.NAMES)
    present = set(np.unique(summer.tri_class))
    assert present == set(range(1, len(classes.NAMES))), \
        [classes.NAMES[i] for i in set(range(1, len(classes.NAMES))) - present]
    assert summer.tri_material.max() < len(MATERIALS)
    assert summer.tri_instance.max() < len(summer.inst_origin)
    assert len(summer) < 800_000                       # the tiny preset stays small


def test_route_is_dense_simple_and_as_long_as_configured(city):
    xy, s = city.route_xy, city.route_s
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert step.max() <= 0.5 + 1e-9 and step.min() > 0
    np.testing.assert_allclose(s[-1], city.config.route_length_m, rtol=1e-3)
    np.testing.assert_allclose(s, np.r_[0, np.cumsum(step)])
    # no self-intersection: points close in space are close along the route
    from scipy.spatial import cKDTree
    pairs = cKDTree(xy).query_pairs(5.0, output_type="ndarray")
    assert (np.abs(s[pairs[:, 0]] - s[pairs[:, 1]]) < 8.0).all()
    # turns are 90 degree arcs of radius 8..12 m: heading change rate <= 1/8 rad per m
    dpsi = np.abs(np.angle(np.exp(1j * np.diff(city.route_heading))))
    assert (dpsi / step).max() <= 1 / 8 + 1e-6
    assert city.drive_side == "left" and city.lane_offset_m > 0
    lane = city.lane_xy()
    heading = np.c_[np.cos(city.route_heading), np.sin(city.route_heading)]
    off = lane - xy
    left = np.c_[heading[:, 1], -heading[:, 0]]        # NED: left of (north, east) heading
    np.testing.assert_allclose((off * left).sum(1), city.lane_offset_m, atol=1e-9)


def test_larger_preset_has_a_gently_curving_street():
    cfg = configs.get("city", "small")
    assert cfg.curved_street and cfg.route_length_m == 1000
    assert configs.get("city", "full").route_length_m == 5000
    with pytest.raises(ConfigError):
        configs.get("city", "huge")
    with pytest.raises(ConfigError):
        CityConfig(road_width_m=(10.0, 7.0))


def test_meandering_route_is_long_and_never_runs_into_itself():
    """The large preset's rule: turns keep the heading within 90 degrees of the start, so a route
    ten times small's is laid out and keeps its clearance from every earlier part of itself; the
    rule is off in the other presets (their cities are unchanged)."""
    from scipy.spatial import cKDTree
    from mmn.scene.streets import plan_route

    assert configs.get("city", "large").meander and configs.get("city", "large").route_length_m >= 10000
    assert not any(configs.get("city", n).meander for n in ("tiny", "small", "full"))
    cfg = configs.get("city", "large").replace(route_length_m=6000.0)
    network = plan_route(cfg, seed=1, kerb_radius=5.5)
    xy = network.route_xy
    s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
    np.testing.assert_allclose(s[-1], 6000.0, rtol=1e-3)
    pairs = cKDTree(xy).query_pairs(cfg.route_clearance_m - 1.0, output_type="ndarray")
    along = np.abs(s[pairs[:, 0]] - s[pairs[:, 1]])
    assert along.max() < cfg.route_clearance_m + 60.0 + 40.0   # only neighbours along the route
    heading = np.unwrap(network.route_heading)
    assert np.ptp(heading) <= np.pi + 1.0                     # never turned back on itself
    start = np.c_[np.cos(network.route_heading[0]), np.sin(network.route_heading[0])][0]
    assert xy[-1] @ start > 1000.0                          # it progresses away from the start


def test_ground_down_matches_the_mesh(city, summer, rs):
    rng = np.random.default_rng(1)
    lane = city.lane_xy()[::20]
    f = city.fields(lane)
    assert (f["road"] < -0.5).all()                    # the lane is on the road, clear of kerbs
    pts = np.r_[lane, lane + rng.normal(0, 0.5, lane.shape)]
    z = city.ground_down(pts)
    t, pid = cast(rs, np.c_[pts, z - 3.0], np.tile([0.0, 0.0, 1.0], (len(pts), 1)))
    ok = np.isfinite(t)
    assert ok.mean() > 0.99
    assert (summer.tri_class[pid[ok]] == C["road"]).mean() > 0.97
    road = ok & (summer.tri_class[np.where(ok, pid, 0)] == C["road"])
    np.testing.assert_allclose(z[road] - 3.0 + t[road], z[road], atol=0.01)
    # sidewalks are a kerb step above the adjacent road
    walk = np.flatnonzero(summer.tri_class == C["sidewalk"])[:2000]
    p = surface_points(summer, walk, rng)
    np.testing.assert_allclose(city.ground_down(p[:, :2]), p[:, 2], atol=0.01)
    assert 0.10 <= city.kerb_height <= 0.15
    # mild slopes only
    g = city.ground_down(city.route_xy)
    grade = np.abs(np.diff(g)) / np.diff(city.route_s)
    assert grade.max() < 0.06


def test_ground_down_rejects_bad_shapes(city):
    with pytest.raises(ConfigError):
        city.ground_down(np.zeros((4, 3)))


def test_buildings_block_rays_from_the_street(city, summer, rs):
    """Rays from the street that hit a facade never reach the far side of that building."""
    rng = np.random.default_rng(2)
    i = rng.integers(0, len(city.route_xy), 3000)
    lane = city.lane_xy()[i]
    z0 = city.ground_down(lane) - rng.uniform(1.0, 12.0, len(i))
    psi = city.route_heading[i] + np.where(rng.random(len(i)) < 0.5, -1, 1) * np.pi / 2 \
        + rng.normal(0, 0.4, len(i))
    d = np.c_[np.cos(psi), np.sin(psi), rng.uniform(-0.3, 0.1, len(i))]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.c_[lane, z0]
    t, pid = cast(rs, o, d)
    hit = np.isfinite(t)
    # hits on walls, glass and doors seen head-on enough (not thin protrusions clipped at an edge)
    cls_ = summer.tri_class[np.where(hit, pid, 0)]
    facing = np.abs((summer.tri_normal[np.where(hit, pid, 0)] * d).sum(1)) > 0.2
    facade = hit & facing & np.isin(cls_, (C["wall"], C["window"], C["door"]))
    assert facade.sum() > 500
    # continue each ray from just behind the surface it hit: it must stay inside the building
    o2 = o[facade] + d[facade] * (t[facade, None] + 0.02)
    t2, pid2 = cast(rs, o2, d[facade])
    stopped = np.isfinite(t2)
    assert stopped.mean() > 0.995          # only rays grazing a roof-line edge may get out
    # what stops it is a building surface (its own walls, or a neighbour's coincident party wall)
    assert np.isin(summer.tri_class[pid2[stopped]], FACADE).mean() > 0.995
    assert np.percentile(t2[stopped], 99) < 30.0


def test_tree_crowns_are_porous(city, summer, rs):
    trunks = summer.triangles[summer.tri_class == C["tree_trunk"]]
    crowns = np.flatnonzero(summer.tri_class == C["tree_crown"])
    cen = summer.vertices[summer.triangles[crowns]].mean(1)
    inst = summer.tri_instance[crowns]
    assert len(trunks)
    rng = np.random.default_rng(3)
    hits, total = 0, 0
    for k in np.unique(inst)[:12]:
        c = cen[inst == k]
        mid = np.median(c, 0)
        r = np.percentile(np.linalg.norm(c[:, :2] - mid[:2], axis=1), 50)
        # horizontal rays through the inner part of the crown, from 2 m outside it
        o = mid + np.c_[rng.normal(0, r / 3, 60), np.full(60, -(r + 4.0)), rng.normal(0, r / 4, 60)]
        t, pid = cast(rs, o, np.tile([0.0, 1.0, 0.0], (60, 1)))
        ok = np.isfinite(t)
        leaf = ok & (summer.tri_class[np.where(ok, pid, 0)] == C["tree_crown"]) & (t < 2 * r + 8)
        hits += leaf.sum()
        total += 60
    frac = hits / total
    assert 0.3 < frac < 0.97, frac                     # mostly but not always stopped by leaves


# ------------------------------------------------------------------------------------ appearance
def test_albedo_is_deterministic_and_view_independent(summer):
    rng = np.random.default_rng(4)
    tris = rng.integers(0, len(summer), 200_000)
    p = surface_points(summer, tris, rng)
    a = summer.albedo(p, tris)
    assert a.dtype == np.float32 and a.shape == (len(p), 3)
    assert (a >= 0).all() and (a <= 1).all()
    perm = rng.permutation(len(p))
    n = rng.normal(size=(len(p), 3))
    b = summer.albedo(p[perm], tris[perm], n[perm])     # other order, other "view" normals
    np.testing.assert_array_equal(a[perm], b)
    threads = summer.threads
    try:
        summer.threads = 1
        np.testing.assert_array_equal(summer.albedo(p, tris), a)
    finally:
        summer.threads = threads
    # a coarse pixel footprint fades fine patterns but keeps the mean colour
    fa = summer.albedo(p, tris, footprint=np.full(len(p), 0.2, np.float32))
    assert abs(luminance(fa).mean() - luminance(a).mean()) < 0.02


def test_albedo_does_not_encode_absolute_position(summer):
    """Moving the whole scene moves its texture with it (no colour depends on world position)."""
    rng = np.random.default_rng(5)
    tris = rng.integers(0, len(summer), 50_000)
    p = surface_points(summer, tris, rng)
    off = np.array([96.0, -64.0, 2.0])
    moved = Scene(summer.vertices + off, summer.triangles, summer.tri_class, summer.tri_material,
                  summer.tri_instance, summer.tri_variant, summer.inst_origin + off, summer.inst_axes,
                  summer.inst_params, season=summer.season)
    a = summer.albedo(p, tris)
    b = moved.albedo(p + off, tris)
    close = np.abs(a - b).max(1) < 1e-3
    assert close.mean() > 0.99


def test_windows_are_darker_than_frames_and_walls(summer):
    rng = np.random.default_rng(6)

    V = summer.vertices[summer.triangles]
    area = np.linalg.norm(np.cross(V[:, 1] - V[:, 0], V[:, 2] - V[:, 0]), axis=1)

    def mean_lum(mask):
        t = np.flatnonzero(mask)
        t = rng.choice(t, 20000, p=area[t] / area[t].sum())     # uniform over the surface
        return luminance(summer.albedo(surface_points(summer, t, rng), t)).mean()

    glass, frame, wall = (mean_lum(summer.tri_class == C[k]) for k in ("window", "window_frame", "wall"))
    assert glass < 0.6 * frame and glass < 0.6 * wall
    # door leaves are darker panels than the walls around them
    door = mean_lum((summer.tri_class == C["door"]) & (summer.tri_material == MATERIALS.index("door")))
    assert door < wall
    # wall textures have moderate contrast (strong image features belong to geometry)
    t = np.flatnonzero(np.isin(summer.tri_material, [MATERIALS.index(m) for m in ("brick", "stone", "render")]))
    t = rng.choice(t, 20000)
    lum = luminance(summer.albedo(surface_points(summer, t, rng), t))
    inst = summer.tri_instance[t]
    rel = [lum[inst == k].std() / lum[inst == k].mean() for k in np.unique(inst) if (inst == k).sum() > 200]
    assert np.median(rel) < 0.25


def test_lane_markings_and_lidar_properties(city, summer):
    rng = np.random.default_rng(7)
    road = np.flatnonzero(summer.tri_class == C["road"])
    t = rng.choice(road, 100_000)
    p = surface_points(summer, t, rng)
    lum = luminance(summer.albedo(p, t))
    refl = summer.lidar_reflectance(p, t, np.ones(len(t)))
    paint = lum > 0.3
    assert 0.001 < paint.mean() < 0.2                   # some, but not much, of the road is paint
    assert refl[paint].mean() > 2 * refl[~paint].mean()
    assert (refl >= 0).all() and (refl <= 1).all()
    assert (summer.lidar_reflectance(p, t, np.zeros(len(t))) < refl).all()
    drop = {k: summer.lidar_dropout(np.flatnonzero(summer.tri_class == C[k])[:1])[0]
            for k in ("window", "tree_crown", "road")}
    assert drop["window"] > drop["tree_crown"] > drop["road"]
    gloss = summer.glossiness(np.flatnonzero(summer.tri_class == C["window"])[:10])
    assert (gloss > 0.3).all()


def test_parked_cars_leave_the_driving_lane_free(city):
    from scipy.spatial import cKDTree
    lane = cKDTree(city.lane_xy())
    for k in range(3):
        sc = city.scene(k, 0.0, 100 + k)
        car = sc.vertices[np.unique(sc.triangles[sc.tri_class == C["car"]])]
        assert len(car)
        d, _ = lane.query(car[:, :2])
        assert d.min() > 1.2
        # cars stand on the road
        z = city.ground_down(car[:, :2])
        assert (car[:, 2] <= z + 0.03).all()


# ------------------------------------------------------------------------------------------ files
def test_save_load_round_trip(summer, tmp_path):
    path = tmp_path / "scene.npz"
    summer.save(path)
    back = Scene.load(path)
    for name in Scene.ARRAYS:
        if name in ("vertices", "inst_origin"):     # saved to the micrometre
            np.testing.assert_array_equal(getattr(back, name), np.round(getattr(summer, name), 6))
        else:
            assert getattr(back, name).tobytes() == getattr(summer, name).tobytes(), name
    assert back.season == summer.season
    # byte-identical files for identical scenes
    summer.save(tmp_path / "again.npz")
    assert path.read_bytes() == (tmp_path / "again.npz").read_bytes()
    # a world origin: the file holds world coordinates, load returns the local frame
    origin = (5735000.25, 620000.5, 110.0)
    summer.save(tmp_path / "world.npz", origin_ned=origin)
    with np.load(tmp_path / "world.npz", allow_pickle=False) as z:
        np.testing.assert_allclose(z["vertices"] - summer.vertices, np.broadcast_to(origin, summer.vertices.shape), atol=1e-6)
        np.testing.assert_array_equal(z["origin"], origin)
    w = Scene.load(tmp_path / "world.npz")
    np.testing.assert_allclose(w.vertices, summer.vertices, atol=5e-7 + 1e-8)
    np.testing.assert_array_equal(w.origin_ned, origin)


def test_load_rejects_bad_files(tmp_path):
    with pytest.raises(MissingFileError):
        Scene.load(tmp_path / "nope.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(DataFormatError):
        Scene.load(bad)
    partial = tmp_path / "partial.npz"
    np.savez(partial, vertices=np.zeros((3, 3)))
    with pytest.raises(DataFormatError, match="lacks"):
        Scene.load(partial)


def test_tensor_and_legacy_meshes(summer):
    m = summer.to_tensor_mesh()
    assert m.vertex.positions.shape[0] == len(summer.vertices)
    assert m.triangle.indices.shape[0] == len(summer)
    lm = summer.to_legacy_mesh()
    assert len(lm.triangles) == len(summer)
