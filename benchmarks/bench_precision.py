"""fp32 against bf16 autocast on this machine, in one run: training steps, patch and volume
embedding per second, the ratio, and what ``precision="auto"`` chooses here (:mod:`mmn.precision`).

    python benchmarks/bench_precision.py                     # the cpu preset, 2 threads
    python benchmarks/bench_precision.py --preset tiny --steps 5 --threads 1

On a CPU with AMX bf16 units bf16 should win; on one without (an AVX2-only EPYC) bf16 is emulated
and loses, which is why "auto" looks at the CPU. Inputs are random (synthetic triplets, random
patches and volumes): the cost does not depend on the content. The training steps are the
trainer's own (:func:`mmn.train.train` on synthetic data, ``max_steps``), timed from its step log.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np
import torch


def _rate(fn, n: int, repeats: int) -> float:
    fn()                                                    # warm-up: allocator, oneDNN kernels
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return n / best


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="cpu", help="model preset (default cpu, the shipped one's)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=8, help="training steps per precision (the first is warm-up)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--n", type=int, default=256, help="patches (and volumes) per embedding measurement")
    p.add_argument("--repeats", type=int, default=2, help="best of this many embedding runs")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)

    from mmn import configs, network, precision as P, train as T
    from mmn.synthetic_triplets import SyntheticTriplets

    flags = sorted(f for f in P.cpu_flags() if f.startswith(("amx", "avx512_bf16", "avx2")))
    print(f"CPU flags: {', '.join(flags) or 'none found'}; precision='auto' chooses "
          f"{P.resolve_precision('auto', 'cpu')} here; {a.threads} threads, preset {a.preset}")
    model_cfg = configs.get("model", a.preset)
    data = SyntheticTriplets(a.batch_size * a.steps, num_points=model_cfg.num_points, seed=0, render=64)
    torch.manual_seed(0)
    model = network.build_model(model_cfg).eval()
    g = np.random.default_rng(0)
    patches = g.integers(0, 256, (a.n, 3, 128, 128), dtype=np.uint8)
    volumes = g.standard_normal((a.n, model_cfg.num_points, 3)).astype(np.float32)
    rows = {}
    for precision in ("fp32", "bf16"):
        with tempfile.TemporaryDirectory() as tmp:
            cfg = T.TrainConfig(data="synthetic", preset=a.preset, out=tmp, batch_size=a.batch_size, epochs=1,
                                max_steps=a.steps, progress=False, checkpoint_every=0, val_every=0,
                                precision=precision)
            res = T.train(cfg, dataset=data, val_set=False)
        step_s = statistics.median(res.steps["step_s"][1:] or res.steps["step_s"])
        rows[precision] = {
            "train triplets/s": a.batch_size / step_s,
            "patches/s": _rate(lambda: model.embed_patches(patches, batch_size=64, precision=precision),
                               a.n, a.repeats),
            "volumes/s": _rate(lambda: model.embed_volumes(volumes, batch_size=64, precision=precision),
                               a.n, a.repeats)}
    print(f"{'':18s} {'fp32':>10s} {'bf16':>10s} {'bf16 / fp32':>12s}")
    for key in rows["fp32"]:
        f, b = rows["fp32"][key], rows["bf16"][key]
        print(f"{key:18s} {f:10.1f} {b:10.1f} {b / f:11.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
