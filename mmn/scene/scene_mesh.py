"""The :class:`Scene`: one traversal's world as a single triangle mesh with classes, materials and
textures, its appearance (albedo, glossiness, Lidar reflectance and dropout), its open3d forms and
its ``scene.npz`` file (:data:`SAVED_POSITION_DECIMALS`). :func:`_uv_modes` fixes, per triangle,
which instance axis its texture runs along.
"""

from __future__ import annotations

import io
import os
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DataFormatError, MissingFileError
from ..utils import atomic_path, import_open3d
from .materials import _CHUNK, _DROP, _GLOSS, _REFL, M, MARKING_REFLECTANCE, MATERIALS, N_MAT, N_PARAMS
from .mesh import _normals
from .shaders import _SHADERS, _Ctx, _leaf_colours, _marking, _street_st


# Saved scenes hold positions to the micrometre: finer digits are the CPU's rounding, not geometry.
SAVED_POSITION_DECIMALS = 6


class Scene:
    """One traversal's world as a single triangle mesh with classes, materials and textures.

    Arrays: ``vertices`` (V, 3) float64 local NED, ``triangles`` (T, 3) int32, ``tri_class`` (T,)
    uint8 (:mod:`mmn.classes`), ``tri_material`` (T,) uint8 (:data:`MATERIALS`), ``tri_instance``
    (T,) int32 (texture instance: frame + parameters), ``tri_variant`` (T,) uint8 (per-part random
    value: one window's glass, one leaf cluster...), ``inst_origin`` (K, 3), ``inst_axes`` (K, 3, 3),
    ``inst_params`` (K, 32); ``season``; ``origin_ned`` (the world position of the local origin).
    ``tri_normal`` (T, 3) float32 are the unit geometric normals (not consistently oriented: flip them
    to face the viewer).
    """

    ARRAYS = ("vertices", "triangles", "tri_class", "tri_material", "tri_instance", "tri_variant",
              "inst_origin", "inst_axes", "inst_params")

    def __init__(self, vertices, triangles, tri_class, tri_material, tri_instance, tri_variant,
                 inst_origin, inst_axes, inst_params, season=0.0, origin_ned=(0.0, 0.0, 0.0),
                 tri_normal=None, uvmode=None):
        self.vertices = np.ascontiguousarray(vertices, np.float64)
        self.triangles = np.ascontiguousarray(triangles, np.int32)
        self.tri_class = np.ascontiguousarray(tri_class, np.uint8)
        self.tri_material = np.ascontiguousarray(tri_material, np.uint8)
        self.tri_instance = np.ascontiguousarray(tri_instance, np.int32)
        self.tri_variant = np.ascontiguousarray(tri_variant, np.uint8)
        self.inst_origin = np.ascontiguousarray(inst_origin, np.float64).reshape(-1, 3)
        self.inst_axes = np.ascontiguousarray(inst_axes, np.float32).reshape(-1, 3, 3)
        self.inst_params = np.ascontiguousarray(inst_params, np.float32).reshape(-1, N_PARAMS)
        self.season = float(season)
        self.origin_ned = np.asarray(origin_ned, np.float64).reshape(3)
        self.info: dict = {}
        self._check()
        self.tri_normal = (_normals(self.vertices, self.triangles) if tri_normal is None
                           else np.ascontiguousarray(tri_normal, np.float32))
        self._leaf_lut = _leaf_colours(self.season)
        self.threads = int(os.environ.get("MMN_THREADS", "2"))
        # shader tables: parameters and axes as contiguous per-component arrays
        self._paramsT = np.ascontiguousarray(self.inst_params.T)
        self._origin32 = np.ascontiguousarray(self.inst_origin.T.astype(np.float32))
        self._rgbT = [np.ascontiguousarray(self.inst_params[:, k:k + 3]) for k in range(N_PARAMS - 2)]
        self._axesT = np.ascontiguousarray(self.inst_axes.reshape(-1, 9).T)
        self._uvmode = (_uv_modes(self.tri_normal, self.inst_axes[self.tri_instance]) if uvmode is None
                        else np.ascontiguousarray(uvmode, np.uint8))

    def _check(self):
        T = len(self.triangles)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise DataFormatError(f"scene vertices must be (V, 3), got {self.vertices.shape}")
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3:
            raise DataFormatError(f"scene triangles must be (T, 3), got {self.triangles.shape}")
        for name in ("tri_class", "tri_material", "tri_instance", "tri_variant"):
            if getattr(self, name).shape != (T,):
                raise DataFormatError(f"scene {name} must have shape ({T},)")
        if T and (self.triangles.min() < 0 or self.triangles.max() >= len(self.vertices)):
            raise DataFormatError("scene triangles index missing vertices")
        if T and self.tri_instance.max() >= len(self.inst_origin):
            raise DataFormatError("scene tri_instance indexes missing instances")
        if not np.isfinite(self.vertices).all():
            raise DataFormatError("scene vertices contain NaN or inf")

    def __len__(self):
        return len(self.triangles)

    def __repr__(self):
        return (f"Scene({len(self.vertices)} vertices, {len(self.triangles)} triangles, "
                f"season={self.season:.2f})")

    # ------------------------------------------------------------------------------- appearance
    def albedo(self, points: np.ndarray, tri: np.ndarray, normals: np.ndarray | None = None,
               footprint: np.ndarray | None = None) -> np.ndarray:
        """Linear RGB albedo (N, 3) float32 in [0, 1] at surface points (N, 3) of triangles (N,).

        A pure function of the point and its triangle (``normals`` is accepted for symmetry with the
        renderer but not used: the triangle's own normal orients textures). ``footprint`` (N,), the
        pixel size in metres at each point, optionally fades patterns finer than ~2 pixels (mortar
        joints, grain) to their mean, which avoids aliasing without supersampling.
        """
        points = np.asarray(points)
        tri = np.asarray(tri)
        if points.ndim != 2 or points.shape[1] != 3 or tri.shape != (len(points),):
            raise ConfigError(f"albedo expects points (N, 3) and tri (N,), got {points.shape}, {tri.shape}")
        n = len(points)
        out = np.empty((n, 3), np.float32)
        if n == 0:
            return out
        if tri.min() < 0 or tri.max() >= len(self.triangles):
            raise ConfigError("albedo: triangle ids out of range (rays that hit nothing must be masked)")
        fp = None if footprint is None else np.asarray(footprint, np.float32)
        chunk = _CHUNK
        spans = [(a, min(a + chunk, n)) for a in range(0, n, chunk)]

        def work(span):
            a, b = span
            out[a:b] = self._albedo_chunk(points[a:b], tri[a:b], None if fp is None else fp[a:b])

        if self.threads > 1 and len(spans) > 1:
            with ThreadPoolExecutor(self.threads) as ex:
                list(ex.map(work, spans))
        else:
            for sp in spans:
                work(sp)
        return out

    def _albedo_chunk(self, p, tri, fp):
        mat = self.tri_material.take(tri)
        counts = np.bincount(mat, minlength=N_MAT)
        present = np.flatnonzero(counts)
        if len(present) == 1:
            out = _SHADERS[MATERIALS[present[0]]](_Ctx.at(self, p, tri, fp))
        else:
            # group the points by material once (a stable counting sort), shade contiguous runs
            order = np.argsort(mat, kind="stable")
            ctx = _Ctx.at(self, np.asarray(p, np.float32).take(order, axis=0), tri.take(order),
                          None if fp is None else fp.take(order))
            res = np.empty((len(p), 3), np.float32)
            start = 0
            for m in present:
                end = start + counts[m]
                res[start:end] = _SHADERS[MATERIALS[m]](ctx.slice(start, end))
                start = end
            inv = np.empty_like(order)
            inv[order] = np.arange(len(order), dtype=order.dtype)
            out = res.take(inv, axis=0)
        np.clip(out, 0.0, 1.0, out=out)
        return out

    def glossiness(self, tri: np.ndarray) -> np.ndarray:
        """Specular (sky reflection) weight in [0, 1] per triangle id."""
        return _GLOSS[self.tri_material[np.asarray(tri)]]

    def lidar_reflectance(self, points: np.ndarray, tri: np.ndarray, cos_incidence: np.ndarray) -> np.ndarray:
        """Lidar return intensity in [0, 1]: material reflectance (road paint high, glass low) times
        a Lambert-like falloff with the incidence angle."""
        tri = np.asarray(tri)
        mat = self.tri_material[tri]
        base = _REFL[mat].copy()
        road = np.flatnonzero(mat == M["asphalt"])
        if len(road):
            ctx = _Ctx.at(self, np.asarray(points)[road], tri[road])
            s, tt = _street_st(ctx)
            base[road] = np.where(_marking(ctx, s, tt) > 0.5, MARKING_REFLECTANCE, base[road])
        c = np.abs(np.asarray(cos_incidence, np.float32))
        return np.clip(base * (0.3 + 0.7 * c), 0.0, 1.0).astype(np.float32)

    def lidar_dropout(self, tri: np.ndarray) -> np.ndarray:
        """Probability that a Lidar return from this triangle is lost (glass high, asphalt low)."""
        return _DROP[self.tri_material[np.asarray(tri)]]

    # ------------------------------------------------------------------------------------ open3d
    def to_tensor_mesh(self):
        """An ``open3d.t.geometry.TriangleMesh`` (float32 positions, int32 triangles)."""
        o3d = import_open3d()
        m = o3d.t.geometry.TriangleMesh()
        m.vertex.positions = o3d.core.Tensor(self.vertices.astype(np.float32))
        m.triangle.indices = o3d.core.Tensor(self.triangles)
        return m

    def to_legacy_mesh(self):
        """An ``open3d.geometry.TriangleMesh``."""
        o3d = import_open3d()
        return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                         o3d.utility.Vector3iVector(self.triangles))

    def raycasting_scene(self):
        """An ``open3d.t.geometry.RaycastingScene`` holding only this mesh (geometry id 0), so that
        its ``primitive_ids`` index :attr:`triangles`."""
        o3d = import_open3d()
        rs = o3d.t.geometry.RaycastingScene()
        rs.add_triangles(self.to_tensor_mesh())
        return rs

    # ------------------------------------------------------------------------------------- files
    def save(self, path, origin_ned=(0.0, 0.0, 0.0)) -> None:
        """Write an ``.npz`` (atomic, byte-identical for identical scenes).

        ``vertices`` and ``inst_origin`` are stored in the world frame (local + ``origin_ned``),
        rounded to micrometres (:data:`SAVED_POSITION_DECIMALS`: the same file on every CPU);
        ``origin`` records ``origin_ned`` so that :meth:`load` returns the local frame.
        """
        origin = np.asarray(origin_ned, np.float64).reshape(3)
        arrays = {name: getattr(self, name) for name in self.ARRAYS}
        arrays["vertices"] = np.round(self.vertices + origin, SAVED_POSITION_DECIMALS)
        arrays["inst_origin"] = np.round(self.inst_origin + origin, SAVED_POSITION_DECIMALS)
        arrays["origin"] = origin
        arrays["season"] = np.array(self.season)
        arrays["format"] = np.array("mmn-scene/1")
        with atomic_path(path, suffix=".npz") as tmp:
            with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
                for name, arr in arrays.items():
                    buf = io.BytesIO()
                    np.lib.format.write_array(buf, np.asarray(arr), allow_pickle=False)
                    info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
                    info.external_attr = 0o644 << 16
                    zf.writestr(info, buf.getvalue())

    @classmethod
    def load(cls, path) -> "Scene":
        """Read a file written by :meth:`save`; vertices come back in the local frame."""
        path = Path(path)
        if not path.exists():
            raise MissingFileError("scene file not found", path)
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (ValueError, OSError, zipfile.BadZipFile) as e:
            raise DataFormatError(f"not a readable scene .npz ({e})", path) from e
        missing = [k for k in cls.ARRAYS + ("origin",) if k not in data]
        if missing:
            raise DataFormatError(f"scene file lacks arrays {missing}", path)
        origin = data["origin"].astype(np.float64).reshape(3)
        try:
            s = cls(data["vertices"] - origin, data["triangles"], data["tri_class"], data["tri_material"],
                    data["tri_instance"], data["tri_variant"], data["inst_origin"] - origin,
                    data["inst_axes"], data["inst_params"],
                    season=float(data["season"]) if "season" in data else 0.0, origin_ned=origin)
        except DataFormatError as e:
            raise DataFormatError(str(e), path) from e
        return s


def _uv_modes(normals, axes):
    """Per triangle, which instance axis its texture runs along: 0 along axis 0 (facade fronts),
    1 along axis 1 (side walls), 2 plan coordinates (horizontal faces)."""
    nu = np.abs((normals * axes[:, 0]).sum(1))
    return np.where(np.abs(normals[:, 2]) > 0.7, 2, np.where(nu > 0.7, 1, 0)).astype(np.uint8)
