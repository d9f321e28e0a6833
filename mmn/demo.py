"""The kit's main job: one world, end to end, from Lidar maps to camera localisation.

::

    python -m mmn demo                       # the small world of seed 0, the shipped checkpoint
    python -m mmn demo --preset tiny --seed 3 --out runs/mine

Steps (each resumable, so a second run only re-evaluates):

1. the world (:func:`mmn.world.ensure_world`; generated if missing, default preset ``small``);
2. its Lidar maps and the held-out traversal's test data (:func:`mmn.dataset.ensure_dataset` with
   ``held_out_only=True``: a trained checkpoint needs no training pairs, so only the held-out
   traversal's submaps are mined -- a fifth of the mining; notebooks 03-04 or ``python -m mmn
   dataset`` finish the dataset later, reusing them);
3. the checkpoint: ``--checkpoint`` or the shipped one (:func:`mmn.train.default_checkpoint`);
4. localisation of the held-out traversal's query images (:func:`mmn.localize.evaluate`) under
   both protocols -- ``honest`` (all top-K candidates, no ground truth) and ``paper`` (the authors'
   oracle filter) -- and every baseline (``oracle``, ``random``, ``sift_map``), all on the same
   frames, with two estimators: ``vote`` (gravity-aware pose voting, :mod:`mmn.pose_voting`, with
   the match likelihood beside the checkpoint) and ``magsac`` (PnP inside RANSAC).

It prints a Table I-style table and writes, atomically, into ``--out`` (default
``runs/demo-<preset>-seed<N>`` under the current folder):

* ``results.json``: ``{"protocols": {"honest": {...}, "paper": {...}, "oracle": {...},
  "random": {...}, "sift_map": {...}}, ...}``, each a :func:`mmn.localize.summarize` summary
  (``success_rate`` at (10 m, 45 deg) in 0-1, ``median_t_m``, ``median_r_deg``, ``frames``, ...)
  of the first estimator (``estimator``; every estimator's in ``by_estimator``), plus the
  retrieval recall and what was run (``info``, with the vote estimator's priors in ``info.vote``);
* ``records.json`` (one record per frame, protocol and estimator), ``table.md``,
  ``success_curves.png`` (the paper's Fig. 8) and ``recall.png`` (its Fig. 6).

**Frames.** Embedding every SIFT patch of every query image is the expensive step on a CPU
(~350 patches/s on 2 cores with the cpu preset, ``benchmarks/bench_embed.py``), so by default the
demo evaluates at most ``--max-frames`` (100) query images of the held-out traversal: every n-th
image of each submap, n chosen to stay below that number (consecutive images are under a metre
apart). The choice is printed and recorded in
``results.json`` (``info.frame_stride``, ``info.frames_evaluated``, ``info.frames_total``);
``--all-frames`` evaluates every image.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

from .errors import CheckpointError, ConfigError

DEFAULT_PRESET = "small"
DEFAULT_MAX_FRAMES = 100
#: The first estimator's numbers are results.json's ``protocols``; every one is in ``by_estimator``.
DEFAULT_ESTIMATORS = ("vote", "magsac")


def default_out(preset: str, seed: int) -> Path:
    """``runs/demo-<preset>-seed<N>`` under the current folder."""
    return Path("runs") / f"demo-{preset}-seed{int(seed)}"


def resolve_checkpoint(path=None) -> Path:
    """``path`` if given, else the shipped checkpoint; a clear error when there is none."""
    if path is not None:
        p = Path(path)
        if not p.exists():
            from .errors import MissingFileError

            raise MissingFileError("checkpoint not found", p)
        return p
    from . import train

    finder = getattr(train, "default_checkpoint", None)
    found = finder() if finder is not None else None
    if found is None or not Path(found).exists():
        raise CheckpointError("no shipped checkpoint found (data/checkpoints/matchnet_small.pt); "
                              "train one with 'python -m mmn train' and pass --checkpoint PATH")
    return Path(found)


def count_test_frames(dataset_root, traversal: str | None = None) -> int:
    """Query images of the evaluated test submaps (without loading them)."""
    return int(sum(_frames_per_submap(dataset_root, traversal)))


def choose_stride(total_frames: int, max_frames: int | None) -> int:
    """The smallest stride that evaluates at most ``max_frames`` of ``total_frames`` (None: 1)."""
    if max_frames is None or total_frames <= max_frames:
        return 1
    if max_frames < 1:
        raise ConfigError(f"max_frames must be >= 1, got {max_frames}")
    return int(math.ceil(total_frames / max_frames))


def write_outputs(ev, out: Path, estimator: str | None = None) -> dict:
    """results.json, records.json, table.md and the figures, each written atomically."""
    import matplotlib

    if "matplotlib.pyplot" not in sys.modules:  # a script: no display; Jupyter keeps its backend
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .retrieval import plot_recall_curves
    from .utils import atomic_path, write_json_atomic, write_text_atomic

    out.mkdir(parents=True, exist_ok=True)
    results = ev.results(estimator)
    write_json_atomic(out / "records.json", ev.records_json())
    tables = "\n".join(f"## {e}\n\n{ev.table(e)}" for e in ev.estimators)
    write_text_atomic(out / "table.md", tables)
    fig = ev.plot_curves(estimator)
    with atomic_path(out / "success_curves.png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    fig = plot_recall_curves({"MatchNet": ev.recall}, title="top-K recall (held-out traversal)")
    with atomic_path(out / "recall.png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    results["files"] = {k: str(out / k) for k in ("records.json", "table.md", "success_curves.png",
                                                  "recall.png")}
    write_json_atomic(out / "results.json", results)   # last: marks the run complete
    return results


def run_demo(preset: str = DEFAULT_PRESET, seed: int = 0, out=None, checkpoint=None, world_dir=None,
             dataset_dir=None, max_frames: int | None = DEFAULT_MAX_FRAMES, frame_stride: int | None = None,
             estimators=DEFAULT_ESTIMATORS, protocols=None, k: int | None = None, settings: str | None = None,
             show_progress: bool | None = None, log=print) -> dict:
    """Everything :mod:`mmn.demo` describes; returns the ``results.json`` content."""
    import torch

    from . import dataset as D
    from . import localize as L
    from . import world as W
    from .train import load_checkpoint

    t0 = time.perf_counter()
    out = Path(out) if out is not None else default_out(preset, seed)
    ckpt = resolve_checkpoint(checkpoint)           # fail early, before generating anything
    if dataset_dir is not None:
        info = D.DatasetInfo(dataset_dir)
    else:
        if world_dir is not None:
            world = W.World(world_dir) if (Path(world_dir) / "world.json").exists() else None
            if world is None:
                raise ConfigError(f"{world_dir}: not a world folder (no world.json); use --preset/--seed "
                                  "to generate one")
        else:
            log(f"[demo] world: preset {preset}, seed {seed} (generated if missing)")
            world = W.ensure_world(preset, seed=seed)
        log(f"[demo] world at {world.path}; maps and the held-out traversal's test data (built if missing)")
        info = D.ensure_dataset(world, held_out_only=True)
    t_data = time.perf_counter() - t0
    total = count_test_frames(info.root)
    stride = int(frame_stride) if frame_stride is not None else choose_stride(total, max_frames)
    n_eval = sum(len(range(0, n, stride)) for n in _frames_per_submap(info.root))
    log(f"[demo] data ready in {t_data:.0f} s; evaluating {n_eval} of {total} query images of the held-out "
        f"traversal (every {stride}{_ordinal(stride)} image of each submap"
        + ("; --all-frames for every image)" if stride > 1 else ")"))
    model, meta = load_checkpoint(ckpt)
    if torch.get_num_threads() > 2:
        torch.set_num_threads(2)        # the kit's budget: 2 cores
    log(f"[demo] checkpoint {ckpt} (preset {model.config.preset}, D={model.config.descriptor_dim})")
    likelihood = None
    if any(e in L.PRIOR_ESTIMATORS for e in estimators):
        from .pose_voting import checkpoint_likelihood, likelihood_path

        likelihood = checkpoint_likelihood(ckpt, model)
        log(f"[demo] vote estimator: match likelihood {likelihood_path(ckpt)}" if likelihood is not None else
            f"[demo] vote estimator: no match likelihood beside the checkpoint (python -m mmn calibrate "
            f"fits one); verifying by inlier count")
    ev = L.evaluate(info.root, model, protocols=tuple(protocols or L.ALL_PROTOCOLS),
                    estimators=tuple(estimators), settings=settings, k=k, frame_stride=stride,
                    cache_dir=out / "descriptors", show_progress=show_progress, likelihood=likelihood)
    ev.info["checkpoint"] = str(ckpt)
    ev.info["data_time_s"] = t_data
    ev.info["total_time_s"] = time.perf_counter() - t0
    results = write_outputs(ev, out)
    for e in ev.estimators:
        log(f"\nLocalisation on the held-out traversal {ev.info['traversal']} ({e}, top-{ev.info['settings']['k']}):\n")
        log(ev.table(e, markdown=False))
    rec = dict(zip(ev.recall["ks"], ev.recall["recall"]))
    ch = dict(zip(ev.recall["ks"], ev.recall["chance"]))
    log(f"\ntop-K recall of the ground-truth pairs: @1 {rec[1]:.3f} (chance {ch[1]:.3f}), "
        f"@5 {rec[5]:.3f} (chance {ch[5]:.3f}), @10 {rec[10]:.3f} (chance {ch[10]:.3f})")
    honest = results["protocols"].get("honest") or {}
    if honest.get("frames_with_4_correct") is not None:
        log(f"honest candidates: {honest['frames_with_4_correct']} of {honest['frames']} images "
            f"({100 * honest['frames_with_4_correct_rate']:.1f} %) have >= 4 correct matches among their "
            f"top-{ev.info['settings']['k']} candidates (the most PnP-RANSAC can localise; vote also "
            f"scores poses with every descriptor rank)")
    if ev.info.get("vote"):
        v = ev.info["vote"]
        log(f"vote estimator priors: up direction from the query's INS roll and pitch; camera "
            f"{v['camera_height_m']:.2f} m above the map's ground (measured on {', '.join(v['camera_height_from'])})")
    log(f"[demo] wrote {out / 'results.json'} and figures in {time.perf_counter() - t0:.0f} s")
    return results


def _frames_per_submap(dataset_root, traversal: str | None = None) -> list[int]:
    from .retrieval import evaluation_submaps, frames_per_submap

    return frames_per_submap(dataset_root, evaluation_submaps(dataset_root, traversal))


def _ordinal(n: int) -> str:
    return "st" if n == 1 else "nd" if n == 2 else "rd" if n == 3 else "th"


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="Outputs: results.json, records.json, table.md, "
                                        "success_curves.png, recall.png in --out.")
    ap.add_argument("--preset", default=DEFAULT_PRESET, help="world preset (default: small)")
    ap.add_argument("--seed", type=int, default=0, help="world seed: another seed builds another city")
    ap.add_argument("--out", default=None, help="output folder (default: runs/demo-<preset>-seed<N>)")
    ap.add_argument("--world", default=None, help="use this existing world folder instead of --preset/--seed")
    ap.add_argument("--dataset", default=None, help="use this built dataset folder (implies its world)")
    ap.add_argument("--checkpoint", default=None, help="MatchNet checkpoint (default: the shipped one)")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--max-frames", type=int, default=DEFAULT_MAX_FRAMES,
                   help=f"evaluate at most this many query images, evenly spaced (default {DEFAULT_MAX_FRAMES})")
    g.add_argument("--frame-stride", type=int, default=None, help="evaluate every n-th query image")
    g.add_argument("--all-frames", action="store_true", help="evaluate every query image")
    ap.add_argument("--estimator", default=",".join(DEFAULT_ESTIMATORS),
                    help="comma-separated estimators: vote (gravity-aware pose voting), magsac, epnp "
                    f"(the paper's); the first is results.json's 'protocols' (default {','.join(DEFAULT_ESTIMATORS)})")
    ap.add_argument("--k", type=int, default=None, help="top-K candidates per patch (default: settings)")
    ap.add_argument("--settings", default=None, help="named localisation settings (mmn.localize.SETTINGS)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    return ap


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    args = build_parser(prog).parse_args(argv)
    if args.no_progress:
        os.environ["MMN_PROGRESS"] = "0"
    run_demo(preset=args.preset, seed=args.seed, out=args.out, checkpoint=args.checkpoint,
             world_dir=args.world, dataset_dir=args.dataset,
             max_frames=None if args.all_frames else args.max_frames,
             frame_stride=1 if args.all_frames else args.frame_stride,
             estimators=tuple(e.strip() for e in args.estimator.split(",") if e.strip()),
             k=args.k, settings=args.settings, show_progress=False if args.no_progress else None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
