"""Training throughput of 2D3D-MatchNet per preset (forward + backward + Adam) and the share of
step time spent waiting for data, on the built-in synthetic set and on real prepared datasets.

    python benchmarks/bench_train.py                 # tiny and cpu, 2 threads, 0 and 1 loader workers,
                                                     # synthetic + the small world's dataset if built
    python benchmarks/bench_train.py --paper         # also the paper preset (slow on a CPU)
    python benchmarks/bench_train.py --presets cpu --steps 30 --workers 1
    python benchmarks/bench_train.py --data ~/.cache/mmn/worlds/small-seed0/dataset --workers 0 1
    python benchmarks/bench_train.py --precision fp32    # as training would on a CPU without bf16 units

The precision is the trainer's (``--precision auto``: bf16 autocast on CPUs with AMX bf16 units,
fp32 elsewhere; :mod:`mmn.precision`); the header says which one ran. Faster steps leave less time
to hide the loading in, so the data-wait share is worth reading at the precision training uses.
``benchmarks/bench_precision.py`` compares the two precisions in one run.

Columns: median step time; triplets per second and per minute from it; per minute from the total
time and from the fastest step; the share of step time spent waiting for the next batch.

It runs the real training loop (``mmn.train.train``, augmentation on) for each data source:

* ``synthetic``: the built-in synthetic triplet set with its cache off, so every patch is ray-cast
  and every volume sampled on the fly (more work per triplet than reading a prepared dataset);
* a dataset folder (``python -m mmn dataset``): ``mmn.dataset.TripletDataset`` of its train split,
  memory-mapped shards read on the fly, volumes resampled to the preset's number of points -- what
  ``python -m mmn train --data DIR`` does.

A triplet is one anchor patch and two volumes. The first ``--warmup`` steps are left out. Throughput
is given from the median step time (robust to other processes on a shared machine) and from the
total; the load average is printed because other processes on the same cores slow every number
down. Requirement (issue 4): the ``cpu`` preset >= 1,500 triplets/min on 2 cores; data loading must
not be the bottleneck (the data-wait share should stay small).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from mmn import configs
from mmn.precision import PRECISIONS, resolve_precision
from mmn.synthetic_triplets import SyntheticTriplets
from mmn.train import TrainConfig, train
from mmn.utils import data_root


def make_dataset(source: str, num_points: int, min_items: int):
    """The training set of a data source: ``"synthetic"`` or a dataset folder."""
    if source == "synthetic":
        return SyntheticTriplets(max(min_items, 64), num_points=num_points, cache=False)
    from mmn.dataset import TripletDataset

    return TripletDataset(source, split="train", num_points=num_points, seed=0)


def bench(preset: str, batch_size: int, steps: int, warmup: int, workers: int, source: str = "synthetic",
          precision: str = "auto") -> dict:
    cfg_model = configs.get("model", preset)
    dataset = make_dataset(source, cfg_model.num_points, 4 * batch_size * (steps + warmup))
    with tempfile.TemporaryDirectory(prefix="bench_train_") as out:
        cfg = TrainConfig(data=source, preset=preset, out=out, batch_size=batch_size,
                          epochs=1 + (steps + warmup) * batch_size // max(1, len(dataset)),
                          max_steps=steps + warmup, num_workers=workers, val_every=0, checkpoint_every=0,
                          precision=precision, progress=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = train(cfg, dataset=dataset, val_set=False)
    step_s = np.asarray(res.steps["step_s"][warmup:])
    data_s = np.asarray(res.steps["data_s"][warmup:])
    batch = np.asarray(res.steps["batch"][warmup:])
    return {"preset": preset, "source": source, "batch": batch_size, "workers": workers, "steps": len(step_s),
            "median_step_s": float(np.median(step_s)), "best_step_s": float(step_s.min()),
            "triplets_per_s_median": float(np.median(batch) / np.median(step_s)),
            "triplets_per_s_total": float(batch.sum() / step_s.sum()),
            "data_wait_share": float(data_s.sum() / step_s.sum())}


def default_sources() -> list[str]:
    small = data_root() / "worlds" / "small-seed0" / "dataset"
    return ["synthetic"] + ([str(small)] if (small / "dataset.json").exists() else [])


def _short(source: str) -> str:
    if source == "synthetic":
        return source
    p = Path(source)
    return f"{p.parent.name}/{p.name}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=["tiny", "cpu"], choices=configs.names("train"))
    ap.add_argument("--paper", action="store_true", help="also benchmark the paper preset")
    ap.add_argument("--data", nargs="+", default=None,
                    help="'synthetic' and/or dataset folders (default: synthetic and the small world's "
                         "dataset when it is built)")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=12, help="timed steps per configuration")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 1], help="DataLoader worker counts to try")
    ap.add_argument("--precision", default="auto", choices=PRECISIONS,
                    help="the trainer's --precision (default auto: bf16 on AMX CPUs, else fp32)")
    args = ap.parse_args()
    presets = list(args.presets) + (["paper"] if args.paper and "paper" not in args.presets else [])
    sources = args.data or default_sources()
    torch.set_num_threads(args.threads)
    precision = resolve_precision(args.precision, "cpu")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {precision}, batch {args.batch_size}, "
          f"{args.steps} timed steps after {args.warmup} warm-up; load average at start "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"{'data':<22} {'preset':<7} {'workers':>7} {'step s':>8} {'triplets/s':>11} {'triplets/min':>13} "
          f"{'(total)':>9} {'(best step)':>12} {'data wait':>10}")
    results = []
    for source in sources:
        for preset in presets:
            for workers in args.workers:
                t0 = time.perf_counter()
                r = bench(preset, args.batch_size, args.steps if preset != "paper" else max(3, args.steps // 4),
                          args.warmup, workers, source, precision)
                results.append(r)
                print(f"{_short(source):<22} {preset:<7} {workers:>7} {r['median_step_s']:>8.3f} "
                      f"{r['triplets_per_s_median']:>11.1f} {r['triplets_per_s_median'] * 60:>13.0f} "
                      f"{r['triplets_per_s_total'] * 60:>9.0f} {args.batch_size / r['best_step_s'] * 60:>12.0f} "
                      f"{r['data_wait_share']:>10.1%}   ({time.perf_counter() - t0:.0f} s, load "
                      f"{os.getloadavg()[0]:.2f})", flush=True)
    print(f"load average at end {os.getloadavg()[0]:.2f}")
    for r in results:
        if r["preset"] == "cpu":
            ok = r["triplets_per_s_median"] * 60 >= 1500
            print(f"cpu preset, {_short(r['source'])}, {r['workers']} workers: {r['triplets_per_s_median'] * 60:.0f} "
                  f"triplets/min ({'meets' if ok else 'BELOW'} the 1,500/min requirement), data wait "
                  f"{r['data_wait_share']:.1%}")


if __name__ == "__main__":
    main()
