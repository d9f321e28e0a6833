"""``python -m mmn.scene``: build a city, print its statistics and timings as JSON, optionally
save a traversal's scene and time the appearance and ground queries (``--bench``)."""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from .. import classes, configs
from ..utils import import_open3d
from .city import build_city


def _street_view_hits(city, scene, n_views=8, size=512, focal=200.0):
    """Surface points seen by side-looking pinhole cameras along the lane (for benchmarks)."""
    o3d = import_open3d()
    rs = scene.raycasting_scene()
    lane = city.lane_xy()
    u, v = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    u, v = (u.ravel() - size / 2) / focal, (v.ravel() - size / 2) / focal
    pts, tris, fps = [], [], []
    for frac in np.linspace(0.05, 0.95, n_views):
        i = int(frac * (len(lane) - 1))
        pos = np.r_[lane[i], city.ground_down(lane[i][None])[0] - 1.8]
        for turn in (-np.pi / 2, np.pi / 2):
            yaw = city.route_heading[i] + turn
            fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
            right = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
            d = fwd + u[:, None] * right + v[:, None] * np.cross(fwd, right)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            ans = rs.cast_rays(o3d.core.Tensor(np.c_[np.tile(pos, (len(d), 1)), d].astype(np.float32)))
            t = ans["t_hit"].numpy()
            hit = np.isfinite(t)
            pts.append(pos + d[hit] * t[hit, None])
            tris.append(ans["primitive_ids"].numpy()[hit].astype(np.int64))
            fps.append((t[hit] / focal).astype(np.float32))
    return np.concatenate(pts), np.concatenate(tris), np.concatenate(fps)


def _bench(city, scene):
    """Throughput of albedo (1 and 2 threads), ground_down and the Lidar properties."""
    p, t, fp = _street_view_hits(city, scene)
    out = {"albedo_points": int(len(p))}
    for threads in (1, 2):
        scene.threads = threads
        best = None
        for _ in range(3):
            w, c = time.perf_counter(), time.process_time()
            scene.albedo(p, t, footprint=fp)
            w, c = time.perf_counter() - w, time.process_time() - c
            best = (w, c) if best is None or w < best[0] else best
        out[f"albedo_{threads}_threads_Mpts_per_s"] = round(len(p) / best[0] / 1e6, 2)
        out[f"albedo_{threads}_threads_Mpts_per_cpu_s"] = round(len(p) / best[1] / 1e6, 2)
    w = time.perf_counter()
    scene.lidar_reflectance(p, t, np.ones(len(t), np.float32))
    scene.lidar_dropout(t)
    out["lidar_properties_Mpts_per_s"] = round(len(p) / (time.perf_counter() - w) / 1e6, 2)
    xy = p[:200_000, :2]
    w = time.perf_counter()
    city.ground_down(xy)
    out["ground_down_Mpts_per_s"] = round(len(xy) / (time.perf_counter() - w) / 1e6, 2)
    return out


def main(argv=None, prog=None) -> int:
    """``python -m mmn.scene``: build a city, print its statistics and timings (JSON)."""
    ap = argparse.ArgumentParser(prog=prog or "python -m mmn.scene", description=main.__doc__)
    ap.add_argument("--city-preset", default="tiny", choices=configs.names("city"))
    ap.add_argument("--preset", dest="city_preset", help=argparse.SUPPRESS)   # the name before
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--season", type=float, default=0.0)
    ap.add_argument("--save", default=None, help="write the traversal-0 scene to this .npz")
    ap.add_argument("--bench", action="store_true",
                    help="also time albedo / ground_down on the hits of 16 street views")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    city = build_city(configs.get("city", args.city_preset), args.seed)
    t1 = time.perf_counter()
    scene = city.scene(0, args.season, 0)
    t2 = time.perf_counter()
    counts = np.bincount(scene.tri_class, minlength=len(classes.NAMES))
    report = {"preset": args.city_preset, "seed": args.seed, "build_city_s": round(t1 - t0, 3),
              "scene_s": round(t2 - t1, 3),
              **{k: (round(v, 3) if isinstance(v, float) else v) for k, v in city.stats.items()},
              "scene_triangles": len(scene), "parked_cars": scene.info["parked_cars"],
              "triangles_per_class": {classes.NAMES[i]: int(c) for i, c in enumerate(counts) if c}}
    if args.bench:
        report["bench"] = _bench(city, scene)
    print(json.dumps(report, indent=1))
    if args.save:
        scene.save(args.save)
    return 0
