"""Figures of a built dataset (notebook 03): places seen in several traversals
(:func:`find_examples`, :func:`plot_examples`, like the paper's Fig. 4), the dataset's statistics
(:func:`plot_statistics`) and the mining precision (:func:`plot_precision`).
"""

from __future__ import annotations

import numpy as np

from .. import classes
from .reader import _load_npy, _VolumeTable, DatasetInfo


# ======================================================================================= figures
def find_examples(info: DatasetInfo, n: int = 4, radius_m: float = 0.5,
                  splits=("train", "val", "test")) -> list[dict]:
    """Places seen in several traversals (like the paper's Fig. 4): for the volumes with counterparts
    in the most other traversals (a volume within ``radius_m`` in the world frame), the volume and the
    pairs of every traversal. Returns dicts with ``volume`` (points), ``label``, ``views`` (a list of
    (run, unit dir, pair row) per traversal)."""
    from scipy.spatial import cKDTree

    units = [e for s in splits for e in info.units(s)]
    table = _VolumeTable(info, units)
    if len(table) == 0:
        return []
    tree = cKDTree(table.position)
    near = tree.query_ball_point(table.position, radius_m)
    scored = []
    for v, nb in enumerate(near):
        runs = {int(table.run[u]) for u in nb}
        scored.append((len(runs), int(table.num_points[v]), -v))
    order = sorted(range(len(table)), key=lambda v: scored[v], reverse=True)
    used_places: list[np.ndarray] = []
    out = []
    for v in order:
        if len(out) >= n:
            break
        p = table.position[v]
        if any(np.linalg.norm(p - q) < 5.0 for q in used_places):
            continue
        used_places.append(p)
        views = []
        by_run: dict[int, int] = {}
        for u in sorted(near[v], key=lambda u: (u != v, u)):
            by_run.setdefault(int(table.run[u]), u)
        for r, u in sorted(by_run.items()):
            e = units[int(table.unit[u])]
            pairs = _load_npy(info.root / e["dir"] / "pairs.npy")
            rows = np.flatnonzero(pairs["keypoint"] == table.row[u])
            views.append({"run": e["run"], "dir": e["dir"], "rows": rows, "pairs": pairs[rows]})
        e = units[int(table.unit[v])]
        vol = _load_npy(info.root / e["dir"] / "volumes.npy", mmap=True)[int(table.row[v])]
        kp = _load_npy(info.root / e["dir"] / "keypoints.npy")[int(table.row[v])]
        out.append({"volume": np.array(vol[:int(table.num_points[v])]), "label": int(kp["label"]),
                    "run": e["run"], "submap": e["submap"], "views": views})
    return out


def plot_examples(info: DatasetInfo, examples: list[dict], patches_per_run: int = 2, fig=None):
    """Each example: its ISS volume (3D) beside its patches from several views and traversals."""
    import matplotlib.pyplot as plt

    conditions = info.meta["world"].get("conditions", {})
    cols = 1 + max((min(len(x["views"]), 4) * patches_per_run for x in examples), default=1)
    fig = fig or plt.figure(figsize=(2.1 * cols, 2.3 * max(len(examples), 1)))
    for i, ex in enumerate(examples):
        ax = fig.add_subplot(len(examples), cols, i * cols + 1, projection="3d")
        v = ex["volume"]
        ax.scatter(v[:, 0], v[:, 1], v[:, 2], s=1, c=v[:, 2], cmap="viridis")
        ax.set_title(f"{classes.NAMES[ex['label']] if ex['label'] < len(classes.NAMES) else '?'}\n"
                     f"{len(v)} points", fontsize=8)
        ax.set_box_aspect((1, 1, 1))
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_zticks([])
        c = 2
        for view in ex["views"][:4]:
            patches = _load_npy(info.root / view["dir"] / "patches.npy", mmap=True)
            rows = view["rows"]
            pick = rows[np.linspace(0, len(rows) - 1, min(patches_per_run, len(rows))).astype(int)]
            for r, p in zip(pick, view["pairs"][np.searchsorted(rows, pick)]):
                a = fig.add_subplot(len(examples), cols, i * cols + c)
                a.imshow(np.asarray(patches[r]).transpose(1, 2, 0))
                cam = info.cameras[p["camera"]].replace("mono_", "")
                a.set_title(f"{conditions.get(view['run']) or view['run'][:10]}\n{cam}, s={p['scale']:.1f}",
                            fontsize=7)
                a.set_axis_off()
                c += 1
    fig.tight_layout()
    return fig


def plot_statistics(info: DatasetInfo, fig=None):
    """Pairs per class and split, views per track, SIFT scales and match distances of the pairs."""
    import matplotlib.pyplot as plt

    fig = fig or plt.figure(figsize=(15, 3.6))
    per_class = info.report["per_class"]
    names = sorted(per_class, key=lambda c: -sum(per_class[c].values()))
    ax = fig.add_subplot(1, 4, 1)
    x = np.arange(len(names))
    bottom = np.zeros(len(names))
    for split, colour in (("train", "tab:blue"), ("val", "tab:orange"), ("test", "tab:green")):
        h = np.array([per_class[c][split] for c in names], float)
        ax.bar(x, h, bottom=bottom, color=colour, label=split)
        bottom += h
    ax.set_xticks(x, names, rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("pairs")
    ax.legend(fontsize=8)
    ax.set_title("pairs per class of the 3D keypoint", fontsize=9)
    pairs = np.concatenate([info.pairs(s) for s in ("train", "val", "test")])
    kps = [_load_npy(info.root / e["dir"] / "keypoints.npy") for s in ("train", "val", "test")
           for e in info.units(s)]
    views = np.concatenate([k["num_views"] for k in kps]) if kps else np.zeros(0)
    ax = fig.add_subplot(1, 4, 2)
    ax.hist(views, bins=np.arange(0, max(views.max(initial=3), 3) + 2) - 0.5, color="tab:purple")
    ax.set_xlabel("views per 3D keypoint")
    ax.set_title("track lengths", fontsize=9)
    ax = fig.add_subplot(1, 4, 3)
    ax.hist(pairs["scale"], bins=30, color="tab:blue")
    ax.set_xlabel("SIFT scale s of the pairs")
    ax.set_title("patch scales (side = 256/s at fx = 400)", fontsize=9)
    ax = fig.add_subplot(1, 4, 4)
    ok = pairs["correct"] == 1
    ax.hist([pairs["match_px"][ok], pairs["match_px"][~ok]], bins=np.linspace(0, 3, 16), stacked=True,
            color=["tab:green", "tab:red"], label=["correct (truth)", "wrong (truth)"])
    ax.set_xlabel("projection to SIFT distance (px, INS pose)")
    ax.legend(fontsize=8)
    ax.set_title("match distances", fontsize=9)
    fig.tight_layout()
    return fig


def plot_precision(report: dict, ax=None):
    """Mining precision with and without the occlusion test, and why the wrong pairs are wrong."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(6, 3.5))
    p = report["precision"]
    names = [("occlusion_off", "without occlusion test"), ("occlusion_on", "with occlusion test")]
    y = np.arange(len(names))
    for i, (k, label) in enumerate(names):
        d = p[k]
        n = max(d["pairs"], 1)
        occ = d["occluded_in_truth"] / n
        px4 = (d["visible_within_4px"] - d["correct"]) / n
        far = d["visible_but_over_3px"] / n - px4
        ax.barh(i, d["correct"] / n, color="tab:green", label="correct" if i == 0 else None)
        left = d["correct"] / n
        for w, colour, lab in ((occ, "tab:red", "occluded in truth"), (px4, "gold", "3-4 px off (true pose)"),
                               (far, "tab:orange", "> 4 px off")):
            ax.barh(i, w, left=left, color=colour, label=lab if i == 0 else None)
            left += w
        ax.text(0.01, i, f"{100 * d['precision']:.1f} % of {d['pairs']:,}", va="center", color="white",
                fontsize=9)
    ax.set_yticks(y, [n for _, n in names])
    ax.set_xlim(0, 1)
    ax.set_xlabel("fraction of mined pairs")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.25), ncol=2, fontsize=8)
    return ax
