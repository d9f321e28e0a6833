"""Mining time of ``python -m mmn dataset`` on a world, and what each step costs.

    python benchmarks/bench_mining.py [--preset tiny] [--seed 0] [--world DIR] [--workers 2]

Generates (or reuses) the world with ``mmn.world.ensure_world`` (or takes ``--world``), builds its
Lidar maps if missing (timed apart), then mines every submap from scratch into a temporary folder with
``--workers`` processes and prints wall-clock and CPU time, pairs and the mining precision. Then, on
one submap: ISS per submap (and with voxel thinning), SIFT per image, the z-buffer per image. The
target (issue 3): the tiny world mined in under 60 s on 2 cores. Other jobs on the machine slow the
wall-clock time; the CPU time of the workers is printed beside it.
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
import warnings
from pathlib import Path

os.environ.setdefault("MMN_PROGRESS", "0")

import numpy as np  # noqa: E402

from mmn import configs  # noqa: E402
from mmn import dataset as D  # noqa: E402
from mmn import keypoints as K  # noqa: E402
from mmn import lidar_map as lm  # noqa: E402
from mmn import mining  # noqa: E402
from mmn import world as W  # noqa: E402
from mmn.errors import MMNWarning  # noqa: E402


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="tiny")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--world", type=Path, default=None, help="an existing world folder")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--conf", default="paper", choices=configs.names("mining"))
    args = p.parse_args()
    world = W.World(args.world) if args.world else W.ensure_world(args.preset, args.seed)
    t = time.perf_counter()
    for run in world.runs:
        if not (world.path / "maps" / run / "index.json").exists():
            lm.build_map(world.path / run)
    t_maps = time.perf_counter() - t
    print(f"world {world.path} ({world.preset}, {len(world.runs)} runs, "
          f"{world.meta.get('image_size')} px); maps built in {t_maps:.1f} s")
    print(f"load average before mining: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")

    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore", MMNWarning)
        cpu0, own0 = _children_cpu(), time.process_time()
        t = time.perf_counter()
        res = D.build_dataset(world.path, Path(tmp) / "dataset", conf=args.conf, workers=args.workers,
                              show_progress=False)
        wall = time.perf_counter() - t
        cpu = _children_cpu() - cpu0 + time.process_time() - own0
    rep = res.report
    n_sub = rep["timing"]["mined_submaps"]
    c = rep["counts"]
    prec = rep["precision"]
    print(f"mining ({args.conf}, {args.workers} workers): {n_sub} submaps in {wall:.1f} s wall, "
          f"{cpu:.1f} s CPU ({wall / max(n_sub, 1):.2f} s per submap)  "
          f"[target for the tiny world: < 60 s on 2 cores]")
    print(f"pairs: train {c['train']['pairs']:,}  val {c['val']['pairs']:,}  test {c['test']['pairs']:,}")
    if prec:
        print(f"precision vs truth: occlusion test on {prec['occlusion_on']['precision']:.4f}, "
              f"off {prec['occlusion_off']['precision']:.4f}")

    # ---- the steps, on one submap of the first run (single process)
    m = lm.load_map(world.path / "maps" / world.runs[0])
    k = min(1, len(m) - 1)
    sm = m.load_submap(k)
    cfg = configs.get("mining", args.conf)
    print(f"\nsubmap {k} of {m.run}: {len(sm.points):,} points (+{len(sm.ground_points):,} ground)")
    for row in K.voxel_study(sm.points, voxels=(None, 0.05, 0.1), base=cfg.iss):
        v = "none" if row["voxel_m"] is None else f"{row['voxel_m']:.2f} m"
        print(f"  ISS (voxel {v:>6}): {row['seconds']:.2f} s, {row['keypoints']} keypoints, "
              f"{100 * row['found_again']:.0f} % of the unthinned ones found again")
    run = m.robotcar_run()
    cam = run.cameras[0]
    ts = sm.cameras[cam][: 10]
    imgs = [run.image(cam, t) for t in ts]
    det = cfg.sift.create()
    t = time.perf_counter()
    n_kp = [len(K.sift_keypoints(img, detector=det)) for img in imgs]
    t_sift = (time.perf_counter() - t) / len(imgs)
    model = run.camera_model(cam)
    T = m.camera_poses(k, cam, ts)
    occl = np.ascontiguousarray(sm.all_points.T, dtype=np.float32)
    t = time.perf_counter()
    for Tk in T:
        uv, z = mining._project_fast(model, Tk, occl)
        mining.depth_buffer(uv, z, imgs[0].shape[:2], model.fx, cfg.occlusion_splat_m,
                            cfg.occlusion_max_splat_px)
    t_z = (time.perf_counter() - t) / len(T)
    t = time.perf_counter()
    for tk in ts:
        run.image(cam, tk)
    t_img = (time.perf_counter() - t) / len(ts)
    print(f"  image read + demosaic + undistort: {1000 * t_img:.1f} ms per image")
    print(f"  SIFT: {1000 * t_sift:.1f} ms per image ({np.mean(n_kp):.0f} keypoints)")
    print(f"  z-buffer of {occl.shape[1]:,} map points: {1000 * t_z:.1f} ms per image")


if __name__ == "__main__":
    main()
