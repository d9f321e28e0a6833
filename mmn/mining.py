"""2D-3D correspondence mining: ISS volumes matched to SIFT patches (the paper's Sec. IV-B and IV-C).

Stage 3 of the pipeline (notebook 03). For one Lidar submap and the camera frames taken inside it:

1. **frames** -- keep a camera frame when it has rotated more than 10 deg or moved more than 0.02 m
   since the last kept frame of that camera (the authors' motion rule, on the INS poses);
2. **3D keypoints** -- ISS on the ground-removed submap (:mod:`mmn.keypoints`); a keypoint is kept
   only when at least 100 map points (itself excluded) lie within 1 m: its *volume*;
3. **2D keypoints** -- SIFT on every kept frame; a keypoint is usable when its scale
   ``s = sigma / 1.6`` is at most 4 and its patch (side ``256 / s`` px at the paper's camera) lies
   inside the image;
4. **projection** -- every 3D keypoint is projected into every kept frame of the submap (both
   cameras) with the INS poses; **occlusion test** (the kit's addition; the authors had none): a
   projection is dropped when the submap's own points, ground included, rendered into a z-buffer
   (each point a small square of ~``occlusion_splat_m``) show a surface more than
   ``occlusion_margin_m + occlusion_margin_rel * depth`` in front of the keypoint;
5. **match** -- the nearest usable SIFT keypoint within 3 px of the projection;
6. **tracks** -- a 3D keypoint is kept when it matched in at least 3 different frames;
7. **3D suppression** -- greedily (best track first: most and tightest matches, see
   :func:`track_priority`) drop tracks within 4 m of a kept one;
8. **2D suppression** -- per frame, greedily (strongest SIFT response first) drop observations
   within 32 px of a kept one;
9. **patches and volumes** -- each observation gives a 128x128 RGB patch (bicubic) of side
   ``256 / s`` px centred on the SIFT keypoint; each track a volume: the map points within 1 m, centred
   on the keypoint, in a gravity-aligned frame (x east, y north, z up, from the INS), randomly
   subsampled (seeded) to 1024 points or zero-padded.

**Pixel quantities and resolution.** The paper's numbers are for the RobotCar 1024x1024 cameras with
fx = 400. The kit's presets render smaller images (fx = 400 * size / 1024), so pixel *lengths on the
image* -- the patch side and the 2D suppression radius -- scale by ``fx / 400`` (the same fraction of
the field of view), while the 3 px match tolerance and the scale threshold are properties of the
detector (SIFT's localisation accuracy and scale space are in pixels of the image it runs on) and
stay as they are. :func:`pixel_scale` is that factor.

**Test-time data** (Sec. IV-C, :func:`mine_submap` with ``test=True``): every usable SIFT keypoint of
every kept frame (no suppression), every ISS keypoint with a volume (no suppression), and the
ground-truth pairs between them: the nearest usable SIFT within ``test_match_radius_px`` of the
projection, for keypoints matched in at least ``test_min_views`` frames.

**Mining precision against the world's truth.** A mined observation is *correct* when its 3D keypoint
is visible in that image (the true depth map shows no surface in front of the keypoint's true
position) and its true position, projected with the true camera pose, lies within 3 px of the SIFT
keypoint. Both the kept data (occlusion test on) and the same mining without the test are scored,
so the report always says what the test changes (``python -m mmn dataset`` prints both; the README
has the measured values). Every rule counts what it rejected. Nearly all remaining errors are
visible keypoints whose true projection
lies 3-4 px from the SIFT keypoint: the simulated INS drifts a few centimetres in the seconds between
a scan and an image, which moves projections by 0.3-0.5 px and decides matches at the edge of the
3 px rule (the finer the image, the more pixels the same drift). The occlusion margin (0.3 m) and
splat size (0.1 m) were chosen by a sweep against the truth on the tiny world's training traversals;
a relative margin (a fraction of the depth) only let recessed window corners through.

Named configurations (``mmn.configs.get("mining", name)``): ``paper`` (the paper's numbers; default)
and ``authors-code`` (the values of the authors' released MATLAB code: more than 3 views, 38 px,
scale <= 2.5, a 10 px ground-truth radius and a grey-variance filter at test time, no occlusion test).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import warnings
from dataclasses import dataclass, field

import numpy as np

from . import classes, configs
from .configs import Config
from .errors import ConfigError, MMNWarning
from .geometry import invert_se3, rotation_angle
from .keypoints import iss_keypoints, IssConfig, sift_keypoints, SiftConfig, to_grey, valid_pixel_mask
from .lidar_map import load_map
from .utils import derive_seed, progress


#: fx of the paper's cameras (RobotCar mono_left/right, 1024x1024): pixel lengths are given for it.
REFERENCE_FX = 400.0
#: Rotation from NED (north, east, down) axes to ENU (east, north, up): volumes use ENU axes.
R_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


# ================================================================================ configuration
@dataclass(frozen=True)
class MiningConfig(Config):
    """Every parameter of the mining (pixel lengths for the paper's fx = 400 camera)."""

    name: str = "paper"
    iss: IssConfig = field(default_factory=IssConfig)
    sift: SiftConfig = field(default_factory=SiftConfig)
    # frames
    min_rotation_deg: float = 10.0
    min_translation_m: float = 0.02
    # correspondences
    match_radius_px: float = 3.0            # detector property: not scaled
    min_views: int = 3
    suppression_3d_m: float | None = 4.0    # None: no 3D suppression
    track_priority: str = "margin"          # who wins the 3D suppression: "margin" or "views"
    suppression_2d_px: float | None = 32.0  # at fx = 400; None: no 2D suppression
    max_scale: float = 4.0                  # s = sigma / 1.6; detector property: not scaled
    patch_side_px: float = 256.0            # at s = 1 and fx = 400; side = patch_side_px / s
    patch_size: int = 128                   # stored patches are patch_size^2 RGB
    # volumes
    volume_radius_m: float = 1.0
    min_volume_points: int = 100            # the keypoint itself not counted
    volume_points: int = 1024
    # occlusion test (the kit's addition)
    occlusion: bool = True
    occlusion_splat_m: float = 0.1          # each map point covers a square of this half-size (m)
    occlusion_max_splat_px: int = 6
    occlusion_margin_m: float = 0.3         # a surface this much in front occludes ...
    occlusion_margin_rel: float = 0.0       # ... plus this fraction of the keypoint's depth
    min_depth_m: float = 0.5
    # test-time ground truth (Sec. IV-C)
    test_match_radius_px: float = 3.0
    test_min_views: int = 3
    test_min_patch_variance: float = 0.0    # authors: 300 (grey-level variance of the patch)
    # the test-time database is "all ISS keypoints" of the submap (Sec. IV-C): a denser ISS non-maximum
    # radius there (None: the training one) gives 95 % instead of 90 % of the held-out images >= 4
    # ground-truth pairs on the small world, at 1.8x the volumes (the kit's choice; radii unpublished)
    test_iss_non_max_radius: float | None = 0.2
    # truth (precision)
    truth_radius_px: float = 3.0
    truth_depth_tol_m: float = 0.1
    truth_depth_tol_rel: float = 0.02
    seed: int = 0

    def validate(self):
        if self.min_views < 1 or self.test_min_views < 1:
            raise ConfigError("min_views must be >= 1")
        for k in ("match_radius_px", "max_scale", "patch_side_px", "volume_radius_m",
                  "test_match_radius_px"):
            if not getattr(self, k) > 0:
                raise ConfigError(f"{k} must be positive, got {getattr(self, k)}")
        if self.track_priority not in ("margin", "views"):
            raise ConfigError(f"track_priority must be 'margin' or 'views', got {self.track_priority!r}")
        if self.test_iss_non_max_radius is not None and not self.test_iss_non_max_radius > 0:
            raise ConfigError(f"test_iss_non_max_radius must be positive or None, got {self.test_iss_non_max_radius}")
        if self.volume_points < 1 or self.patch_size < 8:
            raise ConfigError("volume_points must be >= 1 and patch_size >= 8")

    def digest(self) -> str:
        """A short hash of every parameter (marks finished units as mined with this config)."""
        return hashlib.sha1(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


configs.register("mining", "paper", MiningConfig(), "the paper's numbers (default)")
configs.register("mining", "authors-code",
                MiningConfig(name="authors-code", min_views=4, suppression_2d_px=38.0, max_scale=2.5,
                             occlusion=False, test_match_radius_px=10.0, test_min_patch_variance=300.0),
                "the values of the authors' released MATLAB code")


def test_iss_config(cfg: MiningConfig) -> IssConfig:
    """The ISS settings of a test submap's database (the training ones with the test NMS radius)."""
    if cfg.test_iss_non_max_radius is None:
        return cfg.iss
    return dataclasses.replace(cfg.iss, non_max_radius=float(cfg.test_iss_non_max_radius))


def pixel_scale(fx: float) -> float:
    """Factor from the paper's pixel lengths (fx = 400) to an image with focal length ``fx``."""
    return float(fx) / REFERENCE_FX


# ===================================================================================== the rules
def select_frames(T_world_camera: np.ndarray, min_rotation_deg: float = 10.0,
                  min_translation_m: float = 0.02) -> np.ndarray:
    """Motion rule: mask (N,) of frames kept -- the first, then any that rotated more than
    ``min_rotation_deg`` or moved more than ``min_translation_m`` since the last kept frame."""
    T = np.asarray(T_world_camera, dtype=np.float64)
    keep = np.zeros(len(T), bool)
    if len(T) == 0:
        return keep
    keep[0] = True
    last = T[0]
    for i in range(1, len(T)):
        dt = np.linalg.norm(T[i, :3, 3] - last[:3, 3])
        dr = np.degrees(rotation_angle(last[:3, :3].T @ T[i, :3, :3]))
        if dt > min_translation_m or dr > min_rotation_deg:
            keep[i] = True
            last = T[i]
    return keep


def nearest_within(query_xy: np.ndarray, keypoint_xy: np.ndarray, radius: float):
    """For every query point (Q, 2) the index of the nearest keypoint (P, 2) and its distance;
    index -1 (distance inf) where none lies within ``radius``."""
    q = np.asarray(query_xy, np.float64).reshape(-1, 2)
    idx = np.full(len(q), -1, np.int64)
    dist = np.full(len(q), np.inf)
    if len(q) == 0 or len(keypoint_xy) == 0:
        return idx, dist
    from scipy.spatial import cKDTree

    d, i = cKDTree(np.asarray(keypoint_xy, np.float64)).query(q, distance_upper_bound=radius)
    ok = np.isfinite(d) & (d <= radius)
    idx[ok] = i[ok]
    dist[ok] = d[ok]
    return idx, dist


def greedy_suppression(positions: np.ndarray, priority: np.ndarray, radius: float | None) -> np.ndarray:
    """Keep-mask of non-maximum suppression: visiting points by decreasing ``priority`` (ties: lower
    index first), keep a point unless it lies within ``radius`` of one already kept."""
    pos = np.asarray(positions, np.float64)
    n = len(pos)
    keep = np.zeros(n, bool)
    if n == 0:
        return keep
    if radius is None or radius <= 0:
        keep[:] = True
        return keep
    from scipy.spatial import cKDTree

    order = np.lexsort((np.arange(n), -np.asarray(priority, np.float64)))
    tree = cKDTree(pos)
    removed = np.zeros(n, bool)
    for i in order:
        if removed[i]:
            continue
        keep[i] = True
        removed[tree.query_ball_point(pos[i], radius)] = True   # strictly within or on the radius
    return keep


def count_views(track: np.ndarray, frame: np.ndarray, num_tracks: int) -> np.ndarray:
    """Number of distinct frames in which each track (0..num_tracks-1) is observed."""
    if len(track) == 0:
        return np.zeros(num_tracks, np.int64)
    pairs = np.unique(np.stack([np.asarray(track, np.int64), np.asarray(frame, np.int64)], 1), axis=0)
    return np.bincount(pairs[:, 0], minlength=num_tracks)


def patch_sides(scale: np.ndarray, fx: float, config: MiningConfig) -> np.ndarray:
    """Patch side (px) of keypoints of scale ``s``: ``patch_side_px / s``, scaled to the camera."""
    return config.patch_side_px * pixel_scale(fx) / np.maximum(np.asarray(scale, np.float64), 1e-6)


def patches_in_bounds(xy: np.ndarray, side: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Patches (square of ``side`` centred on ``xy``) entirely inside the image (pixel centres at
    integer coordinates, so the image spans [-0.5, W - 0.5])."""
    h, w = image_size
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    half = np.asarray(side, np.float64) / 2
    return ((xy[:, 0] - half >= -0.5) & (xy[:, 0] + half <= w - 0.5)
            & (xy[:, 1] - half >= -0.5) & (xy[:, 1] + half <= h - 0.5))


def crop_patches(image: np.ndarray, xy: np.ndarray, side: np.ndarray, size: int = 128) -> np.ndarray:
    """Square patches (K, 3, size, size) uint8 centred on ``xy`` with side ``side`` px, resampled
    bicubically (as the authors' MATLAB ``imresize``; a Gaussian pre-blur when shrinking stands in for
    its anti-aliasing). Parts outside the image are black."""
    import cv2

    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    side = np.broadcast_to(np.asarray(side, np.float64), (len(xy),))
    out = np.zeros((len(xy), 3, size, size), np.uint8)
    h, w = img.shape[:2]
    for k in range(len(xy)):
        a = side[k] / size                       # source pixels per patch pixel
        u, v = xy[k]
        # crop a region with a margin, so blurring and interpolation see real neighbours
        m = int(np.ceil(side[k] / 2 + 3 * max(a, 1.0) + 3))
        x0, y0 = int(np.floor(u)) - m, int(np.floor(v)) - m
        x1, y1 = int(np.floor(u)) + m + 1, int(np.floor(v)) + m + 1
        region = np.zeros((y1 - y0, x1 - x0, 3), np.uint8)
        sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if sx1 > sx0 and sy1 > sy0:
            region[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = img[sy0:sy1, sx0:sx1]
        if a > 1.0:
            sigma = 0.5 * np.sqrt(a * a - 1.0)
            region = cv2.GaussianBlur(region, (0, 0), sigmaX=sigma, sigmaY=sigma)
        # destination pixel j (centre) <- source u - side/2 + (j + 0.5) a, in region coordinates
        # (pixel centres at integer coordinates: the square [u - side/2, u + side/2] spans the patch)
        M = np.array([[a, 0.0, u - side[k] / 2 + 0.5 * a - x0],
                      [0.0, a, v - side[k] / 2 + 0.5 * a - y0]])
        patch = cv2.warpAffine(region, M, (size, size), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out[k] = patch.transpose(2, 0, 1)
    return out


def grey_variance(image: np.ndarray, xy: np.ndarray, side: np.ndarray) -> np.ndarray:
    """Grey-level variance inside each patch square (the authors' test-time texture filter), from
    integral images: every patch in O(1)."""
    import cv2

    grey = to_grey(image).astype(np.float64)
    h, w = grey.shape
    s1, s2 = cv2.integral2(grey, sdepth=cv2.CV_64F)
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    half = np.asarray(side, np.float64) / 2
    x0 = np.clip(np.rint(xy[:, 0] - half + 0.5).astype(np.int64), 0, w)
    x1 = np.clip(np.rint(xy[:, 0] + half + 0.5).astype(np.int64), 0, w)
    y0 = np.clip(np.rint(xy[:, 1] - half + 0.5).astype(np.int64), 0, h)
    y1 = np.clip(np.rint(xy[:, 1] + half + 0.5).astype(np.int64), 0, h)
    n = np.maximum((x1 - x0) * (y1 - y0), 1)
    box = lambda s: s[y1, x1] - s[y0, x1] - s[y1, x0] + s[y0, x0]  # noqa: E731
    mean = box(s1) / n
    return np.maximum(box(s2) / n - mean * mean, 0.0)


def depth_buffer(uv: np.ndarray, depth: np.ndarray, image_size: tuple[int, int], fx: float,
                 splat_m: float = 0.1, max_splat_px: int = 6, min_depth_m: float = 0.5) -> np.ndarray:
    """Render projected points into a min-depth image (H, W), inf where nothing projects.

    Every point covers a square of half-side ``round(fx * splat_m / depth)`` px (at most
    ``max_splat_px``): the Lidar map is sparse, so a point stands for the surface around it.
    """
    from scipy import ndimage

    h, w = image_size
    m = int(max_splat_px)
    H, W = h + 2 * m, w + 2 * m              # a margin: splats centred just outside reach in
    out = np.full((H, W), np.inf, np.float32)
    uv = np.asarray(uv).reshape(-1, 2)
    z = np.asarray(depth).reshape(-1)
    with np.errstate(invalid="ignore"):
        u = np.rint(uv[:, 0]) + m
        v = np.rint(uv[:, 1]) + m
        ok = (z > min_depth_m) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    u, v, z = u[ok].astype(np.int64), v[ok].astype(np.int64), z[ok].astype(np.float32)
    if len(z) == 0:
        return np.full((h, w), np.inf)
    half = np.clip(np.rint(fx * splat_m / z), 0, m).astype(np.int64)
    flat = v * W + u
    # one min-depth image per splat size, widened by a minimum filter of that size
    for hh in np.unique(half):
        s = half == hh
        layer = np.full(H * W, np.inf, np.float32)
        np.minimum.at(layer, flat[s], z[s])
        layer = layer.reshape(H, W)
        if hh > 0:
            layer = ndimage.minimum_filter(layer, size=2 * hh + 1, mode="constant", cval=np.inf)
        np.minimum(out, layer, out=out)
    return out[m:m + h, m:m + w].astype(np.float64)


def visible_in_depth_map(depth_map: np.ndarray, uv: np.ndarray, depth: np.ndarray,
                         tol_m: float = 0.1, tol_rel: float = 0.02) -> np.ndarray:
    """Truth visibility: a point (uv, depth) is visible when it lies in the image and one of the 4
    pixels around its projection shows a surface no nearer than ``depth - tol`` (the pixel footprint
    and edges make one pixel too strict). NaN depth (sky) hides nothing."""
    h, w = depth_map.shape
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    z = np.asarray(depth, np.float64).reshape(-1)
    out = np.zeros(len(uv), bool)
    inside = np.isfinite(uv).all(1) & (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) \
        & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
    if not inside.any():
        return out
    dm = np.where(np.isfinite(depth_map), depth_map, np.inf)
    u0 = np.floor(uv[inside, 0]).astype(np.int64)
    v0 = np.floor(uv[inside, 1]).astype(np.int64)
    best = np.full(len(u0), -np.inf)
    for dv in (0, 1):
        for du in (0, 1):
            uu = np.clip(u0 + du, 0, w - 1)
            vv = np.clip(v0 + dv, 0, h - 1)
            best = np.maximum(best, dm[vv, uu])
    zi = z[inside]
    out[inside] = best >= zi - (tol_m + tol_rel * zi)
    return out


def level_rotation(T_ned_submap: np.ndarray) -> np.ndarray:
    """Rotation from submap axes to gravity-aligned ENU axes (x east, y north, z up)."""
    return R_ENU_NED @ np.asarray(T_ned_submap, np.float64)[:3, :3]


def extract_volumes(points: np.ndarray, tree, centre_index: np.ndarray, radius: float,
                    num_points: int, rotation: np.ndarray, seed_keys: list) -> tuple[np.ndarray, np.ndarray]:
    """Volumes (K, num_points, 3) float32 and their real point counts (K,).

    For keypoint ``centre_index[k]`` (a row of ``points``): every other point within ``radius``,
    centred on the keypoint and rotated by ``rotation``; more than ``num_points`` are subsampled
    without replacement with the seed ``seed_keys[k]``; fewer are zero-padded at the end.
    """
    pts = np.asarray(points, np.float64)
    out = np.zeros((len(centre_index), num_points, 3), np.float32)
    counts = np.zeros(len(centre_index), np.int64)
    if len(centre_index) == 0:
        return out, counts
    lists = tree.query_ball_point(pts[centre_index], radius)
    for k, (c, nb) in enumerate(zip(centre_index, lists)):
        nb = np.sort(np.asarray(nb, np.int64))
        nb = nb[nb != c]
        if len(nb) > num_points:
            g = np.random.default_rng(derive_seed(*seed_keys[k]))
            nb = np.sort(g.choice(nb, num_points, replace=False))
        local = (pts[nb] - pts[c]) @ rotation.T
        out[k, :len(nb)] = local.astype(np.float32)
        counts[k] = len(nb)
    return out, counts


# =================================================================================== one submap
#: Rejection counters of one submap (summed over the report). "candidates" are keypoint-frame
#: projections at the observation rules, SIFT keypoints at the SIFT rules, tracks at the track rules.
COUNTERS = (
    "frames", "frames_rejected_motion", "frames_without_sift",
    "iss_keypoints", "iss_rejected_volume",
    "sift_keypoints", "sift_rejected_scale", "sift_rejected_bounds", "sift_usable",
    "projections", "projections_outside_image", "projections_occluded", "projections_no_sift_3px",
    "candidate_observations",
    "tracks", "tracks_rejected_views", "tracks_rejected_suppression_3d",
    "observations_rejected_suppression_2d", "tracks_emptied_by_suppression_2d",
    "pairs", "volumes",
)


@dataclass
class SubmapMining:
    """What :func:`mine_submap` found in one submap (arrays described in :mod:`mmn.dataset`)."""

    run: str
    submap: int
    counts: dict
    keypoints: np.ndarray          # structured, one row per kept track (volume)
    pairs: np.ndarray              # structured, one row per observation (patch)
    patches: np.ndarray            # (P, 3, S, S) uint8
    volumes: np.ndarray            # (M, num_points, 3) float32
    precision: dict                # {"occlusion_on": {...}, "occlusion_off": {...}} or {}
    test: dict | None = None       # test-time data (see mine_submap)
    skipped: str | None = None     # why nothing was mined (no ISS keypoints...)
    candidates: dict | None = None  # every in-image projection and its fate (keep_candidates=True)


KEYPOINT_DTYPE = np.dtype([
    ("iss_index", "<i8"),          # row of the map point in the ground-removed submap
    ("position", "<f8", (3,)),     # submap frame (INS)
    ("position_world", "<f8", (3,)),  # NED world frame (INS origin)
    ("position_true", "<f8", (3,)),   # true submap frame (synthetic worlds; NaN otherwise)
    ("label", "u1"),               # true class of the map point (255 unknown)
    ("num_points", "<i4"),         # real points in the volume (the rest is zero padding)
    ("num_views", "<i4"),          # frames in which the track was observed (before 2D suppression)
    ("cameras", "u1"),             # bit c set: observed by camera c
])

PAIR_DTYPE = np.dtype([
    ("keypoint", "<i4"),           # row in the submap's keypoints / volumes
    ("camera", "u1"),              # index into the dataset's camera list
    ("timestamp", "<i8"),
    ("frame", "<i4"),              # index of the frame among the submap's kept frames
    ("xy", "<f8", (2,)),           # SIFT keypoint (undistorted image, pixel centres at integers)
    ("scale", "<f4"),              # sigma / 1.6
    ("orientation", "<f4"),        # degrees
    ("response", "<f4"),
    ("side", "<f4"),               # patch side (px) in the image
    ("match_px", "<f4"),           # distance between the projection and the SIFT keypoint
    ("correct", "i1"),             # truth: 1 correct, 0 wrong, -1 unknown (no ground truth)
    ("true_error_px", "<f4"),      # truth: distance of the true projection to the keypoint (NaN)
    ("visible", "i1"),             # truth: 1 visible, 0 occluded, -1 unknown
])

QUERY_DTYPE = np.dtype([
    ("camera", "u1"), ("timestamp", "<i8"), ("frame", "<i4"),
    ("T_submap_camera", "<f8", (4, 4)),        # from the INS
    ("T_submap_camera_true", "<f8", (4, 4)),   # true pose in the TRUE submap frame (NaN if unknown)
    ("first_keypoint", "<i8"), ("num_keypoints", "<i4"),
])

QUERY_KEYPOINT_DTYPE = np.dtype([
    ("query", "<i4"), ("xy", "<f8", (2,)), ("scale", "<f4"), ("orientation", "<f4"),
    ("response", "<f4"), ("side", "<f4"),
])

GT_PAIR_DTYPE = np.dtype([
    ("keypoint", "<i8"),          # row in the submap's query keypoints
    ("volume", "<i4"),            # row in the submap's test volumes
    ("match_px", "<f4"),
    ("correct", "i1"),            # truth as for training pairs
])


class _Frames:
    """The kept frames of one submap (motion rule per camera) with their INS and true poses."""

    def __init__(self, lmap, index: int, config: MiningConfig, cameras: list[str], with_truth: bool):
        self.items = []
        entry = lmap.submaps[index]
        self.num_frames = 0
        self.rejected_motion = 0
        for ci, cam in enumerate(cameras):
            ts = np.asarray(entry["cameras"].get(cam, []), np.int64)
            if ts.size == 0:
                continue
            T = lmap.camera_poses(index, cam, ts)
            keep = select_frames(T, config.min_rotation_deg, config.min_translation_m)
            self.num_frames += len(ts)
            self.rejected_motion += int((~keep).sum())
            T_true = lmap.camera_poses(index, cam, ts[keep], true=True) if with_truth else None
            for j, k in enumerate(np.flatnonzero(keep)):
                self.items.append({"camera": ci, "camera_name": cam, "timestamp": int(ts[k]),
                                   "T": T[k], "T_true": None if T_true is None else T_true[j]})


def _project(model, T_submap_camera: np.ndarray, points: np.ndarray, image_size):
    """Submap points -> (uv, depth, visible) with the camera model (float64, the kit's in-image rule:
    :meth:`mmn.robotcar.CameraModel.project`)."""
    pc = (np.asarray(points, np.float64) - T_submap_camera[:3, 3]) @ T_submap_camera[:3, :3]
    return model.project(pc, image_size)


def _project_fast(model, T_submap_camera: np.ndarray, points_T: np.ndarray):
    """Many points (3, N) float32 -> (uv (N, 2), depth (N,)) with one 3x4 pinhole matrix: the
    z-buffer projects the whole submap into every frame, so this path avoids (N, 3) temporaries."""
    T_image_submap = invert_se3(model.G_camera_image) @ invert_se3(T_submap_camera)
    P = (model.K @ T_image_submap[:3]).astype(np.float32)
    q = P[:, :3] @ points_T + P[:, 3:]
    z = q[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([q[0] / z, q[1] / z], axis=1)
    return uv, z


def mine_submap(lmap, index: int, config: MiningConfig | None = None, truth=None, test: bool = False,
                cameras: list[str] | None = None, keep_candidates: bool = False,
                show_progress: bool | None = None) -> SubmapMining:
    """Mine submap ``index`` of a :class:`mmn.lidar_map.LidarMap`.

    ``truth`` (the world's :class:`mmn.world.GroundTruth` of the run, or None for real data) enables
    the precision measurement; ``test`` also produces the test-time data of Sec. IV-C;
    ``keep_candidates`` returns every in-image projection with the rule that decided it (for figures:
    ``result.candidates``). Never raises on a submap without keypoints or a frame without SIFT
    keypoints: they are counted and skipped (with an :class:`mmn.errors.MMNWarning`).
    """
    from scipy.spatial import cKDTree

    cfg = config or MiningConfig()
    run_name = lmap.run
    counts = {k: 0 for k in COUNTERS}
    sm = lmap.load_submap(index)
    run = lmap.robotcar_run()
    cameras = list(cameras or run.cameras)
    has_truth = truth is not None and sm.true_points is not None and sm.origin_true is not None
    frames = _Frames(lmap, index, cfg, cameras, has_truth)
    counts["frames"] = frames.num_frames
    counts["frames_rejected_motion"] = frames.rejected_motion

    # ---- 3D keypoints and their volumes
    pts = sm.points.astype(np.float64)
    kp3 = iss_keypoints(pts, test_iss_config(cfg) if test else cfg.iss)
    counts["iss_keypoints"] = len(kp3)
    if len(kp3) == 0:
        warnings.warn(f"{lmap.path / lmap.submaps[index]['file']}: submap {index} of {run_name} has "
                      "no ISS keypoints; skipped", MMNWarning, stacklevel=2)
        out = _empty_result(run_name, sm.id, cfg, counts)
        out.skipped = "no ISS keypoints"
        if test:
            out.test = _empty_test(cfg)
        return out
    tree = cKDTree(pts)
    nvol = np.asarray(tree.query_ball_point(kp3.positions, cfg.volume_radius_m, return_length=True)) - 1
    has_volume = nvol >= cfg.min_volume_points
    counts["iss_rejected_volume"] = int((~has_volume).sum())
    cand = np.flatnonzero(has_volume)              # candidate keypoints (rows of kp3)
    cand_pos = kp3.positions[cand]
    cand_true = sm.true_points[kp3.index[cand]].astype(np.float64) if has_truth else None
    # the occluders: every map point, ground included (the ground hides what lies behind a slope)
    occluders_T = np.ascontiguousarray(
        (np.concatenate([sm.points, sm.ground_points]) if sm.ground_points is not None
         else sm.points).T, dtype=np.float32)

    # ---- every kept frame: SIFT, projections, occlusion, nearest SIFT
    sift = cfg.sift.create()
    models = {c: run.camera_model(c) for c in cameras}
    masks: dict = {}
    images: dict = {}
    frame_sift = []       # per frame: (usable SIFT keypoints, their patch sides)
    proj = []             # per frame: every in-image projection of a candidate keypoint
    radius = max(cfg.match_radius_px, cfg.test_match_radius_px) if test else cfg.match_radius_px
    bar = progress(frames.items, desc=f"frames of {run_name} {index}", leave=False,
                   disable=True if show_progress is False else None)
    for fi, fr in enumerate(bar):
        cam = fr["camera_name"]
        model = models[cam]
        img = run.image(cam, fr["timestamp"])
        shape = img.shape[:2]
        if cam not in masks:
            masks[cam] = valid_pixel_mask(model, shape)
        kp2 = sift_keypoints(img, mask=masks[cam], detector=sift)
        counts["sift_keypoints"] += len(kp2)
        if len(kp2) == 0:
            counts["frames_without_sift"] += 1
            warnings.warn(f"{run.image_path(cam, fr['timestamp'])}: no SIFT keypoints; frame skipped",
                          MMNWarning, stacklevel=2)
        side = patch_sides(kp2.scale, model.fx, cfg)
        ok_scale = kp2.scale <= cfg.max_scale
        ok_bounds = patches_in_bounds(kp2.xy, side, shape)
        counts["sift_rejected_scale"] += int((~ok_scale).sum())
        counts["sift_rejected_bounds"] += int((ok_scale & ~ok_bounds).sum())
        usable = ok_scale & ok_bounds
        if test and cfg.test_min_patch_variance > 0 and usable.any():
            var = grey_variance(img, kp2.xy[usable], side[usable])
            low = np.flatnonzero(usable)[var <= cfg.test_min_patch_variance]
            usable[low] = False
            counts["sift_rejected_variance"] = counts.get("sift_rejected_variance", 0) + len(low)
        kpu = kp2.subset(usable)
        counts["sift_usable"] += len(kpu)
        frame_sift.append((kpu, side[usable]))
        images[fi] = img

        uv, z, vis = _project(model, fr["T"], cand_pos, shape)
        vis &= z > cfg.min_depth_m
        counts["projections"] += len(cand)
        counts["projections_outside_image"] += int((~vis).sum())
        vi = np.flatnonzero(vis)
        zb = np.full(len(vi), np.inf)
        if len(vi):
            puv, pz = _project_fast(model, fr["T"], occluders_T)
            zbuf = depth_buffer(puv, pz, shape, model.fx, cfg.occlusion_splat_m,
                                cfg.occlusion_max_splat_px, cfg.min_depth_m)
            zb = zbuffer_depth_at(zbuf, uv[vi])
        occ = is_occluded(zb, z[vi], cfg.occlusion_margin_m, cfg.occlusion_margin_rel)
        s_idx, s_dist = nearest_within(uv[vi], kpu.xy, radius)
        counts["projections_occluded"] += int((occ if cfg.occlusion else np.zeros_like(occ)).sum())
        counts["projections_no_sift_3px"] += int(((~occ if cfg.occlusion else True)
                                                  & ~(s_dist <= cfg.match_radius_px)).sum())
        r2 = None if cfg.suppression_2d_px is None else cfg.suppression_2d_px * pixel_scale(model.fx)
        safe = np.maximum(s_idx, 0)
        proj.append({"frame": np.full(len(vi), fi, np.int64), "cand": vi, "uv": uv[vi], "depth": z[vi],
                     "zbuf_depth": zb, "occluded": occ, "sift": s_idx, "dist": s_dist,
                     "xy": kpu.xy[safe] if len(kpu) else np.zeros((len(vi), 2)),
                     "response": kpu.response[safe] if len(kpu) else np.zeros(len(vi)),
                     "radius_2d": np.full(len(vi), np.nan if r2 is None else r2)})
    allp = _concat(proj)
    cat = {k: v[allp["sift"] >= 0] for k, v in allp.items()}      # projections with a SIFT nearby

    # ---- truth for every matched projection (frames with matches only)
    n = len(cat["frame"])
    cat["truth_ok"] = np.full(n, -1, np.int8)
    cat["truth_err"] = np.full(n, np.nan)
    cat["truth_vis"] = np.full(n, -1, np.int8)
    if has_truth and n:
        for fi in np.unique(cat["frame"]):
            fr = frames.items[fi]
            r = np.flatnonzero(cat["frame"] == fi)
            model = models[fr["camera_name"]]
            dmap = truth.image_depth(fr["camera_name"], fr["timestamp"])
            uvt, zt, _ = _project(model, fr["T_true"], cand_true[cat["cand"][r]], dmap.shape)
            vis_t = visible_in_depth_map(dmap, uvt, zt, cfg.truth_depth_tol_m, cfg.truth_depth_tol_rel)
            err = np.linalg.norm(uvt - cat["xy"][r], axis=1)
            cat["truth_err"][r] = err
            cat["truth_vis"][r] = vis_t
            cat["truth_ok"][r] = (vis_t & (err <= cfg.truth_radius_px)).astype(np.int8)

    # ---- tracks and suppression, with the occlusion test and without it
    within = cat["dist"] <= cfg.match_radius_px
    variants = {name: select_observations(cat, np.flatnonzero(within & ~cat["occluded"]) if use_occ
                                          else np.flatnonzero(within), cand_pos, cfg)
                for name, use_occ in (("occlusion_on", True), ("occlusion_off", False))}
    chosen = variants["occlusion_on" if cfg.occlusion else "occlusion_off"]
    counts.update(chosen["counts"])
    counts["candidate_observations"] = int((within & ~cat["occluded"]).sum() if cfg.occlusion
                                           else within.sum())
    precision = {}
    if has_truth:
        for name, var in variants.items():
            precision[name] = precision_summary(cat, var["rows"], cfg)
        precision["candidates"] = precision_summary(
            cat, np.flatnonzero(within & ~cat["occluded"]) if cfg.occlusion else np.flatnonzero(within), cfg)

    # ---- outputs: volumes, patches, index rows
    rows, tracks = chosen["rows"], chosen["tracks"]
    track_row = np.full(len(cand), -1, np.int64)
    track_row[tracks] = np.arange(len(tracks))
    rows = rows[np.lexsort((cat["frame"][rows], track_row[cat["cand"][rows]]))]   # by track, frame
    rot = level_rotation(sm.origin)
    keypoints, volumes = _volumes(kp3, cand, tracks, chosen["views"], pts, tree, rot, sm, cfg, run_name,
                                  cand_true)
    cam_bits = np.zeros(len(cand), np.int64)
    np.bitwise_or.at(cam_bits, cat["cand"][rows],
                     np.left_shift(1, np.array([frames.items[f]["camera"] for f in cat["frame"][rows]],
                                               np.int64)))
    keypoints["cameras"] = cam_bits[tracks]

    pairs = np.zeros(len(rows), PAIR_DTYPE)
    pairs["keypoint"] = track_row[cat["cand"][rows]]
    pairs["frame"] = cat["frame"][rows]
    pairs["camera"] = [frames.items[f]["camera"] for f in pairs["frame"]]
    pairs["timestamp"] = [frames.items[f]["timestamp"] for f in pairs["frame"]]
    for p, r in enumerate(rows):
        kpu, sides = frame_sift[int(cat["frame"][r])]
        sidx = int(cat["sift"][r])
        pairs[p]["xy"] = kpu.xy[sidx]
        pairs[p]["scale"] = kpu.scale[sidx]
        pairs[p]["orientation"] = kpu.orientation[sidx]
        pairs[p]["response"] = kpu.response[sidx]
        pairs[p]["side"] = sides[sidx]
    pairs["match_px"] = cat["dist"][rows]
    pairs["correct"] = cat["truth_ok"][rows]
    pairs["true_error_px"] = cat["truth_err"][rows]
    pairs["visible"] = cat["truth_vis"][rows]
    patches = np.zeros((len(rows), 3, cfg.patch_size, cfg.patch_size), np.uint8)
    for fi in np.unique(pairs["frame"]):
        sel = np.flatnonzero(pairs["frame"] == fi)
        patches[sel] = crop_patches(images[fi], pairs["xy"][sel], pairs["side"][sel], cfg.patch_size)
    counts["pairs"] = len(pairs)
    counts["volumes"] = len(keypoints)

    result = SubmapMining(run_name, int(sm.id), counts, keypoints, pairs, patches, volumes, precision)
    if test:
        result.test = _test_data(cat, frames, frame_sift, kp3, cand, cand_true, pts, tree, rot, sm, cfg,
                                 run_name)
    if keep_candidates:
        matched = allp["sift"] >= 0
        for k in ("truth_ok", "truth_err", "truth_vis"):
            full = np.full(len(allp["frame"]), np.nan if k == "truth_err" else -1, cat[k].dtype)
            full[matched] = cat[k]
            allp[k] = full
        allp["status"] = _status(allp, cat, chosen, cfg, len(cand))
        allp["keypoint_positions"] = cand_pos
        allp["frames"] = [{k: fr[k] for k in ("camera_name", "timestamp")} for fr in frames.items]
        allp["keypoint_rows"] = cand
        result.candidates = allp
    return result


#: Codes of ``result.candidates["status"]`` (one per in-image projection, the first rule that failed).
STATUS = ("accepted", "occluded", "no_sift_3px", "too_few_views", "suppressed_3d", "suppressed_2d")


def _status(allp: dict, cat: dict, chosen: dict, cfg: MiningConfig, num_cand: int) -> np.ndarray:
    status = np.full(len(allp["frame"]), STATUS.index("no_sift_3px"), np.int8)
    matched = allp["dist"] <= cfg.match_radius_px
    occ = allp["occluded"] & cfg.occlusion
    status[occ] = STATUS.index("occluded")
    ok = matched & ~occ
    views = chosen["views"]
    enough = views[allp["cand"]] >= cfg.min_views
    status[ok & ~enough] = STATUS.index("too_few_views")
    tracks = np.zeros(num_cand, bool)
    tracks[chosen["tracks_after_3d"]] = True
    status[ok & enough & ~tracks[allp["cand"]]] = STATUS.index("suppressed_3d")
    kept = set(zip(cat["frame"][chosen["rows"]].tolist(), cat["cand"][chosen["rows"]].tolist()))
    in_kept = np.array([(f, c) in kept for f, c in zip(allp["frame"].tolist(), allp["cand"].tolist())],
                       bool)
    status[ok & enough & tracks[allp["cand"]] & ~in_kept] = STATUS.index("suppressed_2d")
    status[in_kept] = STATUS.index("accepted")
    return status


def _concat(parts: list[dict]) -> dict:
    keys = ("frame", "cand", "uv", "depth", "zbuf_depth", "occluded", "sift", "dist", "xy", "response",
            "radius_2d")
    if not parts:
        return {"frame": np.zeros(0, np.int64), "cand": np.zeros(0, np.int64), "uv": np.zeros((0, 2)),
                "depth": np.zeros(0), "zbuf_depth": np.zeros(0), "occluded": np.zeros(0, bool),
                "sift": np.zeros(0, np.int64), "dist": np.zeros(0), "xy": np.zeros((0, 2)),
                "response": np.zeros(0), "radius_2d": np.zeros(0)}
    return {k: np.concatenate([p[k] for p in parts]) for k in keys}


def zbuffer_depth_at(zbuf: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """The z-buffer's depth at the pixel nearest to each projection (inf where nothing projects)."""
    h, w = zbuf.shape
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    if len(uv) == 0:
        return np.zeros(0)
    u = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, w - 1)
    v = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, h - 1)
    return zbuf[v, u]


def is_occluded(zbuf_depth: np.ndarray, depth: np.ndarray, margin_m: float, margin_rel: float) -> np.ndarray:
    """A projection is occluded when the z-buffer shows a surface more than ``margin_m +
    margin_rel * depth`` in front of it (the margin keeps a keypoint's own surface from hiding it)."""
    z = np.asarray(depth, np.float64)
    return np.asarray(zbuf_depth, np.float64) < z - (margin_m + margin_rel * z)


def precision_summary(cat: dict, rows: np.ndarray, cfg: MiningConfig) -> dict:
    """Correct / total of observations ``rows`` against the truth, and why the others are wrong."""
    ok = cat["truth_ok"][rows]
    return {"pairs": int(len(rows)), "correct": int((ok == 1).sum()),
            "precision": float((ok == 1).mean()) if len(rows) else None,
            "occluded_in_truth": int((cat["truth_vis"][rows] == 0).sum()),
            "visible_but_over_3px": int(((cat["truth_vis"][rows] == 1)
                                         & (cat["truth_err"][rows] > cfg.truth_radius_px)).sum()),
            # how many of those are boundary cases: within one more pixel
            "visible_within_4px": int(((cat["truth_vis"][rows] == 1)
                                       & (cat["truth_err"][rows] <= cfg.truth_radius_px + 1.0)).sum())}


def track_priority(cat: dict, rows: np.ndarray, num_tracks: int, cfg: MiningConfig) -> np.ndarray:
    """Who wins the 3D suppression (the paper does not say). ``"margin"``: the sum over a track's
    observations of ``match_radius_px - distance`` -- more views and tighter matches (on the tiny
    world a little more precise, for a few fewer pairs, than ``"views"``, the number of views
    alone)."""
    track = cat["cand"][rows]
    if cfg.track_priority == "views":
        return count_views(track, cat["frame"][rows], num_tracks).astype(np.float64)
    score = np.zeros(num_tracks)
    np.add.at(score, track, cfg.match_radius_px - cat["dist"][rows])
    return score


def select_observations(cat: dict, rows: np.ndarray, cand_pos: np.ndarray, cfg: MiningConfig) -> dict:
    """Tracks (>= ``min_views`` frames), 3D suppression, then per-frame 2D suppression on the
    candidate observations ``rows`` of ``cat`` (arrays ``frame``, ``cand``, ``xy``, ``response``,
    ``radius_2d``). Returns the kept rows and tracks, the views per candidate and rejection counts."""
    counts = {}
    views = count_views(cat["cand"][rows], cat["frame"][rows], len(cand_pos))
    observed = views > 0
    enough = views >= cfg.min_views
    counts["tracks"] = int(observed.sum())
    counts["tracks_rejected_views"] = int((observed & ~enough).sum())
    t = np.flatnonzero(enough)
    keep3 = greedy_suppression(cand_pos[t], track_priority(cat, rows, len(cand_pos), cfg)[t],
                               cfg.suppression_3d_m)
    counts["tracks_rejected_suppression_3d"] = int((~keep3).sum())
    tracks3 = t[keep3]
    rows = rows[np.isin(cat["cand"][rows], tracks3)]
    keep = np.zeros(len(rows), bool)
    frames_of = cat["frame"][rows]
    for fi in np.unique(frames_of):
        sel = np.flatnonzero(frames_of == fi)
        r2 = cat["radius_2d"][rows[sel[0]]]
        keep[sel] = greedy_suppression(cat["xy"][rows[sel]], cat["response"][rows[sel]],
                                       None if not np.isfinite(r2) else float(r2))
    counts["observations_rejected_suppression_2d"] = int((~keep).sum())
    rows = rows[keep]
    tracks = np.unique(cat["cand"][rows])
    counts["tracks_emptied_by_suppression_2d"] = int(len(tracks3) - len(tracks))
    return {"rows": rows, "tracks": tracks, "tracks_after_3d": tracks3, "views": views, "counts": counts}


def _volumes(kp3, cand, tracks, views, pts, tree, rot, sm, cfg, run_name, cand_true):
    """Keypoint table and volumes of candidate rows ``tracks``."""
    kp_rows = cand[tracks]
    seeds = [(cfg.seed, "volume", run_name, int(sm.id), int(kp3.index[r])) for r in kp_rows]
    volumes, npts = extract_volumes(pts, tree, kp3.index[kp_rows], cfg.volume_radius_m,
                                    cfg.volume_points, rot, seeds)
    keypoints = np.zeros(len(kp_rows), KEYPOINT_DTYPE)
    keypoints["iss_index"] = kp3.index[kp_rows]
    keypoints["position"] = kp3.positions[kp_rows]
    keypoints["position_world"] = kp3.positions[kp_rows] @ sm.origin[:3, :3].T + sm.origin[:3, 3]
    keypoints["position_true"] = cand_true[tracks] if cand_true is not None else np.nan
    keypoints["label"] = sm.labels[kp3.index[kp_rows]]
    keypoints["num_points"] = npts
    keypoints["num_views"] = views[tracks]
    return keypoints, volumes


def _test_data(cat, frames, frame_sift, kp3, cand, cand_true, pts, tree, rot, sm, cfg, run_name) -> dict:
    """Sec. IV-C: all usable SIFT of every kept frame, all ISS volumes, and the ground-truth pairs."""
    queries = np.zeros(len(frames.items), QUERY_DTYPE)
    qkp = []
    first = 0
    for fi, fr in enumerate(frames.items):
        kpu, sides = frame_sift[fi]
        queries[fi] = (fr["camera"], fr["timestamp"], fi, fr["T"],
                       fr["T_true"] if fr["T_true"] is not None else np.full((4, 4), np.nan),
                       first, len(kpu))
        a = np.zeros(len(kpu), QUERY_KEYPOINT_DTYPE)
        a["query"] = fi
        a["xy"] = kpu.xy
        a["scale"] = kpu.scale
        a["orientation"] = kpu.orientation
        a["response"] = kpu.response
        a["side"] = sides
        qkp.append(a)
        first += len(kpu)
    qkp = np.concatenate(qkp) if qkp else np.zeros(0, QUERY_KEYPOINT_DTYPE)
    # ground truth: nearest usable SIFT within test_match_radius_px of the projection (occluded
    # projections dropped when the configuration tests occlusion), keypoints seen in
    # >= test_min_views frames
    keep = cat["dist"] <= cfg.test_match_radius_px
    if cfg.occlusion:
        keep &= ~cat["occluded"]
    rows = np.flatnonzero(keep)
    views = count_views(cat["cand"][rows], cat["frame"][rows], len(cand))
    rows = rows[views[cat["cand"][rows]] >= cfg.test_min_views]
    keypoints, volumes = _volumes(kp3, cand, np.arange(len(cand)), views, pts, tree, rot, sm, cfg,
                                  run_name, cand_true)
    gt_pairs = np.zeros(len(rows), GT_PAIR_DTYPE)
    gt_pairs["keypoint"] = queries["first_keypoint"][cat["frame"][rows]] + cat["sift"][rows]
    gt_pairs["volume"] = cat["cand"][rows]
    gt_pairs["match_px"] = cat["dist"][rows]
    gt_pairs["correct"] = cat["truth_ok"][rows]
    gt_pairs = gt_pairs[np.lexsort((gt_pairs["volume"], gt_pairs["keypoint"]))]
    return {"queries": queries, "query_keypoints": qkp, "keypoints": keypoints, "volumes": volumes,
            "gt_pairs": gt_pairs}


def _empty_test(cfg: MiningConfig) -> dict:
    return {"queries": np.zeros(0, QUERY_DTYPE), "query_keypoints": np.zeros(0, QUERY_KEYPOINT_DTYPE),
            "keypoints": np.zeros(0, KEYPOINT_DTYPE),
            "volumes": np.zeros((0, cfg.volume_points, 3), np.float32),
            "gt_pairs": np.zeros(0, GT_PAIR_DTYPE)}


def _empty_result(run: str, submap: int, cfg: MiningConfig, counts: dict) -> SubmapMining:
    return SubmapMining(run, submap, counts, np.zeros(0, KEYPOINT_DTYPE), np.zeros(0, PAIR_DTYPE),
                        np.zeros((0, 3, cfg.patch_size, cfg.patch_size), np.uint8),
                        np.zeros((0, cfg.volume_points, 3), np.float32), {})


def class_names(labels: np.ndarray) -> list[str]:
    """Class name per label id (``unknown`` for 255)."""
    return [classes.NAMES[int(x)] if int(x) < len(classes.NAMES) else "unknown" for x in labels]


# ======================================================================================= figures
STATUS_COLOURS = {"accepted": "lime", "occluded": "magenta", "no_sift_3px": "grey",
                  "too_few_views": "orange", "suppressed_3d": "cyan", "suppressed_2d": "yellow"}


def busiest_frame(result: SubmapMining) -> int:
    """The kept frame with the most accepted observations (a good frame to look at)."""
    c = result.candidates
    if c is None or not len(c["frame"]):
        return 0
    acc = c["status"] == STATUS.index("accepted")
    counts = np.bincount(c["frame"][acc], minlength=len(c["frames"]))
    return int(np.argmax(counts)) if counts.any() else int(np.bincount(c["frame"]).argmax())


def plot_candidates(result: SubmapMining, frame: int, image: np.ndarray, ax=None, legend: bool = True):
    """Every 3D keypoint projected into one frame (INS pose), coloured by the rule that decided it
    (needs ``mine_submap(..., keep_candidates=True)``)."""
    import matplotlib.pyplot as plt

    c = result.candidates
    if c is None:
        raise ConfigError("mine the submap with keep_candidates=True to plot its candidates")
    if ax is None:
        _, ax = plt.subplots(figsize=(7, 7))
    ax.imshow(image)
    sel = c["frame"] == frame
    for code, name in enumerate(STATUS):
        s = sel & (c["status"] == code)
        if s.any():
            marker = "o" if name == "accepted" else "x"
            ax.scatter(c["uv"][s, 0], c["uv"][s, 1], s=30 if name == "accepted" else 14, marker=marker,
                       facecolors="none" if marker == "o" else STATUS_COLOURS[name],
                       edgecolors=STATUS_COLOURS[name] if marker == "o" else None,
                       linewidths=1.2, label=f"{name.replace('_', ' ')} ({int(s.sum())})")
    fr = c["frames"][frame]
    ax.set_title(f"{result.run} submap {result.submap}: {fr['camera_name']} {fr['timestamp']}", fontsize=9)
    ax.set_xlim(-0.5, image.shape[1] - 0.5)
    ax.set_ylim(image.shape[0] - 0.5, -0.5)
    ax.set_axis_off()
    if legend:
        ax.legend(loc="lower left", fontsize=7, framealpha=0.8)
    return ax


def plot_rejections(counts: dict, ax=None):
    """The funnel of the mining: the share of the candidates each rule saw that it rejected (a
    linear scale, so 2 % looks like 2 %), with the counts beside each bar."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(8, 4))
    rows = [("ISS keypoints", counts["iss_keypoints"], counts["iss_rejected_volume"], "< 100 points in 1 m"),
            ("SIFT keypoints", counts["sift_keypoints"], counts["sift_rejected_scale"], "scale > threshold"),
            ("SIFT (scale ok)", counts["sift_keypoints"] - counts["sift_rejected_scale"],
             counts["sift_rejected_bounds"], "patch out of image"),
            ("projections in view", counts["projections"] - counts["projections_outside_image"],
             counts["projections_occluded"], "occluded (z-buffer)"),
            ("projections visible", counts["projections"] - counts["projections_outside_image"]
             - counts["projections_occluded"], counts["projections_no_sift_3px"], "no SIFT within 3 px"),
            ("tracks", counts["tracks"], counts["tracks_rejected_views"], "too few views"),
            ("tracks (enough views)", counts["tracks"] - counts["tracks_rejected_views"],
             counts["tracks_rejected_suppression_3d"], "3D suppression"),
            ("observations kept", counts["pairs"] + counts["observations_rejected_suppression_2d"],
             counts["observations_rejected_suppression_2d"], "2D suppression")]
    y = np.arange(len(rows))[::-1]
    total = np.array([r[1] for r in rows], float)
    rej = np.array([r[2] for r in rows], float)
    share = np.divide(rej, total, out=np.zeros_like(rej), where=total > 0)
    ax.barh(y, np.ones_like(share), color="0.9", label="kept")
    ax.barh(y, share, color="tab:red", alpha=0.75, label="rejected")
    for yy, r, f in zip(y, rows, share):
        ax.text(1.01, yy, f"{100 * f:.1f} %: {r[2]:,} of {r[1]:,} ({r[3]})", va="center", fontsize=8)
    ax.set_yticks(y, [r[0] for r in rows])
    ax.set_xlim(0, 1)
    ax.set_xlabel("share of what the rule saw that it rejected")
    ax.legend(loc="lower right", fontsize=8)
    return ax


def sweep(world, configs: dict, submaps: list[tuple[str, int]]) -> list[dict]:
    """Mine the same submaps with several configurations (``{label: MiningConfig}``) and compare:
    pairs, volumes, ISS keypoints with a volume (the test-time database) and the precision."""
    maps, truths = {}, {}
    rows = []
    bar = progress(total=len(configs) * len(submaps), desc="sweep")
    for label, cfg in configs.items():
        acc = {"label": label, "pairs": 0, "volumes": 0, "iss_with_volume": 0, "correct": 0, "known": 0}
        for run, k in submaps:
            bar.update(1)
            if run not in maps:
                maps[run] = load_map(world.path / "maps" / run)
                truths[run] = world.truth(run)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", MMNWarning)
                r = mine_submap(maps[run], k, cfg, truth=truths[run], show_progress=False)
            acc["pairs"] += len(r.pairs)
            acc["volumes"] += len(r.keypoints)
            acc["iss_with_volume"] += r.counts["iss_keypoints"] - r.counts["iss_rejected_volume"]
            acc["correct"] += int((r.pairs["correct"] == 1).sum())
            acc["known"] += int((r.pairs["correct"] >= 0).sum())
        acc["precision"] = acc["correct"] / acc["known"] if acc["known"] else float("nan")
        acc["submaps"] = len(submaps)
        rows.append(acc)
    bar.close()
    return rows
