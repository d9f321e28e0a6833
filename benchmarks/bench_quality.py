"""Localisation quality on the default world: honest vs paper protocol vs the baselines, as Markdown.

    python benchmarks/bench_quality.py                          # small world, seed 0, every frame
    python benchmarks/bench_quality.py --frame-stride 4 --out quality.md
    python benchmarks/bench_quality.py --checkpoint runs/matchnet/best.pt --preset tiny

Runs :func:`mmn.evaluation.evaluate` on the world's held-out traversal with both estimators (the
paper's EPnP-RANSAC and MAGSAC++) and every protocol on the same frames, then prints: the
setting, recall@K (with chance), a Table I-style table per estimator, and the issue's floors
(honest >= 30 % and > random, oracle >= 90 %) as measured, pass or not. Embedding every patch of
every query image takes a while on a CPU (~1 s per image on 2 cores); ``--frame-stride`` trades
frames for time and is printed with the results.
"""

from __future__ import annotations

import argparse
import time

import torch

from mmn import configs
from mmn.checkpoint import load_checkpoint, resolve_checkpoint
from mmn.evaluation import evaluate
from mmn.dataset import dataset_from_args
from mmn.inputs import add_input_arguments
from mmn.utils import write_text_atomic


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_input_arguments(ap, default_world_preset="small")
    ap.add_argument("--frame-stride", type=int, default=1)
    ap.add_argument("--traversal", default=None, help="default: the held-out traversal")
    ap.add_argument("--estimators", default="magsac,epnp")
    ap.add_argument("--settings", default=None, help=f"one of {', '.join(configs.names('localization'))} (default kit)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=None, help="also write the Markdown here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    info = dataset_from_args(args)
    ckpt = resolve_checkpoint(args.checkpoint)
    model, _ = load_checkpoint(ckpt)
    t0 = time.perf_counter()
    estimators = tuple(e for e in args.estimators.split(",") if e)
    ev = evaluate(info.root, model, traversal=args.traversal, estimators=estimators,
                    settings=args.settings, frame_stride=args.frame_stride,
                    cache_dir=info.root / "cache" / "descriptors")
    i = ev.info
    lines = [f"# Localisation quality ({info.world_path.name}, traversal {i['traversal']})", "",
             f"checkpoint `{ckpt}` (preset {i['model']['preset']}, D={i['model']['descriptor_dim']}); "
             f"{i['frames_evaluated']} of {i['frames_total']} query images (stride {i['frame_stride']}); "
             f"settings {i['settings']}; {time.perf_counter() - t0:.0f} s "
             f"(embedding {i['timing_s']['embed_s']:.0f} s, SIFT maps {i['timing_s']['sift_map_s']:.0f} s, "
             f"PnP {i['timing_s']['pnp_s']:.0f} s)", "",
             "## Recall@K of the ground-truth pairs (whole-submap databases)", "",
             "| K | " + " | ".join(str(k) for k in ev.recall["ks"]) + " |",
             "|---|" + "---:|" * len(ev.recall["ks"]),
             "| recall | " + " | ".join(f"{r:.3f}" for r in ev.recall["recall"]) + " |",
             "| chance | " + " | ".join(f"{c:.3f}" for c in ev.recall["chance"]) + " |", ""]
    for e in ev.estimators:
        lines += [f"## {e}", "", ev.table(e)]
        s = ev.summaries(e)
        h, r, o = s["honest"]["success_rate"], s["random"]["success_rate"], s["oracle"]["success_rate"]
        lines += [f"Floors ({e}): honest {100 * h:.1f} % >= 30 %: **{h >= 0.3}**; honest > random "
                  f"({100 * r:.1f} %): **{h > r}**; oracle {100 * o:.1f} % >= 90 %: **{o >= 0.9}**. "
                  f"Honest median errors: {s['honest']['median_t_m'] or float('nan'):.2f} m, "
                  f"{s['honest']['median_r_deg'] or float('nan'):.2f} deg.", ""]
    text = "\n".join(lines)
    print(text)
    if args.out:
        write_text_atomic(args.out, text + "\n")


if __name__ == "__main__":
    main()
