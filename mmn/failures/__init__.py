"""Failure analysis: where and why 2D-3D localisation fails (the paper's Sec. V-D and Fig. 9).

The paper names two failure cases: (1) scenes with many trees -- ISS fires on irregular crowns but
the SIFT patches there are not discriminative, so the matches are wrong; (2) scenes dominated by
flat walls -- texture gives many patches but smooth walls give few 3D keypoints. This stage measures
both on the synthetic world, whose ground truth knows the class of every pixel and map point, the
true poses and what is visible (notebook 07, ``python -m mmn failures``). The parts:

* :mod:`~mmn.failures.rules` class groups, causes, flags and the thresholds of the cause rules.
* :mod:`~mmn.failures.tables` Markdown tables per class, per cause and of the flags.
* :mod:`~mmn.failures.analysis` per-frame analysis, its aggregation and :func:`analyze`.
* :mod:`~mmn.failures.figures` per-class and per-cause figures, the Fig. 9 view, the browser.
* :mod:`~mmn.failures.report` the Markdown report with figures (:func:`write_report`).
* :mod:`~mmn.failures.cli` the command line (:func:`main`; ``python -m mmn.failures``).
"""

from ..errors import ConfigError
from .rules import (CAUSES, CauseRules, DEFAULT_ESTIMATOR, DEFAULT_FRAME_STRIDE, DEFAULT_K, FLAGS,
                    GROUP_COLORS, group_index, GROUP_NAMES, min_inlier_ratio, VOTE_MISSES)
from .tables import format_cause_table, format_class_table, format_flag_table
from .analysis import (analyze, analyze_frame, cause_counts, class_metrics, default_checkpoint,
                       FailureAnalysis, flag_prevalence, frame_inputs, FrameAnalysis, FrameInputs,
                       project_true, split_vote_failure)
from .figures import browse, plot_causes, plot_class_metrics, plot_query
from .report import write_report
from .cli import main

__all__ = [
    # rules
    "DEFAULT_FRAME_STRIDE", "DEFAULT_K", "DEFAULT_ESTIMATOR", "GROUP_NAMES", "GROUP_COLORS",
    "CAUSES", "VOTE_MISSES", "split_vote_failure", "FLAGS", "group_index", "CauseRules", "min_inlier_ratio",
    # tables
    "format_class_table", "format_cause_table", "format_flag_table",
    # analysis
    "FrameInputs", "project_true", "frame_inputs", "FrameAnalysis", "analyze_frame",
    "class_metrics", "cause_counts", "flag_prevalence", "FailureAnalysis", "default_checkpoint",
    "analyze",
    # figures
    "plot_class_metrics", "plot_causes", "plot_query", "browse",
    # report, cli
    "write_report", "main",
    # caught through this package by the tests (the old module imported it)
    "ConfigError",
]
