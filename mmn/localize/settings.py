"""The localisation settings that use no ground truth: :class:`LocalizationSettings` (K, the vote
estimator's own K, PROSAC ordering, Lowe's ratio test, mutual nearest neighbours, the inlier
threshold), registered as the ``localization`` configurations of :mod:`mmn.configs`;
:func:`get_settings`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from .. import configs
from ..configs import Config
from ..errors import ConfigError
from .estimators import PRIOR_ESTIMATORS


@dataclass(frozen=True)
class LocalizationSettings(Config):
    """How putative correspondences become a pose; every option uses descriptors only.

    ``k``: candidates per patch (the paper's 5). ``vote_k``: the ``vote`` estimator's own K (None:
    ``k``): voting takes every candidate and scores each pose with every descriptor rank, so it can
    use more candidates than RANSAC, whose budget falls with every wrong one (:meth:`k_for`).
    ``vote_refine_tilt``: the vote's refinement also corrects each pose's tilt within the IMU's
    stated accuracy (off: the up direction as measured); ``vote_tilt_hypotheses`` (with it): the
    votes are also cast for that many up directions around the measured one (0: only it).
    ``vote_coarse_factor``: the vote's refinement starts from the candidates within that many times
    its pixel threshold of a peak's pose (None: the estimator's, 6). ``vote_peaks``: how many of the
    vote's peaks are verified (None: the estimator's, 50).
    ``sampler``: ``"prosac"`` tries the candidates with the smallest descriptor distance first
    (MAGSAC only; EPnP samples uniformly).
    ``ratio``: Lowe's ratio test on the patch's first two candidate distances (None: off).
    ``mutual_k``: keep a candidate only when the patch is among the volume's ``mutual_k`` nearest
    patches (None: off). ``reproj_px``: the RANSAC inlier threshold; None keeps the estimator's
    (the paper's 8 px), ``"scaled"`` uses 8 px times fx / 400 (the paper's threshold at this
    camera's resolution). The filters apply to the no-ground-truth protocols (honest, random,
    sift_map); the oracle protocols take every pair they are given.
    """

    k: int = 5
    vote_k: int | None = None
    sampler: str = "uniform"
    ratio: float | None = None
    mutual_k: int | None = None
    reproj_px: float | str | None = None
    iterations: int | None = None
    min_inliers: int | None = None
    vote_refine_tilt: bool = False
    vote_tilt_hypotheses: int = 0
    vote_coarse_factor: float | None = None
    vote_peaks: int | None = None

    def k_for(self, estimator: str) -> int:
        """The candidates per patch that ``estimator`` takes (``vote_k`` for the prior estimators)."""
        if estimator in PRIOR_ESTIMATORS and self.vote_k is not None:
            return int(self.vote_k)
        return int(self.k)

    def max_k(self, estimators) -> int:
        """The most candidates per patch any of ``estimators`` takes (what retrieval must return)."""
        return max((self.k_for(e) for e in estimators), default=int(self.k))

    def reproj_for(self, K: np.ndarray) -> float | None:
        if self.reproj_px == "scaled":
            return 8.0 * float(np.asarray(K)[0, 0]) / 400.0
        return None if self.reproj_px is None else float(self.reproj_px)

    def estimator_options(self, estimator: str, K: np.ndarray) -> dict:
        opts = {"reproj_px": self.reproj_for(K), "iterations": self.iterations,
                "min_inliers": self.min_inliers}
        if estimator in PRIOR_ESTIMATORS:       # its own 3 px default; no RANSAC iterations
            opts = {"reproj_px": None if self.reproj_px is None else opts["reproj_px"],
                    "min_inliers": self.min_inliers, "refine_tilt": bool(self.vote_refine_tilt),
                    "tilt_hypotheses": int(self.vote_tilt_hypotheses),
                    "coarse_factor": None if self.vote_coarse_factor is None else float(self.vote_coarse_factor),
                    "peaks": None if self.vote_peaks is None else int(self.vote_peaks)}
        if estimator == "magsac":
            opts["sampler"] = self.sampler
        return {k: v for k, v in opts.items() if v is not None}

    def validate(self):
        if self.k < 1 or (self.vote_k is not None and self.vote_k < 1) \
                or self.sampler not in ("uniform", "prosac"):
            raise ConfigError(f"bad localisation settings {self}: need k >= 1, vote_k None or >= 1, "
                              "sampler uniform/prosac")
        if self.vote_coarse_factor is not None and not (1.0 <= self.vote_coarse_factor <= 64.0):
            raise ConfigError(f"bad localisation settings {self}: vote_coarse_factor in [1, 64] or None")
        if (self.ratio is not None and not 0.0 < self.ratio <= 1.0) \
                or (self.mutual_k is not None and self.mutual_k < 1):
            raise ConfigError(f"bad localisation settings {self}: ratio in (0, 1] or None, "
                              "mutual_k >= 1 or None")
        if self.vote_peaks is not None and self.vote_peaks < 1:
            raise ConfigError(f"bad localisation settings {self}: vote_peaks >= 1 or None")
        if self.vote_tilt_hypotheses < 0 or (self.vote_tilt_hypotheses and not self.vote_refine_tilt):
            raise ConfigError(f"bad localisation settings {self}: vote_tilt_hypotheses >= 0, and "
                              "more than 0 needs vote_refine_tilt")


configs.register("localization", "paper", LocalizationSettings(),
                 "the authors': top-5, every candidate, uniform sampling, 8 px")
configs.register("localization", "kit", LocalizationSettings(k=5, vote_k=15, sampler="prosac"),
                 "the kit's default, chosen on the validation slice (notebook 06): PROSAC ordering, "
                 "top-15 for the vote")
#: The settings an evaluation uses when none are named.
DEFAULT_SETTINGS = "kit"


def get_settings(settings: str | LocalizationSettings | Mapping | None = None, **overrides) -> LocalizationSettings:
    """A :class:`LocalizationSettings` from a registered name (``mmn.configs.names("localization")``),
    a dict, or as given; None fields of ``overrides`` are ignored. A ``k`` override without a
    ``vote_k`` one sets every estimator's K (it clears ``vote_k``): ``--k 10`` means top-10 for all.
    Likewise ``vote_refine_tilt=False`` without a ``vote_tilt_hypotheses`` clears the hypotheses
    (``--no-vote-refine-tilt`` means the up direction as measured).

    Example:
        >>> get_settings("kit", k=10).k_for("vote")
        10
        >>> tilted = get_settings("kit", vote_refine_tilt=True, vote_tilt_hypotheses=4)
        >>> get_settings(tilted, vote_refine_tilt=False).vote_tilt_hypotheses
        0
    """
    if settings is None:
        settings = DEFAULT_SETTINGS
    if isinstance(settings, str):
        settings = configs.get("localization", settings)
    elif isinstance(settings, Mapping):
        settings = LocalizationSettings.from_dict(settings)
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if "k" in overrides and "vote_k" not in overrides:
        overrides["vote_k"] = None
    if overrides.get("vote_refine_tilt") is False and "vote_tilt_hypotheses" not in overrides:
        overrides["vote_tilt_hypotheses"] = 0
    return settings.replace(**overrides) if overrides else settings
