"""World-generation speed: lidar rays/s, camera rays/s, frames/s, scans/s and the total time.

    python benchmarks/bench_world.py                      # the tiny preset, 2 workers
    python benchmarks/bench_world.py --preset small       # the students' default (minutes)
    python benchmarks/bench_world.py --frames 20          # also time single frames in-process

Generates into a temporary folder (``--out`` to keep it) and prints the generation summary, the
throughput of the lidar and camera work units (per CPU second of the workers and per wall second)
and, with ``--frames``, a per-frame breakdown for one camera measured in this process on one thread.
The machine's other load changes the numbers: run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from mmn import configs, world as W  # noqa: E402


def bench_generation(preset: str, seed: int, workers: int, out: Path | None, overrides: dict):
    with tempfile.TemporaryDirectory(prefix="mmn-bench-world-") as tmp:
        target = out or Path(tmp) / f"{preset}-seed{seed}"
        t0 = time.perf_counter()
        cpu0 = os.times()
        world = W.generate_world(target, preset=preset, seed=seed, workers=workers, overwrite=True,
                                 show_progress=False, **overrides)
        wall = time.perf_counter() - t0
        cpu1 = os.times()
        r = world.report
        cfg = world.world_config
        frames = sum(r.frames.values())
        print(f"preset {preset} seed {seed}: {len(r.runs)} traversals, {r.metres:.0f} m, "
              f"images {cfg.camera.size}x{cfg.camera.size} at {cfg.camera.rate_hz:g} Hz "
              f"({cfg.camera.samples_per_pixel} sample/px), workers {workers}")
        print(f"  total time            {wall:8.1f} s   (CPU of this process "
              f"{cpu1.user - cpu0.user + cpu1.system - cpu0.system:.1f} s, of the workers "
              f"{cpu1.children_user - cpu0.children_user:.1f} s)")
        print(f"  scans                 {r.scans:8d}     {r.scans / wall:8.1f} scans/s (wall)")
        print(f"  images                {frames:8d}     {frames / wall:8.2f} frames/s (wall)")
        if r.lidar_cpu_s > 0:
            rate = r.lidar_rays / r.lidar_cpu_s / 1e6
            print(f"  lidar rays            {r.lidar_rays:12,d}  {rate:6.2f} M rays per CPU s  "
                  f"({r.scans / r.lidar_cpu_s:.0f} scans per CPU s)")
        if r.camera_cpu_s > 0:
            rate = r.camera_rays / r.camera_cpu_s / 1e6
            print(f"  camera rays           {r.camera_rays:12,d}  {rate:6.2f} M rays per CPU s  "
                  f"({frames / r.camera_cpu_s:.2f} frames per CPU s, "
                  f"{r.camera_rays / max(frames, 1) / cfg.camera.size ** 2:.2f} rays/pixel)")
        size = sum(p.stat().st_size for p in target.rglob("*") if p.is_file())
        print(f"  disk                  {size / 1e6:8.1f} MB")
        return world if out else None


def bench_frames(preset: str, seed: int, n: int, overrides: dict) -> None:
    """Time single frames and scans in this process (one open3d thread)."""
    cfg = configs.get("world", preset, **overrides)
    city = W._build_city(cfg, seed)
    cond = W.plan_conditions(cfg, seed)[0]
    plan = W.plan_run(city, cfg, cond, seed, 0)
    scene = city.scene(0, cond.season_value, cond.traversal_seed)
    if hasattr(scene, "threads"):
        scene.threads = 1
    rc = scene.raycasting_scene()
    optics = W._CameraOptics("mono_left", cfg.camera)
    light = W.Lighting.from_conditions(cond)
    T_vl, T_vc = W._rig_local()
    ts = plan.camera_timestamps["mono_left"]
    ts = ts[np.linspace(0, ts.size - 1, n).astype(int)]
    T = plan.trajectory.poses(plan.seconds(ts)) @ T_vc["mono_left"]
    W.render_image(scene, rc, optics, T[0], light, 0, 1)
    rays0 = W._RAYS_CAST[0]
    t0 = time.perf_counter()
    for k, Tk in enumerate(T):
        W.render_image(scene, rc, optics, Tk, light, k, 1)
    dt = (time.perf_counter() - t0) / n
    rays = (W._RAYS_CAST[0] - rays0) / n
    print(f"  one frame ({cfg.camera.size}^2, 1 thread): {dt * 1e3:.0f} ms, {rays / 1e3:.0f} k rays, "
          f"{rays / dt / 1e6:.2f} M rays/s incl. shading")
    lts = plan.lidar_timestamps[:500]
    TL = plan.trajectory.poses(plan.seconds(lts)) @ T_vl
    t0 = time.perf_counter()
    W.simulate_scans(scene, rc, TL, cfg.lidar, list(range(len(lts))), 1)
    dt = time.perf_counter() - t0
    print(f"  lidar (1 thread): {len(lts) / dt:.0f} scans/s, "
          f"{len(lts) * cfg.lidar.beams / dt / 1e6:.2f} M rays/s")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="tiny")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=None, help="keep the world here")
    p.add_argument("--frames", type=int, default=0, help="also time N frames in-process")
    p.add_argument("--camera-size", type=int, default=None)
    p.add_argument("--camera-rate", type=float, default=None)
    p.add_argument("--runs", type=int, default=None)
    a = p.parse_args(argv)
    overrides = {}
    if a.camera_size:
        overrides["camera_size"] = a.camera_size
    if a.camera_rate:
        overrides["camera_rate_hz"] = a.camera_rate
    if a.runs:
        overrides["runs"] = a.runs
    os.environ.setdefault("MMN_PROGRESS", "0")
    if a.frames:
        bench_frames(a.preset, a.seed, a.frames, {k: v for k, v in overrides.items() if k != "runs"})
    bench_generation(a.preset, a.seed, a.workers, a.out, overrides)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
