"""The test split's query images (Sec. IV-C): :class:`TestQuery` (one image with its keypoints,
the submap's volumes, the ground-truth pairs and poses) and :func:`load_test_queries`, which crops
the query patches from the images on demand.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import mining
from ..sources import open_source
from .reader import _load_npy, _save_npy, DatasetInfo, resample_volume


# ================================================================================ test queries
@dataclass
class TestQuery:
    """One query image of the test split with everything localisation needs.

    ``keypoints`` (P, 4): u, v, scale, orientation of every usable SIFT keypoint; ``volumes``
    (M, num_points, 3) and ``points3d`` (M, 3, submap frame) of every ISS keypoint of the submap
    (``volume_ids`` their rows); ``gt_pairs`` (G, 2): (keypoint row, volume row) by the paper's
    3 px / 3-view rule; ``T_submap_camera`` from the INS (the paper's reference pose) and
    ``T_submap_camera_true`` (the true pose in the true submap frame; ``points3d_true`` are the
    keypoints there). :meth:`patches` crops the (P, 3, 128, 128) patches from the image.
    """

    __test__ = False              # not a pytest test class

    image_id: str
    run: str
    submap: int
    camera: str
    timestamp: int
    K: np.ndarray
    image_size: tuple
    keypoints: np.ndarray
    response: np.ndarray
    sides: np.ndarray
    volumes: np.ndarray
    volume_ids: np.ndarray
    points3d: np.ndarray
    points3d_true: np.ndarray
    labels3d: np.ndarray
    gt_pairs: np.ndarray
    gt_correct: np.ndarray
    T_submap_camera: np.ndarray
    T_submap_camera_true: np.ndarray
    _world_path: Path = None
    _patch_size: int = 128
    _cache: Path | None = None

    def image(self) -> np.ndarray:
        return open_source(self._world_path).run(self.run).image(self.camera, self.timestamp)

    def patches(self, rows: np.ndarray | None = None) -> np.ndarray:
        """uint8 (P, 3, 128, 128): the patch of every keypoint (cropped now, or read from the cache);
        with ``rows``, only those keypoints' patches (len(rows), 3, 128, 128), in that order."""
        if self._cache is not None and self._cache.exists():
            a = _load_npy(self._cache)
            if a.shape[0] == len(self.keypoints):
                return a if rows is None else a[np.asarray(rows, np.int64)]
        if rows is not None:   # a few keypoints of an image: crop only those, cache nothing
            rows = np.asarray(rows, np.int64)
            return mining.crop_patches(self.image(), self.keypoints[rows, :2], self.sides[rows],
                                       self._patch_size)
        out = mining.crop_patches(self.image(), self.keypoints[:, :2], self.sides, self._patch_size)
        if self._cache is not None:
            self._cache.parent.mkdir(parents=True, exist_ok=True)
            _save_npy(self._cache, out)
        return out


def load_test_queries(root, num_points: int = 1024, seed: int = 0, cache_patches: bool = False,
                      submaps: list[tuple[str, int]] | None = None):
    """Yield a :class:`TestQuery` per query image of the test split (submap by submap; each submap's
    volumes are read once and shared by its queries). ``submaps`` restricts to some (run, submap)."""
    info = DatasetInfo(root)
    cameras = info.cameras
    world = info.world_path
    source = open_source(world)

    for e in info.units("test"):
        if submaps is not None and (e["run"], e["submap"]) not in submaps:
            continue
        d = info.root / e["dir"] / "test"
        queries = _load_npy(d / "queries.npy")
        if len(queries) == 0:
            continue
        qkp = _load_npy(d / "query_keypoints.npy")
        kps = _load_npy(d / "keypoints.npy")
        stored = _load_npy(d / "volumes.npy", mmap=True)
        gt = _load_npy(d / "gt_pairs.npy")
        run = source.run(e["run"])
        runs = info.meta["world"]["runs"]
        sizes = {}
        vols = np.zeros((len(kps), num_points, 3), np.float32)
        for m in range(len(kps)):
            key = (seed, "points", runs.index(e["run"]), e["submap"], int(kps["iss_index"][m]))
            vols[m] = resample_volume(stored[m], int(kps["num_points"][m]), num_points, key)
        for q in queries:
            cam = cameras[int(q["camera"])]
            model = run.camera_model(cam)
            a, n = int(q["first_keypoint"]), int(q["num_keypoints"])
            k = qkp[a:a + n]
            g = gt[(gt["keypoint"] >= a) & (gt["keypoint"] < a + n)]
            if cam not in sizes:
                sizes[cam] = _image_size(source, run, cam)
            h, w = sizes[cam]
            cache = (info.root / "cache" / e["run"] / f"{e['submap']:03d}"
                     / f"{cam}_{int(q['timestamp'])}.npy") if cache_patches else None
            yield TestQuery(
                image_id=f"{e['run']}/{cam}/{int(q['timestamp'])}", run=e["run"], submap=e["submap"],
                camera=cam, timestamp=int(q["timestamp"]), K=model.K, image_size=(h, w),
                keypoints=np.column_stack([k["xy"], k["scale"], k["orientation"]]).astype(np.float64),
                response=k["response"].astype(np.float64), sides=k["side"].astype(np.float64),
                volumes=vols, volume_ids=np.arange(len(kps)), points3d=kps["position"].copy(),
                points3d_true=kps["position_true"].copy(), labels3d=kps["label"].copy(),
                gt_pairs=np.column_stack([g["keypoint"] - a, g["volume"]]).astype(np.int64),
                gt_correct=g["correct"].copy(), T_submap_camera=q["T_submap_camera"].copy(),
                T_submap_camera_true=q["T_submap_camera_true"].copy(), _world_path=world,
                _patch_size=int(info.meta["patch_size"]), _cache=cache)


def _image_size(source, run, cam: str) -> tuple[int, int]:
    size = source.meta.get("image_size")
    if size:
        return int(size[0]), int(size[1])
    return tuple(run.image(cam, run.timestamps(cam)[0]).shape[:2])
