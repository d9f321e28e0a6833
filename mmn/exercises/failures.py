"""Checkers of notebook 07 (failure analysis): precision by semantic class, the inlier share a
RANSAC budget can find."""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..classes import ID, NAMES, UNKNOWN

from .base import _call, _compare, _fail, _fmt, _name, _passed, case_rng, checker


def precision_by_class(class_ids: np.ndarray, correct: np.ndarray) -> dict[str, float]:
    """Share of correct items per semantic class present (names from :data:`mmn.classes.NAMES`,
    ``"unknown"`` for 255): the reference of :func:`check_precision_by_class`."""
    ids = np.asarray(class_ids, np.int64)
    ok = np.asarray(correct, bool)
    out = {}
    for c in np.unique(ids):
        out["unknown" if c == UNKNOWN else NAMES[c]] = float(ok[ids == c].mean())
    return out


@checker("mmn.exercises.failures.precision_by_class")
def check_precision_by_class(fn: Callable) -> None:
    """``fn(class_ids (N,), correct (N,) bool)`` -> ``{class name: share correct}`` for every class
    present (``mmn.classes.NAMES``; 255 is ``"unknown"``)."""
    name = _name(fn, "precision_by_class")
    ref = "mmn.exercises.precision_by_class (the definition)"
    g = case_rng(9)
    few = np.array([ID["wall"], ID["wall"], ID["tree_crown"], ID["window"], ID["tree_crown"], ID["wall"]])
    many = g.choice([ID["wall"], ID["window"], ID["pole"], ID["car"], ID["tree_crown"], UNKNOWN], 300)
    cases = [("six matches", few, np.array([True, False, False, True, False, True])),
             ("300 matches, trees mostly wrong", many, np.where(many == ID["tree_crown"], g.random(300) < 0.2, g.random(300) < 0.7)),
             ("every match correct", many[:40], np.ones(40, bool))]
    for case, ids, ok in cases:
        inputs = f"class_ids = {_fmt(ids)}, correct = {_fmt(ok)}"
        got = _call(fn, name, case, (ids.copy(), ok.copy()), inputs=inputs)
        expected = precision_by_class(ids, ok)
        if not isinstance(got, dict) or set(got) != set(expected):
            _fail(name, case, inputs, expected, got, ref,
                  f"should return a dict with exactly the classes present: {sorted(expected)}",
                  "use mmn.classes.NAMES[id] for the names and 'unknown' for 255")
        keys = sorted(expected)

        def hint(gv, ids=ids, ok=ok, keys=keys):
            share = {("unknown" if c == UNKNOWN else NAMES[c]): float(np.mean((ids == c) & ok)) for c in np.unique(ids)}
            if np.allclose(gv, [share[k] for k in keys]):
                return "divide by the number of matches OF THAT CLASS, not by all matches"
            return "precision of class c = correct matches on c / matches on c"
        _compare(name, case, inputs, np.array([float(got[k]) for k in keys]), np.array([expected[k] for k in keys]),
                 ref, f"precision of {keys}", atol=1e-12, hint=hint)
    _passed(name, len(cases), ref)



def min_inlier_share(iterations: float, sample_size: int, confidence: float = 0.99) -> float:
    """The smallest inlier share at which ``iterations`` RANSAC samples of ``sample_size`` points
    still contain one all-inlier sample with probability ``confidence`` (the cause rules'
    ``w_min``, :func:`mmn.failures.rules.min_inlier_ratio`): the reference of
    :func:`check_min_inlier_share`."""
    p = -np.expm1(np.log(1.0 - confidence) / float(iterations))
    return float(p ** (1.0 / int(sample_size)))


@checker("mmn.exercises.failures.min_inlier_share", "mmn.failures.rules.min_inlier_ratio",
         "mmn.localize.estimators.ransac_iterations_needed")
def check_min_inlier_share(fn: Callable) -> None:
    """``fn(iterations, sample_size, confidence)`` -> the smallest inlier share a RANSAC budget can
    find (:func:`min_inlier_share`): below it a frame fails for want of correct candidates, not
    for RANSAC's sake -- the line between ``descriptor_failure`` and ``estimator_failure``."""
    name = _name(fn, "min_inlier_share")
    ref = "mmn.exercises.min_inlier_share (= mmn.failures.rules.min_inlier_ratio)"
    g = case_rng(15)
    cases = [("the paper's EPnP: 5000 iterations of 5 points, 99 %", 5000, 5, 0.99),
             ("the kit's MAGSAC: 100,000 iterations of 3 points, 99 %", 100_000, 3, 0.99),
             ("one iteration", 1, 4, 0.9),
             ("random budget", int(g.integers(10, 10**6)), int(g.integers(3, 7)), float(g.choice([0.95, 0.99, 0.999])))]
    for case, n, s, c in cases:
        inputs = f"iterations = {n}, sample_size = {s}, confidence = {c}"
        got = _call(fn, name, case, (n, s, c), inputs=inputs)
        expected = min_inlier_share(n, s, c)

        def hint(v, n=n, s=s, c=c):
            v = float(np.asarray(v).reshape(-1)[0])
            if np.isclose(v, 1 - (1 - c) ** (1 / n), rtol=1e-6):
                return "that is the share of all-inlier SAMPLES; a sample is all inliers with probability w ** sample_size"
            if np.isclose(v, (1 - c ** (1 / n)) ** (1 / s), rtol=1e-6):
                return "the chance that all n samples miss is 1 - confidence, not confidence"
            return "solve (1 - w ** s) ** iterations = 1 - confidence for w"
        _compare(name, case, inputs, np.asarray(got, dtype=np.float64).reshape(()) if np.size(got) == 1 else got,
                 np.float64(expected), ref, "the inlier share", rtol=1e-6, atol=1e-12, hint=hint)
    _passed(name, len(cases), ref)
