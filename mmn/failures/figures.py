"""Figures of a failure analysis: :func:`plot_class_metrics`, :func:`plot_causes`, :func:`plot_query`
(the paper's Fig. 9: estimated and true camera over the submap, seen from above, beside the image
with its correspondences) and :func:`browse`, an ipywidgets browser over the analysed frames (falls
back to a static view without ipywidgets).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from .. import classes
from ..errors import MMNWarning
from ..sources import open_source
from .rules import GROUP_COLORS
from .tables import _fmt
from .analysis import class_metrics, FailureAnalysis


def plot_class_metrics(result_or_frames, by: str = "3d", axes=None, title: str | None = None):
    """Per class: match precision beside chance (left); recall@K of the ground-truth pairs
    (middle); share of the visible 3D keypoints, of the candidates and of the RANSAC inliers
    (right) -- a class over-represented among candidates but under-represented among inliers is
    one whose matches are wrong. Returns the figure."""
    import matplotlib.pyplot as plt
    from matplotlib.ticker import PercentFormatter

    frames = result_or_frames.frames if isinstance(result_or_frames, FailureAnalysis) else result_or_frames
    pc = class_metrics(frames, by)
    names = [n for n in pc if n != "all"]
    if axes is None:
        fig, axes = plt.subplots(1, 3, figsize=(15, 3.8), gridspec_kw={"width_ratios": [1, 0.8, 1.2]})
    else:
        fig = axes[0].figure
    x = np.arange(len(names))
    val = lambda key: np.array([np.nan if pc[n].get(key) is None else pc[n][key] for n in names])  # noqa: E731
    colours = [GROUP_COLORS[n] for n in names]
    ax = axes[0]
    ax.bar(x - 0.2, val("precision"), 0.4, color=colours, label="precision")
    ax.bar(x + 0.2, val("chance_precision"), 0.4, color=colours, alpha=0.35, hatch="//",
           label="chance (random descriptors)")
    allp = pc["all"]["precision"]
    if allp is not None:
        ax.axhline(allp, color="k", lw=0.8, ls="--", label=f"precision, all classes ({_fmt(allp, '%')})")
    for xi, n in zip(x, names):
        ax.text(xi - 0.2, 0, f"{pc[n]['candidates']}", ha="center", va="bottom", fontsize=7, rotation=90)
    ax.set_xticks(x, names)
    ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    ax.set_ylabel("correct share of the candidates")
    ax.set_title(f"match precision per class of the {'3D' if by == '3d' else 'SIFT'} keypoint\n"
                 "(top-K candidates, honest protocol; bar label: candidates)", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    ax = axes[1]
    ax.bar(x, val("recall_at_k"), 0.6, color=colours)
    for xi, n in zip(x, names):
        ax.text(xi, 0, f"{pc[n]['gt_pairs']}", ha="center", va="bottom", fontsize=7, rotation=90)
    ax.set_xticks(x, names)
    ax.set_ylim(0, 1)
    ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    ax.set_title("recall@K of the ground-truth pairs\n(bar label: pairs)", fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    ax = axes[2]
    series = [("candidate_share", "candidates"), ("inlier_share", "RANSAC inliers (all poses)"),
              ("inlier_share_success", "inliers of successful frames")]
    if by == "3d":
        series.insert(0, ("visible_share", "visible 3D keypoints"))
    w = 0.8 / len(series)
    for j, (key, label) in enumerate(series):
        ax.bar(x - 0.4 + w * (j + 0.5), val(key), w, label=label,
               color=plt.cm.Greys(0.3 + 0.6 * j / max(len(series) - 1, 1)))
    ax.set_xticks(x, names)
    ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    ax.set_ylabel("share of all classes")
    ax.set_title("where candidates and inliers come from", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_causes(result: FailureAnalysis, axes=None):
    """Failed frames per cause (left) and each flag's prevalence among failed vs successful frames
    (right). Returns the figure."""
    import matplotlib.pyplot as plt

    if axes is None:
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.4), gridspec_kw={"width_ratios": [1.1, 1]})
    else:
        fig = axes[0].figure
    counts = result.causes
    names = list(counts)
    y = np.arange(len(names))
    axes[0].barh(y, [counts[c] for c in names], color="tab:red")
    for yi, c in zip(y, names):
        axes[0].text(counts[c], yi, f" {counts[c]}", va="center", fontsize=8)
    axes[0].set_yticks(y, names)
    axes[0].invert_yaxis()
    n_ok = sum(f.success for f in result.frames)
    axes[0].set_xlabel(f"failed frames (of {len(result.frames)}; {n_ok} localised)")
    axes[0].set_title("failed frames by cause (first rule that applies)", fontsize=9)
    fl = result.flags
    fnames = list(fl)
    y = np.arange(len(fnames))
    f_ = [np.nan if fl[f]["failed"] is None else fl[f]["failed"] for f in fnames]
    s_ = [np.nan if fl[f]["successful"] is None else fl[f]["successful"] for f in fnames]
    axes[1].barh(y - 0.2, f_, 0.4, color="tab:red", label="failed frames")
    axes[1].barh(y + 0.2, s_, 0.4, color="tab:green", label="successful frames")
    axes[1].set_yticks(y, fnames)
    axes[1].invert_yaxis()
    axes[1].set_xlim(0, 1)
    axes[1].set_xlabel("share of frames with the flag")
    axes[1].set_title("how common each condition is", fontsize=9)
    axes[1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return fig


def _birdseye_basis(sm) -> np.ndarray:
    """(2, 3) rows: the east and north directions (the INS's NED frame) in the submap frame, so
    that submap points ``p @ B.T`` are map coordinates seen from above (x east, y north)."""
    R = np.asarray(sm.origin, np.float64)[:3, :3] if sm is not None else np.eye(3)
    return np.stack([R[1], R[0]])


def _draw_camera(ax, T, B, K, image_size, color, label, length=8.0):
    c = B @ T[:3, 3]
    f = B @ T[:3, 0]
    f /= max(np.linalg.norm(f), 1e-9)
    half = math.atan(image_size[1] / 2 / K[0, 0])   # horizontal half field of view
    rot = lambda a: np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])  # noqa: E731
    l, r = c + length * rot(half) @ f, c + length * rot(-half) @ f
    ax.fill([c[0], l[0], r[0]], [c[1], l[1], r[1]], color=color, alpha=0.35, lw=0)
    ax.plot([l[0], c[0], r[0]], [l[1], c[1], r[1]], color=color, lw=1.5, label=label)
    ax.plot(*c, "o", color=color, ms=5, mec="k", mew=0.5)


def plot_query(result: FailureAnalysis, index: int, fig=None, max_map_points: int = 60_000):
    """A query like the paper's Fig. 9: the submap from above with the true (yellow) and estimated
    (red) cameras and lines to the RANSAC inliers (purple); the image with its correspondences
    (inliers green when correct, red when wrong; correct candidates RANSAC did not keep in blue;
    each inlier's line goes to the true projection of its 3D keypoint, so a wrong match shows as a
    long line); the true class map with the SIFT keypoints. Returns the figure."""
    import matplotlib.pyplot as plt

    f = result.frames[index]
    fi = result.frame_inputs(index)
    if fig is None:
        fig = plt.figure(figsize=(15, 5.2))
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.25, 1, 1]})
    sm = result.submap(f.run, f.submap)
    B = _birdseye_basis(sm)
    ax = axes[0]
    if sm is not None and len(sm.points):
        step = max(1, len(sm.points) // max_map_points)
        pts = sm.points[::step] @ B.T
        ax.scatter(pts[:, 0], pts[:, 1], s=1.0, c=classes.color_of(sm.labels[::step]), alpha=0.6,
                   rasterized=True, lw=0)
    if fi is not None and len(fi.points3d):
        p3 = fi.points3d @ B.T
        ax.scatter(p3[:, 0], p3[:, 1], s=3, c="k", alpha=0.35, lw=0, label="3D keypoints (database)")
        if fi.visible3d is not None and fi.visible3d.any():
            v = p3[fi.visible3d]
            ax.scatter(v[:, 0], v[:, 1], s=8, facecolors="none", edgecolors="gold", linewidths=0.6,
                       label=f"in view (truth, {len(v)})")
        K, size = fi.K, fi.image_size
    else:
        K, size = np.array([[400.0, 0, 512], [0, 400.0, 512], [0, 0, 1]]), (1024, 1024)
    T_true = np.asarray(fi.T_submap_camera) if fi is not None else None
    if f.T_est is not None and fi is not None and f.inlier.any():
        c = B @ f.T_est[:3, 3]
        ends = fi.points3d[f.volume_idx[f.inlier]] @ B.T
        ok = f.correct[f.inlier] if f.correct is not None else np.zeros(len(ends), bool)
        for e in ends:
            ax.plot([c[0], e[0]], [c[1], e[1]], color="purple", lw=0.5, alpha=0.5)
        ax.scatter(ends[:, 0], ends[:, 1], s=14, c=np.where(ok, "tab:green", "tab:red"), zorder=4,
                   edgecolors="k", linewidths=0.3)
    lo = hi = None
    if T_true is not None:  # keep the view on the submap even for a wildly wrong estimate
        c = B @ T_true[:3, 3]
        if sm is not None and len(sm.points):
            lo, hi = np.percentile(sm.points @ B.T, [1, 99], axis=0)
            lo, hi = np.minimum(lo, c - 10), np.maximum(hi, c + 10)
        else:
            lo, hi = c - 40, c + 40
        if f.T_est is not None:  # show the estimate too when it is near the submap
            e = B @ f.T_est[:3, 3]
            if np.all(e > lo - 30) and np.all(e < hi + 30):
                lo, hi = np.minimum(lo, e - 5), np.maximum(hi, e + 5)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    length = 8.0 if lo is None else max(8.0, 0.12 * float(np.max(hi - lo)))
    if T_true is not None:
        _draw_camera(ax, T_true, B, K, size, "gold", "true camera", length)
    if f.T_est is not None:
        _draw_camera(ax, f.T_est, B, K, size, "red", "estimated camera", length)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m, submap origin)")
    ax.set_ylabel("north (m)")
    ax.legend(fontsize=7, loc="upper right")
    r = f.record
    ax.set_title(f"submap {f.run[:10]}/{f.submap} from above\n" +
                 ("no pose" if r.t_m is None else f"estimate: {r.t_m:.1f} m, {r.r_deg:.1f} deg off"),
                 fontsize=9)

    # ---- the image with its correspondences
    ax = axes[1]
    image = None
    if result.world_path is not None:
        try:
            image = open_source(result.world_path).run(f.run).image(f.camera, f.timestamp)
        except Exception as e:  # noqa: BLE001 - a figure must not fail for a missing image
            warnings.warn(f"{f.image_id}: cannot read the image ({e})", MMNWarning, stacklevel=2)
    if image is not None:
        ax.imshow(image)
    elif fi is not None:
        ax.set_xlim(0, fi.image_size[1])
        ax.set_ylim(fi.image_size[0], 0)
    if fi is not None and len(fi.kp2d):
        ax.scatter(fi.kp2d[:, 0], fi.kp2d[:, 1], s=4, c="w", alpha=0.6, lw=0)
        if len(f.patch_idx):
            inl = f.inlier
            ok = f.correct if f.correct is not None else np.zeros(len(inl), bool)
            miss = ok & ~inl
            if miss.any():
                q = fi.kp2d[f.patch_idx[miss]]
                ax.scatter(q[:, 0], q[:, 1], s=30, facecolors="none", edgecolors="deepskyblue",
                           linewidths=1.0, label=f"correct, not inlier ({int(miss.sum())})")
            for sel, colour, lab in ((inl & ok, "lime", "inlier, correct"), (inl & ~ok, "red", "inlier, wrong")):
                if not sel.any():
                    continue
                q = fi.kp2d[f.patch_idx[sel]]
                if fi.uv3d_true is not None:
                    t = fi.uv3d_true[f.volume_idx[sel]]
                    for a, b in zip(q, t):
                        if np.isfinite(b).all():
                            ax.plot([a[0], b[0]], [a[1], b[1]], color=colour, lw=0.7, alpha=0.8)
                ax.scatter(q[:, 0], q[:, 1], s=18, c=colour, edgecolors="k", linewidths=0.3,
                           label=f"{lab} ({int(sel.sum())})", zorder=3)
        h, w = fi.image_size
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.legend(fontsize=6, loc="lower left", framealpha=0.7)
    ax.set_axis_off()
    ax.set_title(f"{f.camera} {f.timestamp}: {'SUCCESS' if f.success else 'FAILED'}"
                 f"{'' if f.success else ' (' + str(f.cause) + ')'}\n{f.num_candidates} candidates, "
                 f"{'?' if f.num_correct is None else f.num_correct} correct, {int(f.inlier.sum())} inliers",
                 fontsize=9)

    # ---- the true classes
    ax = axes[2]
    cmap = None
    if result.world_path is not None:
        try:
            truth = open_source(result.world_path).truth(f.run)
            cmap = None if truth is None else truth.image_class(f.camera, f.timestamp)
        except Exception:  # noqa: BLE001
            cmap = None
    if cmap is not None:
        ax.imshow(classes.color_of(cmap))
    if fi is not None and len(fi.kp2d) and fi.labels2d is not None:
        ax.scatter(fi.kp2d[:, 0], fi.kp2d[:, 1], s=6, c="w", edgecolors="k", linewidths=0.3)
    ax.set_axis_off()
    share = ", ".join(f"{g} {100 * s:.0f}%" for g, s in sorted((f.share_2d or {}).items(),
                                                                 key=lambda kv: -kv[1])[:3])
    ax.set_title(f"true classes; SIFT keypoints on:\n{share or '?'}", fontsize=9)
    fig.tight_layout()
    return fig


# =================================================================================== browser
def browse(result: FailureAnalysis, start: int = 0, show: bool = True):
    """An ipywidgets browser over the analysed frames: a cause filter, previous/next buttons, a
    slider and a dropdown redraw the Fig. 9-style view and print the frame's record. Returns the widget (None, after
    drawing frame ``start`` statically, when ipywidgets is missing). Works headless: building it
    renders the first frame into its output area."""
    import matplotlib.pyplot as plt

    if not result.frames:
        print("no frames were analysed")
        return None
    try:
        import ipywidgets as W
    except ImportError:
        warnings.warn("ipywidgets is not installed: showing one frame without the browser "
                      "('pip install ipywidgets')", MMNWarning, stacklevel=2)
        print(result.frames[start].describe())
        plot_query(result, start)
        if show:
            plt.show()
        return None

    cause_options = [("all frames", "all"), ("failed frames", "failed"), ("successful", "success")]
    cause_options += [(f"{c} ({n})", c) for c, n in result.causes.items() if n]

    def selection(key):
        if key == "all":
            return list(range(len(result.frames)))
        if key == "failed":
            return [f.index for f in result.frames if not f.success]
        if key == "success":
            return [f.index for f in result.frames if f.success]
        return [f.index for f in result.frames if f.cause == key]

    def label(i):
        f = result.frames[i]
        return f"{i}: {f.camera} {f.timestamp} — {'ok' if f.success else f.cause}"

    filt = W.Dropdown(options=cause_options, value="all", description="show")
    slider = W.IntSlider(min=0, max=len(result.frames) - 1, value=start, description="frame",
                         continuous_update=False)
    pick = W.Dropdown(options=[(label(i), i) for i in range(len(result.frames))], value=start,
                      description="query", layout=W.Layout(width="420px"))
    out = W.Output()
    state = {"busy": False}

    def draw(i):
        out.clear_output(wait=True)
        with out:
            print(result.frames[i].describe())
            fig = plot_query(result, i)
            if show:
                from IPython.display import display

                display(fig)
            plt.close(fig)

    def set_frames(key):
        idx = selection(key) or [start]
        state["busy"] = True
        pick.options = [(label(i), i) for i in idx]
        slider.max = max(len(idx) - 1, 0)
        slider.value = 0
        pick.value = idx[0]
        state["busy"] = False
        draw(idx[0])

    def on_slider(change):
        if state["busy"]:
            return
        state["busy"] = True
        pick.value = pick.options[change["new"]][1]
        state["busy"] = False
        draw(pick.value)

    def on_pick(change):
        if state["busy"] or change["new"] is None:
            return
        state["busy"] = True
        slider.value = [v for _, v in pick.options].index(change["new"])
        state["busy"] = False
        draw(change["new"])

    previous = W.Button(description="◀ previous", layout=W.Layout(width="110px"))
    following = W.Button(description="next ▶", layout=W.Layout(width="110px"))

    def step(delta):
        slider.value = min(max(slider.value + delta, slider.min), slider.max)

    previous.on_click(lambda _: step(-1))
    following.on_click(lambda _: step(+1))
    filt.observe(lambda ch: set_frames(ch["new"]), names="value")
    slider.observe(on_slider, names="value")
    pick.observe(on_pick, names="value")
    box = W.VBox([W.HBox([filt, previous, slider, following]), pick, out])
    box.add_class("mmn-failure-browser")       # what the browser test looks for
    box.draw = draw                # for tests and scripted use
    box.controls = {"filter": filt, "slider": slider, "pick": pick, "output": out,
                    "previous": previous, "next": following}
    draw(start)
    return box
