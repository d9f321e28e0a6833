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
    t_mine = _run(["dataset", *ws, "--no-progress"], log)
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
    test_queries = ROUTE_KM * per_km_images                           # the held-out traversal
    eval_s = test_queries * t_eval / queries
    print(f"\nthe paper's scale: {PAPER_TRAVERSALS} traversals x {ROUTE_KM:g} km, {per_km_images:,.0f} images/km "
          f"at {REAL_CAMERA_HZ:g} Hz x 2 cameras, {REAL_LIDAR_HZ:g} Hz lidar")
    print(f"{'':22s} {'2 cores':>10s} {'32 cores':>10s}")
    for name, s in (("maps", map_s), ("mining", mine_s), ("held-out evaluation", eval_s)):
        print(f"{name:22s} {s / 3600:9.1f} h {s / 3600 / 16:9.1f} h")
    print(f"disk: runs ~{disk['runs'] / km * REAL_CAMERA_HZ / args.rate * total_km / 1e12:.1f} TB, maps "
          f"{disk['maps'] / km * total_km / 1e9:.0f} GB, dataset {disk['dataset'] / km * total_km / 1e9:.0f} GB")
    print("(32 cores: 16 times the 2-core throughput, the per-submap work being independent; the "
          "stages' pools use at most 2 processes today)")
    if not args.keep and args.out is None:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()
