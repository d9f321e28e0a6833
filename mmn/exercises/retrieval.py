"""Checkers of notebook 05 (retrieval): recall@K and its chance level."""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..retrieval import chance_recall_at_k, pairwise_sq_distances, recall_at_k

from .base import _call, _compare, _fail, _fmt, _name, _passed, case_rng, checker


@checker("mmn.retrieval.recall_at_k", "mmn.retrieval.rank_of_true")
def check_recall_at_k(fn: Callable) -> None:
    """``fn(query (N, D), database (M, D), true_index (N,), ks)`` -> ``{k: share of queries whose
    true database row is among their k nearest}`` (:func:`mmn.retrieval.recall_at_k`)."""
    name = _name(fn, "recall_at_k")
    ref = "mmn.retrieval.recall_at_k"
    g = case_rng(7)
    db = g.normal(size=(50, 16))
    true = g.integers(0, 50, 40)
    cases = [("perfect descriptors (queries = their true rows)", db[true], db, true, (1, 5)),
             ("noisy descriptors", db[true] + g.normal(0, 0.8, (40, 16)), db, true, (1, 2, 5, 10)),
             ("random descriptors", g.normal(size=(40, 16)), db, true, (1, 5, 25)),
             ("k larger than the database", g.normal(size=(5, 4)), g.normal(size=(3, 4)), np.array([0, 1, 2, 0, 1]), (1, 3, 10))]
    for case, q, d, t, ks in cases:
        inputs = f"query {q.shape}, database {d.shape}, true_index = {_fmt(t)}, ks = {ks}"
        got = _call(fn, name, case, (q.copy(), d.copy(), t.copy(), ks), inputs=inputs)
        expected = recall_at_k(q, d, t, ks)
        if not isinstance(got, dict) or sorted(int(k) for k in got) != sorted(ks):
            _fail(name, case, inputs, expected, got, ref, "should return a dict {k: recall} with one entry per k")
        got_v = np.array([float(got[k]) for k in ks])
        exp_v = np.array([expected[k] for k in ks])

        def hint(gv, q=q, d=d, t=t, ks=ks):
            far = np.argsort(-pairwise_sq_distances(q, d), axis=1)
            wrong = np.array([np.mean([t[i] in far[i, :k] for i in range(len(t))]) for k in ks])
            if np.allclose(gv, wrong):
                return "you took the k FARTHEST rows: sort the distances in increasing order"
            if np.all(gv > 1) or np.all(gv[exp_v > 0] > 1):
                return "return a share (a number in [0, 1]), not a count"
            return "recall@k = mean over queries of [true row among the k nearest database rows]"
        _compare(name, case, inputs, got_v, exp_v, ref, f"recall at k = {list(ks)}", atol=1e-12, hint=hint)
    _passed(name, len(cases), ref)


@checker("mmn.retrieval.chance_recall_at_k")
def check_chance_recall(fn: Callable) -> None:
    """``fn(database_sizes (N,), ks)`` -> ``{k: expected recall@k of random descriptors}`` for N
    queries, each searched among the volumes of its own submap (``database_sizes[i]`` of them), as
    :func:`mmn.retrieval.chance_recall_at_k`: the floor every recall must be read against."""
    name = _name(fn, "chance_recall")
    ref = "mmn.retrieval.chance_recall_at_k"
    g = case_rng(12)
    cases = [("one submap of 100 volumes", np.full(20, 100), (1, 5, 10)),
             ("submaps of 30 and 1,131 volumes", np.r_[np.full(10, 30), np.full(30, 1131)], (1, 5)),
             ("a submap smaller than k", np.array([3, 3, 50]), (1, 5, 10)),
             ("random submap sizes", g.integers(20, 2000, 60), tuple(sorted(g.choice(np.arange(1, 40), 3, replace=False).tolist())))]
    for case, sizes, ks in cases:
        inputs = f"database_sizes = {_fmt(sizes)}, ks = {ks}"
        got = _call(fn, name, case, (sizes.copy(), ks), inputs=inputs)
        expected = chance_recall_at_k(sizes, ks)
        if not isinstance(got, dict) or sorted(int(k) for k in got) != sorted(ks):
            _fail(name, case, inputs, expected, got, ref, "should return a dict {k: chance recall} with one entry per k")

        def hint(gv, sizes=sizes, ks=ks):
            pooled = np.array([k / sizes.mean() for k in ks])
            if np.allclose(gv, pooled):
                return "average the per-query chance k / M_i over the queries (not k over the mean size)"
            if np.any(gv > 1):
                return "a database smaller than k holds the true volume for sure: the chance is min(k, M) / M"
            return "a random ranking puts the true volume among the first k of M with probability min(k, M) / M"
        _compare(name, case, inputs, np.array([float(got[k]) for k in ks]), np.array([expected[k] for k in ks]),
                 ref, f"chance recall at k = {list(ks)}", atol=1e-12, hint=hint)
    _passed(name, len(cases), ref)
