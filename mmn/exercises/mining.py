"""Checkers of notebook 03 (2D-3D mining): the 3 px / 3 views rule and greedy suppression."""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..mining import count_views, greedy_suppression, nearest_within

from .base import _as_array, _call, _compare, _fmt, _name, _passed, case_rng, checker, ExerciseFailed


@checker("mmn.mining.nearest_within", "mmn.mining.count_views")
def check_match_tracks(fn: Callable) -> None:
    """The paper's correspondence rule. ``fn(projections, sift_xy, radius_px, min_views)`` with
    ``projections`` (F, M, 2) the pixel positions of M 3D keypoints in F images (NaN where a
    keypoint does not project into the image) and ``sift_xy`` a list of F arrays (P_f, 2) ->
    ``(match (F, M) int, keep (M,) bool)``: the index of the nearest SIFT keypoint within
    ``radius_px`` (-1: none), and which 3D keypoints matched in at least ``min_views`` images
    (as :func:`mmn.mining.nearest_within` and :func:`mmn.mining.count_views`)."""
    name = _name(fn, "match_tracks")
    ref = "mmn.mining.nearest_within + count_views"
    g = case_rng(4)

    def make(F, M, P, noise, visible_share):
        proj = g.uniform(10, 300, (M, 2))[None] + g.normal(0, 1.0, (F, M, 2))
        proj[g.random((F, M)) > visible_share] = np.nan
        sift = []
        for f in range(F):
            pick = (g.random(M) < 0.6) & np.isfinite(proj[f, :, 0])   # keypoints with a SIFT nearby
            near = proj[f, pick] + g.normal(0, noise, (int(pick.sum()), 2))
            sift.append(np.concatenate([near, g.uniform(0, 320, (P, 2))]))
        return proj, sift

    cases = [("4 images, 6 keypoints", *make(4, 6, 10, 2.0, 0.9), 3.0, 3),
             ("8 images, 40 keypoints, cluttered", *make(8, 40, 120, 2.5, 0.7), 3.0, 3),
             ("the authors' code: more than 3 views", *make(6, 30, 60, 2.0, 0.8), 3.0, 4),
             ("an image without SIFT keypoints", *make(3, 5, 0, 1.0, 1.0), 3.0, 2)]
    cases[3][2][1] = np.zeros((0, 2))
    for case, proj, sift, radius, min_views in cases:
        inputs = (f"projections of shape {proj.shape} (NaN = outside the image), sift_xy = {len(sift)} arrays "
                  f"of {[len(s) for s in sift]} keypoints, radius_px = {radius}, min_views = {min_views}")
        out = _call(fn, name, case, (proj.copy(), [s.copy() for s in sift], radius, min_views), inputs=inputs)
        if not isinstance(out, (tuple, list)) or len(out) != 2:
            raise ExerciseFailed(f"{name} should return a tuple (match, keep), got {type(out).__name__}")
        match, keep = out
        F, M = proj.shape[:2]
        e_match = np.full((F, M), -1, np.int64)
        for f in range(F):
            ok = np.isfinite(proj[f, :, 0])
            idx, _ = nearest_within(proj[f, ok], sift[f], radius)
            e_match[f, ok] = idx
        fr, kp = np.nonzero(e_match >= 0)
        e_keep = count_views(kp, fr, M) >= min_views

        def hint_match(got_m, e_match=e_match):
            if got_m.shape == e_match.shape and ((got_m >= 0) & (e_match < 0)).any():
                return "only a SIFT keypoint within radius_px counts (distance <= 3 px); otherwise -1"
            return "for each projection take the NEAREST SIFT keypoint of that image; NaN projections get -1"
        _compare(name, case, inputs, match, e_match, ref, "match", exact=True, hint=hint_match)
        keep_a = _as_array(name, case, keep, "keep")
        _compare(name, case, inputs, keep_a.astype(bool).astype(float) if keep_a.shape == e_keep.shape else keep_a,
                 e_keep.astype(float), ref, "keep", exact=True,
                 hint="a 3D keypoint is kept when it matched in at least min_views different images")
    _passed(name, len(cases), ref)


@checker("mmn.mining.greedy_suppression")
def check_greedy_suppression(fn: Callable) -> None:
    """``fn(positions (N, D), priority (N,), radius)`` -> (N,) bool: visiting points by decreasing
    priority (ties: lower index first), keep one unless it lies within ``radius`` of a kept one
    (the 4 m / 32 px rule; :func:`mmn.mining.greedy_suppression`)."""
    name = _name(fn, "greedy_suppression")
    ref = "mmn.mining.greedy_suppression"
    g = case_rng(5)
    line = np.c_[np.arange(6) * 3.0, np.zeros(6)]
    cases = [("points 3 m apart on a line, 4 m radius", line, np.array([1, 5, 2, 8, 3, 0.5]), 4.0),
             ("3D keypoints in a 30 m submap, 4 m radius", g.uniform(0, 30, (60, 3)), g.random(60), 4.0),
             ("SIFT keypoints in an image, 32 px radius", g.uniform(0, 320, (80, 2)), g.random(80), 32.0),
             ("equal priorities: the lower index wins", line, np.ones(6), 4.0)]
    for case, pos, prio, radius in cases:
        inputs = f"positions = {_fmt(pos)}, priority = {_fmt(prio)}, radius = {radius}"
        got = _call(fn, name, case, (pos.copy(), prio.copy(), radius), inputs=inputs)
        expected = greedy_suppression(pos, prio, radius)

        def hint(got_mask, expected=expected, pos=pos, prio=prio, radius=radius):
            from scipy.spatial.distance import cdist

            if got_mask.shape != expected.shape:
                return None
            d = cdist(pos, pos)
            np.fill_diagonal(d, np.inf)
            local_max = np.array([all(prio[i] >= prio[j] for j in np.flatnonzero(d[i] <= radius)) for i in range(len(pos))])
            if np.array_equal(got_mask.astype(bool), local_max):
                return ("you kept the local maxima; greedy suppression is sequential: a point removed by a "
                        "stronger one no longer removes others")
            return "sort by decreasing priority (np.lexsort((index, -priority))), keep, then remove everything within radius"
        got_a = _as_array(name, case, got, "the mask")
        _compare(name, case, inputs, got_a.astype(bool).astype(float) if got_a.shape == expected.shape else got_a,
                 expected.astype(float), ref, "the keep mask", exact=True, hint=hint)
    _passed(name, len(cases), ref)
