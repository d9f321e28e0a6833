"""Does fine-tuning on the home city help? Validation-slice recall of checkpoints along a run.

    python benchmarks/study_finetune.py --dataset ~/.cache/mmn/worlds/small-seed0/dataset \\
        --baseline data/checkpoints/matchnet_large.pt --checkpoints RUN/step500.pt RUN/step1000.pt \\
        --json finetune_small.json --figure finetune_small.png

Each checkpoint (and the ``--baseline`` it started from, ``python -m mmn train --init``) is measured
on the validation slice only: the test submaps of the dataset's mapping traversals, every
``--frame-stride``-th image, the true volume's rank among all ISS volumes of its submap
(:func:`mmn.retrieval.recall_curve`, the measure the shipped checkpoint was chosen by). The held-out
traversal is never read. Checkpoints along one run are copies of its ``last.pt`` at those steps;
``--max-steps N`` of the run's own command gives the same weights, since resume is bitwise.
It prints one row per checkpoint, writes them as JSON and draws recall@1/@5 against the step;
``--compare OTHER.json`` draws an earlier study's run beside it (for instance fine-tuning on the home
city alone against the home city and other worlds, ``python -m mmn train --extra-dataset``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mmn.checkpoint import file_sha256, load_checkpoint
from mmn.retrieval import embed_test_data, recall_curve
from mmn.utils import write_json_atomic


def measure(checkpoint, dataset, frame_stride: int) -> dict:
    """Validation-slice recall of one checkpoint (the mapping traversals' test submaps)."""
    model, ckpt = load_checkpoint(checkpoint)
    train_config = ckpt.get("train_config") or {}
    rc = recall_curve(embed_test_data(model, dataset, traversal="mapping", frame_stride=frame_stride,
                                      show_progress=False, patches="paired"))
    at = dict(zip(rc["ks"], rc["recall"]))
    chance = dict(zip(rc["ks"], rc["chance"]))
    return {"checkpoint": str(checkpoint), "sha256": file_sha256(checkpoint),
            "init": train_config.get("init"), "step": int(ckpt.get("step") or 0),
            "train_data": [train_config.get("data")] + list(train_config.get("extra_data") or []),
            "recall@1": at[1], "recall@5": at[5], "recall@10": at[10], "chance@1": chance[1],
            "chance@5": chance[5], "median_rank": rc["median_rank"], "pairs": rc["pairs"],
            "frames": rc["frames"], "mean_volumes": rc["mean_volumes"]}


def draw(rows: list[dict], baseline: dict, path: Path, label: str = "fine-tuned",
         compare: tuple[list[dict], str] | None = None) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.4))
    runs = [(rows, label, "o-")] + ([(compare[0], compare[1], "s:")] if compare else [])
    for k, colour in ((1, "tab:blue"), (5, "tab:orange"), (10, "tab:green")):
        for run_rows, _, style in runs:
            ax.plot([0] + [r["step"] for r in run_rows],
                    [baseline[f"recall@{k}"]] + [r[f"recall@{k}"] for r in run_rows], style, color=colour,
                    label=f"recall@{k}" if style == "o-" else None)
        ax.axhline(baseline[f"recall@{k}"], color=colour, ls="--", lw=0.8)
    ax.plot([], [], "k--", lw=0.8, label="the checkpoint it started from")
    if compare:
        for _, run_label, style in runs:
            ax.plot([], [], style, color="0.3", label=run_label)
    ax.set(xlabel="fine-tuning steps (0: the starting checkpoint)", ylabel="recall on the validation slice",
           ylim=(0, 1.35 * max(r["recall@10"] for r in rows + [baseline])),
           title=f"validation slice: {baseline['frames']} images, {baseline['pairs']:,} pairs, "
                 f"~{baseline['mean_volumes']:.0f} volumes per submap")
    ax.legend(fontsize=8, ncol=3, loc="upper center")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", help="the dataset (not read with --table-only)")
    ap.add_argument("--baseline", help="the checkpoint the run started from (--init)")
    ap.add_argument("--checkpoints", nargs="+", default=[], help="checkpoints along the run")
    ap.add_argument("--table-only", action="store_true",
                    help="read the rows back from --json (no measuring) and print and draw them")
    ap.add_argument("--frame-stride", type=int, default=3)
    ap.add_argument("--json", default=None)
    ap.add_argument("--figure", default=None)
    ap.add_argument("--label", default="fine-tuned", help="this run's name in the figure")
    ap.add_argument("--compare", metavar="JSON", default=None,
                    help="an earlier study's JSON whose run is drawn beside this one (same baseline)")
    ap.add_argument("--compare-label", default="earlier run", help="its name in the figure")
    a = ap.parse_args(argv)
    if a.table_only and not a.json:
        ap.error("--table-only reads --json")
    if not a.table_only and not (a.baseline and a.checkpoints):
        ap.error("give --baseline and --checkpoints (or --table-only --json FILE)")
    if a.table_only:
        record = json.loads(Path(a.json).read_text())
        baseline, rows = record["baseline"], record["checkpoints"]
    else:
        baseline = measure(a.baseline, a.dataset, a.frame_stride)
        rows = sorted((measure(c, a.dataset, a.frame_stride) for c in a.checkpoints), key=lambda r: r["step"])
    print(f"validation slice: {baseline['frames']} images (frame stride {a.frame_stride}), {baseline['pairs']} pairs, "
          f"~{baseline['mean_volumes']:.0f} volumes per submap; chance@1 {baseline['chance@1']:.4f}, "
          f"chance@5 {baseline['chance@5']:.4f}\n")
    print("| checkpoint | fine-tuning steps | recall@1 | recall@5 | recall@10 | median rank |")
    print("|---|---|---|---|---|---|")
    for r, steps in [(baseline, 0)] + [(r, r["step"]) for r in rows]:
        print(f"| {Path(r['checkpoint']).name} | {steps:,} | {r['recall@1']:.4f} | {r['recall@5']:.4f} | "
              f"{r['recall@10']:.3f} | {r['median_rank']:.0f} |")
    if a.json and not a.table_only:
        write_json_atomic(a.json, {"baseline": baseline, "checkpoints": rows, "frame_stride": a.frame_stride,
                                   "dataset": str(a.dataset), "traversal": "mapping"})
    if a.figure:
        compare = None
        if a.compare:
            compare = (json.loads(Path(a.compare).read_text())["checkpoints"], a.compare_label)
        draw(rows, baseline, Path(a.figure), label=a.label, compare=compare)
    if not np.isfinite(baseline["recall@5"]):
        print("no ground-truth pairs on the validation slice", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
