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
3. the checkpoint: ``--checkpoint`` or the shipped one (:func:`mmn.checkpoint.default_checkpoint`);
4. localisation of the held-out traversal's query images (:func:`mmn.evaluation.evaluate`) under
   both protocols -- ``honest`` (all top-K candidates, no ground truth) and ``paper`` (the authors'
   oracle filter) -- and every baseline (``oracle``, ``random``, ``sift_map``), all on the same
   frames, with two estimators: ``vote`` (gravity-aware pose voting, :mod:`mmn.pose_voting`, with
   the match likelihood beside the checkpoint, and the SIFT map's own beside it) and ``magsac`` (PnP
   inside RANSAC). The frames are localised in worker processes (one per core, at most 2) while
   the next submap is embedded.

It prints a Table I-style table and writes, atomically, into ``--out`` (default
``runs/demo-<world folder name>`` under the current folder, e.g. ``runs/demo-small-seed0``):

* ``results.json``: ``{"protocols": {"honest": {...}, "paper": {...}, "oracle": {...},
  "random": {...}, "sift_map": {...}}, ...}``, each a :func:`mmn.localize.summarize` summary
  (``success_rate`` at (10 m, 45 deg) in 0-1, ``median_t_m``, ``median_r_deg``, ``frames``, ...)
  of the first estimator (``estimator``; every estimator's in ``by_estimator``), plus the
  retrieval recall and what was run (``info``, with the vote estimator's priors in ``info.vote``);
* ``records.json`` (one record per frame, protocol and estimator), ``table.md``,
  ``success_curves.png`` (the paper's Fig. 8) and ``recall.png`` (its Fig. 6).

**Frames.** Embedding every SIFT patch of every query image is the expensive step on a CPU
(``benchmarks/bench_embed.py`` measures it), so by default the
demo evaluates at most ``--max-frames`` (100) query images of the held-out traversal: every n-th
image of each submap, n chosen to stay below that number (consecutive images are under a metre
apart). The choice is printed and recorded in
``results.json`` (``info.frame_stride``, ``info.frames_evaluated``, ``info.frames_total``);
``--all-frames`` evaluates every image.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from . import configs, localize as L
from .checkpoint import load_checkpoint, resolve_checkpoint
from .evaluation import (add_cross_traversal_arguments, choose_stride, count_test_frames,
                         cross_traversal_config, evaluate, frames_per_test_submap, write_outputs)
from .dataset import resolve_dataset
from .inputs import add_input_arguments, folder_of, limit_threads, resolve_world
from .pools import add_scheduler_argument, SCHEDULER_ENV
from .pose_voting import checkpoint_likelihood, likelihood_path
from .precision import PRECISIONS
from .utils import run_stage


DEFAULT_PRESET = "small"
DEFAULT_MAX_FRAMES = 100
#: The first estimator's numbers are results.json's ``protocols``; every one is in ``by_estimator``.
DEFAULT_ESTIMATORS = ("vote", "magsac")
#: The rows in another drive's map for the first estimator only (``vote``): ``magsac``'s sit at their
#: floor there and cost a fifth of the evaluation (``--cross-estimators all`` adds them).
DEFAULT_CROSS_TRAVERSAL = L.CrossTraversalConfig(estimators=DEFAULT_ESTIMATORS[:1])


def default_out(world_name: str) -> Path:
    """``runs/demo-<world folder name>`` under the current folder (``runs/demo-small-seed0``)."""
    return Path("runs") / f"demo-{world_name}"


def run_demo(preset: str = DEFAULT_PRESET, seed: int = 0, out=None, checkpoint=None, world_dir=None,
             dataset_dir=None, max_frames: int | None = DEFAULT_MAX_FRAMES, frame_stride: int | None = None,
             estimators=DEFAULT_ESTIMATORS, protocols=None, k: int | None = None, settings: str | None = None,
             show_progress: bool | None = None, log=print,
             cross_traversal: L.CrossTraversalConfig | None = DEFAULT_CROSS_TRAVERSAL,
             precision: str = "fp32") -> dict:
    """Everything :mod:`mmn.demo` describes; returns the ``results.json`` content.

    ``cross_traversal`` (default :data:`DEFAULT_CROSS_TRAVERSAL`: the first mapping traversal's map, a
    5 m position prior, ``vote`` only) also localises the same query images in another drive's map;
    None: the paper's same-drive protocol only.
    ``precision`` of the embedding (:mod:`mmn.precision`; fp32: the same numbers on every machine).

    The world is ``dataset_dir``'s, else ``world_dir``, else the ``preset`` world of ``seed``
    (generated if missing); ``out`` defaults to :func:`default_out` of that world's folder name.
    """
    t0 = time.perf_counter()
    ckpt = resolve_checkpoint(checkpoint)           # fail early, before generating anything
    if dataset_dir is not None:
        info = resolve_dataset(dataset_dir)
    else:
        if world_dir is None:
            log(f"[demo] world: preset {preset}, seed {seed} (generated if missing)")
        world = resolve_world(world_dir, preset, seed)
        log(f"[demo] world at {world.path}; maps and the held-out traversal's test data (built if missing)")
        info = resolve_dataset(world.path, held_out_only=True)
    out = Path(out) if out is not None else default_out(info.world_path.name)
    t_data = time.perf_counter() - t0
    total = count_test_frames(info.root)
    stride = int(frame_stride) if frame_stride is not None else choose_stride(total, max_frames)
    n_eval = sum(len(range(0, n, stride)) for n in frames_per_test_submap(info.root))
    log(f"[demo] data ready in {t_data:.0f} s; evaluating {n_eval} of {total} query images of the held-out "
        f"traversal (every {stride}{_ordinal(stride)} image of each submap"
        + ("; --all-frames for every image)" if stride > 1 else ")"))
    model, meta = load_checkpoint(ckpt)
    limit_threads()
    log(f"[demo] checkpoint {ckpt} (preset {model.config.preset}, D={model.config.descriptor_dim})")
    likelihood = None
    if any(e in L.PRIOR_ESTIMATORS for e in estimators):
        likelihood = checkpoint_likelihood(ckpt, model)
        log(f"[demo] vote estimator: match likelihood {likelihood_path(ckpt)}" if likelihood is not None else
            "[demo] vote estimator: no match likelihood beside the checkpoint (python -m mmn calibrate "
            "fits one); verifying by inlier count")
        sift_lik = L.find_sift_map_likelihood(info.root)
        log(f"[demo] vote estimator, SIFT map baseline: its own match likelihood, fitted on "
            f"{Path(sift_lik.source.get('world', '?')).name}'s validation slice" if sift_lik is not None else
            "[demo] vote estimator, SIFT map baseline: no SIFT map likelihood (python -m mmn calibrate "
            "--sift-map fits one); verifying by inlier count")
    ev = evaluate(info.root, model, protocols=tuple(protocols or L.ALL_PROTOCOLS),
                  estimators=tuple(estimators), settings=settings, k=k, frame_stride=stride,
                  cache_dir=out / "descriptors", show_progress=show_progress, likelihood=likelihood,
                  cross_traversal=cross_traversal, precision=precision)
    ev.info["checkpoint"] = str(ckpt)
    ev.info["data_time_s"] = t_data
    ev.info["total_time_s"] = time.perf_counter() - t0
    results = write_outputs(ev, out)
    for e in ev.estimators:
        log(f"\nLocalisation on the held-out traversal {ev.info['traversal']} ({e}, top-{ev.k_of(e)}):\n")
        log(ev.table(e, markdown=False))
        s = results["by_estimator"][e]
        if "honest" in s:
            floors = ", ".join(f"{name} {100 * s[p]['success_rate']:.1f} %"
                               for p, name in (("prior", "priors alone"), ("random", "random descriptors"))
                               if p in s and s[p]["success_rate"] is not None)
            ceiling = (f"; ceiling: oracle {100 * s['oracle']['success_rate']:.1f} %"
                       if "oracle" in s and s["oracle"]["success_rate"] is not None else "")
            log(f"{e}: honest {100 * s['honest']['success_rate']:.1f} % at (10 m, 45 deg) beside its "
                f"floors ({floors}){ceiling}")
        if "cross_honest" in s:
            cross = ev.info["cross_traversal"]
            log(f"{e}, in another drive's map ({cross['map_run']}, submap from a position prior with "
                f"{cross['position_sigma_m']:g} m error): honest {100 * s['cross_honest']['success_rate']:.1f} % "
                f"beside its floor (priors alone {100 * s['cross_prior']['success_rate']:.1f} %)")
    rec = dict(zip(ev.recall["ks"], ev.recall["recall"]))
    ch = dict(zip(ev.recall["ks"], ev.recall["chance"]))
    log(f"\ntop-K recall of the ground-truth pairs: @1 {rec[1]:.3f} (chance {ch[1]:.3f}), "
        f"@5 {rec[5]:.3f} (chance {ch[5]:.3f}), @10 {rec[10]:.3f} (chance {ch[10]:.3f})")
    honest = results["protocols"].get("honest") or {}
    if honest.get("frames_with_4_correct") is not None:
        log(f"honest candidates: {honest['frames_with_4_correct']} of {honest['frames']} images "
            f"({100 * honest['frames_with_4_correct_rate']:.1f} %) have >= 4 correct matches among their "
            f"top-{ev.k_of()} candidates ({ev.estimators[0]}; the most PnP-RANSAC can localise; vote also "
            f"scores poses with every descriptor rank)")
    if ev.info.get("vote"):
        v = ev.info["vote"]
        imu = f" with a simulated IMU's {v['imu_tilt_sigma_deg']:g} deg error (1 sigma each)" \
            if v.get("imu_tilt_sigma_deg") else ""
        log(f"vote estimator priors: up direction from the query's INS roll and pitch{imu}; camera "
            f"{v['camera_height_m']:.2f} m above the map's ground (measured on {', '.join(v['camera_height_from'])})")
    log(f"[demo] wrote {out / 'results.json'} and figures in {time.perf_counter() - t0:.0f} s")
    return results


def _ordinal(n: int) -> str:
    return "st" if n == 1 else "nd" if n == 2 else "rd" if n == 3 else "th"


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="Outputs: results.json, records.json, table.md, "
                                        "success_curves.png, recall.png in --out.")
    add_input_arguments(ap, default_world_preset=DEFAULT_PRESET)
    ap.add_argument("--out", default=None, help="output folder (default: runs/demo-<world folder name>, e.g. runs/demo-small-seed0)")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--max-frames", type=int, default=DEFAULT_MAX_FRAMES,
                   help=f"evaluate at most this many query images, evenly spaced (default {DEFAULT_MAX_FRAMES})")
    g.add_argument("--frame-stride", type=int, default=None, help="evaluate every n-th query image")
    g.add_argument("--all-frames", action="store_true", help="evaluate every query image")
    ap.add_argument("--estimator", default=",".join(DEFAULT_ESTIMATORS),
                    help="comma-separated estimators: vote (gravity-aware pose voting), magsac, epnp "
                    f"(the paper's); the first is results.json's 'protocols' (default {','.join(DEFAULT_ESTIMATORS)})")
    ap.add_argument("--k", type=int, default=None,
                    help="top-K candidates per patch for every estimator (default: the settings' k, "
                         "and their vote_k for vote)")
    ap.add_argument("--localization-preset", dest="settings", default=None,
                    choices=configs.names("localization"), help="named localisation settings (default kit)")
    ap.add_argument("--settings", dest="settings", help=argparse.SUPPRESS)   # the name before
    add_cross_traversal_arguments(ap, default_on=True, default_estimators="first")
    ap.add_argument("--precision", default="fp32", choices=PRECISIONS,
                    help="embedding precision: fp32 (default: the same numbers on every machine), bf16, or "
                         "auto (bf16 where the CPU has bf16 units: faster there)")
    add_scheduler_argument(ap)
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    return ap


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    args = build_parser(prog).parse_args(argv)
    if args.no_progress:
        os.environ["MMN_PROGRESS"] = "0"
    if args.scheduler:                    # every stage of the demo (the data, the evaluation)
        os.environ[SCHEDULER_ENV] = args.scheduler
    estimators = tuple(e.strip() for e in args.estimator.split(",") if e.strip())
    folder = folder_of(args)              # --dataset, --world, or --runs' workspace
    dataset_dir = folder if args.dataset is not None else None
    run_demo(preset=args.world_preset, seed=args.world_seed, out=args.out, checkpoint=args.checkpoint,
             world_dir=None if dataset_dir is not None else folder, dataset_dir=dataset_dir,
             max_frames=None if args.all_frames else args.max_frames,
             frame_stride=1 if args.all_frames else args.frame_stride,
             estimators=estimators, k=args.k, settings=args.settings, show_progress=False if args.no_progress else None,
             cross_traversal=cross_traversal_config(args, estimators), precision=args.precision)
    return 0


if __name__ == "__main__":
    raise SystemExit(run_stage(main, "demo"))
