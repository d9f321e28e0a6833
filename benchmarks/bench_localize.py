"""Localisation time per frame and success rate of the PnP estimators on synthetic frames.

    python benchmarks/bench_localize.py            # ~4 minutes on 2 cores
    python benchmarks/bench_localize.py --quick    # ~1 minute, fewer frames
    python benchmarks/bench_localize.py --quick --real [--world DIR] [--checkpoint PT]

Five parts on synthetic data with a known camera pose (``mmn.localize.synthetic_*``), and with
``--real`` a sixth on real test frames of a world (time per frame per estimator and K, the
top-K search, building a SIFT map, describing a query with SIFT; ``vote`` with the checkpoint's
match likelihood):

1. Outlier ratio sweep (500 correspondences, correct 2D keypoints paired with wrong 3D points):
   the paper's EPnP-RANSAC at several iteration budgets vs MAGSAC (USAC + P3P + LO + LM).
2. Query frames mimicking the real setting — 300 patches, a 1000-volume submap database, 60 % of
   the patches matchable, simulated descriptors with recall@1/5/10 ~ 0.13/0.33/0.43 — for
   K in {1, 3, 5, 10}: time per frame and success at (10 m, 45 deg) per estimator and protocol.
3. Chance consensus: inlier counts of the best pose when no correspondence is correct (random
   protocol), the number a ``min_inliers`` rejection threshold has to beat.
4. Gravity-aware pose voting (``mmn.pose_voting``, estimator ``vote``) against MAGSAC on a
   synthetic street (40 correct matches, known up direction and camera height), 50-99.5 % outliers.
5. The vote with an IMU's tilted up direction: as measured, with the tilt correction
   (``refine_tilt``) and with four more up directions voted for (``tilt_hypotheses``).

The descriptors are simulated, so the success rates say how the estimators cope with a given
share of correct candidates, not how well the network retrieves.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mmn import localize as L
from mmn.utils import progress


def outlier_sweep(frames: int, quick: bool) -> None:
    print("\n## 1. Outlier ratio sweep (500 correspondences, success = within 0.5 m / 2 deg)\n")
    configs = [("epnp", {"iterations": 5000}), ("epnp", {"iterations": 20000}),
               ("epnp", {"iterations": 100_000}), ("magsac", {})]
    ratios = (0.0, 0.5, 0.75, 0.9, 0.95)
    print("| estimator | iterations | " + " | ".join(f"{int(100 * r)} % out" for r in ratios) + " |")
    print("|---|---:|" + "---:|" * len(ratios))
    for est, opts in configs:
        cells = []
        for ratio in ratios:
            n_frames = frames
            if est == "epnp" and opts["iterations"] >= 20000 and ratio < 0.9:
                cells.append("–")  # the 5000 budget already succeeds there
                continue
            if est == "epnp" and opts["iterations"] >= 100_000:
                n_frames = 2 if quick else 4  # ~5 s a frame
            ok, times = 0, []
            for i in progress(range(n_frames), desc=f"{est} {opts} {ratio}", leave=False):
                p2, p3, T, _ = L.synthetic_correspondences(500, ratio, seed=0, key=i)
                res = L.estimate_pose(p2, p3, L.SYNTHETIC_K, est, seed=i, **opts)
                times.append(res.time_s)
                if res.success:
                    err = L.pose_errors(res.T_world_camera(), T)
                    ok += bool(err["t_m"] < 0.5 and err["r_deg"] < 2.0)
            cells.append(f"{ok}/{n_frames}, {1000 * np.median(times):.0f} ms")
        iters = opts.get("iterations", L.ESTIMATORS[est]["iterations"])
        print(f"| {est} | {iters} | " + " | ".join(cells) + " |")
    print("\nIterations needed for 99 % confidence: "
          + ", ".join(f"{int(100 * r)} % out: 5-pt {L.ransac_iterations_needed(1 - r, 5):.3g} / "
                      f"3-pt {L.ransac_iterations_needed(1 - r, 3):.3g}" for r in ratios[1:]))


def query_sweep(frames: int) -> None:
    print(f"\n## 2. Synthetic query frames ({frames} per cell; 300 patches, 1000 volumes)\n")
    queries = [L.synthetic_query(seed=0, key=i) for i in range(frames)]
    rec = np.mean([[q.recall[k] for k in (1, 3, 5, 10)] for q in queries], axis=0)
    print("simulated recall@1/3/5/10 of matchable patches: " + " / ".join(f"{r:.2f}" for r in rec))
    print("\n| estimator | protocol | K | candidates | correct % | success (10 m, 45 deg) | "
          "success (2 m, 5 deg) | median time/frame | mean time/frame |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    cases = [("magsac", "honest", {}), ("magsac", "honest", {"sampler": "prosac"}),
             ("epnp", "honest", {}), ("magsac", "paper", {}), ("epnp", "paper", {}),
             ("magsac", "oracle", {}), ("magsac", "random", {})]
    for est, protocol, opts in cases:
        for k in (1, 3, 5, 10):
            if protocol in ("oracle",) and k != 5:
                continue  # independent of K
            recs, cands, correct = [], [], []
            for i, q in enumerate(progress(queries, desc=f"{est} {protocol} K={k}", leave=False)):
                c = L.build_correspondences(protocol, q.topk_idx, q.topk_dist, q.kp2d, q.kp3d,
                                            q.gt_pairs, k=k, key=i)
                cands.append(len(c))
                correct.append(c.num_correct or 0)
                recs.append(L.localize_frame(c, q.K, est, T_world_camera_true=q.T_world_camera,
                                             seed=i, **opts))
            s = L.summarize(recs)
            strict = next(g for g in s["gates"] if g["t_m"] == 2.0)
            name = est + (f" ({opts['sampler']})" if opts else "")
            kk = "all" if protocol == "oracle" else k
            med = f"{1000 * s['median_time_s']:.0f} ms" if s["median_time_s"] is not None else "–"
            mean = f"{1000 * s['mean_time_s']:.0f} ms" if s["mean_time_s"] is not None else "–"
            pct = 100 * sum(correct) / max(1, sum(cands))
            skipped = f" ({s['skipped']} skipped)" if s["skipped"] else ""
            print(f"| {name} | {protocol} | {kk} | {np.mean(cands):.0f} | {pct:.1f} | "
                  f"{s['successes']}/{s['frames']}{skipped} | {strict['successes']}/{s['frames']} | "
                  f"{med} | {mean} |")


def chance_consensus(frames: int) -> None:
    print(f"\n## 3. Chance consensus: inliers of the best pose with no correct match "
          f"(random protocol, MAGSAC, {frames} frames)\n")
    print("| K | candidates | inliers: median | max | success |")
    print("|---:|---:|---:|---:|---:|")
    for k in (1, 5, 10):
        inl, ok = [], 0
        for i in progress(range(frames), desc=f"chance K={k}", leave=False):
            q = L.synthetic_query(seed=1, key=i)
            c = L.build_correspondences("random", None, None, q.kp2d, q.kp3d, q.gt_pairs, k=k, key=i)
            r = L.localize_frame(c, q.K, "magsac", T_world_camera_true=q.T_world_camera, seed=i)
            inl.append(r.num_inliers)
            ok += r.success()
        print(f"| {k} | {300 * k} | {np.median(inl):.0f} | {max(inl)} | {ok}/{frames} |")


def vote_sweep(frames: int) -> None:
    from mmn import pose_voting as V

    print(f"\n## 4. Pose voting vs MAGSAC on a synthetic street ({frames} frames per cell, 40 correct, "
          "success = within 0.5 m / 2 deg)\n")
    ratios = (0.5, 0.9, 0.95, 0.99, 0.995)
    print("| estimator | " + " | ".join(f"{100 * r:g} % out" for r in ratios) + " |")
    print("|---|" + "---:|" * len(ratios))
    for est in ("magsac", "vote"):
        cells = []
        for ratio in ratios:
            ok, times = 0, []
            for i in progress(range(frames), desc=f"{est} {ratio}", leave=False):
                st = V.synthetic_street(i, 40, int(round(40 * ratio / (1 - ratio))))
                opts = {"prior": V.VotePrior(st.gravity_image, st.ground, st.camera_height_m)} if est == "vote" else {}
                res = L.estimate_pose(st.points2d, st.points3d, st.K, est, seed=i, **opts)
                times.append(res.time_s)
                if res.success:
                    T = res.T_world_camera()
                    ok += bool(np.linalg.norm(T[:3, 3] - st.centre) < 0.5)
            cells.append(f"{ok}/{frames}, {1000 * np.median(times):.0f} ms")
        print(f"| {est} | " + " | ".join(cells) + " |")


def tilt_sweep(frames: int) -> None:
    from mmn import pose_voting as V
    from mmn.geometry import rotation_from_axis_angle

    sigma = 1.0
    print(f"\n## 5. The vote's up direction from a tilted IMU ({frames} frames, 40 correct, 90 % outliers, "
          f"roll and pitch errors {sigma:g} deg (1 sigma) each, stated as {sigma:g} deg; success = within "
          "0.5 m / 2 deg; time against 'as measured' in this run)\n")
    configs = [("as measured", {}), ("tilt correction", {"refine_tilt": True}),
               ("tilt correction, 4 hypotheses", {"refine_tilt": True, "tilt_hypotheses": 4})]
    rows = []
    for name, opts in configs:
        ok, times = 0, []
        for i in progress(range(frames), desc=name, leave=False):
            st = V.synthetic_street(i, 40, 360)
            g = np.random.default_rng(1000 + i)
            R_error = rotation_from_axis_angle(np.r_[np.radians(sigma) * g.normal(size=2), 0.0])
            prior = V.VotePrior(R_error @ st.gravity_image, st.ground, st.camera_height_m,
                                gravity_sigma_deg=sigma)
            res = L.estimate_pose(st.points2d, st.points3d, st.K, "vote", prior=prior, **opts)
            times.append(res.time_s)
            if res.success:
                T = res.T_world_camera()
                R_true = st.R_world_image @ np.linalg.inv(L.G_CAMERA_IMAGE[:3, :3])
                rot = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3].T @ R_true) - 1) / 2, -1, 1)))
                ok += bool(np.linalg.norm(T[:3, 3] - st.centre) < 0.5 and rot < 2.0)
        rows.append((name, ok, float(np.median(times))))
    print("| vote | success | median time | time ratio |\n|---|---:|---:|---:|")
    for name, ok, t in rows:
        print(f"| {name} | {ok}/{frames} | {1000 * t:.0f} ms | {t / rows[0][2]:.1f}x |")


def real_frames(path, preset: str, seed: int, checkpoint, frames: int) -> None:
    """Time per frame on real test frames of a world: per estimator and K, honest protocol
    (descriptors from the checkpoint), plus retrieval, SIFT-map building and query SIFT."""
    import torch

    from mmn.checkpoint import load_checkpoint, resolve_checkpoint
    from mmn.dataset import resolve_dataset
    from mmn.retrieval import embed_test_data, top_k
    from mmn.world import World

    torch.set_num_threads(2)
    from mmn.pose_voting import checkpoint_likelihood

    info = resolve_dataset(path, preset, seed)
    ckpt = resolve_checkpoint(checkpoint)
    model, _ = load_checkpoint(ckpt)
    print(f"\n## 5. Real test frames ({info.world_path.name}, held-out traversal, {frames} frames)\n")
    t0 = time.perf_counter()
    sd = next(embed_test_data(model, info.root, frame_stride=1, show_progress=False,
                              cache_dir=info.root / "cache" / "descriptors"))
    print(f"embedding submap {sd.submap} ({sd.num_volumes} volumes, {len(sd.queries)} images, "
          f"{sum(len(p) for p in sd.patch_desc)} patches; cached: {sd.from_cache}): "
          f"{time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    q0 = sd.queries[0]
    smap = L.build_sift_map(World(info.world_path), sd.run, sd.submap, sd.points3d, q0.image_size,
                            q0.points3d_true)
    print(f"SIFT map of the submap: {time.perf_counter() - t0:.1f} s ({smap.views} mapping images, "
          f"{len(smap)} descriptors on {smap.keypoints_described} of {sd.num_volumes} keypoints)")
    qs = list(zip(sd.queries, sd.patch_desc))[:frames]
    t0 = time.perf_counter()
    for q, _ in qs:
        L.query_sift_descriptors(q)
    print(f"query SIFT descriptors: {1000 * (time.perf_counter() - t0) / len(qs):.0f} ms per image")
    print("\n| estimator | sampler | K | candidates | top-K search | PnP median | PnP mean | success |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for est, sampler in (("epnp", "uniform"), ("magsac", "uniform"), ("magsac", "prosac")):
        for k in (1, 3, 5, 10):
            times, search, cands, ok = [], [], [], 0
            st = L.get_settings("paper", k=k, sampler=sampler)
            for q, pd in qs:
                t1 = time.perf_counter()
                idx, dist = top_k(pd, sd.volume_desc, k)
                search.append(time.perf_counter() - t1)
                r = L.localize_test_query(q, pd, sd.volume_desc, protocols=("honest",),
                                          estimators=(est,), settings=st)[0]
                times.append(r.time_s)
                cands.append(r.num_correspondences)
                ok += r.success()
            print(f"| {est} | {sampler} | {k} | {np.mean(cands):.0f} | {1000 * np.mean(search):.1f} ms | "
                  f"{1000 * np.median(times):.0f} ms | {1000 * np.mean(times):.0f} ms | {ok}/{len(qs)} |")
    mapping = [r for r in info.meta["world"]["runs"] if r != sd.run]
    t0 = time.perf_counter()
    vote = L.VoteContext(L.submap_ground(info.world_path, sd.run, sd.submap),
                         L.rig_camera_height(info.world_path, mapping), checkpoint_likelihood(ckpt, model))
    print(f"| vote priors (ground model, camera height {vote.camera_height_m:.2f} m) | | | | "
          f"{1000 * (time.perf_counter() - t0):.0f} ms once per submap | | | |")
    for k in (3, 5, 10):
        times, cands, ok = [], [], 0
        for q, pd in qs:
            r = L.localize_test_query(q, pd, sd.volume_desc, protocols=("honest",), estimators=("vote",),
                                      settings=L.get_settings("paper", k=k), vote=vote)[0]
            times.append(r.time_s)
            cands.append(r.num_correspondences)
            ok += r.success()
        print(f"| vote ({'likelihood' if vote.likelihood else 'inlier count'}) | – | {k} | {np.mean(cands):.0f} | – | "
              f"{1000 * np.median(times):.0f} ms | {1000 * np.mean(times):.0f} ms | {ok}/{len(qs)} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames (about a minute)")
    ap.add_argument("--frames", type=int, default=None, help="frames per cell")
    ap.add_argument("--real", action="store_true",
                    help="also time real test frames of a world (needs a checkpoint)")
    ap.add_argument("--world", default=None, help="world or dataset folder for --real (default: --preset)")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoint", default=None, help="for --real (default: the shipped one)")
    args = ap.parse_args()
    frames = args.frames or (5 if args.quick else 20)
    import cv2

    print(f"# bench_localize (OpenCV {cv2.__version__}, {cv2.getNumThreads()} OpenCV threads)")
    t0 = time.perf_counter()
    outlier_sweep(max(3, frames // 2), args.quick)
    query_sweep(frames)
    chance_consensus(frames)
    vote_sweep(max(3, frames // 2))
    tilt_sweep(max(3, frames // 2))
    if args.real:
        real_frames(args.world, args.preset, args.seed, args.checkpoint, frames)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
