"""``sift_map``, the traditional baseline: :func:`build_sift_map` attaches SIFT descriptors from the
*mapping* traversals' images to the submap's 3D keypoints; the query's SIFT descriptors
(:func:`query_sift_descriptors`) are matched to them with top-K (:func:`sift_map_topk`) and
localised like ``honest``. The vote estimator verifies its poses with the SIFT map's own match
likelihood (:func:`find_sift_map_likelihood`), fitted on the validation slice like the learned
descriptor's (:func:`mmn.calibration.fit_sift_map_likelihood`, ``python -m mmn calibrate --sift-map``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..configs import Config
from ..errors import MMNWarning
from ..geometry import invert_se3
from ..keypoints import SIFT_BASE_SIGMA, SiftConfig, to_grey, valid_pixel_mask
from ..lidar_map import load_map
from ..mining import (depth_buffer, is_occluded, nearest_within, visible_in_depth_map,
                      zbuffer_depth_at)
from ..pose_voting import MatchLikelihood, rank_quantiles
from ..retrieval import pairwise_sq_distances


@dataclass
class SiftMap:
    """The traditional baseline's map of one test submap: SIFT descriptors from the mapping
    traversals' images attached to the submap's 3D keypoints.

    ``descriptors`` (R, 128) float32, ``keypoint`` (R,) the 3D keypoint (row of the submap's
    ``points3d``) each descriptor describes; one row per (keypoint, mapping view). ``views`` counts
    the mapping images used, ``registered`` tells whether the mapping images were placed with the
    world's true poses (``"truth"``) or with their INS (``"ins"``).
    """

    descriptors: np.ndarray
    keypoint: np.ndarray
    views: int
    runs: list
    registered: str

    def __len__(self) -> int:
        return int(len(self.keypoint))

    @property
    def keypoints_described(self) -> int:
        return int(len(np.unique(self.keypoint)))


@dataclass(frozen=True)
class SiftMapConfig(Config):
    """How the SIFT map is built (see :func:`build_sift_map`)."""

    max_views_per_run: int = 8          # mapping images per traversal and camera, evenly spaced
    min_keypoints_in_view: int = 20     # a mapping image must see this many 3D keypoints
    max_depth_m: float = 40.0
    match_radius_px: float = 3.0        # nearest detected SIFT keypoint to the projection (paper's rule)
    use_truth: bool = False             # True: an idealised map, mapping images at their true poses


#: The SIFT map's likelihood file name: in a dataset's folder (fitted on its validation slice by
#: ``python -m mmn calibrate --sift-map``), and shipped beside the checkpoint (fitted on ``small``'s).
SIFT_LIKELIHOOD_NAME = "sift_map.likelihood.json"
SHIPPED_SIFT_LIKELIHOOD = Path(__file__).resolve().parents[2] / "data" / "checkpoints" / SIFT_LIKELIHOOD_NAME


def find_sift_map_likelihood(dataset_root=None, config: SiftMapConfig | None = None) -> MatchLikelihood | None:
    """The SIFT map's match likelihood: the dataset's own (``<dataset>/sift_map.likelihood.json``),
    else the shipped one; None when neither exists. A file fitted with another
    :class:`SiftMapConfig` than ``config`` is skipped with a warning (its map was built otherwise).
    """
    want = (config or SiftMapConfig()).to_dict()
    for path in ([Path(dataset_root) / SIFT_LIKELIHOOD_NAME] if dataset_root is not None else []) + \
            [SHIPPED_SIFT_LIKELIHOOD]:
        if not path.exists():
            continue
        lik = MatchLikelihood.load(path)
        if lik.source.get("sift_map") != want:
            warnings.warn(f"{path}: fitted for SIFT maps built with {lik.source.get('sift_map')}, not "
                          f"{want}; skipped (refit: python -m mmn calibrate --sift-map)", MMNWarning,
                          stacklevel=2)
            continue
        return lik
    return None


def _sift_descriptors(grey: np.ndarray, kp: np.ndarray | None = None, mask=None, detector=None):
    """(keypoints (N, 4) u, v, scale, orientation; descriptors (N, 128) float32): detected when
    ``kp`` is None, else computed at the given keypoints (scale = sigma / 1.6, as the kit stores)."""
    import cv2

    sift = detector if detector is not None else SiftConfig().create()
    if kp is None:
        m = None if mask is None else (np.asarray(mask) > 0).astype(np.uint8)
        kps, desc = sift.detectAndCompute(grey, m)
    else:
        kp = np.asarray(kp, np.float64).reshape(-1, 4)
        kps = [cv2.KeyPoint(float(u), float(v), float(2 * SIFT_BASE_SIGMA * s), float(a), 0, 0, i)
               for i, (u, v, s, a) in enumerate(kp)]
        if not kps:
            return np.zeros((0, 4)), np.zeros((0, 128), np.float32)
        kps, desc = sift.compute(grey, kps)
    if not kps or desc is None:
        return np.zeros((0, 4)), np.zeros((0, 128), np.float32)
    arr = np.array([(k.pt[0], k.pt[1], k.size / (2 * SIFT_BASE_SIGMA), k.angle, k.class_id) for k in kps])
    desc = np.asarray(desc, np.float32)
    if kp is not None:  # OpenCV may drop keypoints at the border: put rows back in the given order
        out = np.full((len(kp), 128), np.nan, np.float32)
        out[arr[:, 4].astype(np.int64)] = desc
        return kp[:, :4], out
    return arr[:, :4], desc


def query_sift_descriptors(query) -> np.ndarray:
    """(P, 128) SIFT descriptors of a :class:`mmn.dataset.TestQuery`'s keypoints (NaN rows where
    OpenCV could not describe one)."""
    if len(query.keypoints) == 0:
        return np.zeros((0, 128), np.float32)
    return _sift_descriptors(to_grey(query.image()), query.keypoints[:, :4])[1]


def build_sift_map(world, run: str, submap: int, points3d: np.ndarray, image_size: tuple[int, int],
                   points3d_true: np.ndarray | None = None, config: SiftMapConfig | None = None,
                   mapping_runs: Sequence[str] | None = None) -> SiftMap:
    """The SIFT map of test submap ``submap`` of ``run`` (see :class:`SiftMap`).

    For every mapping traversal (every run but ``run``) and camera, the images whose camera sees at
    least ``min_keypoints_in_view`` of the submap's 3D keypoints within ``max_depth_m`` are found
    from the poses alone; ``max_views_per_run`` of them, evenly spaced in time, are used. In each,
    SIFT keypoints are detected (OpenCV, the kit's settings) and every visible 3D keypoint takes the
    descriptor of the nearest detected SIFT keypoint within ``match_radius_px`` of its projection
    (the paper's correspondence rule). Visibility: the world's depth image when registered with the
    truth, else a z-buffer of the submap's Lidar points.

    Registration. By default the map is built from what a user has: the mapping traversals' INS
    poses and the Lidar map's own points for visibility (a z-buffer), so INS drift between the
    traversals blurs the association as it would for a user. With ``use_truth`` and a synthetic
    world the mapping images are instead placed with their TRUE poses relative to the submap's
    true frame and occluded with the world's depth images: an idealised, perfectly registered map
    (an upper bound for the baseline, labelled ``registered="truth"``). The query side is honest
    either way: its SIFT descriptors are matched to the map's with top-K, no ground truth.
    """
    cfg = config or SiftMapConfig()
    lmap = load_map(world.path / "maps" / run)
    entry = lmap.submaps[int(submap)]
    truth_ok = (cfg.use_truth and points3d_true is not None and entry.get("origin_true") is not None
                and np.all(np.isfinite(points3d_true)))
    X = np.asarray(points3d_true if truth_ok else points3d, np.float64)
    origin = np.asarray(entry["origin_true"] if truth_ok else entry["origin"], np.float64)
    inv_origin = invert_se3(origin)
    runs = [r for r in (mapping_runs or world.runs) if r != run]
    sift = SiftConfig().create()
    descs, kps_idx, views = [], [], 0
    zbuf_points = None
    if len(X) == 0:
        return SiftMap(np.zeros((0, 128), np.float32), np.zeros(0, np.int64), 0, runs,
                       "truth" if truth_ok else "ins")
    for mrun in runs:
        rc = world.run(mrun)
        truth = world.truth(mrun) if truth_ok else None
        ins = truth.ins_true if truth is not None else rc.ins
        for cam in [c for c in world.cameras if c in rc.cameras]:
            ts = rc.timestamps(cam)
            t0, t1 = ins.time_range
            ts = ts[(ts >= t0) & (ts <= t1)]
            if len(ts) == 0:
                continue
            T = inv_origin @ ins.poses_at(ts) @ rc.rig.T_ins_camera(cam)        # T_submap_camera
            model = rc.camera_model(cam)
            # how many keypoints each frame sees (poses only): in front, within range, in the image
            T_ic = np.linalg.inv(T @ model.G_camera_image)                       # image <- submap
            q = np.einsum("nij,mj->nmi", T_ic[:, :3, :3], X) + T_ic[:, None, :3, 3]
            z = q[..., 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = model.K[0, 0] * q[..., 0] / z + model.K[0, 2]
                v = model.K[1, 1] * q[..., 1] / z + model.K[1, 2]
            h, w = size = tuple(int(x) for x in image_size)
            with np.errstate(invalid="ignore"):
                seen = ((z > 0.5) & (z < cfg.max_depth_m) & (u >= 0) & (u <= w - 1)
                        & (v >= 0) & (v <= h - 1))
            cand = np.flatnonzero(seen.sum(1) >= cfg.min_keypoints_in_view)
            if len(cand) == 0:
                continue
            pick = cand[np.unique(np.round(np.linspace(0, len(cand) - 1,
                                                       min(cfg.max_views_per_run, len(cand)))).astype(int))]
            mask = valid_pixel_mask(model, size)
            for f in pick:
                img = rc.image(cam, ts[f])
                kp2, d2 = _sift_descriptors(to_grey(img), mask=mask, detector=sift)
                views += 1
                vis = np.flatnonzero(seen[f])
                uv = np.c_[u[f, vis], v[f, vis]]
                if truth_ok:
                    ok = visible_in_depth_map(truth.image_depth(cam, ts[f]), uv, z[f, vis])
                else:
                    if zbuf_points is None:
                        sm = lmap.load_submap(int(submap))
                        zbuf_points = (np.concatenate([sm.points, sm.ground_points])
                                       if sm.ground_points is not None else sm.points).astype(np.float64)
                    qz = zbuf_points @ T_ic[f, :3, :3].T + T_ic[f, :3, 3]
                    with np.errstate(divide="ignore", invalid="ignore"):
                        uvz = np.c_[model.K[0, 0] * qz[:, 0] / qz[:, 2] + model.K[0, 2],
                                    model.K[1, 1] * qz[:, 1] / qz[:, 2] + model.K[1, 2]]
                    zb = depth_buffer(uvz, qz[:, 2], size, model.K[0, 0])
                    ok = ~is_occluded(zbuffer_depth_at(zb, uv), z[f, vis], 0.3, 0.0)
                vis, uv = vis[ok], uv[ok]
                nn, _ = nearest_within(uv, kp2[:, :2], cfg.match_radius_px)
                hit = nn >= 0
                descs.append(d2[nn[hit]])
                kps_idx.append(vis[hit])
    if descs:
        D = np.concatenate(descs).astype(np.float32)
        kidx = np.concatenate(kps_idx).astype(np.int64)
    else:
        D, kidx = np.zeros((0, 128), np.float32), np.zeros(0, np.int64)
    return SiftMap(D, kidx, views, runs, "truth" if truth_ok else "ins")


def sift_map_distances(query_desc: np.ndarray, sift_map: SiftMap, num_keypoints: int) -> np.ndarray:
    """(P, M) squared distance of every query descriptor to every 3D keypoint of the submap: the
    keypoint's nearest map descriptor's; infinite for keypoints without a descriptor and for query
    rows OpenCV could not describe (NaN)."""
    P = len(query_desc)
    per_kp = np.full((P, int(num_keypoints)), np.inf)
    if P == 0 or len(sift_map) == 0:
        return per_kp
    qd = np.nan_to_num(np.asarray(query_desc, np.float64), nan=0.0)
    d = pairwise_sq_distances(qd, sift_map.descriptors)                    # (P, R)
    # the nearest descriptor of each keypoint: min over its rows
    order = np.argsort(sift_map.keypoint, kind="stable")
    kp_sorted = sift_map.keypoint[order]
    starts = np.r_[0, np.flatnonzero(np.diff(kp_sorted)) + 1]
    per_kp[:, kp_sorted[starts]] = np.minimum.reduceat(d[:, order], starts, axis=1)
    per_kp[~np.isfinite(np.asarray(query_desc, np.float64)).all(1)] = np.inf
    return per_kp


def sift_map_quantiles(distances: np.ndarray) -> np.ndarray:
    """(P, M) rank quantiles (:func:`mmn.pose_voting.rank_quantiles`) of SIFT-map distances, with
    every pair without a descriptor (infinite distance) at quantile 1: the SIFT map's input to a
    :class:`mmn.pose_voting.MatchLikelihood`, at fitting and at verification alike."""
    d = np.asarray(distances)
    q = rank_quantiles(d)
    q[~np.isfinite(d)] = 1.0
    return q


def sift_map_topk(query_desc: np.ndarray, sift_map: SiftMap, num_keypoints: int, k: int,
                  distances: np.ndarray | None = None):
    """Top-``k`` distinct 3D keypoints per query descriptor: (idx (P, k), squared dist (P, k)).

    A keypoint's distance is its nearest map descriptor's (:func:`sift_map_distances`, or
    ``distances`` when already computed). Keypoints without any descriptor can never be candidates:
    the columns are cut to the number of described keypoints when it is below ``k``. Query rows
    OpenCV could not describe (NaN) get no candidates (infinite distances).
    """
    P = len(query_desc)
    if P == 0 or len(sift_map) == 0:
        return np.zeros((P, 0), np.int64), np.zeros((P, 0))
    per_kp = sift_map_distances(query_desc, sift_map, num_keypoints) if distances is None else distances
    kk = min(int(k), sift_map.keypoints_described)
    idx = np.argsort(per_kp, axis=1, kind="stable")[:, :kk]
    dist = np.take_along_axis(per_kp, idx, 1)
    return idx.astype(np.int64), dist
