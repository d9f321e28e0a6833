"""Ray casting and occlusion tests on open3d's RaycastingScene, with the counters the benchmarks read."""

from __future__ import annotations

import contextlib
import time

import numpy as np

from ..utils import import_open3d


_RAYS_CAST = [0]      # rays cast and occlusion-tested by this process (for the benchmarks)
#: CPU seconds per rendering stage spent in this process (``benchmarks/bench_world.py --frames``).
STAGE_CPU_S: dict = {}


@contextlib.contextmanager
def _stage(name: str):
    t0 = time.process_time()
    try:
        yield
    finally:
        STAGE_CPU_S[name] = STAGE_CPU_S.get(name, 0.0) + time.process_time() - t0


def _cast(rc, origins: np.ndarray, dirs: np.ndarray, nthreads: int, exact: bool = True):
    """Cast rays -> (t_hit (N,) with inf for a miss, primitive id (N,), normal (N, 3)).

    ``exact=True``: float64 / int64 arrays (the lidar and the tests); ``False``: open3d's own float32
    / uint32 arrays, which the renderer uses as they are.
    """
    o3d = import_open3d()
    _RAYS_CAST[0] += len(dirs)
    rays = np.empty((len(dirs), 6), dtype=np.float32)
    rays[:, :3] = origins
    rays[:, 3:] = dirs
    res = rc.cast_rays(o3d.core.Tensor(rays), nthreads=nthreads)
    t, prim = res["t_hit"].numpy(), res["primitive_ids"].numpy()
    normals = res["primitive_normals"].numpy()
    if not exact:
        return t.copy(), prim.copy(), normals.copy()
    return t.astype(np.float64), prim.astype(np.int64), normals.astype(np.float64)


def _occluded(rc, origins: np.ndarray, dirs: np.ndarray, tfar: float, nthreads: int) -> np.ndarray:
    """Whether each ray meets a surface at ``0 <= t <= tfar`` (t in units of its direction's length)."""
    o3d = import_open3d()
    _RAYS_CAST[0] += len(dirs)
    rays = np.empty((len(dirs), 6), dtype=np.float32)
    rays[:, :3] = origins
    rays[:, 3:] = dirs
    return rc.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=float(tfar),
                              nthreads=nthreads).numpy().astype(bool)
