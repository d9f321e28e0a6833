"""Test-time embedding throughput: patches and volumes per second, with and without the inference
copies that :meth:`mmn.network.MatchNet.embed_patches` and ``embed_volumes`` use (batch norm folded
into the convolutions and linear layers, channels-last memory for patches, ``torch.inference_mode``).

    python benchmarks/bench_embed.py                       # the shipped checkpoint, 2 threads
    python benchmarks/bench_embed.py --checkpoint runs/matchnet/best.pt --threads 1 --n 512

Embedding every SIFT patch of every query image is the largest single cost of ``python -m mmn demo``
and notebooks 05-07 on a CPU, so this is the number that bounds them. Inputs are random (uint8
patches of the dataset's 128x128 size, Gaussian volumes): the network's cost does not depend on the
content. Prints one line per variant and the largest difference between the two patch variants'
descriptors, and of the two volume variants' (float rounding only).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def _rate(fn, data, batch_size: int, repeats: int) -> tuple[float, np.ndarray]:
    fn(data[:batch_size], batch_size)                       # warm-up: allocator, oneDNN kernels
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn(data, batch_size)
        best = min(best, time.perf_counter() - t0)
    return len(data) / best, out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default=None, help="default: the shipped checkpoint")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--n", type=int, default=1024, help="patches (and 2n volumes) per measurement")
    p.add_argument("--batch-size", type=int, default=64, help="the test-time batch (mmn.retrieval)")
    p.add_argument("--repeats", type=int, default=3, help="best of this many runs")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)

    from mmn.checkpoint import default_checkpoint, load_checkpoint

    model, _ = load_checkpoint(a.checkpoint or default_checkpoint())
    model.eval()
    g = np.random.default_rng(0)
    size = 128
    patches = g.integers(0, 256, (a.n, 3, size, size), dtype=np.uint8)
    volumes = g.standard_normal((2 * a.n, model.config.num_points, 3)).astype(np.float32)

    def plain(d, bs, branch=model.image_branch):
        out = []
        with torch.no_grad():
            for s in range(0, len(d), bs):
                out.append(branch(torch.from_numpy(d[s:s + bs])).numpy())
        return np.concatenate(out)

    print(f"checkpoint preset {model.config.preset}: patches {size}x{size} -> {model.config.patch_size}, "
          f"{model.config.num_points} points, D={model.config.descriptor_dim}; {a.threads} threads, "
          f"batch {a.batch_size}, best of {a.repeats}")
    r_plain, d_plain = _rate(plain, patches, a.batch_size, a.repeats)
    print(f"  patches, the branch as trained (batch norm, NCHW):  {r_plain:7.0f} /s")
    r_fast, d_fast = _rate(lambda d, bs: model.embed_patches(d, batch_size=bs), patches, a.batch_size,
                           a.repeats)
    print(f"  patches, embed_patches (folded BN, channels-last): {r_fast:7.0f} /s   "
          f"({r_fast / r_plain:.2f}x; max |difference| {np.abs(d_fast - d_plain).max():.1e})")
    r_vol_plain, v_plain = _rate(lambda d, bs: plain(d, bs, model.point_branch), volumes, a.batch_size, a.repeats)
    print(f"  volumes, the branch as trained (batch norm):        {r_vol_plain:7.0f} /s")
    r_vol, v_fast = _rate(lambda d, bs: model.embed_volumes(d, batch_size=bs), volumes, a.batch_size, a.repeats)
    print(f"  volumes, embed_volumes (folded BN):                {r_vol:7.0f} /s   "
          f"({r_vol / r_vol_plain:.2f}x; max |difference| {np.abs(v_fast - v_plain).max():.1e})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
