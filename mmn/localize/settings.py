"""The localisation settings that use no ground truth: :class:`LocalizationSettings` (K, PROSAC
ordering, Lowe's ratio test, mutual nearest neighbours, the inlier threshold), registered as the
``localization`` configurations of :mod:`mmn.configs`; :func:`get_settings`.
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

    ``k``: candidates per patch (the paper's 5). ``sampler``: ``"prosac"`` tries the candidates
    with the smallest descriptor distance first (MAGSAC only; EPnP samples uniformly).
    ``ratio``: Lowe's ratio test on the patch's first two candidate distances (None: off).
    ``mutual_k``: keep a candidate only when the patch is among the volume's ``mutual_k`` nearest
    patches (None: off). ``reproj_px``: the RANSAC inlier threshold; None keeps the estimator's
    (the paper's 8 px), ``"scaled"`` uses 8 px times fx / 400 (the paper's threshold at this
    camera's resolution). The filters apply to the no-ground-truth protocols (honest, random,
    sift_map); the oracle protocols take every pair they are given.
    """

    k: int = 5
    sampler: str = "uniform"
    ratio: float | None = None
    mutual_k: int | None = None
    reproj_px: float | str | None = None
    iterations: int | None = None
    min_inliers: int | None = None

    def reproj_for(self, K: np.ndarray) -> float | None:
        if self.reproj_px == "scaled":
            return 8.0 * float(np.asarray(K)[0, 0]) / 400.0
        return None if self.reproj_px is None else float(self.reproj_px)

    def estimator_options(self, estimator: str, K: np.ndarray) -> dict:
        opts = {"reproj_px": self.reproj_for(K), "iterations": self.iterations,
                "min_inliers": self.min_inliers}
        if estimator in PRIOR_ESTIMATORS:       # its own 3 px default; no RANSAC iterations
            opts = {"reproj_px": None if self.reproj_px is None else opts["reproj_px"],
                    "min_inliers": self.min_inliers}
        if estimator == "magsac":
            opts["sampler"] = self.sampler
        return {k: v for k, v in opts.items() if v is not None}

    def validate(self):
        if self.k < 1 or self.sampler not in ("uniform", "prosac"):
            raise ConfigError(f"bad localisation settings {self}: need k >= 1, sampler uniform/prosac")


configs.register("localization", "paper", LocalizationSettings(),
                 "the authors': top-5, every candidate, uniform sampling, 8 px")
configs.register("localization", "kit", LocalizationSettings(k=5, sampler="prosac"),
                 "the kit's default, chosen on the validation slice (notebook 06): PROSAC ordering")
#: The settings an evaluation uses when none are named.
DEFAULT_SETTINGS = "kit"


def get_settings(settings: str | LocalizationSettings | Mapping | None = None, **overrides) -> LocalizationSettings:
    """A :class:`LocalizationSettings` from a registered name (``mmn.configs.names("localization")``),
    a dict, or as given; None fields of ``overrides`` are ignored."""
    if settings is None:
        settings = DEFAULT_SETTINGS
    if isinstance(settings, str):
        settings = configs.get("localization", settings)
    elif isinstance(settings, Mapping):
        settings = LocalizationSettings.from_dict(settings)
    overrides = {k: v for k, v in overrides.items() if v is not None}
    return settings.replace(**overrides) if overrides else settings
