"""Why the vote misses poses its own verifier prefers: a study of the failure analysis's search misses.

    python benchmarks/study_search_misses.py --dataset ~/.cache/mmn/worlds/small-seed0/dataset \\
        --traversal mapping --frame-stride 3 --coarse-factor 4 --json search_misses.json

A *search miss* (``mmn.failures``) is a failed frame whose reference pose scores higher under the
frame's verifier than the vote's choice. For each one, on the vote's own inputs (recorded by
wrapping ``mmn.localize.estimators.vote_pose`` while :func:`mmn.failures.analyze` runs), it asks:

* **rank**: the rank of the first voted peak (the measured up direction, at a budget of
  ``--budget`` peaks) within 2 heading bins and 2 cells of the reference pose; beyond the vote's
  ``peaks`` the peak was never verified, and no such peak means the voting cannot reach it;
* **seeded**: the vote's own verification (:func:`mmn.pose_voting.verify_hypothesis`: its
  refinement from the coarse threshold down, its score, its support refinement) started at the
  reference's bin: whether that pose beats the vote's choice. A peak in the budget whose seeded
  pose wins is lost by the refinement, not by the voting.

It prints one row per rank bucket, split by whether the seeded pose wins.
"""

from __future__ import annotations

import argparse
import collections
import math
import sys

import numpy as np

import mmn.failures.analysis as failure_analysis
import mmn.localize.estimators as estimators
from mmn import pose_voting as V
from mmn.failures import analyze
from mmn.robotcar import G_CAMERA_IMAGE
from mmn.utils import write_json_atomic


def study_frame(args, kwargs, T_ref, score_chosen, budget: int) -> dict:
    p2, p3, K, gravity_image, ground, camera_height_m = args[:6]
    cfg, verifier = kwargs["config"], kwargs["verifier"]
    patch, point = kwargs["patch_ids"], kwargs["point_ids"]
    tilt = math.radians(kwargs.get("gravity_sigma_deg", 0.0)) if cfg.refine_tilt else 0.0
    Ra = V.rotation_to_z(gravity_image)
    b = np.c_[(p2 - K[:2, 2]) / np.diag(K)[:2], np.ones(len(p2))]
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    heights = ground.height[np.isfinite(ground.height)]
    h_cam = float(np.median(heights)) + camera_height_m if len(heights) else camera_height_m
    peaks = V._vote_peaks(b @ Ra.T, p3 @ ground.E.T, ground, camera_height_m, h_cam, patch, point,
                          cfg.replace(peaks=budget))
    T_ref_image = np.asarray(T_ref, np.float64) @ G_CAMERA_IMAGE         # submap <- image
    t0, i0, j0 = V.pose_bin(T_ref_image[:3, :3], T_ref_image[:3, 3], gravity_image, ground, cfg)
    T = cfg.yaw_bins
    rank = next((k for k, (t, i, j) in enumerate(peaks)
                 if min(abs(t - t0), T - abs(t - t0)) <= 2 and abs(i - i0) <= 2 and abs(j - j0) <= 2), None)
    x0 = V.hypothesis_start(t0, i0, j0, ground, camera_height_m, h_cam, cfg, tilt)
    score, *_ = V.verify_hypothesis(x0, p2, p3, K, Ra, ground.E, patch, point, verifier, tilt, cfg)
    return {"rank": rank, "score_chosen": score_chosen, "score_seeded": float(score),
            "seeded_wins": bool(score_chosen is None or score > score_chosen)}


def bucket(rank, peaks: int) -> str:
    if rank is None:
        return "no peak near the reference"
    return f"among the {peaks} verified" if rank < peaks else \
        f"ranks {peaks}-{4 * peaks - 1}" if rank < 4 * peaks else f"rank {4 * peaks} or beyond"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--traversal", default="mapping", help="test traversal (default: the validation slice)")
    ap.add_argument("--frame-stride", type=int, default=3)
    ap.add_argument("--coarse-factor", type=float, default=None, help="the vote's (default: the kit's)")
    ap.add_argument("--budget", type=int, default=2000, help="peaks voted for the rank (2000)")
    ap.add_argument("--json", default=None, help="write the per-frame rows here")
    a = ap.parse_args(argv)

    calls, misses = [], []
    vote_pose, split = estimators.vote_pose, failure_analysis.split_vote_failure

    def recording_vote(*args, **kwargs):
        calls.append((args, kwargs))
        return vote_pose(*args, **kwargs)

    def recording_split(verifier, T_image_world, T_ref, K, options):
        out = split(verifier, T_image_world, T_ref, K, options)
        misses.append((len(calls) - 1, np.asarray(T_ref, np.float64), out))
        return out

    estimators.vote_pose, failure_analysis.split_vote_failure = recording_vote, recording_split
    try:
        options = {} if a.coarse_factor is None else {"coarse_factor": a.coarse_factor}
        result = analyze(a.dataset, traversal=a.traversal, frame_stride=a.frame_stride, **options)
    finally:
        estimators.vote_pose, failure_analysis.split_vote_failure = vote_pose, split
    rows = [study_frame(*calls[c], T_ref, chosen, a.budget) for c, T_ref, (kind, chosen, _) in misses
            if kind == "search_miss"]
    peaks = calls[0][1]["config"].peaks if calls else 50
    s = result.summary
    print(f"{s['frames']} frames of {a.traversal}, {s['successes']} localised; {len(rows)} search misses "
          f"(coarse factor {calls[0][1]['config'].coarse_factor if calls else '?'}, {peaks} peaks verified)\n")
    print("| first voted peak near the reference | search misses | seeded pose wins |\n|---|---:|---:|")
    count = collections.Counter(bucket(r["rank"], peaks) for r in rows)
    wins = collections.Counter(bucket(r["rank"], peaks) for r in rows if r["seeded_wins"])
    for name in sorted(count, key=lambda n: min((r["rank"] if r["rank"] is not None else 10**9)
                                                 for r in rows if bucket(r["rank"], peaks) == n)):
        print(f"| {name} | {count[name]} | {wins[name]} |")
    if a.json:
        write_json_atomic(a.json, {"frames": s["frames"], "successes": s["successes"], "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
