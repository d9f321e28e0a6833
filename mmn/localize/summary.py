"""Frame records into the paper's metrics: :func:`summarize`, :func:`group_records`,
:func:`success_curve` and :func:`plot_success_curves` (its Fig. 8 curves), :func:`format_table`
(a Table I-style table).
"""

from __future__ import annotations

from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..errors import ConfigError
from .accuracy import AUTHORS_EULER_GATE_RAD, GATES, PAPER_GATE, within_gate
from .estimators import MIN_CORRESPONDENCES
from .protocols import ESTIMATOR_LINESTYLES, FrameRecord, ORACLE_PROTOCOLS, PROTOCOL_COLORS


def _records(records: Iterable) -> list[FrameRecord]:
    return [r if isinstance(r, FrameRecord) else FrameRecord.from_dict(r) for r in records]


def _errors(recs: list[FrameRecord], attr: str) -> np.ndarray:
    """Per-frame errors with inf where no pose (failed, skipped, rejected, or no ground truth)."""
    v = np.array([np.inf if (r.status != "localised" or getattr(r, attr) is None)
                  else getattr(r, attr) for r in recs], np.float64)
    return v


def summarize(records: Iterable, gates: Sequence[tuple[float, float]] = GATES) -> dict[str, Any]:
    """Metrics of a set of frame records (one protocol and estimator), JSON-serialisable.

    Rates are over *all* frames (skipped and failed frames count as not localised), so protocols
    evaluated on the same frames compare directly; ``success_rate_evaluated`` excludes skipped
    frames (the paper's denominator is not documented). ``median_*`` are over frames with a pose
    (``localised``); ``mean_*_success``/``median_*_success`` over successful frames at the paper's
    gate, as the paper averages. ``*_authors`` use the authors' Euler-norm gate (10 m, 0.8 rad):
    ``success_rate_authors`` over all frames, ``success_rate_authors_evaluated`` over the evaluated
    ones, the means (translation, Euler-norm rotation) over its successes.
    ``frames_with_4_correct(_rate)``: frames whose candidates hold at least 4 ground-truth-correct
    matches -- the most that any outlier filter or RANSAC could localise from these candidates
    (a diagnostic; the protocol itself never looks at ground truth).

    ``prior`` records (each with the ``gate_shares`` of many draws from the priors) report the
    expected success over those draws: ``success_rate`` and the gates' rates are the mean shares,
    ``successes`` the expected count (rounded), ``expected_over_draws`` True; the averages over
    successes are None (one draw per frame cannot give them).
    """
    recs = _records(records)
    n = len(recs)
    t = _errors(recs, "t_m")
    r = _errors(recs, "r_deg")
    e = _errors(recs, "r_euler_rad")
    status = np.array([x.status for x in recs])
    localised = status == "localised"
    skipped = int((status == "skipped").sum())
    evaluated = n - skipped
    ok = within_gate(t, r, PAPER_GATE) if n else np.zeros(0, bool)
    ok_authors = (t <= PAPER_GATE[0]) & (e <= AUTHORS_EULER_GATE_RAD)
    inl = np.array([x.num_inliers for x in recs], np.float64)
    times = np.array([x.time_s for x in recs if x.status != "skipped"], np.float64)
    fails: dict[str, int] = {}
    for x in recs:
        if x.status == "failed":
            fails[x.failure or "unknown"] = fails.get(x.failure or "unknown", 0) + 1
    corr_ratio = [x.num_correct / x.num_correspondences for x in recs
                  if x.num_correct is not None and x.num_correspondences > 0]
    # A ceiling for any outlier filter: PnP needs at least 4 correct matches among the candidates.
    reachable = [x.num_correct >= MIN_CORRESPONDENCES for x in recs if x.num_correct is not None]
    out: dict[str, Any] = {
        "protocol": _common(recs, "protocol"),
        "estimator": _common(recs, "estimator"),
        "frames": n,
        "evaluated": evaluated,
        "skipped": skipped,
        "failed": int((status == "failed").sum()),
        "localised": int(localised.sum()),
        "failures": fails,
        "successes": int(ok.sum()),
        "success_rate": _rate(ok.sum(), n),
        "success_rate_evaluated": _rate(ok.sum(), evaluated),
        "success_rate_authors": _rate(ok_authors.sum(), n),
        "successes_authors": int(ok_authors.sum()),
        "success_rate_authors_evaluated": _rate(ok_authors.sum(), evaluated),
        "mean_t_m_success_authors": _stat(np.mean, t[ok_authors]),
        "mean_r_euler_deg_success_authors": _stat(np.mean, np.degrees(e[ok_authors])),
        "gates": [{"t_m": g[0], "r_deg": g[1], "successes": int(within_gate(t, r, g).sum()),
                   "success_rate": _rate(within_gate(t, r, g).sum(), n)} for g in gates],
        **{gate_key(g): _rate(within_gate(t, r, g).sum(), n) for g in gates[1:]},
        "median_t_m": _stat(np.median, t[localised & np.isfinite(t)]),
        "median_r_deg": _stat(np.median, r[localised & np.isfinite(r)]),
        "median_t_m_success": _stat(np.median, t[ok]),
        "median_r_deg_success": _stat(np.median, r[ok]),
        "mean_t_m_success": _stat(np.mean, t[ok]),
        "mean_r_deg_success": _stat(np.mean, r[ok]),
        "mean_r_euler_deg_success": _stat(np.mean, np.degrees(e[ok])),
        "mean_inliers": _stat(np.mean, inl[localised]),
        "mean_inliers_success": _stat(np.mean, inl[ok]),
        "mean_correspondences": _stat(np.mean, np.array([x.num_correspondences for x in recs], float)),
        "mean_correct_ratio": _stat(np.mean, np.array(corr_ratio, float)),
        "frames_with_4_correct": int(sum(reachable)) if reachable else None,
        "frames_with_4_correct_rate": _rate(sum(reachable), n) if reachable else None,
        "mean_time_s": _stat(np.mean, times),
        "median_time_s": _stat(np.median, times),
    }
    shares = [x.gate_shares for x in recs]
    if n and all(s is not None and len(s) == len(GATES) for s in shares) and tuple(gates) == tuple(GATES):
        mean = np.mean(np.array(shares, np.float64), axis=0)
        out.update(expected_over_draws=True, successes=int(round(float(mean[0]) * n)),
                   success_rate=float(mean[0]), success_rate_evaluated=float(mean[0]),
                   success_rate_authors=None, successes_authors=None, success_rate_authors_evaluated=None,
                   mean_t_m_success_authors=None, mean_r_euler_deg_success_authors=None,
                   mean_t_m_success=None, mean_r_deg_success=None,
                   median_t_m_success=None, median_r_deg_success=None, mean_r_euler_deg_success=None,
                   mean_inliers_success=None,
                   gates=[{"t_m": g[0], "r_deg": g[1], "successes": int(round(float(m) * n)),
                           "success_rate": float(m)} for g, m in zip(GATES, mean)],
                   **{gate_key(g): float(m) for g, m in zip(GATES[1:], mean[1:])})
    return out


def gate_key(gate: tuple[float, float]) -> str:
    """The summary key of a gate's success rate: ``success_rate_5m_10deg`` for (5 m, 10 deg)."""
    return f"success_rate_{gate[0]:g}m_{gate[1]:g}deg"


def _common(recs, attr):
    vals = sorted({getattr(r, attr) for r in recs})
    return vals[0] if len(vals) == 1 else (vals or None)


def _rate(k, n) -> float | None:
    return float(k) / n if n else None


def _stat(fn, a: np.ndarray) -> float | None:
    a = np.asarray(a, np.float64)
    v = float(fn(a)) if a.size else None
    return v if v is not None and np.isfinite(v) else None


def group_records(records: Iterable, by: Sequence[str] = ("protocol",)) -> dict[tuple, list]:
    """Group records by record fields or ``frame`` metadata keys (e.g. ``("traversal", "protocol")``)."""
    groups: dict[tuple, list] = {}
    for rec in _records(records):
        key = tuple(getattr(rec, b) if b in FrameRecord.__dataclass_fields__ else rec.frame.get(b)
                    for b in by)
        groups.setdefault(key, []).append(rec)
    return groups


def success_curve(records: Iterable, thresholds: np.ndarray, kind: str = "t",
                  r_gate_deg: float | None = None, t_gate_m: float | None = None) -> np.ndarray:
    """Share of all frames localised within each threshold (the paper's Fig. 8).

    ``kind="t"``: translation thresholds (m), optionally also requiring ``r_deg <= r_gate_deg``;
    ``kind="r"``: rotation thresholds (degrees), optionally requiring ``t_m <= t_gate_m``.
    Frames without a pose count as never localised.
    """
    recs = _records(records)
    if not recs:
        return np.full(len(np.atleast_1d(thresholds)), np.nan)
    t, r = _errors(recs, "t_m"), _errors(recs, "r_deg")
    thr = np.asarray(thresholds, np.float64)
    if kind == "t":
        err, keep = t, (r <= r_gate_deg) if r_gate_deg is not None else np.ones(len(t), bool)
    elif kind == "r":
        err, keep = r, (t <= t_gate_m) if t_gate_m is not None else np.ones(len(r), bool)
    else:
        raise ConfigError(f"kind must be 't' or 'r', got {kind!r}")
    return ((err[None, :] <= thr[:, None]) & keep[None, :]).mean(1)


def plot_success_curves(records_by_label: Mapping[str, Iterable], t_max_m: float = 20.0,
                        r_max_deg: float = 45.0, axes=None, title: str | None = None):
    """Cumulative success ratio over translation and rotation thresholds, one line per label.

    Returns the matplotlib figure. The translation panel also requires rotation <= 45 deg and the
    rotation panel translation <= 10 m (the paper's gate), as its Fig. 8 counts localised frames.
    A line of one protocol takes its colour (:data:`PROTOCOL_COLORS`) and of one estimator its line
    style (:data:`ESTIMATOR_LINESTYLES`), so every figure draws a protocol alike.
    """
    import matplotlib.pyplot as plt

    if axes is None:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    else:
        fig = axes[0].figure
    t_thr = np.linspace(0, t_max_m, 201)
    r_thr = np.linspace(0, r_max_deg, 181)
    for label, recs in records_by_label.items():
        recs = _records(recs)
        style = {}
        if recs and len({r.protocol for r in recs}) == 1:        # the protocol's colour, everywhere
            style["color"] = PROTOCOL_COLORS.get(recs[0].protocol)
        if recs and len({r.estimator for r in recs}) == 1:
            style["ls"] = ESTIMATOR_LINESTYLES.get(recs[0].estimator, "-")
        axes[0].plot(t_thr, success_curve(recs, t_thr, "t", r_gate_deg=PAPER_GATE[1]), label=label, **style)
        axes[1].plot(r_thr, success_curve(recs, r_thr, "r", t_gate_m=PAPER_GATE[0]), label=label, **style)
    axes[0].set(xlabel="translation error threshold (m)", ylabel="ratio of localised frames",
                ylim=(0, 1), xlim=(0, t_max_m))
    axes[1].set(xlabel="rotation error threshold (deg)", ylim=(0, 1), xlim=(0, r_max_deg))
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[1].legend(loc="lower right", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


TABLE_COLUMNS = (("frames", "Frames", "d"), ("skipped", "Skipped", "d"),
                 ("successes", "Successes", "d"), ("success_rate", "10 m, 45°", "%"),
                 ("success_rate_5m_10deg", "5 m, 10°", "%"), ("success_rate_2m_5deg", "2 m, 5°", "%"),
                 ("success_rate_evaluated", "10 m, 45° of evaluated", "%"),
                 ("mean_t_m_success", "Avg T err (m)", ".2f"),
                 ("mean_r_deg_success", "Avg R err (deg)", ".2f"),
                 ("median_t_m", "Median T (m)", ".2f"), ("median_r_deg", "Median R (deg)", ".2f"),
                 ("mean_time_s", "Time/frame (s)", ".3f"))


def format_table(summaries: Mapping[Any, Mapping[str, Any]], markdown: bool = True,
                 columns: Sequence[tuple[str, str, str]] = TABLE_COLUMNS) -> str:
    """A Table I-style table: one row per summary (key: a label or a tuple such as
    ``(traversal, protocol)``), columns from :func:`summarize`. Success rates are over all frames at
    three gates, then over the evaluated frames (the paper protocol skips frames); averages are
    over successes at (10 m, 45 deg), as in the paper; medians over every frame with a pose.
    Oracle protocols are marked with '*', the priors-only floor (an expectation) with '~'."""
    header = ["", *[c[1] for c in columns]]
    rows = []
    for key, s in summaries.items():
        label = " / ".join(str(k) for k in key) if isinstance(key, tuple) else str(key)
        if s.get("protocol") in ORACLE_PROTOCOLS:
            label += " *"
        if s.get("expected_over_draws"):
            label += " ~"
        cells = [label]
        for name, _, fmt in columns:
            v = s.get(name)
            if v is None:
                cells.append("–")
            elif fmt == "%":
                cells.append(f"{100 * v:.1f} %")
            else:
                cells.append(format(v, fmt))
        rows.append(cells)
    note = ("* uses ground truth to choose correspondences (oracle). ~ the priors alone: the expected "
            "success of a pose drawn from what the estimator is told, no descriptor.")
    if markdown:
        rule = "|" + "|".join(["---"] + ["---:"] * len(columns)) + "|"
        lines = ["| " + " | ".join(header) + " |", rule]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines) + f"\n\n{note}\n"
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    fmt_row = lambda r: "  ".join(c.ljust(w) if i == 0 else c.rjust(w)  # noqa: E731
                                  for i, (c, w) in enumerate(zip(r, widths)))
    return "\n".join([fmt_row(header), fmt_row(["-" * w for w in widths]), *map(fmt_row, rows), note])
