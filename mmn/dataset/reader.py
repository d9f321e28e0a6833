"""Reading a built dataset: the format (file names, the schema written into ``dataset.json``),
:class:`DatasetInfo` (the folder, its splits and units), :func:`resample_volume` (seeded
subsampling of stored volumes) and the loaders :class:`TripletDataset` (training triplets with the
authors' negative sampling) and :class:`RetrievalSet` (all volumes of each submap, for validation);
:func:`unit_places` and :func:`select_units` (a seeded share of the training places or traversals,
for data-scaling studies).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import mining
from ..errors import ConfigError, DataFormatError, MissingFileError
from ..utils import atomic_path, derive_seed, read_json, rng


FORMAT = "mmn-dataset/1"
UNIT_FILES = ("pairs.npy", "patches.npy", "keypoints.npy", "volumes.npy")
TEST_FILES = ("queries.npy", "query_keypoints.npy", "keypoints.npy", "volumes.npy", "gt_pairs.npy")

#: Schema of dataset.json's "files" entry (what every file holds), kept in the file for readers.
SCHEMA = {
    "pairs.npy": {"dtype": str(mining.PAIR_DTYPE.descr), "doc": "one row per (patch, volume) pair; "
                  "keypoint = row in keypoints.npy/volumes.npy; camera = index into 'cameras'; "
                  "xy = SIFT keypoint in the undistorted image (pixel centres at integers); scale = "
                  "sigma/1.6; side = patch side in px; correct/visible = truth (1, 0, -1 unknown)"},
    "patches.npy": {"dtype": "uint8", "shape": "(P, 3, S, S) RGB, S = patch_size"},
    "keypoints.npy": {"dtype": str(mining.KEYPOINT_DTYPE.descr), "doc": "one row per 3D keypoint: "
                      "iss_index = row of the map point in the ground-removed submap; position in the "
                      "submap frame, position_world in NED, position_true in the true submap frame; "
                      "label = true class (mmn.classes, 255 unknown); cameras = bit mask"},
    "volumes.npy": {"dtype": "float32", "shape": "(M, volume_points, 3)", "doc": "centred on the "
                    "keypoint, x east y north z up; rows past num_points are zero padding"},
    "test/queries.npy": {"dtype": str(mining.QUERY_DTYPE.descr), "doc": "one row per query image; "
                         "T_submap_camera from the INS, T_submap_camera_true in the TRUE submap frame; "
                         "first_keypoint/num_keypoints index test/query_keypoints.npy"},
    "test/query_keypoints.npy": {"dtype": str(mining.QUERY_KEYPOINT_DTYPE.descr)},
    "test/keypoints.npy": {"dtype": str(mining.KEYPOINT_DTYPE.descr), "doc": "every ISS keypoint "
                           "with a volume (no suppression)"},
    "test/volumes.npy": {"dtype": "float32", "shape": "(M, volume_points, 3)"},
    "test/gt_pairs.npy": {"dtype": str(mining.GT_PAIR_DTYPE.descr), "doc": "keypoint = row in "
                          "test/query_keypoints.npy, volume = row in test/keypoints.npy"},
}


# ===================================================================================== reading
def _load_npy(path: Path, mmap: bool = False) -> np.ndarray:
    if not path.exists():
        raise MissingFileError("dataset file not found", path)
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise DataFormatError(f"not a readable .npy file ({e})", path) from e


def _save_npy(path: Path, array: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        np.save(tmp, np.ascontiguousarray(array), allow_pickle=False)


class DatasetInfo:
    """A built dataset folder: ``meta`` (dataset.json), ``report``, per-split units and indices."""

    def __init__(self, root):
        self.root = Path(root)
        meta_path = self.root / "dataset.json"
        if not meta_path.exists():
            raise MissingFileError("dataset.json not found (build it with 'python -m mmn dataset')",
                                   meta_path)
        self.meta = read_json(meta_path)
        if self.meta.get("format") != FORMAT:
            raise DataFormatError(f"not an mmn dataset (format {self.meta.get('format')!r}, expected "
                                  f"{FORMAT!r})", meta_path)
        for key in ("splits", "cameras", "volume_points", "patch_size", "config"):
            if key not in self.meta:
                raise DataFormatError(f"dataset.json lacks {key!r}", meta_path)

    def __repr__(self) -> str:
        c = self.meta.get("counts", {})
        return (f"DatasetInfo({str(self.root)!r}, train={c.get('train', {}).get('pairs')}, "
                f"val={c.get('val', {}).get('pairs')}, test={c.get('test', {}).get('pairs')} pairs)")

    @property
    def report(self) -> dict:
        return read_json(self.root / "report.json")

    @property
    def cameras(self) -> list[str]:
        return list(self.meta["cameras"])

    @property
    def config(self) -> mining.MiningConfig:
        return mining.MiningConfig.from_dict(self.meta["config"])

    def units(self, split: str) -> list[dict]:
        if split not in self.meta["splits"]:
            raise ConfigError(f"unknown split {split!r}; the dataset has {sorted(self.meta['splits'])}")
        if self.partial and split in ("train", "val"):
            raise DataFormatError(f"this dataset was built for evaluation only (the held-out traversal; "
                                  f"{self.meta['partial'].get('missing_submaps')} submaps not mined), so it "
                                  f"has no {split} split yet; finish it with 'python -m mmn dataset "
                                  f"{self.world_path}'", self.root / "dataset.json")
        return list(self.meta["splits"][split])

    @property
    def partial(self) -> bool:
        """True for a held-out-only build (see :func:`build_dataset`)."""
        return bool(self.meta.get("partial"))

    @property
    def world_path(self) -> Path:
        return (self.root / self.meta["world"]["path"]).resolve()

    def pairs(self, split: str) -> np.ndarray:
        """The split's pair index with run/submap columns added (structured, small)."""
        rows = []
        for e in self.units(split):
            p = _load_npy(self.root / e["dir"] / "pairs.npy")
            k = _load_npy(self.root / e["dir"] / "keypoints.npy")
            a = np.zeros(len(p), dtype=[("run", "U32"), ("submap", "<i4"), ("label", "u1"),
                                        ("volume_position", "<f8", (3,))] + p.dtype.descr)
            for name in p.dtype.names:
                a[name] = p[name]
            a["run"] = e["run"]
            a["submap"] = e["submap"]
            if len(p):
                a["label"] = k["label"][p["keypoint"]]
                a["volume_position"] = k["position"][p["keypoint"]]
            rows.append(a)
        return np.concatenate(rows) if rows else np.zeros(0)


class _Shards:
    """Lazily memory-mapped arrays of the units (re-opened after pickling, e.g. in DataLoader workers)."""

    def __init__(self, root: Path, dirs: list[str], name: str):
        self.root, self.dirs, self.name = root, dirs, name
        self._open: dict[int, np.ndarray] = {}

    def __getstate__(self):
        return {**self.__dict__, "_open": {}}

    def __getitem__(self, u: int) -> np.ndarray:
        a = self._open.get(u)
        if a is None:
            a = _load_npy(self.root / self.dirs[u] / self.name, mmap=True)
            self._open[u] = a
        return a


def resample_volume(volume: np.ndarray, num_real: int, num_points: int, seed_key: tuple) -> np.ndarray:
    """``num_points`` points of a stored volume: all of them (zero-padded) if ``num_points`` covers the
    real points, otherwise a seeded draw without replacement (kept in stored order)."""
    num_real = int(min(num_real, len(volume)))
    out = np.zeros((num_points, 3), np.float32)
    if num_real <= num_points:
        out[:num_real] = volume[:num_real]
        return out
    g = np.random.default_rng(derive_seed(*seed_key))
    pick = np.sort(g.choice(num_real, num_points, replace=False))
    out[:] = volume[pick]
    return out


def unit_places(info: DatasetInfo, units: list[dict], radius_m: float = 30.0) -> np.ndarray:
    """A place id per unit: units whose keypoints' centroids (world frame) lie within ``radius_m``
    of a place's first unit share its id (the same street seen by several traversals).

    Args:
        info: the dataset.
        units: units of one split (:meth:`DatasetInfo.units`).
        radius_m: how near two submaps' centroids must be to count as one place (half a 60 m
            submap by default).

    Returns:
        (len(units),) int64 place ids, numbered 0, 1, ... in order of first appearance.
    """
    centres = []
    for e in units:
        k = _load_npy(info.root / e["dir"] / "keypoints.npy")
        centres.append(k["position_world"].mean(axis=0) if len(k) else np.full(3, np.nan))
    places = np.full(len(units), -1, np.int64)
    firsts: list[np.ndarray] = []
    for u, c in enumerate(centres):
        for pid, f in enumerate(firsts):
            if np.all(np.isfinite(c)) and np.linalg.norm(c - f) <= radius_m:
                places[u] = pid
                break
        else:
            places[u] = len(firsts)
            firsts.append(c)
    return places


def select_units(info: DatasetInfo, split: str = "train", places: float | None = None,
                 traversals: int | None = None, seed: int = 0) -> list[dict]:
    """A seeded subset of a split's units: a share of its places, and of its traversals.

    Args:
        info: the dataset.
        split: the split to subset.
        places: the share (0, 1] of the split's places (:func:`unit_places`) kept, at least one; the
            places are drawn without replacement. None keeps every place.
        traversals: how many of the split's traversals are kept (drawn without replacement), every
            place of each: conditions per place. None keeps them all.
        seed: the draw's seed (its own streams, ``"places"`` and ``"traversals"``).

    Returns:
        The kept units, in the split's order.

    Example:
        >>> half = select_units(DatasetInfo(root), "train", places=0.5)      # doctest: +SKIP
    """
    units = info.units(split)
    keep = np.ones(len(units), bool)
    if places is not None:
        if not 0 < float(places) <= 1:
            raise ConfigError(f"the share of training places must be in (0, 1], got {places}")
        ids = unit_places(info, units)
        n = len(np.unique(ids))
        chosen = rng(seed, "places").permutation(n)[:max(1, int(round(float(places) * n)))]
        keep &= np.isin(ids, chosen)
    if traversals is not None:
        runs = sorted({e["run"] for e in units})
        if not 1 <= int(traversals) <= len(runs):
            raise ConfigError(f"the split {split!r} has {len(runs)} traversals; cannot keep {traversals}",
                              info.root / "dataset.json")
        chosen_runs = {runs[i] for i in rng(seed, "traversals").permutation(len(runs))[:int(traversals)]}
        keep &= np.array([e["run"] in chosen_runs for e in units], bool)
    return [e for e, k in zip(units, keep) if k]


class _VolumeTable:
    """Every volume of a split: unit, row, run, submap, cameras, world position, real points."""

    def __init__(self, info: DatasetInfo, units: list[dict]):
        runs = info.meta["world"]["runs"]
        self.run_names = runs
        unit, row, run, sub, cams, pos, npts, iss = [], [], [], [], [], [], [], []
        for u, e in enumerate(units):
            k = _load_npy(info.root / e["dir"] / "keypoints.npy")
            if k.dtype.names is None or "position_world" not in k.dtype.names:
                raise DataFormatError("keypoints.npy lacks the keypoint fields", info.root / e["dir"])
            unit.append(np.full(len(k), u))
            row.append(np.arange(len(k)))
            run.append(np.full(len(k), runs.index(e["run"]) if e["run"] in runs else -1))
            sub.append(np.full(len(k), e["submap"]))
            cams.append(k["cameras"].astype(np.int64))
            pos.append(k["position_world"])
            npts.append(k["num_points"].astype(np.int64))
            iss.append(k["iss_index"].astype(np.int64))
        cat = (lambda xs, dt, shape=(0,): np.concatenate(xs).astype(dt) if xs else np.zeros(shape, dt))
        self.unit = cat(unit, np.int64)
        self.row = cat(row, np.int64)
        self.run = cat(run, np.int64)
        self.submap = cat(sub, np.int64)
        self.cameras = cat(cams, np.int64)
        self.position = cat(pos, np.float64, (0, 3))
        self.num_points = cat(npts, np.int64)
        self.iss_index = cat(iss, np.int64)
        offsets = np.zeros(len(units) + 1, np.int64)
        offsets[1:] = np.cumsum([int((self.unit == u).sum()) for u in range(len(units))])
        self.offsets = offsets

    def __len__(self) -> int:
        return len(self.unit)

    def seed_key(self, seed: int, v: int) -> tuple:
        return (seed, "points", int(self.run[v]), int(self.submap[v]), int(self.iss_index[v]))


class TripletDataset:
    """Training triplets: (anchor patch, positive volume, negative volume) of one split.

    One item per mined pair. ``anchor`` uint8 (3, 128, 128) RGB; ``positive`` / ``negative`` float32
    (num_points, 3), centred on their keypoint, x east y north z up; ``volume_id`` / ``neg_volume_id``
    index the split's volumes.

    Negatives (one per anchor, redrawn per ``(seed, epoch, item)`` -- call :meth:`set_epoch`):

    * ``negatives="authors"`` (default, the authors' code): a volume of the same traversal in a
      submap at least 2 away, or one seen by the other camera (the same submap included -- so it may
      be the positive's own 3D point seen from the other camera: a false negative, as in their data);
    * ``negatives="any"`` (the paper's words, "randomly sampled from the rest"): any other volume of
      the split, any traversal.

    ``exclude_false_negatives=True`` never draws the positive's own volume nor a volume whose
    keypoint lies within ``false_negative_radius_m`` of the positive's in the world frame (the same
    place in another submap or traversal).

    ``units`` (default: all of the split's) restricts it to some of the split's units, e.g.
    :func:`select_units`.
    """

    def __init__(self, root, split: str = "train", num_points: int = 1024,
                 exclude_false_negatives: bool = False, seed: int = 0, negatives: str = "authors",
                 false_negative_radius_m: float = 2.0, units: list[dict] | None = None):
        import torch  # noqa: F401  (fail early with the usual message if torch is missing)

        if negatives not in ("authors", "any"):
            raise ConfigError(f"negatives must be 'authors' or 'any', got {negatives!r}")
        if num_points < 1:
            raise ConfigError(f"num_points must be >= 1, got {num_points}")
        self.info = DatasetInfo(root)
        self.root = self.info.root
        self.split = split
        self.num_points = int(num_points)
        self.exclude_false_negatives = bool(exclude_false_negatives)
        self.seed = int(seed)
        self.negatives = negatives
        self.false_negative_radius_m = float(false_negative_radius_m)
        self.epoch = 0
        units = self.info.units(split) if units is None else list(units)
        self.units = units
        dirs = [e["dir"] for e in units]
        self.volumes_table = _VolumeTable(self.info, units)
        pu, pr, pv, pc = [], [], [], []
        for u, e in enumerate(units):
            p = _load_npy(self.root / e["dir"] / "pairs.npy")
            pu.append(np.full(len(p), u))
            pr.append(np.arange(len(p)))
            pv.append(self.volumes_table.offsets[u] + p["keypoint"].astype(np.int64))
            pc.append(p["camera"].astype(np.int64))
        self.pair_unit = np.concatenate(pu).astype(np.int64) if pu else np.zeros(0, np.int64)
        self.pair_row = np.concatenate(pr).astype(np.int64) if pr else np.zeros(0, np.int64)
        self.pair_volume = np.concatenate(pv).astype(np.int64) if pv else np.zeros(0, np.int64)
        self.pair_camera = np.concatenate(pc).astype(np.int64) if pc else np.zeros(0, np.int64)
        if len(self.pair_unit) and len(self.volumes_table) < 2:
            raise ConfigError(f"split {split!r} has a single volume: no negative can be drawn", self.root)
        self._patches = _Shards(self.root, dirs, "patches.npy")
        self._volumes = _Shards(self.root, dirs, "volumes.npy")
        self._candidates: dict = {}

    def __getstate__(self):
        return {**self.__dict__, "_candidates": {}}

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.pair_unit)

    def volume(self, v: int) -> np.ndarray:
        """Volume ``v`` of the split, (num_points, 3) float32."""
        t = self.volumes_table
        stored = self._volumes[int(t.unit[v])][int(t.row[v])]
        return resample_volume(stored, int(t.num_points[v]), self.num_points, t.seed_key(self.seed, v))

    def patch(self, i: int) -> np.ndarray:
        return np.array(self._patches[int(self.pair_unit[i])][int(self.pair_row[i])])

    def negative_candidates(self, i: int) -> np.ndarray:
        """Volumes the negative of item ``i`` is drawn from (before false-negative exclusion)."""
        t = self.volumes_table
        v = int(self.pair_volume[i])
        cam = int(self.pair_camera[i])
        if self.negatives == "any":
            key = ("any",)
        else:
            key = (int(t.run[v]), int(t.submap[v]), cam)
        c = self._candidates.get(key)
        if c is None:
            if self.negatives == "any":
                c = np.arange(len(t))
            else:
                same_run = t.run == t.run[v]
                far = np.abs(t.submap - t.submap[v]) >= 2
                other_camera = (t.cameras & ~(1 << cam)) != 0
                c = np.flatnonzero(same_run & (far | other_camera))
            self._candidates[key] = c
        return c

    def _excluded(self, v: int, c) -> np.ndarray:
        """Which of the volumes ``c`` may not be the negative of positive ``v``."""
        t = self.volumes_table
        c = np.atleast_1d(np.asarray(c, np.int64))
        if self.exclude_false_negatives:
            d = np.linalg.norm(t.position[c] - t.position[v], axis=1)
            return (c == v) | (d <= self.false_negative_radius_m)
        if self.negatives == "any":               # "the rest": never the positive itself
            return c == v
        return np.zeros(len(c), bool)              # the authors' rule, false negatives included

    def negative(self, i: int) -> int:
        """The negative volume of item ``i`` for the current epoch (deterministic)."""
        v = int(self.pair_volume[i])
        g = rng(self.seed, "negative", self.epoch, int(i))
        c = self.negative_candidates(i)
        for _ in range(16):                        # rejection sampling: exclusions are rare
            if len(c) == 0:
                break
            j = int(c[g.integers(len(c))])
            if not self._excluded(v, j)[0]:
                return j
        ok = c[~self._excluded(v, c)] if len(c) else c
        if len(ok) == 0:                           # the rule's set is empty: any allowed volume
            allv = np.arange(len(self.volumes_table))
            ok = allv[~self._excluded(v, allv)]
            if len(ok) == 0:
                ok = allv[allv != v]
        return int(ok[g.integers(len(ok))])

    def __getitem__(self, i: int) -> dict:
        import torch

        i = int(i)
        if not 0 <= i < len(self):
            raise IndexError(i)
        v = int(self.pair_volume[i])
        n = self.negative(i)
        return {"anchor": torch.from_numpy(self.patch(i)),
                "positive": torch.from_numpy(self.volume(v)),
                "negative": torch.from_numpy(self.volume(n)),
                "volume_id": v, "neg_volume_id": n}


class ConcatTripletDataset:
    """Several :class:`TripletDataset` as one training set: the training splits of several worlds.

    Item ``i`` is item ``i - start[k]`` of part ``k``; its negative is drawn by part ``k``'s own rule,
    so it comes from the same world. Volume ids are offset per part (``volume_id`` and
    ``neg_volume_id`` stay unique across worlds), so in-batch losses never take a volume of one world
    for the same keypoint as one of another.

    Args:
        parts: the datasets, each with the same ``num_points`` and patch size.

    Example:
        >>> both = ConcatTripletDataset([TripletDataset(a), TripletDataset(b)])   # doctest: +SKIP
        >>> len(both) == len(both.parts[0]) + len(both.parts[1])                 # doctest: +SKIP
        True
    """

    def __init__(self, parts):
        self.parts = list(parts)
        if not self.parts:
            raise ConfigError("ConcatTripletDataset needs at least one dataset")
        first = self.parts[0]
        for part in self.parts[1:]:
            if part.num_points != first.num_points:
                raise ConfigError(f"num_points {part.num_points} differs from {first.num_points} of "
                                  f"{first.root}", part.root)
            if part.info.meta["patch_size"] != first.info.meta["patch_size"]:
                raise DataFormatError(f"patch size {part.info.meta['patch_size']} differs from "
                                      f"{first.info.meta['patch_size']} of {first.root}", part.root)
        self.num_points = first.num_points
        self.start = np.cumsum([0] + [len(q) for q in self.parts]).astype(np.int64)
        self.volume_start = np.cumsum([0] + [len(q.volumes_table) for q in self.parts]).astype(np.int64)

    def set_epoch(self, epoch: int) -> None:
        for part in self.parts:
            part.set_epoch(epoch)

    def __len__(self) -> int:
        return int(self.start[-1])

    def locate(self, i: int) -> tuple[int, int]:
        """(part, item within the part) of item ``i``."""
        i = int(i)
        if not 0 <= i < len(self):
            raise IndexError(i)
        k = int(np.searchsorted(self.start, i, side="right") - 1)
        return k, i - int(self.start[k])

    def __getitem__(self, i: int) -> dict:
        k, j = self.locate(i)
        item = self.parts[k][j]
        offset = int(self.volume_start[k])
        return {**item, "volume_id": item["volume_id"] + offset, "neg_volume_id": item["neg_volume_id"] + offset}


class RetrievalSet:
    """Validation / test retrieval: per submap, its mined patches and all its volumes.

    ``groups[g]``: ``"patches"`` (n,) and ``"volumes"`` (m,) global indices, ``"true"`` (n,) the
    index of each patch's volume in the group's ``"volumes"``; ``"run"``, ``"submap"``. Submaps
    without pairs are left out.
    """

    def __init__(self, root, split: str = "val", num_points: int = 1024, seed: int = 0):
        self.info = DatasetInfo(root)
        self.root = self.info.root
        self.split = split
        self.num_points = int(num_points)
        self.seed = int(seed)
        units = self.info.units(split)
        dirs = [e["dir"] for e in units]
        self.volumes_table = _VolumeTable(self.info, units)
        self._patches = _Shards(self.root, dirs, "patches.npy")
        self._volumes = _Shards(self.root, dirs, "volumes.npy")
        self.groups = []
        pu, pr = [], []
        start = 0
        for u, e in enumerate(units):
            p = _load_npy(self.root / e["dir"] / "pairs.npy")
            pu.append(np.full(len(p), u))
            pr.append(np.arange(len(p)))
            if len(p):
                o0, o1 = self.volumes_table.offsets[u], self.volumes_table.offsets[u + 1]
                self.groups.append({"run": e["run"], "submap": e["submap"],
                                    "patches": np.arange(start, start + len(p)),
                                    "volumes": np.arange(o0, o1), "true": p["keypoint"].astype(np.int64)})
            start += len(p)
        self.pair_unit = np.concatenate(pu).astype(np.int64) if pu else np.zeros(0, np.int64)
        self.pair_row = np.concatenate(pr).astype(np.int64) if pr else np.zeros(0, np.int64)

    def __len__(self) -> int:
        return len(self.groups)

    def patches(self, idx) -> np.ndarray:
        idx = np.asarray(idx, np.int64).reshape(-1)
        s = self.info.meta["patch_size"]
        out = np.zeros((len(idx), 3, s, s), np.uint8)
        for j, i in enumerate(idx):
            out[j] = self._patches[int(self.pair_unit[i])][int(self.pair_row[i])]
        return out

    def volumes(self, idx) -> np.ndarray:
        idx = np.asarray(idx, np.int64).reshape(-1)
        t = self.volumes_table
        out = np.zeros((len(idx), self.num_points, 3), np.float32)
        for j, v in enumerate(idx):
            stored = self._volumes[int(t.unit[v])][int(t.row[v])]
            out[j] = resample_volume(stored, int(t.num_points[v]), self.num_points,
                                     t.seed_key(self.seed, int(v)))
        return out
