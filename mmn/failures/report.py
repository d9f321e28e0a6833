"""The failure report: :func:`write_report` writes a Markdown report with its figures and the
analysis as JSON, replacing the report folder atomically.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import ConfigError
from ..localize import PAPER_GATE
from ..utils import write_json_atomic, write_text_atomic
from .tables import format_flag_table
from .analysis import FailureAnalysis
from .figures import plot_causes, plot_class_metrics, plot_query


def write_report(result: FailureAnalysis, out, examples: int = 2) -> Path:
    """Write the report folder ``out`` atomically: ``failures.md``, ``failures.json`` and the
    figures (``per_class.png``, ``per_class_2d.png``, ``causes.png``, ``examples/<cause>_<n>.png``)
    are written into a temporary folder beside it, which then replaces ``out`` (a previous report
    there is replaced whole; a non-empty folder without ``failures.md`` is refused). Returns the
    Markdown path."""
    import shutil
    import tempfile

    out = Path(out)
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / "failures.md").exists())):
        raise ConfigError("refusing to replace a folder that is not a failure report "
                          "(no failures.md); choose another --out", out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        _write_report_files(result, tmp, examples)
        os.chmod(tmp, 0o755)
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
            os.replace(out, old / "report")
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out / "failures.md"


def _write_report_files(result: FailureAnalysis, out: Path, examples: int) -> None:
    import matplotlib.pyplot as plt

    (out / "examples").mkdir(parents=True, exist_ok=True)

    def save(fig, name):
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        return name

    figs = {"per_class": save(plot_class_metrics(result, "3d"), "per_class.png"),
            "per_class_2d": save(plot_class_metrics(result, "2d"), "per_class_2d.png"),
            "causes": save(plot_causes(result), "causes.png")}
    ex_files = []
    for cause in list(result.causes) + ["success"]:
        for j, f in enumerate(result.examples(cause, examples)):
            name = f"examples/{cause}_{j}.png"
            ex_files.append((cause, f, save(plot_query(result, f.index), name)))
    write_json_atomic(out / "failures.json", result.to_dict())
    s = result.summary
    c = result.config
    md = [f"# Failure analysis ({c['protocol']} protocol)", "",
          f"Dataset `{c['dataset']}`, traversal `{c['traversal']}`, every {c['frame_stride']}th frame "
          f"({len(result.frames)} frames), checkpoint `{c['checkpoint']}`, top-{c['k']}, estimator "
          f"`{c['estimator']}`. Success at {PAPER_GATE[0]:g} m / {PAPER_GATE[1]:g} deg: "
          f"{s['successes']} of {s['frames']} frames"
          + (f" ({100 * s['success_rate']:.1f} %)" if s["success_rate"] is not None else "")
          + (f", of which {s['chance_passes']} chance passes (fewer than {c['rules']['min_explaining']} "
             f"near-correct pairs among the pose's evidence)."
             if s.get("chance_passes") is not None else "."), "",
          "## Per class of the 3D keypoint", "", result.table("3d"), f"![per class]({figs['per_class']})", "",
          "## Per class of the SIFT keypoint's pixel", "", result.table("2d"),
          f"![per class 2d]({figs['per_class_2d']})", "",
          "## Failed frames by cause", "",
          "Rules (first that applies; thresholds: " + ", ".join(f"{k_}={v}" for k_, v in c["rules"].items())
          + (f"; RANSAC's budget needs a correct share >= {100 * c['min_inlier_ratio']:.1f} %):"
             if c["min_inlier_ratio"] else "; the vote estimator has no sampling budget):"), "",
          result.cause_table(), "", "Each condition among failed and successful frames:", "",
          format_flag_table(result), f"![causes]({figs['causes']})", "", "## Examples", ""]
    for cause, f, name in ex_files:
        md += [f"### {cause}: `{f.image_id}`", "", "```", f.describe(), "```", f"![{cause}]({name})", ""]
    md += [f"Descriptors {result.timings.get('descriptors_s', 0):.1f} s "
           f"({'cache' if c.get('descriptors_from_cache') else 'computed'}), analysis "
           f"{result.timings.get('analysis_s', 0):.1f} s."]
    write_text_atomic(out / "failures.md", "\n".join(md) + "\n")
