"""The data-scaling study of the learned descriptor (issue 16): recall against the amount of training
data at one training budget, to say which lever limits it -- distinct places, or traversals
(conditions) of each place.

Every arm trains the shipped checkpoint's recipe (``python -m mmn train --model-preset cpu
--all-negatives --seed 0``) on a seeded subset of the training split (``--train-places SHARE``: a
share of the distinct places, every traversal of each; ``--train-traversals N``: N traversals, every
place of each) for the same number of optimiser steps. An epoch is ``epoch_size`` triplets for every
arm (a fresh seeded draw each epoch), so the arms validate at the same steps. Then:

* validation recall@1/@5 (the val split, all volumes of each val submap) of ``best.pt``, the
  checkpoint chosen by validation recall@5, as ``python -m mmn train`` chooses it;
* held-out recall@1/@5/@10 of that checkpoint among all ISS volumes of each test submap of the
  held-out traversal, every ``frame_stride``-th query image (the shipped checkpoint's protocol).

The ``other-world`` arm (``--other-dataset``) trains the same recipe for the same budget on the
whole training split of another world's dataset (a city with more distinct places, say the
``large`` preset's) and is measured on the same held-out traversal as every other arm: the places
lever pulled beyond what the study's own world holds. Its validation columns are its own world's
val split, so they compare with the other arms' only roughly.

Which lever to pull is read on the validation columns; the held-out columns are measured once per
arm and budget and reported beside them. Arms resume (their run folder, bitwise) and their results
are kept in ``<out>/<arm>/heldout-<steps>.json`` (``/`` in an arm name written ``of``), so rerunning
continues where it stopped, and a larger ``steps`` continues the same runs to a longer budget (the
training-length lever) while keeping the shorter budget's results.
``benchmarks/study_data_scaling.py`` is the command line;
notebook 04 shows the committed table (``data/studies/data_scaling.json``) with :func:`plot_study`.

Example:
    >>> records = load_study("data/studies/data_scaling.json")["arms"]      # doctest: +SKIP
    >>> plot_study(records)                                                  # doctest: +SKIP
"""


from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

from .checkpoint import load_checkpoint
from .dataset import DatasetInfo, select_units, unit_places
from .errors import DataFormatError, MissingFileError
from .retrieval import embed_test_data, recall_curve
from .train import TrainConfig, train
from .utils import read_json, write_json_atomic

#: (name, share of places, traversals kept, descriptor size D or None for the preset's); the full set
#: first: it is the reference (the cpu preset's D = 128). The ``dim-`` arms train the full set at
#: another D: the paper's Table II, at the study's budget (notebook 05 shows them).
ARMS = (("all", None, None, None), ("places-1/4", 0.25, None, None), ("places-1/2", 0.5, None, None),
        ("traversals-2", None, 2, None), ("dim-64", None, None, 64), ("dim-256", None, None, 256))
#: The arm that trains on another world's dataset (``--other-dataset``), every pair of its train split.
OTHER_WORLD_ARM = "other-world"


def run_arm(name, places, traversals, args, descriptor_dim=None, train_dataset=None) -> dict:
    """Train one arm (or resume it) and measure it on ``args.dataset``'s held-out traversal; its
    training data is ``train_dataset`` (another world's dataset) when given, else ``args.dataset``."""
    out = Path(args.out) / name.replace("/", "of")           # places-1/4 -> places-1of4
    done = out / f"heldout-{args.steps}.json"
    if done.exists():
        return json.loads(done.read_text())
    if args.table_only:
        return {}
    train_dataset = Path(train_dataset or args.dataset)
    info = DatasetInfo(train_dataset)
    units = select_units(info, "train", places=places, traversals=traversals, seed=args.seed)
    epochs = math.ceil(args.steps / math.ceil(args.epoch_size / args.batch_size))
    config = TrainConfig(data=str(train_dataset), out=str(out), preset="cpu", seed=args.seed,
                         all_negatives=True, epochs=epochs, epoch_size=args.epoch_size,
                         batch_size=args.batch_size, train_places=places, train_traversals=traversals,
                         descriptor_dim=descriptor_dim, resume=(out / "last.pt").exists(), num_workers=args.num_workers,
                         progress=not args.no_progress)
    result = train(config, command=config.command_line())
    # the table's command makes the arm from scratch (the study adds --resume to continue one)
    command = dataclasses.replace(config, resume=False).command_line()
    best = result.metrics.get("best") or {}
    model, _ = load_checkpoint(result.best_checkpoint)
    curve = recall_curve(embed_test_data(model, args.dataset, frame_stride=args.frame_stride,
                                         show_progress=not args.no_progress, patches="paired"))
    record = {
        "arm": name, "train_places": places, "train_traversals": traversals,
        "descriptor_dim": int(model.config.descriptor_dim),
        "units": len(units), "pairs": int(sum(e["pairs"] for e in units)),
        "volumes": int(sum(e["volumes"] for e in units)),
        "places": int(len(set(_unit_place_ids(info, units)))),
        "traversals": len({e["run"] for e in units}),
        "steps": len(result.steps["step"]),
        "epochs": [{"epoch": e["epoch"], "step": e["step"], "train_loss": e["train_loss"],
                    "recall@1": e.get("val", {}).get("recall@1"), "recall@5": e.get("val", {}).get("recall@5")}
                   for e in result.epochs],
        "best_epoch": best.get("epoch"),
        "val_recall@1": best.get("recall@1"), "val_recall@5": best.get("recall@5"),
        "val_chance@5": best.get("chance@5"),
        "heldout": curve, "command": command, "resumed": bool(config.resume),
        "frame_stride": args.frame_stride, "train_dataset": str(train_dataset),
        "heldout_dataset": str(args.dataset), "precision": result.config.precision,
    }
    write_json_atomic(done, record)
    return record


def _unit_place_ids(info, units):
    all_units = info.units("train")
    ids = unit_places(info, all_units)
    index = {e["dir"]: i for i, e in enumerate(all_units)}
    return [int(ids[index[e["dir"]]]) for e in units]


def print_table(records) -> None:
    """Print the study's table (one row per arm)."""
    print(f"{'arm':<14}{'places':>7}{'trav':>5}{'D':>5}{'pairs':>7}{'volumes':>8}{'steps':>6}  "
          f"{'val r@1':>7}{'val r@5':>8}  {'held r@1':>8}{'held r@5':>9}{'held r@10':>10}{'med rank':>9}")
    for r in records:
        h = r["heldout"]
        rec = dict(zip(h["ks"], h["recall"]))
        print(f"{r['arm']:<14}{r['places']:>7}{r['traversals']:>5}{_descriptor_dim(r):>5}{r['pairs']:>7}{r['volumes']:>8}"
              f"{r['steps']:>6}  {r['val_recall@1']:>7.3f}{r['val_recall@5']:>8.3f}  "
              f"{rec.get(1, float('nan')):>8.4f}{rec.get(5, float('nan')):>9.4f}"
              f"{rec.get(10, float('nan')):>10.4f}{h['median_rank']:>9.0f}")
    if records:
        h = records[0]["heldout"]
        ch = dict(zip(h["ks"], h["chance"]))
        print(f"chance (held-out, ~{h['mean_volumes']:.0f} volumes per submap): r@1 {ch.get(1, float('nan')):.4f}, "
              f"r@5 {ch.get(5, float('nan')):.4f}; validation chance@5 {records[0]['val_chance@5']:.3f}")


def _descriptor_dim(record) -> int:
    """An arm's D; records written before D was recorded are the cpu preset's D = 128."""
    return record.get("descriptor_dim") or 128


def dimension_rows(records) -> list[dict]:
    """The study's rows that differ only in the descriptor size D (the ``all`` arm and the ``dim-``
    arms), sorted by D: the paper's Table II at the study's budget."""
    rows = [r for r in records if r["arm"] == "all" or r["arm"].startswith("dim-")]
    return sorted(rows, key=_descriptor_dim)


def format_dimension_rows(records, markdown: bool = True) -> str:
    """:func:`dimension_rows` as a table: D, validation recall@1/@5, held-out recall@1/@5/@10,
    median rank, with the held-out chance below it."""
    rows = dimension_rows(records)
    head = ["D", "steps", "val r@1", "val r@5", "held-out r@1", "held-out r@5", "held-out r@10", "median rank"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---:|" * len(head)] if markdown else ["  ".join(head)]
    for r in rows:
        rec = dict(zip(r["heldout"]["ks"], r["heldout"]["recall"]))
        cells = [str(_descriptor_dim(r)), str(r["steps"]), f"{r['val_recall@1']:.3f}",
                 f"{r['val_recall@5']:.3f}", f"{rec.get(1, float('nan')):.4f}", f"{rec.get(5, float('nan')):.4f}",
                 f"{rec.get(10, float('nan')):.4f}", f"{r['heldout']['median_rank']:.0f}"]
        lines.append("| " + " | ".join(cells) + " |" if markdown else "  ".join(cells))
    if rows:
        ch = dict(zip(rows[0]["heldout"]["ks"], rows[0]["heldout"]["chance"]))
        lines.append("")
        lines.append(f"chance: validation r@5 {rows[0]['val_chance@5']:.3f}; held-out r@1 {ch.get(1, float('nan')):.4f}, "
                     f"r@5 {ch.get(5, float('nan')):.4f} (~{rows[0]['heldout']['mean_volumes']:.0f} volumes per submap)")
    return "\n".join(lines)


def load_study(path) -> dict:
    """A study table written by ``--json`` (``{"steps", "epoch_size", "frame_stride", "dataset", "arms"}``)."""
    path = Path(path)
    if not path.exists():
        raise MissingFileError("no data-scaling table (python benchmarks/study_data_scaling.py ... --json)", path)
    table = read_json(path)
    if not isinstance(table, dict) or "arms" not in table:
        raise DataFormatError("not a data-scaling table (no 'arms')", path)
    return table


def plot_study(records, path=None):
    """The study's figure: validation and held-out recall@5 against the training pairs, one line
    for fewer places and one for fewer traversals, the full set shared. Returns the figure;
    ``path`` also writes it (PNG)."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6), constrained_layout=True)
    held5 = (lambda r: dict(zip(r["heldout"]["ks"], r["heldout"]["recall"]))[5])
    chance = {"val": records[0].get("val_chance@5") if records else None,
              "held": dict(zip(records[0]["heldout"]["ks"], records[0]["heldout"]["chance"]))[5] if records else None}
    pairs = [r["pairs"] for r in records] or [1]
    for ax, key, label in ((axes[0], "val", "validation recall@5 (best epoch, ~33 volumes/submap)"),
                           (axes[1], "held", "held-out recall@5 (~1,100 volumes/submap)")):
        top = 0.0
        for group, marker, colour, text, dy in (("places", "o", "tab:blue", "fewer places, every traversal", 9),
                                                ("traversals", "s", "tab:orange", "fewer traversals, every place", -15)):
            rows = sorted((r for r in records if r["arm"] == "all" or r["arm"].startswith(group)),
                          key=lambda r: r["pairs"])
            x = [r["pairs"] for r in rows]
            y = [r["val_recall@5"] if key == "val" else held5(r) for r in rows]
            top = max([top] + y)
            ax.plot(x, y, marker=marker, color=colour, label=text, lw=2, ms=7)
            for r, xi, yi in zip(rows, x, y):
                if r["arm"] == "all" and group != "places":
                    continue                                   # labelled once
                ax.annotate(f"{r['places']} places x {r['traversals']} trav.", (xi, yi), textcoords="offset points",
                            xytext=(0, dy if r["arm"] != "all" else 9), ha="center", fontsize=8,
                            color=colour if r["arm"] != "all" else "black")
        ax.set_xlim(min(pairs) / 1.5, max(pairs) * 1.5)
        if chance[key] is not None:
            ax.axhline(chance[key], color="0.5", ls="--", lw=1, label="chance (random descriptors)")
        ax.set_ylim(0, 1.25 * max(top, chance[key] or 0) + 1e-6)
        ax.set_xscale("log")
        ax.set_xlabel("training pairs (log scale)")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    steps = records[0]["steps"] if records else 0
    fig.suptitle(f"Recall against training data, {steps} steps of 32 triplets for every arm (cpu preset)")
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python benchmarks/study_data_scaling.py",
                                description="The data-scaling study of the learned descriptor (mmn.data_scaling).")
    p.add_argument("--dataset", required=True, type=Path)
    p.add_argument("--out", required=True, type=Path, help="a folder for the arms' run folders and results")
    p.add_argument("--steps", type=int, default=800, help="optimiser steps per arm (the same budget for every arm)")
    p.add_argument("--epoch-size", type=int, default=3200, help="triplets per epoch (every arm)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--frame-stride", type=int, default=14)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-workers", type=int, default=1)
    p.add_argument("--arms", nargs="*", default=[a[0] for a in ARMS],
                   choices=[a[0] for a in ARMS] + [OTHER_WORLD_ARM],
                   help=f"the arms to run (default: every arm but {OTHER_WORLD_ARM}, which needs --other-dataset)")
    p.add_argument("--other-dataset", type=Path, default=None,
                   help=f"another world's dataset: the {OTHER_WORLD_ARM} arm trains on its whole train split")
    p.add_argument("--table-only", action="store_true", help="print the arms already done; train nothing")
    p.add_argument("--figure", type=Path, default=None, help="write the figure here (PNG)")
    p.add_argument("--json", type=Path, default=None, help="write the table here")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if OTHER_WORLD_ARM in args.arms and args.other_dataset is None:
        p.error(f"the {OTHER_WORLD_ARM} arm needs --other-dataset")
    records = []
    for name, places, traversals, dim in ARMS:
        if name in args.arms:
            r = run_arm(name, places, traversals, args, dim)
            if r:
                records.append(r)
    if OTHER_WORLD_ARM in args.arms:
        r = run_arm(OTHER_WORLD_ARM, None, None, args, train_dataset=args.other_dataset)
        if r:
            records.append(r)
    print_table(records)
    if args.figure and records:
        import matplotlib
        matplotlib.use("Agg")
        plot_study(records, args.figure)
    if args.json and records:
        write_json_atomic(args.json, {"steps": args.steps, "epoch_size": args.epoch_size,
                                      "frame_stride": args.frame_stride, "dataset": str(args.dataset),
                                      "arms": records})
    return 0

