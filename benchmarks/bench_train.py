"""Training throughput of 2D3D-MatchNet per preset (forward + backward + Adam, fp32) and the share of
step time spent waiting for data.

    python benchmarks/bench_train.py                 # tiny and cpu, 2 threads, 0 and 1 loader workers
    python benchmarks/bench_train.py --paper         # also the paper preset (slow on a CPU)
    python benchmarks/bench_train.py --presets cpu --steps 30 --workers 1

Columns: median step time; triplets per second and per minute from it; per minute from the total
time and from the fastest step; the share of step time spent waiting for the next batch.

It runs the real training loop (``mmn.train.train``) on the built-in synthetic triplet set with its
cache off, so every patch is ray-cast and every volume sampled on the fly (more work per triplet than
reading a prepared dataset). A triplet is one anchor patch and two volumes. The first ``--warmup``
steps are left out. Throughput is given from the median step time (robust to other processes on a
shared machine) and from the total; the load average is printed because other processes on the same
cores slow every number down. Requirement (issue 4): the ``cpu`` preset >= 1,500 triplets/min on
2 cores.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings

import numpy as np
import torch

from mmn import network
from mmn.train import TRAIN_PRESETS, SyntheticTriplets, TrainConfig, train


def bench(preset: str, batch_size: int, steps: int, warmup: int, workers: int) -> dict:
    cfg_model = network.PRESETS[preset]
    dataset = SyntheticTriplets(max(4 * batch_size * (steps + warmup), 64), num_points=cfg_model.num_points,
                                cache=False)
    with tempfile.TemporaryDirectory(prefix="bench_train_") as out:
        cfg = TrainConfig(data="synthetic", preset=preset, out=out, batch_size=batch_size, epochs=1,
                          max_steps=steps + warmup, num_workers=workers, val_every=0, checkpoint_every=0,
                          progress=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = train(cfg, dataset=dataset, val_set=False)
    step_s = np.asarray(res.steps["step_s"][warmup:])
    data_s = np.asarray(res.steps["data_s"][warmup:])
    batch = np.asarray(res.steps["batch"][warmup:])
    return {"preset": preset, "batch": batch_size, "workers": workers, "steps": len(step_s),
            "median_step_s": float(np.median(step_s)), "best_step_s": float(step_s.min()),
            "triplets_per_s_median": float(batch_size / np.median(step_s)),
            "triplets_per_s_total": float(batch.sum() / step_s.sum()),
            "data_wait_share": float(data_s.sum() / step_s.sum())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=["tiny", "cpu"], choices=sorted(TRAIN_PRESETS))
    ap.add_argument("--paper", action="store_true", help="also benchmark the paper preset")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=12, help="timed steps per configuration")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 1], help="DataLoader worker counts to try")
    args = ap.parse_args()
    presets = list(args.presets) + (["paper"] if args.paper and "paper" not in args.presets else [])
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, fp32, batch {args.batch_size}, "
          f"{args.steps} timed steps after {args.warmup} warm-up; load average at start "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"{'preset':<7} {'workers':>7} {'step s':>8} {'triplets/s':>11} {'triplets/min':>13} "
          f"{'(total)':>9} {'(best step)':>12} {'data wait':>10}")
    results = []
    for preset in presets:
        for workers in args.workers:
            t0 = time.perf_counter()
            r = bench(preset, args.batch_size, args.steps if preset != "paper" else max(3, args.steps // 4),
                      args.warmup, workers)
            results.append(r)
            print(f"{preset:<7} {workers:>7} {r['median_step_s']:>8.3f} {r['triplets_per_s_median']:>11.1f} "
                  f"{r['triplets_per_s_median'] * 60:>13.0f} {r['triplets_per_s_total'] * 60:>9.0f} "
                  f"{args.batch_size / r['best_step_s'] * 60:>12.0f} "
                  f"{r['data_wait_share']:>10.1%}   ({time.perf_counter() - t0:.0f} s, load "
                  f"{os.getloadavg()[0]:.2f})", flush=True)
    print(f"load average at end {os.getloadavg()[0]:.2f}")
    for r in results:
        if r["preset"] == "cpu":
            ok = r["triplets_per_s_median"] * 60 >= 1500
            print(f"cpu preset, {r['workers']} workers: {r['triplets_per_s_median'] * 60:.0f} triplets/min "
                  f"({'meets' if ok else 'BELOW'} the 1,500/min requirement)")


if __name__ == "__main__":
    main()
