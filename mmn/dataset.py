"""The 2D-3D patch dataset (like the paper's Oxford 2D-3D Patches, Sec. IV): build, split, stream.

Stage 3 of the pipeline (notebook 03)::

    python -m mmn dataset WORLD_DIR                       # -> WORLD_DIR/dataset
    python -m mmn dataset WORLD_DIR --conf authors-code   # -> WORLD_DIR/dataset-authors-code

builds the Lidar maps if they are missing, mines every submap (:mod:`mmn.mining`, at most 2
processes), writes one folder per submap atomically (so an interrupted build resumes where it
stopped), then the index and a report (pairs per run and per class, keypoint counts, rejections by
rule, mining precision against the world's truth with and without the occlusion test).
``--held-out-only`` mines just the held-out traversal (the test data a trained checkpoint is
evaluated on; what ``python -m mmn demo`` builds): the dataset is marked partial, its train and val
splits refuse to open, and a later build without the flag mines the rest.

**Split** (the paper's Sec. V-A): the world's ``test_run`` is held out whole, plus the last 10 % of the
submaps (at least one) of every other traversal -> ``test``. The validation split is carved out of the
rest: ``round(10 %)`` of the remaining submaps (at least one when two or more remain), taken from the
end of the training block of the training traversals in turn (the submap just before each
traversal's test block first). No submap is in two splits. All traversals drive the same route, so
validation and test measure new traversals of known places -- as the paper's test does.

**Layout** (format ``mmn-dataset/1``)::

    DATASET/dataset.json        schema below, splits, counts, the mining configuration
    DATASET/report.json         counts by rule, per run, per class; precision; timings
    DATASET/<split>_pairs.csv   the index for people (the loaders read the .npy files)
    DATASET/submaps/<run>/<NNN>/
        pairs.npy        structured (P,)   one row per (patch, volume) pair: mining.PAIR_DTYPE
        patches.npy      uint8 (P, 3, 128, 128) RGB, bicubic, centred on the SIFT keypoint
        keypoints.npy    structured (M,)   one row per 3D keypoint / volume: mining.KEYPOINT_DTYPE
        volumes.npy      float32 (M, 1024, 3) the map points within 1 m, centred on the keypoint,
                         x east, y north, z up (gravity-aligned from the INS); zero-padded at the end
                         (``keypoints["num_points"]`` real points), randomly subsampled (seeded) above
        stats.json       the unit's counters and precision; written last: marks the unit finished
        test/            test split only (Sec. IV-C): queries.npy (one row per kept frame, with the
                         INS and the true T_submap_camera), query_keypoints.npy (every usable SIFT
                         keypoint of every query, no suppression), keypoints.npy + volumes.npy (every
                         ISS keypoint with >= 100 points, no suppression; ISS with the denser
                         ``test_iss_non_max_radius``), gt_pairs.npy

Test-query patches are *not* stored (every SIFT patch of every query image would take ~50 KB each,
gigabytes for the tiny world): their geometry is, and :func:`load_test_queries` crops them from the
image on demand (optionally cached under ``DATASET/cache``).

**Loaders** (never read everything into memory: shards are opened with ``mmap_mode="r"``):
:class:`TripletDataset` (anchor patch, positive volume, negative volume) for training with the
authors' negative sampling, :class:`RetrievalSet` (all volumes of each submap) for validation, and
:func:`load_test_queries` for localisation.

**Volumes with fewer points.** Stored volumes hold up to 1024 points. Asking a loader for
``num_points`` < 1024 (the CPU presets use 256) draws that many of the real points without
replacement with a generator seeded by ``(seed, run, submap, keypoint)``: the same volume always gets
the same points for a given seed, in every loader and epoch. Volumes with fewer real points than asked
are zero-padded (as the authors did); the network fills padding itself.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import csv
import io
import os
import shutil
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import classes, configs, mining
from .errors import ConfigError, DataFormatError, MissingFileError, MMNWarning
from .inputs import add_input_arguments, folder_of, world_from_args
from .lidar_map import build_map, load_map
from .robotcar import RobotCarRun
from .utils import (atomic_path, derive_seed, progress, read_json, rng, run_stage, temporary_environ,
                    write_json_atomic, write_text_atomic)
from .world import ensure_world, World


FORMAT = "mmn-dataset/1"
_BUILDING = "building.json"
UNIT_FILES = ("pairs.npy", "patches.npy", "keypoints.npy", "volumes.npy")
TEST_FILES = ("queries.npy", "query_keypoints.npy", "keypoints.npy", "volumes.npy", "gt_pairs.npy")

#: Schema of dataset.json's "files" entry (what every file holds), kept in the file for readers.
SCHEMA = {
    "pairs.npy": {"dtype": str(mining.PAIR_DTYPE.descr), "doc": "one row per (patch, volume) pair; "
                  "keypoint = row in keypoints.npy/volumes.npy; camera = index into 'cameras'; "
                  "xy = SIFT keypoint in the undistorted image (pixel centres at integers); scale = "
                  "sigma/1.6; side = patch side in px; correct/visible = truth (1, 0, -1 unknown)"},
    "patches.npy": {"dtype": "uint8", "shape": "(P, 3, S, S) RGB, S = patch_size"},
    "keypoints.npy": {"dtype": str(mining.KEYPOINT_DTYPE.descr), "doc": "one row per 3D keypoint: "
                      "iss_index = row of the map point in the ground-removed submap; position in the "
                      "submap frame, position_world in NED, position_true in the true submap frame; "
                      "label = true class (mmn.classes, 255 unknown); cameras = bit mask"},
    "volumes.npy": {"dtype": "float32", "shape": "(M, volume_points, 3)", "doc": "centred on the "
                    "keypoint, x east y north z up; rows past num_points are zero padding"},
    "test/queries.npy": {"dtype": str(mining.QUERY_DTYPE.descr), "doc": "one row per query image; "
                         "T_submap_camera from the INS, T_submap_camera_true in the TRUE submap frame; "
                         "first_keypoint/num_keypoints index test/query_keypoints.npy"},
    "test/query_keypoints.npy": {"dtype": str(mining.QUERY_KEYPOINT_DTYPE.descr)},
    "test/keypoints.npy": {"dtype": str(mining.KEYPOINT_DTYPE.descr), "doc": "every ISS keypoint "
                           "with a volume (no suppression)"},
    "test/volumes.npy": {"dtype": "float32", "shape": "(M, volume_points, 3)"},
    "test/gt_pairs.npy": {"dtype": str(mining.GT_PAIR_DTYPE.descr), "doc": "keypoint = row in "
                          "test/query_keypoints.npy, volume = row in test/keypoints.npy"},
}


# ======================================================================================== splits
def assign_splits(num_submaps: dict[str, int], test_run: str, test_fraction: float = 0.1,
                  val_fraction: float = 0.1) -> dict[tuple[str, int], str]:
    """``{(run, submap): "train" | "val" | "test"}`` by the rule in the module docstring.

    ``num_submaps`` maps every run (in world order) to its number of submaps.
    """
    if test_run not in num_submaps:
        raise ConfigError(f"test run {test_run!r} is not among the runs {sorted(num_submaps)}")
    split: dict[tuple[str, int], str] = {}
    remaining: dict[str, list[int]] = {}
    for run, n in num_submaps.items():
        if run == test_run:
            for k in range(n):
                split[(run, k)] = "test"
            continue
        n_test = max(1, int(np.ceil(test_fraction * n - 1e-9))) if n else 0
        for k in range(n - n_test, n):
            split[(run, k)] = "test"
        remaining[run] = list(range(n - n_test))
    total = sum(len(v) for v in remaining.values())
    n_val = int(round(val_fraction * total))
    if total >= 2:
        n_val = max(1, n_val)
    n_val = min(n_val, max(total - 1, 0))            # keep at least one training submap
    order = [r for r in num_submaps if r in remaining]
    taken = 0
    while taken < n_val:
        progressed = False
        for run in order:
            if taken < n_val and remaining[run]:
                split[(run, remaining[run].pop())] = "val"
                taken += 1
                progressed = True
        if not progressed:
            break
    for run, ks in remaining.items():
        for k in ks:
            split[(run, k)] = "train"
    return split


# ==================================================================================== building
@dataclass
class BuildReport:
    """What :func:`build_dataset` did (also written to ``report.json``)."""

    path: Path
    report: dict

    def table(self) -> str:
        return format_report(self.report)


def _unit_dir(root: Path, run: str, k: int) -> Path:
    return root / "submaps" / run / f"{k:03d}"


def _save_npy(path: Path, array: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        np.save(tmp, np.ascontiguousarray(array), allow_pickle=False)


def write_unit(unit: Path, result: mining.SubmapMining, digest: str, split: str) -> dict:
    """Write one submap's mining result atomically (stats.json last) and return its stats."""
    unit.mkdir(parents=True, exist_ok=True)
    _save_npy(unit / "pairs.npy", result.pairs)
    _save_npy(unit / "patches.npy", result.patches)
    _save_npy(unit / "keypoints.npy", result.keypoints)
    _save_npy(unit / "volumes.npy", result.volumes)
    if result.test is not None:
        for name in TEST_FILES:
            _save_npy(unit / "test" / name, result.test[name.removesuffix(".npy")])
    labels, counts = np.unique(result.keypoints["label"][result.pairs["keypoint"]], return_counts=True) \
        if len(result.pairs) else (np.zeros(0, int), np.zeros(0, int))
    stats = {"run": result.run, "submap": result.submap, "split": split, "config_digest": digest,
             "counts": result.counts, "precision": result.precision, "skipped": result.skipped,
             "pairs_per_class": {mining.class_names([lab])[0]: int(c) for lab, c in zip(labels, counts)},
             "test": None if result.test is None else {
                 "queries": int(len(result.test["queries"])),
                 "query_keypoints": int(len(result.test["query_keypoints"])),
                 "volumes": int(len(result.test["keypoints"])),
                 "gt_pairs": int(len(result.test["gt_pairs"])),
                 "gt_pairs_correct": int((result.test["gt_pairs"]["correct"] == 1).sum()),
                 "gt_pairs_known": int((result.test["gt_pairs"]["correct"] >= 0).sum())}}
    write_json_atomic(unit / "stats.json", stats)
    return stats


# --- worker side (one process mines whole submaps; state cached per process)
_WORKER: dict = {}


def _mine_task(task: dict) -> dict:

    key = (task["world"], task["run"])
    if key not in _WORKER:
        world = World(task["world"]) if task["has_world"] else None
        lmap = load_map(Path(task["maps"]) / task["run"])
        truth = world.truth(task["run"]) if world is not None else None
        _WORKER.clear()                               # one run at a time: tasks come sorted by run
        _WORKER[key] = (lmap, truth)
    lmap, truth = _WORKER[key]
    cfg = mining.MiningConfig.from_dict(task["config"])
    t = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", MMNWarning)
        result = mining.mine_submap(lmap, task["submap"], cfg, truth=truth, test=task["test"],
                                    show_progress=False)
    stats = write_unit(Path(task["unit"]), result, task["digest"], task["split"])
    return {"stats": stats, "seconds": time.perf_counter() - t,
            "warnings": [str(w.message) for w in caught if issubclass(w.category, MMNWarning)]}


def _unit_done(unit: Path, digest: str, test: bool) -> dict | None:
    path = unit / "stats.json"
    if not path.exists():
        return None
    try:
        stats = read_json(path)
    except DataFormatError:
        return None
    if stats.get("config_digest") != digest:
        return None
    files = list(UNIT_FILES) + ([f"test/{n}" for n in TEST_FILES] if test else [])
    if not all((unit / f).exists() for f in files):
        return None
    return stats


def default_output(world_dir: str | os.PathLike, conf: str = "paper", occlusion: bool | None = None,
                   suppression_3d_m="default") -> Path:
    """``WORLD/dataset`` for the default mining, ``WORLD/dataset-<conf>[-<occlusion>][-s3d<m>]``
    otherwise (every non-default choice of the CLI gets its own folder)."""
    name = "dataset" if conf == "paper" else f"dataset-{conf}"
    base = configs.get("mining", conf) if conf in configs.names("mining") else mining.MiningConfig()
    if occlusion is not None and occlusion != base.occlusion:
        name += "-occlusion" if occlusion else "-no-occlusion"
    if suppression_3d_m != "default" and suppression_3d_m != base.suppression_3d_m:
        name += "-s3d-off" if suppression_3d_m is None else f"-s3d{suppression_3d_m:g}m"
    return Path(world_dir) / name


def build_dataset(world_dir: str | os.PathLike, out: str | os.PathLike | None = None,
                  conf: str = "paper", workers: int = 2, overwrite: bool = False,
                  config: mining.MiningConfig | None = None, show_progress: bool | None = None,
                  held_out_only: bool = False, **overrides) -> BuildReport:
    """Mine every submap of a synthetic world and write the dataset (resumable; see module doc).

    ``conf`` names a mining configuration (``mmn.configs.names("mining")``); ``overrides`` change its fields
    (``occlusion=False`` ...); ``config`` replaces both. ``held_out_only`` mines only the submaps of
    the held-out traversal (``world.test_run``): what localisation with a trained checkpoint needs
    (``python -m mmn demo``), about a fifth of the work. Such a dataset is marked partial
    (``dataset.json`` ``partial``); its train and val splits refuse to open, and building again
    without the flag mines the rest (the mined submaps are kept).
    """

    t_start = time.perf_counter()
    world = World(world_dir)
    cfg = config or configs.get("mining", conf, **overrides)
    out = Path(out) if out is not None else default_output(world.path, conf, overrides.get("occlusion"),
                                                           overrides.get("suppression_3d_m", "default"))
    digest = cfg.digest()
    if out.exists() and overwrite:
        if not ((out / "dataset.json").exists() or (out / _BUILDING).exists()):
            if any(out.iterdir()):
                raise ConfigError("refusing to overwrite a folder that is not an mmn dataset "
                                  "(no dataset.json or building.json)", out)
        shutil.rmtree(out)
    if (out / _BUILDING).exists():
        previous = read_json(out / _BUILDING)
        if previous.get("config_digest") != digest:
            raise ConfigError(f"this folder holds a dataset mined with other settings (conf "
                              f"{previous.get('conf')!r}); use --overwrite or another --out", out)
    elif out.exists() and any(out.iterdir()):
        raise ConfigError("output folder exists and is not an mmn dataset in progress", out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / _BUILDING, {"conf": cfg.name, "config_digest": digest,
                                        "config": cfg.to_dict()})

    # ---- maps (only the missing ones: an existing map is used as it is)
    disable = True if show_progress is False else None
    maps_dir = world.path / "maps"
    t_maps = time.perf_counter()
    # the map builder's bars follow the environment
    with temporary_environ({"MMN_PROGRESS": "0"} if show_progress is False else None):
        for run in world.runs:
            if not (maps_dir / run / "index.json").exists():
                build_map(world.path / run, maps_dir / run)
    t_maps = time.perf_counter() - t_maps
    lmaps = {run: load_map(maps_dir / run) for run in world.runs}
    splits = assign_splits({r: len(m) for r, m in lmaps.items()}, world.test_run)

    tasks, done = [], {}
    for run in world.runs:
        for k in range(len(lmaps[run])):
            split = splits[(run, k)]
            unit = _unit_dir(out, run, k)
            stats = None if overwrite else _unit_done(unit, digest, split == "test")
            if stats is not None:
                done[(run, k)] = stats
                continue
            if held_out_only and run != world.test_run:
                continue
            tasks.append({"world": str(world.path), "has_world": True, "maps": str(maps_dir), "run": run,
                          "submap": k, "config": cfg.to_dict(), "digest": digest, "split": split,
                          "test": split == "test", "unit": str(unit)})
    reused = len(done)
    seconds: dict = {}
    bar = progress(total=len(tasks) + reused, initial=reused, desc="mining submaps", unit="submap",
                   disable=disable)
    workers = max(1, min(int(workers), 2, len(tasks) or 1))

    def finished(res: dict) -> None:
        st = res["stats"]
        done[(st["run"], st["submap"])] = st
        seconds[f"{st['run']}/{st['submap']:03d}"] = res["seconds"]
        for msg in res["warnings"]:
            warnings.warn(msg, MMNWarning, stacklevel=3)
        bar.update(1)

    t_mine = time.perf_counter()
    if tasks and workers == 1:
        for task in tasks:
            finished(_mine_task(task))
        _WORKER.clear()
    elif tasks:
        import multiprocessing as mp

        env = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        with temporary_environ(env), \
                cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(_mine_task, t) for t in tasks]
            for fut in cf.as_completed(futures):
                finished(fut.result())
    t_mine = time.perf_counter() - t_mine
    bar.close()

    meta = _write_index(out, world, cfg, splits, done)
    complete = meta.get("partial") is None
    report = _report(out, world, cfg, splits, done, meta)
    report["timing"] = {"maps_s": t_maps, "mining_s": t_mine, "total_s": time.perf_counter() - t_start,
                        "workers": workers, "mined_submaps": len(tasks), "reused_submaps": reused,
                        "seconds_per_submap": seconds}
    write_json_atomic(out / "report.json", report)
    (out / _BUILDING).unlink(missing_ok=True)
    write_json_atomic(out / _BUILDING, {"conf": cfg.name, "config_digest": digest,
                                        "config": cfg.to_dict(), "complete": complete,
                                        "held_out_complete": all(
                                            key in done for key in splits if key[0] == world.test_run)})
    return BuildReport(out, report)


def _write_index(out: Path, world, cfg: mining.MiningConfig, splits: dict, done: dict) -> dict:
    cameras = list(world.meta.get("cameras", ["mono_left", "mono_right"]))
    entries: dict[str, list] = {"train": [], "val": [], "test": []}
    missing = [key for key in splits if key not in done]      # a held-out-only (partial) build
    for run in world.runs:
        ks = sorted(k for (r, k) in splits if r == run and (r, k) in done)
        for k in ks:
            st = done[(run, k)]
            e = {"run": run, "submap": k, "dir": f"submaps/{run}/{k:03d}",
                 "pairs": st["counts"]["pairs"], "volumes": st["counts"]["volumes"]}
            if st.get("test"):
                e["test"] = {key: st["test"][key] for key in ("queries", "query_keypoints", "volumes",
                                                              "gt_pairs")}
            entries[splits[(run, k)]].append(e)
    counts = {s: {"submaps": len(v), "pairs": sum(e["pairs"] for e in v),
                  "volumes": sum(e["volumes"] for e in v)} for s, v in entries.items()}
    counts["test"]["queries"] = sum(e.get("test", {}).get("queries", 0) for e in entries["test"])
    counts["test"]["gt_pairs"] = sum(e.get("test", {}).get("gt_pairs", 0) for e in entries["test"])
    meta = {"format": FORMAT, "conf": cfg.name, "config": cfg.to_dict(), "config_digest": cfg.digest(),
            "world": {"path": os.path.relpath(world.path, out), "preset": world.preset, "seed": world.seed,
                      "runs": world.runs, "test_run": world.test_run,
                      "conditions": {t["name"]: t.get("conditions")
                                     for t in world.meta.get("traversals", [])}},
            "cameras": cameras, "patch_size": cfg.patch_size, "volume_points": cfg.volume_points,
            "volume_frame": "centred on the keypoint; x east, y north, z up (INS attitude)",
            "split_rule": "test: the world's test_run + the last 10% of submaps (>= 1) of every other "
                          "traversal; val: 10% of the rest (>= 1 when >= 2 remain) from the end of the "
                          "training block of each training traversal in turn; train: the rest",
            "splits": entries, "counts": counts, "files": SCHEMA,
            "classes": list(classes.NAMES),
            "partial": ({"mined_runs": sorted({r for (r, _) in done}), "missing_submaps": len(missing),
                         "why": "built for evaluation only (held_out_only): the held-out traversal's "
                                "submaps; build again without it to mine the rest"}
                        if missing else None)}
    write_json_atomic(out / "dataset.json", meta)
    for split, units in entries.items():
        _write_csv(out, split, units, cameras)
    return meta


def _write_csv(out: Path, split: str, units: list, cameras: list) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["pair", "run", "submap", "camera", "timestamp", "u", "v", "scale", "side_px",
                "keypoint", "iss_index", "x", "y", "z", "class", "num_points", "correct"])
    n = 0
    for e in units:
        pairs = _load_npy(out / e["dir"] / "pairs.npy")
        kps = _load_npy(out / e["dir"] / "keypoints.npy")
        for p in pairs:
            kp = kps[p["keypoint"]]
            w.writerow([n, e["run"], e["submap"], cameras[p["camera"]], int(p["timestamp"]),
                        f"{p['xy'][0]:.2f}", f"{p['xy'][1]:.2f}", f"{p['scale']:.3f}", f"{p['side']:.1f}",
                        int(p["keypoint"]), int(kp["iss_index"]), *[f"{c:.3f}" for c in kp["position"]],
                        mining.class_names([kp["label"]])[0], int(kp["num_points"]), int(p["correct"])])
            n += 1
    write_text_atomic(out / f"{split}_pairs.csv", buf.getvalue())


# ====================================================================================== report
def _sum_counts(stats: list[dict]) -> dict:
    total: dict = {}
    for st in stats:
        for k, v in st["counts"].items():
            total[k] = total.get(k, 0) + int(v)
    return total


def _sum_precision(stats: list[dict]) -> dict:
    out: dict = {}
    for st in stats:
        for variant, d in (st.get("precision") or {}).items():
            acc = out.setdefault(variant, {})
            for k, v in d.items():
                if k != "precision" and v is not None:
                    acc[k] = acc.get(k, 0) + int(v)
    for variant, acc in out.items():
        n = acc.get("pairs", 0)
        acc["precision"] = acc["correct"] / n if n else None
    return out


def _report(out: Path, world, cfg, splits: dict, done: dict, meta: dict) -> dict:
    by_split: dict[str, list] = {"train": [], "val": [], "test": []}
    for key, st in done.items():
        by_split[splits[key]].append(st)
    runs = {}
    for run in world.runs:
        sts = [done[(r, k)] for (r, k) in sorted(done) if r == run]
        runs[run] = {"submaps": len(sts),
                     "pairs": {s: sum(st["counts"]["pairs"] for st in sts if st["split"] == s)
                               for s in ("train", "val", "test")},
                     "volumes": sum(st["counts"]["volumes"] for st in sts),
                     "precision": _sum_precision(sts)}
    per_class: dict = {}
    for s, sts in by_split.items():
        for st in sts:
            for c, n in st["pairs_per_class"].items():
                per_class.setdefault(c, {"train": 0, "val": 0, "test": 0})[s] += n
    skipped = [{"run": st["run"], "submap": st["submap"], "why": st["skipped"]}
               for st in done.values() if st.get("skipped")]
    all_stats = list(done.values())
    test_stats = [st["test"] for st in by_split["test"] if st.get("test")]
    test = {k: sum(t[k] for t in test_stats) for k in ("queries", "query_keypoints", "volumes",
                                                       "gt_pairs", "gt_pairs_correct", "gt_pairs_known")}
    known = test["gt_pairs_known"]
    test["gt_precision"] = test["gt_pairs_correct"] / known if known else None
    return {"format": FORMAT + "-report", "dataset": str(out), "conf": cfg.name,
            "occlusion_test": cfg.occlusion, "counts": meta["counts"], "partial": meta.get("partial"),
            "rejections": _sum_counts(all_stats), "per_run": runs, "per_class": per_class,
            "precision": _sum_precision(all_stats),
            "precision_per_split": {s: _sum_precision(sts) for s, sts in by_split.items()},
            "test_data": test, "skipped_submaps": skipped}


def format_report(report: dict) -> str:
    """The report as a printed table."""
    lines = []
    c = report["counts"]
    lines.append(f"dataset {report['dataset']}  (conf {report['conf']}, occlusion test "
                 f"{'on' if report['occlusion_test'] else 'off'})")
    lines.append(f"  pairs: train {c['train']['pairs']:,}  val {c['val']['pairs']:,}  test "
                 f"{c['test']['pairs']:,}   volumes: train {c['train']['volumes']:,}  val "
                 f"{c['val']['volumes']:,}  test {c['test']['volumes']:,}")
    if report.get("partial"):
        lines.append(f"  partial: held-out traversal only ({report['partial']['missing_submaps']} submaps "
                     f"not mined; build again without --held-out-only to finish it)")
    lines.append("")
    lines.append(f"  precision vs truth with the occlusion test ('occl. on') and without ('occl. off'); "
                 f"the data is mined {'with' if report['occlusion_test'] else 'without'} it")
    lines.append(f"  {'run':<22}{'submaps':>8}{'train':>8}{'val':>7}{'test':>7}{'volumes':>9}"
                 f"{'occl. on':>10}{'occl. off':>11}")
    for run, r in report["per_run"].items():
        p = r["precision"]
        on = p.get("occlusion_on", {}).get("precision")
        off = p.get("occlusion_off", {}).get("precision")
        lines.append(f"  {run:<22}{r['submaps']:>8}{r['pairs']['train']:>8}{r['pairs']['val']:>7}"
                     f"{r['pairs']['test']:>7}{r['volumes']:>9}{_pct(on):>10}{_pct(off):>11}")
    lines.append("")
    lines.append(f"  {'class':<16}{'train':>8}{'val':>7}{'test':>7}")
    for name, d in sorted(report["per_class"].items(), key=lambda kv: -sum(kv[1].values())):
        lines.append(f"  {name:<16}{d['train']:>8}{d['val']:>7}{d['test']:>7}")
    lines.append("")
    lines.append("  candidates and rejections by rule")
    for k, v in report["rejections"].items():
        lines.append(f"    {k:<40}{v:>12,}")
    p = report["precision"]
    if p:
        lines.append("")
        lines.append("  mining precision against the world's truth "
                     "(visible, and within 3 px under the true pose)")
        for variant in ("occlusion_on", "occlusion_off", "candidates"):
            if variant in p:
                d = p[variant]
                edge = d.get("visible_within_4px", 0) - d["correct"]
                lines.append(f"    {variant:<16} {_pct(d['precision']):>8} of {d['pairs']:,} "
                             f"(occluded in truth {d['occluded_in_truth']:,}, visible but > 3 px "
                             f"{d['visible_but_over_3px']:,}, {edge:,} of them within 4 px)")
    t = report.get("test_data")
    if t and t.get("queries"):
        lines.append("")
        lines.append(f"  test data: {t['queries']:,} query images, {t['query_keypoints']:,} SIFT keypoints, "
                     f"{t['volumes']:,} ISS volumes, {t['gt_pairs']:,} ground-truth pairs "
                     f"(correct vs truth {_pct(t['gt_precision'])})")
    if report.get("skipped_submaps"):
        lines.append(f"  skipped submaps: {len(report['skipped_submaps'])} "
                     f"({', '.join(s['run'] + '/' + str(s['submap']) for s in report['skipped_submaps'])})")
    if report.get("timing"):
        tm = report["timing"]
        lines.append(f"  time: maps {tm['maps_s']:.1f} s, mining {tm['mining_s']:.1f} s "
                     f"({tm['mined_submaps']} mined, {tm['reused_submaps']} reused, {tm['workers']} workers)")
    return "\n".join(lines)


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def ensure_dataset(world, conf: str = "paper", out=None, workers: int = 2, held_out_only: bool = False,
                   **overrides) -> "DatasetInfo":
    """The dataset of ``world`` (a :class:`mmn.world.World` or its folder), built if missing,
    resumed if unfinished, rebuilt (with a warning) if it was mined with other settings. A dataset
    is derived data: calling this again is cheap. ``held_out_only``: the held-out traversal's
    submaps suffice (see :func:`build_dataset`); a complete dataset serves as well."""
    world_dir = Path(getattr(world, "path", world))
    root = Path(out) if out is not None else default_output(world_dir, conf, overrides.get("occlusion"),
                                                          overrides.get("suppression_3d_m", "default"))
    cfg = configs.get("mining", conf, **overrides)
    overwrite = False
    if (root / _BUILDING).exists():
        building = read_json(root / _BUILDING)
        if building.get("config_digest") == cfg.digest():
            ready = building.get("complete") or (held_out_only and building.get("held_out_complete"))
            if ready and (root / "dataset.json").exists():
                return DatasetInfo(root)
        else:
            warnings.warn(f"{root}: mined with other settings (conf {building.get('conf')!r}); "
                          "rebuilding it", MMNWarning, stacklevel=2)
            overwrite = True
    build_dataset(world_dir, root, config=cfg, workers=workers, overwrite=overwrite,
                  held_out_only=held_out_only)
    return DatasetInfo(root)


# ===================================================================================== reading
def _load_npy(path: Path, mmap: bool = False) -> np.ndarray:
    if not path.exists():
        raise MissingFileError("dataset file not found", path)
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise DataFormatError(f"not a readable .npy file ({e})", path) from e


class DatasetInfo:
    """A built dataset folder: ``meta`` (dataset.json), ``report``, per-split units and indices."""

    def __init__(self, root):
        self.root = Path(root)
        meta_path = self.root / "dataset.json"
        if not meta_path.exists():
            raise MissingFileError("dataset.json not found (build it with 'python -m mmn dataset')",
                                   meta_path)
        self.meta = read_json(meta_path)
        if self.meta.get("format") != FORMAT:
            raise DataFormatError(f"not an mmn dataset (format {self.meta.get('format')!r}, expected "
                                  f"{FORMAT!r})", meta_path)
        for key in ("splits", "cameras", "volume_points", "patch_size", "config"):
            if key not in self.meta:
                raise DataFormatError(f"dataset.json lacks {key!r}", meta_path)

    def __repr__(self) -> str:
        c = self.meta.get("counts", {})
        return (f"DatasetInfo({str(self.root)!r}, train={c.get('train', {}).get('pairs')}, "
                f"val={c.get('val', {}).get('pairs')}, test={c.get('test', {}).get('pairs')} pairs)")

    @property
    def report(self) -> dict:
        return read_json(self.root / "report.json")

    @property
    def cameras(self) -> list[str]:
        return list(self.meta["cameras"])

    @property
    def config(self) -> mining.MiningConfig:
        return mining.MiningConfig.from_dict(self.meta["config"])

    def units(self, split: str) -> list[dict]:
        if split not in self.meta["splits"]:
            raise ConfigError(f"unknown split {split!r}; the dataset has {sorted(self.meta['splits'])}")
        if self.partial and split in ("train", "val"):
            raise DataFormatError(f"this dataset was built for evaluation only (the held-out traversal; "
                                  f"{self.meta['partial'].get('missing_submaps')} submaps not mined), so it "
                                  f"has no {split} split yet; finish it with 'python -m mmn dataset "
                                  f"{self.world_path}'", self.root / "dataset.json")
        return list(self.meta["splits"][split])

    @property
    def partial(self) -> bool:
        """True for a held-out-only build (see :func:`build_dataset`)."""
        return bool(self.meta.get("partial"))

    @property
    def world_path(self) -> Path:
        return (self.root / self.meta["world"]["path"]).resolve()

    def pairs(self, split: str) -> np.ndarray:
        """The split's pair index with run/submap columns added (structured, small)."""
        rows = []
        for e in self.units(split):
            p = _load_npy(self.root / e["dir"] / "pairs.npy")
            k = _load_npy(self.root / e["dir"] / "keypoints.npy")
            a = np.zeros(len(p), dtype=[("run", "U32"), ("submap", "<i4"), ("label", "u1"),
                                        ("volume_position", "<f8", (3,))] + p.dtype.descr)
            for name in p.dtype.names:
                a[name] = p[name]
            a["run"] = e["run"]
            a["submap"] = e["submap"]
            if len(p):
                a["label"] = k["label"][p["keypoint"]]
                a["volume_position"] = k["position"][p["keypoint"]]
            rows.append(a)
        return np.concatenate(rows) if rows else np.zeros(0)


class _Shards:
    """Lazily memory-mapped arrays of the units (re-opened after pickling, e.g. in DataLoader workers)."""

    def __init__(self, root: Path, dirs: list[str], name: str):
        self.root, self.dirs, self.name = root, dirs, name
        self._open: dict[int, np.ndarray] = {}

    def __getstate__(self):
        return {**self.__dict__, "_open": {}}

    def __getitem__(self, u: int) -> np.ndarray:
        a = self._open.get(u)
        if a is None:
            a = _load_npy(self.root / self.dirs[u] / self.name, mmap=True)
            self._open[u] = a
        return a


def resample_volume(volume: np.ndarray, num_real: int, num_points: int, seed_key: tuple) -> np.ndarray:
    """``num_points`` points of a stored volume: all of them (zero-padded) if ``num_points`` covers the
    real points, otherwise a seeded draw without replacement (kept in stored order)."""
    num_real = int(min(num_real, len(volume)))
    out = np.zeros((num_points, 3), np.float32)
    if num_real <= num_points:
        out[:num_real] = volume[:num_real]
        return out
    g = np.random.default_rng(derive_seed(*seed_key))
    pick = np.sort(g.choice(num_real, num_points, replace=False))
    out[:] = volume[pick]
    return out


class _VolumeTable:
    """Every volume of a split: unit, row, run, submap, cameras, world position, real points."""

    def __init__(self, info: DatasetInfo, units: list[dict]):
        runs = info.meta["world"]["runs"]
        self.run_names = runs
        unit, row, run, sub, cams, pos, npts, iss = [], [], [], [], [], [], [], []
        for u, e in enumerate(units):
            k = _load_npy(info.root / e["dir"] / "keypoints.npy")
            if k.dtype.names is None or "position_world" not in k.dtype.names:
                raise DataFormatError("keypoints.npy lacks the keypoint fields", info.root / e["dir"])
            unit.append(np.full(len(k), u))
            row.append(np.arange(len(k)))
            run.append(np.full(len(k), runs.index(e["run"]) if e["run"] in runs else -1))
            sub.append(np.full(len(k), e["submap"]))
            cams.append(k["cameras"].astype(np.int64))
            pos.append(k["position_world"])
            npts.append(k["num_points"].astype(np.int64))
            iss.append(k["iss_index"].astype(np.int64))
        cat = (lambda xs, dt, shape=(0,): np.concatenate(xs).astype(dt) if xs else np.zeros(shape, dt))
        self.unit = cat(unit, np.int64)
        self.row = cat(row, np.int64)
        self.run = cat(run, np.int64)
        self.submap = cat(sub, np.int64)
        self.cameras = cat(cams, np.int64)
        self.position = cat(pos, np.float64, (0, 3))
        self.num_points = cat(npts, np.int64)
        self.iss_index = cat(iss, np.int64)
        offsets = np.zeros(len(units) + 1, np.int64)
        offsets[1:] = np.cumsum([int((self.unit == u).sum()) for u in range(len(units))])
        self.offsets = offsets

    def __len__(self) -> int:
        return len(self.unit)

    def seed_key(self, seed: int, v: int) -> tuple:
        return (seed, "points", int(self.run[v]), int(self.submap[v]), int(self.iss_index[v]))


class TripletDataset:
    """Training triplets: (anchor patch, positive volume, negative volume) of one split.

    One item per mined pair. ``anchor`` uint8 (3, 128, 128) RGB; ``positive`` / ``negative`` float32
    (num_points, 3), centred on their keypoint, x east y north z up; ``volume_id`` / ``neg_volume_id``
    index the split's volumes.

    Negatives (one per anchor, redrawn per ``(seed, epoch, item)`` -- call :meth:`set_epoch`):

    * ``negatives="authors"`` (default, the authors' code): a volume of the same traversal in a
      submap at least 2 away, or one seen by the other camera (the same submap included -- so it may
      be the positive's own 3D point seen from the other camera: a false negative, as in their data);
    * ``negatives="any"`` (the paper's words, "randomly sampled from the rest"): any other volume of
      the split, any traversal.

    ``exclude_false_negatives=True`` never draws the positive's own volume nor a volume whose
    keypoint lies within ``false_negative_radius_m`` of the positive's in the world frame (the same
    place in another submap or traversal).
    """

    def __init__(self, root, split: str = "train", num_points: int = 1024,
                 exclude_false_negatives: bool = False, seed: int = 0, negatives: str = "authors",
                 false_negative_radius_m: float = 2.0):
        import torch  # noqa: F401  (fail early with the usual message if torch is missing)

        if negatives not in ("authors", "any"):
            raise ConfigError(f"negatives must be 'authors' or 'any', got {negatives!r}")
        if num_points < 1:
            raise ConfigError(f"num_points must be >= 1, got {num_points}")
        self.info = DatasetInfo(root)
        self.root = self.info.root
        self.split = split
        self.num_points = int(num_points)
        self.exclude_false_negatives = bool(exclude_false_negatives)
        self.seed = int(seed)
        self.negatives = negatives
        self.false_negative_radius_m = float(false_negative_radius_m)
        self.epoch = 0
        units = self.info.units(split)
        self.units = units
        dirs = [e["dir"] for e in units]
        self.volumes_table = _VolumeTable(self.info, units)
        pu, pr, pv, pc = [], [], [], []
        for u, e in enumerate(units):
            p = _load_npy(self.root / e["dir"] / "pairs.npy")
            pu.append(np.full(len(p), u))
            pr.append(np.arange(len(p)))
            pv.append(self.volumes_table.offsets[u] + p["keypoint"].astype(np.int64))
            pc.append(p["camera"].astype(np.int64))
        self.pair_unit = np.concatenate(pu).astype(np.int64) if pu else np.zeros(0, np.int64)
        self.pair_row = np.concatenate(pr).astype(np.int64) if pr else np.zeros(0, np.int64)
        self.pair_volume = np.concatenate(pv).astype(np.int64) if pv else np.zeros(0, np.int64)
        self.pair_camera = np.concatenate(pc).astype(np.int64) if pc else np.zeros(0, np.int64)
        if len(self.pair_unit) and len(self.volumes_table) < 2:
            raise ConfigError(f"split {split!r} has a single volume: no negative can be drawn", self.root)
        self._patches = _Shards(self.root, dirs, "patches.npy")
        self._volumes = _Shards(self.root, dirs, "volumes.npy")
        self._candidates: dict = {}

    def __getstate__(self):
        return {**self.__dict__, "_candidates": {}}

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.pair_unit)

    def volume(self, v: int) -> np.ndarray:
        """Volume ``v`` of the split, (num_points, 3) float32."""
        t = self.volumes_table
        stored = self._volumes[int(t.unit[v])][int(t.row[v])]
        return resample_volume(stored, int(t.num_points[v]), self.num_points, t.seed_key(self.seed, v))

    def patch(self, i: int) -> np.ndarray:
        return np.array(self._patches[int(self.pair_unit[i])][int(self.pair_row[i])])

    def negative_candidates(self, i: int) -> np.ndarray:
        """Volumes the negative of item ``i`` is drawn from (before false-negative exclusion)."""
        t = self.volumes_table
        v = int(self.pair_volume[i])
        cam = int(self.pair_camera[i])
        if self.negatives == "any":
            key = ("any",)
        else:
            key = (int(t.run[v]), int(t.submap[v]), cam)
        c = self._candidates.get(key)
        if c is None:
            if self.negatives == "any":
                c = np.arange(len(t))
            else:
                same_run = t.run == t.run[v]
                far = np.abs(t.submap - t.submap[v]) >= 2
                other_camera = (t.cameras & ~(1 << cam)) != 0
                c = np.flatnonzero(same_run & (far | other_camera))
            self._candidates[key] = c
        return c

    def _excluded(self, v: int, c) -> np.ndarray:
        """Which of the volumes ``c`` may not be the negative of positive ``v``."""
        t = self.volumes_table
        c = np.atleast_1d(np.asarray(c, np.int64))
        if self.exclude_false_negatives:
            d = np.linalg.norm(t.position[c] - t.position[v], axis=1)
            return (c == v) | (d <= self.false_negative_radius_m)
        if self.negatives == "any":               # "the rest": never the positive itself
            return c == v
        return np.zeros(len(c), bool)              # the authors' rule, false negatives included

    def negative(self, i: int) -> int:
        """The negative volume of item ``i`` for the current epoch (deterministic)."""
        v = int(self.pair_volume[i])
        g = rng(self.seed, "negative", self.epoch, int(i))
        c = self.negative_candidates(i)
        for _ in range(16):                        # rejection sampling: exclusions are rare
            if len(c) == 0:
                break
            j = int(c[g.integers(len(c))])
            if not self._excluded(v, j)[0]:
                return j
        ok = c[~self._excluded(v, c)] if len(c) else c
        if len(ok) == 0:                           # the rule's set is empty: any allowed volume
            allv = np.arange(len(self.volumes_table))
            ok = allv[~self._excluded(v, allv)]
            if len(ok) == 0:
                ok = allv[allv != v]
        return int(ok[g.integers(len(ok))])

    def __getitem__(self, i: int) -> dict:
        import torch

        i = int(i)
        if not 0 <= i < len(self):
            raise IndexError(i)
        v = int(self.pair_volume[i])
        n = self.negative(i)
        return {"anchor": torch.from_numpy(self.patch(i)),
                "positive": torch.from_numpy(self.volume(v)),
                "negative": torch.from_numpy(self.volume(n)),
                "volume_id": v, "neg_volume_id": n}


class RetrievalSet:
    """Validation / test retrieval: per submap, its mined patches and all its volumes.

    ``groups[g]``: ``"patches"`` (n,) and ``"volumes"`` (m,) global indices, ``"true"`` (n,) the
    index of each patch's volume in the group's ``"volumes"``; ``"run"``, ``"submap"``. Submaps
    without pairs are left out.
    """

    def __init__(self, root, split: str = "val", num_points: int = 1024, seed: int = 0):
        self.info = DatasetInfo(root)
        self.root = self.info.root
        self.split = split
        self.num_points = int(num_points)
        self.seed = int(seed)
        units = self.info.units(split)
        dirs = [e["dir"] for e in units]
        self.volumes_table = _VolumeTable(self.info, units)
        self._patches = _Shards(self.root, dirs, "patches.npy")
        self._volumes = _Shards(self.root, dirs, "volumes.npy")
        self.groups = []
        pu, pr = [], []
        start = 0
        for u, e in enumerate(units):
            p = _load_npy(self.root / e["dir"] / "pairs.npy")
            pu.append(np.full(len(p), u))
            pr.append(np.arange(len(p)))
            if len(p):
                o0, o1 = self.volumes_table.offsets[u], self.volumes_table.offsets[u + 1]
                self.groups.append({"run": e["run"], "submap": e["submap"],
                                    "patches": np.arange(start, start + len(p)),
                                    "volumes": np.arange(o0, o1), "true": p["keypoint"].astype(np.int64)})
            start += len(p)
        self.pair_unit = np.concatenate(pu).astype(np.int64) if pu else np.zeros(0, np.int64)
        self.pair_row = np.concatenate(pr).astype(np.int64) if pr else np.zeros(0, np.int64)

    def __len__(self) -> int:
        return len(self.groups)

    def patches(self, idx) -> np.ndarray:
        idx = np.asarray(idx, np.int64).reshape(-1)
        s = self.info.meta["patch_size"]
        out = np.zeros((len(idx), 3, s, s), np.uint8)
        for j, i in enumerate(idx):
            out[j] = self._patches[int(self.pair_unit[i])][int(self.pair_row[i])]
        return out

    def volumes(self, idx) -> np.ndarray:
        idx = np.asarray(idx, np.int64).reshape(-1)
        t = self.volumes_table
        out = np.zeros((len(idx), self.num_points, 3), np.float32)
        for j, v in enumerate(idx):
            stored = self._volumes[int(t.unit[v])][int(t.row[v])]
            out[j] = resample_volume(stored, int(t.num_points[v]), self.num_points,
                                     t.seed_key(self.seed, int(v)))
        return out


# ================================================================================ test queries
@dataclass
class TestQuery:
    """One query image of the test split with everything localisation needs.

    ``keypoints`` (P, 4): u, v, scale, orientation of every usable SIFT keypoint; ``volumes``
    (M, num_points, 3) and ``points3d`` (M, 3, submap frame) of every ISS keypoint of the submap
    (``volume_ids`` their rows); ``gt_pairs`` (G, 2): (keypoint row, volume row) by the paper's
    3 px / 3-view rule; ``T_submap_camera`` from the INS (the paper's reference pose) and
    ``T_submap_camera_true`` (the true pose in the true submap frame; ``points3d_true`` are the
    keypoints there). :meth:`patches` crops the (P, 3, 128, 128) patches from the image.
    """

    __test__ = False              # not a pytest test class

    image_id: str
    run: str
    submap: int
    camera: str
    timestamp: int
    K: np.ndarray
    image_size: tuple
    keypoints: np.ndarray
    response: np.ndarray
    sides: np.ndarray
    volumes: np.ndarray
    volume_ids: np.ndarray
    points3d: np.ndarray
    points3d_true: np.ndarray
    labels3d: np.ndarray
    gt_pairs: np.ndarray
    gt_correct: np.ndarray
    T_submap_camera: np.ndarray
    T_submap_camera_true: np.ndarray
    _world_path: Path = None
    _patch_size: int = 128
    _cache: Path | None = None

    def image(self) -> np.ndarray:

        return RobotCarRun(self._world_path / self.run).image(self.camera, self.timestamp)

    def patches(self) -> np.ndarray:
        """uint8 (P, 3, 128, 128): the patch of every keypoint (cropped now, or read from the cache)."""
        if self._cache is not None and self._cache.exists():
            a = _load_npy(self._cache)
            if a.shape[0] == len(self.keypoints):
                return a
        out = mining.crop_patches(self.image(), self.keypoints[:, :2], self.sides, self._patch_size)
        if self._cache is not None:
            self._cache.parent.mkdir(parents=True, exist_ok=True)
            _save_npy(self._cache, out)
        return out


def load_test_queries(root, num_points: int = 1024, seed: int = 0, cache_patches: bool = False,
                      submaps: list[tuple[str, int]] | None = None):
    """Yield a :class:`TestQuery` per query image of the test split (submap by submap; each submap's
    volumes are read once and shared by its queries). ``submaps`` restricts to some (run, submap)."""
    info = DatasetInfo(root)
    cameras = info.cameras
    world = info.world_path

    for e in info.units("test"):
        if submaps is not None and (e["run"], e["submap"]) not in submaps:
            continue
        d = info.root / e["dir"] / "test"
        queries = _load_npy(d / "queries.npy")
        if len(queries) == 0:
            continue
        qkp = _load_npy(d / "query_keypoints.npy")
        kps = _load_npy(d / "keypoints.npy")
        stored = _load_npy(d / "volumes.npy", mmap=True)
        gt = _load_npy(d / "gt_pairs.npy")
        run = RobotCarRun(world / e["run"])
        runs = info.meta["world"]["runs"]
        sizes = {}
        vols = np.zeros((len(kps), num_points, 3), np.float32)
        for m in range(len(kps)):
            key = (seed, "points", runs.index(e["run"]), e["submap"], int(kps["iss_index"][m]))
            vols[m] = resample_volume(stored[m], int(kps["num_points"][m]), num_points, key)
        for q in queries:
            cam = cameras[int(q["camera"])]
            model = run.camera_model(cam)
            a, n = int(q["first_keypoint"]), int(q["num_keypoints"])
            k = qkp[a:a + n]
            g = gt[(gt["keypoint"] >= a) & (gt["keypoint"] < a + n)]
            if cam not in sizes:
                sizes[cam] = _image_size(info, run, cam)
            h, w = sizes[cam]
            cache = (info.root / "cache" / e["run"] / f"{e['submap']:03d}"
                     / f"{cam}_{int(q['timestamp'])}.npy") if cache_patches else None
            yield TestQuery(
                image_id=f"{e['run']}/{cam}/{int(q['timestamp'])}", run=e["run"], submap=e["submap"],
                camera=cam, timestamp=int(q["timestamp"]), K=model.K, image_size=(h, w),
                keypoints=np.column_stack([k["xy"], k["scale"], k["orientation"]]).astype(np.float64),
                response=k["response"].astype(np.float64), sides=k["side"].astype(np.float64),
                volumes=vols, volume_ids=np.arange(len(kps)), points3d=kps["position"].copy(),
                points3d_true=kps["position_true"].copy(), labels3d=kps["label"].copy(),
                gt_pairs=np.column_stack([g["keypoint"] - a, g["volume"]]).astype(np.int64),
                gt_correct=g["correct"].copy(), T_submap_camera=q["T_submap_camera"].copy(),
                T_submap_camera_true=q["T_submap_camera_true"].copy(), _world_path=world,
                _patch_size=int(info.meta["patch_size"]), _cache=cache)


def _image_size(info: DatasetInfo, run, cam: str) -> tuple[int, int]:
    meta_path = info.world_path / "world.json"
    size = read_json(meta_path).get("image_size") if meta_path.exists() else None
    if size:
        return int(size[0]), int(size[1])
    return tuple(run.image(cam, run.timestamps(cam)[0]).shape[:2])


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


# ===================================================================================== inputs
def resolve_dataset(path=None, preset: str | None = None, seed: int = 0, *,
                    held_out_only: bool = False) -> DatasetInfo:
    """A :class:`mmn.dataset.DatasetInfo` from a dataset folder, a world folder (its dataset is
    built if missing) or a preset and seed (the world is generated if missing).

    Raises:
        MissingFileError: ``path`` is neither a dataset nor a world folder.
        ConfigError: neither a folder nor a preset.
    """
    if path is not None:
        p = Path(path)
        if (p / "dataset.json").exists():
            return DatasetInfo(p)
        if (p / "world.json").exists():
            return ensure_dataset(World(p), held_out_only=held_out_only)
        raise MissingFileError("neither a dataset (dataset.json) nor a world (world.json) folder", p)
    if preset is None:
        raise ConfigError("give a dataset or world folder (--dataset, --world), or --world-preset (and --world-seed)")
    return ensure_dataset(ensure_world(preset, seed=seed), held_out_only=held_out_only)


def dataset_from_args(args, held_out_only: bool = False) -> DatasetInfo:
    """The dataset that :func:`mmn.inputs.add_input_arguments`' options name (see :func:`resolve_dataset`)."""
    return resolve_dataset(folder_of(args), args.world_preset, args.world_seed, held_out_only=held_out_only)


# ========================================================================================== CLI
def main(argv=None, prog=None) -> int:
    p = argparse.ArgumentParser(prog=prog or "python -m mmn.dataset",
                                description="Mine 2D-3D correspondences of a synthetic world and write "
                                            "the 2D-3D patch dataset (resumable).")
    add_input_arguments(p, dataset=False, checkpoint=False, seed_means_world=False)
    p.add_argument("--mining-preset", default="paper", choices=configs.names("mining"),
                   help="named mining configuration: 'paper' (default) or 'authors-code'")
    p.add_argument("--conf", dest="mining_preset", help=argparse.SUPPRESS)   # the name before --mining-preset
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default WORLD/dataset, WORLD/dataset-<preset> for other mining presets)")
    p.add_argument("--workers", type=int, default=2, help="processes (at most 2; default 2)")
    occ = p.add_mutually_exclusive_group()
    occ.add_argument("--no-occlusion", dest="occlusion", action="store_false", default=None,
                     help="mine without the occlusion test")
    occ.add_argument("--occlusion", dest="occlusion", action="store_true",
                     help="mine with the occlusion test (default of the paper conf)")
    p.add_argument("--seed", type=int, default=None, help="seed of the volume subsampling (0)")
    p.add_argument("--suppression-3d", type=float, default=None, metavar="M",
                   help="3D keypoint suppression radius in metres (paper 4; 0 = off, as in some of "
                        "the authors' later runs: ~5x more training volumes)")
    p.add_argument("--overwrite", action="store_true", help="delete an existing dataset in --out first")
    p.add_argument("--held-out-only", action="store_true",
                   help="mine only the held-out traversal (enough to evaluate a trained checkpoint; "
                        "run again without it to finish the dataset)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    a = p.parse_args(argv)
    overrides = {}
    if a.occlusion is not None:
        overrides["occlusion"] = a.occlusion
    if a.seed is not None:
        overrides["seed"] = a.seed
    if a.suppression_3d is not None:
        if a.suppression_3d < 0:
            p.error("--suppression-3d must be >= 0")
        overrides["suppression_3d_m"] = a.suppression_3d or None
    world = world_from_args(a)
    res = build_dataset(world.path, a.out, conf=a.mining_preset, workers=a.workers, overwrite=a.overwrite,
                        show_progress=False if a.no_progress else None, held_out_only=a.held_out_only,
                        **overrides)
    print(res.table())
    print(f"-> {res.path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_stage(main, "dataset"))
