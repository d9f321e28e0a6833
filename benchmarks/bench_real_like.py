"""Per-stage cost at the real RobotCar camera resolution, and what the paper's scale would take.

    python benchmarks/bench_real_like.py [--out DIR] [--route-length 130] [--rate 3] [--keep]

Generates a short world with the real mono cameras' geometry (1024x1024, fx = fy = 400, an
equidistant ~180 deg fisheye; rendered without ambient occlusion and reflections, which only the
generator pays for), exports it as RobotCar run folders with no ground truth
(``mmn.world.real_like``), then runs the user's command lines on them and times each:
``map``, ``dataset`` (mining), ``evaluate`` (embedding + localisation with the shipped checkpoint,
``vote`` and ``magsac``). Prints seconds per image, per lidar km and per submap, the disk per km,
and the extrapolation to the paper's 35 + 1 traversals (the counts per km at the real sensor rates
are stated beside it). Nothing is asserted: the numbers are for the README's plan.

Two finer measurements follow (``--no-scaling`` / ``--no-breakdown`` skip them):

* scaling: the mining stage again with one local process and on a local Dask cluster of as many
  one-thread workers as the pool had processes, so the parallel efficiency that the extrapolation
  to more cores uses is measured, not assumed;
* the per-query cost inside ``evaluate`` at the real resolution, on one held-out image: reading and
  undistorting it, cropping its SIFT keypoints' patches, embedding them (fp32, and bf16 where the
  CPU has bf16 units), embedding the submap's volumes, and each estimator's localisation time
  (``results.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MMN_PROGRESS", "0")

from mmn import world as W  # noqa: E402
from mmn.dataset import DatasetInfo  # noqa: E402
from mmn.lidar_map import load_map  # noqa: E402
from mmn.sources import open_source  # noqa: E402

#: The paper: 36 traversals of the ~10 km Oxford route (35 mapped and trained on, 1 held out).
PAPER_TRAVERSALS = 36
ROUTE_KM = 10.0
#: The real sensors: the LMS-151 at 50 Hz; the mono cameras at ~11 Hz each, two of them.
REAL_CAMERA_HZ = 11.0
REAL_LIDAR_HZ = 50.0
#: The held-out evaluation at the paper's scale takes every 14th image, the stride of the demo's
#: frames on small's held-out traversal (every image costs 14 times as much).
DEMO_FRAME_STRIDE = 14


def _du(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def _run(argv: list[str], log: list) -> float:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "mmn", *argv], check=True, stdout=subprocess.DEVNULL)
    dt = time.perf_counter() - t
    log.append((argv[0], dt))
    print(f"  {' '.join(argv[:1])}: {dt:.1f} s", flush=True)
    return dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--route-length", type=float, default=130.0, help="metres per traversal (130)")
    ap.add_argument("--rate", type=float, default=3.0, help="camera rate of the generated runs (Hz)")
    ap.add_argument("--runs", type=int, default=3, help="traversals (3: two mapped, one held out)")
    ap.add_argument("--frame-stride", type=int, default=8,
                    help="evaluate every n-th held-out query image (8; the cost is per image)")
    ap.add_argument("--workers", type=int, default=2, help="local processes of the dataset stage (2)")
    ap.add_argument("--no-scaling", action="store_true", help="skip mining with 1 process and on Dask")
    ap.add_argument("--no-breakdown", action="store_true", help="skip the per-query cost breakdown")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    args = ap.parse_args()
    root = args.out or Path(tempfile.mkdtemp(prefix="mmn-real-like-"))
    root.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    world = W.generate_world(root / "world", preset="tiny", seed=0, runs=args.runs, workers=2,
                             show_progress=False, camera_size=1024, camera_lens="equidistant",
                             camera_rate_hz=args.rate, camera_ambient_occlusion=False,
                             camera_reflections=False, drive_route_length_m=args.route_length)
    print(f"world generated in {time.perf_counter() - t:.0f} s (not a user's stage)")
    W.export_real_like(world, root / "runs", root / "sdk", show_progress=False)
    ws = ["--runs", str(root / "runs"), "--sdk", str(root / "sdk"), "--test-run", world.test_run,
          "--work", str(root / "ws")]
    log: list = []
    print("stages (2 worker processes where the stage has them):")
    t_map = _run(["map", *ws], log)
    t_mine = _run(["dataset", *ws, "--no-progress", "--workers", str(args.workers)], log)
    info = DatasetInfo(root / "ws" / "dataset")
    t_eval = _run(["evaluate", "--dataset", str(info.root), "--estimator", "vote,magsac",
                   "--frame-stride", str(args.frame_stride),
                   "--no-progress", "--out", str(root / "eval")], log)
    results = json.loads((root / "eval" / "results.json").read_text())

    source = open_source(root / "ws")
    km = scans = images = submaps = 0
    for run in source.runs:
        m = load_map(root / "ws" / "maps" / run)
        km += sum(s["length_m"] for s in m.submaps) / 1000.0
        scans += sum(s["num_scans"] for s in m.submaps)
        images += sum(len(v) for s in m.submaps for v in s["cameras"].values())
        submaps += len(m)
    queries = results["info"]["frames_evaluated"]
    disk = {"runs": _du(root / "runs"), "maps": _du(root / "ws" / "maps"), "dataset": _du(info.root)}
    print(f"\n{len(source.runs)} traversals, {km:.2f} km of lidar map, {submaps} submaps, {scans:,} scans, "
          f"{images:,} images at 1024x1024 ({args.rate:g} Hz), {queries} held-out query images evaluated")
    per_km_images = images / km * REAL_CAMERA_HZ / args.rate
    rows = [("map (scans -> submaps)", t_map, t_map / km, t_map / scans * 1e3, "ms/scan"),
            ("dataset (mining)", t_mine, t_mine / km, t_mine / images, "s/image"),
            ("evaluate (embed + vote + magsac)", t_eval, None, t_eval / queries, "s/query")]
    print(f"\n{'stage':34s} {'s':>8s} {'s/km':>9s} {'per unit':>10s}")
    for name, s, s_km, unit, what in rows:
        print(f"{name:34s} {s:8.1f} {'' if s_km is None else f'{s_km:9.0f}'} {unit:10.3f} {what}")
    tm = results["info"]["timing_s"]
    print(f"evaluate's own timing (results.json): embedding {tm['embed_s']:.0f} s (the test submaps' volumes "
          f"and the queries' patches), localisation {tm['pnp_s']:.0f} s ({tm['pnp_s'] / queries:.1f} s/query over "
          f"every protocol and estimator), SIFT maps {tm['sift_map_s']:.0f} s; with --frame-stride "
          f"{args.frame_stride} the submaps' volumes weigh on few queries, so s/query is an upper bound")
    print(f"\ndisk per km: runs {disk['runs'] / km / 1e9:.2f} GB (at {args.rate:g} Hz; x{REAL_CAMERA_HZ / args.rate:.1f} "
          f"at {REAL_CAMERA_HZ:g} Hz), maps {disk['maps'] / km / 1e6:.0f} MB, dataset {disk['dataset'] / km / 1e6:.0f} MB")
    # the paper's scale: the mining cost per image and the map cost per km carry over; images per
    # km scale with the camera rate
    total_km = PAPER_TRAVERSALS * ROUTE_KM
    mine_s = per_km_images * (t_mine / images) * total_km
    map_s = (t_map / km) * total_km
    # the held-out traversal, every DEMO_FRAME_STRIDE-th image as the demo takes it (every image / that)
    test_queries = ROUTE_KM * per_km_images / DEMO_FRAME_STRIDE
    eval_s = test_queries * t_eval / queries
    print(f"\nthe paper's scale: {PAPER_TRAVERSALS} traversals x {ROUTE_KM:g} km, {per_km_images:,.0f} images/km "
          f"at {REAL_CAMERA_HZ:g} Hz x 2 cameras, {REAL_LIDAR_HZ:g} Hz lidar")
    print(f"{'':38s} {'2 cores':>10s} {'32 cores':>10s}")
    for name, s in (("maps", map_s), ("mining", mine_s),
                    (f"held-out evaluation, every {DEMO_FRAME_STRIDE}th image", eval_s)):
        print(f"{name:38s} {s / 3600:9.1f} h {s / 3600 / 16:9.1f} h")
    print(f"disk: runs ~{disk['runs'] / km * REAL_CAMERA_HZ / args.rate * total_km / 1e12:.1f} TB, maps "
          f"{disk['maps'] / km * total_km / 1e9:.0f} GB, dataset {disk['dataset'] / km * total_km / 1e9:.0f} GB")
    print("(32 cores: 16 times the 2-core throughput, were the per-submap work to scale linearly; the "
          "scaling below measures how far it does from 1 to 2 processes)")
    efficiency = None
    if not args.no_scaling:
        efficiency = _scaling(ws, root, t_mine, args.workers, log)
    if efficiency is not None:
        print(f"32 cores at the measured {args.workers}-process efficiency ({efficiency:.0%}): mining "
              f"{mine_s / 3600 * args.workers / 32 / efficiency:.1f} h, held-out evaluation "
              f"{eval_s / 3600 * args.workers / 32 / efficiency:.1f} h (if it held at 32)")
    if not args.no_breakdown:
        _breakdown(info, results)
    if not args.keep and args.out is None:
        shutil.rmtree(root)


def _scaling(ws: list[str], root: Path, t_mine: float, workers: int, log: list) -> float | None:
    """Mining again with 1 local process and on a local Dask cluster of ``workers`` one-thread
    workers, into fresh folders; prints the speed-ups and returns the local pool's efficiency."""
    print(f"\nscaling of the mining stage ({os.cpu_count()} cores here):")
    t_one = _run(["dataset", *ws, "--no-progress", "--workers", "1", "--out", str(root / "dataset-1")], log)
    speedup = t_one / t_mine
    print(f"  {workers} local processes: {speedup:.2f}x one process (efficiency {speedup / workers:.0%})")
    try:
        import distributed
    except ImportError:
        print("  Dask cluster: skipped (pip install 'distributed')")
        return speedup / workers
    environ = dict(os.environ)   # LocalCluster sets OMP_NUM_THREADS=1 here too, for what follows
    with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        t_dask = _run(["dataset", *ws, "--no-progress", "--scheduler", cluster.scheduler_address,
                       "--out", str(root / "dataset-dask")], log)
    os.environ.clear()
    os.environ.update(environ)
    print(f"  a local Dask cluster of {workers} one-thread workers: {t_one / t_dask:.2f}x one process, "
          f"{t_mine / t_dask:.2f}x the local pool")
    return speedup / workers


def _breakdown(info: DatasetInfo, results: dict) -> None:
    """The cost of one held-out query image at the real resolution, step by step."""
    import torch

    from mmn.checkpoint import load_checkpoint, resolve_checkpoint
    from mmn.dataset import load_test_queries
    from mmn.precision import bf16_is_fast
    from mmn.retrieval import evaluation_submaps

    model, _ = load_checkpoint(resolve_checkpoint(None))
    unit = evaluation_submaps(info.root)[0]
    queries = list(load_test_queries(info.root, num_points=model.config.num_points, submaps=[unit]))
    q = max(queries, key=lambda x: len(x.keypoints))            # the busiest image: an upper bound
    timed = {}

    def clock(name, fn):
        t = time.perf_counter()
        out = fn()
        timed[name] = time.perf_counter() - t
        return out

    clock("image", q.image)
    patches = clock("crop", q.patches)            # reads the image again: a few hundredths of a second
    with torch.no_grad():
        clock("patches fp32", lambda: model.embed_patches(patches, batch_size=64))
        if bf16_is_fast():
            clock("patches bf16", lambda: model.embed_patches(patches, batch_size=64, precision="bf16"))
        clock("volumes fp32", lambda: model.embed_volumes(q.volumes, batch_size=64))
    n, m = len(q.keypoints), len(q.volumes)
    print(f"\none held-out query image at {q.image_size[1]}x{q.image_size[0]} ({q.image_id}: {n:,} SIFT "
          f"keypoints, its submap {m:,} ISS volumes; model preset {model.config.preset}, "
          f"{torch.get_num_threads()} threads):")
    print(f"  read + undistort the image    {timed['image']:8.2f} s")
    print(f"  crop {n:,} patches             {timed['crop']:8.2f} s  ({timed['crop'] / n * 1e3:.2f} ms/patch)")
    for k in ("patches fp32", "patches bf16"):
        if k in timed:
            print(f"  embed the patches, {k[-4:]}      {timed[k]:8.2f} s  ({n / timed[k]:,.0f} patches/s)")
    print(f"  embed the volumes, fp32       {timed['volumes fp32']:8.2f} s  ({m / timed['volumes fp32']:,.0f} "
          "volumes/s; once per submap, shared by its images)")
    for est, rows in results["by_estimator"].items():
        t = rows.get("honest", {}).get("mean_time_s")
        if t is not None:
            print(f"  localise, {est:6s} (honest row)  {t:8.2f} s  (mean over the evaluated images)")
    print("  (evaluate runs each estimator for every protocol row; the image, patch and volume steps "
          "run once per image)")


if __name__ == "__main__":
    main()
