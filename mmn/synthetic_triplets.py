"""Synthetic triplet data with a known answer: ``--data synthetic:N`` for smoke tests, benchmarks and
the trainer's own tests, without a generated world.

Each keypoint is a 3D primitive -- a wall with an edge, a corner, a pole, a blob -- sampled as the
volume (:func:`synthetic_volume`), and a ray-cast rendering of the same primitive from a random
viewpoint as its patch (:func:`synthetic_patch`). :class:`SyntheticTriplets` is a training set of
(patch, positive volume, negative volume); :class:`SyntheticRetrievalSet` a validation set with the
retrieval layout of :class:`mmn.dataset.RetrievalSet`. Everything is seeded per keypoint and view.

Example:
    >>> from mmn.synthetic_triplets import SyntheticTriplets
    >>> data = SyntheticTriplets(8, num_points=64, render=32)   # doctest: +SKIP
    >>> patch, pos, neg = data[0]                                # doctest: +SKIP
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .errors import ConfigError
from .utils import rng


class _Rect:
    """A planar rectangle ``origin + s a + t b`` (s, t in [0, 1]) with a fixed normal."""

    def __init__(self, origin, a, b, normal):
        self.o, self.a, self.b = (np.asarray(v, np.float64) for v in (origin, a, b))
        n = np.asarray(normal, np.float64)
        self.n = n / np.linalg.norm(n)
        self.area = float(np.linalg.norm(np.cross(self.a, self.b)))

    def sample(self, n, g):
        st = g.random((n, 2))
        return self.o + st[:, :1] * self.a + st[:, 1:] * self.b

    def intersect(self, origin, dirs):
        denom = dirs @ self.n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((self.o - origin) @ self.n) / denom
        p = origin + t[:, None] * dirs - self.o
        s = p @ self.a / (self.a @ self.a)
        u = p @ self.b / (self.b @ self.b)
        ok = (np.abs(denom) > 1e-9) & (t > 0) & (s >= 0) & (s <= 1) & (u >= 0) & (u <= 1)
        return np.where(ok, t, np.inf), np.broadcast_to(self.n, dirs.shape)


class _Pole:
    """A vertical cylinder (axis through ``centre`` (x, y), radius r, z in [z0, z1])."""

    def __init__(self, centre, radius, z0, z1):
        self.c, self.r, self.z0, self.z1 = np.asarray(centre, np.float64), float(radius), float(z0), float(z1)
        self.area = 2 * math.pi * self.r * (self.z1 - self.z0)

    def sample(self, n, g):
        phi = g.uniform(0, 2 * math.pi, n)
        return np.column_stack([self.c[0] + self.r * np.cos(phi), self.c[1] + self.r * np.sin(phi),
                                g.uniform(self.z0, self.z1, n)])

    def intersect(self, origin, dirs):
        o = origin[:2] - self.c
        a = (dirs[:, :2] ** 2).sum(1)
        b = 2 * dirs[:, :2] @ o
        c = o @ o - self.r ** 2
        disc = b * b - 4 * a * c
        sq = np.sqrt(np.maximum(disc, 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (-b - sq) / (2 * a)
        z = origin[2] + t * dirs[:, 2]
        ok = (disc > 0) & (t > 0) & (z >= self.z0) & (z <= self.z1)
        t = np.where(ok, t, np.inf)
        hit = origin + np.where(ok, t, 0)[:, None] * dirs
        normal = np.column_stack([(hit[:, :2] - self.c) / self.r, np.zeros(len(t))])
        return t, normal


class _Blob:
    """An ellipsoid (a tree crown, a bush): centre c, radii (rx, ry, rz)."""

    def __init__(self, centre, radii):
        self.c, self.radii = np.asarray(centre, np.float64), np.asarray(radii, np.float64)
        rx, ry, rz = self.radii
        p = 1.6  # Knud Thomsen's approximation of the ellipsoid's area
        self.area = 4 * math.pi * (((rx * ry) ** p + (rx * rz) ** p + (ry * rz) ** p) / 3) ** (1 / p)

    def sample(self, n, g):
        v = g.normal(size=(n, 3))
        return self.c + self.radii * v / np.linalg.norm(v, axis=1, keepdims=True)

    def intersect(self, origin, dirs):
        o = (origin - self.c) / self.radii
        d = dirs / self.radii
        a = (d * d).sum(1)
        b = 2 * d @ o
        c = o @ o - 1
        disc = b * b - 4 * a * c
        t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        ok = (disc > 0) & (t > 0)
        t = np.where(ok, t, np.inf)
        hit = origin + np.where(ok, t, 0)[:, None] * dirs
        normal = (hit - self.c) / self.radii ** 2
        return t, normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)


SYNTHETIC_KINDS = ("wall_edge", "corner", "pole", "blob")


def synthetic_scene(world_seed: int, keypoint: int):
    """The surfaces around one synthetic 3D keypoint (at the origin, z up, open side towards +x).

    A wall whose top edge is at the keypoint's height offset, an inside corner of some opening angle,
    a pole of some radius, or a blob; half of them with a horizontal ledge at some height. The
    parameters are continuous, so neighbouring keypoints can be hard to tell apart.
    """
    g = rng(world_seed, "synthetic-keypoint", keypoint)
    kind = SYNTHETIC_KINDS[g.integers(len(SYNTHETIC_KINDS))]
    top = g.uniform(-0.7, 0.7)
    surfaces = []
    if kind == "wall_edge":
        surfaces.append(_Rect([0, -2, -2], [0, 4, 0], [0, 0, 2 + top], [1, 0, 0]))
    elif kind == "corner":
        half = g.uniform(math.radians(35), math.radians(75))   # half the opening angle
        for sign in (-1, 1):
            d = np.array([-math.cos(half), sign * math.sin(half), 0.0])  # wall runs away from the camera
            normal = np.array([math.sin(half), sign * math.cos(half), 0.0])
            normal = normal if normal[0] > 0 else -normal
            surfaces.append(_Rect([0, 0, -2], 2 * d, [0, 0, 2 + top + 1], normal))
    elif kind == "pole":
        r = g.uniform(0.08, 0.45)
        surfaces.append(_Pole([-r, 0], r, -2, top + 1.2))
    else:
        r = g.uniform(0.35, 0.9)
        surfaces.append(_Blob([-r, 0, top * 0.5], [r, r * g.uniform(0.8, 1.25), r * g.uniform(0.6, 1.2)]))
    if g.random() < 0.5:
        ledge = g.uniform(-0.8, 0.8)
        depth = g.uniform(0.2, 0.7)
        surfaces.append(_Rect([0, -2, ledge], [depth, 0, 0], [0, 4, 0], [0, 0, 1]))
    density = g.uniform(150, 900)   # Lidar points per square metre: some volumes need padding
    return kind, surfaces, density, g.uniform(0, 2 * math.pi)


def synthetic_volume(world_seed: int, keypoint: int, num_points: int) -> np.ndarray:
    """(num_points, 3) float32: the scene's points within 1 m of the keypoint, centred on it, in a
    gravity-aligned frame of arbitrary heading; zero-padded when fewer (like the authors' data)."""
    _, surfaces, density, heading = synthetic_scene(world_seed, keypoint)
    g = rng(world_seed, "synthetic-volume", keypoint)
    pts = [s.sample(max(1, int(density * s.area)), g) for s in surfaces]
    pts = np.concatenate(pts)
    pts = pts[np.linalg.norm(pts, axis=1) <= 1.0]
    pts = pts + g.normal(0, 0.01, pts.shape)          # range noise
    if len(pts) > num_points:
        pts = pts[g.choice(len(pts), num_points, replace=False)]
    c, s = math.cos(heading), math.sin(heading)
    pts = pts @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    out = np.zeros((num_points, 3), np.float32)
    out[: len(pts)] = pts
    return out


def synthetic_patch(world_seed: int, keypoint: int, view: int, size: int = 128, render: int = 64) -> np.ndarray:
    """(3, size, size) uint8 RGB: a ray-cast view of the keypoint's scene from a random viewpoint.

    Camera 4-8 m away within +-50 deg of the open side, looking at the keypoint, random light and
    albedo (so colour carries no identity), shading by the surface normal, sensor noise. Ray cast at
    ``render`` x ``render`` and resized to ``size`` (4x fewer rays; the patch stays smooth).
    """
    import cv2

    size, out_size = render, size
    _, surfaces, _, _ = synthetic_scene(world_seed, keypoint)
    g = rng(world_seed, "synthetic-view", keypoint, view)
    dist, azim = g.uniform(4, 8), g.uniform(-math.radians(50), math.radians(50))
    cam = np.array([dist * math.cos(azim), dist * math.sin(azim), g.uniform(-0.8, 0.8)])
    fwd = -cam / np.linalg.norm(cam)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    focal = (size / 2) * np.linalg.norm(cam) / (1.2 * g.uniform(0.8, 1.25))  # patch ~ +-1.2 m (x scale)
    v, u = np.mgrid[0:size, 0:size] + 0.5 - size / 2
    dirs = fwd + (u.reshape(-1, 1) * right + v.reshape(-1, 1) * down) / focal
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    depth = np.full(len(dirs), np.inf)
    normal = np.zeros_like(dirs)
    albedo = np.zeros_like(dirs)
    for s in surfaces:
        t, n = s.intersect(cam, dirs)
        closer = t < depth
        depth[closer] = t[closer]
        normal[closer] = n[closer]
        albedo[closer] = g.uniform(0.35, 1.0, 3)
    light = np.array([g.uniform(-1, 1), g.uniform(-1, 1), g.uniform(0.3, 1.0)])
    light /= np.linalg.norm(light)
    n_dot = np.abs(normal @ light)   # two-sided surfaces
    hit = np.isfinite(depth)
    shade = albedo * (0.25 + 0.75 * n_dot)[:, None]
    sky = np.array(g.uniform(0.1, 0.9, 3)) * (1 - 0.3 * (v.reshape(-1) / size + 0.5))[:, None]
    img = np.where(hit[:, None], shade, sky).reshape(size, size, 3).astype(np.float32)
    if out_size != size:
        img = cv2.resize(img, (out_size, out_size), interpolation=cv2.INTER_LINEAR)
    img = img + g.normal(0, 0.03, img.shape).astype(np.float32)
    img = np.clip(img * 255, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img.transpose(2, 0, 1))


class SyntheticTriplets(torch.utils.data.Dataset):
    """A learnable in-memory stand-in for ``mmn.dataset.TripletDataset`` (same interface).

    ``num_triplets`` anchors: ``views`` patches of each of ``num_triplets // views`` keypoints; the
    positive is the anchor's volume, the negative a random other keypoint's, drawn per (seed, epoch).
    Items are rendered on first access (deterministically) and kept when ``cache`` is on; the object
    itself stays small, so it is cheap to send to DataLoader workers. ``render`` is the ray-cast
    resolution of the 128x128 patches (lower is faster).
    """

    def __init__(self, num_triplets: int = 2000, num_points: int = 1024, seed: int = 0, views: int = 2,
                 world_seed: int = 0, first_keypoint: int = 0, render: int = 64, cache: bool = True):
        if num_triplets < 2 * views:
            raise ConfigError(f"a synthetic triplet set needs at least {2 * views} triplets, got {num_triplets}")
        self.num_points, self.seed, self.views, self.world_seed = int(num_points), int(seed), int(views), int(world_seed)
        self.num_keypoints = int(num_triplets) // self.views
        self.first_keypoint, self.render, self.cache = int(first_keypoint), int(render), bool(cache)
        self.epoch = 0
        self._volumes: dict[int, np.ndarray] = {}
        self._patches: dict[int, np.ndarray] = {}

    def __getstate__(self):   # workers re-render: do not pickle the caches
        return {**self.__dict__, "_volumes": {}, "_patches": {}}

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.num_keypoints * self.views

    def volume(self, k: int) -> np.ndarray:
        v = self._volumes.get(k)
        if v is None:
            v = synthetic_volume(self.world_seed, self.first_keypoint + k, self.num_points)
            if self.cache:
                self._volumes[k] = v
        return v

    def patch(self, i: int) -> np.ndarray:
        p = self._patches.get(i)
        if p is None:
            k, view = divmod(int(i), self.views)
            p = synthetic_patch(self.world_seed, self.first_keypoint + k, view, render=self.render)
            if self.cache:
                self._patches[i] = p
        return p

    def _negative(self, i: int, keypoint: int) -> int:
        other = rng(self.seed, "synthetic-negative", self.epoch, i).integers(self.num_keypoints - 1)
        return int(other + (other >= keypoint))

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < len(self):
            raise IndexError(i)
        k = int(i) // self.views
        neg = self._negative(i, k)
        return {"anchor": torch.from_numpy(self.patch(i).copy()),
                "positive": torch.from_numpy(self.volume(k).copy()),
                "negative": torch.from_numpy(self.volume(neg).copy()),
                "volume_id": k, "neg_volume_id": neg}


class SyntheticRetrievalSet:
    """A stand-in for ``mmn.dataset.RetrievalSet``: ``num_groups`` "submaps" of ``volumes_per_group``
    held-out keypoints (disjoint from the training keypoints), ``patches_per_volume`` views each."""

    def __init__(self, num_groups: int = 8, volumes_per_group: int = 40, patches_per_volume: int = 1,
                 num_points: int = 1024, world_seed: int = 0, first_keypoint: int = 10_000_000, render: int = 64):
        self.num_points, self.world_seed, self.first_keypoint = int(num_points), int(world_seed), int(first_keypoint)
        self.render = int(render)
        self.patches_per_volume = int(patches_per_volume)
        self.groups = []
        for gi in range(num_groups):
            vols = np.arange(gi * volumes_per_group, (gi + 1) * volumes_per_group)
            patches = np.arange(vols[0] * patches_per_volume, (vols[-1] + 1) * patches_per_volume)
            self.groups.append({"patches": patches, "volumes": vols,
                                "true": (patches // patches_per_volume) - vols[0]})

    def patches(self, idx) -> np.ndarray:
        idx = np.asarray(idx, np.int64).reshape(-1)
        out = np.zeros((len(idx), 3, 128, 128), np.uint8)
        for j, p in enumerate(idx):
            k, view = divmod(int(p), self.patches_per_volume)
            out[j] = synthetic_patch(self.world_seed, self.first_keypoint + k, 100 + view, render=self.render)
        return out

    def volumes(self, idx) -> np.ndarray:
        idx = np.asarray(idx, np.int64).reshape(-1)
        return np.stack([synthetic_volume(self.world_seed, self.first_keypoint + int(k), self.num_points)
                         for k in idx]) if len(idx) else np.zeros((0, self.num_points, 3), np.float32)
