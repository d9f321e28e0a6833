"""The failure analysis' vocabulary: the class groups of the report (:data:`GROUP_NAMES`), the
causes (:data:`CAUSES`) and flags (:data:`FLAGS`), the thresholds of the cause rules
(:class:`CauseRules`) and the inlier share an estimator's budget can find (:func:`min_inlier_ratio`).

**Cause rules** (a failed frame: no pose within the paper's gate of 10 m / 45 deg; the first rule
that applies names the cause; every rule is also evaluated on its own as a *flag*, so that the
prevalence of e.g. tree-dominated views among failed and successful frames can be compared):

1. ``empty_database`` -- the submap has no 3D keypoints;
2. ``few_patches`` -- fewer than ``min_patches`` SIFT patches in the image;
3. ``flat_walls`` -- fewer than ``min_visible_3d`` 3D keypoints visible in the view (truth) and at
   least ``flat_wall_share`` of the image's SIFT keypoints on facades or windows (the paper's case 2);
   ``few_3d_keypoints`` -- the same shortage without the wall-dominated view;
4. when the candidates hold too few correct matches for the estimator -- fewer than
   ``min_correct``, or, for a RANSAC estimator, a correct share below what its budget can find
   (``w_min`` with ``log(1 - confidence) / log(1 - w_min**s) = iterations``, ``s`` the sample size:
   3.6 % for the MAGSAC/P3P preset, 25 % for the paper's EPnP with 5000 iterations; the vote
   estimator has no sampling budget): ``tree_dominated`` when at least ``tree_share`` of the SIFT
   keypoints or of the visible 3D keypoints lie on trees (the paper's case 1), else
   ``descriptor_failure``;
5. ``estimator_failure`` -- enough correct candidates, yet no pose within the gate. For the vote
   estimator with a verifier the failure is split (:data:`VOTE_MISSES`, ``FrameAnalysis.vote_miss``)
   by scoring the reference pose with the frame's own verifier: ``search_miss`` when the reference
   scores higher than the chosen pose (the verifier would have taken it; the voting never proposed
   it), else ``verification_loss`` (the descriptor ranks favour a wrong pose). The reference is
   scored as it is, unrefined, so search misses are if anything undercounted.

**Chance passes.** A success is judged by its evidence: its inliers and, for the vote estimator,
the support pairs its pose was verified and refined on. A pair is *correct* when its 3D keypoint
is in view and truly projects within the truth radius (3 px) of the SIFT keypoint, *near* when
within ``near_px`` (a neighbouring 3D keypoint on the same window or corner: a coarse match that
still constrains the pose). A success with fewer than ``min_explaining`` near pairs passed the gate
by chance -- the priors and wrong matches that happen to agree -- and is flagged ``chance_pass``
(:data:`SUCCESS_FLAGS`); the summary counts them beside the successes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import classes
from ..configs import Config
from ..localize import estimator_config


#: Every ``DEFAULT_FRAME_STRIDE``-th query image of each test submap (consecutive frames are
#: 0.3-1 m apart; embedding every SIFT patch is the expensive step on a CPU).
DEFAULT_FRAME_STRIDE = 10
DEFAULT_K = 5
#: The estimator the demo headlines (gravity-aware pose voting); "magsac" and "epnp" are PnP + RANSAC.
DEFAULT_ESTIMATOR = "vote"

#: Class groups of the report, in order; ``other`` collects sky/unknown labels.
GROUP_NAMES = tuple(classes.GROUPS) + ("other",)
_GROUP_OF_LABEL = np.full(256, len(GROUP_NAMES) - 1, np.int8)
for _g, _ids in enumerate(classes.GROUPS.values()):
    _GROUP_OF_LABEL[list(_ids)] = _g
GROUP_COLORS = {"ground": (0.45, 0.45, 0.45), "facade": (0.80, 0.45, 0.35),
                "window": (0.15, 0.35, 0.60), "pole": (0.90, 0.60, 0.00), "car": (0.20, 0.60, 0.90),
                "tree": (0.20, 0.65, 0.25), "other": (0.70, 0.70, 0.70)}

CAUSES = {
    "empty_database": "the submap has no 3D keypoints: nothing to match",
    "few_patches": "fewer than min_patches SIFT patches in the image",
    "flat_walls": "fewer than min_visible_3d 3D keypoints in view and >= flat_wall_share of the "
                  "SIFT keypoints on facades/windows (the paper's case 2)",
    "few_3d_keypoints": "fewer than min_visible_3d 3D keypoints in view (not wall-dominated)",
    "tree_dominated": "too few correct candidates for the estimator and >= tree_share of the SIFT "
                      "or of the visible 3D keypoints on trees (the paper's case 1)",
    "descriptor_failure": "enough keypoints, but too few correct candidates in the top-K for the "
                          "estimator",
    "estimator_failure": "enough correct candidates (count and, for RANSAC, share), yet no pose "
                         "within the gate",
}
#: The two kinds of the vote estimator's ``estimator_failure`` (module docstring, rule 5).
VOTE_MISSES = {
    "search_miss": "the reference pose scores higher under the frame's verifier than the vote's pose: "
                   "the voting never proposed it (the estimator's search is to blame)",
    "verification_loss": "the vote's wrong pose scores at least as high as the reference pose: the "
                         "descriptor ranks favour a wrong pose",
}
#: Flags evaluated on every frame (failed or not).
FLAGS = ("empty_database", "few_patches", "few_3d_keypoints", "wall_dominated", "tree_dominated",
         "few_correct")
#: Flags of successful frames only.
SUCCESS_FLAGS = {"chance_pass": "a success with fewer than min_explaining near-correct pairs among its "
                                "evidence (truth): the gate passed by chance"}


def group_index(labels) -> np.ndarray:
    """Index into :data:`GROUP_NAMES` of each class label (uint8 ids of :mod:`mmn.classes`)."""
    labels = np.asarray(labels)
    if labels.size == 0:
        return np.zeros(labels.shape, np.int8)
    return _GROUP_OF_LABEL[np.clip(labels.astype(np.int64), 0, 255)]


@dataclass(frozen=True)
class CauseRules(Config):
    """Thresholds of the cause rules (see the module docstring). Counts are absolute: with images
    of another resolution (the presets render 256-1024 px) adjust ``min_patches``."""

    min_patches: int = 30
    min_visible_3d: int = 20
    flat_wall_share: float = 0.5
    tree_share: float = 0.4
    min_correct: int = 6
    use_ransac_budget: bool = True   # also require the correct share RANSAC's budget can find (RANSAC only)
    near_px: float = 30.0            # a "near" pair of a success's evidence (~a tenth of a 288-px image)
    min_explaining: int = 3          # fewer near pairs than this: a chance pass (P3P's minimal sample)


def min_inlier_ratio(estimator: str = DEFAULT_ESTIMATOR, **estimator_options) -> float:
    """The smallest inlier share at which the estimator's iteration budget still draws one
    all-inlier sample with its confidence: ``1 - (1 - c) ** (1 / iterations)`` to the power 1/s.
    0 for an estimator that does not sample (``vote``)."""
    conf = estimator_config(estimator, **estimator_options)
    if "iterations" not in conf:           # it does not sample minimal sets: no budget bounds it
        return 0.0
    sample = 3 if estimator == "magsac" else 5
    p = -math.expm1(math.log(1.0 - conf["confidence"]) / float(conf["iterations"]))
    return float(p ** (1.0 / sample))
