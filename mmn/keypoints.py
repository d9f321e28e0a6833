"""3D and 2D keypoints: ISS on ground-removed Lidar submaps, SIFT on undistorted camera images.

Stage 2 of the pipeline (notebook 02; the paper's Sec. IV-B "Keypoint Detection").

**ISS** (Intrinsic Shape Signatures, Zhong 2009) via ``open3d.geometry.keypoint.compute_iss_keypoints``.
For every point, the scatter matrix of its neighbours within ``salient_radius`` has eigenvalues
``l1 >= l2 >= l3``; a point is salient when ``l2/l1 < gamma_21`` and ``l3/l2 < gamma_32`` (no
repeated principal direction: a corner or a protrusion, not a plane or a line), and a keypoint when
its ``l3`` is the largest within ``non_max_radius``. The authors' radii are unknown (their ISS was an
unreleased C++ program). The kit uses ``salient_radius = 1.0 m`` -- the paper's volume radius, so a
keypoint is salient at the scale its volume describes -- and ``non_max_radius = 0.3 m``, chosen by
measurement (notebook 02, :func:`iss_radius_study` and a mining sweep; the numbers are in the
README's "Measured choices"): repeatability across traversals grows with the salient radius, so
small salient radii mostly find noise; the non-maximum radius sets how many candidates the mining
can choose from (its 4 m suppression keeps the best-supported keypoint anyway), and a smaller one
mostly adds near-duplicate volumes to the test-time database. :func:`iss_keypoints` returns the keypoint
positions *and the index of the map point each comes from* (``submap.true_points[index]`` is then its
true position), sorted by that index so the output order never depends on threads.
An optional voxel grid thins dense clouds first (``voxel_m``); it is off by default because the
push-broom maps are no denser than their scan spacing: fine voxels keep the keypoints but cost more
than they save, coarse ones save time but move keypoints (:func:`voxel_study`,
``benchmarks/bench_mining.py``).

**SIFT** via OpenCV (``cv2.SIFT_create``) on the grey, demosaiced, undistorted image. Each keypoint keeps
its position (pixel centres at integer coordinates, as ``mmn.robotcar``), its *scale* ``s = sigma / 1.6``
(what the authors stored from VLFeat; OpenCV's ``size`` is ``2 sigma``), orientation (degrees) and
response. OpenCV reports one keypoint per orientation peak; the kit keeps one per location (the first
orientation), and sorts keypoints by decreasing response (ties by position) so the order is
deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import classes
from .configs import Config
from .errors import DataFormatError
from .lidar_map import load_map
from .utils import derive_seed, import_open3d, progress


#: OpenCV's SIFT base blur: the scale of a keypoint is ``sigma / SIFT_BASE_SIGMA`` (the authors' s).
SIFT_BASE_SIGMA = 1.6


# ===================================================================================== ISS (3D)
@dataclass(frozen=True)
class IssConfig(Config):
    """ISS detector settings (metres)."""

    salient_radius: float = 1.0     # neighbourhood of the scatter matrix (= the volume radius)
    non_max_radius: float = 0.3     # a keypoint has the largest l3 within this radius
    gamma_21: float = 0.975         # l2/l1 below this ...
    gamma_32: float = 0.975         # ... and l3/l2 below this: no repeated principal direction
    min_neighbors: int = 5          # points with fewer neighbours are never keypoints
    voxel_m: float | None = None    # voxel-grid thinning before ISS (None: off)


@dataclass
class Keypoints3D:
    """ISS keypoints of one cloud: positions (K, 3) float64 and the index of their map point (K,)."""

    positions: np.ndarray
    index: np.ndarray

    def __len__(self) -> int:
        return len(self.index)


def iss_keypoints(points: np.ndarray, config: IssConfig | None = None) -> Keypoints3D:
    """ISS keypoints of ``points`` (N, 3), sorted by map-point index.

    With ``config.voxel_m`` the cloud is first thinned on a voxel grid; each keypoint is then snapped
    to the nearest original point, so ``index`` always refers to ``points``.
    """
    cfg = config or IssConfig()
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise DataFormatError(f"ISS needs an (N, 3) point array, got shape {pts.shape}")
    if len(pts) == 0:
        return Keypoints3D(np.zeros((0, 3)), np.zeros(0, np.int64))
    if not np.isfinite(pts).all():
        raise DataFormatError("ISS got NaN or infinite points")
    o3d = import_open3d()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if cfg.voxel_m:
        cloud = cloud.voxel_down_sample(float(cfg.voxel_m))
    kp = o3d.geometry.keypoint.compute_iss_keypoints(
        cloud, salient_radius=float(cfg.salient_radius), non_max_radius=float(cfg.non_max_radius),
        gamma_21=float(cfg.gamma_21), gamma_32=float(cfg.gamma_32),
        min_neighbors=int(cfg.min_neighbors))
    found = np.asarray(kp.points, dtype=np.float64).reshape(-1, 3)
    if len(found) == 0:
        return Keypoints3D(np.zeros((0, 3)), np.zeros(0, np.int64))
    from scipy.spatial import cKDTree

    _, index = cKDTree(pts).query(found)
    index = np.unique(np.asarray(index, np.int64))     # sorted; a voxel snap may repeat a point
    return Keypoints3D(pts[index].copy(), index)


def neighbour_counts(points: np.ndarray, centres: np.ndarray, radius: float, tree=None) -> np.ndarray:
    """Number of ``points`` within ``radius`` of each centre (the centre's own point included)."""
    from scipy.spatial import cKDTree

    tree = tree if tree is not None else cKDTree(np.asarray(points, np.float64))
    if len(centres) == 0:
        return np.zeros(0, np.int64)
    return np.asarray(tree.query_ball_point(np.asarray(centres, np.float64), radius,
                                            return_length=True), np.int64)


def repeatability(kp_a: np.ndarray, kp_b: np.ndarray, tolerance_m: float) -> float:
    """Fraction of keypoints of ``kp_a`` (M, 3) with a keypoint of ``kp_b`` within ``tolerance_m``
    (both in one frame, e.g. the world frame under true poses). NaN when ``kp_a`` is empty."""
    from scipy.spatial import cKDTree

    if len(kp_a) == 0:
        return float("nan")
    if len(kp_b) == 0:
        return 0.0
    d, _ = cKDTree(np.asarray(kp_b, np.float64)).query(np.asarray(kp_a, np.float64))
    return float(np.mean(d <= tolerance_m))


# ==================================================================================== SIFT (2D)
@dataclass(frozen=True)
class SiftConfig(Config):
    """OpenCV SIFT settings: OpenCV's defaults (Lowe's) except the contrast threshold.

    The authors ran VLFeat's SIFT with its defaults, whose peak threshold is 0 (no contrast filter);
    OpenCV's 0.04 keeps far fewer keypoints. 0.005 is close to VLFeat's behaviour while still
    dropping extrema of pure sensor noise; it gives more mined pairs at the same mining precision
    and more query images with >= 4 ground-truth pairs (the README's "Measured choices").
    """

    n_octave_layers: int = 3
    contrast_threshold: float = 0.005
    edge_threshold: float = 10.0
    sigma: float = 1.6
    max_keypoints: int = 0          # 0: all

    def create(self):
        import cv2

        return cv2.SIFT_create(nfeatures=int(self.max_keypoints), nOctaveLayers=int(self.n_octave_layers),
                               contrastThreshold=float(self.contrast_threshold),
                               edgeThreshold=float(self.edge_threshold), sigma=float(self.sigma))


@dataclass
class Keypoints2D:
    """SIFT keypoints of one image: ``xy`` (P, 2) pixels, ``scale`` (P,) = sigma / 1.6,
    ``orientation`` (P,) degrees, ``response`` (P,). All float64."""

    xy: np.ndarray
    scale: np.ndarray
    orientation: np.ndarray
    response: np.ndarray

    def __len__(self) -> int:
        return len(self.scale)

    def subset(self, sel) -> "Keypoints2D":
        return Keypoints2D(self.xy[sel], self.scale[sel], self.orientation[sel], self.response[sel])

    def as_array(self) -> np.ndarray:
        """(P, 5) columns u, v, scale, orientation, response."""
        return np.column_stack([self.xy, self.scale, self.orientation, self.response])

    @classmethod
    def empty(cls) -> "Keypoints2D":
        z = np.zeros(0)
        return cls(np.zeros((0, 2)), z, z.copy(), z.copy())


def to_grey(image: np.ndarray) -> np.ndarray:
    """uint8 grey image from RGB (H, W, 3) or grey (H, W)."""
    import cv2

    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    elif img.ndim != 2:
        raise DataFormatError(f"expected an (H, W) or (H, W, 3) image, got shape {img.shape}")
    if img.dtype != np.uint8:
        raise DataFormatError(f"expected a uint8 image, got {img.dtype}")
    return np.ascontiguousarray(img)


def sift_keypoints(image: np.ndarray, config: SiftConfig | None = None, mask: np.ndarray | None = None,
                   detector=None) -> Keypoints2D:
    """SIFT keypoints of an RGB or grey uint8 image (``mask``: uint8/bool, nonzero where allowed).

    ``detector`` reuses a ``cv2.SIFT`` object (creating one per image costs a little).
    """
    grey = to_grey(image)
    sift = detector if detector is not None else (config or SiftConfig()).create()
    m = None if mask is None else (np.asarray(mask) > 0).astype(np.uint8)
    kps = sift.detect(grey, m)
    if not kps:
        return Keypoints2D.empty()
    arr = np.array([(k.pt[0], k.pt[1], k.size, k.angle, k.response) for k in kps], dtype=np.float64)
    # one keypoint per location: OpenCV repeats a keypoint for every orientation peak
    _, first = np.unique(arr[:, :3], axis=0, return_index=True)
    arr = arr[np.sort(first)]
    order = np.lexsort((arr[:, 2], arr[:, 1], arr[:, 0], -arr[:, 4]))
    arr = arr[order]
    return Keypoints2D(xy=arr[:, :2].copy(), scale=arr[:, 2] / (2.0 * SIFT_BASE_SIGMA),
                       orientation=arr[:, 3].copy(), response=arr[:, 4].copy())


def valid_pixel_mask(camera_model, image_size: tuple[int, int], border_px: int = 2) -> np.ndarray:
    """Pixels of the undistorted image that come from inside the raw image (no black border), eroded
    by ``border_px``: SIFT must not fire on the edge that undistortion leaves."""
    import cv2

    h, w = image_size
    lut = getattr(camera_model, "lut", None)
    if lut is None or lut.shape[1] != h * w:
        valid = np.ones((h, w), np.uint8)
    else:
        u, v = lut[0].reshape(h, w), lut[1].reshape(h, w)
        valid = ((u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)).astype(np.uint8)
    if border_px > 0:
        valid = cv2.erode(valid, np.ones((2 * border_px + 1,) * 2, np.uint8))   # inner edges
        valid[:border_px] = 0                                                   # image edges
        valid[-border_px:] = 0
        valid[:, :border_px] = 0
        valid[:, -border_px:] = 0
    return valid


# ============================================================================ choosing the radius
def same_place_submaps(world, run_a: str, run_b: str, max_offset_m: float = 15.0) -> list[tuple[int, int]]:
    """Pairs (submap of ``run_a``, submap of ``run_b``) that cover the same stretch of the route:
    the submap of ``run_b`` whose true origin is nearest, if within ``max_offset_m``."""
    ma, mb = load_map(world.path / "maps" / run_a), load_map(world.path / "maps" / run_b)
    oa = np.array([np.array(s["origin_true"] or s["origin"])[:3, 3] for s in ma.submaps])
    ob = np.array([np.array(s["origin_true"] or s["origin"])[:3, 3] for s in mb.submaps])
    out = []
    for i, o in enumerate(oa):
        d = np.linalg.norm(ob - o, axis=1)
        j = int(np.argmin(d))
        if d[j] <= max_offset_m:
            out.append((i, j))
    return out


def iss_radius_study(world, radii=(0.2, 0.3, 0.5, 0.75, 1.0), runs: tuple[str, str] | None = None,
                     pairs: list[tuple[int, int]] | None = None, tolerance_m: float = 0.3,
                     coverage_m: float = 0.1, base: IssConfig | None = None,
                     non_max_radius: float | None = None) -> list[dict]:
    """Keypoint count and repeatability across two traversals for ISS salient radii (the non-maximum
    radius equal to it unless ``non_max_radius`` fixes it).

    For submaps of two traversals covering the same place, keypoints are detected in each submap
    (on the INS-built points, as the pipeline does) and compared at their TRUE world positions: the
    repeatability of traversal A in B is the fraction of A's keypoints that lie on a surface B also
    scanned (a B point within ``coverage_m``) and have a B keypoint within ``tolerance_m``.
    Returns one dict per radius: radius, keypoints per submap, repeatability, seconds per submap.
    """
    import time

    from scipy.spatial import cKDTree

    run_a, run_b = runs or tuple(world.train_runs[:2])
    pairs = pairs if pairs is not None else same_place_submaps(world, run_a, run_b)
    ma, mb = load_map(world.path / "maps" / run_a), load_map(world.path / "maps" / run_b)
    clouds = []
    for i, j in pairs:
        sa, sb = ma.load_submap(i, ground=False), mb.load_submap(j, ground=False)
        wa = sa.true_points.astype(np.float64) @ sa.origin_true[:3, :3].T + sa.origin_true[:3, 3]
        wb = sb.true_points.astype(np.float64) @ sb.origin_true[:3, :3].T + sb.origin_true[:3, 3]
        clouds.append((sa.points, wa, sb.points, wb, cKDTree(wb)))

    base = base or IssConfig()
    rows = []
    for r in progress(radii, desc="ISS radii"):
        cfg = IssConfig(**{**base.__dict__, "salient_radius": float(r),
                           "non_max_radius": float(r if non_max_radius is None else non_max_radius)})
        counts, hits, chance, covered, secs = [], 0, 0, 0, 0.0
        for c, (pa, wa, pb, wb, tree_b) in enumerate(clouds):
            t = time.perf_counter()
            ka, kb = iss_keypoints(pa, cfg), iss_keypoints(pb, cfg)
            secs += time.perf_counter() - t
            counts += [len(ka), len(kb)]
            if len(ka) == 0 or len(kb) == 0:
                continue
            xa = wa[ka.index]
            on_b = tree_b.query(xa)[0] <= coverage_m
            covered += int(on_b.sum())
            if on_b.any():
                d, _ = cKDTree(wb[kb.index]).query(xa[on_b])
                hits += int((d <= tolerance_m).sum())
                # chance: as many random points of B as it has keypoints
                g = np.random.default_rng(derive_seed(0, "iss-chance", float(r), c))
                rand = wb[g.choice(len(wb), len(kb), replace=False)]
                d, _ = cKDTree(rand).query(xa[on_b])
                chance += int((d <= tolerance_m).sum())
        rows.append({"radius": float(r), "keypoints_per_submap": float(np.mean(counts)) if counts else 0.0,
                     "repeatability": hits / covered if covered else float("nan"),
                     "chance": chance / covered if covered else float("nan"),
                     "seconds_per_submap": secs / max(2 * len(clouds), 1), "submaps": 2 * len(clouds)})
    return rows


def voxel_study(points: np.ndarray, voxels=(None, 0.05, 0.1, 0.2), base: IssConfig | None = None,
                tolerance_m: float = 0.1) -> list[dict]:
    """What voxel thinning before ISS does: time, keypoint count, and the fraction of the unthinned
    keypoints found again within ``tolerance_m``."""
    import time

    from scipy.spatial import cKDTree

    base = base or IssConfig()
    iss_keypoints(np.asarray(points)[:1000], base)          # warm-up: imports open3d, spins up threads
    ref = None
    rows = []
    for v in voxels:
        cfg = IssConfig(**{**base.__dict__, "voxel_m": v})
        t = time.perf_counter()
        kp = iss_keypoints(points, cfg)
        secs = time.perf_counter() - t
        if ref is None:
            ref = kp
        same = (float(np.mean(cKDTree(kp.positions).query(ref.positions)[0] <= tolerance_m))
                if len(kp) and len(ref) else float("nan"))
        rows.append({"voxel_m": v, "seconds": secs, "keypoints": len(kp), "found_again": same})
    return rows


# ======================================================================================= figures
def gravity_aligned(points: np.ndarray, T_ned_submap: np.ndarray) -> np.ndarray:
    """Submap points in axes x east, y north, z up (for figures and volumes)."""
    R = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]) @ np.asarray(T_ned_submap)[:3, :3]
    return np.asarray(points, np.float64) @ R.T


def plot_submap_keypoints(submap, kp: Keypoints3D, max_points: int = 30000, fig=None):
    """A submap and its ISS keypoints, in a 3D and a top view: map points faint in the colour of
    their true class, keypoints as larger markers in the class of the point they sit on (black
    edges), with a legend of the classes present. Returns the figure."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    fig = fig or plt.figure(figsize=(15, 6))
    pts = gravity_aligned(submap.points, submap.origin)
    kpts = gravity_aligned(kp.positions, submap.origin)
    step = max(1, len(pts) // max_points)
    p, lab = pts[::step], submap.labels[::step]
    col = classes.color_of(lab)
    klab = submap.labels[kp.index] if len(kp) else np.zeros(0, np.uint8)
    kcol = classes.color_of(klab)
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=0.3, c=col, alpha=0.25, depthshade=False)
    ax.scatter(kpts[:, 0], kpts[:, 1], kpts[:, 2], s=12, c=kcol, edgecolors="k", linewidths=0.4,
               depthshade=False)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_zlabel("up (m)", labelpad=-2)
    ax.set_title(f"submap {submap.id}: {len(submap.points):,} points, {len(kp)} ISS keypoints")
    span = np.ptp(p, axis=0)
    ax.set_box_aspect(np.maximum(span, 1e-3) * [1, 1, 2])    # heights drawn twice as tall, to be seen
    ax2 = fig.add_subplot(1, 2, 2)
    order = np.argsort(p[:, 2])                    # the highest points on top
    ax2.scatter(p[order, 0], p[order, 1], s=0.3, c=col[order], alpha=0.3)
    ax2.scatter(kpts[:, 0], kpts[:, 1], s=14, c=kcol, edgecolors="k", linewidths=0.4, zorder=3)
    ax2.set_aspect("equal")
    ax2.set_xlabel("east (m)")
    ax2.set_ylabel("north (m)")
    ax2.set_title("top view: keypoints (ringed) in the class of their point")
    present, counts = np.unique(klab, return_counts=True)
    handles = [Line2D([], [], marker="o", ls="", mfc=classes.color_of(np.array([c]))[0], mec="k", ms=7,
                      label=f"{'unknown' if c == classes.UNKNOWN else classes.NAMES[c]} ({n})")
               for c, n in sorted(zip(present, counts), key=lambda t: -t[1])]
    ax2.legend(handles=handles, title="class under the keypoint", loc="center left",
               bbox_to_anchor=(1.02, 0.5), fontsize=9)
    fig.tight_layout()
    return fig


def plot_radius_study(rows: list[dict], chosen: float | None = None, ax=None):
    """Repeatability (and chance) and keypoints per submap against the ISS salient radius."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(7, 4))
    r = [x["radius"] for x in rows]
    ax.plot(r, [x["repeatability"] for x in rows], "o-", label="repeatability across traversals")
    ax.plot(r, [x["chance"] for x in rows], "o--", color="grey", label="random points (chance)")
    ax.set_xlabel("ISS salient radius (m)")
    ax.set_ylabel("fraction of keypoints repeated")
    ax.set_ylim(0, 1)
    ax2 = ax.twinx()
    ax2.plot(r, [x["keypoints_per_submap"] for x in rows], "s:", color="tab:red", label="keypoints / submap")
    ax2.set_ylabel("keypoints per submap", color="tab:red")
    ax2.set_yscale("log")
    if chosen is not None:
        ax.axvline(chosen, color="k", lw=0.8)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper center", fontsize=8)
    return ax


def plot_sift(image: np.ndarray, kp: Keypoints2D, usable: np.ndarray | None = None, ax=None,
              max_keypoints: int = 400):
    """SIFT keypoints on the image as circles of radius 2 sigma; rejected ones in red."""
    import matplotlib.pyplot as plt
    from matplotlib.collections import EllipseCollection

    if ax is None:
        _, ax = plt.subplots(figsize=(6, 6))
    ax.imshow(image, cmap="gray" if np.asarray(image).ndim == 2 else None)
    n = min(len(kp), max_keypoints)
    d = 2 * 2 * kp.scale[:n] * SIFT_BASE_SIGMA            # circle diameter: 2 sigma radius
    ok = np.ones(n, bool) if usable is None else np.asarray(usable)[:n]
    for sel, colour in ((ok, "lime"), (~ok, "red")):
        if sel.any():
            ax.add_collection(EllipseCollection(d[sel], d[sel], np.zeros(sel.sum()), units="xy",
                                                offsets=kp.xy[:n][sel], offset_transform=ax.transData,
                                                facecolors="none", edgecolors=colour, linewidths=0.8))
    ax.set_axis_off()
    return ax


def plot_scale_histogram(scales: np.ndarray,
                         thresholds=((4.0, "paper: s <= 4"), (2.5, "authors' code: s <= 2.5")), ax=None):
    """Histogram of SIFT scales s = sigma / 1.6 with the thresholds of the two configurations."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(6, 3.5))
    s = np.asarray(scales, np.float64)
    bins = np.geomspace(max(s.min(), 0.3), max(s.max(), 8.0), 40) if len(s) else 10
    ax.hist(s, bins=bins, color="tab:blue", alpha=0.8)
    ax.set_xscale("log")
    for (t, label), colour in zip(thresholds, ("k", "tab:orange")):
        ax.axvline(t, color=colour, ls="--", label=label)
    ax.set_xlabel("SIFT scale s = sigma / 1.6 (log)")
    ax.set_ylabel("keypoints")
    ax.legend()
    return ax
