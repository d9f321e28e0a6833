"""Markdown tables of a failure analysis: per class (:func:`format_class_table`), per cause
(:func:`format_cause_table`) and the flags among failed and successful frames
(:func:`format_flag_table`).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from ..localize import PAPER_GATE
from .rules import CAUSES, VOTE_MISSES


def _fmt(v, fmt: str) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    if fmt == "%":
        return f"{100 * v:.2f} %" if 0 < abs(v) < 0.01 else f"{100 * v:.1f} %"
    return format(v, fmt)


def format_class_table(per_class: Mapping[str, dict], by: str = "3d") -> str:
    """Markdown table of :func:`mmn.failures.analysis.class_metrics`."""
    cols = [("candidates", "Candidates", "d"), ("candidate_share", "Share of candidates", "%"),
            ("precision", "Precision", "%"), ("chance_precision", "Chance precision", "%"),
            ("recall_at_k", "Recall@K (GT pairs)", "%"),
            ("inlier_share", "Share of inliers", "%"), ("inlier_rate", "Inlier rate", "%"),
            ("inlier_share_success", "Share of inliers (successes)", "%")]
    if by == "3d":
        cols.insert(0, ("visible_share", "Share of visible 3D kp", "%"))
    what = "3D keypoint" if by == "3d" else "SIFT keypoint (pixel)"
    lines = [f"| Class of the {what} | " + " | ".join(c[1] for c in cols) + " |",
             "|---|" + "---:|" * len(cols)]
    for name, row in per_class.items():
        label = f"**{name}**" if name == "all" else name
        lines.append(f"| {label} | " + " | ".join(_fmt(row.get(c[0]), c[2]) for c in cols) + " |")
    return "\n".join(lines) + "\n"


def format_cause_table(result) -> str:
    """Markdown table of a :class:`~mmn.failures.analysis.FailureAnalysis`: failed frames per cause,
    its rule and an example frame."""
    counts = result.causes
    failed = max(sum(counts.values()), 1)
    lines = ["| Cause | Failed frames | Share of failures | Rule | Example |", "|---|---:|---:|---|---|"]
    split = result.vote_misses
    for cause, n in counts.items():
        ex = result.examples(cause, 1)
        lines.append(f"| {cause} | {n} | {100 * n / failed:.1f} % | {CAUSES.get(cause, 'no ground truth')} | "
                     f"{ex[0].image_id + ' [' + str(ex[0].index) + ']' if ex else '–'} |")
        if cause == "estimator_failure" and split:
            for kind, m in split.items():
                ex = [f for f in result.failed if f.vote_miss == kind][:1]
                lines.append(f"| &nbsp;&nbsp;of which the vote's {kind} | {m} | {100 * m / failed:.1f} % | "
                             f"{VOTE_MISSES[kind]} | "
                             f"{ex[0].image_id + ' [' + str(ex[0].index) + ']' if ex else '–'} |")
    n_ok = sum(f.success for f in result.frames)
    lines.append(f"| *(localised within {PAPER_GATE[0]:g} m / {PAPER_GATE[1]:g} deg)* | {n_ok} | – | – | "
                 f"{result.examples('success', 1)[0].image_id if n_ok else '–'} |")
    return "\n".join(lines) + "\n"


def format_flag_table(result) -> str:
    """Markdown table of :func:`~mmn.failures.analysis.flag_prevalence` of a failure analysis."""
    lines = ["| Flag | Among failed frames | Among successful frames |", "|---|---:|---:|"]
    for flag, row in result.flags.items():
        lines.append(f"| {flag} | {_fmt(row['failed'], '%')} of {row['failed_frames']} | "
                     f"{_fmt(row['successful'], '%')} of {row['successful_frames']} |")
    return "\n".join(lines) + "\n"
