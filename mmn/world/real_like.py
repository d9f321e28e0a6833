"""A generated world's runs laid out as a RobotCar user has them: what tests exercise the
"no ground truth" path with.

:func:`export_real_like` writes, from a world folder, what a download of the Oxford RobotCar runs
and a checkout of its SDK hold, and nothing else: one folder per run (``gps/ins.csv``,
``gps/gps.csv``, ``lms_front/``, ``mono_left/``, ``mono_right/`` and their ``.timestamps`` with
several chunks, as real runs are split into chunks) and a separate SDK folder (``models/``,
``extrinsics/``). No ``world.json``, no ``ground_truth/``. Sensor files are hard-linked where the
file system allows it (copied otherwise): the export costs no disk beside the world.

Example:
    >>> from mmn.world import ensure_world                                          # doctest: +SKIP
    >>> from mmn.world.real_like import export_real_like
    >>> runs = export_real_like(ensure_world("tiny"), "/tmp/robotcar", "/tmp/sdk")  # doctest: +SKIP
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import ConfigError, MissingFileError
from ..robotcar import read_ins, read_timestamps
from ..utils import atomic_path, progress
from .reader import World

#: ``gps/gps.csv``'s columns in the RobotCar release.
GPS_COLUMNS = ("timestamp", "day", "time", "num_satellites", "latitude", "longitude", "altitude",
               "latitude_sigma", "longitude_sigma", "altitude_sigma", "northing", "easting", "down",
               "utm_zone")
#: The raw GPS is a few Hz in the release; the INS is 50 Hz.
GPS_RATE_HZ = 5.0
SENSORS = ("lms_front", "mono_left", "mono_right")


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def chunk_numbers(timestamps: np.ndarray, chunks: int, t0: int, t1: int) -> np.ndarray:
    """Chunk 1..``chunks`` of each timestamp: equal time slices of ``[t0, t1]``, as the release cuts
    runs into consecutive chunks."""
    ts = np.asarray(timestamps, np.int64)
    frac = (ts - t0) / max(t1 - t0, 1)
    return np.clip((frac * chunks).astype(np.int64) + 1, 1, chunks)


def write_gps_csv(path, ins_path) -> int:
    """``gps/gps.csv`` from ``gps/ins.csv``: the INS positions every 1/:data:`GPS_RATE_HZ` s with
    fixed sigmas (the pipeline never reads it; real runs have it). Returns the number of rows."""
    ins = read_ins(ins_path)
    ts = ins.timestamps
    step = int(1e6 / GPS_RATE_HZ)
    pick = np.unique(np.searchsorted(ts, np.arange(ts[0], ts[-1] + 1, step)).clip(0, len(ts) - 1))
    with open(ins_path) as f:
        rows = [ln.rstrip("\n").split(",") for ln in f][1:]
    col = {c: i for i, c in enumerate(("timestamp", "ins_status", "latitude", "longitude", "altitude",
                                        "northing", "easting", "down", "utm_zone"))}
    lines = [",".join(GPS_COLUMNS)]
    for i in pick:
        r = rows[i]
        t = int(r[0])
        day, sec = divmod(t / 1e6, 86400.0)
        lines.append(",".join([r[0], str(int(day) % 7), f"{sec:.3f}", "9", r[col["latitude"]],
                               r[col["longitude"]], r[col["altitude"]], "1.5", "1.5", "3.0",
                               r[col["northing"]], r[col["easting"]], r[col["down"]], r[col["utm_zone"]]]))
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return len(pick)


def export_real_like(world, runs_out, sdk_out, chunks: int = 3, runs: Sequence[str] | None = None,
                     show_progress: bool | None = None) -> list[Path]:
    """Write ``world``'s runs as RobotCar run folders in ``runs_out`` and its SDK folders in ``sdk_out``.

    Args:
        world: a :class:`mmn.world.World` or its folder.
        runs_out: the folder of runs (one sub-folder per run, named by its start time).
        sdk_out: the SDK folder (``models/``, ``extrinsics/``).
        chunks: the number of chunks the timestamps are split into (>= 1).
        runs: which runs (default all).

    Returns:
        The run folders. A run already exported is kept (each run is written under a temporary
        name and renamed when complete, so an interrupted export resumes).

    Raises:
        ConfigError: ``chunks`` < 1 or an output folder inside the world.
    """
    world = world if isinstance(world, World) else World(world)
    if chunks < 1:
        raise ConfigError(f"chunks must be >= 1, got {chunks}")
    runs_out, sdk_out = Path(runs_out), Path(sdk_out)
    for out in (runs_out, sdk_out):
        if out.resolve().is_relative_to(world.path.resolve()):
            raise ConfigError("the export must lie outside the world folder (a RobotCar download has no "
                              "ground truth beside it)", out)
    runs_out.mkdir(parents=True, exist_ok=True)
    for name in ("models", "extrinsics"):
        dst = sdk_out / name
        if not dst.is_dir():
            src = world.path / name
            if not src.is_dir():
                raise MissingFileError(f"the world has no {name}/", src)
            tmp = sdk_out / f".{name}.tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(src, tmp)
            tmp.rename(dst)
    written = []
    for name in progress(list(runs or world.runs), desc="exporting runs", disable=show_progress is False):
        src, dst = world.run_dir(name), runs_out / name
        written.append(dst)
        if dst.is_dir():
            continue
        tmp = runs_out / f".{name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        (tmp / "gps").mkdir(parents=True)
        _link_or_copy(src / "gps" / "ins.csv", tmp / "gps" / "ins.csv")
        write_gps_csv(tmp / "gps" / "gps.csv", src / "gps" / "ins.csv")
        stamps = {s: read_timestamps(src / f"{s}.timestamps") for s in SENSORS
                  if (src / f"{s}.timestamps").exists()}
        t0 = min(int(t[0]) for t in stamps.values())
        t1 = max(int(t[-1]) for t in stamps.values())
        for sensor, ts in stamps.items():
            c = chunk_numbers(ts, chunks, t0, t1)
            (tmp / f"{sensor}.timestamps").write_text("".join(f"{int(t)} {int(k)}\n" for t, k in zip(ts, c)))
            (tmp / sensor).mkdir()
            ext = ".bin" if sensor == "lms_front" else ".png"
            for t in ts:
                _link_or_copy(src / sensor / f"{int(t)}{ext}", tmp / sensor / f"{int(t)}{ext}")
        tmp.rename(dst)
    return written
