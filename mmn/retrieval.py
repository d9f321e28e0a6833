"""Descriptor retrieval and top-K recall (the paper's Fig. 6 and Table II).

``recall_at_k`` is shared by training (validation recall each epoch) and evaluation.

Evaluation (notebook 05): :func:`embed_test_data` embeds, per test submap, every ISS volume (the
database the localisation searches) and every SIFT patch of the evaluated query images, once, with
an optional on-disk cache; :func:`recall_curve` gives recall@K for K = 1..10 of the ground-truth
pairs against the whole submap database with chance beside it; :func:`plot_recall_curves` draws the
paper's Fig. 6; :func:`compare_dimensions` / :func:`format_dimension_table` give its Table II for
checkpoints of D = 64, 128, 256 (trained elsewhere). :func:`top_k` is the retrieval itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Mapping, Sequence

import numpy as np

from .checkpoint import model_digest
from .dataset import _load_npy, DatasetInfo, load_test_queries
from .errors import ConfigError
from .precision import resolve_precision
from .utils import atomic_path, progress


def pairwise_sq_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared Euclidean distances between rows of ``a`` (N, D) and ``b`` (M, D) -> (N, M)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.maximum(d, 0.0)


def top_k(query: np.ndarray, database: np.ndarray, k: int):
    """Indices (N, k) and squared distances (N, k) of the ``k`` nearest database rows per query.

    Ties are broken by the lower database index, so the result is deterministic.
    """
    d = pairwise_sq_distances(query, database)
    k = min(int(k), d.shape[1])
    if k == 0:
        return np.zeros((len(d), 0), np.int64), np.zeros((len(d), 0))
    order = np.argsort(d, axis=1, kind="stable")[:, :k]
    return order, np.take_along_axis(d, order, axis=1)


def rank_of_true(query: np.ndarray, database: np.ndarray, true_index: np.ndarray) -> np.ndarray:
    """0-based rank of each query's true database row (ties count against the query)."""
    d = pairwise_sq_distances(query, database)
    true_index = np.asarray(true_index, dtype=np.int64)
    d_true = d[np.arange(len(d)), true_index]
    return (d < d_true[:, None]).sum(1) + ((d == d_true[:, None]).sum(1) - 1)


def recall_at_k(query: np.ndarray, database: np.ndarray, true_index: np.ndarray,
                ks=(1, 5)) -> dict[int, float]:
    """Share of queries whose true database row is among their ``k`` nearest, for each ``k``."""
    if len(query) == 0:
        return {int(k): float("nan") for k in ks}
    ranks = rank_of_true(query, database, true_index)
    return {int(k): float(np.mean(ranks < k)) for k in ks}


def chance_recall_at_k(database_sizes, ks=(1, 5)) -> dict[int, float]:
    """Expected recall@k of random descriptors for queries against databases of the given sizes."""
    sizes = np.asarray(database_sizes, dtype=np.float64)
    return {int(k): float(np.mean(np.minimum(k, sizes) / sizes)) for k in ks}


# ======================================================================== test-data descriptors
@dataclass
class SubmapDescriptors:
    """Descriptors of one test submap: the database (every ISS volume) and its query images.

    ``volume_desc`` (M, D) rows follow ``points3d`` (M, 3, submap frame) and ``labels3d``;
    ``queries`` are the evaluated :class:`mmn.dataset.TestQuery` objects (every ``frame_stride``-th
    of the submap's ``frames_total``) and ``patch_desc[i]`` (P_i, D) the descriptors of every SIFT
    patch of ``queries[i]``. ``from_cache`` tells whether they were read from the cache.
    """

    run: str
    submap: int
    points3d: np.ndarray
    labels3d: np.ndarray
    volume_desc: np.ndarray
    queries: list
    patch_desc: list
    frames_total: int
    from_cache: bool = False

    @property
    def num_volumes(self) -> int:
        return int(len(self.volume_desc))


def evaluation_submaps(dataset_root, traversal: str | None = None) -> list[tuple[str, int]]:
    """(run, submap) of the test split to evaluate.

    ``traversal`` None: the world's held-out traversal (``test_run``, the default everywhere);
    ``"all"``: the whole test split (also the last submaps of the mapping traversals); a run
    name: that run's test submaps; ``"mapping"``: the test submaps of every *other* traversal
    (the kit's validation slice for localisation settings, disjoint from the held-out traversal).
    """
    info = DatasetInfo(dataset_root)
    units = [(e["run"], int(e["submap"])) for e in info.units("test")]
    test_run = info.meta["world"].get("test_run")
    if traversal is None:
        traversal = test_run
    if traversal == "all":
        return units
    if traversal == "mapping":
        return [u for u in units if u[0] != test_run]
    runs = sorted({u[0] for u in units})
    if traversal not in runs:
        raise ConfigError(f"{info.root}: no test submaps of traversal {traversal!r} (test split "
                          f"holds {runs}; or use 'all' / 'mapping')")
    return [u for u in units if u[0] == traversal]


def frames_per_submap(dataset_root, submaps: Sequence[tuple[str, int]]) -> list[int]:
    """Query images of each (run, submap) of the test split, read from the index (cheap)."""
    info = DatasetInfo(dataset_root)
    want = {(r, int(s)) for r, s in submaps}
    return [len(_load_npy(info.root / e["dir"] / "test" / "queries.npy")) for e in info.units("test")
            if (e["run"], int(e["submap"])) in want]


def stride_indices(n: int, frame_stride: int = 1) -> np.ndarray:
    """Indices of the evaluated frames: every ``frame_stride``-th of ``n`` (first included)."""
    if int(frame_stride) < 1:
        raise ConfigError(f"frame_stride must be >= 1, got {frame_stride}")
    return np.arange(0, int(n), int(frame_stride))


def _embed(fn, data, dim: int, batch_size: int, precision: str = "fp32") -> np.ndarray:
    if len(data) == 0:  # an empty database or an image without keypoints: no descriptors
        return np.zeros((0, dim), np.float32)
    return np.asarray(fn(data, batch_size=batch_size, precision=precision), np.float32)


def embed_volumes(model, volumes: np.ndarray, batch_size: int = 64, precision: str = "fp32") -> np.ndarray:
    """(K, D) float32 descriptors of volumes (K, num_points, 3); (0, D) for none."""
    return _embed(model.embed_volumes, volumes, int(model.config.descriptor_dim), batch_size, precision)


def embed_test_data(model, dataset_root, traversal: str | None = None, frame_stride: int = 1,
                    cache_dir=None, batch_size: int = 64, submaps=None, seed: int = 0,
                    show_progress: bool | None = None, precision: str = "fp32",
                    patches: str = "all") -> Iterator[SubmapDescriptors]:
    """Yield :class:`SubmapDescriptors` for every test submap of ``traversal`` (see
    :func:`evaluation_submaps`), embedding each submap's volumes once and every SIFT patch of the
    evaluated query images.

    Embedding is the expensive step (on 2 CPU cores ~350 patches/s with the cpu preset), so
    ``frame_stride`` evaluates every n-th query image of each submap (consecutive frames are
    0.3-1 m apart) and ``cache_dir`` keeps the descriptors per submap in
    ``cache_dir/<model digest>/<run>/<submap>_s<stride>.npz`` (written atomically; a rerun with
    the same model and stride reads them back). Empty databases and images without keypoints give
    (0, D) descriptor arrays, never an error. ``precision`` (:mod:`mmn.precision`): "fp32" (the
    default: the same descriptors on every machine), "bf16" or "auto" (bf16 where the CPU has
    bf16 units); a bf16 cache is kept apart (``<digest>-bf16``).

    ``patches`` "all" (default: what localisation needs) or "paired": only the patches of keypoints
    in a ground-truth pair are embedded, the other rows of ``patch_desc`` are NaN -- all that recall
    and the match likelihood read, a small share of a real-resolution image's keypoints. "paired"
    reads the full cache when it exists and writes none.
    """
    if patches not in ("all", "paired"):
        raise ConfigError(f"patches must be 'all' or 'paired', got {patches!r}")
    precision = resolve_precision(precision, model.device)
    units = list(submaps) if submaps is not None else evaluation_submaps(dataset_root, traversal)
    dim = int(model.config.descriptor_dim)
    digest = model_digest(model) if cache_dir is not None else None
    quiet = True if show_progress is False else None  # None: progress bars unless MMN_PROGRESS=0
    for run, submap in progress(units, desc="test submaps", disable=quiet):
        queries = list(load_test_queries(dataset_root, num_points=model.config.num_points, seed=seed,
                                         submaps=[(run, submap)]))
        total = len(queries)
        queries = [queries[i] for i in stride_indices(total, frame_stride)]
        if not queries:
            continue
        first = queries[0]
        path = None
        if cache_dir is not None:
            key = digest if precision == "fp32" else f"{digest}-{precision}"
            path = Path(cache_dir) / key / run / f"{int(submap):03d}_s{int(frame_stride)}.npz"
        cached = _read_cache(path, [q.image_id for q in queries], [len(q.keypoints) for q in queries],
                             len(first.points3d), dim)
        if cached is not None:
            vol, pats = cached
        else:
            vol = _embed(model.embed_volumes, first.volumes, dim, batch_size, precision)
            embed_query, what = (_embed_paired, "paired patches") if patches == "paired" else (_embed_query, "patches")
            pats = [embed_query(model, q, dim, batch_size, precision)
                    for q in progress(queries, desc=f"{what} {run} {submap}", leave=False, disable=quiet)]
            if path is not None and patches == "all":
                offsets = np.cumsum([0] + [len(p) for p in pats])
                with atomic_path(path) as tmp:
                    np.savez(tmp, volume_desc=vol, offsets=offsets,
                             patch_desc=np.concatenate(pats) if pats else np.zeros((0, dim), np.float32),
                             image_ids=np.array([q.image_id for q in queries]))
        yield SubmapDescriptors(run=run, submap=int(submap), points3d=first.points3d,
                                labels3d=first.labels3d, volume_desc=vol, queries=queries,
                                patch_desc=pats, frames_total=total, from_cache=cached is not None)


def _embed_query(model, query, dim: int, batch_size: int, precision: str) -> np.ndarray:
    """(P, D) descriptors of every keypoint of a query ((0, D) for none)."""
    return _embed(model.embed_patches, query.patches() if len(query.keypoints) else [], dim, batch_size,
                  precision)


def _embed_paired(model, query, dim: int, batch_size: int, precision: str) -> np.ndarray:
    """(P, D) descriptors of a query's keypoints: embedded for the keypoints of its ground-truth
    pairs, NaN for the rest."""
    out = np.full((len(query.keypoints), dim), np.nan, np.float32)
    rows = np.unique(np.asarray(query.gt_pairs, np.int64).reshape(-1, 2)[:, 0])
    if len(rows):
        out[rows] = _embed(model.embed_patches, query.patches(rows), dim, batch_size, precision)
    return out


def _read_cache(path, image_ids, num_patches, num_volumes, dim):
    """Cached (volume_desc, [patch_desc]) when the file exists and fits these queries, else None."""
    if path is None or not Path(path).exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            vol, off, pd, ids = z["volume_desc"], z["offsets"], z["patch_desc"], z["image_ids"]
    except (OSError, ValueError, KeyError):
        return None  # unreadable cache: recompute (and overwrite)
    if (list(ids) != list(image_ids) or vol.shape != (num_volumes, dim)
            or list(np.diff(off)) != list(num_patches)):
        return None
    return vol, [pd[off[i]:off[i + 1]] for i in range(len(image_ids))]


# ============================================================================ recall over test data
RECALL_KS = tuple(range(1, 11))


def recall_curve(submaps: Iterable[SubmapDescriptors], ks: Sequence[int] = RECALL_KS) -> dict:
    """Recall@K of every ground-truth (patch, volume) pair of the test data, chance beside it.

    For each pair the true volume's rank among all volumes of its submap (the database the
    localisation searches); chance is the same for random descriptors. Returns ``{"ks", "recall",
    "chance", "pairs", "frames", "frames_with_pairs", "mean_volumes", "median_rank"}`` (lists
    follow ``ks``; recall is NaN without pairs).
    """
    ranks, sizes, frames, with_pairs = [], [], 0, 0
    for sd in submaps:
        for q, pd in zip(sd.queries, sd.patch_desc):
            frames += 1
            gt = np.asarray(q.gt_pairs, np.int64).reshape(-1, 2)
            if len(gt) == 0 or sd.num_volumes == 0:
                continue
            with_pairs += 1
            ranks.append(rank_of_true(pd[gt[:, 0]], sd.volume_desc, gt[:, 1]))
            sizes.append(np.full(len(gt), sd.num_volumes))
    ks = [int(k) for k in ks]
    r = np.concatenate(ranks) if ranks else np.zeros(0, np.int64)
    s = np.concatenate(sizes) if sizes else np.zeros(0)
    recall = [float(np.mean(r < k)) if len(r) else float("nan") for k in ks]
    chance = chance_recall_at_k(s, ks) if len(s) else {k: float("nan") for k in ks}
    return {"ks": ks, "recall": recall, "chance": [chance[k] for k in ks], "pairs": int(len(r)),
            "frames": frames, "frames_with_pairs": with_pairs,
            "mean_volumes": float(s.mean()) if len(s) else float("nan"),
            "median_rank": float(np.median(r)) if len(r) else float("nan")}


def plot_recall_curves(curves: Mapping[str, dict], ax=None, chance: bool = True, title: str | None = None):
    """Recall@K over K (the paper's Fig. 6): one line per label, chance dashed. Returns the figure."""
    import matplotlib.pyplot as plt

    if ax is None:
        fig, ax = plt.subplots(figsize=(5, 3.6))
    else:
        fig = ax.figure
    for i, (label, c) in enumerate(curves.items()):
        line, = ax.plot(c["ks"], c["recall"], "o-", label=f"{label} ({c['pairs']} pairs)")
        if chance:
            ax.plot(c["ks"], c["chance"], "--", color=line.get_color(), alpha=0.6,
                    label="chance" if len(curves) == 1 else f"chance ({label})")
    ax.set(xlabel="K (nearest 3D keypoints per patch)", ylabel="recall@K", ylim=(0, 1),
           xticks=list(next(iter(curves.values()))["ks"]) if curves else None)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig


# ============================================================================ Table II (D study)


