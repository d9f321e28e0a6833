"""Descriptor retrieval and top-K recall (the paper's Fig. 6).

``recall_at_k`` is shared by training (validation recall each epoch) and evaluation.
"""

from __future__ import annotations

import numpy as np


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
