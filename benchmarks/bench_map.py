"""Map-building throughput: scans/s and points/s of ``mmn.lidar_map.build_map``.

    python benchmarks/bench_map.py [--preset tiny] [--seed 0] [--ground grid|plane]

Generates (or reuses) the world with ``mmn.world.ensure_world`` and times building the maps of its
runs from scratch into a temporary folder.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MMN_PROGRESS", "0")

from mmn import lidar_map as lm  # noqa: E402
from mmn import world as W  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="tiny")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ground", choices=["grid", "plane"], default="grid")
    args = p.parse_args()
    world = W.ensure_world(args.preset, args.seed)
    cfg = lm.MapConfig(ground=args.ground)
    scans = points = 0
    t_total = 0.0
    t_ground = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for run in world.runs:
            t = time.perf_counter()
            m = lm.build_map(world.path / run, Path(tmp) / run, cfg)
            t_total += time.perf_counter() - t
            scans += sum(s["num_scans"] for s in m.submaps)
            points += sum(s["num_points"] + s["num_ground_points"] for s in m.submaps)
            # Ground removal alone, on the first submap's full cloud.
            sm = m.load_submap(0)
            t = time.perf_counter()
            lm.remove_ground(sm.all_points, sm.up, cfg)
            t_ground += time.perf_counter() - t
    print(f"world {world.path.name}: {len(world.runs)} runs")
    print(f"map building ({args.ground} ground removal): {scans:,} scans, {points:,} points in "
          f"{t_total:.2f} s -> {scans / t_total:,.0f} scans/s, {points / t_total / 1e6:.2f} M points/s")
    print(f"ground removal alone: {t_ground / len(world.runs):.3f} s per submap")


if __name__ == "__main__":
    main()
